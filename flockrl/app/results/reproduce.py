"""flockrl-reproduce: every paper experiment, in order, with its wall time, report and figure.

    flockrl-reproduce                         # everything (hours on 2 cores), jobs stacked or side by side
    flockrl-reproduce velocity radius         # some experiments
    flockrl-reproduce collector.num_envs=8    # Hydra overrides (KEY=VALUE) go to every job that reads them
    flockrl-reproduce --report-only           # redo the reports and the summary from finished runs

Each experiment is one Hydra multirun of a preset in ``conf/experiment/`` (the command is printed
and recorded); ``--launcher auto`` (the default) trains a sweep whose jobs stack as stacked groups
(``hydra/launcher=stacked``: the velocity sweep's initial speeds, the network sweep's layers) and
runs the others' jobs side by side (``parallel``). Its runs land in ``outputs/experiments/<name>/``,
its report (``report.md``, ``report.csv``, ``report.png``) beside them, and
``outputs/experiments/summary.md`` gathers every table, figure, command and wall time.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from flockrl.app.config.command_line import is_read, typed
from flockrl.app.results.report import report
from flockrl.errors import BadInput
from flockrl.files import writable

ROOT = Path("outputs/experiments")


@dataclass(frozen=True)
class Experiment:
    name: str
    app: str  # flockrl-train or flockrl-eval
    x: str  # the swept parameter on the figure's x axis
    title: str
    stack: tuple[str, ...] = ()  # swept keys whose jobs train as stacked groups (hydra/launcher=stacked)


EXPERIMENTS = [
    Experiment("baseline", "flockrl-train", "policy.K", "Baseline: random flock, N = 100, R = 1, v_init = 3"),
    Experiment(
        "velocity",
        "flockrl-train",
        "scenario.v_init",
        "Fig. 3a: cost against the initial velocity",
        ("scenario.v_init",),
    ),
    Experiment("radius", "flockrl-train", "scenario.radius", "Fig. 3b: cost against the communication radius"),
    Experiment("agents", "flockrl-train", "scenario.n_agents", "Fig. 3c: cost against the flock size"),
    Experiment(
        "network", "flockrl-train", "policy.hidden", "Fig. 3d: cost against the network (K = 3)", ("policy.hidden",)
    ),
    Experiment("transfer_leaders", "flockrl-eval", "scenario.v_init", "Fig. 4a: transfer to two leaders"),
    Experiment("transfer_grid", "flockrl-eval", "scenario.n_agents", "Fig. 4b: transfer to the radial grid"),
    Experiment(
        "quadrotor",
        "flockrl-train",
        "policy.K",
        "Fig. 5: trained on the point mass or the quadrotor, tested on the quadrotor",
    ),
    Experiment("comms_loss", "flockrl-eval", "comms.loss", "Message loss (trained on the ideal channel)"),
    Experiment("comms_delay", "flockrl-eval", "comms.delay", "Message delay (trained on the ideal channel)"),
    Experiment("lossy_trained", "flockrl-train", "policy.K", "K = 1..4 trained under 30% message loss"),
]
VARIANTS = {  # the comms sweeps again, on the models trained under loss
    "comms_loss_lossy_trained": ("comms_loss", "Message loss (trained under 30% loss)"),
    "comms_delay_lossy_trained": ("comms_delay", "Message delay (trained under 30% loss)"),
}


def command(name: str, launcher: str | None, overrides: list[str] = ()) -> list[str]:
    """The multirun of experiment ``name``, run by ``launcher`` (a hydra/launcher preset; ``auto``:
    ``stacked`` where the experiment's jobs stack, else ``parallel``), with the extra Hydra
    ``overrides`` its app reads: options the app does not read (``trainer.*`` and ``collector.*``
    for an evaluation, ``checkpoint`` for a training) are left out, as the app would refuse them."""
    experiment = next((e for e in EXPERIMENTS if e.name == name), None)
    app = "flockrl-eval" if name in VARIANTS else experiment.app
    task = "evaluate" if app == "flockrl-eval" else "train"
    launch = [f"hydra/launcher={launcher}"] if launcher not in ("", "auto") else []
    if launcher == "auto":
        stack = experiment.stack if experiment is not None else ()
        launch = [f"hydra/launcher={'stacked' if stack else 'parallel'}"]
        launch += [f"hydra.launcher.stack=[seed,{','.join(stack)}]"] if stack else []
    launch += [o for o in overrides if all(is_read(task, key, value) for key, value in typed([o]))]
    if name in VARIANTS:
        preset = VARIANTS[name][0]
        return [
            "flockrl-eval",
            "-m",
            f"experiment={preset}",
            *launch,
            f"checkpoint={ROOT / 'lossy_trained'}",
            f"hydra.sweep.dir={ROOT / name}",
        ]
    return [app, "-m", f"experiment={name}", *launch]


def run(command: list[str], log: Path) -> float:
    print("$", " ".join(command), flush=True)
    start = time.perf_counter()
    with open(log, "w") as out:
        proc = subprocess.run(
            [str(Path(sys.executable).parent / command[0]), *command[1:]], stdout=out, stderr=subprocess.STDOUT
        )
    if proc.returncode:
        raise SystemExit(f"flockrl-reproduce: {' '.join(command)} failed (exit {proc.returncode}); see {log}")
    return time.perf_counter() - start


def main(argv: list[str] | None = None) -> None:
    names = [e.name for e in EXPERIMENTS] + list(VARIANTS)
    parser = argparse.ArgumentParser(
        prog="flockrl-reproduce", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "experiments",
        nargs="*",
        metavar="NAME|KEY=VALUE",
        help=f"which experiments (default all): {', '.join(names)}; KEY=VALUE: a Hydra override for every job",
    )
    parser.add_argument(
        "--launcher",
        default="auto",
        help="hydra/launcher preset ('' for one job at a time; auto: stacked where jobs stack, else parallel)",
    )
    parser.add_argument("--report-only", action="store_true", help="only redo the reports and the summary")
    args = parser.parse_intermixed_args(argv)  # names, overrides and options in any order
    overrides = [a for a in args.experiments if "=" in a]
    chosen = [a for a in args.experiments if "=" not in a]
    unknown = sorted(set(chosen) - set(names))
    if unknown:
        parser.error(f"unknown experiment(s) {unknown}; choose from {names}")
    chosen = chosen or names
    try:
        writable(ROOT, "the output folder", folder=True)  # before any experiment runs
    except BadInput as err:
        print(f"flockrl-reproduce: error: {err}", file=sys.stderr)
        sys.exit(2)
    timings_file = ROOT / "timings.json"
    timings = json.loads(timings_file.read_text()) if timings_file.is_file() else {}
    by_name = {e.name: e for e in EXPERIMENTS}
    for name in [] if args.report_only else chosen:
        argv_ = command(name, args.launcher, overrides)
        seconds = run(argv_, ROOT / f"{name}.log")
        timings[name] = {"command": " ".join(argv_), "seconds": seconds}
        timings_file.write_text(json.dumps(timings, indent=1))
    summary = ["# flockrl: the paper's experiments", ""]
    for name in names:
        directory = ROOT / name
        if not directory.is_dir():
            continue
        exp = by_name.get(name) or by_name[VARIANTS[name][0]]
        title = VARIANTS[name][1] if name in VARIANTS else exp.title
        report(directory, exp.x, title)
        t = timings.get(name, {})
        summary += [
            f"## {title}",
            "",
            f"`{t.get('command', '?')}`: {t.get('seconds', float('nan')) / 60:.1f} min",
            "",
            (directory / "report.md").read_text(),
            f"![{name}]({name}/report.png)",
            "",
        ]
    (ROOT / "summary.md").write_text("\n".join(summary))
    print(f"wrote {ROOT / 'summary.md'}")


if __name__ == "__main__":
    main()
