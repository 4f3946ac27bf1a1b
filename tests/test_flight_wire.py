"""The byte layouts of flockrl.flight's messages: the offsets the wire module's docstring states."""

from __future__ import annotations

import struct

import numpy as np
import pytest

from flockrl.errors import BadInput
from flockrl.flight import wire

pytestmark = pytest.mark.fast  # the library layer: make test-fast


def test_header_fields_sit_at_the_documented_offsets():
    data = wire.encode_output(7, 123456, 1_700_000_000_123_456_789, [1.5, -2.0], np.zeros((2, 6)))
    assert data[0] == wire.OUTPUT and data[1] == wire.VERSION
    assert struct.unpack_from("<H", data, 2)[0] == 7
    assert struct.unpack_from("<I", data, 4)[0] == 123456
    assert struct.unpack_from("<q", data, 8)[0] == 1_700_000_000_123_456_789
    assert struct.unpack_from("<BB", data, 16) == (0, 2)
    assert struct.unpack_from("<2f", data, 20) == (1.5, -2.0)


@pytest.mark.parametrize("dtype,size", [("float32", 76), ("float16", 52)])
def test_output_round_trip_and_size(dtype, size):
    message = np.arange(12, dtype=np.float32).reshape(2, 6) / 7
    data = wire.encode_output(3, 9, 42, [0.25, 0.5], message, dtype)
    assert len(data) == size == wire.output_size(2, dtype)
    out = wire.decode_output(data)
    assert (out.header.source, out.header.period, out.header.send_ns) == (3, 9, 42)
    np.testing.assert_array_equal(out.action, [0.25, 0.5])
    expected = message.astype(np.float16).astype(np.float32) if dtype == "float16" else message
    np.testing.assert_array_equal(out.message, expected)
    wire_slots = np.frombuffer(data, "<f2" if dtype == "float16" else "<f4", 12, 28).reshape(2, 6)  # slot-major
    np.testing.assert_array_equal(wire_slots.astype(np.float32), expected)


def test_state_round_trip_and_layout():
    rng = np.random.default_rng(0)
    position, velocity = rng.normal(size=(5, 2)).astype(np.float32), rng.normal(size=(5, 2)).astype(np.float32)
    status = np.array([1, 3, 0, 2, 1], np.uint8)
    data = wire.encode_state(4, 99, 0.04, position, velocity, status)
    assert len(data) == 28 + 17 * 5
    np.testing.assert_array_equal(np.frombuffer(data, "<f4", 4, 28), [*position[0], *velocity[0]])
    state = wire.decode_state(data)
    np.testing.assert_array_equal(state.position, position)
    np.testing.assert_array_equal(state.velocity, velocity)
    assert state.active.tolist() == [True, True, False, False, True]
    assert state.sent_previous.tolist() == [False, True, False, True, False]
    assert not state.end and state.sim_time == 0.04
    assert wire.decode_state(wire.encode_state(5, 0, 0.0, position, velocity, status, end=True)).end


def test_telemetry_and_hello_round_trip():
    used = wire.used_messages(2)
    used[0], used[1] = (4, 1, 12.5), (6, 3, 150.0)
    data = wire.encode_telemetry(2, 8, 5, 31.5, 30.25, 80.0, 70000, 5, 3, 0, used)
    assert len(data) == 40 + 8 * 2 and struct.unpack_from("<f", data, 24)[0] == 80.0
    t = wire.decode_telemetry(data)
    assert (t.inference_us, t.inference_cpu_us, t.step_us, t.rss_kb, t.neighbours, t.used, t.dropped, t.overflow) == (
        31.5,
        30.25,
        80.0,
        70000,
        5,
        2,
        3,
        0,
    )
    assert t.messages["sender"].tolist() == [4, 6] and t.messages["age_periods"].tolist() == [1, 3]
    header, info = wire.decode_hello(wire.encode_hello(2, 5, {"imports": [], "K": 3}))
    assert header.source == 2 and info == {"imports": [], "K": 3}


@pytest.mark.parametrize(
    "data,match",
    [
        (b"\x02\x01", "shorter than the 16-byte"),
        (wire.encode_state(0, 0, 0.0, np.zeros((2, 2)), np.zeros((2, 2)), np.zeros(2)), "expected kind 2"),
        (wire.encode_output(1, 0, 0, [0, 0], np.zeros((2, 6)))[:-4], "is 72 bytes, not 76"),
        (bytes([2, 9]) + bytes(30), "version 9"),
    ],
)
def test_malformed_messages_are_refused_with_a_reason(data, match):
    with pytest.raises(BadInput, match=match):
        wire.decode_output(data)
