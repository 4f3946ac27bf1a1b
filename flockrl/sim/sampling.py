"""Initial flock positions under the paper's rule: every agent has at least two neighbours within
R and no two agents are closer than ``min_distance``.

Two methods:

* ``"flock"``: whole-flock rejection. Candidate flocks are drawn uniformly on the disc, many at
  once, and kept only if the whole flock obeys the rule: exactly the paper's distribution (uniform
  positions conditioned on the rule). Acceptance falls fast with N (about 1 in 240 at N = 100 and
  1 in 5,500 at N = 150 with R = 1), so the test is cheap first: a sweep over the agents sorted by
  x finds close pairs in O(N) per flock, and only the few survivors get the full N^2 degree test.
* ``"agent"``: draw every agent, then redraw only the offending agents (those with fewer than two
  neighbours and, of each too-close pair, the one with the larger index) until none is left. This
  is not the conditioned distribution (redrawn agents land where the rule allows, which slightly
  favours sparse regions), but it converges in a few rounds at any N.

``"auto"`` uses ``"flock"`` up to :data:`WHOLE_FLOCK_MAX_AGENTS` agents and ``"agent"`` above.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from flockrl.errors import BadInput
from flockrl.options import INIT_METHODS
from flockrl.sim.cell_list import CellListPairs
from flockrl.sim.neighbours import find_pairs, pairs_within

#: Above this flock size ``method="auto"`` redraws offending agents instead of whole flocks: at
#: N = 160 and R = 1 whole-flock acceptance is about 1 in 10^4, and it falls ~10x per 15 agents.
WHOLE_FLOCK_MAX_AGENTS = 160

# Candidate flocks examined per call: enough for a few thousand times the expected cost at
# N = 150 (1 in 5,500), small enough to fail within seconds when the rule cannot be met.
_CANDIDATE_BUDGET_MIN = 200_000
_CANDIDATE_BUDGET_PER_FLOCK = 50_000
_AGENT_ROUNDS = 1_000
_SWEEP_WINDOW = 8
_DENSE_BLOCK = 1 << 22  # pairs compared at once


def uniform_disc(shape: tuple[int, ...], radius: float, generator, device) -> Tensor:
    """Points uniform on a disc of ``radius`` around the origin, ``[*shape, 2]``."""
    r = radius * torch.rand(shape, generator=generator, device=device).sqrt()
    theta = (2 * math.pi) * torch.rand(shape, generator=generator, device=device)
    return torch.stack([r * torch.cos(theta), r * torch.sin(theta)], -1)


def offending_agents(position: Tensor, radius: float, min_distance: float, backend: str = "auto") -> Tensor:
    """``[..., N]`` bool: agents with fewer than 2 neighbours, or the larger index of a close pair."""
    pairs = find_pairs(position, max(radius, min_distance), backend)
    neighbours = (pairs.sq_dist < radius * radius).to(position.dtype)
    close = ((pairs.sq_dist < min_distance * min_distance) & pairs.is_lower).to(position.dtype)
    counts = pairs.row_sums([neighbours, close])
    return (counts[..., 0] < 2) | (counts[..., 1] > 0)


def _has_close_pair(position: Tensor, min_distance: float) -> Tensor:
    """``[C]`` bool: whether a flock ``[C, N, 2]`` has two agents closer than ``min_distance``.

    Sorted by x, a close pair is at most ``_SWEEP_WINDOW`` places apart unless more than that many
    agents share an x-interval of width ``min_distance``; those rare flocks get the full test.
    """
    x, order = torch.sort(position[..., 0], dim=-1)
    y = position[..., 1].gather(-1, order)
    limit = min_distance * min_distance
    window = min(_SWEEP_WINDOW, position.shape[-2] - 1)
    close = torch.zeros(position.shape[0], dtype=torch.bool, device=position.device)
    for k in range(1, window + 1):
        sq = (x[:, k:] - x[:, :-k]).square() + (y[:, k:] - y[:, :-k]).square()
        close |= (sq < limit).any(-1)
    crowded = ~close
    if window < position.shape[-2] - 1:
        crowded &= ((x[:, window:] - x[:, :-window]) < min_distance).any(-1)
    if crowded.any():
        flock = pairs_within(position[crowded], min_distance)[0]
        close[crowded] = torch.bincount(flock, minlength=int(crowded.sum())) > 0
    return close


def _whole_flocks(n_flocks, n_agents, disc_radius, radius, min_distance, generator, device, budget) -> Tensor:
    accepted: list[Tensor] = []
    n_accepted = drawn = 0
    if budget is None:
        budget = max(_CANDIDATE_BUDGET_MIN, _CANDIDATE_BUDGET_PER_FLOCK * n_flocks)
    # Chunks sized from the acceptance seen so far, at most about 2^22 agents at once.
    max_chunk = max(1, (1 << 22) // n_agents)
    while n_accepted < n_flocks:
        acceptance = (n_accepted + 1) / (drawn + 64)
        chunk = int(min(max_chunk, budget - drawn, max(16, 1.5 * (n_flocks - n_accepted) / acceptance)))
        if drawn >= budget:
            raise BadInput(
                f"could not sample {n_flocks} initial flock(s) of n_agents={n_agents} with "
                f"radius={radius} on a disc of radius {disc_radius:.3g} within {budget} candidate "
                f"flocks ({n_accepted} met the rule: every agent >= 2 neighbours, none closer than "
                f"{min_distance} m); use a larger radius, fewer agents, or init_method='agent'"
            )
        candidates = uniform_disc((chunk, n_agents), disc_radius, generator, device)
        drawn += chunk
        candidates = candidates[~_has_close_pair(candidates, min_distance)]
        # The full test on the survivors, a block at a time: [block, N, N] pairs up to DENSE_MAX_AGENTS.
        block = max(1, _DENSE_BLOCK // (n_agents * n_agents))
        good = [~offending_agents(c, radius, min_distance).any(-1) for c in candidates.split(block)]
        candidates = candidates[torch.cat(good)] if good else candidates
        accepted.append(candidates)
        n_accepted += len(candidates)
    return torch.cat(accepted)[:n_flocks]


def _agent_redraw(n_flocks, n_agents, disc_radius, radius, min_distance, generator, device, budget) -> Tensor:
    position = uniform_disc((n_flocks, n_agents), disc_radius, generator, device)
    flat = position.view(-1, 2)
    cutoff = max(radius, min_distance)
    # Full check once; afterwards only the moved agents' neighbourhoods can change, so each
    # round looks at them alone and keeps every agent's degree up to date incrementally.
    pairs = CellListPairs(position, cutoff)
    near = pairs.sq_dist < radius * radius
    degree = torch.zeros(flat.shape[0], dtype=torch.int64, device=device)
    degree.index_add_(0, pairs.index_i[near], torch.ones_like(pairs.index_i[near]))
    close = pairs.sq_dist < min_distance * min_distance
    too_close = pairs.index_i[close & pairs.is_lower]
    rounds = _AGENT_ROUNDS if budget is None else budget
    for _ in range(rounds):
        bad = degree < 2
        bad[too_close] = True
        moved = bad.nonzero().squeeze(-1)
        if moved.numel() == 0:
            return position
        # Neighbours lose the moved agents, the moved agents are redrawn, then counted again.
        old = CellListPairs(position, cutoff, queries=moved)
        lost = old.index_j[(old.sq_dist < radius * radius) & ~bad[old.index_j]]
        degree.index_add_(0, lost, -torch.ones_like(lost))
        flat[moved] = uniform_disc((moved.numel(),), disc_radius, generator, device)
        new = CellListPairs(position, cutoff, queries=moved)
        near = new.sq_dist < radius * radius
        degree[moved] = 0
        degree.index_add_(0, new.index_i[near], torch.ones_like(new.index_i[near]))
        gained = new.index_j[near & ~bad[new.index_j]]
        degree.index_add_(0, gained, torch.ones_like(gained))
        close = new.sq_dist < min_distance * min_distance
        too_close = torch.maximum(new.index_i[close], new.index_j[close])
    raise BadInput(
        f"could not place n_agents={n_agents} with radius={radius} on a disc of radius "
        f"{disc_radius:.3g} in {rounds} rounds of redrawing ({moved.numel()} agents still "
        f"break the rule: >= 2 neighbours, none closer than {min_distance} m); the flock is too "
        f"dense or too sparse: change disc_radius or radius"
    )


def sample_flock_positions(
    n_flocks: int,
    n_agents: int,
    disc_radius: float,
    radius: float,
    min_distance: float = 0.1,
    method: str = "auto",
    generator: torch.Generator | None = None,
    device: torch.device | str = "cpu",
    max_tries: int | None = None,
) -> Tensor:
    """``[n_flocks, n_agents, 2]`` positions on a disc that obey the rule (see module doc).

    ``max_tries`` bounds the work before a ValueError: candidate flocks for ``"flock"`` (default
    max(200,000, 50,000 per flock)), redraw rounds for ``"agent"`` (default 1,000).
    """
    if method not in INIT_METHODS:
        raise BadInput(f"init_method={method!r} is not allowed: expected one of {INIT_METHODS}")
    if n_agents < 3:
        raise BadInput(f"n_agents={n_agents}: the random flock needs n_agents >= 3 (two neighbours each)")
    if method == "auto":
        method = "flock" if n_agents <= WHOLE_FLOCK_MAX_AGENTS else "agent"
    sampler = _whole_flocks if method == "flock" else _agent_redraw
    return sampler(n_flocks, n_agents, disc_radius, radius, min_distance, generator, device, max_tries)
