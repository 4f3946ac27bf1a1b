"""A run's final test and its output: the controller under test and the baselines on the same
test flocks (:func:`score`), then ``results.json``, the plots and the table printed at the end.

``results.json`` holds the protocol (the test scenario, the evaluation's settings, the radio and
what the controller was trained under: see :mod:`flockrl.app.results.protocol`), the policy (name and
what it observes) and, per controller, the cost mean, std and per episode and the per-step
curves (velocity difference, nearest-neighbour distance); with validation flocks, the
controller under test on them.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
from pathlib import Path

import torch

from flockrl import files
from flockrl.app import rundir
from flockrl.app.machine import threads
from flockrl.app.results import plots, protocol
from flockrl.errors import BadInput
from flockrl.learn.evaluate import ControllerResult, evaluate, measure
from flockrl.learn.experts import EXPERTS, Expert
from flockrl.sim.comms import bytes_per_packet


def score(run, name: str, policy, archive=None, view=None) -> dict:
    """The final test of ``run`` (a :class:`~flockrl.app.factory.Run`): ``policy`` (called
    ``name``) and the baselines on the same test flocks; results.json and plots written, the
    table printed. With an ``archive``, every test episode of every controller is recorded
    (source ``eval/<name>``); with a live ``view``, shown."""
    return score_together([run], name, [policy], [archive], [view])[0]


def score_together(runs: list, name: str, policies: list, archives: list, views: list) -> list[dict]:
    """The final tests of ``runs`` whose tests are alike (a stacked group: members that differ in
    their seeds), each of ``policies`` called ``name``: the baselines fly once for all of them, and
    every controller of one aggregation flies in lockstep. Each run's results are the ones
    :func:`score` gives it alone; each archive records its own episodes and the baselines'."""
    from flockrl.archive import Recorder

    run, e = runs[0], runs[0].cfg.eval
    if any(not _tested_alike(run, other) for other in runs[1:]):
        return [score(*member) for member in zip(runs, [name] * len(runs), policies, archives, views)]
    controllers = {(k, name): policy for k, policy in enumerate(policies)}
    for baseline in e.baselines:
        if baseline != name:
            controllers[(None, baseline)] = EXPERTS[baseline]()
    steps = run.test_scenario.config.max_steps
    snapshot_steps = (0, steps) if e.snapshot_steps is None else tuple(sorted(set(e.snapshot_steps)))

    def recorder(k: int, controller: str, policy) -> Recorder | None:
        if archives[k] is None:
            return None
        return Recorder(
            archives[k],
            runs[k].test_scenario,
            source=f"eval/{controller}",
            policy=controller,
            label_key=runs[k].expert_cls.label_key,
            aggregation=policy.aggregation,
            episode_steps=steps,
            expert_acts=isinstance(policy, Expert),
        )

    def postproc(key: str):
        k, controller = keys[key]
        members = range(len(runs)) if k is None else [k]  # a baseline is every member's
        policy = controllers[(k, controller)]
        return chained(*(recorder(m, controller, policy) for m in members), *(views[m] for m in members))

    keys = {f"{controller}#{k}": (k, controller) for k, controller in controllers}
    outcome = evaluate(
        {key: controllers[keys[key]] for key in keys},
        lambda aggregation: run.env(
            e.episodes,
            aggregation,
            role=f"final test K={aggregation.K}",
            flock_steps=e.episodes * steps * sum(c.aggregation == aggregation for c in controllers.values()),
            seed=e.seed,
            test=True,
        ),
        steps,
        e.seed,
        snapshot_steps,
        postproc,
        hook=threads.apply,  # the cores the machine has free now, where the policy is on
    )
    made = []
    for k, (member, policy) in enumerate(zip(runs, policies)):
        results = {c: outcome[key] for key, (m, c) in keys.items() if m in (k, None)}
        for controller, result in results.items():
            _check_costs(member, controller, result.costs)
        summarized = summary(
            results,
            policy={"name": name, **policy.aggregation.as_dict()},
            packet=bytes_per_packet(policy.aggregation.K, member.cfg.comms.message_dtype),
            validation=_validation(member, name, policy) if e.validation_episodes else None,
            **protocol_of(member),
        )
        if e.plots:  # before results.json: a run whose plots failed is not complete
            draw(member.out, results, summarized, name)
        write(member.out, summarized)
        print_table(summarized)
        made.append(summarized)
    return made


def _tested_alike(a, b) -> bool:
    """Whether runs ``a`` and ``b`` test on the same flocks with the same baselines."""
    same = a.cfg.eval == b.cfg.eval and a.cfg.comms == b.cfg.comms and a.cfg.device == b.cfg.device
    return same and a.test_scenario.config == b.test_scenario.config and a.cfg.env == b.cfg.env


def _validation(run, name: str, policy) -> dict:
    """The controller under test on the validation flocks (``eval.validation_episodes`` of
    ``eval.validation_seed``, the test's scenario): results.json's ``validation``."""
    e, steps = run.cfg.eval, run.test_scenario.config.max_steps
    env = run.env(
        e.validation_episodes,
        policy.aggregation,
        role="validation",
        flock_steps=e.validation_episodes * steps,
        seed=e.validation_seed,
        test=True,
    )
    threads.apply()
    outcome = measure(env, policy, steps, e.validation_seed, snapshot_steps=())
    _check_costs(run, name, outcome.costs)
    result = outcome.summary()
    return {
        "episodes": e.validation_episodes,
        "seed": e.validation_seed,
        "steps": steps,
        "controllers": {name: {k: result[k] for k in ("cost_mean", "cost_std", "costs", "seconds")}},
    }


def _check_costs(run, controller: str, costs: torch.Tensor) -> None:
    if not torch.isfinite(costs).all():
        s = run.test_scenario.config
        raise BadInput(
            f"the evaluation's cost of {controller} is not finite ({costs.tolist()[:4]}): the velocity variance "
            f"overflowed float32; lower scenario.v_init, scenario.u_max or scenario.dt (now dt={s.dt:g}, "
            f"u_max={s.u_max:g})"
        )


def protocol_of(run) -> dict:
    """What ``run``'s evaluation measures on, and what its controller was trained under: the
    ``scenario``, ``eval``, ``comms`` and ``training`` entries of results.json."""
    e, test = run.cfg.eval, run.test_scenario.config
    if run.checkpoint is not None:
        path, data = run.checkpoint
        training = protocol.training(data["config"], str(path))
    elif run.cfg.policy.name == "gnn":  # flockrl-train's own
        training = protocol.training(run.config_dict(), str(run.out / rundir.CHECKPOINT))
    else:  # an expert alone
        training = None
    return {
        "scenario": dataclasses.asdict(test),
        "eval": {"episodes": e.episodes, "steps": test.max_steps, "seed": e.seed},
        "comms": dataclasses.asdict(run.cfg.comms),
        "training": training,
    }


def summary(
    results: dict[str, ControllerResult], policy: dict, packet: int, validation: dict | None = None, **protocol
) -> dict:
    """results.json: the ``protocol`` (``scenario``, ``eval``, ``comms``, ``training``; see
    :mod:`flockrl.app.results.protocol`), the policy, each controller's results and, where the run has
    validation flocks, the controller under test on them."""
    controllers = {name: r.summary() for name, r in results.items()}
    return {**protocol, "policy": policy, "bytes_per_packet": packet, "controllers": controllers} | (
        {"validation": validation} if validation is not None else {}
    )


def strict(value):
    """``value`` with every NaN or infinity as None (null): JSON has no such numbers, and a mean
    over no agents (no neighbour within reach) is no number."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: strict(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [strict(v) for v in value]
    return value


def write(out: Path, summary: dict) -> None:
    """``results.json``, strict JSON, written whole or not at all, its SHA-256 in ``run.json``."""
    text = json.dumps(strict(summary), indent=1, allow_nan=False)
    rundir.write_results(out, text, "nothing else is lost: run the same command again to redo the final test")


def draw(out: Path, results: dict[str, ControllerResult], summary: dict, learned: str) -> None:
    """``plots/costs.png``, ``curves.png`` (the paper's Fig. 2a/2b) and ``snapshots.png`` (2c/2d)."""
    scenario, steps = summary["scenario"], summary["eval"]["steps"]
    pdir = out / rundir.PLOTS
    title = f"{scenario['name']}, N={scenario['n_agents']}, R={scenario['radius']}, {steps} steps"
    try:
        pdir.mkdir(exist_ok=True)
        plots.plot_costs(results, pdir / "costs.png", title)
        plots.plot_curves(results, scenario.get("dt", 0.01), pdir / "curves.png")
        plots.plot_snapshots(results, [learned, "local_expert"], pdir / "snapshots.png")
    except OSError as error:
        intact = "nothing else is lost: run the same command again to redo the final test"
        raise files.cannot_write(pdir, error, intact) from None


def print_table(summary: dict) -> None:
    print(f"\n{protocol.describe(summary)}")
    print(f"| {'controller':<16} | {'cost mean':>12} | {'cost std':>12} |")
    print(f"|{'-' * 18}|{'-' * 14}|{'-' * 14}|")
    for name, r in summary["controllers"].items():
        print(f"| {name:<16} | {r['cost_mean']:12.2f} | {r['cost_std']:12.2f} |")
    validation = summary.get("validation")
    if validation:
        for name, r in validation["controllers"].items():
            print(
                f"validation: {name} {r['cost_mean']:.2f} ± {r['cost_std']:.2f} on {validation['episodes']} flocks "
                f"(eval.validation_seed={validation['seed']})"
            )


def chained(*steps):
    """One collector ``postproc`` of several (None where there is none): each sees the batch in turn."""
    steps = [step for step in steps if step is not None]
    if len(steps) < 2:
        return steps[0] if steps else None
    return functools.reduce(lambda first, then: lambda batch: then(first(batch)), steps)
