"""S PPO learners updated together (PPOMemberUpdates: one vmap of every member's loss and
gradient per minibatch) against the same S learners updated one after another
(PPOLearner.update), at 1 and 2 torch threads, alternated in one process.

    python benchmarks/bench_ppo_members.py [--members 1 3 8] [--agents 100] [--steps 200] [--repeats 3] [--threads 1 2]

Each member learns from its own batch of ``--steps`` frames of one flock (IPPO's defaults: the
18-32-32-2 GNN actor, a 64-64 local critic, 4 epochs of 100-frame minibatches). Prints
milliseconds per member-update (one member's minibatch step) each way and their ratio (of the
medians and of the bests).
"""

from __future__ import annotations

import argparse
import logging

import torch
from alternation import alternated, members_header, members_row

from flockrl.learn.onpolicy import PolicyCollector
from flockrl.learn.policy import AggregationGNN
from flockrl.learn.ppo import LOC, PPOLearner, make_critic
from flockrl.learn.ppo_members import PPOMemberUpdates
from flockrl.sim.env import FlockingEnv


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--members", type=int, nargs="+", default=[1, 3, 8])
    p.add_argument("--agents", type=int, default=100)
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    a = p.parse_args()
    logging.getLogger("torchrl").setLevel(logging.WARNING)

    def learner(seed):
        torch.manual_seed(seed)
        critic = make_critic(3, a.agents, hidden=[64, 64])
        return PPOLearner(AggregationGNN(K=3, out_key=LOC), critic, epochs=4, minibatch_frames=100, seed=seed)

    def batch(member, seed):
        env = FlockingEnv(num_envs=1, n_agents=a.agents, max_steps=a.steps, compile=False, seed=seed, reward="agent")
        return next(iter(PolicyCollector(env, member.actor, steps=a.steps)))

    steps = 4 * -(-a.steps // 100)  # minibatch steps per update
    print(
        f"torch {torch.__version__}; {a.agents} agents, {a.steps} frames per batch, {steps} minibatch steps per update"
    )
    members_header()
    for S in a.members:
        together, alone = [learner(s) for s in range(S)], [learner(s) for s in range(S)]
        batches = [batch(m, s) for s, m in enumerate(together)]
        joint = PPOMemberUpdates(together)
        joint.update(batches)  # warm up both ways
        for m, b in zip(alone, batches):
            m.update(b)
        runs = {
            "together": lambda joint=joint, batches=batches: joint.update(batches),
            "alone": lambda alone=alone, batches=batches: [m.update(b) for m, b in zip(alone, batches)],
        }
        members_row(S, alternated(runs, a.repeats, S * steps, a.threads), a.threads, 2)


if __name__ == "__main__":
    main()
