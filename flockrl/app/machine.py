"""The machine a run takes: a device it has, what a collector backend needs installed, torch's
threads (:mod:`flockrl.app.threads`' policy, or cores / jobs beside other jobs) and the seed."""

from __future__ import annotations

import importlib.util
import logging

import torch

from flockrl.app import threads
from flockrl.app.config import AppConfig
from flockrl.errors import BadInput
from flockrl.sim.devices import device


def setup(cfg: AppConfig, jobs: int | None) -> None:
    """Check that the machine can run ``cfg``, then set torch's threads and seed."""
    check_device(cfg.device)
    if getattr(cfg.collector, "backend", None) == "ray" and importlib.util.find_spec("ray") is None:
        raise BadInput("collector.backend='ray' needs Ray, which is not installed: pip install 'flockrl[ray]'")
    logging.getLogger("torchrl").setLevel(logging.WARNING)
    count = cfg.threads
    if count is None and jobs:  # jobs run side by side under a parallel launcher: share the cores
        count = max(1, threads.cores() // jobs)
    threads.configure(count)
    torch.manual_seed(cfg.seed)


def check_device(name: str) -> None:
    """``device`` names a device this machine has (the library's own check: flockrl.sim.devices)."""
    device(name, "device")
