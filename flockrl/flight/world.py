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
``robots/robot_<id>.log``. ``flockrl-fly checkpoint=RUN`` (flockrl.app.fly_app) flies a trained
checkpoint.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import time
import uuid
from collections import deque
from pathlib import Path

import numpy as np
import torch

from flockrl.errors import BadInput
from flockrl.flight import wire
from flockrl.flight.export import export
from flockrl.flight.fleet import Fleet, WorldLink, free_endpoint, percentiles
from flockrl.flight.flightlog import FlightRecord, FlightStats, batched_flight, cpu_name
from flockrl.flight.manifest import model_path
from flockrl.flight.manifest import read as read_manifest
from flockrl.flight.plan import check_flight
from flockrl.keys import POSITION
from flockrl.learn.policy import AggregationGNN
from flockrl.sim.env import FlockingEnv
from flockrl.sim.flocking import velocity_variance
from flockrl.sim.scenario import Scenario


def fly(
    policy: AggregationGNN,
    scenario: Scenario,
    *,
    mode: str = "lockstep",
    steps: int | None = None,
    seconds: float | None = None,
    rate_hz: float = 20.0,
    max_age: int = 3,
    kill_at: dict[int, int] | None = None,
    restart_at: dict[int, int] | None = None,
    record_path: str | Path | None = None,
    record: bool = True,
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
    source: dict | None = None,
) -> dict:
    """Fly ``policy`` in ``scenario`` as one process per agent (``scenario.config.n_agents``
    robots); returns what flight.json holds.

    ``steps`` periods in lockstep, ``seconds`` of wall clock at ``rate_hz`` in realtime; ``live``
    is a :class:`flockrl.flight.live.LiveView` (or anything with its ``show``), shown each period,
    or a port number: a LiveView at the scenario's R is served there for the flight. ``source``
    (where the policy comes from) goes into the model's manifest and flight.json.
    """
    robots = scenario.config.n_agents
    if mode == "lockstep" and seconds is not None:
        raise BadInput(f"seconds={seconds!r} is not allowed: expected None in lockstep (give steps)")
    if mode == "realtime" and steps is not None:
        raise BadInput(f"steps={steps!r} is not allowed: expected None in realtime (give seconds)")
    n_steps, kill_at, restart_at, start = check_flight(
        mode, robots, steps, seconds, rate_hz, max_age, kill_at, restart_at, start
    )

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    scen = type(scenario)(dataclasses.replace(scenario.config, max_steps=n_steps))  # episodes as long as the flight
    model_dir = out / "model"
    export(policy, scen, model_dir, max_neighbours=max_neighbours, message_dtype=message_dtype, source=source)
    model_sha = hashlib.sha256(model_path(read_manifest(model_dir)).read_bytes()).hexdigest()
    scale = scen.command_scale
    batched_cost, batched_start, max_degree = batched_flight(scen, policy, seed, n_steps, message_dtype)

    env = FlockingEnv(scen, aggregation=policy.aggregation, seed=seed)
    td = env.reset()
    assert torch.equal(td[POSITION][0], batched_start), "the flight's initial flock is the batched one's"
    carried = {k: td["state", "agents", k] for k in td["state", "agents"].keys()}
    flock = {k: td["state", k] for k in td["state"].keys() if k != "agents"}
    observed = {k: td[group, k] for group in ("agents", "privileged") for k in td[group].keys()}
    seen = deque(maxlen=scen.observation_delay + 1)  # the true states the robots' sensing lags behind

    listen = listen or [free_endpoint()]
    swarm = swarm or f"flight-{uuid.uuid4().hex[:8]}"
    load_before = os.getloadavg()
    link = WorldLink(swarm, listen)
    fleet = Fleet(model_dir, swarm, [listen[0]], out / "robots", max_age, mode == "lockstep")
    archive = (
        None
        if not record
        else FlightRecord(
            Path(record_path) if record_path else out / "flight.mcap",
            scen,
            policy.aggregation,
            n_steps,
            mode,
            {"scenario": scen.name, "n_agents": robots, "K": policy.K, "seed": seed},
        )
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
            if archive is not None:
                archive.step(n, observed, action, after, dt, done=n == n_steps - 1)
            cost += float(velocity_variance(carried["velocity"]).sum())
            sim_time += float(dt.sum())
            observed = {**after, **{k: carried[k] for k in ("position", "velocity", *scen.extra_state)}}
            for t in link.take_telemetry():
                stats.add(t)
            if closed:  # telemetry trails the outputs: a period's timing is written one period late
                _robot_records(archive, stats, *closed.pop())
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
            _robot_records(archive, stats, *closed.pop())
    finally:
        if own_view:
            live.close()
        if archive is not None:
            archive.close()
        fleet.stop(timeout=2.0)
        link.close()
    warnings = []
    if max_degree > max_neighbours:
        warnings.append(
            f"a robot had {max_degree} neighbours within R in the batched flight, more than the model's "
            f"max_neighbours={max_neighbours}: the nearest were kept, so the flight is not the batched "
            "computation; export with a larger max_neighbours"
        )
    summary = {
        "mode": mode,
        "robots": robots,
        "steps": n_steps,
        "rate_hz": rate_hz if mode == "realtime" else None,
        "wall_s": wall,
        "scenario": scen.name,
        "source": source,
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
        "archive": None if archive is None else str(archive.writer.path),
        "cpu": cpu_name(),
        "load_avg": {"before": load_before, "after": os.getloadavg()},
        "endpoints": listen,
        "swarm": swarm,
    }
    (out / "flight.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def _robot_records(archive, stats, period: int, active: np.ndarray, missed: set[int]) -> None:
    """Every robot's timing record of ``period``, from the telemetry that arrived for it (into the
    flight's ``archive`` where it has one)."""
    for i in range(len(active) if archive is not None else 0):
        archive.robot_period(stats.record(i, period, bool(active[i]), i in missed))
