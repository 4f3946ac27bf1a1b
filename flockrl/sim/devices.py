"""Torch devices, by name or object, checked before anything is put on them: one this machine has."""

from __future__ import annotations

import torch

from flockrl.errors import require


def device(name, option: str = "device") -> torch.device:
    """The torch device ``name`` names (``cpu``, ``cuda``, ``cuda:1``, ``mps`` or a ``torch.device``),
    where this machine has it; else the error every bad parameter gets, naming ``option``."""
    try:
        found = name if isinstance(name, torch.device) else torch.device(name) if isinstance(name, str) else None
    except (RuntimeError, ValueError, TypeError):
        found = None
    require(found is not None and found.type in ("cpu", "cuda", "mps"), option, name, "cpu, cuda or cuda:N (or mps)")
    if found.type == "cuda":
        n = torch.cuda.device_count() if torch.cuda.is_available() else 0
        allowed = f"cuda or cuda:0..cuda:{n - 1} (this machine has {n} CUDA devices)" if n else "cpu: no CUDA here"
        require(n > 0 and (found.index is None or found.index < n), option, name, allowed)
    if found.type == "mps":
        require(torch.backends.mps.is_available(), option, name, "cpu: no MPS here")
    return found
