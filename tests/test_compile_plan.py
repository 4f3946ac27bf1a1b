"""The compile plan: an env's transition is compiled where the steps it saves pay for the compile
(this machine's record of earlier compiles, its inductor cache), and a run keeps its decisions."""

import json

import pytest
from torch._dynamo.utils import counters

from flockrl.app import rundir
from flockrl.app.machine.compile_plan import (
    CACHE_HIT_SHARE,
    COMPILED_SHARE,
    FRESH_COMPILE_S,
    CompilePlan,
    MachineRecord,
    graph_digest,
    pays,
)
from flockrl.sim.env import FlockingEnv
from tests.cli import run
from tests.test_resume import assert_same_run
from tests.tiny import tiny_preset


@pytest.fixture
def record(tmp_path):
    return MachineRecord(tmp_path / "compiles.json")


def noted(record, key="g", fresh_s=12.0, eager_s=1e-3, compiled_s=4e-4, threads=1):
    record.note(
        key, "B=8 N=100 K=3", compile_s=fresh_s, fresh=True, threads=threads, eager_s=eager_s, compiled_s=compiled_s
    )


@pytest.mark.fast
def test_compiling_pays_where_the_steps_saved_exceed_the_compile():
    assert pays(50_000, eager_s=1.4e-3, compiled_s=0.6e-3, compile_s=15.0)  # 40 s saved
    assert not pays(3_000, eager_s=1.4e-3, compiled_s=0.6e-3, compile_s=15.0)  # 2.4 s
    assert not pays(10**9, eager_s=1e-3, compiled_s=1e-3, compile_s=0.1)  # nothing saved per step
    assert not pays(10**9, eager_s=1e-3, compiled_s=2e-3, compile_s=0.0)  # a compiled step that is slower


@pytest.mark.fast
def test_a_short_run_stays_eager_and_a_long_one_compiles(record):
    plan = CompilePlan(True, record=record)
    short, long = plan.decide("g", 3_000, 1e-3, threads=1), plan.decide("g", 50_000, 1e-3, threads=1)
    assert not short["compile"] and long["compile"]
    assert long["compiled_step_s"] == pytest.approx(COMPILED_SHARE * 1e-3)  # estimated: nothing recorded
    assert long["compile_s"] == FRESH_COMPILE_S and long["cache"] == "fresh"
    assert long["why"].startswith("compiled: 50,000 steps x (1 ms eager - ")
    assert short["why"].startswith("eager: 3,000 steps") and "<=" in short["why"]


@pytest.mark.fast
def test_a_graph_compiled_before_costs_a_cache_hit(record):
    plan = CompilePlan(True, record=record)
    assert not plan.decide("g", 8_000, 1e-3, threads=1)["compile"]  # 4.4 s saved: not a fresh compile
    noted(record, fresh_s=12.0)
    hit = plan.decide("g", 8_000, 1e-3, threads=1)
    assert hit["compile"] and hit["cache"] == "hit"
    assert hit["compile_s"] == pytest.approx(CACHE_HIT_SHARE * 12.0) and hit["compiled_step_s"] == 4e-4
    record.note("g", "B=8 N=100 K=3", compile_s=5.0, fresh=False, threads=1, eager_s=1e-3, compiled_s=4e-4)
    measured = plan.decide("g", 8_000, 1e-3, threads=1)  # the measured cache hit: 4.8 s saved do not pay it
    assert measured["compile_s"] == 5.0 and not measured["compile"]
    # The inductor cache it went into is gone: a fresh compile again, at the recorded cost.
    data = json.loads(record.path.read_text())
    data["entries"]["g"]["inductor_cache"] = ["/nonexistent/torchinductor", None]
    record.path.write_text(json.dumps(data))
    gone = plan.decide("g", 8_000, 1e-3, threads=1)
    assert not gone["compile"] and gone["cache"] == "fresh" and gone["compile_s"] == 12.0


@pytest.mark.fast
def test_an_unrecorded_graph_takes_the_machines_figures(record):
    noted(record, key="other", fresh_s=30.0, eager_s=1e-3, compiled_s=8e-4)
    decision = CompilePlan(True, record=record).decide("g", 10_000, 2e-3, threads=1)
    assert decision["compiled_step_s"] == pytest.approx(1.6e-3) and decision["compile_s"] == 30.0
    assert not decision["compile"]  # 4 s saved against 30 s


@pytest.mark.fast
def test_the_record_round_trips_and_a_damaged_one_is_ignored(record, capsys):
    noted(record, threads=2)
    again = MachineRecord(record.path)
    entry = again.entry("g")
    assert entry["fresh_compile_s"] == 12.0 and entry["steps"]["2"] == {"eager_s": 1e-3, "compiled_s": 4e-4}
    assert again.compiled_share() == pytest.approx(0.4) and again.fresh_compile_s() == 12.0
    for damage in ["{not json", '{"format": 1, "entries": [1]}', '{"format": 1, "entries": {"g": 3}}', "[]"]:
        record.path.write_text(damage)
        assert record.entry("g") is None
        assert f"flockrl: warning: {record.path} is damaged" in capsys.readouterr().err
        assert not CompilePlan(True, record=record).decide("g", 100, 1e-3, threads=1)["compile"]
    noted(record)  # written anew
    assert MachineRecord(record.path).entry("g")["fresh_compile_s"] == 12.0


@pytest.mark.fast
def test_the_plan_keeps_its_decisions_and_never_compiles_when_off(record, capsys):
    env = FlockingEnv(num_envs=2, n_agents=10, seed=0)
    plan = CompilePlan(True, record=record)
    plan.apply(env, "training", flock_steps=40)
    assert not plan.decisions["training"]["compile"] and plan.decisions["training"]["graph"] == graph_digest(env)
    assert "flockrl: compile plan, training env (B=2 N=10 K=3): eager: 20 steps" in capsys.readouterr().out
    plan.decisions["training"]["compile"] = True  # as a run's manifest may say
    assert plan.apply(env, "training", flock_steps=40)._compiled_transition is not None
    assert capsys.readouterr().out == ""  # taken, not measured again
    assert CompilePlan(False, record=record).apply(env, "training", flock_steps=10**9)._compiled_transition is None


@pytest.mark.fast
def test_timing_an_env_leaves_its_flocks_as_they_were():
    env, twin = FlockingEnv(num_envs=2, n_agents=10, seed=5), FlockingEnv(num_envs=2, n_agents=10, seed=5)
    assert len(env.step_seconds(4)) == 4
    assert (env.reset()["privileged", "position"] == twin.reset()["privileged", "position"]).all()
    assert env.transitions == 0


def test_a_run_records_its_decisions_and_a_continued_run_takes_them(tmp_path):
    cache, out = {"FLOCKRL_CACHE_DIR": str(tmp_path / "cache")}, tmp_path / "run"
    args = tiny_preset("env.compile=true", "threads=1", f"hydra.run.dir={out}")
    first = run("flockrl-train", *args, env=cache)
    plan = rundir.compile_plan_of(out)
    assert sorted(plan) == ["final test K=1", "final test K=3", "quick evaluation", "training"]
    assert not any(decision["compile"] for decision in plan.values())  # 4 steps never pay
    assert "flockrl: compile plan, training env (B=1 N=5 K=3): eager: 4 steps x" in first.stdout
    # Continued: the decisions are the run's, taken from run.json (none measured again) ...
    second = run("flockrl-train", *args, "trainer.episodes=2", env=cache)
    assert "compile plan" not in second.stdout and rundir.compile_plan_of(out) == plan
    # ... a compiled one too: the continued run compiles its training env as the manifest says.
    rundir.write_compile_plan(out, {**plan, "training": {**plan["training"], "compile": True}})
    graphs = counters["stats"]["unique_graphs"]
    third = run("flockrl-train", *args, "trainer.episodes=3", env=cache)
    assert "compile plan" not in third.stdout and counters["stats"]["unique_graphs"] == graphs + 1


def test_a_continued_run_that_compiles_is_the_uninterrupted_one_bit_for_bit(tmp_path):
    cache, args = {"FLOCKRL_CACHE_DIR": str(tmp_path / "cache")}, tiny_preset("env.compile=true", "threads=1")
    # The quick evaluations' and the final test's graphs are not the training's (B = 2 and 3, not 1).
    args += ["trainer.eval_every=1", "trainer.eval_episodes=2", "eval.episodes=3", "eval.plots=false", "record=off"]
    run("flockrl-train", *args, f"hydra.run.dir={tmp_path / 'probe'}", env=cache)
    training = rundir.compile_plan_of(tmp_path / "probe")["training"]["graph"]

    def compiling_pays():  # a record where compiling pays for the training env alone (a compile then records the truth)
        record = MachineRecord(tmp_path / "cache" / "compiles.json")
        record.path.unlink(missing_ok=True)
        record.note(training, "B=1 N=5 K=3", compile_s=1e-9, fresh=True, threads=1, eager_s=1.0, compiled_s=1e-9)
        for other in ("a", "b"):  # the machine's figures for the others: a long compile that saves nothing
            record.note(other, "B=1 N=5 K=3", compile_s=1e3, fresh=True, threads=1, eager_s=1.0, compiled_s=1.0)

    uninterrupted, continued = tmp_path / "uninterrupted", tmp_path / "continued"
    compiling_pays()
    run("flockrl-train", *args, "trainer.episodes=3", f"hydra.run.dir={uninterrupted}", env=cache)
    compiling_pays()
    run("flockrl-train", *args, f"hydra.run.dir={continued}", env=cache)
    # Continued with the record as the compiles measured it (where compiling 3 tiny steps never pays):
    second = run("flockrl-train", *args, "trainer.episodes=3", f"hydra.run.dir={continued}", env=cache)
    assert "compile plan" not in second.stdout
    for directory in (uninterrupted, continued):
        assert rundir.compile_plan_of(directory)["training"]["compile"]
    assert_same_run(uninterrupted, continued)
