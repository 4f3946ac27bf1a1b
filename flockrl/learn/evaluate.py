"""Evaluation: every controller on the same test flocks, with the paper's measures.

For each controller the env is re-seeded with the same evaluation seed, so every controller
starts from the same initial flocks (and, with a stochastic dt, sees the same sequence of step
lengths). Rollouts go through TorchRL's Collector in chunks, so memory stays bounded and any
collector post-processing (the MCAP recorder, for one) attaches the usual way.

The measures per test episode and step (the paper's Fig. 2) are :mod:`flockrl.sim.measures`'s.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

from torch import Tensor
from torchrl.collectors import Collector

from flockrl.app import threads
from flockrl.app.memory import chunk_steps
from flockrl.keys import Aggregation
from flockrl.sim.env import FlockingEnv
from flockrl.sim.measures import FlightMeasures


@dataclass
class ControllerResult:
    costs: Tensor  # [episodes]
    velocity_difference: Tensor  # [episodes, steps + 1]
    min_distance: Tensor  # [episodes, steps + 1]
    snapshots: dict[int, tuple[Tensor, Tensor]] = field(default_factory=dict)  # step -> (r, v) of episode 0
    seconds: float = 0.0

    def summary(self) -> dict:
        return {
            "cost_mean": float(self.costs.mean()),
            "cost_std": float(self.costs.std()) if self.costs.numel() > 1 else 0.0,
            "costs": self.costs.tolist(),
            "velocity_difference_mean": self.velocity_difference.mean(0).tolist(),
            "velocity_difference_std": self.velocity_difference.std(0).tolist() if len(self.costs) > 1 else None,
            "min_distance_mean": self.min_distance.mean(0).tolist(),
            "min_distance_std": self.min_distance.std(0).tolist() if len(self.costs) > 1 else None,
            "seconds": self.seconds,
        }


def evaluate_controller(
    env: FlockingEnv, policy, steps: int, seed: int, snapshot_steps=(0, 300), postproc=None
) -> ControllerResult:
    """``env.batch_size[0]`` test episodes of ``steps`` steps from the flocks of ``seed``."""
    env.set_seed(seed)
    threads.apply()  # the cores the machine has free now (flockrl.app.threads), where the policy is on
    start = time.perf_counter()
    B = env.batch_size[0]
    chunk = chunk_steps(B, env.n_agents, env.aggregation.K, steps)
    collector = Collector(
        env,
        policy,
        frames_per_batch=B * chunk,
        total_frames=B * steps,
        postproc=postproc,
        auto_register_policy_transforms=False,
    )
    measures = FlightMeasures(B, snapshot_steps, env.radius)
    for batch in collector:
        measures.add(batch)
    collector.shutdown()
    return ControllerResult(
        measures.costs,
        measures.velocity_difference,
        measures.min_distance,
        measures.snapshots,
        time.perf_counter() - start,
    )


def evaluate(
    controllers: dict[str, object],
    make_env: Callable[[Aggregation], FlockingEnv],
    steps: int,
    seed: int,
    snapshot_steps=(0, 300),
    postproc_for=None,
) -> dict[str, ControllerResult]:
    """Evaluate ``{name: policy}`` on the same flocks; ``make_env(policy.aggregation)`` builds the
    test env for what a policy observes (one env per distinct aggregation).

    ``postproc_for(name)`` may give a collector post-processing step per controller.
    """
    results = {}
    envs: dict[Aggregation, FlockingEnv] = {}
    for name, policy in controllers.items():
        aggregation = policy.aggregation
        if aggregation not in envs:
            envs[aggregation] = make_env(aggregation)
        post = postproc_for(name) if postproc_for is not None else None
        results[name] = evaluate_controller(envs[aggregation], policy, steps, seed, snapshot_steps, post)
    return results
