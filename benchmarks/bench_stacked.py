"""A sweep's seeds trained as one job against the same jobs side by side: the wall time of

    flockrl-train -m seed=0,1,2 hydra/launcher=stacked  experiment=reference ...
    flockrl-train -m seed=0,1,2 hydra/launcher=parallel experiment=reference ...

alternated (in turn reversed) ``--repeats`` times, on a quiet machine and, with ``--loaded``, beside
one busy process (``python -c "while True: pass"``, started and stopped here). Each sweep runs in a
fresh directory. Prints each launcher's wall time (median), the ratio, what the jobs' results.json
say (training seconds per job, final-test seconds per job) and the trained GNN's test cost, mean +-
std across the seeds, for both: the stacked members' costs are their own jobs' (tests/test_stacked.py).

    python benchmarks/bench_stacked.py                       # the original protocol, 3 seeds, quiet
    python benchmarks/bench_stacked.py --episodes 40 --loaded  # shorter, quiet then loaded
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
from pathlib import Path

BIN = Path(sys.executable).parent
BUSY = "while True: pass"
LAUNCHERS = ("stacked", "parallel")


def sweep(launcher: str, a, root: Path) -> dict:
    """One sweep in a fresh directory: its wall time and what its jobs' results say."""
    out = Path(tempfile.mkdtemp(prefix=f"{launcher}-", dir=root))
    command = [str(BIN / "flockrl-train"), "-m", f"seed={a.seeds}", f"hydra/launcher={launcher}"]
    command += [f"experiment={a.experiment}", f"trainer.episodes={a.episodes}", "record=off", "eval.plots=false"]
    command += [*a.overrides, f"hydra.sweep.dir={out}"]
    start = time.perf_counter()
    done = subprocess.run(command, capture_output=True, text=True)
    wall = time.perf_counter() - start
    if done.returncode:
        sys.exit(f"{' '.join(command)} failed:\n{done.stderr[-3000:]}")
    results = [json.loads(p.read_text()) for p in sorted(out.glob("*/results.json"))]
    evaluated = [sum(c["seconds"] for c in r["controllers"].values()) for r in results]
    return {
        "wall": wall,
        "train": statistics.mean(r["train_seconds"] for r in results),
        "eval": statistics.mean(evaluated),
        "costs": [r["controllers"]["gnn"]["cost_mean"] for r in results],
    }


def measure(a, root: Path) -> dict[str, list[dict]]:
    found = {launcher: [] for launcher in LAUNCHERS}
    for r in range(a.repeats):
        for launcher in LAUNCHERS if r % 2 == 0 else LAUNCHERS[::-1]:
            found[launcher].append(sweep(launcher, a, root))
            print(f"  {launcher}: {found[launcher][-1]['wall']:.1f} s", file=sys.stderr)
    return found


def report(load: str, found: dict[str, list[dict]]) -> list[str]:
    rows = []
    wall = {launcher: statistics.median(s["wall"] for s in runs) for launcher, runs in found.items()}
    for launcher, runs in found.items():
        costs = runs[0]["costs"]
        spread = statistics.stdev(costs) if len(costs) > 1 else 0.0
        ratio = wall["parallel"] / wall[launcher]
        rows.append(
            f"| {load} | {launcher} | {wall[launcher]:.1f} | {ratio:.2f}x | {runs[0]['train']:.1f} | "
            f"{runs[0]['eval']:.1f} | {statistics.mean(costs):.2f} +- {spread:.2f} |"
        )
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", default="0,1,2", help="the sweep's seeds")
    parser.add_argument("--experiment", default="reference")
    parser.add_argument("--episodes", type=int, default=400, help="trainer.episodes of every job")
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("--loaded", action="store_true", help="also beside one busy process")
    parser.add_argument("overrides", nargs="*", help="more overrides for every job, e.g. collector.num_envs=8")
    a = parser.parse_args()
    print(f"uptime: {os.popen('uptime').read().strip()}", file=sys.stderr)
    lines = [
        f"seeds {a.seeds}, experiment={a.experiment}, trainer.episodes={a.episodes} {' '.join(a.overrides)}",
        "| load | launcher | wall s | vs parallel | train s per job | final test s per job | GNN cost (seeds) |",
        "|---|---|---|---|---|---|---|",
    ]
    with tempfile.TemporaryDirectory() as root:
        lines += report("quiet", measure(a, Path(root)))
        if a.loaded:
            busy = subprocess.Popen([sys.executable, "-c", BUSY])
            try:
                lines += report("loaded", measure(a, Path(root)))
            finally:
                busy.kill()
    print("\n".join(lines))


if __name__ == "__main__":
    main()
