"""A decentralized, agent-by-agent runtime of the paper's Algorithm 1.

Each :class:`Agent` holds only its own aggregation sequence z_i. At every step it

1. receives the sequences z_j(n-1) its current neighbours sent at the previous step (through a
   :class:`~flockrl.sim.channel.Channel`, when one is given: lost, late or never sent),
2. shifts them one slot: y_k,i = S_n applied to the neighbours' slot k-1 (their mean or sum),
3. observes its local features x_i from what it senses of its neighbours,
4. sets z_i = [x_i; y_1; ...; y_K-1], acts u_i = pi(z_i), and transmits z_i.

Nothing here is batched or vectorized: it is the plain, slow statement of what one robot does,
kept as the reference the batched env's history is tested against (tests/test_env.py and tests/test_comms.py).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from torch import Tensor

from flockrl.keys import N_FEATURES, Aggregation
from flockrl.sim.channel import Channel, link_uniform


class Agent:
    """One robot: its aggregation sequence and the local computations of Algorithm 1."""

    def __init__(self, aggregation: Aggregation):
        self.K, self.shift = aggregation.K, aggregation.shift
        self.z: Tensor | None = None  # [K, 6], what this agent sent last

    @staticmethod
    def features(r_i: Tensor, v_i: Tensor, neighbours: Sequence[tuple[Tensor, Tensor]]) -> Tensor:
        """x_i from the sensed (r_j, v_j) of the neighbours: [sum(v_i - v_j), sum d/s^2, sum d/s]."""
        x = torch.zeros(N_FEATURES, dtype=r_i.dtype)
        for r_j, v_j in neighbours:
            d = r_i - r_j
            s = float(d @ d)
            x[0:2] += v_i - v_j
            x[2:4] += d / s**2
            x[4:6] += d / s
        return x

    def update(self, x_i: Tensor, inbox: Sequence[Tensor]) -> Tensor:
        """Build z_i from the own features and the neighbours' previous sequences."""
        z = torch.zeros(self.K, N_FEATURES, dtype=x_i.dtype)
        z[0] = x_i
        for z_j in inbox:
            z[1:] += z_j[:-1]
        if self.shift == "mean" and inbox:
            z[1:] /= len(inbox)
        self.z = z
        return z


def packet_arrives(channel: Channel | None, key: int, i: int, j: int, step: int, sender_failed: bool) -> bool:
    """Whether j's packet of ``step`` reaches i: the channel's rule for one link, one step."""
    if channel is None:
        return True
    if sender_failed:
        return False
    c = channel.config
    if c.loss == 0:
        return True
    k, ii, jj = (torch.tensor(v, dtype=torch.int64) for v in (key, i, j))
    t = torch.tensor(step, dtype=torch.int64)
    if c.burst_length > 1:
        phase = int(link_uniform(k, ii, jj, torch.tensor(0)) * c.burst_length)
        t = torch.tensor((step + phase) // c.burst_length + 2**31)
    return float(link_uniform(k, ii, jj, t)) >= c.loss


def run_decentralized(
    positions: Tensor,
    velocities: Tensor,
    radius: float,
    aggregation: Aggregation,
    policy: Callable[[Tensor], Tensor] | None = None,
    channel: Channel | None = None,
    comms_key: int = 0,
    fails: Sequence[bool] | None = None,
) -> tuple[Tensor, Tensor | None]:
    """Replay one flock's trajectory ``[T, N, 2]`` through N independent agents.

    Returns every agent's sequence at every step, ``[T, N, K, 6]``, and, with a ``policy`` that
    maps one z_i ``[K, 6]`` to one u_i ``[2]``, the actions ``[T, N, 2]`` the agents would take.
    With a ``channel`` (and the flock's ``comms_key`` and planned failures ``fails``), each agent
    hears, from each neighbour, the newest packet that reached it: (position, velocity, previous
    sequence) sent ``channel.delay`` steps ago, unless lost or its sender has failed; it counts j
    as a neighbour when the position j reported is within R of its own.
    """
    T, N, _ = positions.shape
    K = aggregation.K
    delay = channel.delay if channel is not None else 0
    fail_step = channel.config.fail_step if channel is not None else 0
    fails = [False] * N if fails is None else [bool(f) for f in fails]
    agents = [Agent(aggregation) for _ in range(N)]
    previous = [torch.zeros(K, N_FEATURES, dtype=positions.dtype) for _ in range(N)]  # what each sent last step
    sent: list[list[tuple[Tensor, Tensor, Tensor]]] = [[] for _ in range(N)]  # every packet, in order
    history = torch.zeros(T, N, K, N_FEATURES, dtype=positions.dtype)
    actions = torch.zeros(T, N, 2, dtype=positions.dtype) if policy is not None else None
    for n in range(T):
        r, v = positions[n], velocities[n]
        for j in range(N):
            sent[j].append((r[j], v[j], previous[j]))
        for i, agent in enumerate(agents):
            neighbours, inbox = [], []
            for j in range(N):
                r_j, v_j, z_j = sent[j][max(0, n - delay)]
                d = r[i] - r_j
                failed = fails[j] and n >= fail_step
                if j != i and float(d @ d) < radius**2 and packet_arrives(channel, comms_key, i, j, n, failed):
                    neighbours.append((r_j, v_j))
                    inbox.append(z_j)
            history[n, i] = agent.update(agent.features(r[i], v[i], neighbours), inbox)
            if policy is not None:
                actions[n, i] = policy(agent.z)
        previous = [agent.z for agent in agents]  # transmitted after everyone has updated
    return history, actions
