"""What Foxglove shows of a flock: the agents as a point cloud, their velocities and communication
links as scene lines, per-step metrics for the Plot panel.

The point cloud always holds every agent (12 bytes each). The scene's lines grow with N times the
neighbours, so above :data:`VIEW_MAX_AGENTS` agents they are drawn for a fixed subset only: every
k-th agent (k = ceil(N / VIEW_MAX_AGENTS)), with its velocity and all its links. Agents are placed
at random, so the subset is an even sample of the flock; the training topic keeps everything.

The encoders build the repeated parts of the messages with numpy, straight into protobuf's wire
format, so a 10,000-agent scene costs milliseconds, not a Python loop over agents.
"""

from __future__ import annotations

import math
from collections.abc import Iterator

import numpy as np
import torch
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
from foxglove_schemas_protobuf.Point3_pb2 import Point3
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

from flockrl.archive import schemas
from flockrl.sim.neighbours import pairs_within

FRAME_ID = "world"
FOXGLOVE_MESSAGES = {schemas.AGENTS_TOPIC: PointCloud, schemas.SCENE_TOPIC: SceneUpdate}
#: Above this many agents the scene draws the lines of every k-th agent only (see the module doc).
VIEW_MAX_AGENTS = 1000
#: Velocity lines show where each agent would be after this many seconds at its velocity.
VELOCITY_LINE_SECONDS = 0.2
#: Vertex colours of a velocity line: the agent's end grey, the tip blue; links are grey.
_AGENT_END, _TIP, _LINK = (0.6, 0.6, 0.6, 0.6), (0.1, 0.4, 0.9, 1.0), (0.6, 0.6, 0.6, 0.6)
#: Links are searched in blocks of steps holding at most this many agents (bounds the memory).
_LINK_BLOCK_AGENTS = 2**14


def view_stride(n_agents: int) -> int:
    """k: the scene draws the lines of agents 0, k, 2k, ..."""
    return max(1, math.ceil(n_agents / VIEW_MAX_AGENTS))


def communication_links(position: np.ndarray, radius: float) -> Iterator[np.ndarray]:
    """Per step of ``position`` ``[T, N, 2]``, in order: the pairs ``i < j`` closer than ``radius``, ``[L_t, 2]``.

    Found by :func:`flockrl.sim.neighbours.pairs_within` a block of steps at a time, as they are
    asked for: memory grows with one block's links, not with T or N^2.
    """
    T, N = position.shape[:2]
    block = max(1, _LINK_BLOCK_AGENTS // N)
    for start in range(0, T, block):
        flat = torch.from_numpy(np.ascontiguousarray(position[start : start + block]))
        step, i, j, _ = pairs_within(flat, radius)
        pairs = torch.stack([i, j], -1).numpy()  # sorted by step
        yield from np.split(pairs, np.cumsum(np.bincount(step.numpy(), minlength=len(flat)))[:-1])


def shown_links(links: np.ndarray, stride: int) -> np.ndarray:
    """The links with an end among the shown agents (those whose index is a multiple of ``stride``)."""
    return links if stride == 1 else links[(links % stride == 0).any(-1)]


_POINT_FIELDS = [
    PackedElementField(name=n, offset=4 * k, type=PackedElementField.FLOAT32) for k, n in enumerate(("x", "y", "speed"))
]


def point_cloud(timestamp_ns: int, position: np.ndarray, velocity: np.ndarray) -> bytes:
    """The agents as a ``foxglove.PointCloud`` of (x, y, speed) float32 points."""
    speed = np.sqrt((velocity * velocity).sum(-1, keepdims=True))
    data = np.concatenate([position, speed], -1).astype(np.float32, copy=False)
    cloud = PointCloud(frame_id=FRAME_ID, point_stride=12, fields=_POINT_FIELDS, data=data.tobytes())
    cloud.timestamp.FromNanoseconds(timestamp_ns)
    cloud.pose.orientation.w = 1.0
    return cloud.SerializeToString()


def _tag(field: int, wire_type: int) -> int:
    return field << 3 | wire_type


def _varint(value: int) -> bytes:
    out = bytearray()
    while value > 0x7F:
        out.append(value & 0x7F | 0x80)
        value >>= 7
    out.append(value)
    return bytes(out)


def _repeated_doubles(field: int, message, values: np.ndarray) -> bytes:
    """A repeated field of ``message`` (Point3, Color: doubles only) for ``values`` ``[M, k]``, as wire bytes.

    Encoded for all M elements at once: per element, the field's tag, its length, then each of the
    message's first k fields as its tag and a double; fields left out (Point3's z) are proto3's 0.
    """
    fields = message.DESCRIPTOR.fields[: values.shape[1]]
    layout = [("tag", "u1"), ("length", "u1")]
    for f in fields:
        layout += [(f"{f.name}_tag", "u1"), (f.name, "<f8")]
    out = np.empty(len(values), np.dtype(layout))
    out["tag"], out["length"] = _tag(field, 2), 9 * len(fields)
    for k, f in enumerate(fields):
        out[f"{f.name}_tag"], out[f.name] = _tag(f.number, 1), values[:, k]
    return out.tobytes()


def _embedded(field: int, payload: bytes) -> bytes:
    """A length-delimited field: how a message nests another one (or packs numbers) on the wire."""
    return _varint(_tag(field, 2)) + _varint(len(payload)) + payload


_LINE_FIELDS = LinePrimitive.DESCRIPTOR.fields_by_name
_LINES = SceneEntity.DESCRIPTOR.fields_by_name["lines"].number
_ENTITIES = SceneUpdate.DESCRIPTOR.fields_by_name["entities"].number


def _line_list(points: np.ndarray, colors: np.ndarray | None, indices: np.ndarray | None, color=None) -> bytes:
    """One ``LINE_LIST`` primitive: segments (indices[2s], indices[2s + 1]), or without indices
    (points[2s], points[2s + 1]); per-vertex ``colors`` or one ``color``."""
    line = LinePrimitive(type=LinePrimitive.LINE_LIST, thickness=1.5, scale_invariant=True)
    line.pose.orientation.w = 1.0
    if color is not None:
        line.color.r, line.color.g, line.color.b, line.color.a = color
    out = line.SerializeToString() + _repeated_doubles(_LINE_FIELDS["points"].number, Point3, points)
    if colors is not None:
        out += _repeated_doubles(_LINE_FIELDS["colors"].number, Color, colors)
    if indices is not None:
        out += _embedded(_LINE_FIELDS["indices"].number, indices.astype("<u4").tobytes())
    return out


def scene_update(
    timestamp_ns: int, position: np.ndarray, velocity: np.ndarray, links: np.ndarray, stride: int = 1
) -> bytes:
    """Velocities and communication links as a ``foxglove.SceneUpdate`` (one entity, ``"flock"``).

    Two ``LINE_LIST`` lines: the velocities of agents 0, ``stride``, 2 ``stride``, ... (points
    r, r + 0.2 s v, grey to blue), and ``links`` (``[L, 2]`` agent pairs, grey) as indices into
    every agent's position. The header fields come from protobuf, the points, colours and indices
    from numpy: fields may follow one another in any order on the wire, so the parts are simply
    concatenated.
    """
    shown = slice(None, None, stride)
    tips = np.stack([position[shown], position[shown] + VELOCITY_LINE_SECONDS * velocity[shown]], 1).reshape(-1, 2)
    colors = np.tile(np.array([_AGENT_END, _TIP]), (len(tips) // 2, 1))
    lines = _embedded(_LINES, _line_list(tips, colors, None))
    if len(links):  # a LINE_LIST with no indices would join consecutive points instead
        lines += _embedded(_LINES, _line_list(position, None, links.reshape(-1), color=_LINK))
    entity = SceneEntity(frame_id=FRAME_ID, id="flock")
    entity.timestamp.FromNanoseconds(timestamp_ns)
    return _embedded(_ENTITIES, entity.SerializeToString() + lines)


def mean_norm(vectors: np.ndarray) -> np.ndarray:
    """The mean over agents of the vectors' norms: ``[T, N, 2] -> [T]`` (mean speed, mean command)."""
    return np.sqrt((vectors * vectors).sum(-1)).mean(-1)


def step_metrics(episode: int, step: int, reward: float, speed: float, command: float, beta, expert_acted) -> dict:
    """The ``/flockrl/metrics`` record of one step (JSON)."""
    return {
        "episode": episode,
        "step": step,
        "velocity_variance": -reward,
        "mean_speed": speed,
        "mean_command": command,
        "beta": beta,
        "expert_acted": expert_acted,
    }
