"""What a checkpoint after every round costs, next to the round itself (the paper's protocol).

    python benchmarks/bench_checkpoint.py [--rounds 5] [--n-agents 100] [--steps 200] [--K 3]

A round: one DAgger episode of ``--steps`` steps of ``--n-agents`` agents, then 200 Adam updates.
Its checkpoint: the round's replay file (what it added to the buffer) and checkpoint.pt
(policy, Adam, random streams, the pending flock), each written, synced and renamed. Rounds and
checkpoints alternate; the figures are medians over ``--rounds``.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import torch

from flockrl.app.rundir import checkpoint
from flockrl.keys import ACTION, EXPERT_ACTION, HISTORY
from flockrl.learn.collector import DAggerCollector
from flockrl.learn.experts import GlobalExpert
from flockrl.learn.imitation import ImitationLearner
from flockrl.learn.policy import AggregationGNN
from flockrl.sim.env import FlockingEnv


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--n-agents", type=int, default=100)
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--K", type=int, default=3)
    a = parser.parse_args()
    print(f"torch {torch.__version__}, threads={torch.get_num_threads()}; N={a.n_agents}, T={a.steps}, K={a.K}")
    policy = AggregationGNN(K=a.K)
    learner = ImitationLearner(policy, obs_key=HISTORY, label_key=EXPERT_ACTION, action_key=ACTION)
    env = FlockingEnv(n_agents=a.n_agents, max_steps=a.steps, aggregation=policy.aggregation, seed=0)
    collector = DAggerCollector(env, GlobalExpert(), policy, episode_length=a.steps, action_key=ACTION)
    rounds, saves = [], []
    with tempfile.TemporaryDirectory() as tmp:
        replay = checkpoint.ReplayLog(Path(tmp), 10_000)
        for episode in range(1, a.rounds + 1):
            start = time.perf_counter()
            batch = next(collector)
            steps = batch.select(HISTORY, EXPERT_ACTION).reshape(-1)
            learner.add(steps)
            learner.update(200)
            middle = time.perf_counter()
            replay.append(episode, steps, "")
            state = {"learner": learner.state_dict(), "collector": collector.state_dict()}
            checkpoint.save(Path(tmp), policy, {}, episode, replay, "", torch_rng=torch.get_rng_state(), **state)
            saves.append(time.perf_counter() - middle)
            rounds.append(middle - start)
        size = sum(p.stat().st_size for p in Path(tmp).rglob("*.pt")) / a.rounds
    round_s, save_s = statistics.median(rounds), statistics.median(saves)
    print(f"round (collection, add, 200 updates): {round_s * 1e3:.0f} ms")
    print(f"checkpoint (replay file + checkpoint.pt, synced): {save_s * 1e3:.1f} ms, {size / 2**20:.2f} MiB written")
    print(f"checkpoint / round: {save_s / round_s:.1%}")
    collector.shutdown()


if __name__ == "__main__":
    main()
