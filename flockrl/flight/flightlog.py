"""What a flight leaves: its MCAP archive (flockrl's own format) and the figures of flight.json.

:class:`FlightRecord` writes the flight as one episode through flockrl's archive writer and
recorder (``flockrl-archive info|validate|render`` and Foxglove read it as any archive), with
``source="flight/<mode>"``, the applied action in the policy's units (command / l, as training
archives record the policy's output), the global expert's action as the label and the batched
env's aggregation history of the flown states. It adds one JSON topic per robot,
``/flockrl/flight/robot/<id>``: per period, inference and step time (us), neighbours, messages
used (and whose) and dropped, their largest age, and whether the robot missed the period's deadline.
:class:`FlightStats` gathers the same telemetry into flight.json's percentiles, and
:func:`flight_json` all of flight.json; :func:`batched_flight` flies the batched env on the same
flock for ``batched_cost``.
"""

from __future__ import annotations

import json
import os
import subprocess
from collections import defaultdict
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

from flockrl.archive.recorder import Recorder
from flockrl.archive.writer import ArchiveWriter
from flockrl.flight import wire
from flockrl.flight.fleet import percentiles
from flockrl.keys import EXPERT_ACTION, POSITION, Aggregation
from flockrl.sim.comms import CommsConfig
from flockrl.sim.env import FlockingEnv
from flockrl.sim.scenario import Scenario

ROBOT_TOPIC = "/flockrl/flight/robot/{}"
ROBOT_SCHEMA = {
    "title": "flockrl.FlightRobotPeriod",
    "description": "One robot's control period in a flight, from its telemetry and the world's deadline.",
    "type": "object",
    "properties": {
        "robot": {"type": "integer"},
        "period": {"type": "integer"},
        "inference_us": {"type": ["number", "null"], "description": "the model's call alone (wall clock)"},
        "inference_cpu_us": {"type": ["number", "null"], "description": "the same, the robot thread's CPU time"},
        "step_us": {"type": ["number", "null"], "description": "state arrival to output published"},
        "neighbours": {"type": ["integer", "null"], "description": "robots within R"},
        "messages_used": {"type": ["integer", "null"]},
        "messages_dropped": {"type": ["integer", "null"], "description": "missing or older than max_age"},
        "senders": {"type": ["array", "null"], "description": "the robots whose messages were used"},
        "max_age_periods": {"type": ["integer", "null"]},
        "max_age_ms": {"type": ["number", "null"]},
        "deadline_miss": {"type": "boolean", "description": "no output by the period's end: last action kept"},
        "active": {"type": "boolean", "description": "the world expected an output (not killed)"},
    },
}


class FlightRecord:
    """The flight's archive; :meth:`step` per period, :meth:`robot_period` per robot and period."""

    def __init__(self, path: Path, scenario: Scenario, aggregation: Aggregation, steps: int, mode: str, metadata: dict):
        self.writer = ArchiveWriter(path, metadata={"flight": mode, **metadata})
        self.recorder = Recorder(
            self.writer,
            scenario,
            source=f"flight/{mode}",
            policy="gnn/onnx",
            label_key=EXPERT_ACTION,
            aggregation=aggregation,
            episode_steps=steps,
            expert_acts=False,
        )
        self.scenario, self.tick_ns = scenario, round(scenario.config.dt * 1e9)
        self.writer.add_json_topics([ROBOT_TOPIC.format(i) for i in range(scenario.config.n_agents)], ROBOT_SCHEMA)

    def step(self, period: int, observed: dict, action: torch.Tensor, after: dict, dt: torch.Tensor, done: bool):
        """Period ``period``: the observations before it (``observed``: the env's agent entries), the
        applied ``action`` (policy units, ``[1, N, 2]``), and what the env returned after it."""
        privileged = {k: observed[k] for k in ("position", "velocity", "expert_action", *self.scenario.extra_state)}
        flag = torch.tensor([[done]])
        n = action.shape[1]
        batch = TensorDict(
            {
                "agents": TensorDict({"history": observed["history"], "action": action}, batch_size=[1, n]),
                "privileged": TensorDict(privileged, batch_size=[1, n]),
                "step_count": torch.tensor([[period]]),
                "next": {
                    "agents": TensorDict({"reward": after["reward"]}, batch_size=[1, n]),
                    "done": flag,
                    "terminated": torch.zeros_like(flag),
                    "truncated": flag,
                    "dt": dt.reshape(1, 1),
                },
            },
            batch_size=[1],
        )
        self.recorder(batch)

    def robot_period(self, record: dict) -> None:
        log_time = self.writer.start_ns + record["period"] * self.tick_ns
        self.writer.write(ROBOT_TOPIC.format(record["robot"]), log_time, json.dumps(record).encode(), record["period"])

    def close(self) -> None:
        self.writer.close()


class FlightStats:
    """The telemetry of every robot and the world's deadlines, summarized for flight.json."""

    def __init__(self):
        self.by_period: dict[tuple[int, int], wire.Telemetry] = {}
        self.expected = 0  # robot-periods the world waited for
        self.missed: dict[int, int] = defaultdict(int)
        self.late_periods = 0  # realtime: periods whose tick came after their deadline
        self.rss_kb: dict[int, int] = {}

    def add(self, telemetry: wire.Telemetry) -> None:
        self.by_period[(telemetry.header.source, telemetry.header.period)] = telemetry
        r = telemetry.header.source
        self.rss_kb[r] = max(self.rss_kb.get(r, 0), telemetry.rss_kb)

    def record(self, robot: int, period: int, active: bool, missed: bool) -> dict:
        """The per-robot timing record of a closed period (what its telemetry said, if it came)."""
        t = self.by_period.get((robot, period))
        ages = t.messages if t is not None else None
        return {
            "robot": robot,
            "period": period,
            "inference_us": None if t is None else t.inference_us,
            "inference_cpu_us": None if t is None else t.inference_cpu_us,
            "step_us": None if t is None else t.step_us,
            "neighbours": None if t is None else t.neighbours,
            "messages_used": None if t is None else t.used,
            "messages_dropped": None if t is None else t.dropped,
            "senders": None if t is None else [int(j) for j in ages["sender"]],
            "max_age_periods": int(ages["age_periods"].max()) if ages is not None and len(ages) else None,
            "max_age_ms": float(ages["age_ms"].max()) if ages is not None and len(ages) else None,
            "deadline_miss": missed,
            "active": active,
        }

    def summary(self) -> dict:
        t = list(self.by_period.values())
        ages = np.concatenate([x.messages for x in t]) if t else np.zeros(0, wire.used_messages(0).dtype)
        missed = sum(self.missed.values())
        return {
            "compute_us": percentiles(x.inference_us for x in t),
            "compute_cpu_us": percentiles(x.inference_cpu_us for x in t),
            "step_us": percentiles(x.step_us for x in t),
            "message_age_ms": percentiles(ages["age_ms"]),
            "message_age_periods": {
                **percentiles(ages["age_periods"]),
                "max": int(ages["age_periods"].max()) if len(ages) else None,
            },
            "messages_used": int(sum(x.used for x in t)),
            "messages_dropped": int(sum(x.dropped for x in t)),
            "neighbour_overflow": int(sum(x.overflow for x in t)),
            "deadline_misses": missed / self.expected if self.expected else 0.0,
            "deadline_misses_per_robot": {str(r): n for r, n in sorted(self.missed.items()) if n},
            "robot_peak_rss_mb": max(self.rss_kb.values()) / 1024 if self.rss_kb else None,
            "telemetry_periods": len(t),
        }


def batched_flight(scenario, policy, seed: int, steps: int, message_dtype: str = "float32"):
    """The batched env's flight of the same initial flock, its messages as the robots' travel: its
    cost, initial positions and top degree."""
    comms = CommsConfig(message_dtype=message_dtype)
    env = FlockingEnv(scenario, aggregation=policy.aggregation, seed=seed, comms=comms)
    with torch.no_grad():
        traj = env.rollout(steps, policy, break_when_any_done=False)
    cost = float(-traj["next", "agents", "reward"][0, :, 0, 0].double().sum())
    position = traj[POSITION][0]
    near = (torch.cdist(position, position) < scenario.config.radius).sum(-1) - 1
    return cost, position[0], int(near.max())


def flight_json(flight, wall: float, exit_codes: dict[int, int]) -> dict:
    """What flight.json holds of a :class:`~flockrl.flight.world.Flight` that has flown: ``wall``
    seconds of it, its robots' ``exit_codes``."""
    cfg, fleet, hellos, stats = flight.config, flight.fleet, flight.hellos, flight.stats
    warnings = []
    if flight.max_degree > cfg.max_neighbours:
        warnings.append(
            f"a robot had {flight.max_degree} neighbours within R in the batched flight, more than the model's "
            f"max_neighbours={cfg.max_neighbours}: the nearest were kept, so the flight is not the batched "
            "computation; export with a larger max_neighbours"
        )
    starts = [s for _, s in fleet.start_times]
    return {
        "mode": cfg.mode,
        "robots": flight.robots,
        "steps": flight.steps,
        "rate_hz": None if flight.lockstep else cfg.rate_hz,
        "wall_s": wall,
        "scenario": flight.scenario.name,
        "source": flight.source,
        "model": str(flight.model_dir),
        "message_dtype": flight.message_dtype,
        "max_age": cfg.max_age,
        "seed": flight.seed,
        "cost": flight.cost,
        "batched_cost": flight.batched_cost,
        "cost_rel_diff": abs(flight.cost - flight.batched_cost) / max(abs(flight.batched_cost), 1e-12),
        "max_degree": flight.max_degree,
        "max_neighbours": cfg.max_neighbours,
        **stats.summary(),
        "late_periods": stats.late_periods,
        "robot_imports_torch": any("torch" in h.get("imports", []) for h in hellos.values()),
        "robot_imports": sorted({m for h in hellos.values() for m in h.get("imports", [])}),
        "robot_start_s": {**percentiles(starts), "max": max(starts, default=None)},
        "robot_start_s_reported": percentiles(h["start_s"] for h in hellos.values() if h.get("start_s") is not None),
        "killed": {str(i): {"period": p, "exit_code": fleet.killed.get(i)} for i, p in flight.kill_at.items()},
        "restarted": {str(i): p for i, p in flight.restart_at.items()},
        "lost": sorted(set(flight.lost)),
        "exit_codes": {str(i): c for i, c in sorted(exit_codes.items())},
        "bad_messages": flight.link.bad[:10],
        "warnings": warnings,
        "archive": None if flight.archive is None else str(flight.archive.writer.path),
        "cpu": cpu_name(),
        "load_avg": {"before": flight.load_before, "after": os.getloadavg()},
        "endpoints": flight.listen,
        "swarm": flight.swarm,
    }


def cpu_name() -> str:
    """The CPU's model name, as lscpu gives it."""
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, timeout=5).stdout
        for line in out.splitlines():
            if line.startswith("Model name:"):
                return line.split(":", 1)[1].strip()
    except (OSError, subprocess.TimeoutExpired):
        pass
    return "unknown"
