"""The cell-list neighbour back-end: agents hashed into square cells of side ``cutoff``, each
agent's candidates the agents of the 3 x 3 cells around it, sums as sparse CSR products; a Verlet
list (:class:`NeighbourList`) reuses the candidates while no agent has moved far. Time and
memory grow with the number of true neighbours, not N^2. Same interface as
:class:`~flockrl.sim.neighbours.DensePairs` (see that module).
"""

from __future__ import annotations

import math
import warnings

import torch
from torch import Tensor

from flockrl.errors import BadInput

# The cell list's sums are sparse CSR products, which torch labels beta; they are exact sums.
warnings.filterwarnings("ignore", message="Sparse CSR tensor support is in beta state")

#: The cell list examines candidate pairs in blocks of about this many: its temporaries (about
#: 50 bytes per candidate) stay near 200 MB however many candidates a dense flock has.
CANDIDATE_BLOCK = 1 << 18
QUERY_BLOCK = 1 << 15  # agents whose runs are gathered at once


class CellStructure:
    """Candidate pairs closer than ``cutoff``, found by spatial hashing, in cell order.

    Leading batch dimensions are flattened: agent ``a`` of flock ``b`` is node ``b * N + a``.
    Nodes are sorted by cell (``order[rank] = node``) so that neighbours sit close in memory;
    ``row`` and ``col`` are the pairs' ranks, sorted by row. With ``queries`` (node indices),
    only pairs whose first agent is a query are listed (``row`` then indexes ``queries``).
    """

    def __init__(self, flat: Tensor, n_agents: int, cutoff: float, queries: Tensor | None = None):
        device = flat.device
        n_nodes = flat.shape[0]
        n_flocks = n_nodes // n_agents
        flock = torch.arange(n_flocks, device=device).repeat_interleave(n_agents)
        # Integer cell of every agent, shifted per flock so that the smallest is 1 (leaving room
        # for the -1 neighbour offset), then one int64 key per cell: (flock, cx, cy).
        cell = torch.floor(flat / cutoff).to(torch.int64)
        cell = cell - cell.view(n_flocks, n_agents, 2).amin(1).index_select(0, flock) + 1
        width, height = (int(e) for e in cell.amax(0) + 2)
        if n_flocks * width * height >= 2**62:
            raise BadInput(
                f"flock spread of {width * cutoff:.3g} x {height * cutoff:.3g} m is too large for "
                f"the cell list with cells of {cutoff} m; use backend='dense'"
            )
        key = (flock * width + cell[:, 0]) * height + cell[:, 1]
        sorted_key, self.order = torch.sort(key)
        self.rank = torch.empty_like(self.order)
        self.rank[self.order] = torch.arange(n_nodes, device=device)
        x, y = flat[:, 0].index_select(0, self.order), flat[:, 1].index_select(0, self.order)
        query_rank = None if queries is None else self.rank.index_select(0, queries)

        # The 3 x 3 cells around an agent's are 3 runs of the sorted order: each column's three
        # cells (cy - 1, cy, cy + 1) have consecutive keys, (key - 1 .. key + 1) + dx * height. A
        # run's bounds are counts of agents with smaller keys: read from a table of the whole
        # grid where it is not much larger than the flocks, else found by binary search. Then
        # exactly the runs' candidates are enumerated (in increasing key order, so that columns
        # come sorted), a block of queries at a time so that the temporaries stay bounded.
        grid = n_flocks * width * height
        if grid <= 4 * n_nodes + (1 << 20):
            below = torch.zeros(grid + 1, dtype=torch.int64, device=device)
            torch.cumsum(torch.bincount(key, minlength=grid), 0, out=below[1:])

            def agents_below(k: Tensor) -> Tensor:
                return below.index_select(0, k.reshape(-1)).reshape(k.shape)
        else:

            def agents_below(k: Tensor) -> Tensor:
                return torch.searchsorted(sorted_key, k)

        index = torch.int32 if n_nodes < 2**31 else torch.int64  # int32 ranks: faster to gather
        query_key = sorted_key if query_rank is None else sorted_key.index_select(0, query_rank)
        query_rank_i = None if query_rank is None else query_rank.to(index)
        column = torch.tensor([-height, 0, height], device=device)
        n_queries = query_key.numel()
        rows, cols = [], []
        for first in range(0, n_queries, QUERY_BLOCK):
            keys = query_key[first : first + QUERY_BLOCK, None] + column
            start = agents_below(keys - 1)
            count = (agents_below(keys + 2) - start).to(index)
            start = start.to(index)
            per_query = count.sum(-1, dtype=index)
            # Pieces of about CANDIDATE_BLOCK candidates: query q joins piece (candidates before q) // block.
            piece = torch.div(torch.cumsum(per_query, 0) - per_query, CANDIDATE_BLOCK, rounding_mode="floor")
            lo = 0
            for size in torch.unique_consecutive(piece, return_counts=True)[1].tolist():
                hi = lo + size
                row, col = _candidates(first + lo, start[lo:hi], count[lo:hi], per_query[lo:hi])
                row_rank = row if query_rank is None else query_rank_i.index_select(0, row)
                dx = x.index_select(0, row_rank) - x.index_select(0, col)
                dy = y.index_select(0, row_rank) - y.index_select(0, col)
                keep = ((dx * dx + dy * dy < cutoff * cutoff) & (row_rank != col)).nonzero().squeeze(-1)
                rows.append(row.index_select(0, keep))
                cols.append(col.index_select(0, keep))
                lo = hi
        empty = torch.zeros(0, dtype=index, device=device)
        self.row = torch.cat(rows) if rows else empty
        self.col = torch.cat(cols) if cols else empty
        self.queries, self.query_rank = queries, query_rank
        self.n_rows = n_nodes if queries is None else n_queries
        self.cutoff = cutoff
        self.positions = flat.clone()
        # int32 pairs where they fit: index_select and the CSR products run faster.
        if self.row.numel() >= 2**31:
            self.row, self.col = self.row.long(), self.col.long()
        counts = torch.bincount(self.row, minlength=self.n_rows)
        self.crow = torch.cat([counts.new_zeros(1), torch.cumsum(counts, 0)]).to(self.row.dtype)


def _candidates(first: int, start: Tensor, count: Tensor, per_query: Tensor) -> tuple[Tensor, Tensor]:
    """(query, rank) of every agent in the runs (``start``, ``count``) of queries ``first, ...``."""
    count, start = count.reshape(-1), start.reshape(-1)
    index, device = start.dtype, start.device
    shift = (start - (torch.cumsum(count, 0, dtype=index) - count)).repeat_interleave(count)
    col = torch.arange(shift.numel(), device=device, dtype=index) + shift
    row = torch.arange(first, first + per_query.numel(), device=device, dtype=index).repeat_interleave(per_query)
    return row, col


class NeighbourList:
    """A Verlet list on top of the cell list: candidates within ``cutoff + skin``, reused while
    no agent has moved more than ``skin / 2`` relative to its flock's mean displacement (so no
    pair can have come ``skin`` closer). Results do not depend on when it was rebuilt.

    Where agents move so fast that a list would not outlast two steps (more than ``skin / 4`` per
    step), the skin only adds candidates: the list is then rebuilt every step without one, until
    they slow down.
    """

    def __init__(self, cutoff: float, skin: float):
        self.cutoff, self.skin = cutoff, skin
        self.structure: CellStructure | None = None
        self.rebuilds = 0
        self._skin = skin  # the current list's
        self._steps = 0  # calls since it was built

    def pairs(self, positions: Tensor) -> CellListPairs:
        flat = positions.reshape(-1, 2)
        n = positions.shape[-2]
        s = self.structure
        self._steps += 1
        if s is None or s.positions.shape != flat.shape or s.positions.device != flat.device:
            self._build(flat, n, self.skin)
        elif (moved := self._moved(flat, s, n)) > self._skin / 2:
            self._build(flat, n, self.skin if moved / self._steps < self.skin / 4 else 0.0)
        return CellListPairs(positions, self.cutoff, structure=self.structure)

    def _build(self, flat: Tensor, n: int, skin: float) -> None:
        self.structure = CellStructure(flat, n, self.cutoff + skin)
        self._skin, self._steps = skin, 0
        self.rebuilds += 1

    @staticmethod
    def _moved(flat: Tensor, s: CellStructure, n: int) -> float:
        """The largest displacement of an agent since the build, relative to its flock's (inf if not finite)."""
        moved = (flat - s.positions).view(-1, n, 2)
        moved = moved - moved.mean(1, keepdim=True)
        largest = float(moved.square().sum(-1).amax().sqrt())
        return largest if math.isfinite(largest) else math.inf


class CellListPairs:
    """Pairs from a :class:`CellStructure`, evaluated at the current positions, as an edge list.

    The listed pairs are a superset of those closer than ``cutoff`` (a Verlet list adds a
    skin); every use masks with ``sq_dist < r^2``, r <= cutoff, so the extra pairs add nothing.
    """

    def __init__(
        self,
        positions: Tensor,
        cutoff: float,
        queries: Tensor | None = None,
        structure: CellStructure | None = None,
        senders: Tensor | None = None,
    ):
        *batch, n, _ = positions.shape
        self.batch_shape = torch.Size(batch)
        self.n_agents = n
        flat = positions.reshape(-1, 2)
        self.n_nodes = flat.shape[0]
        if structure is None:
            structure = CellStructure(flat, n, cutoff, queries)
        self.structure = s = structure
        row_rank = s.row if s.queries is None else s.query_rank.index_select(0, s.row)
        sent = flat if senders is None else senders.reshape(-1, 2)
        self.dx = _ranked(flat[:, 0], s).index_select(0, row_rank) - _ranked(sent[:, 0], s).index_select(0, s.col)
        self.dy = _ranked(flat[:, 1], s).index_select(0, row_rank) - _ranked(sent[:, 1], s).index_select(0, s.col)
        self.sq_dist = self.dx * self.dx + self.dy * self.dy
        self.cutoff = cutoff

    @property
    def index_i(self) -> Tensor:
        """Node index of each pair's first agent i."""
        s = self.structure
        return s.order.index_select(0, s.row) if s.queries is None else s.queries.index_select(0, s.row)

    @property
    def index_j(self) -> Tensor:
        return self.structure.order.index_select(0, self.structure.col)

    @property
    def is_lower(self) -> Tensor:
        return self.index_j < self.index_i

    def receiver(self, per_agent: Tensor) -> Tensor:
        """A per-agent quantity ``[..., N]`` of each pair's i, ``[E]``."""
        s = self.structure
        row_rank = s.row if s.queries is None else s.query_rank.index_select(0, s.row)
        return _ranked(per_agent.reshape(-1), s).index_select(0, row_rank)

    def sender(self, per_agent: Tensor) -> Tensor:
        """A per-agent quantity ``[..., N]`` of each pair's j, ``[E]``."""
        return _ranked(per_agent.reshape(-1), self.structure).index_select(0, self.structure.col)

    def _to_nodes(self, per_row: Tensor) -> Tensor:
        """Rows in cell order -> ``[..., N, F]`` in node order."""
        s = self.structure
        if s.queries is not None:
            out = per_row.new_zeros(self.n_nodes, per_row.shape[-1])
            out[s.queries] = per_row
        else:
            out = per_row.index_select(0, s.rank)
        return out.reshape(*self.batch_shape, self.n_agents, per_row.shape[-1])

    def _matrix(self, values: Tensor) -> Tensor:
        s = self.structure
        return torch.sparse_csr_tensor(s.crow, s.col, values, (s.n_rows, self.n_nodes), check_invariants=False)

    def row_sums(self, per_pair: list[Tensor]) -> Tensor:
        """``sum_j q_ij`` for each per-pair quantity ``[E]`` -> ``[..., N, m]``."""
        # One sparse matrix-vector product per quantity: faster than a scatter of the stack.
        ones = per_pair[0].new_ones(self.n_nodes, 1)
        return self._to_nodes(torch.cat([self._matrix(q) @ ones for q in per_pair], -1))

    def neighbour_sum(self, weights: Tensor, values: Tensor) -> Tensor:
        """``sum_j w_ij values_j``: ``[E]`` weights, ``[..., N, F]`` values (a sparse CSR product)."""
        flat = values.reshape(self.n_nodes, -1).index_select(0, self.structure.order)
        return self._to_nodes(self._matrix(weights) @ flat).reshape(*values.shape[:-1], -1)

    def adjacency(self, weights: Tensor) -> Tensor:
        """The dense ``[..., N, N]`` matrix of a per-pair quantity (N^2 memory: use sparingly)."""
        n = self.n_agents
        out = weights.new_zeros(self.n_nodes, n)
        out[self.index_i, self.index_j % n] = weights
        return out.reshape(*self.batch_shape, n, n)


def _ranked(per_node: Tensor, structure: CellStructure) -> Tensor:
    """A flat per-node quantity in the structure's cell order."""
    return per_node.index_select(0, structure.order)
