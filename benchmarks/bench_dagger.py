"""Wall time per DAgger episode for the reference protocol (N = 100, 1000-step episodes, 200
updates per episode), with 1 and with 8 flocks per DAgger round, and of one full evaluation.

    python benchmarks/bench_dagger.py [--rounds 3] [--K 3]

Collection and updates are per episode (a round of B flocks is B episodes); the projected total
is 400 episodes of both plus one evaluation of the three controllers on 20 episodes of 1000 steps.
"""

from __future__ import annotations

import argparse
import time

import torch

from flockrl.dagger import BetaSchedule, DAggerCollector
from flockrl.env import FlockingEnv
from flockrl.evaluate import evaluate
from flockrl.experts import GlobalExpert, LocalExpert
from flockrl.imitation import ImitationLearner
from flockrl.keys import ACTION, EXPERT_ACTION, HISTORY, Aggregation
from flockrl.policy import AggregationGNN

STEPS, UPDATES, EPISODES = 1000, 200, 400


def bench(B: int, K: int, rounds: int) -> tuple[float, float]:
    policy = AggregationGNN(K=K)
    env = FlockingEnv(num_envs=B, n_agents=100, aggregation=Aggregation(K=K), max_steps=STEPS, seed=11, compile=True)
    collector = DAggerCollector(env, GlobalExpert(), policy, episode_length=STEPS, schedule=BetaSchedule(), seed=11)
    learner = ImitationLearner(policy, obs_key=HISTORY, label_key=EXPERT_ACTION, action_key=ACTION)
    collect = update = 0.0
    for r in range(rounds + 1):  # the first round compiles the env step: not counted
        t0 = time.perf_counter()
        learner.add(next(collector))
        t1 = time.perf_counter()
        learner.update(UPDATES * B)
        t2 = time.perf_counter()
        if r:
            collect, update = collect + t1 - t0, update + t2 - t1
    collector.shutdown()
    return collect / (rounds * B), update / (rounds * B)


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--K", type=int, default=3)
    a = p.parse_args()
    print(f"torch {torch.__version__}, threads={torch.get_num_threads()}; reference protocol, K={a.K}")

    policy = AggregationGNN(K=a.K)

    def make_env(aggregation):
        return FlockingEnv(num_envs=20, n_agents=100, aggregation=aggregation, max_steps=STEPS, seed=11, compile=True)

    controllers = {"gnn": policy, "local_expert": LocalExpert(), "global_expert": GlobalExpert()}
    evaluate(controllers, make_env, 100, 1)  # compile the test shapes
    start = time.perf_counter()
    evaluate(controllers, make_env, STEPS, 1234)
    evaluation = time.perf_counter() - start

    print(f"{'B':>3} {'collect s/ep':>13} {'update s/ep':>12} {'400 episodes + eval (min)':>27}")
    for B in (1, 8):
        rounds = a.rounds if B == 1 else max(1, a.rounds // 2)
        collect, update = bench(B, a.K, rounds)
        total = EPISODES * (collect + update) + evaluation
        print(f"{B:>3} {collect:13.3f} {update:12.3f} {total / 60:27.1f}", flush=True)
    print(f"evaluation of 3 controllers x 20 episodes x {STEPS} steps: {evaluation:.1f} s")


if __name__ == "__main__":
    main()
