"""The original code's DAgger episode beside flockrl-train's, timed side by side in one run.

    python benchmarks/bench_original.py [--episodes 2] [--rounds 2] [--repeats 2] [--loaded]
                                        [--original-threads 1] [--threads N]

The original protocol: N = 100 agents, K = 3, 1000-step episodes, after each episode 200 Adam
updates (lr 5e-5) on batches of 20 stored steps, a buffer of 10,000 steps, beta = max(0.993^(i+1),
0.5), hidden layers 32, 32 (Tolstaya et al.'s multiagent_gnn_policies, ``cfg/dagger.cfg``, on
gym-flock's ``FlockingRelative-v0``).

"original": a minimal re-implementation of that code's training loop (``train_dagger``), written
for timing: it does the same work the same way, so that it costs what the original costs.
Per step: the numpy env's N x N pair arrays (offsets, squared distances, adjacency, degree
normalisation, the 6 relative features stacked and summed over neighbours), the global expert
computed from its own N x N x 6 stack of potential gradients, a coin flip with beta and, when it
says so, the actor's forward on the one flock (with autograd on, as there); a new torch state
object holding the K powers of the current GSO and the K-hop delayed GSO history (K - 1 and
K - 1 matmuls of N x N) and the delayed observations, built from the previous step's object; a
transition tuple (state, expert action, not-done, next state, reward tensors) appended to a
Python-list ring buffer. After each episode 200 updates, each sampling 20 transitions
(``random.sample``) and building its batch by ``torch.cat`` of their stored ``delay_gso``
(20 x K x N x N) and ``delay_state``, then the original actor's architecture (the delayed
observations times the delayed GSO, a K x 1 convolution to 32 channels, a 1 x 1 to 32, a 1 x 1
to 2, tanh between) with an MSE loss, autograd and ``torch.optim.Adam``. Reset resamples the
flock, as there, until every agent has two neighbours and none is closer than 0.1 m.
Left out: gym's wrappers and spaces, the periodic test episodes (``test_interval``, not part of
a training episode), rendering, saving; the RNG streams differ, so its flocks are not the
original's. Its episodes run in a fresh process each; all of them are timed (the first update
initialises torch's kernels in well under a second's share).

"flockrl B=8" and "flockrl B=1": ``flockrl-train experiment=reference collector.num_envs=B
trainer.episodes=B x (rounds + 1) trainer.eval_every=1000 eval.episodes=1 'eval.baselines=[]'
eval.plots=false record=off``, its seconds per episode read from metrics.jsonl: each round's
``elapsed_s`` minus the previous round's and minus its quick evaluation (``eval_s``), / B. The
first round (compiles, the pair kernel's first use) is not counted.

The runs alternate (original, flockrl B=8, flockrl B=1, then reversed) ``--repeats`` times;
with ``--loaded`` the same again beside one busy process (``python -c "while True: pass"``,
started and stopped by the benchmark). Threads: the original at one torch thread
(``--original-threads``; 0 gives torch's default, one a core, as it ran: on this shared 2-core
machine that collapsed beside the other jobs, 37 s an episode against 3.8 s at one thread, so one
thread is the original at its best here), flockrl-train at its default policy (``threads=null``;
``--threads N`` fixes N). "others" is the CPU, in cores, every other process used during a run
(not counting the busy process).
"""

from __future__ import annotations

import argparse
import json
import random
import statistics
import subprocess
import sys
import tempfile
import time
from collections import namedtuple
from pathlib import Path

import numpy as np
import torch
from machine_load import busy_process, run_counting_others
from torch import nn

N_AGENTS, K, HIDDEN, STEPS = 100, 3, (32, 32), 1000
UPDATES, BATCH, BUFFER, LR = 200, 20, 10_000, 5e-5
BETA_DECAY, BETA_MIN = 0.993, 0.5
N_FEATURES, N_ACTIONS = 6, 2
RADIUS, V_MAX, DT, ACTION_SCALE, MIN_DISTANCE = 1.0, 3.0, 0.01, 10.0, 0.1

Transition = namedtuple("Transition", "state action notdone next_state reward")


class NumpyFlock:
    """FlockingRelative's work per step: the flock as an (N, 4) array of positions and
    velocities, and every step's N x N pair arrays in numpy (float64)."""

    def __init__(self, n_agents: int, seed: int):
        self.n = n_agents
        self.rng = np.random.default_rng(seed)
        self.r_max = np.sqrt(n_agents)  # the env's r_max of 1, scaled by sqrt(N) as its config does

    def reset(self):
        n, rng = self.n, self.rng
        while True:  # every agent with two neighbours, no two closer than MIN_DISTANCE
            length = np.sqrt(rng.uniform(0, self.r_max, size=n))
            angle = np.pi * rng.uniform(0, 2, size=n)
            bias = rng.uniform(-V_MAX, V_MAX, size=2)
            x = np.stack(
                (length * np.cos(angle), length * np.sin(angle), rng.uniform(-V_MAX, V_MAX, n) + bias[0],
                 rng.uniform(-V_MAX, V_MAX, n) + bias[1]), axis=1,
            )  # fmt: skip
            position = x[:, None, :2]
            d2 = np.sum(np.square(position - position.transpose(1, 0, 2)), axis=2)
            np.fill_diagonal(d2, np.inf)
            if np.sqrt(d2.min()) >= MIN_DISTANCE and (d2 < RADIUS**2).astype(int).sum(axis=1).min() >= 2:
                break
        self.x = x
        self.pairs()
        return self.values, self.gso

    def pairs(self):
        n = self.n
        self.diff = self.x.reshape(n, 1, 4) - self.x.reshape(1, n, 4)
        self.r2 = self.diff[:, :, 0] * self.diff[:, :, 0] + self.diff[:, :, 1] * self.diff[:, :, 1]
        np.fill_diagonal(self.r2, np.inf)
        self.adjacency = (self.r2 < RADIUS**2).astype(float)
        degree = self.adjacency.sum(axis=1).reshape(n, 1)
        degree[degree == 0] = 1
        self.gso = self.adjacency / degree
        r4 = self.r2 * self.r2
        features = np.dstack(
            (self.diff[:, :, 2], self.diff[:, :, 0] / r4, self.diff[:, :, 0] / self.r2,
             self.diff[:, :, 3], self.diff[:, :, 1] / r4, self.diff[:, :, 1] / self.r2)
        )  # fmt: skip
        self.values = np.sum(features * self.adjacency.reshape(n, n, 1), axis=1).reshape(n, N_FEATURES)

    def step(self, u: np.ndarray):
        u = u * ACTION_SCALE
        self.x[:, 0] += self.x[:, 2] * DT + u[:, 0] * DT * DT * 0.5
        self.x[:, 1] += self.x[:, 3] * DT + u[:, 1] * DT * DT * 0.5
        self.x[:, 2] += u[:, 0] * DT
        self.x[:, 3] += u[:, 1] * DT
        self.pairs()
        return (self.values, self.gso), -float(np.sum(np.var(self.x[:, 2:4], axis=0)))

    def potential_gradient(self, offset: np.ndarray) -> np.ndarray:
        gradient = -2.0 * offset / (self.r2 * self.r2) + 2.0 * offset / self.r2
        gradient[self.r2 > RADIUS] = 0
        return gradient

    def expert(self) -> np.ndarray:
        """The global expert (Turner's potential and velocity alignment over all pairs)."""
        stack = np.dstack(
            (self.diff, self.potential_gradient(self.diff[:, :, 0]), self.potential_gradient(self.diff[:, :, 1]))
        )
        total = stack.sum(axis=1).reshape(self.n, 6)
        u = np.hstack(((-total[:, 4] - total[:, 2]).reshape(-1, 1), (-total[:, 3] - total[:, 5]).reshape(-1, 1)))
        return np.clip(u, -10, 10) / ACTION_SCALE


class DelayedState:
    """One step's torch state object: the observations and the GSO as (1, 1, ., N) tensors, the
    K powers of this step's GSO, the delayed GSO history (I, S_t, S_t S_{t-1}, ...) and the
    delayed observations (x_t, x_{t-1}, ...), each built from the previous step's object."""

    def __init__(self, observation, previous: DelayedState | None):
        values, gso = observation
        n = gso.shape[0]
        assert np.sum(np.diag(gso)) == 0
        self.values = torch.Tensor(values.transpose(1, 0).reshape(1, 1, N_FEATURES, n))
        self.network = torch.Tensor(gso.reshape(1, 1, n, n))
        self.powers = torch.zeros(1, K, n, n)
        self.powers[0, 0] = torch.eye(n)
        for k in range(1, K):
            self.powers[0, k] = torch.matmul(self.network, self.powers[0, k - 1])
        self.delay_gso = torch.zeros(1, K, n, n)
        self.delay_gso[0, 0] = torch.eye(n)
        self.delay_state = torch.zeros(1, K, N_FEATURES, n)
        self.delay_state[0, 0] = self.values
        if previous is not None:
            self.delay_gso[0, 1:] = torch.matmul(self.network, previous.delay_gso[0, : K - 1])
            self.delay_state[0, 1:] = previous.delay_state[0, : K - 1]


class ConvActor(nn.Module):
    """The original actor's architecture: the delayed observations (B, K, F, N) times the delayed
    GSO (B, K, N, N), then convolutions over the K slots (K x 1 to the first hidden width, 1 x 1
    after) with tanh between; out (B, 1, 2, N)."""

    def __init__(self):
        super().__init__()
        widths = [N_FEATURES, *HIDDEN, N_ACTIONS]
        self.convs = nn.ModuleList(
            nn.Conv2d(widths[i], widths[i + 1], kernel_size=(K if i == 0 else 1, 1), stride=(K if i == 0 else 1, 1))
            for i in range(len(widths) - 1)
        )

    def forward(self, delay_state: torch.Tensor, delay_gso: torch.Tensor) -> torch.Tensor:
        batch, n = delay_state.shape[0], delay_state.shape[3]
        x = torch.matmul(delay_state, delay_gso).permute(0, 2, 1, 3)  # (B, F, K, N)
        for i, conv in enumerate(self.convs):
            x = conv(x)
            if i < len(self.convs) - 1:
                x = torch.tanh(x)
        return x.view(batch, 1, N_ACTIONS, n)


class ListBuffer:
    """A Python list of transitions, overwritten oldest first once full; sampled by random.sample."""

    def __init__(self, capacity: int, seed: int):
        self.items, self.capacity, self.position, self.random = [], capacity, 0, random.Random(seed)

    def insert(self, item):
        if len(self.items) < self.capacity:
            self.items.append(None)
        self.items[self.position] = item
        self.position = (self.position + 1) % self.capacity

    def sample(self, count: int):
        return self.random.sample(self.items, count)


def act(actor: ConvActor, state: DelayedState) -> torch.Tensor:
    actor.eval()
    mu = actor(state.delay_state, state.delay_gso).permute(0, 1, 3, 2).view(N_AGENTS, N_ACTIONS)
    actor.train()
    return mu.data


def gradient_step(actor: ConvActor, optimizer: torch.optim.Adam, batch: Transition) -> float:
    delay_gso = torch.cat(tuple(s.delay_gso for s in batch.state))
    delay_state = torch.cat(tuple(s.delay_state for s in batch.state))
    prediction = actor(delay_state, delay_gso)
    target = torch.cat(batch.action)
    optimizer.zero_grad()
    loss = nn.functional.mse_loss(prediction, target)
    loss.backward()
    optimizer.step()
    return loss.item()


def original_worker(episodes: int, threads: int, seed: int = 11) -> dict:
    """The re-implemented original loop for ``episodes`` episodes at ``threads`` torch threads
    (0: torch's default): seconds of each, split."""
    if threads:
        torch.set_num_threads(threads)
    torch.manual_seed(seed)
    coin = np.random.default_rng(seed + 1)
    env, actor, memory = NumpyFlock(N_AGENTS, seed), ConvActor(), ListBuffer(BUFFER, seed)
    optimizer = torch.optim.Adam(actor.parameters(), lr=LR)
    out, beta = {"threads": torch.get_num_threads(), "collect": [], "update": []}, 1.0
    for _ in range(episodes):
        beta = max(beta * BETA_DECAY, BETA_MIN)
        t0 = time.perf_counter()
        state = DelayedState(env.reset(), None)
        for step in range(1, STEPS + 1):
            expert = env.expert()
            action = expert if coin.binomial(1, beta) > 0 else act(actor, state).cpu().numpy()
            observation, cost = env.step(action)
            done = step == STEPS
            next_state = DelayedState(observation, state)
            label = torch.Tensor(expert).transpose(1, 0).reshape(1, 1, N_ACTIONS, N_AGENTS)
            memory.insert(Transition(state, label, torch.Tensor([not done]), next_state, torch.Tensor([cost])))
            state = next_state
        t1 = time.perf_counter()
        if len(memory.items) > BATCH:
            for _ in range(UPDATES):
                gradient_step(actor, optimizer, Transition(*zip(*memory.sample(BATCH))))
        out["collect"].append(t1 - t0)
        out["update"].append(time.perf_counter() - t1)
    return out


def flockrl_command(B: int, rounds: int, threads: int | None, out: Path) -> list[str]:
    train = Path(sys.executable).with_name("flockrl-train")
    command = [str(train), "experiment=reference", f"collector.num_envs={B}", f"trainer.episodes={B * (rounds + 1)}"]
    command += ["trainer.eval_every=1000", "eval.episodes=1", "eval.baselines=[]", "eval.plots=false", "record=off"]
    return command + [f"threads={'null' if threads is None else threads}", f"hydra.run.dir={out}"]


def run_original(a, busy_pid: int | None) -> dict:
    command = [sys.executable, __file__, "--worker", "--episodes", str(a.episodes)]
    command += ["--original-threads", str(a.original_threads)]
    done, _, others = run_counting_others(command, None, busy_pid)
    if done.returncode:
        raise SystemExit(f"the original loop failed:\n{done.stderr[-3000:]}")
    result = json.loads(done.stdout.strip().splitlines()[-1])
    episodes = [c + u for c, u in zip(result["collect"], result["update"])]
    return {"episodes": episodes, "threads": str(result["threads"]), "others": others, "split": result}


def run_flockrl(B: int, a, busy_pid: int | None) -> dict:
    with tempfile.TemporaryDirectory(prefix="bench_original_") as tmp:
        done, _, others = run_counting_others(flockrl_command(B, a.rounds, a.threads, Path(tmp)), None, busy_pid)
        if done.returncode:
            raise SystemExit(f"flockrl-train B={B} failed:\n{done.stderr[-3000:]}")
        rows = [json.loads(line) for line in (Path(tmp) / "metrics.jsonl").read_text().splitlines()]
    episodes = [
        (row["elapsed_s"] - before["elapsed_s"] - row.get("eval_s", 0.0)) / B for before, row in zip(rows, rows[1:])
    ]
    return {"episodes": episodes, "threads": "policy" if a.threads is None else str(a.threads), "others": others}


def uptime() -> str:
    return subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--episodes", type=int, default=2, help="the original loop's episodes per run")
    p.add_argument("--rounds", type=int, default=2, help="flockrl-train's timed rounds per run (after the first)")
    p.add_argument("--repeats", type=int, default=2, help="alternated runs of each")
    p.add_argument("--loaded", action="store_true", help="the same again beside one busy process")
    p.add_argument("--original-threads", type=int, default=1, help="the original's torch threads (0: torch's)")
    p.add_argument("--threads", type=int, help="flockrl-train's threads (default: its policy, threads=null)")
    p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    a = p.parse_args()
    if a.worker:
        print(json.dumps(original_worker(a.episodes, a.original_threads)))
        return
    runs = {"original": lambda busy: run_original(a, busy)}
    runs |= {f"flockrl B={B}": (lambda busy, B=B: run_flockrl(B, a, busy)) for B in (8, 1)}
    loads = ["quiet", "loaded"] if a.loaded else ["quiet"]
    print(f"N={N_AGENTS}, K={K}, {STEPS}-step episodes, {UPDATES} updates of {BATCH} steps each, hidden {HIDDEN}")
    print(f"original: {a.episodes} episodes a run, {a.original_threads or 'torch default'} threads; flockrl-train: "
          f"{a.rounds} rounds a run, threads={a.threads or 'null'}; {a.repeats} repeats")  # fmt: skip
    results = {}
    for load in loads:
        print(f"{load}: {uptime()}", flush=True)
        with busy_process(load == "loaded") as busy_pid:
            for r in range(a.repeats):
                for name in list(runs) if r % 2 == 0 else reversed(runs):
                    run = runs[name](busy_pid)
                    results.setdefault((load, name), []).append(run)
                    each = " ".join(f"{s:.3f}" for s in run["episodes"])
                    print(f"  ran {load} {name}: s/episode {each}, others {run['others']:.2f} cores", flush=True)
    print(f"end: {uptime()}")
    print(
        f"\n{'load':<7}{'run':<13}{'threads':>8}{'median s':>9}{'best s':>8}{'original / (median, best)':>27}"
        f"{'vs quiet':>9}{'others':>7}"
    )
    episodes = {key: [s for run in runs_ for s in run["episodes"]] for key, runs_ in results.items()}
    median = {key: statistics.median(each) for key, each in episodes.items()}
    best = {key: min(each) for key, each in episodes.items()}
    for (load, name), runs_ in results.items():
        key, original = (load, name), (load, "original")
        ratio = (
            f"{median[original] / median[key]:.1f}x, {best[original] / best[key]:.1f}x" if name != "original" else ""
        )
        vs_quiet = f"{median[key] / median['quiet', name]:.2f}x" if load != "quiet" else ""
        counts = ",".join(sorted({run["threads"] for run in runs_}))
        others = max(run["others"] for run in runs_)
        print(f"{load:<7}{name:<13}{counts:>8}{median[key]:9.3f}{best[key]:8.3f}{ratio:>27}{vs_quiet:>9}{others:7.2f}")
    split = [run["split"] for run in results["quiet", "original"]]
    collect = statistics.median(s for run in split for s in run["collect"])
    update = statistics.median(s for run in split for s in run["update"])
    print(f"\noriginal, quiet: {collect:.2f} s collecting + {update:.2f} s updating per episode (medians)")
    print(
        "median s, best s: seconds per episode over all runs and episodes; original /: the original's over this "
        "one's, same load; vs quiet: loaded / quiet median; others: the most any run saw"
    )


if __name__ == "__main__":
    main()
