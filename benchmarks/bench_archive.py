"""What recording costs: archiving's share of DAgger collection time, and the file's bytes per
agent-step against the raw float32 data, at N = 100 and N = 1000.

    python benchmarks/bench_archive.py [--rounds 4] [--K 3]

One DAgger collector per N (B = 1, the original protocol; the env step eager, the faster here,
which makes archiving's share the larger) collects rounds with no recording, the training topic only
(``record.topics=training``) and with every topic, alternated round by round so that a load
shared with other work hits all three alike. The first round of each mode (file set-up) is not
counted. Two figures per mode: the time spent inside the recorder as a share of that mode's
collection time (exact whatever the load), and the collection time added against no recording
(the end-to-end check, noisy on a shared machine). Raw float32 data per agent-step: position,
velocity, action, label (2 each), history (6 K) and reward (1).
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
from flockrl.experts import GlobalExpert
from flockrl.keys import ACTION, EXPERT_ACTION, Aggregation
from flockrl.policy import AggregationGNN

MODES = ("off", "training", "all")


def bench(n_agents: int, steps: int, K: int, rounds: int, folder: Path) -> dict[str, tuple[float, float, float]]:
    """Per mode: collection seconds per episode, seconds of it in the recorder, bytes per agent-step."""
    env = FlockingEnv(num_envs=1, n_agents=n_agents, aggregation=Aggregation(K=K), max_steps=steps, seed=3)
    writers = {m: ArchiveWriter(folder / f"{n_agents}_{m}.mcap", topics=m) for m in MODES[1:]}
    recorders = {
        m: w.recorder(
            env.scenario,
            source="bench",
            policy="mixture",
            label_key=EXPERT_ACTION,
            history_length=K,
            shift="mean",
            episode_steps=steps,
            beta=lambda: collector.mixture.beta,
        )
        for m, w in writers.items()
    }
    mode = "off"
    inside = 0.0

    def postproc(batch):
        nonlocal inside
        if mode == "off":
            return batch
        t0 = time.perf_counter()
        recorders[mode](batch)
        inside += time.perf_counter() - t0
        return batch

    collector = DAggerCollector(
        env, GlobalExpert(), AggregationGNN(K=K), episode_length=steps, action_key=ACTION, postproc=postproc
    )
    seconds = {m: 0.0 for m in MODES}
    recording = {m: 0.0 for m in MODES}
    for r in range(rounds + 1):
        for mode in MODES:  # postproc reads it
            inside = 0.0
            t0 = time.perf_counter()
            next(collector)
            if r:
                seconds[mode] += time.perf_counter() - t0
                recording[mode] += inside
    collector.shutdown()
    out = {}
    for m in MODES:
        size = float("nan")
        if m in writers:
            writers[m].close()
            size = writers[m].path.stat().st_size / ((rounds + 1) * steps * n_agents)
        out[m] = (seconds[m] / rounds, recording[m] / rounds, size)
    return out


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--rounds", type=int, default=4)
    p.add_argument("--K", type=int, default=3)
    a = p.parse_args()
    raw = 4 * (2 + 2 + 2 + 2 + 6 * a.K + 1)
    print(f"torch {torch.__version__}, threads={torch.get_num_threads()}; K={a.K}, B=1, {a.rounds} rounds per mode")
    print(f"raw float32 data: {raw} bytes per agent-step")
    header = f"{'N':>5} {'steps':>5} {'mode':>9} {'s/episode':>10} {'recorder share':>15} {'added vs off':>13}"
    print(f"{header} {'bytes/agent-step':>17} {'vs raw':>7}")
    with tempfile.TemporaryDirectory() as folder:
        for n_agents, steps in ((100, 200), (1000, 100)):
            result = bench(n_agents, steps, a.K, a.rounds, Path(folder))
            off = result["off"][0]
            for mode, (seconds, inside, size) in result.items():
                row = f"{n_agents:>5} {steps:>5} {mode:>9} {seconds:10.3f}"
                if mode != "off":
                    row += f" {100 * inside / seconds:14.1f}% {100 * (seconds / off - 1):12.1f}%"
                    row += f" {size:17.1f} {size / raw:7.2f}"
                print(row, flush=True)


if __name__ == "__main__":
    main()
