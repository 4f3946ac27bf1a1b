"""The machine a run takes: a device it has, what a collector backend needs installed, torch's
threads (:mod:`flockrl.app.machine.threads`' policy, or cores / jobs beside other jobs) and the seed."""

from __future__ import annotations

import importlib.util
import logging

import torch

from flockrl.app.config import AppConfig
from flockrl.app.machine import threads
from flockrl.errors import BadInput
from flockrl.sim.devices import device


def check(cfg: AppConfig) -> None:
    """That the machine can run ``cfg``: its device, and the packages its options need."""
    check_device(cfg.device)
    if getattr(getattr(cfg, "collector", None), "backend", None) == "ray" and importlib.util.find_spec("ray") is None:
        raise BadInput("collector.backend='ray' needs Ray, which is not installed: pip install 'flockrl[ray]'")
    if cfg.viewer.name == "foxglove" and importlib.util.find_spec("foxglove") is None:
        raise BadInput("viewer=foxglove needs foxglove-sdk, which is not installed: pip install 'flockrl[fly]'")


def setup(cfg: AppConfig, jobs: int | None) -> None:
    """Torch's threads (``threads``, or cores / ``jobs`` beside other jobs, or the policy) and seed."""
    logging.getLogger("torchrl").setLevel(logging.WARNING)
    count = cfg.threads
    if count is None and jobs:  # jobs run side by side under a parallel launcher: share the cores
        count = max(1, threads.cores() // jobs)
    threads.configure(count)
    torch.manual_seed(cfg.seed)


def check_device(name: str) -> None:
    """``device`` names a device this machine has (the library's own check: flockrl.sim.devices)."""
    device(name, "device")
