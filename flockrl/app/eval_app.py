"""flockrl-eval, top to bottom: a checkpoint's protocol for its config (:func:`configure`), then in
the run directory the controller under test (the GNN of a checkpoint, or an expert) and the
baselines on the same test flocks (:func:`main`).

A directory that holds this evaluation finished has nothing left to do; one stopped before it
finished evaluates again (its archive in a new segment); one that holds another run is refused.
"""

from __future__ import annotations

import sys
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from flockrl.app import rundir
from flockrl.app.config.command_line import APP_NAMES
from flockrl.app.config.comparison import differences, listing
from flockrl.app.factory import Run
from flockrl.app.machine import memory
from flockrl.app.machine.signals import Stop, StopSignals
from flockrl.app.results import final_test, loggers, protocol
from flockrl.app.rundir import checkpoint, trained
from flockrl.errors import BadInput
from flockrl.learn.experts import EXPERTS

#: What an evaluation's results do not depend on: a finished one with other values of these is done.
IGNORES = (
    "trainer",
    "collector",
    "algorithm",
    "archive",
    "record",
    "logger",
    "env",
    "device",
    "threads",
    "eval.snapshot_steps",
)


def configure(cfg: DictConfig, config_name: str, overrides: list[str], asked_policy: frozenset[str]):
    """The config of an evaluation of ``cfg.checkpoint``: the checkpoint's protocol, with what the
    command line asked for on top (see :mod:`flockrl.app.results.protocol`); and the checkpoint, read."""
    from omegaconf.errors import OmegaConfBaseException

    from flockrl.app.config.command_line import compose_app

    path = trained.resolve(cfg.checkpoint, cfg.policy, asked_policy)
    data = checkpoint.load(path)
    composed = OmegaConf.to_container(cfg, resolve=True)
    defaults = OmegaConf.to_container(compose_app(config_name), resolve=True)
    asked = protocol.asked(composed, defaults, [o.split("=", 1)[0] for o in overrides])
    updates = protocol.from_checkpoint(composed, data["config"], asked)
    try:
        cfg = OmegaConf.merge(cfg, updates)
    except OmegaConfBaseException as err:  # a checkpoint of an older flockrl, whose options differ
        reason = str(err).splitlines()[0]
        raise BadInput(f"checkpoint={str(path)!r}: its config does not fit this flockrl's ({reason})") from None
    return cfg, (path, data)


def main(run: Run) -> dict:
    with rundir.lock(run.out), StopSignals():
        held = rundir.outputs(run.out)  # before this run's manifest: an interrupted evaluation's files
        if start(run.out, run.config_dict()):
            print(f"flockrl: {run.out} holds this evaluation ({rundir.RESULTS}): nothing to do")
            return rundir.read_results(run.out)
        name, policy = controller(run)
        if run.checkpoint is not None:
            print(f"flockrl: evaluating {run.checkpoint[0]} on {protocol.describe(final_test.protocol_of(run))}")
        memory.check_run(run, "eval", policy.aggregation.K)  # a size that cannot fit fails here, not in the OOM killer
        try:
            with (
                run.archive(policy.aggregation, continuing=bool(held)) as archive,
                run.tracking() as tracker,
                run.viewer() as view,
            ):
                summary = final_test.score(run, name, policy, archive, view)
                loggers.log_evaluation(tracker, summary, step=0)
                return summary
        except Stop as stopped:
            print(f"flockrl: stopped by {stopped.args[0]}; run the same command again to evaluate", file=sys.stderr)
            raise SystemExit(128 + stopped.signum) from None


def start(directory: Path, config: dict, app: str = "evaluate", result: str = rundir.RESULTS) -> bool:
    """Decide how flockrl-eval (or ``app``, another that writes its ``result`` once: flockrl-export,
    flockrl-fly) starts in ``directory``: True if that is done already (an interrupted one is redone)."""
    manifest, _ = rundir.look(directory, app)
    if manifest is None:
        rundir.write_manifest(directory, app, config)
        return False
    diffs = differences(manifest["config"], config)
    diffs = {k: v for k, v in diffs.items() if not any(k == p or k.startswith(p + ".") for p in IGNORES)}
    if diffs:
        raise BadInput(
            f"hydra.run.dir={str(directory)!r} holds a {APP_NAMES[app]} run with another config ({listing(diffs)}): "
            "give another hydra.run.dir"
        )
    return (directory / result).is_file()


def controller(run: Run) -> tuple[str, object]:
    """The controller under test: an expert, or the GNN of the run's checkpoint."""
    p = run.cfg.policy
    if p.name != "gnn":
        return p.name, EXPERTS[p.name]()
    if run.checkpoint is None:
        raise BadInput(
            "policy=gnn needs checkpoint=PATH (a checkpoint.pt written by flockrl-train), "
            "or evaluate an expert with policy=global_expert or policy=local_expert"
        )
    path, data = run.checkpoint
    trained.check_architecture(data["policy"]["arch"], p, path, run.asked)
    return "gnn", trained.policy_from(data, path).to(run.cfg.device)
