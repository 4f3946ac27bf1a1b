"""What recording costs: archiving's share of DAgger collection time and the file's bytes per
agent-step at N = 100 and N = 1000; the recorder alone at N = 10,000 (seconds, bytes per
agent-step, peak memory); and, with ``--render``, rendering that 10,000-agent episode.

    python benchmarks/bench_archive.py [--rounds 4] [--K 3] [--threads T] [--large-steps 200] [--render]

DAgger rows: one DAgger collector per N (B = 1, the original protocol; the env step eager, the
faster here, which makes archiving's share the larger) collects rounds with no recording, the
training topic only (``record.topics=training``) and with every topic, alternated round by round
so that a load shared with other work hits all three alike. The first round of each mode (file
set-up) is not counted. Two figures per mode: the time spent inside the recorder as a share of
that mode's collection time (exact whatever the load), and the collection time added against no
recording (the end-to-end check, noisy on a shared machine). Raw float32 data per agent-step:
position, velocity, action, label (2 each), history (6 K) and reward (1).

N = 10,000 rows: one episode of ``FlockingEnv(n_agents=10000, disc_radius=31.6)`` under the global
expert (cell list), collected once and saved, then recorded by each mode into its own file, each
in a fresh process that loads the episode first: its peak RSS (VmHWM, Linux) and what recording
added above the loaded episode.

``--render``: ``flockrl-archive render FILE --episode 0`` on the training-topic file, in a fresh
process: its wall time (imports excluded) and its peak RSS (it reads only that episode).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

from flockrl.archive import ArchiveWriter, Recorder
from flockrl.keys import ACTION, EXPERT_ACTION, Aggregation
from flockrl.learn.collector import DAggerCollector
from flockrl.learn.experts import GlobalExpert
from flockrl.learn.policy import AggregationGNN
from flockrl.sim.env import FlockingEnv

MODES = ("off", "training", "all")
LARGE_N, LARGE_DISC = 10_000, 31.6


def recorder_for(writer: ArchiveWriter, env: FlockingEnv, K: int, steps: int, **kwargs):
    return Recorder(
        writer,
        env.scenario,
        source="bench",
        policy="mixture",
        label_key=EXPERT_ACTION,
        aggregation=Aggregation(K, "mean"),
        episode_steps=steps,
        **kwargs,
    )


def bench(n_agents: int, steps: int, K: int, rounds: int, folder: Path) -> dict[str, tuple[float, float, float]]:
    """Per mode: collection seconds per episode, seconds of it in the recorder, bytes per agent-step."""
    env = FlockingEnv(num_envs=1, n_agents=n_agents, aggregation=Aggregation(K=K), max_steps=steps, seed=3)
    writers = {m: ArchiveWriter(folder / f"{n_agents}_{m}.mcap", topics=m) for m in MODES[1:]}
    recorders = {m: recorder_for(w, env, K, steps) for m, w in writers.items()}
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


def _status_kb(field: str) -> int:
    """A field of /proc/self/status in kB: VmRSS (now) or VmHWM (this process's peak; unlike
    ru_maxrss, not inherited from the parent across fork and exec)."""
    with open("/proc/self/status") as status:
        return next(int(line.split()[1]) for line in status if line.startswith(field + ":"))


def _large_env(steps: int, K: int) -> FlockingEnv:
    return FlockingEnv(n_agents=LARGE_N, disc_radius=LARGE_DISC, aggregation=Aggregation(K=K), max_steps=steps, seed=0)


def record_child(mode: str, batch_path: str, out: str, K: int) -> None:
    """In a fresh process: load the collected episode, record it; print seconds and memory as JSON."""
    batch = torch.load(batch_path, weights_only=False)
    env = _large_env(batch.batch_size[-1], K)
    before = _status_kb("VmRSS")
    t0 = time.perf_counter()
    with ArchiveWriter(out, topics=mode) as writer:
        recorder_for(writer, env, K, batch.batch_size[-1], expert_acts=True)(batch)
    seconds = time.perf_counter() - t0
    print(json.dumps({"seconds": seconds, "before_kb": before, "peak_kb": _status_kb("VmHWM")}))


RECORDED_KEYS = [
    *[("privileged", k) for k in ("position", "velocity", "expert_action")],
    ("agents", "action"),
    ("agents", "history"),
    "step_count",
    *[("next", k) for k in ("done", "terminated", "truncated", "dt")],
    ("next", "agents", "reward"),
]


def bench_large(steps: int, K: int, threads: int, folder: Path) -> None:
    """The recorder alone at N = 10,000: one collected episode, recorded by each mode in a fresh process."""
    env = _large_env(steps, K)
    t0 = time.perf_counter()
    batch = env.rollout(steps, GlobalExpert())
    collect = time.perf_counter() - t0
    batch_path = folder / "episode.pt"
    torch.save(batch.select(*RECORDED_KEYS), batch_path)
    del batch
    agent_steps = steps * LARGE_N
    print(f"N={LARGE_N}, disc radius {LARGE_DISC} m, {steps} steps, global expert: collection {collect:.1f} s")
    header = f"{'mode':>9} {'recorder s':>11} {'us/agent-step':>14} {'vs collection':>14}"
    print(f"{header} {'bytes/agent-step':>17} {'peak RSS':>9} {'above the episode':>18}")
    for mode in MODES[1:]:
        path = folder / f"{LARGE_N}_{mode}.mcap"
        command = [sys.executable, __file__, "--threads", str(threads), "--K", str(K), "--record-child", mode]
        proc = subprocess.run([*command, str(batch_path), str(path)], capture_output=True, text=True, check=True)
        r = json.loads(proc.stdout.strip().splitlines()[-1])
        print(
            f"{mode:>9} {r['seconds']:11.2f} {1e6 * r['seconds'] / agent_steps:14.2f} "
            f"{100 * r['seconds'] / collect:13.1f}% {path.stat().st_size / agent_steps:17.1f} "
            f"{r['peak_kb'] / 1024:6.0f} MB {(r['peak_kb'] - r['before_kb']) / 1024:15.0f} MB",
            flush=True,
        )
    print(f"  (each process first loads the collected episode: {r['before_kb'] / 1024:.0f} MB with the imports)")


RENDER_CHILD = """
import json, sys, time
import torch
torch.set_num_threads(int(sys.argv[3]))
from flockrl.archive import cli
t0 = time.perf_counter()
try:
    cli.main(["render", sys.argv[1], "--episode", "0", "--out", sys.argv[2]])
except SystemExit as exit:
    code = exit.code
status = dict(line.split(":", 1) for line in open("/proc/self/status"))
print(json.dumps({"code": code, "seconds": time.perf_counter() - t0, "peak_kb": int(status["VmHWM"].split()[0])}))
"""


def bench_render(folder: Path, threads: int) -> None:
    path, out = folder / f"{LARGE_N}_training.mcap", folder / "flock.gif"
    proc = subprocess.run(
        [sys.executable, "-c", RENDER_CHILD, str(path), str(out), str(threads)],
        capture_output=True,
        text=True,
        check=True,
    )
    lines = proc.stdout.strip().splitlines()
    result = json.loads(lines[-1])
    print(f"render: {lines[0]}")
    print(
        f"render of episode 0 ({LARGE_N} agents): {result['seconds']:.1f} s (read and draw, imports excluded), "
        f"peak RSS of the render process {result['peak_kb'] / 1024:.0f} MB, GIF {out.stat().st_size / 1e6:.1f} MB"
    )


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--rounds", type=int, default=4)
    p.add_argument("--K", type=int, default=3)
    p.add_argument("--threads", type=int, default=torch.get_num_threads())
    p.add_argument("--large-steps", type=int, default=200, help="episode length of the N = 10,000 rows (0: skip)")
    p.add_argument("--no-dagger", action="store_true", help="skip the N = 100, 1000 DAgger rows")
    p.add_argument("--render", action="store_true", help="also render the N = 10,000 episode")
    p.add_argument("--record-child", nargs=3, metavar=("MODE", "BATCH", "OUT"), help=argparse.SUPPRESS)
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    if a.record_child:
        record_child(*a.record_child, a.K)
        return
    raw = 4 * (2 + 2 + 2 + 2 + 6 * a.K + 1)
    print(f"torch {torch.__version__}, threads={torch.get_num_threads()}; K={a.K}")
    print(f"raw float32 data: {raw} bytes per agent-step")
    with tempfile.TemporaryDirectory() as folder:
        if not a.no_dagger:
            print(f"DAgger collection, B=1, {a.rounds} rounds per mode")
            header = f"{'N':>5} {'steps':>5} {'mode':>9} {'s/episode':>10} {'recorder share':>15} {'added vs off':>13}"
            print(f"{header} {'bytes/agent-step':>17} {'vs raw':>7}")
            for n_agents, steps in ((100, 200), (1000, 100)):
                result = bench(n_agents, steps, a.K, a.rounds, Path(folder))
                off = result["off"][0]
                for mode, (seconds, inside, size) in result.items():
                    row = f"{n_agents:>5} {steps:>5} {mode:>9} {seconds:10.3f}"
                    if mode != "off":
                        row += f" {100 * inside / seconds:14.1f}% {100 * (seconds / off - 1):12.1f}%"
                        row += f" {size:17.1f} {size / raw:7.2f}"
                    print(row, flush=True)
        if a.large_steps:
            bench_large(a.large_steps, a.K, a.threads, Path(folder))
            if a.render:
                bench_render(Path(folder), a.threads)


if __name__ == "__main__":
    main()
