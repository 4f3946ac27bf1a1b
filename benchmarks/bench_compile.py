"""What compiling the env's transition costs and saves on this machine: the compile plan's figures.

For each env shape of the original protocol (N = 100, K = 3, 1000-step episodes: the training
flocks, B = 8; the quick evaluations', B = 4; the final test's, B = 20) it times, in a process
of its own with an empty inductor cache and then in a second one that finds the first's cache
(what a later run on this machine finds): the eager step, the compile (the first compiled
step), and the compiled step, all as the compile plan measures them (``FlockingEnv.step_seconds``).

    python benchmarks/bench_compile.py                  # B = 8, 4 and 20 at one thread
    python benchmarks/bench_compile.py --flocks 8 --threads 2

Prints one line per shape and process (seconds; steps are medians of 20 after the first).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time


def measure(flocks: int, threads: int) -> dict:
    """One process's figures for ``flocks`` flocks (run in a fresh interpreter)."""
    import torch

    from flockrl.sim.env import FlockingEnv

    torch.set_num_threads(threads)
    env = FlockingEnv(num_envs=flocks, n_agents=100, max_steps=1000, seed=0)
    eager = statistics.median(env.step_seconds(21)[1:])
    env.compile()
    start = time.perf_counter()
    first, *rest = env.step_seconds(21, compiled=True)
    compiled = statistics.median(rest)
    assert time.perf_counter() - start >= first
    return {"eager_step_s": eager, "compile_s": first - compiled, "compiled_step_s": compiled}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--flocks", type=int, nargs="*", default=[8, 4, 20])
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--child", type=int, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child is not None:
        print(json.dumps(measure(args.child, args.threads)))
        return
    print(f"load: {os.getloadavg()[0]:.2f}, threads: {args.threads}")
    print(f"{'B':>3} {'inductor cache':>15} {'eager step':>11} {'compiled step':>14} {'compile':>9}")
    for flocks in args.flocks:
        with tempfile.TemporaryDirectory() as cache:  # empty first, then what the first process left
            for state in ("empty", "warm"):
                env = {**os.environ, "TORCHINDUCTOR_CACHE_DIR": cache}
                cmd = [sys.executable, __file__, "--child", str(flocks), "--threads", str(args.threads)]
                out = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True).stdout
                r = json.loads(out.strip().splitlines()[-1])
                eager, compiled = r["eager_step_s"] * 1e3, r["compiled_step_s"] * 1e3
                print(f"{flocks:>3} {state:>15} {eager:>8.2f} ms {compiled:>11.2f} ms {r['compile_s']:>7.1f} s")


if __name__ == "__main__":
    main()
