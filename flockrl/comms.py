"""Real radios: message loss, delay and agent failure between neighbours.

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

from dataclasses import dataclass

import torch
from torch import Tensor

from flockrl.errors import BadInput

FAILURES = ("silent", "crash")
_MASK32 = 0xFFFFFFFF


@dataclass
class CommsConfig:
    name: str = "ideal"
    loss: float = 0.0  # probability that a packet is lost
    burst_length: int = 1  # steps lost together (1: independent per link and step)
    delay: int = 0  # steps packets travel
    failed_agents: int = 0  # agents per flock that fail
    failure: str = "silent"  # "silent": stop transmitting; "crash": also stop obeying
    fail_step: int = 0  # the step they fail at

    def __post_init__(self):
        checks = [
            (0.0 <= self.loss <= 1.0, "loss", self.loss, "a probability in [0, 1]"),
            (self.burst_length >= 1, "burst_length", self.burst_length, "an integer >= 1 (steps)"),
            (self.delay >= 0, "delay", self.delay, "an integer >= 0 (steps)"),
            (self.failed_agents >= 0, "failed_agents", self.failed_agents, "an integer >= 0"),
            (self.failure in FAILURES, "failure", self.failure, f"one of {FAILURES}"),
            (self.fail_step >= 0, "fail_step", self.fail_step, "an integer >= 0"),
        ]
        for ok, name, value, allowed in checks:
            if not ok:
                raise BadInput(f"comms.{name}={value!r} is not allowed: expected {allowed}")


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


class Channel:
    """The radio between neighbours; see the module docstring."""

    def __init__(self, config: CommsConfig | None = None):
        self.config = config or CommsConfig()

    @property
    def delay(self) -> int:
        return self.config.delay

    def draw_faults(self, n_flocks: int, n_agents: int, generator: torch.Generator, device) -> dict[str, Tensor]:
        """Per flock at reset: the loss key ``[B]`` and which agents will fail ``[B, N]``."""
        c = self.config
        if c.failed_agents > n_agents:
            raise BadInput(f"comms.failed_agents={c.failed_agents} is more than the flock's n_agents={n_agents}")
        key = torch.randint(0, 2**32, (n_flocks,), generator=generator, device=device, dtype=torch.int64)
        rank = torch.rand(n_flocks, n_agents, generator=generator, device=device).argsort(-1).argsort(-1)
        return {"comms_key": key, "fails": rank < c.failed_agents}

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

    def obeys(self, failed: Tensor) -> Tensor | None:
        """``[B, N]`` bool of the agents that still obey commands (None: all)."""
        return ~failed if self.config.failure == "crash" and self.config.failed_agents else None


def bytes_per_packet(K: int, dtype: torch.dtype = torch.float32) -> int:
    """What one agent broadcasts per step: position, velocity and K - 1 slots of 6 features."""
    return (2 + 2 + 6 * (K - 1)) * torch.tensor([], dtype=dtype).element_size()
