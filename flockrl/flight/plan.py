"""What a flight or an export may be asked, checked once for both surfaces: :class:`FlightConfig`,
the flight's settings (:class:`flockrl.flight.world.Flight` takes them; flockrl-fly's ``fly.*``
options are them, with the app's ``fly.robots`` and ``fly.live``), and :func:`check_export`
(:func:`flockrl.flight.export.export` and flockrl-export's ``export.*``). Torch-free."""

from __future__ import annotations

from dataclasses import dataclass, field

from flockrl.errors import check, integer, number, require
from flockrl.options import EXPORT_FORMATS, FLIGHT_MODES

#: The largest neighbour count a model takes (a flight needs far fewer).
MAX_NEIGHBOURS = 4096
MAX_RATE_HZ = 1000.0


def check_export(format: str, max_neighbours: int, prefix: str = "") -> None:
    require(format in EXPORT_FORMATS, f"{prefix}format", format, f"one of {EXPORT_FORMATS}")
    require(
        integer(max_neighbours, 1, MAX_NEIGHBOURS),
        f"{prefix}max_neighbours",
        max_neighbours,
        f"an integer in [1, {MAX_NEIGHBOURS}]",
    )


@dataclass
class FlightConfig:
    """How a flight flies: its mode and length, the robots' message age limit and neighbour slots,
    its faults, where its world listens and how long it waits. Each value is checked when the
    config is made, and named as flockrl-fly's option (``fly.mode``, ...).

    Args:
        mode (str, optional): ``"lockstep"`` (each period waits for every robot: the flight is the
            batched env's computation) or ``"realtime"`` (a wall-clock period of 1 / rate_hz).
            Default: ``"lockstep"``.
        steps (int, optional): lockstep: the flight's periods. Default: 200.
        seconds (float, optional): realtime: the flight's wall-clock length. Default: 30.0.
        rate_hz (float, optional): realtime: periods per second, each advancing the flight by the
            scenario's dt. Default: 20.0.
        max_age (int, optional): periods after which a neighbour's message is too old to use.
            Default: 3.
        max_neighbours (int, optional): the exported model's neighbour slots M (the nearest within
            R are kept). Default: 32.
        kill_at (dict[int, int], optional): robot: period, SIGKILL that robot then (the others fly
            on; its body keeps its last command). Default: ``{}``.
        restart_at (dict[int, int], optional): robot: period, start it again then (after its
            kill_at); it rejoins once it says hello. Default: ``{}``.
        start (list[int] | None, optional): the robots the world starts; the others are started
            elsewhere and connect to ``listen``. Default: None (all).
        listen (list[str], optional): the zenoh endpoints the world listens on. Default: ``[]``
            (a free port on 127.0.0.1).
        swarm (str | None, optional): the swarm's key prefix (robots started elsewhere need it).
            Default: None (a fresh one).
        ready_timeout (float, optional): seconds the robots have to say hello. Default: 60.0.
        lockstep_timeout (float, optional): lockstep: seconds a robot may stay silent before it is
            dropped for the rest of the flight. Default: 10.0.

    Examples:
        >>> FlightConfig(mode="realtime", seconds=2.0, rate_hz=20.0).periods
        40
        >>> FlightConfig(steps=50, kill_at={2: 10}, restart_at={2: 30}).faults(robots=6)
        ({2: 10}, {2: 30}, [0, 1, 2, 3, 4, 5])
    """

    mode: str = "lockstep"  # lockstep (every period waits for every robot) or realtime (a wall-clock period)
    steps: int = 200  # lockstep: the flight's periods
    seconds: float = 30.0  # realtime: the flight's wall-clock length
    rate_hz: float = 20.0  # realtime: periods per second, each advancing the flight by the scenario's dt
    max_age: int = 3  # periods after which a neighbour's message is too old to use
    max_neighbours: int = 32  # the exported model's neighbour slots (M)
    kill_at: dict[int, int] = field(default_factory=dict)  # robot: period, SIGKILL it then ({3: 40})
    restart_at: dict[int, int] = field(default_factory=dict)  # robot: period, start it again then (after its kill_at)
    start: list[int] | None = None  # the robots this world starts; null: all (the others join from elsewhere)
    listen: list[str] = field(
        default_factory=list
    )  # zenoh endpoints the world listens on; []: a free port on 127.0.0.1
    swarm: str | None = None  # the swarm's key prefix (robots started elsewhere need it); null: a fresh one
    ready_timeout: float = 60.0  # seconds the robots have to say hello
    lockstep_timeout: float = 10.0  # lockstep: seconds a robot may stay silent before it is dropped

    def __post_init__(self):
        lockstep = self.mode == "lockstep"
        check(
            "fly",
            [
                (self.mode in FLIGHT_MODES, "mode", self.mode, f"one of {FLIGHT_MODES}"),
                (not lockstep or integer(self.steps, 1), "steps", self.steps, "an integer >= 1 (a lockstep flight)"),
                (
                    lockstep or number(self.seconds, 0, above=True),
                    "seconds",
                    self.seconds,
                    "a duration > 0 s (a realtime flight)",
                ),
                (
                    number(self.rate_hz, 0, MAX_RATE_HZ, above=True),
                    "rate_hz",
                    self.rate_hz,
                    f"a rate in (0, {MAX_RATE_HZ:g}] Hz",
                ),
                (integer(self.max_age, 1), "max_age", self.max_age, "an integer >= 1 (periods)"),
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
        check_export("onnx", self.max_neighbours, prefix="fly.")

    @property
    def periods(self) -> int:
        """The flight's periods: ``steps`` in lockstep, ``seconds`` x ``rate_hz`` in realtime."""
        return self.steps if self.mode == "lockstep" else max(1, round(self.seconds * self.rate_hz))

    def faults(self, robots: int) -> tuple[dict[int, int], dict[int, int], list[int]]:
        """The kill and restart periods and the robots the world starts, in a flight of ``robots``
        robots, or a BadInput naming the value.

        Args:
            robots (int): the flight's robots (its scenario's n_agents), at least 2.
        """
        require(integer(robots, 2), "fly.robots", robots, "an integer >= 2")
        periods = self.periods
        kill_at = _faults("fly.kill_at", self.kill_at, robots, periods)
        restart_at = _faults("fly.restart_at", self.restart_at, robots, periods)
        for robot, period in restart_at.items():
            require(
                robot in kill_at and kill_at[robot] < period,
                "fly.restart_at",
                restart_at,
                "a period after the robot's kill_at (a robot restarts after it was killed)",
            )
        start = list(range(robots)) if self.start is None else sorted(set(self.start))
        require(all(integer(i, 0, robots - 1) for i in start), "fly.start", start, f"robot ids in [0, {robots - 1}]")
        for robot in kill_at:
            require(robot in start, "fly.kill_at", kill_at, f"robots this world starts ({start})")
        return kill_at, restart_at, start


def _faults(name: str, faults, robots: int, periods: int) -> dict[int, int]:
    faults = dict(faults or {})
    for robot, period in faults.items():
        require(integer(robot, 0, robots - 1), name, faults, f"robot ids in [0, {robots - 1}] (robot: period)")
        require(integer(period, 1, periods - 1), name, faults, f"periods in [1, {periods - 1}] (robot: period)")
    return faults
