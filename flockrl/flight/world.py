"""The world: physics and motion capture for a flight of robot processes, :class:`Flight`.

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
float32 rounding. Faults (:class:`~flockrl.flight.plan.FlightConfig`): ``kill_at={robot: period}``
sends SIGKILL to a robot this world started (the others go on; their neighbours drop its messages
after ``max_age`` periods; its body keeps its last action); ``restart_at={robot: period}`` starts
it again and it rejoins once it says hello (lockstep waits for that). Robots started elsewhere
(``start`` leaves them out) connect to one of the ``listen`` endpoints; the world waits for their
hello.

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

from flockrl.errors import BadInput, require
from flockrl.flight import manifest, wire
from flockrl.flight.export import export
from flockrl.flight.fleet import Fleet, WorldLink, free_endpoint
from flockrl.flight.flightlog import FlightRecord, FlightStats, batched_flight, flight_json
from flockrl.flight.plan import FlightConfig
from flockrl.keys import POSITION
from flockrl.learn.policy import AggregationGNN
from flockrl.sim.env import FlockingEnv
from flockrl.sim.flocking import velocity_variance
from flockrl.sim.scenario import Scenario


class Flight:
    """A flight: ``policy`` flown in ``scenario`` by one robot process per agent, this process the world.

    :meth:`setup`, then :meth:`period` once per period, then :meth:`summary`; :meth:`run` does all three. ``with
    flight:`` sets it up and, however the block ends, stops its robots and closes its archive, view and transport.

    Args:
        policy (AggregationGNN): the controller, exported to ONNX for the robots.
        scenario (Scenario): the world's dynamics and initial flock (``scenario.config.n_agents`` robots); its
            episode is made as long as the flight.
        config (FlightConfig, optional): mode, length, faults, endpoints and timeouts. Defaults to ``None``:
            ``FlightConfig()``, lockstep, 200 periods.

    Keyword Args:
        out_dir (str or Path, optional): where the model, flight.json, the archive and the robots' logs go.
            Defaults to ``"outputs/flight"``.
        message_dtype (str, optional): the messages' floats on the wire, ``"float32"`` or ``"float16"`` (the
            batched reference rounds its messages alike). Defaults to ``"float32"``.
        seed (int, optional): the seed of the initial flock. Defaults to ``0``.
        record (bool, optional): write the flight's archive. Defaults to ``True``.
        record_path (str or Path, optional): the archive's file. Defaults to ``None``: ``out_dir / "flight.mcap"``.
        live (LiveView or int, optional): a :class:`~flockrl.flight.live.LiveView` (or anything with its ``show``),
            shown every period, or a port number: a LiveView at the scenario's R is served there for the flight.
            Defaults to ``None``.
        source (dict, optional): where the policy comes from (its checkpoint and sha256, say), recorded in the
            model's manifest and in flight.json. Defaults to ``None``.

    Examples:
        >>> import tempfile
        >>> from flockrl import AggregationGNN, Flight, make_scenario
        >>> from flockrl.flight.plan import FlightConfig
        >>> folder = tempfile.TemporaryDirectory()
        >>> flight = Flight(AggregationGNN(K=2), make_scenario(n_agents=3), FlightConfig(steps=5), out_dir=folder.name)
        >>> with flight:  # three robot processes start, and say hello
        ...     while not flight.done:
        ...         flight.period()
        ...     summary = flight.summary()
        >>> summary["steps"], summary["cost_rel_diff"] < 1e-3, summary["robot_imports_torch"]
        (5, True, False)
        >>> folder.cleanup()
    """

    def __init__(
        self,
        policy: AggregationGNN,
        scenario: Scenario,
        config: FlightConfig | None = None,
        *,
        out_dir: str | Path = "outputs/flight",
        message_dtype: str = "float32",
        seed: int = 0,
        record: bool = True,
        record_path: str | Path | None = None,
        live=None,
        source: dict | None = None,
    ):
        config = FlightConfig() if config is None else config
        require(isinstance(config, FlightConfig), "config", config, "a flockrl.flight.plan.FlightConfig")
        manifest.require_dtype(message_dtype)
        self.robots = scenario.config.n_agents
        self.kill_at, self.restart_at, self.start = config.faults(self.robots)
        self.steps = config.periods
        self.policy, self.config, self.out = policy, config, Path(out_dir)
        self.message_dtype, self.seed, self.record, self.record_path = message_dtype, seed, record, record_path
        self.live, self.source = live, source
        # the episode as long as the flight
        self.scenario = type(scenario)(dataclasses.replace(scenario.config, max_steps=self.steps))
        self.flown = 0  # periods flown
        self.cost = 0.0  # the flight's cost so far: the flock's velocity variance summed over the periods
        self.link = self.fleet = self.archive = self.view = None
        self.closed = False
        self._summary: dict | None = None

    @property
    def done(self) -> bool:
        """Whether every period of the flight has flown."""
        return self.flown == self.steps

    def setup(self) -> None:
        """Export the model, fly the batched reference, reset the world's env, open the transport,
        start the robots this world starts and wait for every robot's hello (``ready_timeout``);
        a BadInput names the robots that did not say hello or fly another model."""
        if self.link is not None or self.closed:
            raise BadInput("Flight.setup() was called already: a Flight flies once (make another to fly again)")
        try:
            self._setup()
        except BaseException:
            self.close()
            raise

    def _setup(self) -> None:
        cfg, scen, out = self.config, self.scenario, self.out
        out.mkdir(parents=True, exist_ok=True)
        self.model_dir = out / "model"
        export(
            self.policy,
            scen,
            self.model_dir,
            max_neighbours=cfg.max_neighbours,
            message_dtype=self.message_dtype,
            source=self.source,
        )
        model_sha = hashlib.sha256(manifest.model_path(manifest.read(self.model_dir)).read_bytes()).hexdigest()
        self.batched_cost, batched_start, self.max_degree = batched_flight(
            scen, self.policy, self.seed, self.steps, self.message_dtype
        )
        self.env = FlockingEnv(scen, aggregation=self.policy.aggregation, seed=self.seed)
        td = self.env.reset()
        assert torch.equal(td[POSITION][0], batched_start), "the flight's initial flock is the batched one's"
        self.carried = {k: td["state", "agents", k] for k in td["state", "agents"].keys()}
        self.flock = {k: td["state", k] for k in td["state"].keys() if k != "agents"}
        self.observed = {k: td[group, k] for group in ("agents", "privileged") for k in td[group].keys()}
        self.seen = deque(maxlen=scen.observation_delay + 1)  # the true states the robots' sensing lags behind

        self.listen = list(cfg.listen) or [free_endpoint()]
        self.swarm = cfg.swarm or f"flight-{uuid.uuid4().hex[:8]}"
        self.load_before = os.getloadavg()
        self.link = WorldLink(self.swarm, self.listen)
        self.fleet = Fleet(self.model_dir, self.swarm, [self.listen[0]], out / "robots", cfg.max_age, self.lockstep)
        if self.record:
            path = Path(self.record_path) if self.record_path else out / "flight.mcap"
            metadata = {"scenario": scen.name, "n_agents": self.robots, "K": self.policy.K, "seed": self.seed}
            self.archive = FlightRecord(path, scen, self.policy.aggregation, self.steps, cfg.mode, metadata)
        self.stats = FlightStats()
        if isinstance(self.live, int) and not isinstance(self.live, bool):
            from flockrl.flight.live import LiveView

            self.view = LiveView(radius=scen.config.radius, port=self.live)
        else:
            self.view = self.live

        for i in self.start:
            self.fleet.start(i)
        missing = self.link.wait_hellos(range(self.robots), {}, cfg.ready_timeout)
        if missing:
            raise BadInput(
                f"robots {sorted(missing)} did not say hello within ready_timeout={cfg.ready_timeout} s "
                f"(their logs: {out / 'robots'}; robots started elsewhere connect to {self.listen})"
            )
        self.fleet.ready(self.start, self.link.hellos)
        for i, (_, info) in self.link.hellos.items():
            if info.get("model_sha256") != model_sha:
                raise BadInput(
                    f"robot {i} flies another model than {self.model_dir} (sha256 {info.get('model_sha256')})"
                )
        self.hellos = {i: dict(info) for i, (_, info) in self.link.hellos.items()}

        self.active, self.sent_prev = np.ones(self.robots, bool), np.zeros(self.robots, bool)
        self.last_action = np.zeros((self.robots, 2), np.float32)
        self.restarting: dict[int, float] = {}
        self.lost: list[int] = []
        self.unrecorded: list[tuple] = []  # the period closed last, its robots' timing not yet written
        self.sim_time, self.t0 = 0.0, time.monotonic()

    @property
    def lockstep(self) -> bool:
        """Whether each period waits for every robot (``config.mode == "lockstep"``)."""
        return self.config.mode == "lockstep"

    def period(self) -> None:
        """Fly the next period n: its kills and restarts, the state broadcast, the robots' outputs
        collected (lockstep: every active robot's, or ``lockstep_timeout`` and the silent ones are
        lost; realtime: what came by the period's wall-clock end), the step applied and recorded."""
        if self.link is None or self.closed:
            raise BadInput("Flight.period() needs a flight set up and not closed: setup() (or `with flight:`) first")
        if self.done:
            raise BadInput(f"Flight.period(): all {self.steps} periods have flown; summary() ends the flight")
        n, cfg, link, fleet = self.flown, self.config, self.link, self.fleet
        active, sent_prev = self.active, self.sent_prev
        for i, period in self.kill_at.items():
            if period == n:
                fleet.kill(i)
                active[i] = sent_prev[i] = False
        for i, period in self.restart_at.items():
            if period == n:
                fleet.start(i)
                self.restarting[i] = fleet.started[i]
        if self.restarting:
            if self.lockstep and link.wait_hellos(self.restarting, self.restarting, cfg.ready_timeout):
                raise BadInput(
                    f"restarted robots {sorted(self.restarting)} did not say hello within {cfg.ready_timeout} s"
                )
            with link.cond:
                joined = [i for i, since in self.restarting.items() if link.hellos.get(i, (0.0,))[0] >= since]
            fleet.ready(joined, link.hellos)
            for i in joined:
                active[i] = True
                del self.restarting[i]
        carried = self.carried
        self.seen.append((carried["position"][0].numpy().copy(), carried["velocity"][0].numpy().copy()))
        status = active * wire.ACTIVE | sent_prev * wire.SENT_PREVIOUS
        link.publish_state(n, self.sim_time, *self.seen[0], status.astype(np.uint8))
        expected = [int(i) for i in np.flatnonzero(active)]
        deadline = self.t0 + (n + 1) / cfg.rate_hz
        if self.lockstep:
            link.wait_outputs(n, expected, time.monotonic() + cfg.lockstep_timeout)
        else:
            time.sleep(max(0.0, deadline - time.monotonic()))
        outputs = link.close_period(n)
        sent_prev[:] = False
        for i, o in outputs.items():
            if 0 <= i < self.robots:
                self.last_action[i], sent_prev[i] = o.action, True
        missed = [i for i in expected if i not in outputs]
        self.stats.expected += len(expected)
        for i in missed:
            self.stats.missed[i] += 1
        if self.lockstep and missed:  # silent for lockstep_timeout: lost for the rest of the flight
            self.lost += missed
            active[missed] = False
        action = torch.from_numpy(self.last_action / self.scenario.command_scale).unsqueeze(0)
        carried, after, self.flock, dt, _ = self.env.transition(carried, self.flock, action)
        if self.archive is not None:
            self.archive.step(n, self.observed, action, after, dt, done=n == self.steps - 1)
        self.cost += float(velocity_variance(carried["velocity"]).sum())
        self.sim_time += float(dt.sum())
        self.carried = carried
        self.observed = {**after, **{k: carried[k] for k in ("position", "velocity", *self.scenario.extra_state)}}
        self._take_telemetry()
        if self.unrecorded:  # telemetry trails the outputs: a period's timing is written one period late
            self._robot_records(*self.unrecorded.pop())
        self.unrecorded.append((n, active.copy(), set(missed)))
        if self.view is not None:
            self.view.show(carried["position"][0].numpy(), carried["velocity"][0].numpy(), period=n)
        if not self.lockstep and time.monotonic() > deadline + 1 / cfg.rate_hz:
            self.stats.late_periods += 1
        self.flown += 1

    def summary(self) -> dict:
        """End the flight (the last state, marked as the end, sent; the robots' processes waited
        for; the last telemetry read), close it, and write and return flight.json's content: cost
        and batched_cost, message ages, compute times, deadline misses, the robots' memory and
        imports, faults, exit codes, warnings."""
        if self._summary is not None:
            return self._summary
        if self.closed:
            raise BadInput("Flight.summary() of a flight closed before its end: it has no summary")
        if not self.done:
            raise BadInput(
                f"Flight.summary() after {self.flown} of {self.steps} periods: every period flies first "
                "(period() until done)"
            )
        wall = time.monotonic() - self.t0
        self.link.publish_state(self.steps, self.sim_time, *self.seen[-1], np.zeros(self.robots, np.uint8), end=True)
        exit_codes = self.fleet.stop()
        time.sleep(0.2)
        self._take_telemetry()
        if self.unrecorded:
            self._robot_records(*self.unrecorded.pop())
        self.close()
        self._summary = flight_json(self, wall, exit_codes)
        (self.out / "flight.json").write_text(json.dumps(self._summary, indent=2) + "\n")
        return self._summary

    def run(self) -> dict:
        """The whole flight: :meth:`setup`, every :meth:`period`, :meth:`summary` (returned)."""
        with self:
            while not self.done:
                self.period()
            return self.summary()

    def close(self) -> None:
        """Stop the robots (2 s, then SIGKILL) and close the view this flight made, the archive and
        the transport; a second call does nothing."""
        if self.closed:
            return
        self.closed = True
        if self.view is not None and self.view is not self.live:
            self.view.close()
        if self.archive is not None:
            self.archive.close()
        if self.fleet is not None:
            self.fleet.stop(timeout=2.0)
        if self.link is not None:
            self.link.close()

    def __enter__(self) -> Flight:
        self.setup()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _take_telemetry(self) -> None:
        for t in self.link.take_telemetry():
            self.stats.add(t)

    def _robot_records(self, period: int, active: np.ndarray, missed: set[int]) -> None:
        """Every robot's timing record of ``period``, from the telemetry that arrived for it (into
        the flight's archive where it has one)."""
        for i in range(len(active) if self.archive is not None else 0):
            self.archive.robot_period(self.stats.record(i, period, bool(active[i]), i in missed))
