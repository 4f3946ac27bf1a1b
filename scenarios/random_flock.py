"""The paper's random flock: agents uniform on a disc, random velocities with a shared bias."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from flockrl.errors import integer, number
from flockrl.options import INIT_METHODS
from flockrl.sim.sampling import sample_flock_positions
from flockrl.sim.scenario import MAX_LENGTH, MAX_SPEED, Scenario, ScenarioConfig


@dataclass
class RandomFlockConfig(ScenarioConfig):
    max_steps: int = 200  # the paper's text; the original code ran 1000 (experiment=reference)
    v_init: float = 3.0  # each velocity component ~ U(-v_init, v_init) ...
    v_bias: float | None = None  # ... plus one per-flock bias ~ U(-v_bias, v_bias); None = v_init
    disc_radius: float | None = None  # None: N^(1/4), the original code's density
    min_distance: float = 0.1  # no two agents closer than this at the start (m)
    init_method: str = "auto"  # "flock" (exact rejection), "agent" (redraw offenders), "auto"
    init_max_tries: int | None = None  # candidate flocks / redraw rounds before giving up

    def __post_init__(self):
        super().__post_init__()
        self.check(self.n_agents >= 3, "n_agents", "n_agents >= 3 for the random flock (2 neighbours each)")
        self.check(number(self.v_init, 0, MAX_SPEED), "v_init", f"a speed in [0, {MAX_SPEED:g}] m/s")
        self.check(
            self.v_bias is None or number(self.v_bias, 0, MAX_SPEED),
            "v_bias",
            f"a speed in [0, {MAX_SPEED:g}] m/s, or None for v_init",
        )
        self.check(
            self.disc_radius is None or number(self.disc_radius, 0, MAX_LENGTH, above=True),
            "disc_radius",
            f"a radius in (0, {MAX_LENGTH:g}] m, or None for N^(1/4)",
        )
        # Agents closer than this start nearly on top of each other: the collision features blow up.
        self.check(
            number(self.min_distance, 1e-3, self.radius),
            "min_distance",
            f"a distance in [0.001, radius={self.radius}] m",
        )
        self.check(self.init_method in INIT_METHODS, "init_method", f"one of {INIT_METHODS}")
        self.check(
            self.init_max_tries is None or integer(self.init_max_tries, 1),
            "init_max_tries",
            "an integer >= 1, or None for the default",
        )


def random_velocities(n_flocks, n_agents, v_init, v_bias, generator, device):
    """Each component U(-v_init, v_init) plus one bias per flock, each component U(-v_bias, v_bias)."""
    spread = (2 * torch.rand(n_flocks, n_agents, 2, generator=generator, device=device) - 1) * v_init
    bias = (2 * torch.rand(n_flocks, 1, 2, generator=generator, device=device) - 1) * v_bias
    return spread + bias


class RandomFlock(Scenario):
    Config = RandomFlockConfig
    reset_only = ("v_init", "v_bias", "disc_radius", "min_distance", "init_method", "init_max_tries")

    def initial_state(self, n_flocks, generator, device):
        c = self.config
        disc = c.n_agents**0.25 if c.disc_radius is None else c.disc_radius
        position = sample_flock_positions(
            n_flocks, c.n_agents, disc, c.radius, c.min_distance, c.init_method, generator, device, c.init_max_tries
        )
        v_bias = c.v_init if c.v_bias is None else c.v_bias
        return {
            "position": position,
            "velocity": random_velocities(n_flocks, c.n_agents, c.v_init, v_bias, generator, device),
        }
