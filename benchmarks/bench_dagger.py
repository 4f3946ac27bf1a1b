"""Wall time per DAgger episode for the original code's protocol (N = 100, K = 3, 1000-step
episodes, 200 Adam updates of 20 steps x all agents per episode), quiet and under load, with
today's thread settings beside the default thread policy (flockrl.app.machine.threads).

    python benchmarks/bench_dagger.py [--repeats 2] [--rounds 2] [--quick]

For each load (quiet; then loaded: one busy process, ``python -c "while True: pass"``, that the
benchmark starts and stops itself), each batch (B = 1 and B = 8 flocks per DAgger round) and each
thread setting (``threads=2`` with torch's defaults, ``threads=1``, and the default policy), one
process collects ``--rounds`` rounds and does their updates; the settings alternate, in turn
reversed, ``--repeats`` times, and the median is printed. Each setting gets its own process
because OpenMP reads its settings once, when torch loads, and compiled kernels keep the thread
count they were compiled with. The first round compiles the env step: it is not counted. Every
B = 8 process also times one evaluation of the three controllers on 20 test flocks of 1000 steps.

The projected full protocol is 400 episodes of collection and updates plus that evaluation.
"others" is the CPU, in cores, that every other process on the machine used meanwhile (not
counting the benchmark's own busy process): on a shared machine it says how quiet "quiet" was.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time

from machine_load import busy_process, others_cores, run_counting_others

from flockrl.app.machine import threads

STEPS, UPDATES, EPISODES, EVAL_EPISODES = 1000, 200, 400, 20
SETTINGS = {"threads=2": "2", "threads=1": "1", "policy": "policy"}  # name -> the worker's --threads


def worker(setting: str, B: int, n_agents: int, K: int, rounds: int, with_eval: bool) -> dict:
    """One process's measurement (prints it as JSON): seconds per episode of each round."""
    import logging

    import torch

    from flockrl.app.machine.compile_plan import CompilePlan
    from flockrl.keys import ACTION, EXPERT_ACTION, Aggregation
    from flockrl.learn.collector import DAggerCollector
    from flockrl.learn.evaluate import evaluate
    from flockrl.learn.experts import GlobalExpert, LocalExpert
    from flockrl.learn.imitation import ImitationLearner
    from flockrl.learn.mixture import BetaSchedule
    from flockrl.learn.policy import AggregationGNN
    from flockrl.sim.env import FlockingEnv

    logging.getLogger("torchrl").setLevel(logging.WARNING)
    threads.configure(None if setting == "policy" else int(setting))
    torch.manual_seed(0)
    policy = AggregationGNN(K=K)
    env = FlockingEnv(num_envs=B, n_agents=n_agents, aggregation=policy.aggregation, max_steps=STEPS, seed=11)
    env.compile()
    collector = DAggerCollector(
        env, GlobalExpert(), policy, episode_length=STEPS, schedule=BetaSchedule(), action_key=ACTION, seed=11
    )
    learner = ImitationLearner(policy, label_key=EXPERT_ACTION, action_key=ACTION)
    out = {"collect": [], "update": [], "fused": None, "threads": []}
    for r in range(rounds + 1):  # the first round compiles the env step: not counted
        if r:
            out["threads"].append(torch.get_num_threads())  # this round's collection
        t0 = time.perf_counter()
        learner.add(next(collector))
        t1 = time.perf_counter()
        learner.update(UPDATES * B)
        t2 = time.perf_counter()
        if r:
            out["collect"].append((t1 - t0) / B)
            out["update"].append((t2 - t1) / B)
    collector.shutdown()
    out["fused"] = learner.fused
    if with_eval:
        plan = CompilePlan(True)  # decides as flockrl-train's final test does

        def make_env(aggregation: Aggregation):
            env = FlockingEnv(
                num_envs=EVAL_EPISODES, n_agents=n_agents, aggregation=aggregation, max_steps=STEPS, seed=11
            )
            return plan.apply(env, f"final test K={aggregation.K}", flock_steps=EVAL_EPISODES * STEPS * 3)

        controllers = {"gnn": policy, "local_expert": LocalExpert(), "global_expert": GlobalExpert()}
        evaluate(controllers, make_env, 100, 1)  # compiles the test shapes
        out["eval_threads"] = threads.apply()
        start = time.perf_counter()
        evaluate(controllers, make_env, STEPS, 1234)
        out["eval"] = time.perf_counter() - start
    return out


def run_worker(setting: str, B: int, a, with_eval: bool, busy_pid: int | None) -> dict:
    """The measurement in a fresh process, with the CPU every other process used meanwhile."""
    command = [sys.executable, __file__, "--worker", SETTINGS[setting], "--B", str(B), "--agents", str(a.agents)]
    command += ["--K", str(a.K), "--rounds", str(a.rounds)] + (["--eval"] if with_eval else [])
    env = dict(os.environ)
    if setting != "policy":  # today's settings: compiled kernels keep their thread count
        env.pop(threads.DYNAMIC_THREADS, None)
    done, _, others = run_counting_others(command, env, busy_pid)
    if done.returncode:
        raise SystemExit(f"worker {setting} B={B} failed:\n{done.stderr[-3000:]}")
    result = json.loads(done.stdout.strip().splitlines()[-1])
    result["others"] = others
    return result


def measure(setting: str, B: int, a, with_eval: bool, busy_pid: int | None) -> dict:
    """``run_worker`` when the rest of the machine is idle (below ``--quiet-below`` cores): it
    waits for that, and runs again (``--tries`` in all) when others got busy meanwhile; then it
    keeps the quietest run."""
    runs = []
    for _ in range(a.tries):
        deadline = time.monotonic() + a.max_wait
        while others_cores(busy_pid) > a.quiet_below and time.monotonic() < deadline:
            pass
        runs.append(run_worker(setting, B, a, with_eval, busy_pid))
        if runs[-1]["others"] <= a.quiet_below:
            break
    return min(runs, key=lambda run: run["others"])


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--rounds", type=int, default=2, help="timed DAgger rounds per process")
    p.add_argument("--K", type=int, default=3)
    p.add_argument("--agents", type=int, default=100)
    p.add_argument("--quick", action="store_true", help="one repeat, one round, no loaded runs")
    p.add_argument("--quiet-below", type=float, default=0.2, help="cores others may use during a run")
    p.add_argument("--tries", type=int, default=3, help="runs of a measurement while others are busy")
    p.add_argument("--max-wait", type=float, default=300.0, help="seconds to wait for others to go idle")
    p.add_argument("--worker", help=argparse.SUPPRESS)
    p.add_argument("--B", type=int, help=argparse.SUPPRESS)
    p.add_argument("--eval", action="store_true", help=argparse.SUPPRESS)
    a = p.parse_args()
    if a.worker:
        print(json.dumps(worker(a.worker, a.B, a.agents, a.K, a.rounds, a.eval)))
        return
    if a.quick:
        a.repeats, a.rounds = 1, 1
    loads = ["quiet"] if a.quick else ["quiet", "loaded"]
    print(
        f"{os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f} at start; N={a.agents}, K={a.K}, "
        f"{STEPS}-step episodes, {UPDATES} updates per episode; {a.repeats} repeats x {a.rounds} rounds, medians"
    )
    print(f"policy: {threads.ThreadPolicy(None).describe()}")
    results = {}
    for load in loads:
        with busy_process(load == "loaded") as busy_pid:
            for B in (1, 8):
                for r in range(a.repeats):
                    order = list(SETTINGS) if r % 2 == 0 else list(reversed(SETTINGS))
                    for setting in order:
                        run = measure(setting, B, a, B == 8, busy_pid)
                        results.setdefault((load, B, setting), []).append(run)
                        print(f"  ran {load} B={B} {setting}: others {run['others']:.2f} cores", flush=True)
    evaluation = {
        (load, s): statistics.median(run["eval"] for run in results[load, 8, s]) for load in loads for s in SETTINGS
    }
    print(
        f"\n{'load':<7}{'B':>2} {'setting':<10}{'threads':>8}{'collect s/ep':>13}{'update s/ep':>12}"
        f"{'episode s':>10}{'eval s':>8}{'protocol s':>11}{'vs quiet':>9}{'others':>7}"
    )
    table = {}
    for (load, B, setting), runs in results.items():
        collect = statistics.median(x for run in runs for x in run["collect"])
        update = statistics.median(x for run in runs for x in run["update"])
        protocol = EPISODES * (collect + update) + evaluation[load, setting]
        table[load, B, setting] = protocol
        quiet = table.get(("quiet", B, setting))
        ratio = f"{protocol / quiet:8.2f}x" if load != "quiet" and quiet else f"{'':>9}"
        counts = ",".join(map(str, sorted({n for run in runs for n in run["threads"]})))
        print(
            f"{load:<7}{B:>2} {setting:<10}{counts:>8}{collect:13.3f}{update:12.3f}"
            f"{collect + update:10.3f}{evaluation[load, setting]:8.1f}{protocol:11.1f}{ratio}"
            f"{max(run['others'] for run in runs):7.2f}"
        )
    print(
        "\nprotocol s: 400 episodes x (collect + update) + one evaluation of 3 controllers x 20 x 1000 steps; "
        "vs quiet: loaded / quiet protocol time; others: the most any run saw"
    )
    for load in loads:
        for B in (1, 8):
            best_today = min(table[load, B, s] for s in SETTINGS if s != "policy")
            print(f"{load} B={B}: policy {table[load, B, 'policy']:.1f} s, today's best {best_today:.1f} s")


if __name__ == "__main__":
    main()
