"""A ring of agents, each flying tangentially: the flock must stop rotating and agree.

An example of a third-party flockrl scenario: one file with its config, registered by the
entry point in this package's pyproject.toml. ``pip install plugins/flockrl-ring``, then
``flockrl-train scenario=ring scenario.speed=2``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from flockrl.errors import number
from flockrl.sim.scenario import MAX_LENGTH, MAX_SPEED, Scenario, ScenarioConfig


@dataclass
class RingConfig(ScenarioConfig):
    n_agents: int = 60
    max_steps: int = 200
    spacing: float = 0.8  # m between ring neighbours (< R: each agent hears its two neighbours)
    speed: float = 2.0  # m/s, tangential
    jitter: float = 0.2  # m/s, random per velocity component

    def __post_init__(self):
        super().__post_init__()
        self.check(number(self.spacing, 1e-3, MAX_LENGTH), "spacing", f"a spacing in [0.001, {MAX_LENGTH:g}] m")
        self.check(number(self.speed, 0, MAX_SPEED), "speed", f"a speed in [0, {MAX_SPEED:g}] m/s")
        self.check(number(self.jitter, 0, MAX_SPEED), "jitter", f"a speed in [0, {MAX_SPEED:g}] m/s")


class Ring(Scenario):
    Config = RingConfig

    def initial_state(self, n_flocks, generator, device):
        c = self.config
        radius = c.n_agents * c.spacing / (2 * math.pi)
        angle = torch.arange(c.n_agents, device=device) * (2 * math.pi / c.n_agents)
        rim = torch.stack([torch.cos(angle), torch.sin(angle)], -1)
        tangent = torch.stack([-torch.sin(angle), torch.cos(angle)], -1)
        position = (radius * rim).expand(n_flocks, -1, -1).clone()
        noise = c.jitter * torch.randn(n_flocks, c.n_agents, 2, generator=generator, device=device)
        return {"position": position, "velocity": c.speed * tangent + noise}
