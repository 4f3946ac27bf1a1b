"""Real radios, carried: message loss, delay and agent failure between neighbours (the
settings are :class:`~flockrl.sim.comms.CommsConfig`).

At every step each agent broadcasts one packet to the agents within R: its position, its
velocity (what its neighbours' features and local controllers need) and its aggregation sequence
of the previous step, minus the last slot (what their histories need). A :class:`Channel`
decides which packets arrive and how old they are:

* ``loss``: each packet from j to i is lost with this probability, independently per link and
  step (``burst_length = 1``) or in bursts: with ``burst_length = L`` time is cut into blocks of
  L steps (with a random phase per link) and a link loses every packet of a block with
  probability ``loss`` (block fading: the loss rate is the same, losses come L at a time);
* ``delay``: packets arrive ``delay`` steps late; agents act on the newest packet they have from
  each neighbour currently in range (at the start of an episode, the packet of step 0);
* ``failed_agents``: that many agents per flock (drawn at reset) fail from step ``fail_step``:
  ``failure="silent"`` stops their transmissions but they keep flying on their own controller;
  ``failure="crash"`` also stops them obeying any command (they coast).

Everything a neighbour reports goes through the channel: the features x_i, the local expert and
the aggregation history all see the same packets. The global expert stays the clairvoyant bound.

Loss is a counter-based hash of (a per-flock key drawn at reset, the pair, the step): no state
per link, the same on every back-end and in the agent-by-agent reference, and no draw on the
env's random stream. With everything at zero the channel is exactly the ideal one.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

from flockrl.sim.comms import CommsConfig
from flockrl.sim.delay import DelayLine
from flockrl.sim.neighbours import Pairs

_MASK32 = 0xFFFFFFFF


def hash32(x: Tensor) -> Tensor:
    """A 32-bit integer mixer on int64 tensors holding values < 2^32.

    Every intermediate stays below 2^63, so no signed overflow: the same bits eagerly, compiled
    (C++ with undefined signed overflow) or on any device.
    """
    x = x ^ (x >> 16)
    x = (x * 0x7FEB352D) & _MASK32
    x = x ^ (x >> 15)
    x = (x * 0x2C1B3C6D) & _MASK32
    return x ^ (x >> 16)


def link_uniform(key: Tensor, receiver: Tensor, sender: Tensor, step: Tensor) -> Tensor:
    """A uniform in [0, 1) per (flock key, receiver, sender, step); broadcasts its arguments."""
    h = hash32(hash32(hash32(key ^ step) ^ receiver) ^ sender)
    return h.to(torch.float32) * (1.0 / 2**32)


class Reception(NamedTuple):
    """What the agents hear at one step: the links that carried a packet and what the packets say."""

    pairs: Pairs  # i's neighbours where i believes them to be (where their packets were sent from)
    delivered: Tensor  # per pair: whether j's packet reached i
    velocity: Tensor  # [B, N, 2] the velocity each agent's packet reports
    messages: Tensor | None  # [B, N, F] the aggregation sequence each agent's packet carries


class Channel:
    """The radio between neighbours; see the module docstring.

    It owns its state in the env's tensordicts: per agent ``"fails"`` (``[B, N]``, whether the
    agent is one that fails) and, with a delay, ``"in_flight"`` (the packets on the air, a
    :class:`~flockrl.sim.delay.DelayLine` queue); per flock ``"comms_key"`` (the loss hash's key).
    """

    def __init__(self, config: CommsConfig | None = None):
        self.config = config or CommsConfig()
        self.in_flight = DelayLine(self.config.delay) if self.config.delay else None

    @property
    def delay(self) -> int:
        return self.config.delay

    def state_spec(self, packet_size: int) -> tuple[dict, dict]:
        """The carried state: per agent and per flock entries, ``name -> (trailing shape, dtype)``."""
        agent = {"fails": ((), torch.bool)}
        if self.in_flight is not None:
            agent["in_flight"] = ((self.delay, packet_size), torch.float32)
        return agent, {"comms_key": ((1,), torch.int64)}

    def reset(self, packet: Tensor, generator: torch.Generator) -> tuple[dict, dict]:
        """The state at reset of flocks whose first packets are ``packet`` ``[B, N, P]``: faults are
        drawn, and the packets in flight before the start are the first ones."""
        n_flocks, n_agents = packet.shape[:2]
        c, device = self.config, packet.device
        key = torch.randint(0, 2**32, (n_flocks, 1), generator=generator, device=device, dtype=torch.int64)
        rank = torch.rand(n_flocks, n_agents, generator=generator, device=device).argsort(-1).argsort(-1)
        agent = {"fails": rank < c.failed_agents}
        if self.in_flight is not None:
            agent["in_flight"] = self.in_flight.start(packet)
        return agent, {"comms_key": key}

    def transmit(
        self, state: dict[str, Tensor], key: Tensor, step: Tensor, packet: Tensor, pairs: Pairs, pairs_to
    ) -> tuple[Reception, dict[str, Tensor]]:
        """Every agent sends ``packet`` ``[B, N, 4 + F]`` (position, velocity, aggregation sequence) at
        ``step`` (``[B]``); returns what arrives and the carried state that changed.

        ``pairs`` are the true pairs; ``pairs_to(senders)`` gives the pairs when i knows j at
        the position ``senders`` ``[B, N, 2]`` (with a delay, where j's arriving packet was sent).
        """
        updates = {}
        if self.in_flight is not None:  # the packets sent `delay` steps ago arrive
            packet, updates["in_flight"] = self.in_flight.push(state["in_flight"], packet)
            pairs = pairs_to(packet[..., 0:2])
        delivered = self.delivered(pairs, key, step, self.failed(state["fails"], step))
        messages = packet[..., 4:] if packet.shape[-1] > 4 else None
        return Reception(pairs, delivered, packet[..., 2:4], messages), updates

    def failed(self, fails: Tensor, step: Tensor) -> Tensor:
        """``[B, N]``: the agents failed at ``step`` (``[B]``)."""
        return fails & (step >= self.config.fail_step).unsqueeze(-1)

    def delivered(self, pairs, key: Tensor, step: Tensor, failed: Tensor) -> Tensor:
        """Per pair (in ``pairs``' layout): whether j's packet reaches i at ``step``."""
        n = pairs.n_agents
        agent = torch.arange(n, device=key.device).expand(key.shape[0], n)
        per_agent_key = key.unsqueeze(-1).expand(-1, n)
        per_agent_step = step.unsqueeze(-1).expand(-1, n)
        i, j = pairs.receiver(agent), pairs.sender(agent)
        arrived = ~pairs.sender(failed)
        c = self.config
        if c.loss > 0:
            k, t = pairs.receiver(per_agent_key), pairs.receiver(per_agent_step)
            if c.burst_length > 1:  # block fading: one draw per link and block of L steps
                phase = link_uniform(k, i, j, torch.zeros_like(t)) * c.burst_length
                t = ((t + phase.to(torch.int64)) // c.burst_length) + 2**31  # blocks apart from phases
            arrived = arrived & (link_uniform(k, i, j, t) >= c.loss)
        return arrived

    def obeys(self, fails: Tensor, step: Tensor) -> Tensor | None:
        """``[B, N]`` bool of the agents that still obey commands at ``step`` (None: all)."""
        if self.config.failure == "crash" and self.config.failed_agents:
            return ~self.failed(fails, step)
        return None
