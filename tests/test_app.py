"""The Hydra apps as a user runs them: flockrl-train, flockrl-eval, multirun and flockrl-report."""

import json
from pathlib import Path

import pytest
import torch

from flockrl.keys import Aggregation
from flockrl.learn.policy import AggregationGNN
from flockrl.sim.env import FlockingEnv
from tests.cli import run
from tests.tiny import tiny_preset

TINY = tiny_preset(
    "trainer.episodes=4",
    "collector.num_envs=2",
    "scenario.n_agents=20",
    "scenario.max_steps=20",
    "trainer.updates_per_episode=5",
    "trainer.eval_every=2",
    "trainer.eval_episodes=2",
    "eval.episodes=3",
)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    out = tmp_path_factory.mktemp("train")
    run("flockrl-train", *TINY, f"hydra.run.dir={out}")
    return out


def test_train_writes_checkpoint_metrics_results_and_plots(trained):
    rows = [json.loads(line) for line in (trained / "metrics.jsonl").read_text().splitlines()]
    assert [r["episode"] for r in rows] == [2, 4]
    assert rows[0]["beta"] == pytest.approx((0.993 + 0.993**2) / 2, rel=1e-5)
    assert all(r["loss"] > 0 and "eval_cost" in r for r in rows)
    results = json.loads((trained / "results.json").read_text())
    assert set(results["controllers"]) == {"gnn", "local_expert", "global_expert"}
    assert results["eval"] == {"episodes": 3, "steps": 20, "seed": 1234}
    assert len(results["controllers"]["gnn"]["costs"]) == 3
    assert len(results["controllers"]["gnn"]["velocity_difference_mean"]) == 21
    for png in ("costs.png", "curves.png", "snapshots.png"):
        assert (trained / "plots" / png).stat().st_size > 10_000
    ckpt = torch.load(trained / "checkpoint.pt", weights_only=True)
    assert ckpt["policy"]["arch"] == {"K": 3, "shift": "mean", "hidden": [32, 32], "activation": "tanh"}
    assert ckpt["config"]["scenario"]["n_agents"] == 20 and ckpt["episode"] == 4


def test_eval_a_checkpoint_elsewhere_on_the_same_flocks(trained, tmp_path):
    run(
        "flockrl-eval",
        f"checkpoint={trained / 'checkpoint.pt'}",
        "env.compile=false",
        "scenario.n_agents=30",
        "scenario.v_init=2",
        "eval.episodes=2",
        "scenario.max_steps=10",
        f"hydra.run.dir={tmp_path}",
    )
    results = json.loads((tmp_path / "results.json").read_text())
    assert results["scenario"]["n_agents"] == 30 and results["policy"]["K"] == 3
    # An expert evaluated alone sees the very flocks it saw beside the policy.
    alone = tmp_path / "alone"
    run(
        "flockrl-eval",
        "policy=local_expert",
        "eval.baselines=[]",
        "env.compile=false",
        "scenario.n_agents=30",
        "scenario.v_init=2",
        "eval.episodes=2",
        "scenario.max_steps=10",
        f"hydra.run.dir={alone}",
    )
    again = json.loads((alone / "results.json").read_text())["controllers"]
    assert list(again) == ["local_expert"]
    assert again["local_expert"]["costs"] == results["controllers"]["local_expert"]["costs"]


@pytest.mark.parametrize("scenario", ["leaders", "grid_radial", "quadrotor_lite"])
def test_transfer_to_other_scenarios(trained, tmp_path, scenario):
    run(
        "flockrl-eval",
        f"checkpoint={trained / 'checkpoint.pt'}",
        f"scenario={scenario}",
        "scenario.n_agents=20",
        "scenario.max_steps=10",
        "eval.episodes=2",
        "env.compile=false",
        f"hydra.run.dir={tmp_path}",
    )
    results = json.loads((tmp_path / "results.json").read_text())
    assert results["scenario"]["name"] == scenario
    assert all(r["cost_mean"] > 0 for r in results["controllers"].values())


def test_eval_under_a_faulty_channel_and_a_test_only_scenario_change(trained, tmp_path):
    args = [
        f"checkpoint={trained / 'checkpoint.pt'}",
        "env.compile=false",
        "scenario.n_agents=20",
        "eval.episodes=2",
        "scenario.max_steps=15",
        "record.enabled=false",
    ]
    run("flockrl-eval", *args, f"hydra.run.dir={tmp_path / 'ideal'}")
    run(
        "flockrl-eval",
        *args,
        "comms=lossy",
        "comms.loss=0.5",
        "+eval.scenario.v_init=1.0",
        f"hydra.run.dir={tmp_path / 'lossy'}",
    )
    ideal = json.loads((tmp_path / "ideal" / "results.json").read_text())
    lossy = json.loads((tmp_path / "lossy" / "results.json").read_text())
    assert lossy["comms"]["loss"] == 0.5 and lossy["scenario"]["v_init"] == 1.0 and ideal["scenario"]["v_init"] == 3.0
    assert lossy["bytes_per_packet"] == 64  # K = 3: position, velocity and two slots of six features
    for name in ("gnn", "local_expert"):
        assert lossy["controllers"][name]["costs"] != ideal["controllers"][name]["costs"]


def test_resume_continues_from_the_checkpoint(trained, tmp_path):
    run(
        "flockrl-train",
        *TINY,
        "trainer.episodes=6",
        f"trainer.resume={trained / 'checkpoint.pt'}",
        f"hydra.run.dir={tmp_path}",
    )
    rows = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert [r["episode"] for r in rows] == [6]
    assert rows[0]["buffer_steps"] == 6 * 20  # the buffer came back with the checkpoint
    assert rows[0]["beta"] == pytest.approx((0.993**5 + 0.993**6) / 2, rel=1e-5)


def test_multirun_and_report(tmp_path):
    run("flockrl-train", "-m", "policy.K=1,2", *TINY, f"hydra.sweep.dir={tmp_path}")
    proc = run("flockrl-report", str(tmp_path))
    assert "| policy.K | gnn cost | local_expert cost | global_expert cost | train s |" in proc.stdout
    csv = (tmp_path / "report.csv").read_text().splitlines()
    assert len(csv) == 3 and csv[1].startswith("1,") and csv[2].startswith("2,")
    assert (tmp_path / "report.png").stat().st_size > 10_000


def test_reproduce_runs_an_experiment_with_overrides_and_writes_the_summary(tmp_path):
    # The trainer.* and collector.* overrides reach the trainings, not the evaluation (it refuses them).
    tiny = tiny_preset("scenario.n_agents=20", "trainer.episodes=2", "collector.num_envs=2")  # one round of 4 steps
    run("flockrl-reproduce", "baseline", "comms_loss", "--launcher", "", *tiny, "policy.K=1,2", cwd=tmp_path)
    root = tmp_path / "outputs" / "experiments"
    assert len(list((root / "baseline").glob("*/results.json"))) == 2
    assert len(list((root / "comms_loss").glob("*/results.json"))) == 8  # K = 1, 2 x 4 loss rates
    timings = json.loads((root / "timings.json").read_text())
    assert "scenario.n_agents=20" in timings["baseline"]["command"] and timings["baseline"]["seconds"] > 0
    summary = (root / "summary.md").read_text()
    assert "## Baseline" in summary and "| policy.K |" in summary and "scenario.n_agents=20" in summary
    assert (root / "baseline" / "report.png").is_file()


def test_report_of_a_two_parameter_sweep_reads_like_the_figure(tmp_path):
    # 12 jobs, so that the job directories sort 0, 1, 10, 11, 2, ... as strings
    for job, (k, v) in enumerate((k, v) for k in (1, 2, 3) for v in (0.5, 1.5, 2.5, 4.5)):
        (tmp_path / str(job) / ".hydra").mkdir(parents=True)
        (tmp_path / str(job) / ".hydra" / "overrides.yaml").write_text(f"- policy.K={k}\n- scenario.v_init={v}\n")
        controllers = {
            "gnn": {"cost_mean": 10.0 * v + k, "cost_std": 1.0},
            "local_expert": {"cost_mean": 100.0 * v, "cost_std": 5.0},
            "global_expert": {"cost_mean": v, "cost_std": 0.5},
        }
        (tmp_path / str(job) / "results.json").write_text(json.dumps({"controllers": controllers}))
    run("flockrl-report", str(tmp_path), "--x", "scenario.v_init")
    lines = (tmp_path / "report.md").read_text().splitlines()[2:]  # after the protocol's line
    assert lines[0] == "| scenario.v_init | GNN K=1 | GNN K=2 | GNN K=3 | global expert | local expert |"
    assert lines[2] == "| 0.5 | 6 ± 1 | 7 ± 1 | 8 ± 1 | 0.5 ± 0.5 | 50 ± 5 |"
    assert lines[5] == "| 4.5 | 46 ± 1 | 47 ± 1 | 48 ± 1 | 4.5 ± 0.5 | 450 ± 5 |"
    long_rows = [line.split(" | ")[:2] for line in lines[9:]]  # every job, in parameter order
    assert long_rows == [[f"| {k}", str(v)] for k in (1, 2, 3) for v in (0.5, 1.5, 2.5, 4.5)]


def test_checkpoint_directory_picks_the_run_with_the_asked_k(tmp_path):
    sweep = tmp_path / "sweep"
    run("flockrl-train", "-m", "policy.K=1,2", *TINY, "record.enabled=false", f"hydra.sweep.dir={sweep}")
    out = tmp_path / "eval"
    run(
        "flockrl-eval",
        f"checkpoint={sweep}",
        "policy.K=2",
        "env.compile=false",
        "scenario.n_agents=20",
        "eval.episodes=2",
        "scenario.max_steps=10",
        "record.enabled=false",
        f"hydra.run.dir={out}",
    )
    assert json.loads((out / "results.json").read_text())["policy"]["K"] == 2
    p = run("flockrl-eval", f"checkpoint={sweep}", "env.compile=false", ok=False)
    assert p.returncode == 2 and "is a directory with 2 checkpoints matching no policy key" in p.stderr
    assert "'K': 1" in p.stderr and "'K': 2" in p.stderr


def test_bad_input_gets_clear_errors(trained, tmp_path):
    p = run("flockrl-train", "policy=foo", ok=False)
    assert p.returncode != 0 and "Could not find 'policy/foo'" in p.stderr and "gnn" in p.stderr
    p = run("flockrl-train", "trainer.bogus=1", ok=False)
    assert p.returncode != 0 and "bogus" in p.stderr
    p = run("flockrl-eval", f"checkpoint={trained / 'checkpoint.pt'}", "policy.K=4", "env.compile=false", ok=False)
    assert p.returncode == 2 and "trained with policy.K=3 but policy.K=4 was asked" in p.stderr
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes((trained / "checkpoint.pt").read_bytes()[:500])
    p = run("flockrl-eval", f"checkpoint={corrupt}", "env.compile=false", ok=False)
    assert p.returncode == 2 and "corrupt.pt is damaged (its zip layout does not read" in p.stderr
    p = run("flockrl-eval", "env.compile=false", ok=False)
    assert p.returncode == 2 and "policy=gnn needs checkpoint=PATH" in p.stderr
    p = run("flockrl-train", "policy=global_expert", "env.compile=false", ok=False)
    assert p.returncode == 2 and "has nothing to train" in p.stderr
    assert "Traceback" not in p.stderr


def test_policy_refuses_a_history_of_another_length():
    env = FlockingEnv(n_agents=10, aggregation=Aggregation(K=4), seed=0)
    with pytest.raises(
        ValueError, match=r"built for K=3 but the history .* \(K=4\): build the env with aggregation=policy.aggregation"
    ):
        AggregationGNN(K=3)(env.reset())


@pytest.mark.parametrize(
    "preset", sorted(path.stem for path in (Path(__file__).parents[1] / "conf/experiment").glob("*.yaml"))
)
def test_every_experiment_preset_composes_into_a_valid_config(preset):
    """Each preset, for the app it is run with, gives a config whose checks pass."""
    from hydra import initialize_config_module
    from omegaconf import OmegaConf

    from flockrl.app.config.command_line import compose_app
    from flockrl.app.config.config_store import register_configs
    from flockrl.app.results.reproduce import EXPERIMENTS

    app = next((e.app for e in EXPERIMENTS if e.name == preset), "flockrl-train")
    register_configs()
    with initialize_config_module("flockrl_conf", version_base="1.3"):
        cfg = compose_app("train" if app == "flockrl-train" else "eval", [f"experiment={preset}"])
    config = OmegaConf.to_object(cfg)  # the schemas' checks: a bad preset raises BadInput here
    if preset.startswith("best"):  # the recipes RESULTS.md reports
        steps = 1000 if preset.startswith("best_reference") else 200
        assert (config.policy.hidden, config.trainer.lr_schedule, config.scenario.max_steps) == ([128], "cosine", steps)
