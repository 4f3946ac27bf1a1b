"""The byte layout of every message flockrl.flight puts on the transport (numpy only).

Everything is little-endian, packed (no padding), at fixed offsets, so a C, Rust or ROS 2 peer
(through rmw_zenoh or zenoh-bridge-ros2dds, as a ``uint8[]`` payload) reads it with one struct.
Keys are under ``flockrl/<swarm>/`` (:mod:`flockrl.flight.transport`).

Header: the first 16 bytes of every message::

    offset size type  field
    0      1    u8    kind: 1 world state, 2 robot output, 3 robot telemetry, 4 robot hello
    1      1    u8    version: 1
    2      2    u16   source: the robot id; 65535 for the world
    4      4    u32   period n: the control period the message belongs to (0 at the first state)
    8      8    i64   send time, ns since the Unix epoch (the sender's CLOCK_REALTIME; hosts
                      must share a clock, e.g. by PTP or chrony, for ages across hosts)

World state (kind 1, key ``state``), what motion capture broadcasts each period::

    16     2    u16   N, the robot count
    18     1    u8    flags: bit 0 = the flight ends (no output is expected for this period)
    19     1    u8    reserved (0)
    20     8    f64   simulated time (s)
    28     16N  f32   per robot, in id order: x, y (m), vx, vy (m/s), world frame, as sensed
    28+16N N    u8    per robot: bit 0 = active (the world expects its output this period);
                      bit 1 = the world received its output of period n - 1 (lockstep robots
                      wait for the messages of those neighbours)

Robot output (kind 2, key ``robot/<id>``), the period's action and message::

    16     1    u8    message dtype: 0 float32, 1 float16
    17     1    u8    message slots S = K - 1
    18     2    u16   reserved (0)
    20     8    f32   action u_i: ux, uy (m/s^2), world frame, already scaled and clipped
    28     24S  f32   (or 12S bytes of f16) the message z_i(n) minus its last slot: slot-major,
                      S slots of 6 features [sum(v_i - v_j) x, y; sum d/s^2 x, y; sum d/s x, y]
                      in the policy's units (SI / l)

A K = 3 message is 48 bytes in float32 (76 with header and action), 24 in float16 (52: inside a
Crazyflie's 60-byte packet).

Robot telemetry (kind 3, key ``telemetry/<id>``), after each output::

    16     4    f32   inference time (us, wall clock): the model's call alone
    20     4    f32   inference CPU time (us, the robot thread's): the call without preemption
    24     4    f32   step time (us): from the state's arrival to the output's publication
    28     4    u32   peak RSS of the robot process (kB, VmHWM)
    32     2    u16   neighbours within R
    34     2    u16   messages used
    36     2    u16   messages dropped as older than max_age periods (or missing)
    38     2    u16   neighbours left out beyond the model's M slots
    40     8U   per message used: u16 sender id, u16 age (periods; 1 = the previous period's,
                      the ideal), f32 age (ms: use time minus send time)

Robot hello (kind 4, key ``hello/<id>``): the header, then UTF-8 JSON: ``pid``, ``host``,
``K``, ``model_sha256``, ``start_s`` (process start to ready), ``rss_kb``, ``imports`` (which of
torch, torchrl, tensordict, hydra are in the process's own ``sys.modules``).
"""

from __future__ import annotations

import json
import struct
from dataclasses import dataclass

import numpy as np

from flockrl.errors import BadInput
from flockrl.sim.comms import FLOAT16_MAX

VERSION = 1
WORLD = 0xFFFF
STATE, OUTPUT, TELEMETRY, HELLO = 1, 2, 3, 4
HEADER = struct.Struct("<BBHIq")
_STATE = struct.Struct("<HBBd")
_OUTPUT = struct.Struct("<BBH2f")
_TELEMETRY = struct.Struct("<fffIHHHH")
_USED = np.dtype([("sender", "<u2"), ("age_periods", "<u2"), ("age_ms", "<f4")])
DTYPES = {"float32": (0, np.dtype("<f4")), "float16": (1, np.dtype("<f2"))}
_CODES = {code: (name, dtype) for name, (code, dtype) in DTYPES.items()}
END = 1
ACTIVE, SENT_PREVIOUS = 1, 2


@dataclass
class Header:
    kind: int
    source: int
    period: int
    send_ns: int


def header(data: bytes, kind: int) -> Header:
    if len(data) < HEADER.size:
        raise BadInput(f"a {len(data)}-byte message is shorter than the {HEADER.size}-byte flockrl flight header")
    got, version, source, period, send_ns = HEADER.unpack_from(data)
    if version != VERSION or got != kind:
        raise BadInput(f"message of kind {got} version {version}: expected kind {kind}, version {VERSION}")
    return Header(got, source, period, send_ns)


def _head(kind: int, source: int, period: int, send_ns: int) -> bytes:
    return HEADER.pack(kind, VERSION, source, period, send_ns)


# ---------------------------------------------------------------------- world state
@dataclass
class State:
    header: Header
    end: bool
    sim_time: float
    position: np.ndarray  # [N, 2] float32
    velocity: np.ndarray  # [N, 2] float32
    status: np.ndarray  # [N] uint8: ACTIVE, SENT_PREVIOUS bits

    @property
    def active(self) -> np.ndarray:
        return (self.status & ACTIVE).astype(bool)

    @property
    def sent_previous(self) -> np.ndarray:
        return (self.status & SENT_PREVIOUS).astype(bool)


def encode_state(period: int, send_ns: int, sim_time: float, position, velocity, status, end: bool = False) -> bytes:
    """``status`` ``[N]`` uint8 of :data:`ACTIVE` and :data:`SENT_PREVIOUS` bits."""
    n = len(position)
    body = np.concatenate([np.asarray(position, "<f4"), np.asarray(velocity, "<f4")], -1)
    status = np.asarray(status, np.uint8)
    return (
        _head(STATE, WORLD, period, send_ns)
        + _STATE.pack(n, END if end else 0, 0, sim_time)
        + body.tobytes()
        + status.tobytes()
    )


def decode_state(data: bytes) -> State:
    h = header(data, STATE)
    n, flags, _, sim_time = _STATE.unpack_from(data, HEADER.size)
    start = HEADER.size + _STATE.size
    if len(data) != start + 17 * n:
        raise BadInput(f"a world state of {n} robots is {start + 17 * n} bytes, not {len(data)}")
    body = np.frombuffer(data, "<f4", 4 * n, start).reshape(n, 4)
    status = np.frombuffer(data, np.uint8, n, start + 16 * n)
    return State(h, bool(flags & END), sim_time, body[:, :2], body[:, 2:], status)


# ---------------------------------------------------------------------- robot output
@dataclass
class Output:
    header: Header
    action: np.ndarray  # [2] float32
    message: np.ndarray  # [S, 6] float32 (converted from the wire dtype)


def output_size(slots: int, dtype: str) -> int:
    return HEADER.size + _OUTPUT.size + slots * 6 * DTYPES[dtype][1].itemsize


def encode_output(robot: int, period: int, send_ns: int, action, message, dtype: str = "float32") -> bytes:
    code, wire = DTYPES[dtype]
    message = np.zeros((0, 6)) if message is None else np.asarray(message).reshape(-1, 6)
    if wire.itemsize == 2:  # float16 saturates at its largest finite value, as the batched env's messages do
        message = np.clip(message, -FLOAT16_MAX, FLOAT16_MAX)
    action = np.asarray(action, np.float32).reshape(2)
    return (
        _head(OUTPUT, robot, period, send_ns)
        + _OUTPUT.pack(code, len(message), 0, float(action[0]), float(action[1]))
        + message.astype(wire).tobytes()
    )


def decode_output(data: bytes) -> Output:
    h = header(data, OUTPUT)
    code, slots, _, ux, uy = _OUTPUT.unpack_from(data, HEADER.size)
    if code not in _CODES:
        raise BadInput(f"robot {h.source}'s output has message dtype code {code}: expected one of {sorted(_CODES)}")
    name, wire = _CODES[code]
    if len(data) != output_size(slots, name):
        raise BadInput(f"robot {h.source}'s output is {len(data)} bytes, not {output_size(slots, name)}")
    message = np.frombuffer(data, wire, slots * 6, HEADER.size + _OUTPUT.size).astype(np.float32).reshape(slots, 6)
    return Output(h, np.array([ux, uy], np.float32), message)


# ---------------------------------------------------------------------- telemetry
@dataclass
class Telemetry:
    header: Header
    inference_us: float
    inference_cpu_us: float
    step_us: float
    rss_kb: int
    neighbours: int
    used: int
    dropped: int
    overflow: int
    messages: np.ndarray  # structured: sender, age_periods, age_ms


def encode_telemetry(
    robot, period, send_ns, inference_us, inference_cpu_us, step_us, rss_kb, neighbours, dropped, overflow, used
):
    """``used``: a structured array of (sender, age_periods, age_ms), see :data:`_USED`."""
    used = np.asarray(used, _USED)
    fields = (inference_us, inference_cpu_us, step_us, rss_kb, neighbours, len(used), dropped, overflow)
    return _head(TELEMETRY, robot, period, send_ns) + _TELEMETRY.pack(*fields) + used.tobytes()


def used_messages(count: int) -> np.ndarray:
    return np.zeros(count, _USED)


def decode_telemetry(data: bytes) -> Telemetry:
    h = header(data, TELEMETRY)
    fields = _TELEMETRY.unpack_from(data, HEADER.size)
    start = HEADER.size + _TELEMETRY.size
    if len(data) != start + _USED.itemsize * fields[5]:
        raise BadInput(f"robot {h.source}'s telemetry is {len(data)} bytes for {fields[5]} messages")
    return Telemetry(h, *fields, np.frombuffer(data, _USED, fields[5], start))


# ---------------------------------------------------------------------- hello
def encode_hello(robot: int, send_ns: int, info: dict) -> bytes:
    return _head(HELLO, robot, 0, send_ns) + json.dumps(info).encode()


def decode_hello(data: bytes) -> tuple[Header, dict]:
    h = header(data, HELLO)
    return h, json.loads(data[HEADER.size :].decode())
