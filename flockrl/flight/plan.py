"""What a flight or an export may be asked, checked once for both surfaces: the library functions
(:func:`flockrl.flight.world.fly`, :func:`flockrl.flight.export.export`) and flockrl-fly's and
flockrl-export's config (``fly.*``, ``export.*``, named with ``prefix``). Torch-free."""

from __future__ import annotations

from flockrl.errors import integer, number, require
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


def _faults(name: str, faults, robots: int, periods: int) -> dict[int, int]:
    faults = dict(faults or {})
    for robot, period in faults.items():
        require(integer(robot, 0, robots - 1), name, faults, f"robot ids in [0, {robots - 1}] (robot: period)")
        require(integer(period, 1, periods - 1), name, faults, f"periods in [1, {periods - 1}] (robot: period)")
    return faults


def check_flight(
    mode: str,
    robots: int,
    steps: int | None,
    seconds: float | None,
    rate_hz: float,
    max_age: int,
    kill_at,
    restart_at,
    start,
    prefix: str = "",
) -> tuple[int, dict[int, int], dict[int, int], list[int]]:
    """The flight's periods, faults and the robots its world starts, or a BadInput naming the
    value: ``steps`` periods in lockstep, ``seconds`` x ``rate_hz`` in realtime."""
    require(mode in FLIGHT_MODES, f"{prefix}mode", mode, f"one of {FLIGHT_MODES}")
    require(integer(robots, 2), f"{prefix}robots", robots, "an integer >= 2")
    require(
        number(rate_hz, 0, MAX_RATE_HZ, above=True), f"{prefix}rate_hz", rate_hz, f"a rate in (0, {MAX_RATE_HZ:g}] Hz"
    )
    require(integer(max_age, 1), f"{prefix}max_age", max_age, "an integer >= 1 (periods)")
    if mode == "lockstep":
        require(integer(steps, 1), f"{prefix}steps", steps, "an integer >= 1 (the periods of a lockstep flight)")
        periods = steps
    else:
        require(number(seconds, 0, above=True), f"{prefix}seconds", seconds, "a duration > 0 s (a realtime flight)")
        periods = max(1, round(seconds * rate_hz))
    kill_at = _faults(f"{prefix}kill_at", kill_at, robots, periods)
    restart_at = _faults(f"{prefix}restart_at", restart_at, robots, periods)
    for robot, period in restart_at.items():
        require(
            robot in kill_at and kill_at[robot] < period,
            f"{prefix}restart_at",
            restart_at,
            "a period after the robot's kill_at (a robot restarts after it was killed)",
        )
    start = list(range(robots)) if start is None else sorted(set(start))
    require(all(integer(i, 0, robots - 1) for i in start), f"{prefix}start", start, f"robot ids in [0, {robots - 1}]")
    for robot in kill_at:
        require(robot in start, f"{prefix}kill_at", kill_at, f"robots this world starts ({start})")
    return periods, kill_at, restart_at, start
