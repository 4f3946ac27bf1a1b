"""The flocking math of Tolstaya et al. (CoRL 2019), batched over any leading dimensions.

Conventions (docs/design.md): d_ij = r_i - r_j, s_ij = ||d_ij||^2, N_i = {j != i : ||d_ij|| < R}.

* features x_i = [sum_{N_i} (v_i - v_j), sum_{N_i} d_ij / s_ij^2, sum_{N_i} d_ij / s_ij]
* grad_{r_i} U(r_i, r_j) = -2 d_ij / s_ij^2 + 2 d_ij / s_ij when ||d_ij|| < rho, else 0
* global expert u*_i = -sum_j (v_i - v_j) - sum_j grad U, over every agent j
* local expert u+_i: the same two sums over j in N_i only
* both saturated per axis to [-u_max, u_max]

Positions and velocities are ``[..., N, 2]``. :func:`flock_terms` computes everything one env
step needs from one set of pairs; the small public functions below are views of it.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

from flockrl.sim.neighbours import Pairs, find_pairs


class FlockTerms(NamedTuple):
    """What one pass over the pairs gives: the observation and both experts' actions."""

    features: Tensor  # [..., N, 6] x_i
    degree: Tensor  # [..., N] |N_i|
    global_action: Tensor | None  # [..., N, 2]; None when not asked for
    local_action: Tensor  # [..., N, 2]
    received: Tensor | None  # [..., N, F] sum_{j in N_i} messages_j, when messages are given


def flock_terms(
    pairs: Pairs,
    velocity: Tensor,
    radius: float,
    rho: float,
    u_max: float,
    messages: Tensor | None = None,
    link_mask: Tensor | None = None,
    sender_velocity: Tensor | None = None,
    with_global: bool = True,
) -> FlockTerms:
    """Features, degrees and both experts from pairs found with a cut-off >= max(radius, rho).

    ``messages`` (``[..., N, F]``) are what each agent sends its neighbours; their sum over N_i
    comes back as ``received`` in the same matrix product as the velocity feature. What an agent
    computes locally (features, local expert, received messages) can be limited to the pairs of
    ``link_mask`` (the messages that arrived) and use ``sender_velocity`` (what the neighbours
    reported, by default their velocities now); the global expert always sees every pair.
    """
    sq_dist = pairs.sq_dist
    in_radius = sq_dist < radius * radius
    local = in_radius if link_mask is None else in_radius & link_mask
    sums = potential_sums(pairs, local)
    sum_d4, sum_d2 = sums[..., 0:2], sums[..., 2:4]
    # grad U summed over pairs within rho: 2 sum d/s - 2 sum d/s^2.
    if rho == radius:
        grad_local = 2.0 * sum_d2 - 2.0 * sum_d4
    else:
        rho_sums = potential_sums(pairs, local & (sq_dist < rho * rho))
        grad_local = 2.0 * rho_sums[..., 2:4] - 2.0 * rho_sums[..., 0:2]

    # Degrees, neighbours' velocities and the received messages in one product with the graph.
    link = local.to(velocity.dtype)
    sent = velocity if sender_velocity is None else sender_velocity
    node_values = [velocity.new_ones(*velocity.shape[:-1], 1), sent]
    if messages is not None:
        node_values.append(messages)
    summed = pairs.neighbour_sum(link, torch.cat(node_values, -1))
    degree, neighbour_velocity = summed[..., 0], summed[..., 1:3]
    received = summed[..., 3:] if messages is not None else None
    velocity_diff = degree.unsqueeze(-1) * velocity - neighbour_velocity
    features = torch.cat([velocity_diff, sum_d4, sum_d2], -1)
    local_action = (-velocity_diff - grad_local).clamp(-u_max, u_max)

    global_action = None
    if with_global:
        shared = grad_local if rho == radius and link_mask is None else None
        global_action = global_expert_action(pairs, velocity, rho, u_max, shared)
    return FlockTerms(features, degree, global_action, local_action, received)


def potential_sums(pairs: Pairs, within: Tensor) -> Tensor:
    """[sum d/s^2, sum d/s] over the pairs ``within``, ``[..., N, 4]``."""
    # One `where` per weight: multiplying a masked weight by its mask again is what a
    # vectorized torch.compile (inductor, CPU) once summed wrongly here.
    inv_sq = torch.where(within, pairs.sq_dist.reciprocal(), 0.0)
    w4 = inv_sq * inv_sq
    return pairs.row_sums([w4 * pairs.dx, w4 * pairs.dy, inv_sq * pairs.dx, inv_sq * pairs.dy])


def global_expert_action(
    pairs: Pairs, velocity: Tensor, rho: float, u_max: float, grad_sum: Tensor | None = None
) -> Tensor:
    """u*_i from pairs of true positions; ``grad_sum`` (sum_j grad U) when already known."""
    if grad_sum is None:
        g = potential_sums(pairs, pairs.sq_dist < rho * rho)
        grad_sum = 2.0 * g[..., 2:4] - 2.0 * g[..., 0:2]
    consensus = velocity.shape[-2] * (velocity - velocity.mean(-2, keepdim=True))  # sum_j (v_i - v_j)
    return (-consensus - grad_sum).clamp(-u_max, u_max)


def aggregate(received: Tensor, degree: Tensor, shift: str) -> Tensor:
    """Apply the shift operator S_n to what each agent received (``[..., N, F]``).

    ``"sum"`` is the binary adjacency; ``"mean"`` averages over the neighbours (0 when isolated).
    """
    if shift == "sum":
        return received
    return received / degree.clamp(min=1).unsqueeze(-1)


def velocity_variance(velocity: Tensor) -> Tensor:
    """c_n = (1/N) sum_i ||v_i - mean v||^2, ``[..., N, 2] -> [...]``."""
    return (velocity - velocity.mean(-2, keepdim=True)).square().sum(-1).mean(-1)


def point_mass_step(
    position: Tensor, velocity: Tensor, acceleration: Tensor, dt: Tensor | float
) -> tuple[Tensor, Tensor]:
    """r <- r + v dt + u dt^2 / 2, then v <- v + u dt. ``dt`` broadcasts against ``[..., 1, 1]``."""
    if isinstance(dt, Tensor):
        dt = dt.reshape(*dt.shape, 1, 1)
    return position + velocity * dt + acceleration * (0.5 * dt * dt), velocity + acceleration * dt


def _terms(position, velocity, radius, rho, u_max, backend) -> FlockTerms:
    rho = radius if rho is None else rho
    pairs = find_pairs(position, max(radius, rho), backend)
    return flock_terms(pairs, velocity, radius, rho, u_max)


def features(position: Tensor, velocity: Tensor, radius: float, backend: str = "auto") -> Tensor:
    """The six features x_i, ``[..., N, 6]``."""
    return _terms(position, velocity, radius, None, float("inf"), backend).features


def global_expert(
    position: Tensor,
    velocity: Tensor,
    radius: float,
    rho: float | None = None,
    u_max: float = 100.0,
    backend: str = "auto",
) -> Tensor:
    """The clairvoyant centralized controller u*_i, ``[..., N, 2]``. ``rho`` defaults to R."""
    return _terms(position, velocity, radius, rho, u_max, backend).global_action


def local_expert(
    position: Tensor,
    velocity: Tensor,
    radius: float,
    rho: float | None = None,
    u_max: float = 100.0,
    backend: str = "auto",
) -> Tensor:
    """The decentralized controller u+_i over the neighbours N_i, ``[..., N, 2]``."""
    return _terms(position, velocity, radius, rho, u_max, backend).local_action


def neighbour_count(position: Tensor, radius: float, backend: str = "auto") -> Tensor:
    """|N_i| for every agent, ``[..., N]``."""
    pairs = find_pairs(position, radius, backend)
    return pairs.row_sums([(pairs.sq_dist < radius * radius).to(position.dtype)])[..., 0]
