"""Leader following: a few agents hold one shared constant velocity and ignore commands.

The paper's first transfer test: the flock, trained without leaders, must align with leaders
that may be several hops away. Leaders fly (v, v), v ~ U(-v_init, v_init) per flock.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from flockrl.errors import integer
from flockrl.sim.scenario import Scenario
from flockrl_scenarios.random_flock import RandomFlock, RandomFlockConfig


@dataclass
class LeadersConfig(RandomFlockConfig):
    max_steps: int = 200
    n_leaders: int = 2

    def __post_init__(self):
        super().__post_init__()
        self.check(
            integer(self.n_leaders, 0, self.n_agents - 1), "n_leaders", f"0 <= n_leaders < n_agents={self.n_agents}"
        )


class Leaders(Scenario):
    Config = LeadersConfig
    reset_only = RandomFlock.reset_only  # n_leaders is read at every step too
    extra_state = {"leader": ((), torch.bool)}

    def initial_state(self, n_flocks, generator, device):
        c = self.config
        state = RandomFlock(c).initial_state(n_flocks, generator, device)
        leader = torch.zeros(n_flocks, c.n_agents, dtype=torch.bool, device=device)
        leader[:, : c.n_leaders] = True  # positions are exchangeable: the first agents lead
        v = (2 * torch.rand(n_flocks, 1, 1, generator=generator, device=device) - 1) * c.v_init
        state["velocity"] = torch.where(leader.unsqueeze(-1), v.expand(-1, c.n_agents, 2), state["velocity"])
        state["leader"] = leader
        return state

    def obeys_commands(self, state):
        return ~state["leader"]
