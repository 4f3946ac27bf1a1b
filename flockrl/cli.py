"""The console scripts ``flockrl-train`` and ``flockrl-eval``: Hydra reads the config, a
:class:`~flockrl.build.Run` is made from it, and the app runs.

    flockrl-train                                # the paper's method at its defaults
    flockrl-train experiment=reference           # the original code's protocol
    flockrl-train -m policy.K=1,2,3,4            # one run per K under outputs/multirun/
    flockrl-eval checkpoint=outputs/runs/.../checkpoint.pt scenario=leaders scenario.v_init=2
    flockrl-eval policy=local_expert scenario.radius=2
    flockrl-train collector=offline archive=outputs/runs/.../archive.mcap   # from archived data alone

Bad input ends an app with a one-line ``flockrl: error: ...`` (or Hydra's message, for a
wrong type or key) and exit status 2; so does an option of the other app, or one no app has
(``+foo=1``). The heavy modules (torch, TorchRL) are imported only once the config has been read.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf

from flockrl.config import register_configs, unknown_keys
from flockrl.errors import BadInput

#: Options only the other app reads: set for this one, they would be silently ignored.
OTHER_APP = {
    "train": ("checkpoint",),
    "evaluate": ("trainer", "collector", "archive"),
}
APP_NAMES = {"train": "flockrl-train", "evaluate": "flockrl-eval"}


def _check_options(cfg: DictConfig, task: str, overrides: list[str]) -> None:
    """Refuse keys no schema has and options of the other app: both would be ignored."""
    unknown = unknown_keys(cfg)
    if unknown:
        key = unknown[0]
        raise BadInput(
            f"{key}={OmegaConf.select(cfg, key)!r} is not allowed: there is no option {key} (flockrl-train --help "
            "lists them)"
        )
    for override in overrides:
        key, _, value = override.partition("=")
        node = OmegaConf.select(cfg, key, default=None, throw_on_missing=False)
        if isinstance(node, bool) and value.lower() not in ("true", "false"):  # OmegaConf reads 2 as true
            raise BadInput(f"{override} is not allowed: expected {key}=true or {key}=false")
        group = key.split(".", 1)[0].split("@", 1)[0]
        if group in OTHER_APP[task] and value != "null":
            other = APP_NAMES["train" if task == "evaluate" else "evaluate"]
            raise BadInput(f"{override} is not allowed: {key} is an option of {other}, which {APP_NAMES[task]} ignores")


def _run(cfg: DictConfig, task: str):
    """The typed config of this job as a Run."""
    hydra_cfg = HydraConfig.get()
    overrides = [o.lstrip("+~") for o in hydra_cfg.overrides.task]
    _check_options(cfg, task, overrides)

    from flockrl.build import Run

    asked = frozenset(o.split("=", 1)[0].split(".", 1)[1] for o in overrides if o.startswith("policy."))
    jobs = OmegaConf.select(hydra_cfg, "launcher.n_jobs", default=None)
    if jobs is not None and jobs < 1:  # joblib's -1: as many jobs as cores
        jobs = os.cpu_count()
    return Run(OmegaConf.to_object(cfg), Path(hydra_cfg.runtime.output_dir), asked, jobs)


def _app(task: str, started: list):
    def main(cfg: DictConfig):
        started.append(task)
        try:
            run = _run(cfg, task)
            if task == "train":
                from flockrl.training import train

                return train(run)
            from flockrl.build import evaluate_checkpoint

            return evaluate_checkpoint(run)
        except BadInput as err:
            print(f"flockrl: error: {err}", file=sys.stderr)
            sys.exit(2)
        except KeyboardInterrupt:
            print("flockrl: interrupted", file=sys.stderr)
            sys.exit(130)
        except MemoryError:
            print(
                "flockrl: error: out of memory: make the run smaller (scenario.n_agents, collector.num_envs, "
                "trainer.buffer_capacity, eval.episodes)",
                file=sys.stderr,
            )
            sys.exit(2)

    main.__name__ = task
    return hydra.main(config_path="pkg://flockrl_conf", config_name="config", version_base="1.3")(main)


def _main(task: str) -> None:
    register_configs()
    started = []
    try:
        _app(task, started)()
    except SystemExit as stop:
        # Hydra reports a config it cannot compose (a wrong type or key, a bad override) and exits
        # with 1 before any job starts: that is bad input too.
        if stop.code == 1 and not started:
            raise SystemExit(2) from None
        raise


def train() -> None:
    """Console script ``flockrl-train``: DAgger (or offline) training, then the evaluation."""
    _main("train")


def evaluate() -> None:
    """Console script ``flockrl-eval``: a checkpoint or an expert against the baselines."""
    _main("evaluate")
