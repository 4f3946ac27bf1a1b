"""A decentralized, agent-by-agent runtime of the paper's Algorithm 1.

Each :class:`Agent` holds only its own aggregation sequence z_i. At every step it

1. receives the sequences z_j(n-1) its current neighbours sent at the previous step,
2. shifts them one slot: y_k,i = S_n applied to the neighbours' slot k-1 (their mean or sum),
3. observes its local features x_i from what it senses of its neighbours,
4. sets z_i = [x_i; y_1; ...; y_K-1], acts u_i = pi(z_i), and transmits z_i.

Nothing here is batched or vectorized: it is the plain, slow statement of what one robot does,
kept as the reference the batched env's history is tested against (tests/test_decentralized.py).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from torch import Tensor


class Agent:
    """One robot: its aggregation sequence and the local computations of Algorithm 1."""

    def __init__(self, history_length: int, shift: str = "mean"):
        self.K = history_length
        self.shift = shift
        self.z: Tensor | None = None  # [K, 6], what this agent sent last

    @staticmethod
    def features(r_i: Tensor, v_i: Tensor, neighbours: Sequence[tuple[Tensor, Tensor]]) -> Tensor:
        """x_i from the sensed (r_j, v_j) of the neighbours: [sum(v_i - v_j), sum d/s^2, sum d/s]."""
        x = torch.zeros(6, dtype=r_i.dtype)
        for r_j, v_j in neighbours:
            d = r_i - r_j
            s = float(d @ d)
            x[0:2] += v_i - v_j
            x[2:4] += d / s**2
            x[4:6] += d / s
        return x

    def update(self, x_i: Tensor, inbox: Sequence[Tensor]) -> Tensor:
        """Build z_i from the own features and the neighbours' previous sequences."""
        z = torch.zeros(self.K, 6, dtype=x_i.dtype)
        z[0] = x_i
        for z_j in inbox:
            z[1:] += z_j[:-1]
        if self.shift == "mean" and inbox:
            z[1:] /= len(inbox)
        self.z = z
        return z


def run_decentralized(
    positions: Tensor,
    velocities: Tensor,
    radius: float,
    history_length: int,
    shift: str = "mean",
    policy: Callable[[Tensor], Tensor] | None = None,
) -> tuple[Tensor, Tensor | None]:
    """Replay one flock's trajectory ``[T, N, 2]`` through N independent agents.

    Returns every agent's sequence at every step, ``[T, N, K, 6]``, and, with a ``policy`` that
    maps one z_i ``[K, 6]`` to one u_i ``[2]``, the actions ``[T, N, 2]`` the agents would take.
    """
    T, N, _ = positions.shape
    agents = [Agent(history_length, shift) for _ in range(N)]
    sent: list[Tensor] = [torch.zeros(history_length, 6, dtype=positions.dtype) for _ in range(N)]
    history = torch.zeros(T, N, history_length, 6, dtype=positions.dtype)
    actions = torch.zeros(T, N, 2, dtype=positions.dtype) if policy is not None else None
    for n in range(T):
        r, v = positions[n], velocities[n]
        for i, agent in enumerate(agents):
            near = [j for j in range(N) if j != i and float((r[i] - r[j]) @ (r[i] - r[j])) < radius**2]
            x_i = agent.features(r[i], v[i], [(r[j], v[j]) for j in near])
            history[n, i] = agent.update(x_i, [sent[j] for j in near])
            if policy is not None:
                actions[n, i] = policy(agent.z)
        sent = [agent.z for agent in agents]  # transmitted after everyone has updated
    return history, actions
