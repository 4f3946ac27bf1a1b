"""Bad input gets one clear line naming the option, never a traceback, a silent no-op or a NaN.

Property-based over the config schema (tests/bad_inputs.py lists every option): a bad value
gets exit 2 and ``flockrl: error:`` naming the option (or Hydra's message, for a wrong type or
key); a good one runs a tiny job. The apps run in this process; a few run as console scripts.
"""

import json
import math
import tempfile
from pathlib import Path

import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from flockrl.app import rundir
from flockrl.app.results.final_test import strict
from flockrl.archive import ArchiveWriter, Recorder
from flockrl.errors import BadInput
from flockrl.keys import EXPERT_ACTION, Aggregation
from flockrl.learn.experts import GlobalExpert
from flockrl.sim.env import FlockingEnv
from tests.bad_inputs import COUNTS, NATURALS, OPTIONS, POSITIVE, TINY, run_app, try_value
from tests.cli import run

PROBABILITIES = {"comms.loss", "collector.beta_start", "collector.beta_min"}
WORDS = st.from_regex(r"[a-z]{1,8}", fullmatch=True).filter(lambda w: w not in ("true", "false", "null", "nan", "inf"))


def generated(opt) -> st.SearchStrategy[str] | None:
    """Bad values beyond the listed ones, for the options whose kind says what is bad."""
    if opt.invalid[: len(COUNTS)] == COUNTS:  # integers >= 1
        return st.integers(max_value=0).map(str) | WORDS
    if opt.invalid[: len(NATURALS)] == NATURALS:  # integers >= 0
        return st.integers(max_value=-1).map(str) | WORDS
    if opt.invalid[: len(POSITIVE)] == POSITIVE:  # finite numbers > 0
        return st.floats(max_value=0.0).map(repr) | WORDS
    if opt.key in PROBABILITIES:
        return st.floats(min_value=1.0, exclude_min=True).map(repr) | st.floats(max_value=-1e-9).map(repr)
    return None


def bad_values(opt) -> st.SearchStrategy[str]:
    listed = st.sampled_from(opt.invalid)
    more = generated(opt)
    return listed if more is None else listed | more


@pytest.fixture
def archive(tiny_run):
    return tiny_run / "archive.mcap"


def scratch() -> Path:
    return Path(tempfile.mkdtemp(prefix="flockrl-bad-input-"))


REFUSABLE = [o for o in OPTIONS if o.invalid]
RUNNABLE = [o for o in OPTIONS if o.valid]
QUIET = [HealthCheck.function_scoped_fixture, HealthCheck.too_slow]  # each example is an app run


@settings(max_examples=60, deadline=None, suppress_health_check=QUIET)
@given(data=st.data())
def test_a_bad_value_gets_one_clear_error_naming_the_option(archive, data):
    opt = data.draw(st.sampled_from(REFUSABLE), label="option")
    value = data.draw(bad_values(opt), label="value")
    outcome = try_value(opt, value, scratch(), archive)
    assert outcome.named((opt.key, *opt.names)), (
        f"{opt.app} {opt.override(value)}: {outcome.kind(opt.names)}\n{outcome}"
    )


@settings(max_examples=20, deadline=None, suppress_health_check=QUIET)
@given(data=st.data())
def test_a_good_value_runs_a_tiny_job_with_strict_json_results(archive, data):
    opt = data.draw(st.sampled_from(RUNNABLE), label="option")
    value = data.draw(st.sampled_from(opt.valid), label="value")
    out = scratch()
    outcome = try_value(opt, value, out, archive)
    assert outcome.code == 0, f"{opt.app} {opt.override(value)}:\n{outcome.stderr[-2000:]}"
    result = {"flockrl-export": "export.json", "flockrl-fly": rundir.FLIGHT}.get(opt.app, rundir.RESULTS)
    json.loads((out / result).read_text(), parse_constant=pytest.fail)  # no NaN, no Infinity


@pytest.mark.slow
def test_every_listed_value(archive):
    """The broad sweep (also benchmarks/bad_input_census.py): every bad value refused, every good one run."""
    wrong = []
    for opt in OPTIONS:
        for value in opt.invalid:
            outcome = try_value(opt, value, scratch(), archive)
            if not outcome.named((opt.key, *opt.names)):
                wrong.append((opt.override(value), outcome.kind((opt.key, *opt.names))))
        for value in opt.valid:
            if try_value(opt, value, scratch(), archive).code != 0:
                wrong.append((opt.override(value), "refused"))
    assert not wrong


@pytest.mark.parametrize(
    "override,line",
    [
        ("scenario.dt=1e30", "flockrl: error: scenario.dt=1e+30 is not allowed: expected a time step in (0, 10] s"),
        ("+foo=1", "flockrl: error: foo=1 is not allowed: there is no option foo (flockrl-train --help lists them)"),
        ("trainer.lr=abc", "Value 'abc' of type 'str' could not be converted to Float"),
    ],
)
def test_the_console_script_exits_2_with_one_line(override, line, tmp_path):
    # A process: the console script's own exit status and all it prints, to its end.
    proc = run("flockrl-train", *TINY, override, f"hydra.run.dir={tmp_path}", ok=False, process=True)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert line in proc.stderr
    if line.startswith("flockrl: error:"):
        assert proc.stderr.strip() == line


# ------------------------------------------------------------------ numbers that go bad
def test_coincident_agents_at_reset_are_named_not_passed_on_as_nan():
    env = FlockingEnv(n_agents=6, num_envs=2, max_steps=5, seed=0)
    td = env.reset()
    td["privileged", "position"][1, 4] = td["privileged", "position"][1, 2]
    with pytest.raises(BadInput, match=r"agents 2 and 4 of flock 1 are at the same position .* at reset"):
        env.reset(td, set_state=True)


def test_an_overflowing_state_names_the_settings_to_lower():
    env = FlockingEnv(n_agents=6, num_envs=1, max_steps=5, seed=0, dt=10.0, u_max=1e6)
    td = env.reset()
    td["privileged", "velocity"] = torch.full_like(td["privileged", "velocity"], 1e37)
    td["privileged", "velocity"][0, 0] = -1e37
    td = env.reset(td, set_state=True)
    td["agents", "action"] = torch.zeros(1, 6, 2)
    expected = r"at step 1, the flocks' state overflowed float32; lower scenario.dt=10.0, scenario.u_max=1000000.0"
    with pytest.raises(BadInput, match=expected):
        env.step(td)


def test_nothing_non_finite_enters_the_replay_buffer(tmp_path):
    env = FlockingEnv(n_agents=5, num_envs=1, max_steps=4, aggregation=Aggregation(K=3), seed=0)
    batch = env.rollout(4, GlobalExpert())  # [1, 4]
    batch["agents", "history"][0, 2, 1, 0, 0] = math.nan  # an archive that holds a NaN
    with ArchiveWriter(tmp_path / "nan.mcap") as writer:
        Recorder(
            writer,
            env.scenario,
            source="dagger",
            policy="global_expert",
            label_key=EXPERT_ACTION,
            aggregation=Aggregation(K=3),
            episode_steps=4,
            expert_acts=True,
        )(batch)
    outcome = run_app(
        "flockrl-train", [*TINY, "collector=offline", f"archive={tmp_path / 'nan.mcap'}"], tmp_path / "run"
    )
    assert outcome.code == 2 and "holds non-finite 'history' values (archive=" in outcome.stderr
    assert "nothing non-finite may enter the replay buffer" in outcome.stderr


def test_results_are_strict_json():
    summary = {"cost": 1.5, "curve": [0.5, math.nan, math.inf], "nested": {"x": -math.inf}}
    assert json.dumps(strict(summary), allow_nan=False) == (
        '{"cost": 1.5, "curve": [0.5, null, null], "nested": {"x": null}}'
    )
