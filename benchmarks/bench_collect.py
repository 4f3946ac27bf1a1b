"""DAgger collection speed: DAggerCollector's generic path (TorchRL's Collector) against its fast
path (flockrl.learn.flock_rollout), with the GNN and the global expert in the loop (beta = 0.5, so both
act), for the reference protocol: N = 100, 1000-step episodes, K = 3.

    python benchmarks/bench_collect.py [--B 1 8] [--batches 3] [--steps 1000] [--threads 1] [--eager]
                                       [--breakdown]

For each B, both paths get identical compiled envs; the first batch of each (the one-off compile
and warm-up) is timed apart, then the paths alternate batch by batch (A/B in one run, so a busy
machine slows both alike). Figures are agent-steps per second (B x N x steps / seconds); the
fast path's batches are checked equal to the generic path's. ``--breakdown`` then times the
step's parts alone, per step: the env's transition (compiled as in the collector, or eager), the
GNN's forward in eager mode (as the collector runs it) and compiled by torch.compile.
"""

from __future__ import annotations

import argparse
import time

import torch

from flockrl.keys import ACTION, GROUP, Aggregation
from flockrl.learn.collector import DAggerCollector
from flockrl.learn.experts import GlobalExpert
from flockrl.learn.mixture import BetaSchedule
from flockrl.learn.policy import AggregationGNN
from flockrl.sim.env import FlockingEnv

N, K = 100, 3


def collector(B: int, steps: int, fast: bool, compile: bool) -> DAggerCollector:
    torch.manual_seed(11)  # the same GNN for both paths
    env = FlockingEnv(num_envs=B, n_agents=N, aggregation=Aggregation(K=K), max_steps=steps, seed=11)
    if compile:
        env.compile()
    return DAggerCollector(
        env,
        GlobalExpert(),
        AggregationGNN(K=K),
        episode_length=steps,
        schedule=BetaSchedule(start=0.5, decay=1.0, minimum=0.5),
        action_key=ACTION,
        seed=11,
        fast_path=fast,
    )


def per_call_us(fn, *args, calls: int = 300, repeats: int = 5) -> float:
    """Best over ``repeats`` of the mean time of ``calls`` calls, in microseconds."""
    for _ in range(20):
        fn(*args)
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        for _ in range(calls):
            fn(*args)
        best = min(best, (time.perf_counter() - start) / calls)
    return best * 1e6


@torch.no_grad()
def breakdown(B: int, compile: bool) -> None:
    """The parts of one fast-path step, timed alone."""
    env = FlockingEnv(num_envs=B, n_agents=N, aggregation=Aggregation(K=K), max_steps=10**6, seed=11)
    if compile:
        env.compile()
    state = env.reset()["state"]
    carried = {key: state[GROUP, key] for key in state[GROUP].keys()}
    flock = {key: state[key] for key in state.keys() if key != GROUP}
    action = torch.zeros(B, N, 2)
    torch.manual_seed(11)
    mlp = AggregationGNN(K=K).mlp
    history = carried["history"]
    compiled_mlp = torch.compile(lambda h: mlp(h.flatten(-2)), dynamic=False)
    parts = {
        "env transition": per_call_us(lambda: env.transition(carried, flock, action)),
        "GNN forward, eager": per_call_us(lambda: mlp(history.flatten(-2))),
        "GNN forward, torch.compile": per_call_us(compiled_mlp, history),
    }
    for name, us in parts.items():
        print(f"{B:>3} {name:>28} {us:8.0f} us per step")


def timed(source: DAggerCollector):
    start = time.perf_counter()
    batch = next(source)
    return batch, time.perf_counter() - start


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--B", type=int, nargs="+", default=[1, 8], help="flocks per batch")
    p.add_argument("--batches", type=int, default=3, help="timed batches per path (after the first)")
    p.add_argument("--steps", type=int, default=1000, help="episode length (steps per batch)")
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    p.add_argument("--eager", action="store_true", help="do not compile the env's transition")
    p.add_argument("--breakdown", action="store_true", help="then time the step's parts alone")
    a = p.parse_args()
    if a.threads is not None:
        torch.set_num_threads(a.threads)
    print(
        f"torch {torch.__version__}, threads={torch.get_num_threads()}, N={N}, K={K}, {a.steps}-step episodes, "
        f"{'eager' if a.eager else 'compiled'} transition"
    )
    print(f"{'B':>3} {'path':>8} {'first batch s':>14} {'agent-steps/s':>14} {'per step us':>12}")
    for B in a.B:
        paths = {"generic": collector(B, a.steps, False, not a.eager), "fast": collector(B, a.steps, True, not a.eager)}
        first, seconds = {}, {name: [] for name in paths}
        for name, source in paths.items():
            _, first[name] = timed(source)
        for _ in range(a.batches):
            batches = {}
            for name, source in paths.items():  # A/B alternated
                batches[name], elapsed = timed(source)
                seconds[name].append(elapsed)
            generic, fast = batches["generic"], batches["fast"]
            for key in generic.keys(True, True):
                if not torch.equal(generic[key], fast[key]):
                    raise SystemExit(f"the fast path's batch differs from the generic path's at {key}")
        for name in paths:
            best = min(seconds[name])
            rate = B * N * a.steps / best
            print(f"{B:>3} {name:>8} {first[name]:14.2f} {rate:14.3g} {best / a.steps * 1e6:12.0f}", flush=True)
        rates = {name: 1 / min(s) for name, s in seconds.items()}
        print(f"{B:>3} fast/generic = {rates['fast'] / rates['generic']:.1f}x (best of {a.batches} batches each)")
        if not a.eager:  # the generic path's first batch compiles the transition both envs share
            print(f"{B:>3} one-off compilation and warm-up: {first['generic'] - min(seconds['generic']):.1f} s")
        for source in paths.values():
            source.shutdown()
        if a.breakdown:
            breakdown(B, not a.eager)


if __name__ == "__main__":
    main()
