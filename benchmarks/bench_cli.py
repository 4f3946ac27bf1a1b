"""How long the apps take to read their config: ``--help`` of both apps and one tab-completion
query, with the scenario plugins' schema cache cold (empty: every plugin is imported, torch with
it, and the cache is written) and warm (the cache is read; no plugin, no torch).

    python benchmarks/bench_cli.py                     # 5 rounds, this venv's console scripts
    python benchmarks/bench_cli.py --rounds 9
    python benchmarks/bench_cli.py --bin OLD/.venv/bin --bin .venv/bin   # two installs, A/B

Each round runs every command of every install cold, then warm, alternated, each in a fresh
process (cold with an empty cache directory); ``import torch`` alone is timed in the same rounds
for scale. Prints the minimum and median wall seconds, the cores and the load average (the
machine may be shared). An install without the cache (before it existed) is slow both times.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

COMMANDS = {
    "flockrl-train --help": (["flockrl-train", "--help"], {}),
    "flockrl-eval --help": (["flockrl-eval", "--help"], {}),
    "tab completion (scenario.n<TAB>)": (
        ["flockrl-train", "-sc", "query=bash"],
        {"COMP_LINE": "flockrl-train scenario.n"},
    ),
}


def wall(command: list[str], env: dict) -> float:
    start = time.perf_counter()
    subprocess.run(command, env={**os.environ, **env}, check=True, stdout=subprocess.DEVNULL)
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--bin", type=Path, action="append", help="where an install's console scripts are")
    args = parser.parse_args()
    bins = args.bin or [Path(sys.executable).parent]
    times: dict[tuple[Path, str, str], list[float]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for round_ in range(args.rounds):
            for i, bin_ in enumerate(bins):
                imported = wall([str(bin_ / "python"), "-c", "import torch"], {})
                times.setdefault((bin_, "python -c 'import torch'", "-"), []).append(imported)
                for name, (command, env) in COMMANDS.items():
                    cache = {"FLOCKRL_CACHE_DIR": f"{tmp}/{round_}-{i}-{name}"}  # empty: this command's cold start
                    command = [str(bin_ / command[0]), *command[1:]]
                    for state in ("cold", "warm"):
                        times.setdefault((bin_, name, state), []).append(wall(command, env | cache))
    load = ", ".join(f"{x:.1f}" for x in os.getloadavg())
    print(f"{args.rounds} rounds, {os.cpu_count()} cores, load average {load}")
    print(f"| {'install':<24} | {'command':<34} | cache | min s | median s |")
    print(f"|{'-' * 26}|{'-' * 36}|-------|-------|----------|")
    for (bin_, name, state), t in times.items():
        where = str(bin_)[-24:]
        print(f"| {where:<24} | {name:<34} | {state:<5} | {min(t):5.2f} | {statistics.median(t):8.2f} |")


if __name__ == "__main__":
    main()
