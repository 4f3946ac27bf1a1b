"""The schemas of flight and watching: ``export`` (flockrl-export), ``fly`` (flockrl-fly) and the
``viewer`` group (a run watched live). Values in conf/config.yaml and conf/viewer/; each checks
its fields when it is made, with the rules flockrl.flight's functions check too
(:mod:`flockrl.flight.plan`, whose FlightConfig is the ``fly`` options with the library's
defaults). Torch-free.
"""

from __future__ import annotations

from dataclasses import dataclass

from omegaconf import MISSING

from flockrl.errors import check, integer, number, require
from flockrl.flight.plan import FlightConfig, check_export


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
class FlyConfig(FlightConfig):
    """flockrl-fly: the controller flown as one process per robot over zenoh, a world process
    standing in for physics and motion capture (flockrl.flight.world).

    The flight's settings are the library's :class:`~flockrl.flight.plan.FlightConfig`; this adds
    the robots (the scenario's n_agents) and the live view."""

    robots: int = 10  # robot processes: the flight's N
    live: bool = False  # stream the flight live through foxglove-sdk (at viewer.host and viewer.port)

    def __post_init__(self):
        super().__post_init__()
        self.faults(self.robots)
