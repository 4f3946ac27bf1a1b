"""The pair kernel against the torch path: the dense pair pass alone, and the whole env step; and the final
test's nearest-neighbour measure (flockrl.kernels' nearest_squared against measures' torch path).

The pass is what one step computes from its pairs with the ideal channel (features, degrees, both
experts, the K - 1 = 2 slots of received messages), :func:`flockrl.sim.pair_kernel.flock_terms`
against :func:`flockrl.sim.flocking.flock_terms` of :class:`~flockrl.sim.neighbours.DensePairs`.
The env step is timed twice: the eager transition on plain tensors (``env.transition``, "transit."),
and a FlockingEnv rollout under the global expert with ``pair_kernel="on"`` and ``"off"`` (eager,
or compiled with ``--compile``), TorchRL's plumbing included. Each pair of timings alternates in this process;
the best of the rounds is kept.

    python benchmarks/bench_pair_kernel.py               # N = 100 at B = 1 and 8, N = 256 at B = 8
    python benchmarks/bench_pair_kernel.py --compile     # the env steps torch.compile'd too
    python benchmarks/bench_pair_kernel.py --threads 1

Prints ms per pass or step, the ratio, and agent-steps per second (flocks x agents x steps / s). The
nearest-neighbour rows time one chunk of a final test's steps ([20 episodes x 50 steps, N, 2], as
FlightMeasures gets them), ms per chunk.
"""

from __future__ import annotations

import argparse
import os
import time

import torch

from flockrl.learn.experts import GlobalExpert
from flockrl.sim import measures, pair_kernel
from flockrl.sim.env import FlockingEnv
from flockrl.sim.flocking import flock_terms
from flockrl.sim.neighbours import DensePairs

SHAPES = ((1, 100), (8, 100), (8, 256))
MESSAGES = 12  # K = 3: two slots of six features


def best_of(rounds: int, reps: int, run) -> float:
    """The fastest of ``rounds`` means of ``reps`` calls, in seconds per call."""
    best = float("inf")
    for _ in range(rounds):
        start = time.perf_counter()
        for _ in range(reps):
            run()
        best = min(best, (time.perf_counter() - start) / reps)
    return best


def time_pass(flocks: int, n: int, rounds: int) -> tuple[float, float]:
    """Seconds per pass, kernel and torch path, at the random flock's density (an agent per unit area)."""
    g = torch.Generator().manual_seed(0)
    position = torch.rand(flocks, n, 2, generator=g) * n**0.5
    velocity, messages = torch.randn(flocks, n, 2, generator=g), torch.randn(flocks, n, MESSAGES, generator=g)
    reps = max(20, 200_000 // (flocks * n * n) * 10)
    kernel = torch_path = float("inf")
    with torch.no_grad():
        for _ in range(rounds):  # alternated
            kernel = min(
                kernel, best_of(1, reps, lambda: pair_kernel.flock_terms(position, velocity, 1.0, 1.0, 100.0, messages))
            )
            torch_path = min(
                torch_path,
                best_of(1, reps, lambda: flock_terms(DensePairs(position, 1.0), velocity, 1.0, 1.0, 100.0, messages)),
            )
    return kernel, torch_path


def time_transition(flocks: int, n: int, rounds: int) -> tuple[float, float]:
    """Seconds per eager transition on plain tensors (``env.transition``: no TensorDicts), kernel and torch path."""
    env = FlockingEnv(num_envs=flocks, n_agents=n, max_steps=10**6, pair_kernel="on", seed=0)
    state = env.reset()["state"]
    carried = {key: state["agents", key] for key in state["agents"].keys()}
    flock = {key: state[key] for key in state.keys() if key != "agents"}
    action = torch.zeros(flocks, n, 2)
    reps = max(20, 100_000 // (flocks * n))
    best = {True: float("inf"), False: float("inf")}
    for _ in range(rounds):  # alternated, on the same state
        for fused in best:
            env.dynamics.fused_pairs = fused
            best[fused] = min(best[fused], best_of(1, reps, lambda: env.transition(carried, flock, action)))
    return best[True], best[False]


def time_env(flocks: int, n: int, rounds: int, compile: bool, steps: int = 100) -> tuple[float, float]:
    """Seconds per env step, kernel and torch path."""
    envs = {
        mode: FlockingEnv(num_envs=flocks, n_agents=n, max_steps=10**6, pair_kernel=mode, compile=compile, seed=0)
        for mode in ("on", "off")
    }
    policy = GlobalExpert()
    starts = {}
    for mode, env in envs.items():
        env.rollout(3, policy)  # warm-up (and compilation)
        starts[mode] = env.reset()
    best = {mode: float("inf") for mode in envs}
    for _ in range(rounds):
        for mode, env in envs.items():
            start = time.perf_counter()
            env.rollout(steps, policy, tensordict=starts[mode], auto_reset=False, break_when_any_done=False)
            best[mode] = min(best[mode], (time.perf_counter() - start) / steps)
    return best["on"], best["off"]


def time_nearest(flocks: int, n: int, rounds: int) -> tuple[float, float]:
    """Seconds per nearest-neighbour pass over ``flocks`` flocks (episodes x steps) of ``n`` agents, kernel and
    torch path (the same numbers, checked)."""
    position = torch.rand(flocks, n, 2, generator=torch.Generator().manual_seed(0)) * n**0.5
    assert torch.equal(measures._dense_nearest(position), measures._torch_dense_nearest(position))
    kernel = torch_path = float("inf")
    for _ in range(rounds):  # alternated
        kernel = min(kernel, best_of(1, 3, lambda: measures._dense_nearest(position)))
        torch_path = min(torch_path, best_of(1, 3, lambda: measures._torch_dense_nearest(position)))
    return kernel, torch_path


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--compile", action="store_true", help="torch.compile the env steps")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    parser.add_argument("--rounds", type=int, default=5)
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    start = time.perf_counter()
    pair_kernel.load(required=True)
    print(
        f"kernel loaded in {time.perf_counter() - start:.2f} s; {torch.get_num_threads()} threads, "
        f"load {os.getloadavg()[0]:.2f}"
    )
    print(f"{'':<22}{'kernel ms':>10}{'torch ms':>10}{'ratio':>7}{'kernel agent-steps/s':>22}{'torch':>10}")

    def row(what: str, flocks: int, n: int, kernel: float, torch_path: float, rate: bool) -> str:
        line = f"{what:<8} B={flocks:<4} N={n:<4} {kernel * 1e3:>10.3f}{torch_path * 1e3:>10.3f}"
        line += f"{torch_path / kernel:>7.2f}"
        return line + (f"{flocks * n / kernel:>22.3g}{flocks * n / torch_path:>10.3g}" if rate else "")

    for n in (100, 256):  # a final test's chunk: 20 episodes x 50 steps
        print(row("nearest", 1000, n, *time_nearest(1000, n, args.rounds), rate=False), flush=True)
    for flocks, n in SHAPES:
        print(row("pass", flocks, n, *time_pass(flocks, n, args.rounds), rate=False), flush=True)
    for flocks, n in SHAPES:
        print(row("transit.", flocks, n, *time_transition(flocks, n, args.rounds), rate=True), flush=True)
    for flocks, n in SHAPES:
        step = "compiled" if args.compile else "eager"
        print(row(step, flocks, n, *time_env(flocks, n, args.rounds, args.compile), rate=True), flush=True)
    print(f"load {os.getloadavg()[0]:.2f} at the end")


if __name__ == "__main__":
    main()
