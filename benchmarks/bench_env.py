"""Env step throughput: flockrl's batched FlockingEnv against a per-flock numpy step.

Both do the full step: dynamics, features, the global expert's label and the K = 4 aggregation
history. The numpy baseline is the straightforward way, one flock at a time with N x N arrays
(as the original gym-flock code works); it runs in the same process, alternated with flockrl.

    python benchmarks/bench_env.py            # the full table
    python benchmarks/bench_env.py --quick    # a smaller one
    python benchmarks/bench_env.py --big      # plus one flock of 100,000 agents

Prints agent-steps per second (flocks x agents x steps / wall time) and the ratio.
"""

from __future__ import annotations

import argparse
import resource
import time

import numpy as np
import torch

from flockrl.keys import Aggregation
from flockrl.learn.experts import GlobalExpert
from flockrl.sim.env import FlockingEnv

K = 4


def numpy_step(r, v, u, hist, dt, radius, u_max):
    """One flock, N x N arrays: the original code's way of doing the same step."""
    r = r + v * dt + u * (0.5 * dt * dt)
    v = v + u * dt
    d = r[:, None, :] - r[None, :, :]
    s = (d**2).sum(-1)
    np.fill_diagonal(s, np.inf)
    adj = s < radius * radius
    inv = np.where(adj, 1.0 / s, 0.0)
    deg = adj.sum(1)
    x = np.concatenate([deg[:, None] * v - adj @ v, (d * (inv**2)[..., None]).sum(1), (d * inv[..., None]).sum(1)], 1)
    n = len(r)
    label = np.clip(-n * (v - v.mean(0)) + 2 * x[:, 2:4] - 2 * x[:, 4:6], -u_max, u_max)
    shift = adj / np.maximum(deg, 1)[:, None]
    new_hist = np.empty_like(hist)
    new_hist[:, 0] = x
    new_hist[:, 1:] = (shift @ hist[:, :-1].reshape(n, -1)).reshape(n, K - 1, 6)
    cost = ((v - v.mean(0)) ** 2).sum(1).mean()
    return r, v, new_hist, label, cost


def time_numpy(env: FlockingEnv, steps: int) -> float:
    td = env.reset()
    flocks = [
        (
            td["privileged", "position"][b].numpy().astype(np.float32),
            td["privileged", "velocity"][b].numpy().astype(np.float32),
            np.zeros((env.n_agents, K, 6), np.float32),
            np.zeros((env.n_agents, 2), np.float32),
        )
        for b in range(env.batch_size[0])
    ]
    start = time.perf_counter()
    for _ in range(steps):
        for b, (r, v, h, u) in enumerate(flocks):
            r, v, h, u, _ = numpy_step(r, v, u, h, 0.01, 1.0, 100.0)
            flocks[b] = (r, v, h, u)
    return time.perf_counter() - start


def time_flockrl(env: FlockingEnv, steps: int) -> float:
    """Seconds for ``steps`` steps of ``env.rollout`` from a fresh reset (the reset not counted)."""
    policy = GlobalExpert()
    env.rollout(2, policy)  # warm-up (and compilation)
    start_state = env.reset()
    start = time.perf_counter()
    env.rollout(steps, policy, tensordict=start_state, auto_reset=False, break_when_any_done=False)
    return time.perf_counter() - start


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="fewer sizes and steps")
    parser.add_argument("--no-compile", action="store_true", help="skip the torch.compile'd dense runs")
    parser.add_argument("--big", action="store_true", help="also step one flock of 100,000 agents")
    args = parser.parse_args()

    print(f"torch {torch.__version__}, threads={torch.get_num_threads()}, numpy {np.__version__}")
    print("agent-steps/s = flocks x agents x steps / wall time; numpy runs one flock at a time")
    sizes = [(1, 100), (16, 100), (64, 100), (1, 1000), (16, 1000), (64, 1000), (1, 10000), (16, 10000), (64, 10000)]
    if args.quick:
        sizes = [(1, 100), (64, 100), (1, 1000), (1, 10000)]
    print(f"{'B':>3} {'N':>6} {'numpy':>12} {'dense':>12} {'compiled':>12} {'cell list':>12}   best/numpy")
    for B, N in sizes:
        steps = max(5, min(200, int(4e6 / (B * N))))
        runs = {}
        numpy_fits = B * N * N <= 16 * 1000 * 1000
        if numpy_fits:
            env = FlockingEnv(
                num_envs=B, n_agents=N, aggregation=Aggregation(K=K), max_steps=10**9, seed=0, neighbours="dense"
            )
            np_steps = max(2, steps // 4) if N >= 1000 else steps
            runs["numpy"] = B * N * np_steps / time_numpy(env, np_steps)
            runs["dense"] = B * N * steps / time_flockrl(env, steps)
            if not args.no_compile:
                env = FlockingEnv(
                    num_envs=B,
                    n_agents=N,
                    aggregation=Aggregation(K=K),
                    max_steps=10**9,
                    seed=0,
                    neighbours="dense",
                    compile=True,
                )
                runs["compiled"] = B * N * steps / time_flockrl(env, steps)
        if N >= 1000 or B * N * N > 16 * 1000 * 1000:
            env = FlockingEnv(
                num_envs=B, n_agents=N, aggregation=Aggregation(K=K), max_steps=10**9, seed=0, neighbours="cell_list"
            )
            runs["cell list"] = B * N * steps / time_flockrl(env, steps)
        cells = " ".join(
            f"{runs[k]:12,.0f}" if k in runs else f"{'-':>12}" for k in ("numpy", "dense", "compiled", "cell list")
        )
        best = max(v for k, v in runs.items() if k != "numpy")
        ratio = f"{best / runs['numpy']:8.1f}x" if "numpy" in runs else "  (N x N too big for numpy)"
        print(f"{B:>3} {N:>6} {cells}   {ratio}", flush=True)
    if args.big:
        N = 100_000
        # The random flock's density grows as sqrt(N); at 100,000 agents its disc (N^(1/4)) is
        # denser than random hard-disc packing allows, so keep the N = 100 density instead.
        disc = (N / 100) ** 0.5 * 100**0.25
        env = FlockingEnv(
            num_envs=1, n_agents=N, aggregation=Aggregation(K=K), max_steps=10**9, seed=0, disc_radius=disc
        )
        start = time.perf_counter()
        env.reset()
        reset = time.perf_counter() - start
        steps = 20
        rate = N * steps / time_flockrl(env, steps)
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
        print(
            f"  1 {N:>6} cell list {rate:,.0f} agent-steps/s, reset {reset:.2f} s, disc radius {disc:.0f} m, "
            f"peak memory of this process {peak:.1f} GB"
        )


if __name__ == "__main__":
    main()
