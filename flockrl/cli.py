"""The console scripts ``flockrl-train`` and ``flockrl-eval``: Hydra reads the config, a
:class:`~flockrl.build.Run` is made from it, and the app runs.

    flockrl-train                                # the paper's method at its defaults
    flockrl-train experiment=reference           # the original code's protocol
    flockrl-train -m policy.K=1,2,3,4            # one run per K under outputs/multirun/
    flockrl-eval checkpoint=outputs/runs/.../checkpoint.pt scenario=leaders scenario.v_init=2
    flockrl-eval policy=local_expert scenario.radius=2
    flockrl-train collector=offline archive=outputs/runs/.../archive.mcap   # from archived data alone

Bad input ends an app with a one-line ``flockrl: error: ...`` and exit status 2. The heavy
modules (torch, TorchRL) are imported only once the config has been read; a command that only
reads the config (--help, --cfg, --info, tab completion) imports none of them, taking the
scenario plugins' config schemas from their cache (flockrl.plugins).
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import hydra
from hydra._internal.utils import get_args_parser
from hydra.core.config_store import ConfigStore
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf

from flockrl.config import register_configs
from flockrl.errors import BadInput

# Hydra 1.3 deep-copies its config repository, and with it the ConfigStore singleton and every
# node stored there, for each config group it lists: about 85 copies for one --help, twice the
# time of everything else. The deep copy of a singleton is the singleton itself (which is what
# Hydra's upstream fix, reading ConfigStore.instance() on each use, amounts to); ConfigStore.load
# still copies each node it hands out.
ConfigStore.__deepcopy__ = lambda self, memo: self


def _run(cfg: DictConfig):
    """The typed config of this job as a Run."""
    from flockrl import loggers

    loggers.check(cfg.logger)  # a tracker that cannot be had fails before the run's modules load
    from flockrl.build import Run

    hydra_cfg = HydraConfig.get()
    overrides = [o.lstrip("+~") for o in hydra_cfg.overrides.task]
    asked = frozenset(o.split("=", 1)[0].split(".", 1)[1] for o in overrides if o.startswith("policy."))
    jobs = OmegaConf.select(hydra_cfg, "launcher.n_jobs", default=None)
    if jobs is not None and jobs < 1:  # joblib's -1: as many jobs as cores
        jobs = os.cpu_count()
    return Run(OmegaConf.to_object(cfg), Path(hydra_cfg.runtime.output_dir), asked, jobs)


def _app(task: str, config_name: str) -> None:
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
    register_configs(cached=_reads_config_only(sys.argv[1:]))
    try:
        hydra.main(config_path="pkg://flockrl_conf", config_name=config_name, version_base="1.3")(main)()
    except BrokenPipeError:  # `flockrl-train --help | head`: the reader has gone, nothing is wrong
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        sys.exit(1)


def _reads_config_only(argv: list[str]) -> bool:
    """Whether Hydra only reads the config for these arguments (--help, --hydra-help, --cfg,
    --info, --shell-completion), as Hydra's own argument parser reads them."""

    def refuse(message: str):
        raise ValueError(message)

    parser = get_args_parser()
    parser.error = refuse  # bad arguments: Hydra says so itself, after a full registration
    try:
        args, _ = parser.parse_known_args(argv)
    except ValueError:
        return False
    return bool(args.help or args.hydra_help or args.cfg or args.info or args.shell_completion)


def train() -> None:
    """Console script ``flockrl-train``: DAgger (or offline) training, then the evaluation."""
    _app("train", "train")


def evaluate() -> None:
    """Console script ``flockrl-eval``: a checkpoint or an expert against the baselines."""
    _app("evaluate", "eval")
