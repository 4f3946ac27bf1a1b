"""A result keeps the protocol it claims: flockrl-eval of a checkpoint repeats the checkpoint's own
test unless told otherwise, results.json records both protocols, and flockrl-report states the
protocol of a table and refuses to mix two."""

import json

import pytest

from flockrl.app.results import protocol
from tests.cli import run

#: A run of the original code's protocol (1000-step episodes), small in everything else.
REFERENCE = [
    "experiment=reference",
    "env.compile=false",
    "threads=1",
    "record=off",
    "scenario.n_agents=12",
    "trainer.episodes=2",
    "collector.num_envs=2",
    "trainer.updates_per_episode=2",
    "trainer.eval_every=2",
    "trainer.eval_episodes=1",
    "eval.episodes=2",
    "eval.plots=false",
    "eval.validation_episodes=2",
]


@pytest.fixture(scope="module")
def reference_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("reference")
    run("flockrl-train", *REFERENCE, f"hydra.run.dir={out}")
    return out


def _results(directory):
    return json.loads((directory / "results.json").read_text())


def test_a_checkpoint_is_evaluated_under_its_own_protocol(reference_run, tmp_path):
    proc = run(
        "flockrl-eval", f"checkpoint={reference_run}", "env.compile=false", "threads=1", f"hydra.run.dir={tmp_path}"
    )
    trained, evaluated = _results(reference_run), _results(tmp_path)
    assert evaluated["eval"] == {"episodes": 2, "steps": 1000, "seed": 1234}  # no override: the checkpoint's
    assert evaluated["scenario"] == trained["scenario"] and evaluated["scenario"]["max_steps"] == 1000
    # The same test as the training run's final evaluation, to the bit (threads=1).
    for name, result in trained["controllers"].items():
        assert evaluated["controllers"][name]["costs"] == result["costs"], name
    assert (
        evaluated["validation"]["controllers"]["gnn"]["costs"] == trained["validation"]["controllers"]["gnn"]["costs"]
    )
    assert evaluated["training"]["scenario"]["max_steps"] == 1000
    assert evaluated["training"]["checkpoint"].endswith("checkpoint.pt")
    assert trained["training"]["test"] == {"episodes": 2, "seed": 1234, "steps": None, "scenario": {}}
    assert "the protocol it was trained under" in proc.stdout and "not the protocol" not in proc.stdout


def test_an_override_changes_only_what_it_names(reference_run, tmp_path):
    proc = run(
        "flockrl-eval",
        f"checkpoint={reference_run}",
        "env.compile=false",
        "threads=1",
        "scenario.n_agents=14",
        "eval.baselines=[]",
        f"hydra.run.dir={tmp_path}",
    )
    trained, evaluated = _results(reference_run), _results(tmp_path)
    assert evaluated["scenario"] == {**trained["scenario"], "n_agents": 14}
    assert evaluated["eval"] == trained["eval"] and evaluated["comms"] == trained["comms"]
    assert list(evaluated["controllers"]) == ["gnn"]
    assert "not the protocol it was trained under: scenario.n_agents=14, trained on 12" in proc.stdout
    # A shorter test says so, in one line.
    short = tmp_path / "short"
    proc = run(
        "flockrl-eval",
        f"checkpoint={reference_run}",
        "env.compile=false",
        "scenario.max_steps=200",
        "eval.validation_episodes=0",
        f"hydra.run.dir={short}",
    )
    assert _results(short)["eval"]["steps"] == 200 and "validation" not in _results(short)
    lines = [line for line in proc.stdout.splitlines() if line.startswith("flockrl: evaluating")]
    assert len(lines) == 1 and "episodes of 200 steps, trained on 1000" in lines[0]


def test_another_scenario_or_radio_comes_with_its_own_defaults():
    trained = {
        "scenario": {"name": "random_flock", "n_agents": 20, "max_steps": 1000, "v_init": 3.0},
        "comms": {"name": "lossy", "loss": 0.3, "delay": 0},
        "expert": {"name": "local_expert"},
        "policy": {"name": "gnn", "K": 4, "hidden": [64]},
        "eval": {"episodes": 5, "seed": 9, "steps": None, "scenario": {"v_init": 1.0, "n_agents": 30}},
    }
    composed = {
        "scenario": {"name": "random_flock", "n_agents": 100, "max_steps": 200, "v_init": 3.0},
        "comms": {"name": "lossy", "loss": 0.5, "delay": 0},
        "expert": {"name": "global_expert"},
        "policy": {"name": "gnn", "K": 3, "hidden": [32, 32]},
        "eval": {"episodes": 20, "seed": 1234, "steps": None, "scenario": {}},
    }
    asked = protocol.asked(composed, {**composed, "comms": {"name": "ideal", "loss": 0.0, "delay": 0}}, ["comms"])
    updates = protocol.from_checkpoint(composed, trained, asked | {"scenario.n_agents"})
    assert updates["scenario"] == {"max_steps": 1000, "v_init": 3.0}  # n_agents was asked
    assert updates["comms"] == {"delay": 0}  # the asked loss stays
    assert updates["expert"] == {"name": "local_expert"} and updates["policy"] == {"K": 4, "hidden": [64]}
    # The checkpoint's test-only change of an asked parameter gives way to the command line's.
    assert updates["eval"] == {"episodes": 5, "seed": 9, "steps": None, "scenario": {"v_init": 1.0}}
    # Another scenario: its own defaults, and none of the checkpoint's test-only changes.
    other = {**composed, "scenario": {"name": "leaders", "n_agents": 100, "max_steps": 200}}
    updates = protocol.from_checkpoint(other, trained, {"scenario"})
    assert "scenario" not in updates and "scenario" not in updates["eval"] and "steps" not in updates["eval"]


def _job(root, name, overrides, steps, n_agents=100, cost=10.0, config=None):
    job = root / name
    (job / ".hydra").mkdir(parents=True)
    (job / ".hydra" / "overrides.yaml").write_text("".join(f"- {o}\n" for o in overrides))
    if config is not None:
        (job / ".hydra" / "config.yaml").write_text(json.dumps(config))
    scenario = {"name": "random_flock", "n_agents": n_agents, "radius": 1.0, "max_steps": steps}
    results = {
        "scenario": scenario,
        "eval": {"episodes": 20, "steps": steps, "seed": 1234},
        "comms": {"name": "ideal", "loss": 0.0},
        "training": {"scenario": {**scenario, "max_steps": 1000}},
        "controllers": {"gnn": {"cost_mean": cost, "cost_std": 1.0}},
        "train_seconds": 5.0,
    }
    (job / "results.json").write_text(json.dumps(results))


def test_report_states_the_protocol_and_refuses_to_mix_two(tmp_path):
    one = tmp_path / "one"
    _job(one, "0", ["policy.K=3"], 1000, cost=20.0)
    _job(one, "1", ["policy.K=4"], 1000, cost=21.0)
    run("flockrl-report", str(one))
    first = (one / "report.md").read_text().splitlines()[0]
    assert first == (
        "Protocol (read from the runs' results.json): test: 20 flocks of eval.seed=1234, episodes of 1000 steps; "
        "scenario random_flock, N = 100, R = 1.0; comms ideal; trained on episodes of 1000 steps."
    )
    # What the sweep varies may vary: N here.
    swept = tmp_path / "swept"
    _job(swept, "0", ["scenario.n_agents=50"], 1000, n_agents=50)
    _job(swept, "1", ["scenario.n_agents=100"], 1000, n_agents=100)
    run("flockrl-report", str(swept))
    assert "N = swept" in (swept / "report.md").read_text()
    # Two test lengths under one label: refused, naming the field and where each value is.
    mixed = tmp_path / "mixed"
    _job(mixed, "0", ["policy.K=3"], 1000)
    _job(mixed, "1", ["policy.K=4"], 200)
    proc = run("flockrl-report", str(mixed), ok=False)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert "not measured under one protocol: eval.steps is 1000 in 0; 200 in 1" in proc.stderr
    assert not (mixed / "report.md").exists()


def test_report_gives_the_default_a_row_ran_with(tmp_path):
    """A row that leaves a swept key at its default names the value its resolved config used."""
    _job(tmp_path, "0", [], 1000, cost=20.0, config={"policy": {"K": 3, "hidden": [128]}})
    _job(tmp_path, "1", ["policy.K=4"], 1000, cost=21.0, config={"policy": {"K": 4, "hidden": [128]}})
    run("flockrl-report", str(tmp_path), "--no-figure")
    rows = [line for line in (tmp_path / "report.md").read_text().splitlines() if line.startswith("| 3 ")]
    assert rows == ["| 3 | 20 ± 1 | 5 |"]


def test_differences_name_each_changed_radio_option():
    scenario = {"name": "random_flock", "n_agents": 100, "radius": 1.0, "max_steps": 1000}
    summary = {
        "scenario": scenario,
        "eval": {"episodes": 20, "seed": 1234, "steps": 1000},
        "comms": {"name": "ideal", "loss": 0.0, "message_dtype": "float16"},
        # A run of an older flockrl recorded no message_dtype: it flew float32.
        "training": {"scenario": scenario, "comms": {"name": "ideal", "loss": 0.0}},
    }
    assert protocol.differences(summary) == ["comms.message_dtype='float16', trained on 'float32'"]
    summary["comms"] = {"name": "lossy", "loss": 0.3, "message_dtype": "float32"}
    assert protocol.differences(summary) == ["comms=lossy, trained on ideal", "comms.loss=0.3, trained on 0.0"]
