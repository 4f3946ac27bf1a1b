"""The world: physics and motion capture for a flight of robot processes, ``fly(...)``.

The world runs the scenario's dynamics through :class:`~flockrl.sim.env.FlockingEnv` (any scenario
plugin: its initial state, dt, command scale and clipping, which agents obey, its vehicle model,
its observation delay), and each period n:

1. broadcasts every robot's sensed position and velocity (the state the scenario's observation
   delay says the agents see) with each robot's status (:mod:`flockrl.flight.wire`);
2. collects the robots' outputs of period n: in ``lockstep`` it waits for every active robot (and
   each robot waits for its neighbours' messages), in ``realtime`` it waits until the period's
   wall-clock end, 1 / rate_hz after its start;
3. applies them; a robot whose output did not come keeps its last action (a deadline miss);
4. advances the flight by the scenario's dt, records the step, and closes the period.

It also runs the batched env itself on the same initial flock and controller (ideal comms, the
GNN from the checkpoint): ``batched_cost``. A lockstep flight equals that computation, up to
float32 rounding. Faults: ``kill_at={robot: period}`` sends SIGKILL to a robot this world started
(the others go on; their neighbours drop its messages after ``max_age`` periods; its body keeps
its last action); ``restart_at={robot: period}`` starts it again and it rejoins once it says
hello (lockstep waits for that). Robots started elsewhere (``start=`` leaves them out) connect
to one of the ``listen`` endpoints; the world waits for their hello.

Output, in ``out_dir``: ``model/`` (the ONNX export flown), ``flight.mcap`` (flockrl's archive
format with per-robot timing topics, :mod:`flockrl.flight.flightlog`), ``flight.json`` and
``robots/robot_<id>.log``.

``python -m flockrl.flight.world CHECKPOINT [--mode lockstep|realtime] [--robots N] [--steps S |
--seconds T] [--rate-hz HZ] [--kill ID@PERIOD ...] [--restart ID@PERIOD ...] [--out-dir DIR] ...``
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
import time
import uuid
from collections import deque
from pathlib import Path

import numpy as np
import torch

from flockrl.app import checkpoint as checkpoints
from flockrl.errors import BadInput, require
from flockrl.flight import wire
from flockrl.flight.export import checkpoint_scenario, export
from flockrl.flight.fleet import Fleet, WorldLink, free_endpoint, percentiles
from flockrl.flight.flightlog import FlightRecord, FlightStats, batched_flight, cpu_name
from flockrl.flight.manifest import model_path
from flockrl.flight.manifest import read as read_manifest
from flockrl.sim.env import FlockingEnv
from flockrl.sim.flocking import velocity_variance

MODES = ("lockstep", "realtime")


def _faults(name: str, faults, robots: int, steps: int) -> dict[int, int]:
    faults = dict(faults or {})
    for robot, period in faults.items():
        require(isinstance(robot, int) and 0 <= robot < robots, name, faults, f"robot ids in [0, {robots - 1}]")
        require(
            isinstance(period, int) and 1 <= period < steps,
            name,
            faults,
            f"periods in [1, {steps - 1}] (robot: period)",
        )
    return faults


def fly(
    checkpoint: str | Path,
    scenario: str | None = None,
    *,
    mode: str = "lockstep",
    robots: int = 10,
    steps: int | None = None,
    seconds: float | None = None,
    rate_hz: float = 20.0,
    max_age: int = 3,
    kill_at: dict[int, int] | None = None,
    restart_at: dict[int, int] | None = None,
    record_path: str | Path | None = None,
    out_dir: str | Path = "outputs/flight",
    message_dtype: str = "float32",
    max_neighbours: int = 32,
    seed: int = 0,
    swarm: str | None = None,
    listen: list[str] | None = None,
    start: list[int] | None = None,
    ready_timeout: float = 60.0,
    lockstep_timeout: float = 10.0,
    live=None,
    **scenario_params,
) -> dict:
    """Fly ``checkpoint``'s controller as ``robots`` processes; returns what flight.json holds.

    ``steps`` periods in lockstep, ``seconds`` of wall clock at ``rate_hz`` in realtime; ``live``
    is a :class:`flockrl.flight.live.LiveView` (or anything with its ``show``), shown each period,
    or a port number: a LiveView at the scenario's R is served there for the flight.
    """
    require(mode in MODES, "mode", mode, f"one of {MODES}")
    require(isinstance(robots, int) and robots >= 2, "robots", robots, "an integer >= 2")
    require(isinstance(rate_hz, (int, float)) and 0 < rate_hz <= 1000, "rate_hz", rate_hz, "a rate in (0, 1000] Hz")
    require(isinstance(max_age, int) and max_age >= 1, "max_age", max_age, "an integer >= 1 (periods)")
    if mode == "lockstep":
        require(seconds is None, "seconds", seconds, "None in lockstep (give steps)")
        require(isinstance(steps, int) and steps >= 1, "steps", steps, "an integer >= 1 in lockstep")
        n_steps = steps
    else:
        require(steps is None, "steps", steps, "None in realtime (give seconds)")
        require(isinstance(seconds, (int, float)) and seconds > 0, "seconds", seconds, "a duration > 0 s in realtime")
        n_steps = max(1, round(seconds * rate_hz))
    kill_at = _faults("kill_at", kill_at, robots, n_steps)
    restart_at = _faults("restart_at", restart_at, robots, n_steps)
    for robot, period in restart_at.items():
        require(
            robot in kill_at and kill_at[robot] < period,
            "restart_at",
            restart_at,
            "a period after the robot's kill_at (a robot restarts after it was killed)",
        )
    start = list(range(robots)) if start is None else sorted(set(start))
    require(all(isinstance(i, int) and 0 <= i < robots for i in start), "start", start, f"ids in [0, {robots - 1}]")
    for robot in kill_at:
        require(robot in start, "kill_at", kill_at, f"robots this world starts ({start})")

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    data = checkpoints.load(checkpoint)
    policy = checkpoints.policy_from(data, checkpoint)
    scen = checkpoint_scenario(data, scenario, **({"n_agents": robots, "max_steps": n_steps} | scenario_params))
    model_dir = out / "model"
    export(checkpoint, model_dir, scenario=scen, max_neighbours=max_neighbours, message_dtype=message_dtype)
    model_sha = hashlib.sha256(model_path(read_manifest(model_dir)).read_bytes()).hexdigest()
    scale = scen.command_scale
    batched_cost, batched_start, max_degree = batched_flight(scen, policy, seed, n_steps)

    env = FlockingEnv(scen, aggregation=policy.aggregation, seed=seed)
    td = env.reset()
    assert torch.equal(td["agents", "position"][0], batched_start), "the flight's initial flock is the batched one's"
    carried = {k: td["state", "agents", k] for k in td["state", "agents"].keys()}
    flock = {k: td["state", k] for k in td["state"].keys() if k != "agents"}
    observed = {k: td["agents", k] for k in td["agents"].keys()}
    seen = deque(maxlen=scen.observation_delay + 1)  # the true states the robots' sensing lags behind

    listen = listen or [free_endpoint()]
    swarm = swarm or f"flight-{uuid.uuid4().hex[:8]}"
    load_before = os.getloadavg()
    link = WorldLink(swarm, listen)
    fleet = Fleet(model_dir, swarm, [listen[0]], out / "robots", max_age, mode == "lockstep")
    record = FlightRecord(
        Path(record_path) if record_path else out / "flight.mcap",
        scen,
        policy.aggregation,
        n_steps,
        mode,
        {"scenario": scen.name, "n_agents": robots, "K": policy.K, "seed": seed},
    )
    stats = FlightStats()
    own_view = isinstance(live, int) and not isinstance(live, bool)
    if own_view:
        from flockrl.flight.live import LiveView

        live = LiveView(radius=scen.config.radius, port=live)
    try:
        for i in start:
            fleet.start(i)
        missing = link.wait_hellos(range(robots), {}, ready_timeout)
        if missing:
            raise BadInput(
                f"robots {sorted(missing)} did not say hello within ready_timeout={ready_timeout} s "
                f"(their logs: {out / 'robots'}; robots started elsewhere connect to {listen})"
            )
        fleet.ready(start, link.hellos)
        for i, (_, info) in link.hellos.items():
            if info.get("model_sha256") != model_sha:
                raise BadInput(f"robot {i} flies another model than {model_dir} (sha256 {info.get('model_sha256')})")
        hellos = {i: dict(info) for i, (_, info) in link.hellos.items()}

        active, sent_prev = np.ones(robots, bool), np.zeros(robots, bool)
        last_action = np.zeros((robots, 2), np.float32)
        restarting: dict[int, float] = {}
        lost: list[int] = []
        closed: list[tuple] = []  # the period closed last: (period, active, missed)
        cost, sim_time, t0 = 0.0, 0.0, time.monotonic()
        for n in range(n_steps):
            for i, period in kill_at.items():
                if period == n:
                    fleet.kill(i)
                    active[i] = sent_prev[i] = False
            for i, period in restart_at.items():
                if period == n:
                    fleet.start(i)
                    restarting[i] = fleet.started[i]
            if restarting:
                if mode == "lockstep" and link.wait_hellos(restarting, restarting, ready_timeout):
                    raise BadInput(f"restarted robots {sorted(restarting)} did not say hello within {ready_timeout} s")
                with link.cond:
                    joined = [i for i, since in restarting.items() if link.hellos.get(i, (0.0,))[0] >= since]
                fleet.ready(joined, link.hellos)
                for i in joined:
                    active[i] = True
                    del restarting[i]
            seen.append((carried["position"][0].numpy().copy(), carried["velocity"][0].numpy().copy()))
            status = active * wire.ACTIVE | sent_prev * wire.SENT_PREVIOUS
            link.publish_state(n, sim_time, *seen[0], status.astype(np.uint8))
            expected = [int(i) for i in np.flatnonzero(active)]
            deadline = t0 + (n + 1) / rate_hz
            if mode == "lockstep":
                link.wait_outputs(n, expected, time.monotonic() + lockstep_timeout)
            else:
                time.sleep(max(0.0, deadline - time.monotonic()))
            outputs = link.close_period(n)
            sent_prev[:] = False
            for i, o in outputs.items():
                if 0 <= i < robots:
                    last_action[i], sent_prev[i] = o.action, True
            missed = [i for i in expected if i not in outputs]
            stats.expected += len(expected)
            for i in missed:
                stats.missed[i] += 1
            if mode == "lockstep" and missed:  # silent for lockstep_timeout: lost for the rest of the flight
                lost += missed
                active[missed] = False
            action = torch.from_numpy(last_action / scale).unsqueeze(0)
            carried, after, flock, dt, _ = env.transition(carried, flock, action)
            record.step(n, observed, action, after, dt, done=n == n_steps - 1)
            cost += float(velocity_variance(carried["velocity"]).sum())
            sim_time += float(dt.sum())
            observed = {**after, **{k: carried[k] for k in ("position", "velocity", *scen.extra_state)}}
            for t in link.take_telemetry():
                stats.add(t)
            if closed:  # telemetry trails the outputs: a period's timing is written one period late
                _robot_records(record, stats, *closed.pop())
            closed.append((n, active.copy(), set(missed)))
            if live is not None:
                live.show(carried["position"][0].numpy(), carried["velocity"][0].numpy(), period=n)
            if mode == "realtime" and time.monotonic() > deadline + 1 / rate_hz:
                stats.late_periods += 1
        wall = time.monotonic() - t0
        link.publish_state(n_steps, sim_time, *seen[-1], np.zeros(robots, np.uint8), end=True)
        exit_codes = fleet.stop()
        time.sleep(0.2)
        for t in link.take_telemetry():
            stats.add(t)
        if closed:
            _robot_records(record, stats, *closed.pop())
    finally:
        if own_view:
            live.close()
        record.close()
        fleet.stop(timeout=2.0)
        link.close()
    warnings = []
    if max_degree > max_neighbours:
        warnings.append(
            f"a robot had {max_degree} neighbours within R in the batched flight, more than the model's "
            f"max_neighbours={max_neighbours}: the nearest were kept, so the flight is not the batched "
            "computation; export with a larger max_neighbours"
        )
    if message_dtype != "float32":
        warnings.append(f"messages travel as {message_dtype}: the flight is close to the batched one, not equal")
    summary = {
        "mode": mode,
        "robots": robots,
        "steps": n_steps,
        "rate_hz": rate_hz if mode == "realtime" else None,
        "wall_s": wall,
        "scenario": scen.name,
        "checkpoint": str(checkpoints.path_of(checkpoint)),
        "model": str(model_dir),
        "message_dtype": message_dtype,
        "max_age": max_age,
        "seed": seed,
        "cost": cost,
        "batched_cost": batched_cost,
        "cost_rel_diff": abs(cost - batched_cost) / max(abs(batched_cost), 1e-12),
        "max_degree": max_degree,
        "max_neighbours": max_neighbours,
        **stats.summary(),
        "late_periods": stats.late_periods,
        "robot_imports_torch": any("torch" in h.get("imports", []) for h in hellos.values()),
        "robot_imports": sorted({m for h in hellos.values() for m in h.get("imports", [])}),
        "robot_start_s": {
            **percentiles(s for _, s in fleet.start_times),
            "max": max((s for _, s in fleet.start_times), default=None),
        },
        "robot_start_s_reported": percentiles(h["start_s"] for h in hellos.values() if h.get("start_s") is not None),
        "killed": {str(i): {"period": p, "exit_code": fleet.killed.get(i)} for i, p in kill_at.items()},
        "restarted": {str(i): p for i, p in restart_at.items()},
        "lost": sorted(set(lost)),
        "exit_codes": {str(i): c for i, c in sorted(exit_codes.items())},
        "bad_messages": link.bad[:10],
        "warnings": warnings,
        "archive": str(record.writer.path),
        "cpu": cpu_name(),
        "load_avg": {"before": load_before, "after": os.getloadavg()},
        "endpoints": listen,
        "swarm": swarm,
    }
    (out / "flight.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def _robot_records(record, stats, period: int, active: np.ndarray, missed: set[int]) -> None:
    """Every robot's timing record of ``period``, from the telemetry that arrived for it."""
    for i in range(len(active)):
        record.robot_period(stats.record(i, period, bool(active[i]), i in missed))


def _faults_arg(items: list[str], option: str) -> dict[int, int]:
    faults = {}
    for item in items:
        robot, _, period = item.partition("@")
        if not (robot.isdigit() and period.isdigit()):
            raise BadInput(f"{option} {item!r} is not allowed: expected ROBOT@PERIOD, e.g. 3@40")
        faults[int(robot)] = int(period)
    return faults


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m flockrl.flight.world", description="fly a checkpoint's controller")
    parser.add_argument("checkpoint", help="a checkpoint.pt or its run directory")
    parser.add_argument("--scenario", default=None, help="the scenario (default: the checkpoint's)")
    parser.add_argument("--mode", default="lockstep", choices=MODES)
    parser.add_argument("--robots", type=int, default=10)
    parser.add_argument("--steps", type=int, default=None, help="periods (lockstep; default 200)")
    parser.add_argument("--seconds", type=float, default=None, help="wall-clock duration (realtime)")
    parser.add_argument("--rate-hz", type=float, default=20.0)
    parser.add_argument("--max-age", type=int, default=3)
    parser.add_argument("--kill", nargs="*", default=[], metavar="ROBOT@PERIOD")
    parser.add_argument("--restart", nargs="*", default=[], metavar="ROBOT@PERIOD")
    parser.add_argument("--out-dir", default="outputs/flight")
    parser.add_argument("--record", default=None, help="the archive (default OUT_DIR/flight.mcap)")
    parser.add_argument("--message-dtype", default="float32", choices=("float32", "float16"))
    parser.add_argument("--max-neighbours", type=int, default=32)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--listen", nargs="*", default=None, help="endpoints (default: a free port on 127.0.0.1)")
    parser.add_argument("--start", default=None, help="the robot ids this world starts, e.g. 0-4 (default: all)")
    parser.add_argument("--live", type=int, default=None, metavar="PORT", help="serve the scene to Foxglove")
    args = parser.parse_args(argv)
    try:
        steps = args.steps if args.steps is not None or args.mode == "realtime" else 200
        start = None
        if args.start is not None:
            first, _, last = args.start.partition("-")
            if not (first.isdigit() and (not last or last.isdigit())):
                raise BadInput(f"--start {args.start!r} is not allowed: expected an id or a range such as 0-4")
            start = list(range(int(first), int(last or first) + 1))
        summary = fly(
            args.checkpoint,
            args.scenario,
            mode=args.mode,
            robots=args.robots,
            steps=steps,
            seconds=args.seconds,
            rate_hz=args.rate_hz,
            max_age=args.max_age,
            kill_at=_faults_arg(args.kill, "--kill"),
            restart_at=_faults_arg(args.restart, "--restart"),
            record_path=args.record,
            out_dir=args.out_dir,
            message_dtype=args.message_dtype,
            max_neighbours=args.max_neighbours,
            seed=args.seed,
            listen=args.listen,
            start=start,
            live=args.live,
        )
    except BadInput as err:
        print(f"flockrl.flight.world: {err}", file=sys.stderr)
        return 2
    keys = ("mode", "robots", "steps", "cost", "batched_cost", "compute_us", "message_age_ms", "deadline_misses")
    print(json.dumps({k: summary[k] for k in keys}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
