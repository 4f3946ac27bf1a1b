"""The Python API is as careful as the command line: a bad argument gets a ``BadInput`` naming
it, never a deep error, a silent NaN or an empty iteration; a good one is taken.

Property-based over the library's signatures, as tests/test_bad_input.py is over the config:
tests/api_inputs.py lists every argument of every public constructor and method with values it
must refuse and take; bad values beyond the listed ones are generated from each argument's kind.
The command line and the library read the same rules (flockrl/rules.py): the last test draws
values and checks that the config's dataclass and the library refuse exactly the same ones.
"""

from __future__ import annotations

import inspect
import math
import warnings
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from omegaconf import OmegaConf

from flockrl import options
from flockrl.errors import BadInput
from tests.api_inputs import attempt, params

ALLOWED = {v for name, values in vars(options).items() if name.isupper() for v in values}
WORDS = st.text(max_size=6).filter(lambda w: w not in ALLOWED)
NOT_FINITE = st.sampled_from([math.nan, math.inf, -math.inf])
GENERATED = {
    "count": st.integers(max_value=0) | st.floats(allow_nan=True) | WORDS | st.booleans(),
    "natural": st.integers(max_value=-1) | st.floats(allow_nan=True) | WORDS | st.booleans(),
    "positive": st.floats(max_value=0.0) | NOT_FINITE | WORDS | st.booleans(),
    "probability": st.floats(min_value=1.0, exclude_min=True) | st.floats(max_value=0.0, exclude_max=True) | NOT_FINITE,
    "lr": st.floats(min_value=1.0, exclude_min=True) | st.floats(max_value=0.0) | NOT_FINITE | WORDS,
    "seed": st.integers(max_value=-1) | st.integers(min_value=2**64) | st.floats() | WORDS,
    "choice": WORDS | st.integers(),
}
REFUSABLE = [p for p in params() if p.invalid]
RUNNABLE = [p for p in params() if p.valid]
QUIET = [HealthCheck.too_slow, HealthCheck.filter_too_much]


def bad_values(param) -> st.SearchStrategy:
    listed = st.sampled_from(param.invalid)
    if param.kind is None:
        return listed
    more = GENERATED[param.kind]
    if param.kind == "choice":  # None is a choice where it is valid
        more = more.filter(lambda v: v not in param.valid)
    return listed | more


def outcome(param, value):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return attempt(param, value)


@settings(max_examples=150, deadline=None, suppress_health_check=QUIET)
@given(data=st.data())
def test_a_bad_argument_gets_a_bad_input_that_names_it(data):
    param = data.draw(st.sampled_from(REFUSABLE), label="argument")
    value = data.draw(bad_values(param), label="value")
    got = outcome(param, value)
    assert got.kind == "named", f"{param.label} = {value!r}: {got.kind}: {got.detail}"


@settings(max_examples=60, deadline=None, suppress_health_check=QUIET)
@given(data=st.data())
def test_a_good_argument_is_taken_and_gives_finite_numbers(data):
    param = data.draw(st.sampled_from(RUNNABLE), label="argument")
    value = data.draw(st.sampled_from(param.valid), label="value")
    got = outcome(param, value)
    assert got.kind == "accepted", f"{param.label} = {value!r}: {got.kind}: {got.detail}"


#: Public names whose arguments have no bad values listed yet: the round-loop and flight entry points,
#: public since their docs (tests/test_docs.py) were written.
UNCHECKED = ("Algorithm", "DAgger", "PPO", "PolicyCollector", "export", "Flight")


def _public():
    """The public callables and, for each, the arguments a caller may give."""
    import flockrl
    from flockrl import archive
    from flockrl.archive.render import render_episode
    from flockrl.learn.evaluate import measure
    from flockrl.learn.imitation import cosine_schedule
    from flockrl.learn.imitation_loss import ImitationLoss
    from flockrl.learn.offline import OfflineCollector
    from flockrl.sim.scenario import make_scenario

    left_out = ("BadInput", "Scenario", *UNCHECKED)
    apis = {name: getattr(flockrl, name) for name in flockrl.__all__ if name not in left_out}
    apis |= {
        "ImitationLearner.add": flockrl.ImitationLearner.add,
        "ImitationLearner.update": flockrl.ImitationLearner.update,
        "MemberUpdates.update": flockrl.MemberUpdates.update,
        "PPOMemberUpdates.update": flockrl.PPOMemberUpdates.update,
        "MixturePolicy.set_beta": flockrl.MixturePolicy.set_beta,
        "BetaSchedule.value": flockrl.BetaSchedule.value,
        "ImitationLoss": ImitationLoss,
        "cosine_schedule": cosine_schedule,
        "measure": measure,
        "make_scenario": make_scenario,
        "ArchiveWriter": archive.ArchiveWriter,
        "Recorder": archive.Recorder,
        "iter_episodes": archive.iter_episodes,
        "read_archive": archive.read_archive,
        "load_into_buffer": archive.load_into_buffer,
        "archive_info": archive.archive_info,
        "validate_archive": archive.validate_archive,
        "render_episode": render_episode,
        "OfflineCollector": OfflineCollector,
    }
    for name, api in apis.items():
        signature = inspect.signature(api)
        yield (
            name,
            [
                p.name
                for p in signature.parameters.values()
                if p.name != "self" and p.kind not in (p.VAR_POSITIONAL, p.VAR_KEYWORD)
            ],
        )


def test_every_argument_of_the_public_api_has_its_bad_values_listed():
    listed = {(p.api, p.arg) for p in REFUSABLE}
    unlisted = [
        f"{name}({arg})"
        for name, args in _public()
        for arg in args
        if (name, arg) not in listed and not (name == "ScenarioConfig" and ("FlockingEnv", arg) in listed)
    ]  # the parameters every scenario has are listed once, through FlockingEnv
    assert not unlisted, unlisted


# ------------------------------------------------------- the config and the library agree
CONF = Path(__file__).parents[1] / "conf"


def _yaml(path: str) -> dict:
    """An option file's values (its defaults list left out)."""
    return {k: v for k, v in OmegaConf.to_container(OmegaConf.load(CONF / path)).items() if k != "defaults"}


def _refused(make) -> bool:
    try:
        make()
    except BadInput:
        return True
    return False


def _pairs():
    """(config dataclass, its values, option, library call of the same value)."""
    from flockrl import AggregationGNN, BetaSchedule
    from flockrl.app.config.schemas import DAggerConfig, GNNConfig, RecordConfig, TrainerConfig
    from flockrl.learn.imitation_loss import ImitationLoss
    from tests.api_inputs import env, learner, written

    trainer = _yaml("train.yaml")["trainer"]  # flockrl-train's own config holds the trainer
    gnn, dagger, record = _yaml("policy/gnn.yaml"), _yaml("collector/dagger.yaml"), _yaml("record/all.yaml")
    return [
        (TrainerConfig, trainer, "lr", lambda v: learner(lr=v)),
        (TrainerConfig, trainer, "huber_delta", lambda v: ImitationLoss("huber", v)),
        (TrainerConfig, trainer, "loss", lambda v: ImitationLoss(v)),
        (TrainerConfig, trainer, "batch_size", lambda v: learner(batch_size=v, capacity=trainer["buffer_capacity"])),
        (GNNConfig, gnn, "K", lambda v: AggregationGNN(K=v)),
        (GNNConfig, gnn, "hidden", lambda v: AggregationGNN(hidden=v)),
        (GNNConfig, gnn, "activation", lambda v: AggregationGNN(activation=v)),
        (DAggerConfig, dagger, "beta_start", lambda v: BetaSchedule(start=v, minimum=dagger["beta_min"])),
        (DAggerConfig, dagger, "beta_decay", lambda v: BetaSchedule(decay=v)),
        (DAggerConfig, dagger, "beta_min", lambda v: BetaSchedule(start=dagger["beta_start"], minimum=v)),
        (DAggerConfig, dagger, "num_envs", lambda v: env(num_envs=v)),
        (RecordConfig, record, "every", lambda v: written(every=v)),
        (RecordConfig, record, "topics", lambda v: written(topics=v)),
        (RecordConfig, record, "view_hz", lambda v: written(view_hz=v)),
    ]


VALUES = (
    st.integers(min_value=-3, max_value=70)
    | st.floats(min_value=-2, max_value=2)
    | st.floats(allow_nan=True)
    | st.sampled_from([*ALLOWED, "", "abc", None, True, [], [4], [0], [4, 4], [1.5]])
)


@settings(max_examples=120, deadline=None, suppress_health_check=QUIET)
@given(data=st.data())
def test_the_command_line_and_the_library_refuse_the_same_values(data):
    schema, values, option, library = data.draw(st.sampled_from(_pairs()), label="option")
    value = data.draw(VALUES, label="value")
    config = _refused(lambda: schema(**(values | {option: value})))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        api = _refused(lambda: library(value))
    assert config == api, f"{schema.__name__}.{option}={value!r}: config refuses {config}, library {api}"


@pytest.mark.parametrize("misuse", ["lr=inf", "update(5) before add", "update(-5)", "total_episodes=-1"])
def test_the_silent_misuses_of_the_issue_are_refused(misuse):
    from tests.api_inputs import collect, fitted, learner

    run = {
        "lr=inf": lambda: fitted(lr=math.inf),
        "update(5) before add": lambda: learner().update(5),
        "update(-5)": lambda: learner().update(-5),
        "total_episodes=-1": lambda: collect(total_episodes=-1),
    }[misuse]
    with pytest.raises(BadInput):
        run()
