"""One archived episode, decoded: the training topic's steps (:class:`Step`, raw bytes kept) into
a TensorDict ``[T]`` laid out like a TorchRL collector's batch of today's FlockingEnv
(:func:`episode_tensordict`: the action and history under ``"agents"``, positions, velocities,
the label and extra agent state under ``"privileged"``), only the fields asked for. The wire
format names no TensorDict key, so an archive an older flockrl wrote (whose batches had all of
it under ``"agents"``) reads in today's layout too. :mod:`flockrl.archive.reader` gathers the
steps of each episode.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from tensordict import TensorDict

from flockrl.keys import ACTION, GROUP, HISTORY, N_FEATURES, POSITION, PRIVILEGED, REWARD, VELOCITY

TENSOR_FIELDS = ("position", "velocity", "action", "label", "history", "reward", "extra")
_FIELD_OF_KEY = {POSITION: "position", VELOCITY: "velocity", ACTION: "action", HISTORY: "history"}
_FIELD_OF_KEY[("next", *REWARD)] = "reward"


def fields_for(keys) -> set[str] | None:
    """The wire tensors that the TensorDict ``keys`` need (None: every one)."""
    if keys is None:
        return None
    fields = set()
    for key in keys:
        key = (key,) if isinstance(key, str) else tuple(key)
        if key in _FIELD_OF_KEY:
            fields.add(_FIELD_OF_KEY[key])
        elif len(key) == 2 and key[0] in (GROUP, PRIVILEGED):  # the label or extra agent state: named by the record
            fields |= {"label", "extra"}
    return fields


@dataclass(slots=True)
class Step:
    """One training step as read: its scalars and the wire bytes of the tensors wanted.

    Copied out of the protobuf message, which is then dropped: protobuf keeps a message's bytes
    in an arena that clearing a field does not free, so holding messages would hold every tensor.
    """

    step: int
    beta: float
    expert_acted: bool
    dt: float
    done: bool
    terminated: bool
    truncated: bool
    tensors: dict[str, bytes]
    extra: dict[str, tuple[str, bytes, bytes]]  # name -> dtype, shape, data

    @classmethod
    def of(cls, message, fields: set[str] | None) -> Step:
        wanted = TENSOR_FIELDS if fields is None else fields
        extra = {}
        if "extra" in wanted:
            extra = {t.name: (t.dtype, t.shape, t.float32 if t.dtype == "float32" else t.int32) for t in message.extra}
        return cls(
            message.step,
            message.beta,
            message.expert_acted,
            message.dt,
            message.done,
            message.terminated,
            message.truncated,
            {name: getattr(message, name) for name in TENSOR_FIELDS if name in wanted and name != "extra"},
            extra,
        )


def _joined(parts: list[bytes], dtype: str, shape: tuple[int, ...]) -> torch.Tensor:
    """The bytes of ``parts`` as one tensor ``[len(parts), *shape]`` (one copy: torch shares the buffer)."""
    data = np.frombuffer(bytearray().join(parts), dtype).reshape(len(parts), *shape)
    return torch.from_numpy(data)


def _floats(steps: list[Step], name: str, shape: tuple[int, ...]) -> torch.Tensor:
    tensor = _joined([s.tensors[name] for s in steps], "<f4", shape)
    for s in steps:
        del s.tensors[name]  # decoded: the episode is held once, not twice
    return tensor


def _extra(steps: list[Step], name: str, dtype: str, n_agents: int) -> torch.Tensor:
    if any(name not in s.extra for s in steps):
        raise ValueError(f"a step lacks the extra agent state {name!r} its episode record lists")
    shape = (n_agents, *np.frombuffer(steps[0].extra[name][1], "<i4").tolist())
    tensor = _joined([s.extra.pop(name)[2] for s in steps], "<f4" if dtype == "float32" else "<i4", shape)
    return tensor.bool() if dtype == "bool" else tensor


def _flags(steps, name: str) -> torch.Tensor:
    return torch.tensor([getattr(s, name) for s in steps]).reshape(-1, 1)


def episode_tensordict(record: dict, steps: list, fields: set[str] | None = None) -> TensorDict:
    """One episode ``[T]`` from its record and its training steps as read.

    ``fields``: the wire tensors to decode (None: all); the scalars always are.
    """
    N, K, T = record["n_agents"], record["K"], len(steps)
    wanted = TENSOR_FIELDS if fields is None else fields
    shapes = {"position": (N, 2), "velocity": (N, 2), "action": (N, 2), "history": (N, K, N_FEATURES)}
    agents = {name: _floats(steps, name, shape) for name, shape in shapes.items() if name in wanted}
    privileged = {name: agents.pop(name) for name in ("position", "velocity") if name in agents}
    if "label" in wanted:
        privileged[record["label"]] = _floats(steps, "label", (N, 2))
    if "extra" in wanted:
        for name, dtype in record["extra"].items():
            privileged[name] = _extra(steps, name, dtype, N)
    nxt = {
        "done": _flags(steps, "done"),
        "terminated": _flags(steps, "terminated"),
        "truncated": _flags(steps, "truncated"),
        "dt": torch.tensor([s.dt for s in steps], dtype=torch.float32).reshape(-1, 1),
    }
    if "reward" in wanted:
        nxt["agents"] = TensorDict({"reward": _floats(steps, "reward", (N, 1))}, batch_size=[T, N])
    return TensorDict(
        {
            GROUP: TensorDict(agents, batch_size=[T, N]),
            PRIVILEGED: TensorDict(privileged, batch_size=[T, N]),
            "step_count": torch.tensor([s.step for s in steps], dtype=torch.int64).reshape(-1, 1),
            "episode": torch.full((T, 1), record["episode"], dtype=torch.int64),
            "beta": torch.tensor([s.beta for s in steps], dtype=torch.float32).reshape(-1, 1),
            "expert_acted": _flags(steps, "expert_acted"),
            "next": TensorDict(nxt, batch_size=[T]),
        },
        batch_size=[T],
    )


def missing_steps(record: dict, steps: list) -> str | None:
    """Why the steps read are not the whole episode its record describes (None: they are)."""
    first, count = record["first_step"], record["steps"]
    numbers = [s.step for s in steps]
    if numbers == list(range(first, first + count)):
        return None
    held = set(numbers) & set(range(first, first + count))
    return f"{count - len(held)} of its {count} steps lost"


# -------------------------------------------------------------------------- one file
