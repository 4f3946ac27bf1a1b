"""Peak memory and time against the flock size, each case in a fresh process, beside
flockrl.app.machine.memory's estimate.

Cases (each run as its own child process; its peak RSS is the kernel's ru_maxrss of that child):

* ``step``: one flock stepped ``--steps`` times under the global expert, nothing stored;
* ``eval``: ``flockrl-eval`` of an (untrained) GNN, the local and the global expert, one test
  episode of ``--steps`` steps each, no archive, plots on;
* ``record``: the same with the archive recorded (``--record-steps`` steps: the archive holds
  ~100 bytes per agent and step per controller);
* ``train``: ``flockrl-train`` at N = 1,000 (``--train-agents``, one flock per round, the paper's
  density): seconds per DAgger episode of collection and of ``--updates`` updates of 20 steps
  (from its metrics.jsonl), the replay buffer's bytes (its buffer.pt) against
  capacity x N x (6K + 2) x 4, the peak RSS against the estimate.

Densities: ``constant`` keeps the N = 100 random flock's (disc radius sqrt(N / 100) x 100^(1/4) =
sqrt(N / 100) x 3.16 m, about 3.2 agents per m^2); ``paper`` is the paper's disc of radius
N^(1/4) (density sqrt(N) / pi per m^2), where its initial-state rule can be met (not at
100,000 agents: 0.1 m apart, that disc cannot hold them).

    python benchmarks/bench_memory.py                              # N = 100 .. 100,000, all cases
    python benchmarks/bench_memory.py --sizes 100,1000 --cases step,eval --steps 50
    python benchmarks/bench_memory.py --cases train --train-episodes 3
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

BIN = Path(sys.executable).parent
PAPER_MAX_AGENTS = 10_000  # the paper's disc cannot hold more agents 0.1 m apart


def constant_disc(n_agents: int) -> float:
    return (n_agents / 100) ** 0.5 * 100**0.25


def densities(n_agents: int, wanted: list[str]) -> list[tuple[str, float | None]]:
    out = []
    if "paper" in wanted and n_agents <= PAPER_MAX_AGENTS:
        out.append(("paper", None))
    if "constant" in wanted and (n_agents != 100 or "paper" not in wanted):  # the same flock at N = 100
        out.append(("constant", constant_disc(n_agents)))
    return out


def run_child(command: list[str], env: dict | None = None) -> tuple[float, float, float, str]:
    """Run ``command``; its wall seconds, CPU seconds, peak RSS in GB (ru_maxrss) and its output."""
    start = time.perf_counter()
    with tempfile.TemporaryFile("w+") as log:
        proc = subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT, env={**os.environ, **(env or {})})
        _, status, usage = os.wait4(proc.pid, 0)
        seconds = time.perf_counter() - start
        log.seek(0)
        output = log.read()
    if os.waitstatus_to_exitcode(status) != 0:
        raise SystemExit(f"{' '.join(command)} failed:\n{output[-3000:]}")
    return seconds, usage.ru_utime + usage.ru_stime, usage.ru_maxrss / 2**20, output


# ----------------------------------------------------------------------------- children
def child_step(n_agents: int, disc: float | None, steps: int, threads: int) -> None:
    """Step one flock ``steps`` times; prints the seconds of the steps (the reset apart)."""
    import torch
    from torchrl.envs.utils import step_mdp

    from flockrl.keys import Aggregation
    from flockrl.learn.experts import GlobalExpert
    from flockrl.sim.env import FlockingEnv

    torch.set_num_threads(threads)
    scenario = {} if disc is None else {"disc_radius": disc}
    env = FlockingEnv(num_envs=1, n_agents=n_agents, aggregation=Aggregation(K=3), max_steps=10**9, seed=0, **scenario)
    start = time.perf_counter()
    td = env.reset()
    reset = time.perf_counter() - start
    policy = GlobalExpert()
    start = time.perf_counter()
    for _ in range(steps):
        td = step_mdp(env.step(policy(td)))
    print(json.dumps({"reset_s": reset, "steps_s": time.perf_counter() - start}))


# ------------------------------------------------------------------------------ estimates
def app_estimate(overrides: list[str], app: str, K: int) -> float:
    """flockrl.app.machine.memory's estimate (GB) of the app under these overrides."""
    from hydra import initialize_config_module
    from omegaconf import OmegaConf

    from flockrl.app.config.command_line import compose_app
    from flockrl.app.config.config_store import register_configs
    from flockrl.app.factory import Run
    from flockrl.app.machine.memory import GB, run_estimate

    register_configs()
    with initialize_config_module("flockrl_conf", version_base="1.3"):
        cfg = compose_app("train" if app == "train" else "eval", overrides)
    return run_estimate(Run(OmegaConf.to_object(cfg), Path(tempfile.gettempdir())), app, K).total / GB


def step_estimate(n_agents: int, disc: float | None) -> float:
    from flockrl.app.machine.memory import CANDIDATE_BYTES, GB, env_bytes, pairs_per_agent
    from flockrl.sim.neighbours import DENSE_MAX_AGENTS
    from flockrl.sim.scenario import make_scenario

    scenario = make_scenario("random_flock", n_agents=n_agents, disc_radius=disc)
    dense = n_agents <= DENSE_MAX_AGENTS
    pairs = 0.0 if dense else pairs_per_agent(scenario)
    bare = 0.31 * GB  # python with torch and TorchRL, without Hydra and matplotlib
    return (bare + env_bytes(1, n_agents, 3, pairs, dense) + (0 if dense else CANDIDATE_BYTES)) / GB


def make_checkpoint(path: Path) -> None:
    """An untrained K = 3 GNN in the checkpoint format (the time and memory do not depend on its weights)."""
    from hydra import initialize_config_module
    from omegaconf import OmegaConf

    from flockrl.app.config.command_line import compose_app
    from flockrl.app.config.config_store import register_configs
    from flockrl.app.factory import Run
    from flockrl.app.rundir import checkpoint

    register_configs()
    with initialize_config_module("flockrl_conf", version_base="1.3"):
        cfg = compose_app("train")
    run = Run(OmegaConf.to_object(cfg), path.parent)
    checkpoint.save(path, run.gnn(), run.config_dict(), episode=0)


# ---------------------------------------------------------------------------------- main
def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--sizes", default="100,1000,10000,100000")
    p.add_argument("--cases", default="step,eval,record,train")
    p.add_argument("--density", default="paper,constant")
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--record-steps", type=int, default=20)
    p.add_argument("--train-agents", type=int, default=1000)
    p.add_argument("--train-episodes", type=int, default=3)
    p.add_argument("--updates", type=int, default=200)
    p.add_argument("--threads", type=int, default=None, help="torch threads in every child (default: torch's)")
    p.add_argument("--child", nargs="+", help=argparse.SUPPRESS)
    a = p.parse_args()
    if a.child:
        kind, *args = a.child
        return child_step(int(args[0]), None if args[1] == "paper" else float(args[1]), int(args[2]), int(args[3]))

    import torch

    from flockrl.app.machine.memory import GB, available_bytes, buffer_bytes

    threads = a.threads or torch.get_num_threads()
    cases, wanted = a.cases.split(","), a.density.split(",")
    print(
        f"torch {torch.__version__}, threads={threads}, {os.cpu_count()} cores, "
        f"{available_bytes() / GB:.1f} GB available; peak RSS = ru_maxrss of each case's own process"
    )
    print(
        f"{'case':<7} {'N':>7} {'density':>9} {'disc m':>7} {'steps':>5} {'wall s':>8} {'CPU s':>8} {'peak GB':>8} "
        f"{'estimate GB':>11} {'est/peak':>8}  notes"
    )
    work = Path(tempfile.mkdtemp(prefix="bench_memory_"))
    checkpoint = work / "checkpoint.pt"
    if {"eval", "record"} & set(cases):
        make_checkpoint(checkpoint)
    for n in map(int, a.sizes.split(",")):
        for density, disc in densities(n, wanted):
            shown = n**0.25 if disc is None else disc
            for case in [c for c in cases if c in ("step", "eval", "record")]:
                steps = a.record_steps if case == "record" else a.steps
                if case == "step":
                    command = [
                        sys.executable,
                        __file__,
                        "--child",
                        "step",
                        str(n),
                        density if disc is None else str(disc),
                        str(steps),
                        str(threads),
                    ]
                    estimate = step_estimate(n, disc)
                else:
                    overrides = [
                        f"scenario.n_agents={n}",
                        "eval.episodes=1",
                        f"eval.steps={steps}",
                        f"threads={threads}",
                    ]
                    overrides += [] if disc is None else [f"scenario.disc_radius={disc}"]
                    out = work / f"{case}_{n}_{density}"
                    overrides += (
                        ["record.enabled=true", f"record.path={out}.mcap"]
                        if case == "record"
                        else ["record.enabled=false"]
                    )
                    command = [
                        str(BIN / "flockrl-eval"),
                        f"checkpoint={checkpoint}",
                        *overrides,
                        f"hydra.run.dir={out}",
                    ]
                    estimate = app_estimate(overrides, "eval", 3)
                seconds, cpu, peak, output = run_child(command)
                notes = ""
                if case == "step":
                    r = json.loads(output.strip().splitlines()[-1])
                    notes = f"reset {r['reset_s']:.2f} s, {n * steps / r['steps_s']:,.0f} agent-steps/s"
                elif case == "record":
                    notes = f"archive {Path(f'{out}.mcap').stat().st_size / 2**20:,.0f} MB"
                    Path(f"{out}.mcap").unlink()
                print(
                    f"{case:<7} {n:>7} {density:>9} {shown:7.1f} {steps:>5} {seconds:8.1f} {cpu:8.1f} {peak:8.2f} "
                    f"{estimate:11.2f} {estimate / peak:8.2f}  {notes}",
                    flush=True,
                )
    if "train" in cases:
        n, episodes = a.train_agents, a.train_episodes
        out = work / "train"
        overrides = [
            f"scenario.n_agents={n}",
            "collector.num_envs=1",
            f"trainer.episodes={episodes}",
            f"trainer.updates_per_episode={a.updates}",
            f"trainer.eval_every={episodes}",
            "trainer.eval_episodes=1",
            "eval.episodes=1",
            "eval.steps=20",
            "record.enabled=false",
            f"threads={threads}",
        ]
        seconds, cpu, peak, _ = run_child([str(BIN / "flockrl-train"), *overrides, f"hydra.run.dir={out}"])
        rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
        collect, update = [r["collect_s"] for r in rows], [r["update_s"] for r in rows]
        print(
            f"train   N={n} (paper density, disc {n**0.25:.2f} m), {episodes} DAgger episodes of 200 steps, one flock "
            f"per round, {a.updates} updates of 20 steps each:\n"
            f"        collect s/episode {', '.join(f'{c:.2f}' for c in collect)}; update s/episode "
            f"{', '.join(f'{u:.2f}' for u in update)}\n"
            f"        replay buffer (buffer.pt) {(out / 'buffer.pt').stat().st_size / 2**20:,.0f} MB; capacity x N x "
            f"(6K + 2) x 4 = {buffer_bytes(10_000, n, 3) / 2**20:,.0f} MB (10,000 steps, K = 3)\n"
            f"        flockrl-train: {seconds:.0f} s wall, {cpu:.0f} s CPU, peak RSS {peak:.2f} GB, "
            f"estimate {app_estimate(overrides, 'train', 3):.2f} GB"
        )


if __name__ == "__main__":
    main()
