"""Experiment tracking, ``logger=csv|tensorboard|wandb|mlflow``, through TorchRL's loggers
(``torchrl.record.loggers``), configured as in BenchMARL: ``logger=wandb logger.project=swarms``.

A tracker records the run's resolved config (as hyperparameters, flattened to ``group.key``),
every training round's metrics.jsonl figures as ``train/<figure>`` at step = the episode, and
each evaluated controller's results.json figures (cost mean and std, seconds) as
``eval/<controller>/<figure>`` at step = the episodes trained (0 for flockrl-eval).

Where they go: csv: ``<run dir>/csv/scalars/<name>.csv``; tensorboard: ``<run dir>/tensorboard``;
wandb: the W&B project (and ``<run dir>/wandb``); mlflow: its tracking store. The trackers'
packages are optional extras: ``pip install 'flockrl[tensorboard]'`` (or ``[wandb]``, ``[mlflow]``).
"""

from __future__ import annotations

import contextlib
import importlib.util
import logging
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from flockrl.errors import BadInput, require
from flockrl.options import LOGGERS

log = logging.getLogger(__name__)
PACKAGES = {"tensorboard": "tensorboard", "wandb": "wandb", "mlflow": "mlflow"}  # logger -> the package it needs


@contextlib.contextmanager
def tracker(cfg, out: Path, config: dict) -> Iterator[Any]:
    """The TorchRL logger of ``cfg`` (``logger.*``; None for none), closed however the run ends."""
    logger = make(cfg, out, config)
    try:
        yield logger
    finally:
        if logger is not None:
            logger.shutdown()


def check(cfg) -> None:
    """That the tracker of ``cfg`` can be had (its name is known, its package installed); cheap,
    so that the apps say so before anything heavy loads."""
    require(cfg.name in LOGGERS, "logger.name", cfg.name, f"one of {LOGGERS}")
    package = PACKAGES.get(cfg.name)
    if package is not None and importlib.util.find_spec(package) is None:
        raise BadInput(f"logger={cfg.name} needs the {package} package: pip install 'flockrl[{cfg.name}]'")


def make(cfg, out: Path, config: dict):
    """A TorchRL logger for the run in ``out`` with the resolved ``config``, its hyperparameters
    logged; None for ``logger=none``."""
    check(cfg)
    if cfg.name == "none":
        return None
    from torchrl.record.loggers import CSVLogger, MLFlowLogger, TensorboardLogger, WandbLogger

    name = getattr(cfg, "experiment", None) or "/".join(out.parts[-2:])
    if cfg.name == "csv":
        logger, where = CSVLogger(exp_name="csv", log_dir=str(out)), out / "csv"
    elif cfg.name == "tensorboard":
        logger, where = TensorboardLogger(exp_name="tensorboard", log_dir=str(out)), out / "tensorboard"
    elif cfg.name == "wandb":
        logger = WandbLogger(
            exp_name=name,
            offline=cfg.offline,
            save_dir=str(out),
            project=cfg.project,
            entity=cfg.entity,
            group=cfg.group,
            tags=list(cfg.tags) or None,
        )
        where = f"project {cfg.project}, run {name}" + (f" (offline, in {out / 'wandb'})" if cfg.offline else "")
    else:
        import mlflow

        uri = cfg.tracking_uri or mlflow.get_tracking_uri()
        logger = MLFlowLogger(exp_name=cfg.project, tracking_uri=uri)
        mlflow.set_tag("mlflow.runName", name)  # TorchRL names the MLflow experiment, not the run
        where = f"{uri}, experiment {cfg.project}, run {name}"
    logger.log_hparams(hyperparameters(config))
    log.info("logger=%s: %s", cfg.name, where)
    return logger


def log_round(logger, row: dict) -> None:
    """One training round's metrics.jsonl line, at step = its episode."""
    if logger is not None:
        logger.log_metrics({f"train/{k}": v for k, v in row.items() if k != "episode"}, step=row["episode"])


def log_evaluation(logger, summary: dict, step: int) -> None:
    """Each controller's figures of results.json (``summary``): cost mean and std, seconds."""
    if logger is None:
        return
    figures = {
        f"eval/{controller}/{k}": v
        for controller, result in summary["controllers"].items()
        for k, v in result.items()
        if isinstance(v, (int, float))
    }
    logger.log_metrics(figures, step=step)


def hyperparameters(config: dict, prefix: str = "") -> dict[str, Any]:
    """``config`` flattened to ``group.key`` -> a number, bool or string (lists and nulls as text),
    which every tracker takes."""
    flat = {}
    for key, value in config.items():
        if isinstance(value, dict):
            flat |= hyperparameters(value, f"{prefix}{key}.")
        else:
            flat[f"{prefix}{key}"] = value if isinstance(value, (int, float, str, bool)) else str(value)
    return flat
