"""The schemas of flight and watching: ``export`` (flockrl-export), ``fly`` (flockrl-fly) and the
``viewer`` group (a run watched live). Values in conf/config.yaml and conf/viewer/; each checks
its fields when it is made, with the rules flockrl.flight's functions check too
(:mod:`flockrl.flight.plan`). Torch-free.
"""

from __future__ import annotations

from dataclasses import dataclass

from omegaconf import MISSING

from flockrl.errors import check, integer, number, require
from flockrl.flight.plan import check_export, check_flight


@dataclass
class ViewerConfig:
    """Watching a run live: none, or foxglove (foxglove-sdk's WebSocket server: open
    ws://HOST:PORT in Foxglove; pip install 'flockrl[fly]')."""

    name: str = MISSING
    host: str = MISSING  # the address the server listens on
    port: int = MISSING  # its port (0: a free one, printed)
    max_hz: float = MISSING  # scenes sent per second at most

    def __post_init__(self):
        check(
            "viewer",
            [
                (isinstance(self.host, str) and bool(self.host), "host", self.host, "a host name or address"),
                (integer(self.port, 0, 65535), "port", self.port, "a port in [0, 65535] (0: a free one)"),
                (number(self.max_hz, 0, 1000, above=True), "max_hz", self.max_hz, "a rate in (0, 1000] Hz"),
            ],
        )


@dataclass
class ExportConfig:
    """flockrl-export: the per-agent step of a checkpoint's GNN as a standalone controller, with
    its manifest (flockrl.flight.export); the messages' floats are comms.message_dtype."""

    format: str = MISSING  # onnx (run by onnxruntime) or c (one dependency-free C99 file, weights inlined)
    max_neighbours: int = MISSING  # M: the neighbour slots the model takes (the nearest within R are kept)
    out: str | None = MISSING  # the folder written; null: <run dir>/model

    def __post_init__(self):
        check_export(self.format, self.max_neighbours, prefix="export.")
        require(self.out is None or bool(self.out), "export.out", self.out, "a folder, or null for <run dir>/model")


@dataclass
class FlyConfig:
    """flockrl-fly: the controller flown as one process per robot over zenoh, a world process
    standing in for physics and motion capture (flockrl.flight.world)."""

    mode: str = MISSING  # lockstep (every period waits for every robot) or realtime (a wall-clock period)
    robots: int = MISSING  # robot processes: the flight's N
    steps: int = MISSING  # lockstep: the flight's periods
    seconds: float = MISSING  # realtime: the flight's wall-clock length
    rate_hz: float = MISSING  # realtime: periods per second, each advancing the flight by the scenario's dt
    max_age: int = MISSING  # periods after which a neighbour's message is too old to use
    max_neighbours: int = MISSING  # the exported model's neighbour slots (M)
    kill_at: dict[int, int] = MISSING  # robot: period, SIGKILL it then ({3: 40})
    restart_at: dict[int, int] = MISSING  # robot: period, start it again then (after its kill_at)
    start: list[int] | None = MISSING  # the robots this world starts; null: all (the others join from elsewhere)
    listen: list[str] = MISSING  # zenoh endpoints the world listens on; []: a free port on 127.0.0.1
    swarm: str | None = MISSING  # the swarm's key prefix (robots started elsewhere need it); null: a fresh one
    live: bool = MISSING  # stream the flight live through foxglove-sdk (at viewer.host and viewer.port)
    ready_timeout: float = MISSING  # seconds the robots have to say hello
    lockstep_timeout: float = MISSING  # lockstep: seconds a robot may stay silent before it is dropped

    def __post_init__(self):
        start = None if self.start is None else list(self.start)
        check_flight(
            self.mode,
            self.robots,
            self.steps,
            self.seconds,
            self.rate_hz,
            self.max_age,
            dict(self.kill_at),
            dict(self.restart_at),
            start,
            prefix="fly.",
        )
        check_export("onnx", self.max_neighbours, prefix="fly.")
        check(
            "fly",
            [
                (
                    all(isinstance(e, str) and "/" in e for e in self.listen),
                    "listen",
                    list(self.listen),
                    "zenoh endpoints such as tcp/127.0.0.1:7447",
                ),
                (self.swarm is None or bool(self.swarm), "swarm", self.swarm, "a key prefix, or null"),
                (number(self.ready_timeout, 0, above=True), "ready_timeout", self.ready_timeout, "seconds > 0"),
                (
                    number(self.lockstep_timeout, 0, above=True),
                    "lockstep_timeout",
                    self.lockstep_timeout,
                    "seconds > 0",
                ),
            ],
        )
