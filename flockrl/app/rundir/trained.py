"""The trained policy a checkpoint holds (:func:`policy_from`), with the scenario it was trained
on (:func:`policy_and_scenario`); the architecture it fixes, checked against the one a command
line asks for (:func:`check_architecture`); and the one checkpoint of a folder of runs that has
the asked architecture (:func:`resolve`).
"""

from __future__ import annotations

from pathlib import Path

from flockrl import files
from flockrl.app.rundir import CHECKPOINT, checkpoint
from flockrl.errors import BadInput
from flockrl.learn.policy import AggregationGNN

#: The architecture keys a checkpoint fixes, as the policy config names them, with the value an
#: architecture that does not mention one has.
ARCH_KEYS = {"K": None, "shift": None, "hidden": None, "activation": None, "input_norm": "none"}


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


def policy_and_scenario(path: str | Path, scenario: str | None = None, **params):
    """The trained policy of the checkpoint at ``path`` and the scenario it was trained on (or
    ``scenario``, by name, with its own defaults), ``params`` changed (``n_agents=10``)."""
    from flockrl.sim.scenario import make_scenario

    data = checkpoint.load(path)
    trained = dict((data.get("config") or {}).get("scenario") or {})
    name = scenario or trained.get("name")
    if name is None:
        raise BadInput(f"checkpoint={str(path)!r} records no scenario: give the scenario to fly it in")
    base = {k: v for k, v in trained.items() if k != "name"} if name == trained.get("name") else {}
    return policy_from(data, path), make_scenario(name, **(base | params))


def _asked(policy_cfg, key: str):
    value = getattr(policy_cfg, key)
    return list(value) if key == "hidden" else value


def check_architecture(arch: dict, policy_cfg, path, asked: set[str]) -> None:
    """A checkpoint fixes K, shift, hidden, activation and input_norm: refuse a config that asks for others."""
    for key, default in ARCH_KEYS.items():
        want, held = _asked(policy_cfg, key), arch.get(key, default)
        if key in asked and want != held:
            raise BadInput(
                f"checkpoint={str(path)!r} was trained with policy.{key}={held!r} but "
                f"policy.{key}={want!r} was asked: drop the policy.{key} override or use a "
                f"checkpoint trained with policy.{key}={want!r}"
            )


def resolve(path: str, policy_cfg, asked: set[str]) -> Path:
    """``checkpoint`` is a file, a run directory, or a directory of runs: then the one trained
    with the asked policy keys (``policy.K=3``, say) is used, and any other choice is an error
    that lists them."""
    path = Path(path)
    if not path.is_dir():
        return path
    found = files.find(path, CHECKPOINT)  # symbolic links followed: a folder of linked runs is a folder of runs
    archs = {f: checkpoint.load(f)["policy"]["arch"] for f in found}

    def matches(arch: dict) -> bool:
        return all(_asked(policy_cfg, k) == arch.get(k, ARCH_KEYS[k]) for k in asked & set(ARCH_KEYS))

    chosen = [f for f, arch in archs.items() if matches(arch)]
    if len(chosen) != 1:
        listing = "; ".join(f"{f.parent.relative_to(path)}: {archs[f]}" for f in found) or "none"
        want = ", ".join(f"policy.{k}={_asked(policy_cfg, k)}" for k in sorted(asked)) or "no policy key"
        raise BadInput(
            f"checkpoint={str(path)!r} is a directory with {len(chosen)} checkpoints matching {want} "
            f"(it holds: {listing}): ask the policy keys that pick one run, or give a {CHECKPOINT}"
        )
    return chosen[0]
