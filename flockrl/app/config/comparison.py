"""How two resolved configs differ (a run continued, a checkpoint evaluated elsewhere): the
options as flat keys (:func:`flatten`), the keys whose values differ (:func:`differences`, the
options added since a run was written counted at the value that means what it did) and the
differences said in one line (:func:`listing`). Torch-free.
"""

from __future__ import annotations

from typing import Any


def flatten(config: dict, prefix: str = "") -> dict[str, Any]:
    """``{"trainer": {"lr": 1e-3}}`` as ``{"trainer.lr": 1e-3}`` (lists and empty dicts stay values)."""
    flat = {}
    for key, value in config.items():
        if isinstance(value, dict) and value:
            flat |= flatten(value, f"{prefix}{key}.")
        else:
            flat[f"{prefix}{key}"] = value
    return flat


#: Options added since runs were first written, with the value that means what the runs did
#: before: a run written without one continues when it has that value.
ADDED_OPTIONS = {
    "trainer.loss": "mse",
    "trainer.huber_delta": 1.0,
    "trainer.clip_prediction": False,
    "trainer.lr_schedule": "constant",
    "trainer.lr_final": 0.0,
    "eval.validation_episodes": 0,
    "eval.validation_seed": 777,
    "algorithm.name": "dagger",
    "comms.message_dtype": "float32",
}


def differences(old: dict, new: dict) -> dict[str, tuple[Any, Any]]:
    """The keys whose values differ between two resolved configs: ``key -> (old, new)``. A section
    ``new`` does not have (one an older flockrl gave every app: ``export`` in a training run's
    config) is no difference."""
    a, b = flatten(old), flatten(new)
    sections = {k.split(".", 1)[0] for k in b}
    a = {k: v for k, v in ADDED_OPTIONS.items() if k in b} | {
        k: v for k, v in a.items() if k.split(".", 1)[0] in sections
    }
    missing = object()
    return {k: (a.get(k, missing), b.get(k, missing)) for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)}


def listing(diffs: dict) -> str:
    def show(value):
        return "(none)" if not isinstance(value, (str, int, float, list, bool, type(None))) else repr(value)

    return ", ".join(f"{k}: {show(old)} -> {show(new)}" for k, (old, new) in diffs.items())
