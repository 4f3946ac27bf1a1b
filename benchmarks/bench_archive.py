"""What recording costs: archiving's share of DAgger collection time, and the file's bytes per
agent-step against the raw float32 data, at N = 100 and N = 1000.

    python benchmarks/bench_archive.py [--rounds 4] [--K 3]

One DAgger collector per N (B = 1, the original protocol; the dense env step compiled at N = 100,
as flockrl-train does by default) collects rounds with no recording, with the training topic only
(``record.topics=training``) and with every topic, alternated round by round so that a load
shared with other work hits all three alike. The first round of each mode (compilation, file
set-up) is not counted. Raw float32 data per agent-step: position, velocity, action, label
(2 each), history (6 K) and reward (1).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import torch

from flockrl.archive import ArchiveWriter
from flockrl.dagger import DAggerCollector
from flockrl.env import FlockingEnv
from flockrl.experts import GLOBAL_EXPERT_KEY, GlobalExpert
from flockrl.policy import ACTION_KEY, AggregationGNN

MODES = ("off", "training", "all")


def bench(n_agents: int, steps: int, K: int, rounds: int, folder: Path) -> dict[str, tuple[float, float]]:
    """Per mode: mean collection seconds per episode and bytes per recorded agent-step."""
    env = FlockingEnv(num_envs=1, n_agents=n_agents, history_length=K, max_steps=steps, seed=3, compile_dense=True)
    writers = {m: ArchiveWriter(folder / f"{n_agents}_{m}.mcap", topics=m) for m in MODES[1:]}
    recorders = {
        m: w.recorder(
            env.scenario,
            source="bench",
            policy="mixture",
            label_key=GLOBAL_EXPERT_KEY,
            history_length=K,
            shift="mean",
            episode_steps=steps,
            beta=lambda: collector.mixture.beta,
        )
        for m, w in writers.items()
    }
    mode = "off"

    def postproc(batch):
        return batch if mode == "off" else recorders[mode](batch)

    collector = DAggerCollector(
        env, GlobalExpert(), AggregationGNN(K=K), episode_length=steps, action_key=ACTION_KEY, postproc=postproc
    )
    seconds = {m: [] for m in MODES}
    for r in range(rounds + 1):
        for mode in MODES:  # postproc reads it
            t0 = time.perf_counter()
            next(collector)
            if r:
                seconds[mode].append(time.perf_counter() - t0)
    collector.shutdown()
    out = {"off": (sum(seconds["off"]) / rounds, float("nan"))}
    for m, w in writers.items():
        w.close()
        out[m] = (sum(seconds[m]) / rounds, w.path.stat().st_size / ((rounds + 1) * steps * n_agents))
    return out


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--rounds", type=int, default=4)
    p.add_argument("--K", type=int, default=3)
    a = p.parse_args()
    raw = 4 * (2 + 2 + 2 + 2 + 6 * a.K + 1)
    print(f"torch {torch.__version__}, threads={torch.get_num_threads()}; K={a.K}, B=1, {a.rounds} rounds per mode")
    print(f"raw float32 data: {raw} bytes per agent-step")
    print(f"{'N':>5} {'steps':>5} {'mode':>9} {'s/episode':>10} {'added':>7} {'bytes/agent-step':>17} {'vs raw':>7}")
    with tempfile.TemporaryDirectory() as folder:
        for n_agents, steps in ((100, 200), (1000, 100)):
            result = bench(n_agents, steps, a.K, a.rounds, Path(folder))
            off = result["off"][0]
            for mode, (seconds, size) in result.items():
                added = "" if mode == "off" else f"{100 * (seconds / off - 1):6.1f}%"
                per_step = "" if mode == "off" else f"{size:17.1f}"
                ratio = "" if mode == "off" else f"{size / raw:7.2f}"
                print(
                    f"{n_agents:>5} {steps:>5} {mode:>9} {seconds:10.3f} {added:>7} {per_step:>17} {ratio:>7}",
                    flush=True,
                )


if __name__ == "__main__":
    main()
