"""The two experts' flocking cost (paper eq. flockcost) on the same initial flocks.

python benchmarks/expert_costs.py [--episodes 20] [--steps 1000] [--n-agents 100] ...
"""

from __future__ import annotations

import argparse
import time

import torch

from flockrl.keys import Aggregation
from flockrl.learn.experts import GlobalExpert, LocalExpert
from flockrl.sim.env import FlockingEnv


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--steps", type=int, default=1000)
    p.add_argument("--n-agents", type=int, default=100)
    p.add_argument("--radius", type=float, default=1.0)
    p.add_argument("--v-init", type=float, default=3.0)
    p.add_argument("--dt", type=float, default=0.01)
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args()
    env = FlockingEnv(
        num_envs=a.episodes,
        n_agents=a.n_agents,
        radius=a.radius,
        v_init=a.v_init,
        dt=a.dt,
        max_steps=a.steps,
        aggregation=Aggregation(K=1),
        seed=a.seed,
    )
    print(
        f"{a.episodes} episodes of {a.steps} steps, N={a.n_agents}, R={a.radius}, v_init={a.v_init}, dt={a.dt}, "
        f"threads={torch.get_num_threads()}"
    )
    for name, policy in [("global expert", GlobalExpert()), ("local expert", LocalExpert())]:
        env.set_seed(a.seed)  # the same initial flocks for both
        start = time.perf_counter()
        roll = env.rollout(a.steps, policy)
        cost = -roll["next", "agents", "reward"][..., 0, 0].sum(-1)
        print(f"{name:>14}: cost {cost.mean():10.2f} +- {cost.std():8.2f}   ({time.perf_counter() - start:.1f} s)")


if __name__ == "__main__":
    main()
