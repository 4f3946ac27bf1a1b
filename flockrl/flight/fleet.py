"""The world's side of the transport and of the robot processes.

:class:`WorldLink` is the world's zenoh session (a router, listening on the flight's endpoints):
it publishes the state each period and collects what robots send (outputs, telemetry, hellos,
liveliness). :class:`Fleet` starts, kills and restarts the robot processes this machine runs
(``python -m flockrl.flight.robot``), each logging to ``<out_dir>/robots/robot_<id>.log``.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

from flockrl.errors import BadInput
from flockrl.flight import transport, wire


def free_endpoint(host: str = "127.0.0.1") -> str:
    """A TCP endpoint on ``host`` whose port was free a moment ago."""
    with socket.socket() as s:
        s.bind((host, 0))
        return f"tcp/{host}:{s.getsockname()[1]}"


class WorldLink:
    """The world's session: state out; outputs, telemetry, hellos and liveliness in."""

    def __init__(self, swarm: str, listen: list[str], connect: list[str] = ()):
        self.keys = transport.Keys(transport.check_swarm(swarm))
        self.session = transport.open_session("router", connect, listen)
        self.cond = threading.Condition()
        self.outputs: dict[int, dict[int, wire.Output]] = defaultdict(dict)  # period -> robot -> output
        self.telemetry: list[wire.Telemetry] = []
        self.hellos: dict[int, tuple[float, dict]] = {}  # robot -> (arrival, info), the latest
        self.alive: set[int] = set()
        self.closed_periods = -1  # outputs of periods up to this one are no longer kept
        self.bad: list[str] = []  # messages that did not decode
        s = self.session
        self._subs = [
            s.declare_subscriber(self.keys.robot(), self._on_output),
            s.declare_subscriber(self.keys.telemetry(), self._on_telemetry),
            s.declare_subscriber(self.keys.hello(), self._on_hello),
            s.liveliness().declare_subscriber(self.keys.alive(), self._on_alive, history=True),
        ]
        self.state = s.declare_publisher(self.keys.state)
        self.token = s.liveliness().declare_token(self.keys.alive("world"))

    def _decode(self, decode, sample):
        try:
            return decode(sample.payload.to_bytes())
        except BadInput as err:
            with self.cond:
                self.bad.append(f"{sample.key_expr}: {err}")
            return None

    def _on_output(self, sample) -> None:
        out = self._decode(wire.decode_output, sample)
        if out is not None:
            with self.cond:
                if out.header.period > self.closed_periods:
                    self.outputs[out.header.period][out.header.source] = out
                    self.cond.notify_all()

    def _on_telemetry(self, sample) -> None:
        t = self._decode(wire.decode_telemetry, sample)
        if t is not None:
            with self.cond:
                self.telemetry.append(t)

    def _on_hello(self, sample) -> None:
        decoded = self._decode(wire.decode_hello, sample)
        if decoded is not None:
            with self.cond:
                self.hellos[decoded[0].source] = (time.monotonic(), decoded[1])
                self.cond.notify_all()

    def _on_alive(self, sample) -> None:
        name = str(sample.key_expr).rsplit("/", 1)[1]
        if name.isdigit():
            with self.cond:
                (self.alive.add if sample.kind == transport.zenoh.SampleKind.PUT else self.alive.discard)(int(name))
                self.cond.notify_all()

    def publish_state(self, period, sim_time, position, velocity, status, end=False) -> int:
        now = time.time_ns()
        self.state.put(wire.encode_state(period, now, sim_time, position, velocity, status, end))
        return now

    def wait_outputs(self, period: int, robots, deadline: float) -> dict[int, wire.Output]:
        """The outputs of ``period`` once every one of ``robots`` sent one, or at ``deadline`` (monotonic)."""
        want = set(robots)
        with self.cond:
            self.cond.wait_for(lambda: want <= set(self.outputs[period]), timeout=max(0.0, deadline - time.monotonic()))
            return dict(self.outputs[period])

    def close_period(self, period: int) -> dict[int, wire.Output]:
        """What arrived for ``period``; later outputs of it are ignored (a deadline miss)."""
        with self.cond:
            self.closed_periods = max(self.closed_periods, period)
            return self.outputs.pop(period, {})

    def take_telemetry(self) -> list[wire.Telemetry]:
        with self.cond:
            out, self.telemetry = self.telemetry, []
            return out

    def wait_hellos(self, robots, since: dict[int, float], timeout: float) -> set[int]:
        """Wait until each of ``robots`` has said hello after ``since[robot]``; returns those that did not."""

        def missing():
            return {i for i in robots if i not in self.hellos or self.hellos[i][0] < since.get(i, 0.0)}

        with self.cond:
            self.cond.wait_for(lambda: not missing(), timeout=timeout)
            return missing()

    def close(self) -> None:
        self.token.undeclare()
        self.session.close()


class Fleet:
    """The robot processes started here."""

    def __init__(self, model_dir: Path, swarm: str, connect: list[str], log_dir: Path, max_age: int, lockstep: bool):
        self.model_dir, self.swarm, self.connect = model_dir, swarm, connect
        self.log_dir, self.max_age, self.lockstep = log_dir, max_age, lockstep
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.procs: dict[int, subprocess.Popen] = {}
        self.started: dict[int, float] = {}  # robot -> monotonic time of its (latest) start
        self.start_times: list[tuple[int, float]] = []  # (robot, start-to-hello seconds), filled by ready()
        self.killed: dict[int, int] = {}  # robot -> exit status of the process kill_at ended

    def start(self, robot: int) -> None:
        cmd = [
            sys.executable,
            "-m",
            "flockrl.flight.robot",
            "--id",
            str(robot),
            "--model",
            str(self.model_dir),
            "--swarm",
            self.swarm,
            "--connect",
            *self.connect,
            "--max-age",
            str(self.max_age),
        ] + (["--lockstep"] if self.lockstep else [])
        env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
        log = open(self.log_dir / f"robot_{robot}.log", "ab")
        self.started[robot] = time.monotonic()
        self.procs[robot] = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env)
        log.close()

    def ready(self, robots, hellos: dict[int, tuple[float, dict]]) -> None:
        for robot in robots:
            if robot in self.started and robot in hellos:
                self.start_times.append((robot, hellos[robot][0] - self.started[robot]))

    def kill(self, robot: int) -> None:
        proc = self.procs.get(robot)
        if proc is None:
            raise BadInput(f"kill_at names robot {robot}, which this world did not start: it can kill only its own")
        proc.send_signal(signal.SIGKILL)
        self.killed[robot] = proc.wait()

    def exited(self) -> dict[int, int]:
        """The robots whose process has ended, and its exit status."""
        return {i: p.returncode for i, p in self.procs.items() if p.poll() is not None}

    def stop(self, timeout: float = 10.0) -> dict[int, int]:
        """Wait for every process to end (the world has sent its last state), then kill the stragglers."""
        deadline = time.monotonic() + timeout
        for proc in self.procs.values():
            try:
                proc.wait(max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        return {i: p.returncode for i, p in self.procs.items()}


def percentiles(values, qs=(50, 99)) -> dict[str, float | None]:
    values = np.asarray(list(values), np.float64)
    if values.size == 0:
        return {f"p{q}": None for q in qs}
    return {f"p{q}": float(np.percentile(values, q)) for q in qs}
