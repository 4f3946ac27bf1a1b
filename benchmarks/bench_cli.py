"""How long the apps take to read their config: ``--help`` of both apps and one tab-completion
query, with the scenario plugins' schema cache cold (empty: every plugin is imported, torch with
it, and the cache is written) and warm (the cache is read; no plugin, no torch).

    python benchmarks/bench_cli.py                     # 5 rounds
    python benchmarks/bench_cli.py --rounds 9
    python benchmarks/bench_cli.py --bin OTHER/.venv/bin   # another install's console scripts

Each round runs every command cold, then warm, alternated, each in a fresh process with its own
cache directory; ``import torch`` alone is timed in the same rounds for scale. Prints the
minimum and median wall seconds, the cores and the load average (the machine may be shared).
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
    parser.add_argument("--bin", type=Path, default=Path(sys.executable).parent, help="where the console scripts are")
    args = parser.parse_args()
    times: dict[tuple[str, str], list[float]] = {}
    torch_import = []
    with tempfile.TemporaryDirectory() as tmp:
        for round_ in range(args.rounds):
            torch_import.append(wall([str(args.bin / "python"), "-c", "import torch"], {}))
            for name, (command, env) in COMMANDS.items():
                cache = {"FLOCKRL_CACHE_DIR": f"{tmp}/{round_}-{name}"}  # empty: this command's cold start
                command = [str(args.bin / command[0]), *command[1:]]
                for state in ("cold", "warm"):
                    times.setdefault((name, state), []).append(wall(command, env | cache))
    load = ", ".join(f"{x:.1f}" for x in os.getloadavg())
    print(f"{args.bin}: {args.rounds} rounds, {os.cpu_count()} cores, load average {load}")
    print(f"| {'command':<34} | cache | min s | median s |")
    print(f"|{'-' * 36}|-------|-------|----------|")
    rows = [(name, state, t) for (name, state), t in times.items()] + [("python -c 'import torch'", "-", torch_import)]
    for name, state, t in rows:
        print(f"| {name:<34} | {state:<5} | {min(t):5.2f} | {statistics.median(t):8.2f} |")


if __name__ == "__main__":
    main()
