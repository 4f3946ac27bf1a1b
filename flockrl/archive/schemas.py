"""What the archive's messages are: topic names, the training-step protobuf schema, JSON schemas
and fast encoders of the Foxglove messages.

The training step is declared once, as a table, and built into two protobuf files with the same
field numbers. The public one (``flockrl.TrainingStep``) declares every float tensor as a proto3
packed ``repeated float`` and is the schema embedded in the archive, so any protobuf reader
decodes the file alone. The wire twin (``flockrl_wire.TrainingStep``) declares the same fields as
``bytes``: a packed repeated field is byte for byte a length-delimited field, so the writer fills
it with ``ndarray.tobytes()`` and the reader gets it back with ``np.frombuffer``, with no
per-element work in Python. Scalars use fixed-width types (``sfixed32``, ``float``) so that both
views agree on them too.
"""

from __future__ import annotations

import json

import numpy as np
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
from foxglove_schemas_protobuf.Point3_pb2 import Point3
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

TRAINING_TOPIC = "/flockrl/training"
EPISODES_TOPIC = "/flockrl/episodes"
AGENTS_TOPIC = "/flockrl/agents"
SCENE_TOPIC = "/flockrl/scene"
METRICS_TOPIC = "/flockrl/metrics"
#: The topics of ``record.topics=training``; the episode records mark which episodes are complete.
TRAINING_TOPICS = (TRAINING_TOPIC, EPISODES_TOPIC)
#: What a person looks at in Foxglove.
VIEW_TOPICS = (AGENTS_TOPIC, SCENE_TOPIC, METRICS_TOPIC)
FRAME_ID = "world"

_F = descriptor_pb2.FieldDescriptorProto
# (name, number, type, repeated). Repeated numeric fields are packed tensors (bytes on the wire).
_TENSOR_FIELDS = [
    ("name", 1, _F.TYPE_STRING, False),
    ("dtype", 2, _F.TYPE_STRING, False),  # "float32", "int32" or "bool"
    ("shape", 3, _F.TYPE_SFIXED32, True),  # per agent, e.g. [2]; [] for one value per agent
    ("float32", 4, _F.TYPE_FLOAT, True),  # the data, [N, *shape], when dtype is float32
    ("int32", 5, _F.TYPE_SFIXED32, True),  # the data when dtype is int32 or bool (0 / 1)
]
_STEP_FIELDS = [
    ("episode", 1, _F.TYPE_SFIXED32, False),  # the archive's episode number
    ("step", 2, _F.TYPE_SFIXED32, False),  # steps since the episode's reset
    ("n_agents", 3, _F.TYPE_SFIXED32, False),
    ("history_length", 4, _F.TYPE_SFIXED32, False),  # K
    ("beta", 5, _F.TYPE_FLOAT, False),  # the probability that the expert acts
    ("expert_acted", 6, _F.TYPE_BOOL, False),  # which policy acted: the expert, or the learner
    ("dt", 7, _F.TYPE_FLOAT, False),  # the length of this step (s)
    ("done", 8, _F.TYPE_BOOL, False),
    ("terminated", 9, _F.TYPE_BOOL, False),
    ("truncated", 10, _F.TYPE_BOOL, False),
    ("position", 11, _F.TYPE_FLOAT, True),  # [N, 2], before the step
    ("velocity", 12, _F.TYPE_FLOAT, True),  # [N, 2]
    ("action", 13, _F.TYPE_FLOAT, True),  # [N, 2], the executed command
    ("label", 14, _F.TYPE_FLOAT, True),  # [N, 2], the expert's action (the imitation label)
    ("history", 15, _F.TYPE_FLOAT, True),  # [N, K, 6], the aggregation sequence; slot 0 = x_i
    ("reward", 16, _F.TYPE_FLOAT, True),  # [N], after the step
]
_NUMERIC = (_F.TYPE_FLOAT, _F.TYPE_SFIXED32)


def _file(package: str, wire: bool) -> descriptor_pb2.FileDescriptorProto:
    proto = descriptor_pb2.FileDescriptorProto(name=f"{package}/training_step.proto", package=package, syntax="proto3")
    for name, fields in (("Tensor", _TENSOR_FIELDS), ("TrainingStep", _STEP_FIELDS)):
        message = proto.message_type.add(name=name)
        for field, number, kind, repeated in fields:
            as_bytes = wire and repeated and kind in _NUMERIC
            message.field.add(
                name=field,
                number=number,
                type=_F.TYPE_BYTES if as_bytes else kind,
                label=_F.LABEL_REPEATED if repeated and not as_bytes else _F.LABEL_OPTIONAL,
            )
    step = proto.message_type[1]
    step.field.add(
        name="extra", number=17, type=_F.TYPE_MESSAGE, type_name=f".{package}.Tensor", label=_F.LABEL_REPEATED
    )
    return proto


def _classes(package: str, wire: bool):
    pool = descriptor_pool.DescriptorPool()
    pool.Add(_file(package, wire))
    return (
        message_factory.GetMessageClass(pool.FindMessageTypeByName(f"{package}.{n}"))
        for n in ("Tensor", "TrainingStep")
    )


#: The schema embedded in archives (what a generic reader decodes with).
PublicTensor, PublicTrainingStep = _classes("flockrl", wire=False)
#: The same messages with the packed tensors as bytes (what flockrl writes and reads with).
WireTensor, WireTrainingStep = _classes("flockrl_wire", wire=True)
TRAINING_SCHEMA_NAME = "flockrl.TrainingStep"


def training_schema() -> bytes:
    """The public training-step schema as a serialized ``FileDescriptorSet``."""
    return descriptor_pb2.FileDescriptorSet(file=[_file("flockrl", wire=False)]).SerializeToString()


# ------------------------------------------------------------------------- JSON topics
EPISODE_SCHEMA = {
    "title": "flockrl.Episode",
    "description": "One complete episode, written after its last step: its steps are all in the file before it.",
    "type": "object",
    "properties": {
        "episode": {"type": "integer"},
        "source": {"type": "string", "description": "the collection: dagger, eval/<controller>, ..."},
        "policy": {"type": "string", "description": "the controller(s) that acted"},
        "scenario": {"type": "string"},
        "n_agents": {"type": "integer"},
        "history_length": {"type": "integer"},
        "shift": {"type": "string"},
        "label": {"type": "string", "description": "the agent key the labels came from"},
        "extra": {"type": "object", "description": "extra agent state: name -> dtype"},
        "steps": {"type": "integer"},
        "first_step": {"type": "integer"},
        "cost": {"type": "number", "description": "the sum over the steps of the velocity variance"},
        "start_ns": {"type": "integer", "description": "log time of the first step"},
    },
}
METRICS_SCHEMA = {
    "title": "flockrl.StepMetrics",
    "description": "Per step, for the Plot panel.",
    "type": "object",
    "properties": {
        "episode": {"type": "integer"},
        "step": {"type": "integer"},
        "velocity_variance": {"type": "number", "description": "the step's cost"},
        "mean_speed": {"type": "number"},
        "mean_command": {"type": "number", "description": "mean norm of the executed command"},
        "beta": {"type": "number"},
        "expert_acted": {"type": "boolean"},
    },
}


def json_schema(schema: dict) -> bytes:
    return json.dumps(schema).encode()


# --------------------------------------------------------------------- Foxglove topics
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


#: Velocity lines show where each agent would be after this many seconds at its velocity.
VELOCITY_LINE_SECONDS = 0.2
#: Vertex colours: the agent's end of a line grey, the velocity's tip blue (links stay grey).
_AGENT_END, _TIP = (0.6, 0.6, 0.6, 0.6), (0.1, 0.4, 0.9, 1.0)
_LINE_FIELDS = LinePrimitive.DESCRIPTOR.fields_by_name
_LINES = SceneEntity.DESCRIPTOR.fields_by_name["lines"].number
_ENTITIES = SceneUpdate.DESCRIPTOR.fields_by_name["entities"].number


def scene_update(timestamp_ns: int, position: np.ndarray, velocity: np.ndarray, links: np.ndarray) -> bytes:
    """Velocities and communication links (``links``: ``[L, 2]`` agent pairs) as a ``foxglove.SceneUpdate``.

    One LINE_LIST over the points r_0, tip_0, r_1, tip_1, ...: segments (2i, 2i + 1) are the
    velocities, segments (2i, 2j) the links, so the agents' points are stored once. The header
    fields come from protobuf, the points, colours and indices from numpy: fields may follow one
    another in any order on the wire, so the parts are simply concatenated.
    """
    points = np.stack([position, position + VELOCITY_LINE_SECONDS * velocity], 1).reshape(-1, 2)
    colors = np.tile(np.array([_AGENT_END, _TIP]), (len(position), 1))
    indices = np.concatenate([np.arange(len(points)), 2 * links.reshape(-1)]).astype("<u4")
    line = LinePrimitive(type=LinePrimitive.LINE_LIST, thickness=1.5, scale_invariant=True)
    line.pose.orientation.w = 1.0
    line_bytes = (
        line.SerializeToString()
        + _repeated_doubles(_LINE_FIELDS["points"].number, Point3, points)
        + _repeated_doubles(_LINE_FIELDS["colors"].number, Color, colors)
        + _embedded(_LINE_FIELDS["indices"].number, indices.tobytes())
    )
    entity = SceneEntity(frame_id=FRAME_ID, id="flock")
    entity.timestamp.FromNanoseconds(timestamp_ns)
    return _embedded(_ENTITIES, entity.SerializeToString() + _embedded(_LINES, line_bytes))


FOXGLOVE_MESSAGES = {AGENTS_TOPIC: PointCloud, SCENE_TOPIC: SceneUpdate}
