"""What a run will need in memory, checked against what the machine has before anything big exists.

A flock size that cannot fit must end in a clear error, not in the kernel's OOM killer. The
estimate adds up the three things that grow with the run's size:

* env: each env's carried state and one step's temporaries. Above
  :data:`~flockrl.sim.neighbours.DENSE_MAX_AGENTS` agents (the cell list) these grow with the pairs,
  N times the expected neighbours per agent at the flock's density; up to it (or with
  ``env.neighbours=dense``) with N^2 per flock;
* buffer: the replay buffer, allocated whole at its first write: capacity x N x (6K + 2) x 4 bytes;
* batches: the collector's batches (DAgger: B whole episodes, held in a few copies) and the
  evaluation's chunks (at most :data:`flockrl.learn.evaluate.CHUNK_BYTES` of steps at a time) with their measures.

The per-pair and per-agent constants are measured peaks (``benchmarks/bench_memory.py`` prints
the estimate beside the measured peak RSS); the estimate aims at within 2x of the truth.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path

from flockrl.errors import BadInput
from flockrl.learn.evaluate import bytes_per_agent_step, chunk_steps
from flockrl.sim.cell_list import CANDIDATE_BLOCK
from flockrl.sim.dynamics import NEIGHBOUR_SKIN
from flockrl.sim.neighbours import DENSE_MAX_AGENTS

GB = 1024**3
#: The interpreter with torch, TorchRL, Hydra and matplotlib loaded (flockrl-eval's RSS at N = 100).
RUNTIME_BYTES = int(0.45 * GB)
#: Peak bytes per candidate pair of a cell-list env (the Verlet list, one step's per-pair terms,
#: the initial-state sampler's), per entry of a dense step's [B, N, N] blocks, and per agent
#: besides its pairs and its recorded steps (state, sort keys, the measures' search).
PAIR_BYTES = 75
DENSE_PAIR_BYTES = 44
AGENT_BYTES = 500
#: The cell list's candidate blocks (flockrl.sim.neighbours.CANDIDATE_BLOCK, ~32 bytes each), once.
CANDIDATE_BYTES = CANDIDATE_BLOCK * 32
#: The collector keeps ``BATCH_COPIES`` of a batch (its per-step list, its stacks, the batch it yields).
BATCH_COPIES = 3


def buffer_bytes(capacity: int, n_agents: int, K: int) -> int:
    """The replay buffer: every step's history ``[N, K, 6]`` and label ``[N, 2]``."""
    return capacity * n_agents * (6 * K + 2) * 4


def env_bytes(n_flocks: int, n_agents: int, K: int, pairs: float, dense: bool) -> int:
    """One env of ``n_flocks`` flocks: carried state (two steps of it) and one step's temporaries
    (the cell list's candidate blocks not included: they are counted once per run)."""
    per_agent = AGENT_BYTES + 2 * bytes_per_agent_step(K)
    per_flock = n_agents * n_agents * DENSE_PAIR_BYTES if dense else n_agents * pairs * PAIR_BYTES
    return int(n_flocks * (n_agents * per_agent + per_flock))


def evaluation_bytes(n_flocks: int, n_agents: int, K: int, steps: int) -> int:
    """An evaluation's chunk in the collector, and its measures."""
    chunk = n_flocks * n_agents * chunk_steps(n_flocks, n_agents, K, steps)
    return chunk * (BATCH_COPIES * bytes_per_agent_step(K) + AGENT_BYTES)


def collection_bytes(n_flocks: int, n_agents: int, K: int, steps: int) -> int:
    """A DAgger round of B whole episodes: the collector's copies and the round before it,
    which the training loop still holds while the next is collected."""
    return (BATCH_COPIES + 1) * n_flocks * n_agents * steps * bytes_per_agent_step(K)


@dataclass
class Estimate:
    """Bytes a run needs at its peak, by part; ``advice`` says what shrinks each part."""

    env: int
    buffer: int
    batches: int
    advice: dict[str, str]
    buffer_step: int = 0  # bytes per step the buffer holds
    runtime: int = RUNTIME_BYTES

    @property
    def total(self) -> int:
        return self.runtime + self.env + self.buffer + self.batches

    def describe(self) -> str:
        return (
            f"about {_gb(self.total)} GB (env {_gb(self.env)}, buffer {_gb(self.buffer)}, batches {_gb(self.batches)})"
        )


def _gb(n_bytes: float) -> str:
    """``n_bytes`` in GB, readably at any size: 0.42, 13.5, 7,451, 4.1e+08."""
    gb = n_bytes / GB
    return f"{gb:.3g}" if gb < 1000 else f"{gb:,.0f}" if gb < 1e7 else f"{gb:.2g}"


def available_bytes() -> int:
    """Memory this process may still take: MemAvailable, or the cgroup's limit less its use if lower."""
    known = []
    meminfo = _read("/proc/meminfo")
    if meminfo and (m := re.search(r"MemAvailable:\s+(\d+) kB", meminfo)):
        known.append(int(m.group(1)) * 1024)
    for limit_file, usage_file in (
        ("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory.current"),  # cgroup v2
        ("/sys/fs/cgroup/memory/memory.limit_in_bytes", "/sys/fs/cgroup/memory/memory.usage_in_bytes"),  # v1
    ):
        limit, usage = _read(limit_file), _read(usage_file)
        if limit and usage and limit.strip().isdigit() and int(limit) < 2**60:
            known.append(int(limit) - int(usage))
    if not known:
        raise BadInput("cannot tell how much memory is available (no /proc/meminfo, no cgroup limit)")
    return max(0, min(known))


def _read(path: str) -> str | None:
    try:
        return Path(path).read_text()
    except OSError:
        return None


def own_rss_bytes() -> int:
    """This process's resident memory now (already counted out of what is available)."""
    status = _read("/proc/self/status") or ""
    m = re.search(r"VmRSS:\s+(\d+) kB", status)
    return int(m.group(1)) * 1024 if m else 0


def require_fits(estimate: Estimate, available: int | None = None) -> None:
    """Raise BadInput naming the need, the parts, what is available and what to change."""
    have = (available_bytes() if available is None else available) + own_rss_bytes()
    if estimate.total <= have:
        return
    parts = {"env": estimate.env, "buffer": estimate.buffer, "batches": estimate.batches}
    advice = dict(estimate.advice)
    if estimate.buffer_step:
        room = (have - (estimate.total - estimate.buffer)) // estimate.buffer_step
        advice["buffer"] += f", to at most {room:,} steps" if room > 0 else ""
    said = []
    for part in sorted(parts, key=parts.get, reverse=True):
        if parts[part] > 0.05 * have and advice[part] and not any(advice[part] in s for s in said):
            said.append(advice[part])  # a remedy said once, under the largest part it shrinks
    advice = "; ".join(said)
    raise BadInput(f"this run needs {estimate.describe()}, {_gb(have)} GB are available: {advice}")


# --------------------------------------------------------------------------- the apps' runs
def pairs_per_agent(scenario) -> float:
    """Candidate pairs per agent of the env's Verlet list (cut-off max(R, rho) plus the skin) at
    the start: from the random flock's disc (radius ``disc_radius``, by default N^(1/4)), or
    counted in one flock the scenario draws, for a sample of its agents (the draw only where a
    flock's state is small next to the memory available)."""
    c = scenario.config
    reach = max(c.radius, c.rho or c.radius) * (1 + NEIGHBOUR_SKIN)
    if hasattr(c, "disc_radius"):
        disc = c.n_agents**0.25 if c.disc_radius is None else c.disc_radius
        return min(c.n_agents - 1, c.n_agents / (math.pi * disc * disc) * math.pi * reach * reach)
    return _counted_pairs(scenario, reach)


def _counted_pairs(scenario, reach: float, sample: int = 256) -> float:
    import torch

    n = scenario.config.n_agents
    require_fits(Estimate(env_bytes(1, n, 1, 0.0, False), 0, 0, {"env": _fewer_agents(n)}))
    generator = torch.Generator().manual_seed(0)
    position = scenario.initial_state(1, generator, "cpu")["position"][0]
    queries = position[torch.randperm(n, generator=generator)[:sample]]
    found = sum(
        int(((queries[:, None, :] - block[None, :, :]).square().sum(-1) < reach * reach).sum())
        for block in position.split(1 << 14)
    )
    return (found - len(queries)) / len(queries)  # less each query itself


def _fewer_agents(n_agents: int) -> str:
    return f"use fewer agents (scenario.n_agents={n_agents})"


@dataclass
class _Flock:
    """What the estimate needs of a configured scenario."""

    n_agents: int
    max_steps: int
    pairs: float  # candidate pairs per agent (0 on the dense path)
    dense: bool


def _flock(scenario, neighbours: str) -> _Flock:
    c = scenario.config
    dense = neighbours == "dense" or (neighbours == "auto" and c.n_agents <= DENSE_MAX_AGENTS)
    return _Flock(c.n_agents, c.max_steps, 0.0 if dense else pairs_per_agent(scenario), dense)


def run_estimate(run, app: str, K: int) -> Estimate:
    """The estimate of ``flockrl-train`` (``app="train"``) or ``flockrl-eval`` (``"eval"``) for a
    :class:`~flockrl.app.factory.Run`, with a policy observing ``K`` slots.

    Training holds its buffer, its DAgger and quick-evaluation envs to the end, and the test
    envs at the end; its batches are a DAgger round or, at the end, an evaluation chunk.
    """
    cfg = run.cfg
    neighbours = cfg.env.neighbours
    test = _flock(run.test_scenario, neighbours)
    episodes = max(cfg.eval.episodes, cfg.eval.validation_episodes)  # the test flocks, or the validation's after them
    steps = test.max_steps
    ks = [K] + ([1] if cfg.eval.baselines else [])  # the policy's test env, and the experts' (K = 1)
    env = sum(env_bytes(episodes, test.n_agents, k, test.pairs, test.dense) for k in ks)
    env += 0 if test.dense else CANDIDATE_BYTES
    buffer, batches = 0, evaluation_bytes(episodes, test.n_agents, K, steps)
    advice = {
        "env": _fewer_agents(test.n_agents) + f" or fewer test episodes (eval.episodes={episodes})",
        "batches": f"fewer test episodes (eval.episodes={episodes})",
        "buffer": "",
    }
    if test.dense and test.n_agents > DENSE_MAX_AGENTS:
        advice["env"] += f", or env.neighbours=auto (env.neighbours={neighbours} compares all N^2 pairs)"
    if app == "train":
        train = _flock(run.scenario, neighbours)
        col, n = cfg.collector, train.n_agents
        offline = col.name == "offline"
        flocks = 1 if offline else col.num_envs * (col.num_workers if col.backend != "direct" else 1)
        env += env_bytes(cfg.trainer.eval_episodes, n, K, train.pairs, train.dense)  # the quick evaluations
        env += CANDIDATE_BYTES if test.dense and not train.dense else 0
        if not offline:
            env += env_bytes(flocks, n, K, train.pairs, train.dense)
            advice["env"] += f", or fewer flocks per round (collector.num_envs={col.num_envs})"
        buffer = buffer_bytes(cfg.trainer.buffer_capacity, n, K)
        batches = max(batches, collection_bytes(flocks, n, K, train.max_steps))
        advice["buffer"] = (
            f"lower trainer.buffer_capacity={cfg.trainer.buffer_capacity} (a step of N={n}, K={K} "
            f"takes {buffer_bytes(1, n, K) / 2**20:.3g} MB)"
        )
        rounds = "" if offline else f"fewer flocks per round (collector.num_envs={col.num_envs}), "
        advice["batches"] = f"{rounds}shorter episodes (scenario.max_steps={train.max_steps}) or " + advice["batches"]
    return Estimate(
        env, buffer, batches, advice, buffer_bytes(1, run.scenario.config.n_agents, K) if app == "train" else 0
    )


def check_run(run, app: str, K: int) -> Estimate:
    """Refuse (BadInput) a run of ``app`` that cannot fit in the memory available; else its estimate."""
    estimate = run_estimate(run, app, K)
    require_fits(estimate)
    return estimate
