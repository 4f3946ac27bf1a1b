"""The transport: eclipse-zenoh sessions with explicit endpoints, and the key expressions.

Hermetic by default: multicast scouting is off, so a session meets only the endpoints it is
given. The world listens (``router`` mode) on ``tcp/127.0.0.1:<port>`` and its robots connect to
it (``client`` mode). Robots on other hosts connect to an endpoint the world (or a router of
their own site) listens on, e.g. ``tcp/192.168.1.10:7447``; two sites link through their routers
(``python -m flockrl.flight.transport --listen tcp/0.0.0.0:7448 --connect tcp/<world host>:7447``,
which runs a zenoh router until it is stopped, as ``zenohd`` would).

Keys (``<swarm>`` names one flight; byte layouts in :mod:`flockrl.flight.wire`)::

    flockrl/<swarm>/state              world -> robots, each period
    flockrl/<swarm>/robot/<id>         robot -> neighbours and world: action and message
    flockrl/<swarm>/telemetry/<id>     robot -> world: timing, message ages
    flockrl/<swarm>/hello/<id>         robot -> world, once ready
    flockrl/<swarm>/alive/<id>         liveliness token, held while the robot's session is open

Robots subscribe to ``flockrl/<swarm>/robot/*`` (the swarm's key expression) and to the state.
A ROS 2 node reaches the same keys through zenoh-bridge-ros2dds or rmw_zenoh as ``uint8[]``.
Imports zenoh and the standard library only.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
import time
from dataclasses import dataclass

import zenoh

from flockrl.errors import BadInput
from flockrl.options import ZENOH_MODES

MODES = ZENOH_MODES
PREFIX = "flockrl"


@dataclass(frozen=True)
class Keys:
    swarm: str

    def _key(self, *parts) -> str:
        return "/".join((PREFIX, self.swarm, *map(str, parts)))

    @property
    def state(self) -> str:
        return self._key("state")

    def robot(self, i: int | str = "*") -> str:
        return self._key("robot", i)

    def telemetry(self, i: int | str = "*") -> str:
        return self._key("telemetry", i)

    def hello(self, i: int | str = "*") -> str:
        return self._key("hello", i)

    def alive(self, i: int | str = "*") -> str:
        return self._key("alive", i)


def robot_of(key) -> int:
    """The robot id at the end of a key (``flockrl/s/robot/3`` -> 3)."""
    return int(str(key).rsplit("/", 1)[1])


def check_swarm(swarm: str) -> str:
    if not swarm or any(c in swarm for c in "/*$?#") or not swarm.isprintable():
        raise BadInput(f"swarm={swarm!r} is not allowed: expected a non-empty name without '/', '*', '$', '?', '#'")
    return swarm


def config(mode: str = "client", connect=(), listen=()) -> zenoh.Config:
    """A zenoh config: ``mode``, explicit ``connect`` and ``listen`` endpoints, no multicast scouting."""
    if mode not in MODES:
        raise BadInput(f"mode={mode!r} is not allowed: expected one of {MODES}")
    for name, endpoints in (("connect", connect), ("listen", listen)):
        for endpoint in endpoints:
            if not isinstance(endpoint, str) or "/" not in endpoint:
                raise BadInput(
                    f"{name} endpoint {endpoint!r} is not allowed: expected a locator such as tcp/127.0.0.1:7447"
                )
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(mode))
    c.insert_json5("connect/endpoints", json.dumps(list(connect)))
    c.insert_json5("listen/endpoints", json.dumps(list(listen)))
    c.insert_json5("scouting/multicast/enabled", "false")
    return c


def open_session(mode: str = "client", connect=(), listen=(), timeout_s: float = 30.0) -> zenoh.Session:
    """Open a session, retrying for ``timeout_s`` while a client finds no endpoint to connect to."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            return zenoh.open(config(mode, connect, listen))
        except zenoh.ZError as err:
            if time.monotonic() > deadline or mode != "client":
                where = f"connect={list(connect)} listen={list(listen)}"
                raise BadInput(f"zenoh could not open a {mode} session ({where}): {err}") from None
            time.sleep(0.1)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m flockrl.flight.transport", description="a zenoh router")
    parser.add_argument("--listen", nargs="+", required=True, help="endpoints to listen on")
    parser.add_argument("--connect", nargs="*", default=[], help="routers to link with")
    args = parser.parse_args(argv)
    try:
        session = open_session("router", args.connect, args.listen)
    except BadInput as err:
        print(f"flockrl.flight.transport: {err}", file=sys.stderr)
        return 2
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    print(f"router listening on {args.listen}", flush=True)
    stop.wait()
    session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
