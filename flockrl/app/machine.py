"""The machine a run takes: a device it has, what a collector backend needs installed, torch's
threads (:mod:`flockrl.app.threads`' policy, or cores / jobs beside other jobs) and the seed."""

from __future__ import annotations

import importlib.util
import logging

import torch

from flockrl.app import threads
from flockrl.app.config import AppConfig
from flockrl.errors import BadInput, require


def check(cfg: AppConfig) -> None:
    """That the machine can run ``cfg``: its device, and the packages its options need."""
    check_device(cfg.device)
    if getattr(cfg.collector, "backend", None) == "ray" and importlib.util.find_spec("ray") is None:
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
    """``device`` names a device this machine has."""
    try:
        device = torch.device(name)
    except (RuntimeError, ValueError):
        device = None
    require(
        device is not None and device.type in ("cpu", "cuda", "mps"), "device", name, "cpu, cuda or cuda:N (or mps)"
    )
    if device.type == "cuda":
        n = torch.cuda.device_count() if torch.cuda.is_available() else 0
        allowed = f"cuda or cuda:0..cuda:{n - 1} (this machine has {n} CUDA devices)" if n else "cpu: no CUDA here"
        require(n > 0 and (device.index is None or device.index < n), "device", name, allowed)
    if device.type == "mps":
        require(torch.backends.mps.is_available(), "device", name, "cpu: no MPS here")
