"""Evaluation: every controller on the same test flocks, with the paper's measures.

For each controller the env is re-seeded with the same evaluation seed, so every controller
starts from the same initial flocks (and, with a stochastic dt, sees the same sequence of step
lengths). The flights are collected through :class:`~flockrl.learn.flock_rollout.FlockRollout` (any
other env: :class:`~flockrl.learn.env_rollout.EnvRollout`) in chunks of whole steps, so that
memory stays bounded; a ``postproc`` (the MCAP recorder, for one) sees every chunk.

The measures per test episode and step (the paper's Fig. 2) are :mod:`flockrl.sim.measures`'s.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

from torch import Tensor

from flockrl import rules
from flockrl.errors import BadInput, check
from flockrl.keys import Aggregation
from flockrl.learn.env_rollout import EnvRollout
from flockrl.learn.flock_rollout import FlockRollout, collect_together, steps_alike
from flockrl.sim.env import FlockingEnv
from flockrl.sim.measures import FlightMeasures

#: An evaluation collects at most about this many bytes of steps at a time, in chunks of at most
#: CHUNK_STEPS steps (whole steps dividing the episode).
CHUNK_BYTES = 128 * 1024**2
CHUNK_STEPS = 100


@dataclass
class ControllerResult:
    costs: Tensor  # [episodes]
    velocity_difference: Tensor  # [episodes, steps + 1]
    min_distance: Tensor  # [episodes, steps + 1]
    snapshots: dict[int, tuple[Tensor, Tensor]] = field(default_factory=dict)  # step -> (r, v) of episode 0
    seconds: float = 0.0

    def summary(self) -> dict:
        return {
            "cost_mean": float(self.costs.mean()),
            "cost_std": float(self.costs.std()) if self.costs.numel() > 1 else 0.0,
            "costs": self.costs.tolist(),
            "velocity_difference_mean": self.velocity_difference.mean(0).tolist(),
            "velocity_difference_std": self.velocity_difference.std(0).tolist() if len(self.costs) > 1 else None,
            "min_distance_mean": self.min_distance.mean(0).tolist(),
            "min_distance_std": self.min_distance.std(0).tolist() if len(self.costs) > 1 else None,
            "seconds": self.seconds,
        }


def bytes_per_agent_step(K: int) -> int:
    """One agent's share of one collected step: the state and ``next`` (position, velocity,
    features, history of K x 6, both experts), the action and the reward, float32."""
    return 4 * (31 + 12 * K)


def chunk_steps(n_flocks: int, n_agents: int, K: int, steps: int) -> int:
    """Steps per evaluation chunk: a divisor of ``steps`` (whole episodes), at most
    ``CHUNK_STEPS`` and about ``CHUNK_BYTES`` of collected data."""
    fit = CHUNK_BYTES // max(1, n_flocks * n_agents * bytes_per_agent_step(K))
    limit = max(1, min(CHUNK_STEPS, steps, fit))
    return max(d for d in range(1, limit + 1) if steps % d == 0)


def _checked_steps(steps, snapshot_steps) -> tuple[int, ...]:
    """The evaluation's length and snapshot steps, checked (None: the first and the last step)."""
    rules.COUNT("steps", steps)
    if snapshot_steps is None:
        return (0, steps)
    rules.steps_within(steps, f"the evaluation's episodes are steps={steps} long")("snapshot_steps", snapshot_steps)
    return tuple(snapshot_steps)


def measure(env: FlockingEnv, policy, steps: int, seed: int, snapshot_steps=None, postproc=None) -> ControllerResult:
    """One controller's test: ``env.batch_size[0]`` episodes of ``steps`` steps from the flocks of ``seed``.

    The env's reward must be the flock's (the cost is read from it). Returns a :class:`ControllerResult`: the cost
    per episode, the paper's measures per episode and step, and episode 0's flock at ``snapshot_steps``.

    Args:
        env (FlockingEnv): the test env, of ``reward="flock"``; it is re-seeded with ``seed``.
        policy (TensorDictModule): the controller.
        steps (int): the episodes' length.
        seed (int): the test flocks' seed.
        snapshot_steps (sequence of int, optional): where the positions and velocities of episode 0 are kept.
            Defaults to ``None``: the first and the last step.
        postproc (callable, optional): sees every collected chunk (the MCAP recorder, for one). Defaults to
            ``None``.

    Examples:
        >>> from flockrl import FlockingEnv, LocalExpert
        >>> from flockrl.learn.evaluate import measure
        >>> env = FlockingEnv(num_envs=2, n_agents=10, max_steps=5, compile=False)
        >>> result = measure(env, LocalExpert(), steps=5, seed=3)
        >>> result.costs.shape, sorted(result.snapshots)
        (torch.Size([2]), [0, 5])
    """
    check(
        "",
        [
            (rules.instance(FlockingEnv, "a FlockingEnv"), "env", env),
            (rules.POLICY, "policy", policy),
            (rules.RANDOM_SEED, "seed", seed),
            (rules.CALLABLE.or_none("nothing sees the batches"), "postproc", postproc),
        ],
    )
    return measure_together([env], [policy], steps, seed, snapshot_steps, [postproc])[0]


def measure_together(envs: list, policies: list, steps: int, seed: int, snapshot_steps=None, postprocs=None):
    """Each policy's test on its env, from the same flocks of ``seed``, flown in lockstep: one transition
    for the flocks of all of them where their envs step alike (:func:`~flockrl.learn.flock_rollout.collect_together`),
    else one after another; a list of :class:`ControllerResult`, each the one :func:`measure` gives it
    alone, its ``seconds`` its share of the flight's."""
    snapshot_steps = _checked_steps(steps, snapshot_steps)
    postprocs = postprocs or [None] * len(envs)
    for env in envs:
        if env.reward_mode != "flock":
            raise BadInput(
                f"measure() reads the cost from the flock's reward: give an env of reward='flock', not "
                f"{env.reward_mode!r}"
            )
        env.set_seed(seed)
    start = time.perf_counter()
    chunk = min(chunk_steps(e.batch_size[0] * len(envs), e.n_agents, e.aggregation.K, steps) for e in envs)
    fast = [FlockRollout.unsupported(e, p, chunk) is None and steps <= e.max_steps for e, p in zip(envs, policies)]
    rollouts = [FlockRollout(e, p) if f else EnvRollout(e, p) for e, p, f in zip(envs, policies, fast)]
    measures = [FlightMeasures(e.batch_size[0], snapshot_steps, e.radius) for e in envs]
    together = len(envs) > 1 and all(fast) and steps_alike(envs)
    for _ in range(steps // chunk):
        batches = collect_together(rollouts, chunk) if together else [r.collect(chunk) for r in rollouts]
        for measured, batch, postproc in zip(measures, batches, postprocs):
            measured.add(batch if postproc is None else postproc(batch))
    seconds = (time.perf_counter() - start) / len(envs)
    return [ControllerResult(m.costs, m.velocity_difference, m.min_distance, m.snapshots, seconds) for m in measures]


def evaluate(
    controllers: dict[str, object],
    make_env: Callable[[Aggregation], FlockingEnv],
    steps: int,
    seed: int,
    snapshot_steps=None,
    postproc_for=None,
    hook: Callable[[], object] | None = None,
) -> dict[str, ControllerResult]:
    """Evaluate every controller of ``{name: policy}`` on the same test flocks; returns ``{name: ControllerResult}``.

    Each controller flies in an env of what it observes, ``make_env(policy.aggregation)``, re-seeded with ``seed``;
    the controllers of one aggregation fly in lockstep, each in its own env (:func:`measure_together`).

    Args:
        controllers (dict of str to TensorDictModule): the policies by name, each with its ``.aggregation``.
        make_env (callable): ``make_env(aggregation) -> FlockingEnv``, the test env of that aggregation.
        steps (int): the episodes' length.
        seed (int): the test flocks' seed.
        snapshot_steps (sequence of int, optional): where episode 0's flock is kept. Defaults to ``None``: the
            first and the last step.
        postproc_for (callable, optional): ``postproc_for(name)`` may give a collector post-processing step per
            controller. Defaults to ``None``.
        hook (callable, optional): called before each controller (flockrl's apps set torch's thread count there).
            Defaults to ``None``.

    Examples:
        >>> from flockrl import AggregationGNN, FlockingEnv, GlobalExpert, LocalExpert, evaluate
        >>> def make_env(aggregation):
        ...     return FlockingEnv(num_envs=2, n_agents=10, max_steps=5, aggregation=aggregation, compile=False)
        >>> controllers = {"gnn": AggregationGNN(K=3), "local": LocalExpert(), "global": GlobalExpert()}
        >>> results = evaluate(controllers, make_env, steps=5, seed=3)
        >>> {name: result.costs.shape for name, result in results.items()}
        {'gnn': torch.Size([2]), 'local': torch.Size([2]), 'global': torch.Size([2])}
    """
    observes = rules.Rule(
        lambda c: (
            isinstance(c, dict)
            and c
            and all(isinstance(k, str) and rules.POLICY.ok(p) for k, p in c.items())
            and all(isinstance(getattr(p, "aggregation", None), Aggregation) for p in c.values())
        ),
        "a non-empty dict of name -> policy, each with its .aggregation (what it observes)",
    )
    check(
        "",
        [
            (observes, "controllers", controllers),
            (rules.CALLABLE, "make_env", make_env),
            (rules.RANDOM_SEED, "seed", seed),
            (rules.CALLABLE.or_none("nothing sees the batches"), "postproc_for", postproc_for),
            (rules.CALLABLE.or_none("nothing is called"), "hook", hook),
        ],
    )
    snapshot_steps = _checked_steps(steps, snapshot_steps)
    flown: dict[Aggregation, list[str]] = {}  # the controllers of each aggregation fly together
    for name, policy in controllers.items():
        flown.setdefault(policy.aggregation, []).append(name)
    results = {}
    for aggregation, names in flown.items():
        envs = [make_env(aggregation) for _ in names]
        for made in envs:
            if not isinstance(made, FlockingEnv) or made.aggregation != aggregation:
                what = f"an env of {made.aggregation}" if isinstance(made, FlockingEnv) else f"{made!r}"
                raise BadInput(
                    f"make_env={make_env!r} is not allowed: make_env({aggregation}) returned {what}, not a "
                    "FlockingEnv of that aggregation"
                )
        if hook is not None:
            hook()
        posts = [postproc_for(name) if postproc_for is not None else None for name in names]
        policies = [controllers[name] for name in names]
        results |= dict(zip(names, measure_together(envs, policies, steps, seed, snapshot_steps, posts)))
    return {name: results[name] for name in controllers}
