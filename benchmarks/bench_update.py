"""One imitation update (the reference protocol's: 20 steps x 100 agents = 2,000 rows, the
18-32-32-2 tanh GNN, Adam): the plain path (policy + autograd + fused Adam) against the fused
path, at 1 and 2 torch threads, alternated in one process.

    python benchmarks/bench_update.py [--updates 200] [--repeats 5] [--agents 100] [--K 3]

Prints milliseconds per update (median and best of the repeats) and the update's arithmetic
(forward, backward and Adam, in MFLOP) with the rate it implies. Threads are switched in this
process with torch.set_num_threads (OpenMP's wait policy is whatever it was at start).
"""

from __future__ import annotations

import argparse
import logging
import statistics
import time

import torch
from tensordict import TensorDict

from flockrl.app.machine import threads
from flockrl.keys import ACTION, EXPERT_ACTION, HISTORY
from flockrl.learn.imitation import ImitationLearner
from flockrl.learn.policy import AggregationGNN


def mflop(rows: int, widths: list[int]) -> float:
    """Multiply-adds x 2 of forward (every layer), backward (weights of every layer, inputs of all
    but the first), plus the elementwise work, which is small beside them."""
    pairs = list(zip(widths[:-1], widths[1:]))
    forward = sum(a * b for a, b in pairs)
    backward = forward + sum(a * b for a, b in pairs[1:])
    return 2 * rows * (forward + backward) / 1e6


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--updates", type=int, default=200)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--agents", type=int, default=100)
    p.add_argument("--K", type=int, default=3)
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
    learners = {}
    for fused in (False, True):
        policy = AggregationGNN(K=a.K)
        learner = ImitationLearner(policy, label_key=EXPERT_ACTION, action_key=ACTION, capacity=steps, fused=fused)
        learner.add(data)
        learner.update(5)  # allocate buffers, check the fused path
        learners["fused" if learner.fused else "plain"] = learner
    rows = learner.batch_size * a.agents
    work = mflop(rows, [a.K * 6, *policy.hidden, 2])
    print(
        f"torch {torch.__version__}; update of {rows} rows ({learner.batch_size} steps x {a.agents} agents), "
        f"{a.K * 6}-{'-'.join(map(str, policy.hidden))}-2 MLP: {work:.1f} MFLOP"
    )
    times = {(name, n): [] for name in learners for n in (1, 2)}
    for r in range(a.repeats):
        for name, n in times if r % 2 == 0 else reversed(list(times)):
            threads.configure(n)
            start = time.perf_counter()
            learners[name].update(a.updates)
            times[name, n].append((time.perf_counter() - start) / a.updates * 1e3)
    threads.configure(None)
    print(f"{'path':<6} {'threads':>7} {'ms/update median':>17} {'best':>7} {'GFLOP/s (best)':>15}")
    for (name, n), ms in times.items():
        print(f"{name:<6} {n:>7} {statistics.median(ms):17.3f} {min(ms):7.3f} {work / min(ms):15.1f}")


if __name__ == "__main__":
    main()
