"""The robot process: what it imports, its start and memory, and how it picks its neighbours' messages."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
import uuid

import numpy as np
import pytest

from flockrl.errors import BadInput
from flockrl.flight import transport, wire
from flockrl.flight.controller import OnnxController
from flockrl.flight.export import export
from flockrl.flight.fleet import WorldLink, free_endpoint
from flockrl.flight.robot import FORBIDDEN, Robot
from tests.flight_support import flown


def test_robot_module_imports_no_torch():
    code = "import json, sys; import flockrl.flight.robot; print(json.dumps(sorted(sys.modules)))"
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    modules = {m.split(".")[0] for m in json.loads(done.stdout)}
    assert not modules & set(FORBIDDEN)
    assert {"numpy", "onnxruntime", "zenoh"} <= modules  # the control: the robot's own stack is there


@pytest.fixture
def model(tmp_path):
    export(*flown(), tmp_path / "model")
    return tmp_path / "model"


@pytest.fixture
def link():
    endpoint = free_endpoint()
    world = WorldLink(f"test-{uuid.uuid4().hex[:8]}", [endpoint])
    world.endpoint = endpoint
    yield world
    world.close()


def _telemetry(link: WorldLink, period: int, timeout: float = 10.0) -> wire.Telemetry:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        with link.cond:
            for t in link.telemetry:
                if t.header.period == period:
                    return t
        time.sleep(0.005)
    raise AssertionError(f"no telemetry of period {period}")


def test_robot_uses_the_newest_message_and_drops_it_after_max_age(model, link):
    robot = Robot(0, model, link.keys.swarm, connect=[link.endpoint], max_age=2)
    thread = threading.Thread(target=robot.run, daemon=True)
    thread.start()
    assert not link.wait_hellos([0], {}, 10.0)
    neighbour = transport.open_session("client", [link.endpoint])
    position = np.array([[0, 0], [0.6, 0.1], [5, 5]], np.float32)  # 1 is within R of 0, 2 is not
    velocity = np.array([[1, 0], [0, 1], [0, 0]], np.float32)
    status = np.full(3, wire.ACTIVE, np.uint8)
    message = np.full((2, 6), 0.3, np.float32)
    try:
        link.publish_state(0, 0.0, position, velocity, status)
        t0 = _telemetry(link, 0)
        assert (t0.neighbours, t0.used, t0.dropped) == (1, 0, 0)  # period 0: zeros, as the env's reset
        neighbour.put(link.keys.robot(1), wire.encode_output(1, 0, time.time_ns(), [0, 0], message))
        time.sleep(0.2)
        link.publish_state(1, 0.01, position, velocity, status)
        t1 = _telemetry(link, 1)
        assert t1.used == 1 and t1.messages["sender"].tolist() == [1] and t1.messages["age_periods"].tolist() == [1]
        controller = OnnxController(model)  # the action published is the model's on that message
        inputs = controller.inputs()
        inputs.fill(0, position, velocity)
        inputs.set_message(0, message)
        with link.cond:
            sent = link.outputs[1][0]
        np.testing.assert_array_equal(sent.action, controller.step(*inputs.arrays())[0][0])
        link.publish_state(2, 0.02, position, velocity, status)  # the neighbour is silent from here
        assert _telemetry(link, 2).messages["age_periods"].tolist() == [2]  # max_age = 2: still used
        link.publish_state(3, 0.03, position, velocity, status)
        t3 = _telemetry(link, 3)
        assert (t3.used, t3.dropped) == (0, 1)
        link.publish_state(4, 0.04, position, velocity, np.zeros(3, np.uint8), end=True)
        thread.join(10.0)
        assert not thread.is_alive()
    finally:
        neighbour.close()
        robot.close()


def _start_robot(model, link, robot_id=0):
    cmd = [
        sys.executable,
        "-m",
        "flockrl.flight.robot",
        "--id",
        str(robot_id),
        "--model",
        str(model),
        "--swarm",
        link.keys.swarm,
        "--connect",
        link.endpoint,
    ]
    started = time.monotonic()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    missing = link.wait_hellos([robot_id], {}, 30.0)
    return proc, started, missing


def _end(link, proc):
    link.publish_state(1, 0.0, np.zeros((2, 2)), np.zeros((2, 2)), np.zeros(2, np.uint8), end=True)
    assert proc.wait(10) == 0


def test_robot_process_starts_small_and_without_torch(model, link):
    proc, started, missing = _start_robot(model, link)
    assert not missing, proc.communicate(timeout=5)[0]
    arrival, info = link.hellos[0]
    assert info["imports"] == [] and info["K"] == 3
    assert info["rss_kb"] < 100 * 1024  # the 100 MB target, read from the robot's own VmHWM
    assert arrival - started < 5.0  # start to ready; the 1.5 s target is checked on a quiet machine (slow test)
    _end(link, proc)


@pytest.mark.slow
def test_robot_process_meets_its_start_target(model, link):
    times = []
    for _ in range(3):
        proc, started, missing = _start_robot(model, link)
        assert not missing
        times.append(link.hellos[0][0] - started)
        _end(link, proc)
        link.hellos.clear()
    assert min(times) <= 1.5, times


def test_bad_robot_arguments_are_one_line(model):
    done = subprocess.run(
        [sys.executable, "-m", "flockrl.flight.robot", "--id", "0", "--model", "/no/such/model"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 2 and len(done.stderr.strip().splitlines()) == 1 and "/no/such/model" in done.stderr
    with pytest.raises(BadInput, match="max_age=0"):
        Robot(0, model, max_age=0)
    with pytest.raises(BadInput, match="swarm='a/b'"):
        Robot(0, model, swarm="a/b")
