"""One imitation update (the reference protocol's: 20 steps x 100 agents = 2,000 rows, the
18-32-32-2 tanh GNN, Adam): the plain path (policy + autograd + fused Adam) against the fused
path, with flockrl's C++ tanh (flockrl.kernels.tanh_, where it builds) and with torch's, and S
members updated together (MemberUpdates: their layers as batched products) against the same S
members updated one after another on the fused path, at 1 and 2 torch threads, alternated in one
process.

    python benchmarks/bench_update.py [--updates 200] [--repeats 5] [--agents 100] [--K 3] [--members 1 3 8]
        [--member-updates 200] [--member-repeats 5] [--threads 1 2]

Prints milliseconds per update (median and best of the repeats) and the update's arithmetic
(forward, backward and Adam, in MFLOP) with the rate it implies; for the members, milliseconds
per member-update (one Adam step of one member) each way and their ratio (of the medians and of
the bests). Threads are switched in this process with torch.set_num_threads (OpenMP's wait
policy is whatever it was at start).
"""

from __future__ import annotations

import argparse
import logging
import statistics

import torch
from alternation import alternated, members_header, members_row
from tensordict import TensorDict
from torch import Tensor, nn

from flockrl.keys import ACTION, EXPERT_ACTION, HISTORY
from flockrl.learn import imitation_loss
from flockrl.learn.imitation import ImitationLearner
from flockrl.learn.members import MemberUpdates
from flockrl.learn.policy import AggregationGNN


def mflop(rows: int, widths: list[int]) -> float:
    """Multiply-adds x 2 of forward (every layer), backward (weights of every layer, inputs of all
    but the first), plus the elementwise work, which is small beside them."""
    pairs = list(zip(widths[:-1], widths[1:]))
    forward = sum(a * b for a, b in pairs)
    backward = forward + sum(a * b for a, b in pairs[1:])
    return 2 * rows * (forward + backward) / 1e6


def with_torchs_tanh(run):
    """``run`` with the fused update's tanh forward taken by torch (what it is where the C++ kernels do not build)."""

    def timed():
        fast = imitation_loss.FUSED_ACTIVATIONS[nn.Tanh]
        imitation_loss.FUSED_ACTIVATIONS[nn.Tanh] = (Tensor.tanh_, fast[1])
        try:
            run()
        finally:
            imitation_loss.FUSED_ACTIVATIONS[nn.Tanh] = fast

    return timed


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--updates", type=int, default=200)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--agents", type=int, default=100)
    p.add_argument("--K", type=int, default=3)
    p.add_argument("--members", type=int, nargs="+", default=[1, 3, 8])
    p.add_argument("--member-updates", type=int, default=200, help="each member's updates per timed call")
    p.add_argument("--member-repeats", type=int, default=5)
    p.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    a = p.parse_args()
    logging.getLogger("torchrl").setLevel(logging.WARNING)  # not a line per buffer created
    steps = 2000
    g = torch.Generator().manual_seed(0)
    data = TensorDict(
        {
            HISTORY: torch.randn(steps, a.agents, a.K, 6, generator=g),
            EXPERT_ACTION: torch.randn(steps, a.agents, 2, generator=g),
        },
        [steps],
    )

    def learner(fused=True, seed=0):
        torch.manual_seed(seed)
        made = ImitationLearner(
            AggregationGNN(K=a.K), label_key=EXPERT_ACTION, action_key=ACTION, capacity=steps, fused=fused, seed=seed
        )
        made.add(data)
        made.update(5)  # allocate buffers, check the fused path
        return made

    learners = {}
    for fused in (False, True):
        made = learner(fused)
        learners["fused" if made.fused else "plain"] = made
    if made.fused:
        learners["fused-torch-tanh"] = learner(True)
    policy = made.policy
    rows = made.batch_size * a.agents
    work = mflop(rows, [a.K * 6, *policy.hidden, 2])
    print(
        f"torch {torch.__version__}; update of {rows} rows ({made.batch_size} steps x {a.agents} agents), "
        f"{a.K * 6}-{'-'.join(map(str, policy.hidden))}-2 MLP: {work:.1f} MFLOP"
    )
    runs = {name: lambda m=m: m.update(a.updates) for name, m in learners.items()}
    if "fused-torch-tanh" in runs:
        runs["fused-torch-tanh"] = with_torchs_tanh(runs["fused-torch-tanh"])
    times = alternated(runs, a.repeats, a.updates, a.threads)
    print(f"{'path':<16} {'threads':>7} {'ms/update median':>17} {'best':>7} {'GFLOP/s (best)':>15}")
    for (name, n), ms in times.items():
        print(f"{name:<16} {n:>7} {statistics.median(ms):17.3f} {min(ms):7.3f} {work / min(ms):15.1f}")

    print(
        f"\nS members, {a.member_updates} updates each, ms per member-update: together (MemberUpdates), alone (in turn)"
    )
    members_header()
    for S in a.members:
        together = MemberUpdates([learner(seed=s) for s in range(S)])
        alone = [learner(seed=s) for s in range(S)]
        runs = {
            "together": lambda together=together: together.update(a.member_updates),
            "alone": lambda alone=alone: [member.update(a.member_updates) for member in alone],
        }
        members_row(S, alternated(runs, a.member_repeats, S * a.member_updates, a.threads), a.threads, 3)


if __name__ == "__main__":
    main()
