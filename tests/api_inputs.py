"""Every public constructor and method of the library with arguments it must refuse and arguments
it must take, each used once it is made (so that what fails only at first use, or silently gives
NaN or nothing, shows), and what counts as a clear refusal: a ``BadInput`` that names the
argument. Used by tests/test_api_input.py and benchmarks/api_census.py; tests/bad_inputs.py is
the same for the command line.

A misuse's outcome is one of ``named`` (a BadInput naming the argument), ``unnamed`` (a BadInput
that does not), ``error`` (any other exception: a deep AttributeError, a TypeError, ...),
``nan`` (accepted, and what it gave holds NaN or infinity), ``nothing`` (accepted, and it gave
nothing: an empty iteration) or ``accepted``.
"""

from __future__ import annotations

import functools
import math
import re
import tempfile
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn

from flockrl.errors import BadInput

NAN, INF = float("nan"), float("inf")
#: Bad values by kind (each list refused wherever the kind is asked for and None means nothing).
COUNT = [0, -1, 1.5, "2", True, NAN, [1]]  # an integer >= 1
NATURAL = [-1, 1.5, "0", True, INF]  # an integer >= 0
POSITIVE = [0, -1.0, NAN, INF, "1", True]  # a finite number > 0
PROBABILITY = [-0.1, 1.5, NAN, INF, "0.5"]
SEED = [-1, 1.5, "0", 2**64]
CHOICE = ["", "foo", 1, ["tanh"]]
FLAG = ["yes", 2]
KEY = [5, "", (), ("agents", 5)]
FUNCTION = [5, "f"]


@dataclass
class Param:
    """An argument of a public API: ``call(value)`` uses the API with that argument and returns
    what it gave; the values it must refuse and those it must take."""

    api: str
    arg: str
    call: Callable[[Any], Any]
    invalid: list
    valid: list
    kind: str | None = None  # what kind of value (for generated bad values): count, natural, positive, ...
    names: tuple[str, ...] = ()  # what a refusal may name instead of ``arg`` (a related argument)

    @property
    def label(self) -> str:
        return f"{self.api}({self.arg})"


@dataclass
class Outcome:
    kind: str
    detail: str = ""


def finite(value) -> bool:
    """Whether nothing in ``value`` (tensors, TensorDicts, numbers, containers, weights) is NaN or infinite."""
    if isinstance(value, TensorDictBase):
        return all(finite(v) for v in value.values(True, True))
    if isinstance(value, torch.Tensor):
        return not value.is_floating_point() or bool(torch.isfinite(value).all())
    if isinstance(value, float):
        return math.isfinite(value)
    if isinstance(value, nn.Module):
        return all(finite(p) for p in value.state_dict().values())
    if isinstance(value, dict):
        return all(finite(v) for v in value.values())
    if isinstance(value, (list, tuple)):
        return all(finite(v) for v in value)
    return True


def empty(value) -> bool:
    return isinstance(value, (list, tuple, dict)) and len(value) == 0


def attempt(param: Param, value) -> Outcome:
    """What ``param`` at ``value`` gets."""
    try:
        result = param.call(value)
    except BadInput as err:
        names = (param.arg, *param.names)
        named = any(re.search(rf"\b{re.escape(n)}\b", str(err)) for n in names)
        return Outcome("named" if named else "unnamed", str(err))
    except Exception as err:  # noqa: BLE001 - what the census counts
        return Outcome("error", f"{type(err).__name__}: {err}")
    if not finite(result):
        return Outcome("nan", repr(result)[:200])
    if empty(result):
        return Outcome("nothing", repr(result)[:200])
    return Outcome("accepted")


# ------------------------------------------------------------------------ what they need
@functools.cache
def scratch() -> Path:
    return Path(tempfile.mkdtemp(prefix="flockrl-api-"))


def env(**kwargs):
    from flockrl import FlockingEnv

    return FlockingEnv(**({"n_agents": 5, "max_steps": 4, "seed": 0} | kwargs))


def gnn(**kwargs):
    from flockrl import AggregationGNN

    return AggregationGNN(**({"K": 3, "hidden": [4]} | kwargs))


def flown(**kwargs):
    """A rollout of an env (2 steps), to use what was made."""
    from flockrl import GlobalExpert

    return env(**kwargs).rollout(2, GlobalExpert())


@functools.cache
def batch() -> TensorDictBase:
    """A DAgger batch [1, 4] of the small env."""
    from flockrl import DAggerCollector, GlobalExpert

    collector = DAggerCollector(env(), GlobalExpert(), gnn(), episode_length=4, label_key=("agents", "expert_action"))
    return next(iter(collector))


def learner(**kwargs):
    from flockrl import ImitationLearner

    args = {
        "obs_key": ("agents", "history"),
        "label_key": ("agents", "expert_action"),
        "action_key": ("agents", "action"),
    }
    return ImitationLearner(kwargs.pop("policy", gnn()), **(args | kwargs))


def filled(**kwargs):
    """A learner made with ``kwargs``, with one batch in its buffer."""
    fill = learner(**kwargs)
    fill.add(batch())
    return fill


def fitted(**kwargs):
    """A learner made with ``kwargs``, after one batch and two updates: its loss and weights."""
    fit = learner(**kwargs)
    fit.add(batch())
    return fit.update(2), fit.policy


def collect(**kwargs):
    """The batches a DAggerCollector made with ``kwargs`` yields (two at most)."""
    from flockrl import DAggerCollector, GlobalExpert

    args = {"episode_length": 4, "total_episodes": 2}
    made = DAggerCollector(
        kwargs.pop("env", env()), kwargs.pop("expert", GlobalExpert()), kwargs.pop("learner", gnn()), **(args | kwargs)
    )
    out = []
    for b in made:
        out.append(b)
        if len(out) == 2:
            break
    made.shutdown()
    return out


def mixture(**kwargs):
    from flockrl import GlobalExpert, MixturePolicy

    args = {"action_key": ("agents", "action")}
    made = MixturePolicy(kwargs.pop("expert", GlobalExpert()), kwargs.pop("learner", gnn()), **(args | kwargs))
    return made(env().reset())


def evaluation(**kwargs):
    from flockrl import GlobalExpert, evaluate

    args = {
        "controllers": {"global_expert": GlobalExpert()},
        "make_env": lambda a: env(aggregation=a),
        "steps": 4,
        "seed": 0,
    }
    made = evaluate(**(args | kwargs))
    return {name: r.costs for name, r in made.items()}


def measured(**kwargs):
    from flockrl import GlobalExpert
    from flockrl.learn.evaluate import measure

    args = {"env": env(), "policy": GlobalExpert(), "steps": 4, "seed": 0}
    return measure(**(args | kwargs)).costs


@functools.cache
def archive() -> Path:
    """A small archive of two recorded episodes."""
    from flockrl.archive import ArchiveWriter, Recorder
    from flockrl.keys import EXPERT_ACTION, Aggregation

    path = scratch() / "small.mcap"
    small = env(aggregation=Aggregation(K=3))
    with ArchiveWriter(path) as writer:
        record = Recorder(writer, small.scenario, source="dagger", policy="global_expert", label_key=EXPERT_ACTION,
                          aggregation=Aggregation(K=3), episode_steps=4, expert_acts=True)  # fmt: skip
        record(batch())
        record(batch())
    return path


def written(**kwargs):
    from flockrl.archive import ArchiveWriter

    with ArchiveWriter(**({"path": scratch() / "w.mcap"} | kwargs)) as writer:
        pass
    return writer.path


def recorded(**kwargs):
    from flockrl.archive import ArchiveWriter, Recorder
    from flockrl.keys import EXPERT_ACTION, Aggregation

    with ArchiveWriter(scratch() / "r.mcap") as writer:
        args = {"writer": writer, "scenario": env().scenario, "source": "dagger", "policy": "mixture",
                "label_key": EXPERT_ACTION, "aggregation": Aggregation(K=3), "episode_steps": 4}  # fmt: skip
        what = kwargs.pop("batch", batch())
        Recorder(**(args | kwargs))(what)
    return writer.path


def read(function: str = "iter_episodes", **kwargs):
    from flockrl import archive as a

    args = {"path": archive()}
    if function == "iter_episodes":
        return [e["privileged", "position"] for e in a.iter_episodes(**(args | kwargs))] or [None]
    if function == "read_archive":
        return a.read_archive(**(args | kwargs))["privileged", "position"]
    from torchrl.data import LazyTensorStorage, ReplayBuffer

    buffer = kwargs.pop("buffer", ReplayBuffer(storage=LazyTensorStorage(100)))
    return [a.load_into_buffer(buffer=buffer, **(args | kwargs))]


def rendered(**kwargs):
    from flockrl.archive import iter_episodes
    from flockrl.archive.render import RENDER_KEYS, render_episode

    episode = next(iter_episodes(archive(), keys=RENDER_KEYS))
    return [render_episode(**({"episode": episode, "out": scratch() / "flock.gif"} | kwargs))]


def offline(**kwargs):
    from flockrl.keys import EXPERT_ACTION, Aggregation
    from flockrl.learn.offline import OfflineCollector

    args = {"path": str(archive()), "aggregation": Aggregation(K=3), "label_key": EXPERT_ACTION}
    return [e["agents", "history"] for e in OfflineCollector(**(args | kwargs))]


def with_nan() -> TensorDictBase:
    nan = batch().clone()
    nan["agents", "history"][0, 1, 0, 0, 0] = NAN
    return nan


def critic(**kwargs):
    """make_critic's value network for the small env's 5 agents, with ``kwargs``."""
    from flockrl import make_critic

    return make_critic(**({"K": 3, "n_agents": 5} | kwargs))


@functools.cache
def ppo_batch() -> TensorDictBase:
    """One on-policy batch [1, 4] of the small env, sampled from a fresh actor."""
    from flockrl import PolicyCollector, PPOLearner
    from flockrl.learn.ppo import LOC

    actor = PPOLearner(gnn(out_key=LOC), critic(), minibatch_frames=2).actor
    return next(iter(PolicyCollector(env(), actor, steps=4)))


def ppo_updated(**kwargs):
    """A PPOLearner made with ``kwargs``, after one update on :func:`ppo_batch`: its figures and weights."""
    from flockrl import PPOLearner
    from flockrl.learn.ppo import LOC

    args = {"gnn": gnn(out_key=LOC), "critic": critic(), "minibatch_frames": 2, "epochs": 1} | kwargs
    learner = PPOLearner(**args)
    return learner.update(ppo_batch().clone()), learner.controller()


def ppo(**kwargs):
    """A small PPOLearner made with ``kwargs``."""
    from flockrl import PPOLearner
    from flockrl.learn.ppo import LOC

    return PPOLearner(**({"gnn": gnn(out_key=LOC), "critic": critic(), "minibatch_frames": 2, "epochs": 1} | kwargs))


# ------------------------------------------------------------------------ the table
def _p(api, arg, call, invalid, valid, kind=None, names=()):
    return Param(api, arg, call, list(invalid), list(valid), kind, tuple(names))


def _kw(make, arg, **fixed):
    return lambda value: make(**fixed, **{arg: value})


def _comms(**kwargs):
    from flockrl import CommsConfig

    return CommsConfig(**kwargs)


def _scenario_config(scenario: str, **kwargs):
    from flockrl.sim.scenario import load_scenario_class

    return load_scenario_class(scenario).Config(**kwargs)


def _params() -> list[Param]:
    from flockrl import Aggregation, BetaSchedule, CommsConfig, GlobalExpert, LocalExpert, make_scenario
    from flockrl.learn.imitation import cosine_schedule
    from flockrl.learn.imitation_loss import ImitationLoss
    from flockrl.learn.members import MemberUpdates
    from flockrl.learn.ppo_members import PPOMemberUpdates

    p = []
    # --- FlockingEnv and the scenario's parameters through it
    p += [
        _p(
            "FlockingEnv",
            "scenario",
            lambda v: flown(scenario=v),
            [5, "no_such_scenario", 1.5, ["random_flock"]],
            ["leaders"],
        ),
        _p("FlockingEnv", "num_envs", _kw(flown, "num_envs"), COUNT, [1, 3], "count"),
        _p("FlockingEnv", "aggregation", _kw(flown, "aggregation"), [3, "K=3", (3, "mean")], [None, Aggregation(K=2)]),
        _p("FlockingEnv", "neighbours", _kw(flown, "neighbours"), CHOICE, ["auto", "dense", "cell_list"], "choice"),
        _p("FlockingEnv", "comms", _kw(flown, "comms"), ["lossy", 5, {"loss": 0.1}], [None, CommsConfig(loss=0.5)]),
        _p("FlockingEnv", "device", _kw(flown, "device"), ["gpu", "cuda:9", 5, ""], ["cpu", torch.device("cpu")]),
        _p("FlockingEnv", "seed", _kw(flown, "seed"), SEED, [None, 0, 7], "seed"),
        _p("FlockingEnv", "n_agents", _kw(flown, "n_agents"), [1, 0, -1, 1.5, "5", 10**7, True], [3, 8], "count"),
        _p("FlockingEnv", "radius", _kw(flown, "radius"), POSITIVE + [1e7], [0.5, 2.0], "positive"),
        _p("FlockingEnv", "rho", _kw(flown, "rho"), POSITIVE, [None, 0.5], "positive"),
        _p("FlockingEnv", "dt", _kw(flown, "dt"), POSITIVE + [100.0, 1e-12, 1e-9], [0.01, 0.1], "positive"),
        _p("FlockingEnv", "u_max", _kw(flown, "u_max"), POSITIVE + [1e7], [1.0, 100.0], "positive", ("dt",)),
        _p("FlockingEnv", "max_steps", _kw(flown, "max_steps"), COUNT + [10**8], [2, 6], "count"),
        _p("FlockingEnv", "v_init", _kw(flown, "v_init"), [-1.0, NAN, INF, "3", 1e30], [0.0, 2.0]),
        _p("FlockingEnv", "min_distance", _kw(flown, "min_distance"), [0, -1, 5.0, NAN, "0.1"], [0.05]),
        _p("FlockingEnv", "init_method", _kw(flown, "init_method"), CHOICE, ["auto", "flock", "agent"], "choice"),
        _p("FlockingEnv", "foo", _kw(flown, "foo"), [1], []),
        _p(
            "FlockingEnv",
            "comms.delay",
            lambda v: flown(comms=CommsConfig(delay=v)),
            [4, 100],
            [0, 3],
            names=("delay",),
        ),  # fmt: skip
        _p(
            "FlockingEnv",
            "comms.failed_agents",
            lambda v: flown(comms=CommsConfig(failed_agents=v)),
            [6, 100],
            [0, 5],
            names=("failed_agents",),
        ),  # fmt: skip
        _p(
            "FlockingEnv",
            "comms.fail_step",
            lambda v: flown(comms=CommsConfig(failed_agents=1, fail_step=v)),
            [4, 50],
            [0, 3],
            names=("fail_step",),
        ),  # fmt: skip
        _p("FlockingEnv.compile", "warmup", lambda v: env().compile(warmup=v), [-1, 1.5, "2"], [None, 0, 3]),
        _p("FlockingEnv.step_seconds", "steps", lambda v: env().step_seconds(v), COUNT, [1, 3], "count"),
        _p("FlockingEnv.step_seconds", "compiled", lambda v: env().step_seconds(2, compiled=v), FLAG, [False]),
    ]
    # --- the radio, the scenarios' configs, make_scenario, Scenario
    p += [
        _p("CommsConfig", "loss", _kw(_comms, "loss"), PROBABILITY, [0.0, 0.5, 1.0], "probability"),
        _p("CommsConfig", "burst_length", _kw(_comms, "burst_length"), COUNT, [1, 5], "count"),
        _p("CommsConfig", "delay", _kw(_comms, "delay"), NATURAL, [0, 2], "natural"),
        _p("CommsConfig", "failed_agents", _kw(_comms, "failed_agents"), NATURAL, [0, 3], "natural"),
        _p("CommsConfig", "failure", _kw(_comms, "failure"), CHOICE, ["silent", "crash"], "choice"),
        _p("CommsConfig", "fail_step", _kw(_comms, "fail_step"), NATURAL, [0, 3], "natural"),
        _p(
            "CommsConfig",
            "message_dtype",
            _kw(_comms, "message_dtype"),
            [*CHOICE, "float64", "half"],
            ["float32", "float16"],
            "choice",
        ),  # fmt: skip
        _p("CommsConfig", "name", _kw(_comms, "name"), [5, "", None], ["lossy"]),
        _p(
            "RandomFlockConfig",
            "init_max_tries",
            _kw(_scenario_config, "init_max_tries", scenario="random_flock"),
            [0, -1, 1.5, "9"],
            [None, 1000],
        ),  # fmt: skip
        _p(
            "RandomFlockConfig",
            "v_bias",
            _kw(_scenario_config, "v_bias", scenario="random_flock"),
            [-1.0, NAN, "1"],
            [None, 0.0],
        ),  # fmt: skip
        _p("ScenarioConfig", "name", lambda v: _scenario_config("random_flock", name=v), [5, 1.5, ["x"]], [None]),
        _p("RandomFlockConfig", "name", _kw(_scenario_config, "name", scenario="random_flock"), [5, 1.5], [None]),
        _p(
            "LeadersConfig",
            "n_leaders",
            _kw(_scenario_config, "n_leaders", scenario="leaders"),
            [-1, 1.5, 100, "2"],
            [0, 2],
        ),  # fmt: skip
        _p("GridRadialConfig", "rows", _kw(_scenario_config, "rows", scenario="grid_radial"), [0, -1, 1.5], [1, 3]),
        _p("GridRadialConfig", "spacing", _kw(_scenario_config, "spacing", scenario="grid_radial"), POSITIVE, [0.8]),
        _p(
            "QuadrotorLiteConfig",
            "vehicle",
            _kw(_scenario_config, "vehicle", scenario="quadrotor_lite"),
            CHOICE,
            ["quadrotor", "point_mass"],
        ),  # fmt: skip
        _p(
            "QuadrotorLiteConfig",
            "dt_std",
            _kw(_scenario_config, "dt_std", scenario="quadrotor_lite"),
            [-1, 1.0, NAN],
            [0.0, 0.01],
        ),  # fmt: skip
        _p(
            "QuadrotorLiteConfig",
            "observation_delay",
            _kw(_scenario_config, "observation_delay", scenario="quadrotor_lite"),
            [-1, 1000, 1.5],
            [0, 2],
        ),  # fmt: skip
        _p("make_scenario", "name", lambda v: make_scenario(v), [5, "no_such", None], ["leaders"]),
        _p("make_scenario", "radius_of_ring", lambda v: make_scenario("random_flock", radius_of_ring=v), [3], []),
        _p(
            "Scenario",
            "config",
            lambda v: make_scenario("random_flock").__class__(v),
            [5, None, "random_flock", _scenario_config("grid_radial")],
            [_scenario_config("random_flock")],
        ),  # fmt: skip
    ]
    # --- what controllers observe, the GNN, the experts
    p += [
        _p("Aggregation", "K", lambda v: Aggregation(K=v), [0, -1, 65, "3", 1.5, None, True], [1, 4], "count"),
        _p("Aggregation", "shift", lambda v: Aggregation(shift=v), CHOICE, ["mean", "sum"], "choice"),
        _p(
            "AggregationGNN",
            "K",
            lambda v: gnn(K=v)(flown(aggregation=Aggregation(K=v)))["agents", "action"],
            [0, -1, 65, "3", 1.5, None],
            [1, 2],
            "count",
        ),  # fmt: skip
        _p("AggregationGNN", "hidden", _kw(gnn, "hidden"), [5, [0], [-1], [1.5], ["a"], "32", [100000]], [[], [4, 4]]),
        _p("AggregationGNN", "activation", _kw(gnn, "activation"), CHOICE + ["sigmoid"], ["relu", "silu"], "choice"),
        _p("AggregationGNN", "shift", _kw(gnn, "shift"), CHOICE, ["sum"], "choice"),
        _p("AggregationGNN", "input_norm", _kw(gnn, "input_norm"), CHOICE + ["batch"], ["running"], "choice"),
        _p("AggregationGNN", "n_actions", _kw(gnn, "n_actions"), COUNT, [2], "count"),
        _p("AggregationGNN", "in_key", _kw(gnn, "in_key"), KEY, [("agents", "history")]),
        _p("AggregationGNN", "out_key", _kw(gnn, "out_key"), KEY, ["action"]),
        _p("AggregationGNN.observe", "tensordict", lambda v: gnn(input_norm="running").observe(v), [5, None], []),
        _p("GlobalExpert", "action_key", lambda v: GlobalExpert(v)(flown()), KEY, [("agents", "action")]),
        _p("LocalExpert", "action_key", lambda v: LocalExpert(v)(flown()), KEY, ["action"]),
    ]
    # --- DAgger's mixture and schedule
    p += [
        _p(
            "BetaSchedule",
            "start",
            lambda v: BetaSchedule(start=v, minimum=0.0).value(3),
            PROBABILITY,
            [0.0, 1.0],
            "probability",
        ),  # fmt: skip
        _p("BetaSchedule", "decay", lambda v: BetaSchedule(decay=v).value(3), [0, -1, 1.5, NAN, "0.9"], [0.5, 1.0]),
        _p(
            "BetaSchedule",
            "minimum",
            lambda v: BetaSchedule(start=0.8, minimum=v).value(3),
            PROBABILITY + [0.9],
            [0.0, 0.8],
            "probability",
        ),  # fmt: skip
        _p("BetaSchedule.value", "episode", lambda v: BetaSchedule().value(v), [-1, 1.5, "3"], [0, 10], "natural"),
        _p("MixturePolicy", "expert", _kw(mixture, "expert"), [5, "expert", None], []),
        _p("MixturePolicy", "learner", _kw(mixture, "learner"), [5, "learner", None], []),
        _p(
            "MixturePolicy",
            "beta",
            _kw(mixture, "beta"),
            PROBABILITY + [None, torch.tensor([2.0])],
            [0.0, 0.5],
            "probability",
        ),  # fmt: skip
        _p("MixturePolicy", "action_key", _kw(mixture, "action_key"), KEY, [("agents", "action")]),
        _p("MixturePolicy", "label_key", _kw(mixture, "label_key"), KEY, [None, "label"]),
        _p("MixturePolicy", "batch_dims", _kw(mixture, "batch_dims"), COUNT, [1], "count"),
        _p("MixturePolicy", "seed", _kw(mixture, "seed"), SEED, [0, 3], "seed"),
        _p("MixturePolicy", "schedule", _kw(mixture, "schedule"), [0.5, "paper", 1], [None, BetaSchedule()]),
        _p(
            "MixturePolicy",
            "action_bounds",
            _kw(mixture, "action_bounds"),
            [5, (1.0, 0.0), (NAN, 1.0), (1.0,)],
            [None, (-1.0, 1.0)],
        ),  # fmt: skip
        _p("MixturePolicy", "stride", _kw(mixture, "stride"), COUNT, [1, 3], "count"),
        _p("MixturePolicy", "offset", lambda v: mixture(offset=v, stride=2), [-1, 2, 1.5], [0, 1]),
        _p(
            "MixturePolicy.set_beta",
            "beta",
            lambda v: mixture.__wrapped__ if False else _set_beta(v),
            [-1.0, 2.0, NAN, "x"],
            [0.3],
        ),  # fmt: skip
    ]
    # --- the collector
    p += [
        _p("DAggerCollector", "env", _kw(collect, "env"), [5, "env", None, lambda w: env()], []),
        _p("DAggerCollector", "expert", _kw(collect, "expert"), [5, None], []),
        _p("DAggerCollector", "learner", _kw(collect, "learner"), [5, None], []),
        _p("DAggerCollector", "episode_length", _kw(collect, "episode_length"), COUNT, [2, 4], "count"),
        _p("DAggerCollector", "schedule", _kw(collect, "schedule"), [0.5, "paper", 1, BetaSchedule], [None]),
        _p("DAggerCollector", "total_episodes", _kw(collect, "total_episodes"), COUNT, [None, 1], "count"),
        _p("DAggerCollector", "action_key", _kw(collect, "action_key"), KEY + ["nope"], [None, ("agents", "action")]),
        _p("DAggerCollector", "label_key", _kw(collect, "label_key"), KEY, [None, "label"]),
        _p("DAggerCollector", "bound_learner_action", _kw(collect, "bound_learner_action"), FLAG, [None, True, False]),
        _p("DAggerCollector", "seed", _kw(collect, "seed"), SEED, [0, 5], "seed"),
        _p("DAggerCollector", "postproc", _kw(collect, "postproc"), FUNCTION, [None]),
        _p("DAggerCollector", "fast_path", _kw(collect, "fast_path"), FLAG, [None, False]),
        _p("DAggerCollector", "backend", _kw(collect, "backend"), CHOICE + ["threads", None], ["direct"], "choice"),
        _p("DAggerCollector", "num_workers", _kw(collect, "num_workers"), COUNT, [1], "count"),
        _p("DAggerCollector.set_seed", "seed", lambda v: _collector().set_seed(v), SEED, [0], "seed"),
        _p("DAggerCollector.load_state_dict", "state", lambda v: _collector().load_state_dict(v), [5, {}, None], []),
    ]
    # --- the learner and its loss
    p += [
        _p("ImitationLearner", "policy", _kw(fitted, "policy"), [GlobalExpert(), 5, None], []),
        _p("ImitationLearner", "label_key", _kw(fitted, "label_key"), KEY + [("agents", "nope")], []),
        _p("ImitationLearner", "action_key", _kw(fitted, "action_key"), KEY + [("agents", "nope")], []),
        _p(
            "ImitationLearner",
            "obs_keys",
            lambda v: fitted(obs_keys=v, obs_key=None),
            ["history", [], [5]],
            [[("agents", "history")]],
        ),  # fmt: skip
        _p(
            "ImitationLearner",
            "obs_key",
            _kw(fitted, "obs_key"),
            KEY + [("agents", "observation")],
            [("agents", "history")],
        ),  # fmt: skip
        _p(
            "ImitationLearner", "lr", _kw(fitted, "lr"), [0, -1, 1.5, NAN, INF, "1e-3", None, True], [1e-4, 1.0], "lr"
        ),  # fmt: skip
        _p("ImitationLearner", "batch_size", _kw(fitted, "batch_size", capacity=10), COUNT + [11], [1, 10], "count"),
        _p(
            "ImitationLearner",
            "capacity",
            _kw(fitted, "capacity", batch_size=4),
            COUNT + [3],
            [4, 100],
            "count",
            ("batch_size",),
        ),  # fmt: skip
        _p("ImitationLearner", "device", _kw(fitted, "device"), ["gpu", 5, "cuda:9"], ["cpu"]),
        _p("ImitationLearner", "seed", _kw(fitted, "seed"), SEED, [0, 9], "seed"),
        _p("ImitationLearner", "fused", _kw(fitted, "fused"), FLAG + [None], [True, False]),
        _p("ImitationLearner", "loss", _kw(fitted, "loss"), ["huber", "mse", 5], [None, ImitationLoss("huber")]),
        _p(
            "ImitationLearner",
            "lr_schedule",
            _kw(fitted, "lr_schedule"),
            [5, "cosine", lambda k: NAN, lambda k: -1.0, lambda k: 1e9],
            [None, cosine_schedule(10)],
        ),  # fmt: skip
        _p("ImitationLearner", "hook", _kw(fitted, "hook"), FUNCTION, [None, lambda: None]),
        _p(
            "ImitationLearner.add",
            "batch",
            lambda v: _add(v),
            [5, None, TensorDict({}, []), with_nan(), TensorDict({"x": torch.zeros(3)}, [3])],
            [batch()],
        ),  # fmt: skip
        _p("ImitationLearner.add", "observe", lambda v: _add(batch(), observe=v), FLAG + [None], [True, False]),
        _p("ImitationLearner.update", "n_updates", lambda v: _update(v), COUNT + [-5, None], [1, 3], "count"),
        _p("ImitationLearner.update", "n_updates", lambda v: learner().update(v), [5, 1], [], names=("add",)),
        _p("ImitationLearner.load_state_dict", "state", lambda v: learner().load_state_dict(v), [5, {}, None], []),
        _p("ImitationLoss", "kind", lambda v: ImitationLoss(v), CHOICE + ["l1"], ["mse", "huber"], "choice"),
        _p("ImitationLoss", "delta", lambda v: ImitationLoss("huber", v), POSITIVE + [1e7], [0.5, 10.0], "positive"),
        _p(
            "ImitationLoss",
            "bounds",
            lambda v: ImitationLoss(bounds=v),
            [5, (1.0, 0.0), (NAN, 1.0), (1.0,)],
            [None, (-1.0, 1.0)],
        ),  # fmt: skip
        _p(
            "MemberUpdates",
            "learners",
            lambda v: MemberUpdates(v).update(2),
            [
                5,
                None,
                [],
                [5],
                [filled(), 5],
                (lambda one: [one, one])(filled()),
                [filled(), filled(batch_size=3)],
                [filled(), filled(policy=gnn(hidden=[5]))],
                [filled(), filled(loss=ImitationLoss("huber"))],
                [filled(), learner()],
            ],
            [[filled()], [filled(seed=0), filled(seed=1, lr=1e-4)]],
        ),  # fmt: skip
        _p(
            "MemberUpdates.update",
            "n_updates",
            lambda v: MemberUpdates([filled(), filled(seed=1)]).update(v),
            COUNT + [-5, None],
            [1, 30],
            "count",
        ),  # fmt: skip
        _p("cosine_schedule", "total_updates", lambda v: cosine_schedule(v)(0), COUNT, [1, 10], "count"),
        _p(
            "cosine_schedule",
            "final_fraction",
            lambda v: cosine_schedule(10, v)(9),
            PROBABILITY,
            [0.0, 0.5],
            "probability",
        ),  # fmt: skip
    ]
    # --- evaluation
    p += [
        _p(
            "evaluate",
            "controllers",
            _kw(evaluation, "controllers"),
            [{}, 5, {"g": 5}, {"g": gnn}, {1: GlobalExpert()}],
            [{"global_expert": GlobalExpert(), "gnn": gnn()}],
        ),  # fmt: skip
        _p("evaluate", "make_env", _kw(evaluation, "make_env"), [5, None, lambda a: 5, lambda a: env()], []),
        _p("evaluate", "steps", _kw(evaluation, "steps"), COUNT, [2, 8], "count"),
        _p("evaluate", "seed", _kw(evaluation, "seed"), SEED, [0, 3], "seed"),
        _p(
            "evaluate",
            "snapshot_steps",
            _kw(evaluation, "snapshot_steps"),
            [[-1], [100], 5, "0", [1.5]],
            [None, (), [0, 4]],
        ),  # fmt: skip
        _p("evaluate", "postproc_for", _kw(evaluation, "postproc_for"), FUNCTION, [None]),
        _p("evaluate", "hook", _kw(evaluation, "hook"), FUNCTION, [None, lambda: None]),
        _p("measure", "env", _kw(measured, "env"), [5, None, "env"], []),
        _p("measure", "policy", _kw(measured, "policy"), [5, None], [gnn()]),
        _p("measure", "steps", _kw(measured, "steps"), COUNT, [1, 4], "count"),
        _p("measure", "seed", _kw(measured, "seed"), SEED, [0], "seed"),
        _p("measure", "snapshot_steps", _kw(measured, "snapshot_steps"), [[-1], [100], 5], [None, [2]]),
        _p("measure", "postproc", _kw(measured, "postproc"), FUNCTION, [None]),
    ]
    # --- the archive: writer, recorder, reader, render, offline training
    p += [
        _p(
            "ArchiveWriter",
            "path",
            _kw(written, "path"),
            ["x.txt", 5, "", "/proc/flockrl-no-such/x.mcap", str(Path(tempfile.gettempdir()))],
            [scratch() / "w2.mcap"],
        ),
        _p("ArchiveWriter", "metadata", _kw(written, "metadata"), [5, "x", [1]], [None, {"a": 1}]),
        _p("ArchiveWriter", "config_yaml", _kw(written, "config_yaml"), [5, {"a": 1}], [None, "a: 1\n"]),
        _p("ArchiveWriter", "topics", _kw(written, "topics"), CHOICE + ["view"], ["all", "training"], "choice"),
        _p("ArchiveWriter", "every", _kw(written, "every"), COUNT, [1, 20], "count"),
        _p("ArchiveWriter", "view_hz", _kw(written, "view_hz"), [-1, NAN, INF, "50"], [0.0, 50.0]),
        _p("ArchiveWriter", "chunk_size", _kw(written, "chunk_size"), COUNT, [1024], "count"),
        _p("ArchiveWriter", "first_episode", _kw(written, "first_episode"), NATURAL, [0, 7], "natural"),
        _p("ArchiveWriter", "held", _kw(written, "held"), [5, {"dagger": "x"}, [1]], [None, {"dagger": 3}]),
        _p("Recorder", "writer", _kw(recorded, "writer"), [5, None, "w.mcap"], []),
        _p("Recorder", "scenario", _kw(recorded, "scenario"), [5, "random_flock", None], []),
        _p("Recorder", "source", _kw(recorded, "source"), [5, "", None], ["eval/gnn"]),
        _p("Recorder", "policy", _kw(recorded, "policy"), [5, ""], ["gnn"]),
        _p("Recorder", "label_key", _kw(recorded, "label_key"), KEY + [("agents", "nope")], []),
        _p("Recorder", "aggregation", _kw(recorded, "aggregation"), [3, None, "K=3"], []),
        _p("Recorder", "episode_steps", _kw(recorded, "episode_steps"), COUNT, [4], "count"),
        _p("Recorder", "expert_acts", _kw(recorded, "expert_acts"), FLAG, [None, True]),
        _p("Recorder.__call__", "batch", _kw(recorded, "batch"), [5, None, TensorDict({"x": torch.zeros(2)}, [2])], []),
        _p("iter_episodes", "path", lambda v: read(path=v), [5, None, "/tmp/flockrl-no-such.mcap", ""], []),
        _p("iter_episodes", "strict", lambda v: read(strict=v), FLAG + [None], [True, False]),
        _p("iter_episodes", "keys", lambda v: read(keys=v), ["history", [5], 5], [None]),
        _p("iter_episodes", "episodes", lambda v: read(episodes=v), [[-1], "3", [1.5], 5], [None, [0]]),
        _p("iter_episodes", "source", lambda v: read(source=v), [5, [5]], [None, "dagger"]),
        _p("iter_episodes", "scenario", lambda v: read(scenario=v), [5, [None]], [None, "random_flock"]),
        _p("iter_episodes", "time_range", lambda v: read(time_range=v), [(5, 1), 5, (1,), ("a", "b")], [None]),
        _p("iter_episodes", "foo", lambda v: read(foo=v), [1], []),
        _p("read_archive", "path", lambda v: read("read_archive", path=v), [5, None, "/tmp/flockrl-no-such.mcap"], []),
        _p("read_archive", "keys", lambda v: read("read_archive", keys=v), ["history", [5]], [None]),
        _p("read_archive", "strict", lambda v: read("read_archive", strict=v), FLAG + [None], [True]),
        _p(
            "load_into_buffer",
            "path",
            lambda v: read("load_into_buffer", path=v),
            [5, None, "/tmp/flockrl-no.mcap"],
            [],
        ),
        _p("load_into_buffer", "keys", lambda v: read("load_into_buffer", keys=v), ["history", [5]], [None]),
        _p("load_into_buffer", "strict", lambda v: read("load_into_buffer", strict=v), FLAG, [False]),
        _p("load_into_buffer", "buffer", lambda v: read("load_into_buffer", buffer=v), [5, None, [1]], []),
        _p("archive_info", "path", lambda v: _archive_info(v), [5, None, "/tmp/flockrl-no-such.mcap"], []),
        _p("validate_archive", "path", lambda v: _validate(v), [5, None], []),
        _p("render_episode", "episode", _kw(rendered, "episode"), [5, None, TensorDict({}, [])], []),
        _p("render_episode", "out", _kw(rendered, "out"), ["x.png", 5, "/proc/flockrl-no-such/x.gif", ""], []),
        _p("render_episode", "radius", _kw(rendered, "radius"), POSITIVE, [None, 1.0], "positive"),
        _p("render_episode", "every", _kw(rendered, "every"), COUNT, [1, 2], "count"),
        _p("render_episode", "fps", _kw(rendered, "fps"), POSITIVE, [10.0], "positive"),
        _p("render_episode", "title", _kw(rendered, "title"), [5, None], ["a flock"]),
        _p("render_episode", "links", _kw(rendered, "links"), FLAG, [None, False]),
        _p("render_episode", "size", _kw(rendered, "size"), POSITIVE, [2.0], "positive"),
        _p("render_episode", "dpi", _kw(rendered, "dpi"), COUNT, [50], "count"),
        _p("OfflineCollector", "path", _kw(offline, "path"), [5, None, "/tmp/flockrl-no-such.mcap"], []),
        _p("OfflineCollector", "aggregation", _kw(offline, "aggregation"), [3, None], []),
        _p("OfflineCollector", "label_key", _kw(offline, "label_key"), KEY, []),
        _p("OfflineCollector", "epochs", _kw(offline, "epochs"), COUNT, [1, 2], "count"),
        _p("OfflineCollector", "sources", _kw(offline, "sources"), [[], [5], 5], [None, ["dagger"]]),
    ]
    # --- PPO: the value network and the learner
    p += [
        _p("make_critic", "K", _kw(critic, "K"), [0, 65, 1.5, "3", True], [2], "count"),
        _p("make_critic", "n_agents", _kw(critic, "n_agents"), COUNT, [5], "count"),
        _p("make_critic", "critic", _kw(critic, "critic"), CHOICE, ["local", "global"], "choice"),
        _p("make_critic", "centralised", _kw(critic, "centralised"), FLAG, [False, True]),
        _p("make_critic", "hidden", _kw(critic, "hidden"), [[0], [-1], "64", 5, [1.5]], [[8], [4, 4]]),
        _p("make_critic", "activation", _kw(critic, "activation"), CHOICE, ["tanh", "relu"], "choice"),
        _p(
            "PPOMemberUpdates",
            "learners",
            lambda v: PPOMemberUpdates(v).update([ppo_batch().clone() for _ in v]),
            [
                5,
                None,
                [],
                [5],
                [ppo(), 5],
                (lambda one: [one, one])(ppo()),
                [ppo(), ppo(epochs=2)],
                [ppo(), ppo(minibatch_frames=3)],
                [ppo(), ppo(critic=critic(hidden=[5]))],
            ],
            [[ppo()], [ppo(seed=0), ppo(seed=1, lr=1e-3)]],
        ),  # fmt: skip
        _p(
            "PPOMemberUpdates.update",
            "batches",
            lambda v: PPOMemberUpdates([ppo(), ppo(seed=1)]).update(v),
            [5, None, [], [ppo_batch()], [ppo_batch(), 5], [ppo_batch(), ppo_batch()[:, :2]]],
            [[ppo_batch().clone(), ppo_batch().clone()]],
        ),  # fmt: skip
        _p("PPOLearner", "gnn", _kw(ppo_updated, "gnn"), [5, None, gnn()], []),
        _p("PPOLearner", "critic", _kw(ppo_updated, "critic"), [5, None, gnn()], []),
        _p("PPOLearner", "action_unit", _kw(ppo_updated, "action_unit"), POSITIVE + [1e7], [1.0, 10.0], "positive"),
        _p("PPOLearner", "init_sigma", _kw(ppo_updated, "init_sigma"), POSITIVE + [1e7], [0.5, 3.0], "positive"),
        _p("PPOLearner", "gamma", _kw(ppo_updated, "gamma"), PROBABILITY, [0.0, 0.99], "probability"),
        _p("PPOLearner", "lmbda", _kw(ppo_updated, "lmbda"), PROBABILITY, [0.0, 0.95], "probability"),
        _p("PPOLearner", "clip_epsilon", _kw(ppo_updated, "clip_epsilon"), [0, *PROBABILITY], [0.1, 1.0]),
        _p("PPOLearner", "entropy_coeff", _kw(ppo_updated, "entropy_coeff"), [-1.0, NAN, INF, 1e4, "0"], [0.0, 0.01]),
        _p("PPOLearner", "epochs", _kw(ppo_updated, "epochs"), COUNT + [10**5], [1, 2], "count"),
        _p("PPOLearner", "minibatch_frames", _kw(ppo_updated, "minibatch_frames"), COUNT, [1, 4], "count"),
        _p("PPOLearner", "lr", _kw(ppo_updated, "lr"), [0, -1, 1.5, NAN, INF, "1e-3", None, True], [1e-4], "lr"),
        _p("PPOLearner", "max_grad_norm", _kw(ppo_updated, "max_grad_norm"), POSITIVE, [0.5, 40.0], "positive"),
        _p("PPOLearner", "seed", _kw(ppo_updated, "seed"), SEED, [0, 9], "seed"),
    ]
    return p


def _set_beta(value):
    from flockrl import GlobalExpert, MixturePolicy

    made = MixturePolicy(GlobalExpert(), gnn(), action_key=("agents", "action"))
    made.set_beta(value)
    return made(env().reset())


def _collector():
    from flockrl import DAggerCollector, GlobalExpert

    return DAggerCollector(env(), GlobalExpert(), gnn(), episode_length=4)


def _add(value, observe=True):
    fit = learner()
    fit.add(value, observe=observe)
    return fit.update(1), fit.policy


def _update(n):
    fit = learner()
    fit.add(batch())
    return fit.update(n), fit.policy


def _archive_info(path):
    from flockrl.archive import archive_info

    return [info.episodes for info in archive_info(path)]


def _validate(path):
    from flockrl.archive import validate_archive

    return [result.episodes for result in validate_archive(path)]


@functools.cache
def params() -> list[Param]:
    return _params()


@dataclass
class Census:
    counts: dict[str, int] = field(default_factory=dict)
    odd: list[tuple[str, Any, Outcome]] = field(default_factory=list)


def census(valid: bool = False) -> tuple[Census, Census]:
    """Every listed bad value tried (and, with ``valid``, every good one): what each got."""
    bad, good = Census(), Census()
    for param in params():
        for value in param.invalid:
            outcome = attempt(param, value)
            bad.counts[outcome.kind] = bad.counts.get(outcome.kind, 0) + 1
            if outcome.kind != "named":
                bad.odd.append((param.label, value, outcome))
        for value in param.valid if valid else ():
            outcome = attempt(param, value)
            good.counts[outcome.kind] = good.counts.get(outcome.kind, 0) + 1
            if outcome.kind != "accepted":
                good.odd.append((param.label, value, outcome))
    return bad, good
