"""What the archive's messages are: topic names, the training-step protobuf schema and the JSON
schemas (the Foxglove messages are encoded in :mod:`flockrl.archive.foxglove`).

The training step is declared once, as a table, and built into two protobuf files with the same
field numbers. The public one (``flockrl.TrainingStep``) declares every float tensor as a proto3
packed ``repeated float`` and is the schema embedded in the archive, so any protobuf reader
decodes the file alone. The wire twin (``flockrl_wire.TrainingStep``) declares the same fields as
``bytes``: a packed repeated field is byte for byte a length-delimited field, so the writer fills
it with ``ndarray.tobytes()`` and the reader gets it back with ``np.frombuffer``, with no
per-element work in Python. Scalars use fixed-width types (``sfixed32``, ``float``) so that both
views agree on them too.

Times in JSON are ``{"sec", "nsec"}`` objects, as Foxglove's ``Time``: nanoseconds since the epoch
exceed 2^53, which JavaScript readers (Foxglove among them) would round as JSON numbers.
"""

from __future__ import annotations

import json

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
    ("K", 4, _F.TYPE_SFIXED32, False),  # the history's slots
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
    ("history", 15, _F.TYPE_FLOAT, True),  # [N, K, N_FEATURES], the aggregation sequence; slot 0 = x_i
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
#: Foxglove's ``Time``: both parts fit in a JavaScript number.
TIME_SCHEMA = {
    "type": "object",
    "title": "time",
    "properties": {
        "sec": {"type": "integer", "minimum": 0},
        "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999},
    },
}


def json_time(ns: int) -> dict[str, int]:
    """Nanoseconds since the epoch as a JSON ``{sec, nsec}`` (exact in any JSON reader)."""
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def time_ns(time: dict) -> int:
    """The nanoseconds of a JSON ``{sec, nsec}``."""
    return int(time["sec"]) * 1_000_000_000 + int(time["nsec"])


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
        "radius": {"type": "number", "description": "the communication radius R (m)"},
        "K": {"type": "integer", "description": "the history's slots (K - 1 neighbour exchanges)"},
        "shift": {"type": "string", "description": "the graph shift operator: mean or sum"},
        "label": {"type": "string", "description": "the agent key the labels came from"},
        "extra": {"type": "object", "description": "extra agent state: name -> dtype"},
        "steps": {"type": "integer"},
        "first_step": {"type": "integer"},
        "cost": {"type": "number", "description": "the sum over the steps of the velocity variance"},
        "start_time": {**TIME_SCHEMA, "description": "log time of the first step"},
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


#: The ``flockrl`` metadata record's own checksum (MCAP gives metadata records none): the CRC-32
#: of its other entries, in key order, as JSON.
METADATA_CRC = "crc32"
#: Which topic each channel id is (JSON): what reads the chunks of a file whose first chunk (the
#: channel definitions) and summary are both lost.
METADATA_CHANNELS = "channels"


def metadata_crc(entries: dict[str, str]) -> str:
    import zlib

    body = {k: v for k, v in entries.items() if k != METADATA_CRC}
    return f"{zlib.crc32(json.dumps(body, sort_keys=True).encode()):08x}"
