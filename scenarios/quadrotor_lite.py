"""The paper's AirSim stand-in: commands issued at a jittery ~8 Hz to quadrotors on a wide grid.

Two vehicles (``vehicle=``):
* ``point_mass``: the stochastic-dt point mass the paper trained on (dt ~ N(0.12 s, 0.018 s));
* ``quadrotor`` (default): a light quadrotor: the commanded acceleration becomes roll and pitch
  set-points (phi = u_y / g, theta = -u_x / g), reached through a first-order lag of time
  constant ``attitude_tau``; the achieved acceleration is (-g theta, g phi); observations arrive
  one step late.
Both: dt is drawn from the noise key each flock carries (so a step is a pure function of the
state); features and commands are scaled by l = 6 around the policy (u = l * pi(x / l)),
commands are clipped to [-3, 3] m/s^2, agents start on a grid 4.8 m apart with velocities
U(-3, 3) m/s, and R = 9 m.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from flockrl.errors import integer, number
from flockrl.sim.flocking import point_mass_step
from flockrl.sim.scenario import MAX_DT, MAX_LENGTH, MAX_SPEED, Scenario, ScenarioConfig
from flockrl_scenarios.grid_radial import grid_positions

GRAVITY = 9.81
VEHICLES = ("quadrotor", "point_mass")


@dataclass
class QuadrotorLiteConfig(ScenarioConfig):
    n_agents: int = 50
    radius: float = 9.0
    u_max: float = 3.0
    dt: float = 0.12  # mean command interval (s)
    dt_std: float = 0.018
    max_steps: int = 300
    vehicle: str = "quadrotor"
    attitude_tau: float = 0.2  # s, the roll/pitch response
    observation_delay: int = 1  # steps, quadrotor only
    scale: float = 6.0  # l
    spacing: float = 4.8
    v_init: float = 3.0

    def __post_init__(self):
        super().__post_init__()
        self.check(self.vehicle in VEHICLES, "vehicle", f"one of {VEHICLES}")
        self.check(number(self.dt_std, 0, self.dt), "dt_std", f"a spread in [0, dt={self.dt}] s")
        self.check(
            number(self.attitude_tau, 0, MAX_DT, above=True), "attitude_tau", f"a time constant in (0, {MAX_DT:g}] s"
        )
        self.check(
            integer(self.observation_delay, 0, self.max_steps - 1),
            "observation_delay",
            f"steps in [0, max_steps - 1 = {self.max_steps - 1}]",
        )
        self.check(number(self.scale, 0, MAX_LENGTH, above=True), "scale", f"a scale in (0, {MAX_LENGTH:g}]")
        self.check(number(self.spacing, 1e-3, MAX_LENGTH), "spacing", f"a spacing in [0.001, {MAX_LENGTH:g}] m")
        self.check(number(self.v_init, 0, MAX_SPEED), "v_init", f"a speed in [0, {MAX_SPEED:g}] m/s")


class QuadrotorLite(Scenario):
    Config = QuadrotorLiteConfig
    reset_only = ("spacing", "v_init")

    def __init__(self, config):
        super().__init__(config)
        self.command_scale = config.scale
        self.quadrotor = config.vehicle == "quadrotor"
        self.observation_delay = config.observation_delay if self.quadrotor else 0
        self.extra_state = {"attitude": ((2,), torch.float32)} if self.quadrotor else {}

    def initial_state(self, n_flocks, generator, device):
        c = self.config
        rows = math.ceil(math.sqrt(c.n_agents))
        position = grid_positions(c.n_agents, rows, c.spacing, device).expand(n_flocks, -1, -1).clone()
        velocity = (2 * torch.rand(n_flocks, c.n_agents, 2, generator=generator, device=device) - 1) * c.v_init
        state = {"position": position, "velocity": velocity}
        if self.quadrotor:
            state["attitude"] = torch.zeros(n_flocks, c.n_agents, 2, device=device)  # (roll, pitch), hovering
        return state

    random_steps = True

    def draw_dt(self, n_flocks, noise, device):
        dt = self.config.dt + self.config.dt_std * noise.normal()
        return dt.clamp(min=1e-3)

    def move(self, state, command, dt):
        if not self.quadrotor:
            return super().move(state, command, dt)
        setpoint = torch.stack([command[..., 1] / GRAVITY, -command[..., 0] / GRAVITY], -1)  # (phi, theta)
        blend = 1.0 - torch.exp(-dt / self.config.attitude_tau).reshape(-1, 1, 1)
        attitude = state["attitude"] + (setpoint - state["attitude"]) * blend
        acceleration = GRAVITY * torch.stack([-attitude[..., 1], attitude[..., 0]], -1)
        position, velocity = point_mass_step(state["position"], state["velocity"], acceleration, dt)
        return {"position": position, "velocity": velocity, "attitude": attitude}
