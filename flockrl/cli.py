"""The console scripts ``flockrl-train`` and ``flockrl-eval``: Hydra reads the config, a
:class:`~flockrl.build.Run` is made from it, and the app runs.

    flockrl-train                                # the paper's method at its defaults
    flockrl-train experiment=reference           # the original code's protocol
    flockrl-train -m policy.K=1,2,3,4            # one run per K under outputs/multirun/
    flockrl-eval checkpoint=outputs/runs/.../checkpoint.pt scenario=leaders scenario.v_init=2
    flockrl-eval policy=local_expert scenario.radius=2
    flockrl-train collector=offline archive=outputs/runs/.../archive.mcap   # from archived data alone

Bad input ends an app with a one-line ``flockrl: error: ...`` and exit status 2. The heavy
modules (torch, TorchRL) are imported only once the config has been read.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf

from flockrl.config import register_configs
from flockrl.errors import BadInput


def _run(cfg: DictConfig):
    """The typed config of this job as a Run."""
    from flockrl.build import Run

    hydra_cfg = HydraConfig.get()
    overrides = [o.lstrip("+~") for o in hydra_cfg.overrides.task]
    asked = frozenset(o.split("=", 1)[0].split(".", 1)[1] for o in overrides if o.startswith("policy."))
    jobs = OmegaConf.select(hydra_cfg, "launcher.n_jobs", default=None)
    if jobs is not None and jobs < 1:  # joblib's -1: as many jobs as cores
        jobs = os.cpu_count()
    return Run(OmegaConf.to_object(cfg), Path(hydra_cfg.runtime.output_dir), asked, jobs)


def _app(task: str):
    def main(cfg: DictConfig):
        try:
            run = _run(cfg)
            if task == "train":
                from flockrl.training import train

                return train(run)
            from flockrl.build import evaluate_checkpoint

            return evaluate_checkpoint(run)
        except BadInput as err:
            print(f"flockrl: error: {err}", file=sys.stderr)
            sys.exit(2)

    main.__name__ = task
    return hydra.main(config_path="pkg://flockrl_conf", config_name="config", version_base="1.3")(main)


def train() -> None:
    """Console script ``flockrl-train``: DAgger (or offline) training, then the evaluation."""
    register_configs()
    _app("train")()


def evaluate() -> None:
    """Console script ``flockrl-eval``: a checkpoint or an expert against the baselines."""
    register_configs()
    _app("evaluate")()
