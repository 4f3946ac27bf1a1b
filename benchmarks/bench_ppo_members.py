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
import statistics
import time

import torch

from flockrl.app.machine import threads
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
    columns = ("S", "threads", "together", "alone", "ratio", "best together", "best alone", "ratio")
    print(" ".join(f"{name:>{width}}" for name, width in zip(columns, (3, 7, 9, 9, 6, 14, 11, 6))))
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
        times = {(name, n): [] for name in runs for n in a.threads}
        for r in range(a.repeats):
            for name, n in times if r % 2 == 0 else reversed(list(times)):
                threads.configure(n)
                start = time.perf_counter()
                runs[name]()
                times[name, n].append((time.perf_counter() - start) / (S * steps) * 1e3)
        threads.configure(None)
        for n in a.threads:
            (joint, lone), (best_joint, best_lone) = (
                [pick(times[name, n]) for name in ("together", "alone")] for pick in (statistics.median, min)
            )
            print(
                f"{S:>3} {n:>7} {joint:9.2f} {lone:9.2f} {lone / joint:6.2f} {best_joint:14.2f} "
                f"{best_lone:11.2f} {best_lone / best_joint:6.2f}"
            )


if __name__ == "__main__":
    main()
