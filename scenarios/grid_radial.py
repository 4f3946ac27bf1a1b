"""A grid of agents with velocities toward the centroid, proportional to the distance from it.

The paper's second transfer test: spacing 0.8 m, 10 rows, plus one shared random bias per flock.
Larger flocks start faster (the edge is farther from the centroid), and near-collisions abound.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from flockrl.errors import integer, number
from flockrl.sim.scenario import MAX_LENGTH, MAX_SPEED, Scenario, ScenarioConfig

MAX_GAIN = 1e3  # 1/s


@dataclass
class GridRadialConfig(ScenarioConfig):
    max_steps: int = 500
    spacing: float = 0.8  # m between grid neighbours
    rows: int = 10  # the grid has ceil(N / rows) columns
    radial_gain: float = 0.5  # v_i = radial_gain * (centroid - r_i) + bias  (1/s)
    v_bias: float = 1.0  # the shared bias, each component ~ U(-v_bias, v_bias)

    def __post_init__(self):
        super().__post_init__()
        self.check(number(self.spacing, 1e-3, MAX_LENGTH), "spacing", f"a spacing in [0.001, {MAX_LENGTH:g}] m")
        self.check(integer(self.rows, 1), "rows", "an integer >= 1 (more rows than agents: one column)")
        self.check(
            number(self.radial_gain, -MAX_GAIN, MAX_GAIN), "radial_gain", f"a gain in [-{MAX_GAIN:g}, {MAX_GAIN:g}] 1/s"
        )
        self.check(number(self.v_bias, 0, MAX_SPEED), "v_bias", f"a speed in [0, {MAX_SPEED:g}] m/s")


def grid_positions(n_agents: int, rows: int, spacing: float, device) -> torch.Tensor:
    """``[N, 2]``: row-major slots of a grid with ``rows`` rows, filled in order."""
    cols = math.ceil(n_agents / rows)
    k = torch.arange(n_agents, device=device)
    return torch.stack([(k % cols).float(), (k // cols).float()], -1) * spacing


class GridRadial(Scenario):
    Config = GridRadialConfig
    reset_only = ("spacing", "rows", "radial_gain", "v_bias")

    def initial_state(self, n_flocks, generator, device):
        c = self.config
        position = grid_positions(c.n_agents, c.rows, c.spacing, device).expand(n_flocks, -1, -1).clone()
        centroid = position.mean(-2, keepdim=True)
        bias = (2 * torch.rand(n_flocks, 1, 2, generator=generator, device=device) - 1) * c.v_bias
        return {"position": position, "velocity": c.radial_gain * (centroid - position) + bias}
