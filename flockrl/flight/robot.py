"""One robot: ``python -m flockrl.flight.robot --id I --model DIR [--swarm S] [--connect EP ...]``.

It imports numpy, onnxruntime and zenoh only (no torch, torchrl, tensordict or hydra; its hello
reports its own ``sys.modules``). Once its model is loaded and warmed up it holds the liveliness
token ``alive/<id>`` and says hello; then, each control period n, on the world's state:

1. it senses the robots within R (the state is what motion capture broadcasts: every robot's
   position and velocity) and puts the M nearest in the model's slots;
2. for each of them it takes the newest message of a period before n, and drops it when it is
   older than ``max_age`` periods (age n - p; 1 is the previous period's, what Algorithm 1 uses);
   at n = 0 every neighbour's message is zeros, as the env's history at reset. In lockstep it
   first waits (up to ``wait_timeout``) for the period n - 1 messages of the neighbours the world
   says sent one (unless it flew no period n - 1 itself: a robot that just joined heard none);
3. it runs the model and publishes its action and message (``robot/<id>``), then its telemetry
   (inference and step time, peak RSS, the ages of the messages it used).

It ends on the world's last state, when the world's liveliness token goes, or after
``idle_timeout`` seconds without a state. Layouts: :mod:`flockrl.flight.wire`.
"""

from __future__ import annotations

import argparse
import hashlib
import os
import resource
import socket
import sys
import threading
import time
from collections import deque

import numpy as np

from flockrl.errors import BadInput
from flockrl.flight import transport, wire
from flockrl.flight.controller import OnnxController
from flockrl.flight.manifest import model_path

#: Modules a robot must not load: checked in its own sys.modules and reported in its hello.
FORBIDDEN = ("torch", "torchrl", "tensordict", "hydra")
_KEEP = 4  # messages kept per sender


def imported(names=FORBIDDEN) -> list[str]:
    """Which of ``names`` (top-level packages) this process has imported."""
    return sorted({m.split(".")[0] for m in sys.modules} & set(names))


def process_age_s() -> float | None:
    """Seconds since this process started (Linux: /proc), or None where that cannot be read."""
    try:
        with open("/proc/self/stat") as f:
            start_ticks = int(f.read().rsplit(")", 1)[1].split()[19])
        with open("/proc/uptime") as f:
            uptime = float(f.read().split()[0])
        return uptime - start_ticks / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return None


def peak_rss_kb() -> int:
    """This process's peak resident set (VmHWM, kB). Not getrusage's ru_maxrss: on Linux that
    survives exec, so a robot started by the world would report the world's (torch-sized) peak."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1])
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss


class Robot:
    """The robot's session, inbox and loop; see the module docstring."""

    def __init__(
        self,
        robot_id,
        model,
        swarm="flockrl",
        mode="client",
        connect=(),
        listen=(),
        max_age=3,
        lockstep=False,
        wait_timeout=10.0,
        idle_timeout=60.0,
        threads=1,
    ):
        if not isinstance(robot_id, int) or not 0 <= robot_id < wire.WORLD:
            raise BadInput(f"id={robot_id!r} is not allowed: expected an integer in [0, {wire.WORLD - 1}]")
        if not isinstance(max_age, int) or max_age < 1:
            raise BadInput(f"max_age={max_age!r} is not allowed: expected an integer >= 1 (periods; 1 = ideal only)")
        self.id, self.max_age, self.lockstep = robot_id, max_age, lockstep
        self.wait_timeout, self.idle_timeout = wait_timeout, idle_timeout
        self.controller = OnnxController(model, threads=threads)
        m = self.controller.manifest
        self.dtype, self.K = m["message"]["dtype"], m["K"]
        self.sha256 = hashlib.sha256(model_path(m).read_bytes()).hexdigest()
        self.inputs = self.controller.inputs()
        self.model = self.controller.bind(self.inputs)
        self.model.run()  # warm-up: onnxruntime allocates on the first run
        self.keys = transport.Keys(transport.check_swarm(swarm))
        self.cond = threading.Condition()
        self.state: wire.State | None = None
        self.state_arrival_ns = 0
        self.inbox: dict[int, deque] = {}
        self.world_gone = False
        self.session = transport.open_session(mode, connect, listen)
        s = self.session
        self._subs = [
            s.declare_subscriber(self.keys.state, self._on_state),
            s.declare_subscriber(self.keys.robot(), self._on_output),
            s.liveliness().declare_subscriber(self.keys.alive("world"), self._on_world),
        ]
        self.out = s.declare_publisher(self.keys.robot(self.id))
        self.telemetry = s.declare_publisher(self.keys.telemetry(self.id))
        self.token = s.liveliness().declare_token(self.keys.alive(self.id))

    # ---------------------------------------------------------------- callbacks (zenoh threads)
    def _on_state(self, sample) -> None:
        state = wire.decode_state(sample.payload.to_bytes())
        with self.cond:
            if self.state is None or state.header.period >= self.state.header.period or state.end:
                self.state, self.state_arrival_ns = state, time.perf_counter_ns()
                self.cond.notify_all()

    def _on_output(self, sample) -> None:
        out = wire.decode_output(sample.payload.to_bytes())
        sender = out.header.source
        if sender == self.id:
            return
        with self.cond:
            queue = self.inbox.setdefault(sender, deque(maxlen=_KEEP))
            if queue and out.header.period < queue[-1].header.period:  # a restarted sender counts anew
                queue.clear()
            queue.append(out)
            self.cond.notify_all()

    def _on_world(self, sample) -> None:
        if sample.kind == transport.zenoh.SampleKind.DELETE:
            with self.cond:
                self.world_gone = True
                self.cond.notify_all()

    # ---------------------------------------------------------------------------- loop
    def _newest_before(self, sender: int, period: int) -> wire.Output | None:
        for out in reversed(self.inbox.get(sender, ())):
            if out.header.period < period:
                return out
        return None

    def _wait_messages(self, state: wire.State, near: np.ndarray) -> None:
        """Lockstep: until every neighbour whose period n - 1 output reached the world has reached us."""
        n = state.header.period
        sent = state.sent_previous
        expected = [int(j) for j in near if sent[j]]

        def ready():
            return all((m := self._newest_before(j, n)) is not None and m.header.period == n - 1 for j in expected)

        self.cond.wait_for(lambda: ready() or self.world_gone, timeout=self.wait_timeout)

    def _news(self) -> bool:
        """A state not yet flown, the last one, or the world gone (under ``cond``)."""
        state = self.state
        return self.world_gone or (state is not None and (state.header.period > self.last or state.end))

    def hello(self) -> None:
        info = {
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "K": self.K,
            "model_sha256": self.sha256,
            "start_s": process_age_s(),
            "rss_kb": peak_rss_kb(),
            "imports": imported(),
            "modules": len(sys.modules),
        }
        self.session.put(self.keys.hello(self.id), wire.encode_hello(self.id, time.time_ns(), info))

    def run(self) -> int:
        """Fly until the world ends the flight; returns the periods flown."""
        self.last, flown, next_hello = -1, 0, 0.0
        while True:
            with self.cond:
                if self.state is None and time.monotonic() >= next_hello:  # until the world has heard us
                    self.hello()
                    next_hello = time.monotonic() + 0.5
                fresh = self.cond.wait_for(self._news, timeout=0.5 if self.state is None else self.idle_timeout)
                if self.world_gone or (self.state is not None and self.state.end):
                    return flown
                if not fresh:
                    if self.state is None:
                        continue
                    raise BadInput(f"robot {self.id}: no state from the world for {self.idle_timeout} s")
                state, arrival = self.state, self.state_arrival_ns
                n = state.header.period
                near = self.inputs.fill(self.id, state.position, state.velocity)
                if self.lockstep and n > 0 and self.last == n - 1:  # a robot that just joined heard nothing yet
                    self._wait_messages(state, near)
                used = wire.used_messages(len(near))
                count, dropped, now_ns = 0, 0, time.time_ns()
                for slot, j in enumerate(near):
                    if n == 0:
                        self.inputs.set_message(slot, None)
                        continue
                    m = self._newest_before(int(j), n)
                    if m is None or n - m.header.period > self.max_age:
                        dropped += 1
                        continue
                    self.inputs.set_message(slot, m.message)
                    used[count] = (j, n - m.header.period, (now_ns - m.header.send_ns) / 1e6)
                    count += 1
            t0, c0 = time.perf_counter_ns(), time.thread_time_ns()
            self.model.run()
            t1, c1 = time.perf_counter_ns(), time.thread_time_ns()
            msg = self.model.message[0] if self.model.message is not None else None
            self.out.put(wire.encode_output(self.id, n, time.time_ns(), self.model.action[0], msg, self.dtype))
            t2 = time.perf_counter_ns()
            rss = peak_rss_kb()
            self.telemetry.put(
                wire.encode_telemetry(
                    self.id,
                    n,
                    time.time_ns(),
                    (t1 - t0) / 1e3,
                    (c1 - c0) / 1e3,
                    (t2 - arrival) / 1e3,
                    rss,
                    len(near),
                    dropped,
                    self.inputs.overflow,
                    used[:count],
                )
            )
            self.last, flown = n, flown + 1

    def close(self) -> None:
        self.token.undeclare()
        self.session.close()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m flockrl.flight.robot", description="one robot of a flight")
    parser.add_argument("--id", type=int, required=True)
    parser.add_argument("--model", required=True, help="the folder (or manifest.json) of an ONNX export")
    parser.add_argument("--swarm", default="flockrl")
    parser.add_argument("--mode", default="client", choices=transport.MODES)
    parser.add_argument("--connect", nargs="*", default=["tcp/127.0.0.1:7447"], help="zenoh endpoints")
    parser.add_argument("--listen", nargs="*", default=[])
    parser.add_argument("--max-age", type=int, default=3, help="periods after which a message is dropped")
    parser.add_argument("--lockstep", action="store_true", help="wait for the neighbours' messages each period")
    parser.add_argument("--wait-timeout", type=float, default=10.0)
    parser.add_argument("--idle-timeout", type=float, default=60.0)
    args = parser.parse_args(argv)
    try:
        robot = Robot(
            args.id,
            args.model,
            args.swarm,
            args.mode,
            args.connect,
            args.listen,
            args.max_age,
            args.lockstep,
            args.wait_timeout,
            args.idle_timeout,
        )
        try:
            robot.run()
        finally:
            robot.close()
    except BadInput as err:
        print(f"flockrl.flight.robot {args.id}: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
