"""Neighbour back-ends: the ordered pairs (i, j), j != i, of agents closer than a cut-off.

Two back-ends give the same answers through the same small interface:

* :class:`DensePairs` keeps every pair of a flock as an ``[..., N, N]`` block. It is the fastest
  choice for small flocks and keeps any leading batch dimensions.
* :class:`~flockrl.sim.cell_list.CellListPairs` hashes agents into square cells of side ``cutoff`` and only looks at the
  3 x 3 cells around each agent, so its time and memory grow with the number of true neighbours
  (linearly in N at fixed density) instead of N^2.

Everything downstream (features, experts, the aggregation history) is written against the
interface: ``dx``, ``dy`` (d_ij = r_i - r_j) and ``sq_dist`` per pair, ``is_lower`` (j < i),
``row_sums`` (sum per-pair quantities over j) and ``neighbour_sum`` (sum j's node values with
per-pair weights).
"""

from __future__ import annotations

import torch
from torch import Tensor

from flockrl.errors import BadInput
from flockrl.options import NEIGHBOUR_BACKENDS
from flockrl.sim.cell_list import CellListPairs, CellStructure, NeighbourList

#: ``backend="auto"`` uses the dense back-end up to this many agents per flock (the crossover
#: measured by ``benchmarks/bench_env.py``), the cell list above it.
DENSE_MAX_AGENTS = 256


class DensePairs:
    """All pairs of each flock as ``[..., N, N]`` tensors; row i, column j."""

    def __init__(self, positions: Tensor, cutoff: float, senders: Tensor | None = None):
        self.n_agents = n = positions.shape[-2]
        sent = positions if senders is None else senders  # where each j is known to be (see find_pairs)
        self.dx = positions[..., 0].unsqueeze(-1) - sent[..., 0].unsqueeze(-2)  # d_ij = r_i - r_j
        self.dy = positions[..., 1].unsqueeze(-1) - sent[..., 1].unsqueeze(-2)
        # i == i is never a pair: the largest finite distance drops it from every `s < r^2` test
        # (finite, because torch.compile's fast-math code must never meet an inf).
        eye = torch.eye(n, dtype=torch.bool, device=positions.device)
        far = torch.finfo(positions.dtype).max
        self.sq_dist = torch.where(eye, far, self.dx * self.dx + self.dy * self.dy)
        self.cutoff = cutoff

    @property
    def is_lower(self) -> Tensor:
        n = self.n_agents
        return torch.ones(n, n, dtype=torch.bool, device=self.dx.device).tril(-1)

    def row_sums(self, per_pair: list[Tensor]) -> Tensor:
        """``sum_j q_ij`` for each per-pair quantity ``[..., N, N]`` -> ``[..., N, m]``."""
        return torch.stack([q.sum(-1) for q in per_pair], -1)

    def receiver(self, per_agent: Tensor) -> Tensor:
        """A per-agent quantity ``[..., N]`` of each pair's i (broadcastable per pair)."""
        return per_agent.unsqueeze(-1)

    def sender(self, per_agent: Tensor) -> Tensor:
        """A per-agent quantity ``[..., N]`` of each pair's j (broadcastable per pair)."""
        return per_agent.unsqueeze(-2)

    def neighbour_sum(self, weights: Tensor, values: Tensor) -> Tensor:
        """``sum_j w_ij values_j``: ``[..., N, N]`` weights, ``[..., N, F]`` values."""
        return weights @ values

    def adjacency(self, weights: Tensor) -> Tensor:
        """The ``[..., N, N]`` matrix of a per-pair quantity (zero off the pair set)."""
        return weights


Pairs = DensePairs | CellListPairs


def resolve_backend(backend: str, n_agents: int) -> str:
    """The concrete back-end for ``backend`` at this flock size."""
    if backend not in NEIGHBOUR_BACKENDS:
        raise BadInput(f"neighbours={backend!r} is not allowed: expected one of {NEIGHBOUR_BACKENDS}")
    if backend == "auto":
        return "dense" if n_agents <= DENSE_MAX_AGENTS else "cell_list"
    return backend


def pairs_within(positions: Tensor, radius: float) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Every unordered pair ``i < j`` of agents closer than ``radius`` in flocks ``[..., N, 2]``.

    Returns ``(flock, i, j, distance)``, each ``[P]``, sorted by flock, then i, then j (leading
    dimensions are flattened into ``flock``). Up to :data:`DENSE_MAX_AGENTS` agents the pairs of
    a block of flocks are compared all at once; above, a cell list finds them, so memory grows
    with the pairs found, not with N^2. Both paths test the same squared distances: they give the
    same pairs and distances bit for bit.
    """
    n = positions.shape[-2]
    flat = positions.reshape(-1, n, 2)
    limit = radius * radius
    if n <= DENSE_MAX_AGENTS:
        block = max(1, 2**22 // (n * n))
        upper = torch.ones(n, n, dtype=torch.bool, device=positions.device).triu(1)
        found, distances = [], []
        for start in range(0, flat.shape[0], block):
            p = flat[start : start + block]
            dx = p[..., 0].unsqueeze(-1) - p[..., 0].unsqueeze(-2)
            dy = p[..., 1].unsqueeze(-1) - p[..., 1].unsqueeze(-2)
            sq = dx * dx + dy * dy
            close = (sq < limit) & upper
            index = close.nonzero()
            index[:, 0] += start
            found.append(index)
            distances.append(sq[close].sqrt())
        flock, i, j = torch.cat(found).unbind(-1)
        return flock, i, j, torch.cat(distances)
    s = CellStructure(flat.reshape(-1, 2), n, radius)
    node_i, node_j = s.order.index_select(0, s.row), s.order.index_select(0, s.col)
    keep = node_i < node_j
    node_i, node_j = node_i[keep], node_j[keep]
    order = torch.argsort(node_i * n + node_j % n)
    node_i, node_j = node_i[order], node_j[order]
    points = flat.reshape(-1, 2)
    d = points.index_select(0, node_i) - points.index_select(0, node_j)
    sq = d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1]
    return node_i // n, node_i % n, node_j % n, sq.sqrt()


def find_pairs(
    positions: Tensor,
    cutoff: float,
    backend: str = "auto",
    cache: NeighbourList | None = None,
    senders: Tensor | None = None,
) -> Pairs:
    """The pairs of agents closer than ``cutoff`` in flocks of positions ``[..., N, 2]``.

    With the cell list, a :class:`NeighbourList` ``cache`` reuses candidates across steps.
    With ``senders``, d_ij = r_i - s_j: where each agent i believes j is (stale positions,
    with a delayed radio); the pairs then cover ``|r_i - s_j| < cutoff``.
    """
    if resolve_backend(backend, positions.shape[-2]) == "dense":
        return DensePairs(positions, cutoff, senders)
    if senders is not None:
        shift = float((senders - positions).norm(dim=-1).amax()) if positions.numel() else 0.0
        structure = CellStructure(positions.reshape(-1, 2), positions.shape[-2], cutoff + shift)
        return CellListPairs(positions, cutoff, structure=structure, senders=senders)
    if cache is not None:
        return cache.pairs(positions)
    return CellListPairs(positions, cutoff)
