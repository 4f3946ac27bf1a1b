"""The paper's measures of a flight (Fig. 2), per test episode and step, in memory that grows with N.

* cost: the sum over steps of the velocity variance (1/N) sum_i ||v_i - mean v||^2 (from the
  env's reward, minus that variance);
* velocity difference: the mean over agents of ||v_i - mean v|| (m/s);
* minimum neighbour distance: the mean over agents of the exact distance to the nearest agent (m).

The nearest-neighbour distance has two paths that give the same numbers bit for bit: up to
:data:`~flockrl.sim.neighbours.DENSE_MAX_AGENTS` agents every pair of a flock is compared (in one pass by
flockrl's C++ kernel, :mod:`flockrl.kernels`, where it builds, else by torch); above, a
cell-list search whose radius doubles only for the agents it has not resolved yet, so memory
grows with the candidates, not N^2. :class:`FlightMeasures` takes an evaluation's collector
batches one after another and keeps only these per-step numbers and the few wanted snapshots.
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase
from torch import Tensor

from flockrl import kernels
from flockrl.keys import POSITION, REWARD, VELOCITY
from flockrl.sim.cell_list import CellStructure
from flockrl.sim.neighbours import DENSE_MAX_AGENTS

#: The dense path compares the pairs of this many flocks' worth of N^2 at once.
_DENSE_BLOCK = 1 << 22


def velocity_difference(velocity: Tensor) -> Tensor:
    """``[..., N, 2] -> [...]``: the mean over agents of ||v_i - mean v||."""
    return (velocity - velocity.mean(-2, keepdim=True)).norm(dim=-1).mean(-1)


def nearest_neighbour_distance(position: Tensor, radius_hint: float | None = None, dense: bool | None = None) -> Tensor:
    """``[..., N, 2] -> [..., N]``: each agent's exact distance to its nearest other agent.

    ``dense`` forces a path (None: dense up to ``DENSE_MAX_AGENTS`` agents). ``radius_hint`` (the
    communication radius, say) only caps where the sparse search starts; the answer does not
    depend on it. A flock of one agent has no neighbour: inf.
    """
    n = position.shape[-2]
    if dense is None:
        dense = n <= DENSE_MAX_AGENTS
    flat = position.reshape(-1, n, 2)
    nearest = _dense_nearest(flat) if dense else _sparse_nearest(flat, radius_hint)
    return nearest.reshape(position.shape[:-1])


def _squared(a: Tensor, b: Tensor) -> Tensor:
    """||a - b||^2 per row, one formula for both paths (their numbers must agree bit for bit)."""
    dx, dy = a[..., 0] - b[..., 0], a[..., 1] - b[..., 1]
    return dx * dx + dy * dy


def _dense_nearest(flat: Tensor) -> Tensor:
    """Every pair of each flock: by flockrl's C++ kernel where it takes ``flat`` (the same numbers, one pass), else
    by :func:`_torch_dense_nearest`."""
    if flat.device.type == "cpu" and flat.dtype in (torch.float32, torch.float64) and kernels.load():
        return torch.ops.flockrl.nearest_squared(flat).sqrt()
    return _torch_dense_nearest(flat)


def _torch_dense_nearest(flat: Tensor) -> Tensor:
    """Every pair of each flock by torch's operations, a block of flocks at a time (the kernel's reference)."""
    n = flat.shape[1]
    block = max(1, _DENSE_BLOCK // (n * n))
    eye = torch.eye(n, dtype=torch.bool, device=flat.device)
    out = []
    for p in flat.split(block):
        sq = _squared(p.unsqueeze(-2), p.unsqueeze(-3)).masked_fill_(eye, math.inf)
        out.append(sq.amin(-1))
    return torch.cat(out).sqrt()


def _sparse_nearest(flat: Tensor, radius_hint: float | None) -> Tensor:
    """Cell lists of growing radius: an agent with another within r is resolved exactly (every
    agent closer than r is a candidate); the others are searched again at 2r."""
    n_flocks, n, _ = flat.shape
    extent = flat.amax(1) - flat.amin(1)  # [B, 2]
    spread = float(extent.square().sum(-1).sqrt().amax())
    if spread == 0:  # every flock's agents on one point
        return torch.full(flat.shape[:2], 0.0 if n > 1 else math.inf, dtype=flat.dtype, device=flat.device).flatten()
    # Start near the mean spacing of the sparsest flock (on a plane, or on a line): a few
    # candidates per agent, most of them resolved at once.
    radius = max(float((extent[:, 0] * extent[:, 1]).amax() / n) ** 0.5, spread / n)
    if radius_hint is not None:
        radius = min(radius, radius_hint)
    nodes = flat.reshape(-1, 2)
    best = torch.full((nodes.shape[0],), math.inf, device=flat.device, dtype=flat.dtype)
    queries = None  # every agent, the first time
    while True:
        s = CellStructure(nodes, n, radius, queries)
        i = s.order.index_select(0, s.row) if queries is None else queries.index_select(0, s.row)
        j = s.order.index_select(0, s.col)
        best.scatter_reduce_(0, i, _squared(nodes.index_select(0, i), nodes.index_select(0, j)), "amin")
        queries = torch.isinf(best).nonzero().squeeze(-1)
        if queries.numel() == 0 or radius > spread:  # beyond the spread only a flock of one is left
            return best.sqrt()
        radius *= 2


class FlightMeasures:
    """The measures of ``B`` test episodes, fed collector batches ``[B, T]`` in order.

    Keeps per episode the cost, and per episode and step (the initial state included) the velocity
    difference and the mean nearest-neighbour distance; of episode 0, the positions and
    velocities at ``snapshot_steps``. Nothing else of a batch is kept.
    """

    def __init__(self, n_episodes: int, snapshot_steps=(), radius_hint: float | None = None):
        self.costs = torch.zeros(n_episodes)
        self.wanted = set(snapshot_steps)
        self.radius_hint = radius_hint
        self.snapshots: dict[int, tuple[Tensor, Tensor]] = {}
        self._speed: list[Tensor] = []
        self._nearest: list[Tensor] = []
        self._steps = 0  # steps taken so far

    def add(self, batch: TensorDictBase) -> None:
        if self._steps == 0:  # the initial state
            self._record(batch[:, :1], 0)
        after = batch["next"]
        self.costs += -after[REWARD][..., 0, 0].sum(-1).cpu()
        self._record(after, self._steps + 1)
        self._steps += batch.shape[1]

    def _record(self, states: TensorDictBase, first_step: int) -> None:
        """The measures of ``states`` ``[B, t]``, whose column 0 is the state after ``first_step`` steps."""
        position, velocity = states[POSITION], states[VELOCITY]
        self._speed.append(velocity_difference(velocity).cpu())
        self._nearest.append(nearest_neighbour_distance(position, self.radius_hint).mean(-1).cpu())
        for step in self.wanted:
            t = step - first_step
            if 0 <= t < states.shape[1]:
                self.snapshots[step] = (position[0, t].cpu().clone(), velocity[0, t].cpu().clone())

    @property
    def velocity_difference(self) -> Tensor:
        """``[episodes, steps + 1]``."""
        return torch.cat(self._speed, 1)

    @property
    def min_distance(self) -> Tensor:
        """``[episodes, steps + 1]``: the mean over agents of the distance to the nearest agent."""
        return torch.cat(self._nearest, 1)
