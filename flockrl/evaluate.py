"""Evaluation: every controller on the same test flocks, with the paper's measures.

For each controller the env is re-seeded with the same evaluation seed, so every controller
starts from the same initial flocks (and, with a stochastic dt, sees the same sequence of step
lengths). Rollouts go through TorchRL's Collector in chunks, so memory stays bounded and any
collector post-processing (the MCAP recorder, for one) attaches the usual way.

Measures per test episode and step (the paper's Fig. 2):
* cost: the sum over steps of the velocity variance (1/N) sum_i ||v_i - mean v||^2;
* velocity difference: the mean over agents of ||v_i - mean v|| (m/s);
* minimum neighbour distance: the mean over agents of the distance to the nearest agent (m);
  above 1,024 agents, agents with no other agent within 4 R are left out of the mean.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import torch
from torch import Tensor
from torchrl.collectors import Collector

from flockrl.env import FlockingEnv
from flockrl.keys import Aggregation
from flockrl.neighbours import CellStructure

#: Steps per collector batch: bounds the memory of long evaluations of large flocks.
CHUNK_STEPS = 100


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


def nearest_neighbour_distance(position: Tensor, search_radius: float) -> Tensor:
    """``[..., N]``: each agent's distance to its nearest agent (inf beyond ``search_radius``)."""
    n = position.shape[-2]
    if n <= 1024:
        d = torch.cdist(position, position)
        d = d + torch.diag(torch.full((n,), math.inf, device=position.device, dtype=position.dtype))
        return d.min(-1).values
    flat = position.reshape(-1, 2)
    s = CellStructure(flat, n, search_radius)
    sorted_pos = flat.index_select(0, s.order)
    dist = (sorted_pos.index_select(0, s.row) - sorted_pos.index_select(0, s.col)).norm(dim=-1)
    nearest = torch.full((flat.shape[0],), math.inf, device=flat.device, dtype=flat.dtype)
    nearest = nearest.scatter_reduce(0, s.row, dist, "amin")
    return nearest.index_select(0, s.rank).reshape(position.shape[:-1])


def _measures(agents, radius: float) -> tuple[Tensor, Tensor]:
    velocity, position = agents["velocity"], agents["position"]
    speed_diff = (velocity - velocity.mean(-2, keepdim=True)).norm(dim=-1).mean(-1)
    return speed_diff, nearest_neighbour_distance(position, 4 * radius).nan_to_num(nan=0.0, posinf=math.nan).nanmean(-1)


def evaluate_controller(
    env: FlockingEnv, policy, steps: int, seed: int, snapshot_steps=(0, 300), postproc=None
) -> ControllerResult:
    """``env.batch_size[0]`` test episodes of ``steps`` steps from the flocks of ``seed``."""
    env.set_seed(seed)
    start = time.perf_counter()
    B = env.batch_size[0]
    chunk = max(d for d in range(1, min(CHUNK_STEPS, steps) + 1) if steps % d == 0)
    collector = Collector(
        env,
        policy,
        frames_per_batch=B * chunk,
        total_frames=B * steps,
        postproc=postproc,
        auto_register_policy_transforms=False,
    )
    costs = torch.zeros(B)
    speed, nearest = [], []
    snapshots = {}
    wanted = set(snapshot_steps)
    for k, batch in enumerate(collector):
        if k == 0:  # the initial state
            v0, d0 = _measures(batch[:, 0]["agents"], env.radius)
            speed.append(v0[:, None])
            nearest.append(d0[:, None])
            if 0 in wanted:
                snapshots[0] = (batch[0, 0]["agents", "position"].clone(), batch[0, 0]["agents", "velocity"].clone())
        after = batch["next"]
        costs += -after["agents", "reward"][..., 0, 0].sum(-1)
        v, d = _measures(after["agents"], env.radius)
        speed.append(v)
        nearest.append(d)
        for n in wanted:
            t = n - 1 - k * chunk  # batch column t holds the state after step k * chunk + t + 1
            if 0 <= t < chunk:
                snapshots[n] = (after[0, t]["agents", "position"].clone(), after[0, t]["agents", "velocity"].clone())
    collector.shutdown()
    return ControllerResult(costs, torch.cat(speed, 1), torch.cat(nearest, 1), snapshots, time.perf_counter() - start)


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
