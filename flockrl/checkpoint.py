"""Checkpoints: a trained policy (architecture, what it observes, weights), the resolved config
and the training state a resume needs; loading, checking and choosing them.

A ``checkpoint.pt`` is a ``torch.save``'d dict: ``flockrl_checkpoint`` (the format),
``policy`` (``arch``: K, shift, hidden, activation; ``state_dict``), ``config`` (the run's
resolved config), ``episode`` and the training state (``learner``, ``collector``). The replay
buffer is saved beside it as ``buffer.pt``.
"""

from __future__ import annotations

from pathlib import Path

import torch

from flockrl.errors import BadInput
from flockrl.policy import AggregationGNN

FORMAT = 2
#: The architecture keys a checkpoint fixes, as the policy config names them, with the value an
#: architecture that does not mention one has.
ARCH_KEYS = {"K": None, "shift": None, "hidden": None, "activation": None, "input_norm": "none"}


def save(path: Path, policy: AggregationGNN, config: dict, **state) -> None:
    data = {
        "flockrl_checkpoint": FORMAT,
        "policy": {"arch": policy.config(), "state_dict": policy.state_dict()},
        "config": config,
        **state,
    }
    write_atomically(data, path)


def write_atomically(data, path: Path) -> None:
    """``torch.save`` through a temporary file: never a half-written checkpoint or buffer behind."""
    tmp = path.with_suffix(".tmp")
    try:
        torch.save(data, tmp)
    except (OSError, RuntimeError) as error:  # torch reports a full disk as an iostream RuntimeError
        raise BadInput(
            f"cannot write {tmp} ({error}): free some space; {path}, the last one written, is intact"
        ) from error
    tmp.replace(path)


def load(path: str | Path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise BadInput(f"checkpoint={str(path)!r} does not exist: give the checkpoint.pt a flockrl-train run wrote")
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # noqa: BLE001 - any unreadable file gets the same clear message
        raise BadInput(
            f"checkpoint={str(path)!r} is not a readable flockrl checkpoint ({type(err).__name__}: the file is "
            f"truncated, corrupt or not a checkpoint): give the checkpoint.pt a flockrl-train run wrote"
        ) from None
    if not isinstance(data, dict) or data.get("flockrl_checkpoint") != FORMAT or "policy" not in data:
        raise BadInput(
            f"checkpoint={str(path)!r} is not a flockrl checkpoint of format {FORMAT} (an older flockrl wrote "
            f"it, or it is not a checkpoint): give a checkpoint.pt this flockrl-train wrote"
        )
    return data


def policy_from(data: dict, path) -> AggregationGNN:
    """The trained policy of a loaded checkpoint."""
    policy = AggregationGNN(**data["policy"]["arch"])
    try:
        policy.load_state_dict(data["policy"]["state_dict"])
    except RuntimeError as err:
        raise BadInput(
            f"checkpoint={str(path)!r}: its weights do not fit its architecture {data['policy']['arch']}: {err}"
        ) from None
    return policy


def _asked(policy_cfg, key: str):
    value = getattr(policy_cfg, key)
    return list(value) if key == "hidden" else value


def check_architecture(arch: dict, policy_cfg, path, asked: set[str]) -> None:
    """A checkpoint fixes K, shift, hidden and activation: refuse a config that asks for others."""
    for key, default in ARCH_KEYS.items():
        want, held = _asked(policy_cfg, key), arch.get(key, default)
        if key in asked and want != held:
            raise BadInput(
                f"checkpoint={str(path)!r} was trained with policy.{key}={held!r} but "
                f"policy.{key}={want!r} was asked: drop the policy.{key} override or use a "
                f"checkpoint trained with policy.{key}={want!r}"
            )


def resolve(path: str, policy_cfg, asked: set[str]) -> Path:
    """``checkpoint`` is a file, or a directory of runs: then the one trained with the asked
    policy keys (``policy.K=3``, say) is used, and any other choice is an error that lists them."""
    path = Path(path)
    if not path.is_dir():
        return path
    found = sorted(path.rglob("checkpoint.pt"))
    archs = {f: load(f)["policy"]["arch"] for f in found}

    def matches(arch: dict) -> bool:
        return all(_asked(policy_cfg, k) == arch.get(k, ARCH_KEYS[k]) for k in asked & set(ARCH_KEYS))

    chosen = [f for f, arch in archs.items() if matches(arch)]
    if len(chosen) != 1:
        listing = "; ".join(f"{f.parent.relative_to(path)}: {archs[f]}" for f in found) or "none"
        want = ", ".join(f"policy.{k}={_asked(policy_cfg, k)}" for k in sorted(asked)) or "no policy key"
        raise BadInput(
            f"checkpoint={str(path)!r} is a directory with {len(chosen)} checkpoints matching {want} "
            f"(it holds: {listing}): ask the policy keys that pick one run, or give a checkpoint.pt"
        )
    return chosen[0]
