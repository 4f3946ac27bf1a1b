"""The apps as Hydra apps: their --help, fast config reading (the plugin schema cache), their
names in the logs, and experiment tracking (logger=csv|tensorboard|wandb)."""

import json
import re
import struct
import textwrap

import pytest

from flockrl.app.config.command_line import reads_config_only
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
    "eval.plots=false",
    "record=off",
)
EXPERT_EVAL = [
    "policy=global_expert",
    "eval.baselines=[local_expert]",
    "env.compile=false",
    "eval.episodes=2",
    "scenario.max_steps=10",
    "scenario.n_agents=10",
    "eval.plots=false",
    "record=off",
]

PROBE = '''
import os
from dataclasses import dataclass

from flockrl.sim.scenario import Scenario, ScenarioConfig

with open(os.environ["PROBE_LOG"], "a") as log:
    log.write("imported\\n")


@dataclass
class ProbeConfig(ScenarioConfig):
    """A scenario that says when it is imported."""

    width: float = 1.5  # the probe's width (m)


class Probe(Scenario):
    Config = ProbeConfig
'''


def test_help_names_the_app_and_describes_every_option_with_its_value():
    helped = run("flockrl-train", "--help").stdout
    assert helped.startswith("flockrl-train: trains a decentralized flocking controller")
    assert "powered by Hydra" not in helped
    assert "logger: csv, mlflow, none, tensorboard, wandb" in helped
    for line in (
        r"policy=gnn: the delayed aggregation GNN\.",
        r"  scenario\.radius=1\.0 +R: communication and sensing radius \(m\)",
        r"  policy\.K=3 +slots of the aggregation sequence \(K - 1 neighbour exchanges\)",
        r"  trainer\.lr=5e-05 +Adam's learning rate",
        r"  eval\.baselines=\[local_expert, global_expert\] +experts evaluated beside the policy",
        r"logger=none: Experiment tracking through TorchRL's loggers .*",
        r"  device=cpu +cpu, cuda, cuda:1, \.\.\.",
    ):
        assert re.search(f"^{line}$", helped, re.M), line
    # The values are the command line's; the options are the chosen group options'.
    helped = run("flockrl-eval", "scenario=leaders", "scenario.n_leaders=5", "logger=wandb", "--help").stdout
    assert helped.startswith("flockrl-eval: evaluates a controller")
    assert re.search(r"^  scenario\.n_leaders=5$", helped, re.M)
    assert re.search(r"^  logger\.project=flockrl +the W&B project$", helped, re.M)
    assert re.search(r'^Tab completion: eval "\$\(flockrl-eval -sc install=bash\)"', helped, re.M)


@pytest.mark.parametrize(
    "argv, config_only",
    [
        (["--help"], True),
        (["-h", "scenario=leaders"], True),
        (["--hel"], True),  # argparse's abbreviations, as Hydra reads them
        (["--hydra-help"], True),
        (["--cfg", "job"], True),
        (["-c", "all", "--resolve"], True),
        (["--info"], True),
        (["-sc", "query=bash"], True),
        ([], False),
        (["trainer.episodes=4"], False),
        (["-m", "policy.K=1,2"], False),
        (["--cfg", "bogus"], False),  # Hydra reports the bad flag itself
    ],
)
def test_which_commands_only_read_the_config(argv, config_only):
    assert reads_config_only(argv) is config_only


def test_reading_the_config_imports_no_torch(tmp_path):
    # Processes: what a console script imports as it starts is what is tested (PYTHONPATH poisons torch).
    env = {"FLOCKRL_CACHE_DIR": str(tmp_path / "cache")}
    run("flockrl-train", "--help", env=env, process=True)  # the first one fills the cache
    poisoned = tmp_path / "poisoned"
    poisoned.mkdir()
    (poisoned / "torch.py").write_text("raise ImportError('torch was imported')\n")
    env["PYTHONPATH"] = str(poisoned)
    assert "scenario.n_agents=100" in run("flockrl-train", "--help", env=env, process=True).stdout
    assert "scenario.v_init=3.0" in run("flockrl-eval", "--help", env=env, process=True).stdout
    assert "n_leaders: 2" in run("flockrl-train", "scenario=leaders", "--cfg", "job", env=env, process=True).stdout
    completed = run(
        "flockrl-train", "-sc", "query=bash", env=env | {"COMP_LINE": "flockrl-train scenario.n_"}, process=True
    )
    assert completed.stdout.split() == ["scenario.n_agents="]
    completed = run("flockrl-eval", "-sc", "query=bash", env=env | {"COMP_LINE": "flockrl-eval logger="}, process=True)
    assert "logger=tensorboard" in completed.stdout.split()
    # Running does import torch: the poison shows that the commands above really went without it.
    failed = run("flockrl-eval", *EXPERT_EVAL, f"hydra.run.dir={tmp_path / 'run'}", env=env, ok=False, process=True)
    assert failed.returncode != 0 and "torch was imported" in failed.stderr


def test_the_plugin_schema_cache_follows_the_plugin(tmp_path):
    """A plugin is imported once to fill the cache, again when its source changes, and dropped
    from the cache when it is uninstalled; its types still check values read from the cache."""
    dist = tmp_path / "probe_plugin-0.0.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: probe-plugin\nVersion: 0.0\n")
    (dist / "entry_points.txt").write_text("[flockrl.scenarios]\nprobe = probe_plugin:Probe\n")
    module = tmp_path / "probe_plugin.py"
    module.write_text(textwrap.dedent(PROBE))
    log, cache = tmp_path / "imports.log", tmp_path / "cache"
    # Processes: the plugin is installed (PYTHONPATH) and imported, or not, by each console script's start.
    env = {"PYTHONPATH": str(tmp_path), "PROBE_LOG": str(log), "FLOCKRL_CACHE_DIR": str(cache)}

    def imports():
        return len(log.read_text().splitlines()) if log.exists() else 0

    for _ in range(2):
        helped = run("flockrl-train", "scenario=probe", "--help", env=env, process=True).stdout
        assert "scenario=probe: A scenario that says when it is imported." in helped
        assert re.search(r"^  scenario\.width=1\.5 +the probe's width \(m\)$", helped, re.M)
        assert imports() == 1
    bad = run("flockrl-train", "scenario=probe", "scenario.width=wide", "--cfg", "job", env=env, ok=False, process=True)
    assert bad.returncode != 0 and "scenario.width" in bad.stderr and imports() == 1

    module.write_text(
        textwrap.dedent(PROBE).replace("width: float = 1.5  # the probe's width (m)", "depth: int = 3  # how deep")
    )
    helped = run("flockrl-train", "scenario=probe", "scenario.depth=4", "--help", env=env, process=True).stdout
    assert re.search(r"^  scenario\.depth=4 +how deep$", helped, re.M) and "scenario.width" not in helped
    assert imports() == 2
    shown = run("flockrl-train", "scenario=probe", "scenario.depth=5", "--cfg", "job", env=env, process=True).stdout
    assert "depth: 5" in shown and imports() == 2

    (dist / "entry_points.txt").unlink()
    (dist / "METADATA").unlink()
    dist.rmdir()
    helped = run("flockrl-train", "--help", env=env, process=True).stdout
    assert "scenario: grid_radial, leaders, quadrotor_lite, random_flock" in helped and "probe" not in helped
    (entries,) = [json.loads(f.read_text())["entries"] for f in cache.iterdir()]
    assert "probe" not in entries and "random_flock" in entries


def test_a_cache_that_cannot_be_written_costs_only_speed(tmp_path):
    blocked = tmp_path / "a_file"
    blocked.write_text("")
    helped = run("flockrl-train", "--help", env={"FLOCKRL_CACHE_DIR": str(blocked)})
    assert "scenario.n_agents=100" in helped.stdout
    assert f"flockrl: cannot write the scenario schema cache {blocked}/" in helped.stderr


def _csv_scalars(out):
    root = out / "csv" / "scalars"
    return {
        str(f.relative_to(root).with_suffix("")): {int(s): float(v) for s, v in (ln.split(",") for ln in f.open())}
        for f in root.rglob("*.csv")
    }


def _tensorboard_scalars(out):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(out / "tensorboard"))
    events.Reload()
    return {tag: {e.step: e.value for e in events.Scalars(tag)} for tag in events.Tags()["scalars"]}


@pytest.mark.parametrize("logger, read", [("csv", _csv_scalars), ("tensorboard", _tensorboard_scalars)])
def test_training_is_tracked_and_logged_under_the_apps_name(tmp_path, logger, read):
    run("flockrl-train", *TINY, f"logger={logger}", f"hydra.run.dir={tmp_path}")
    assert not (tmp_path / "cli.log").exists()
    assert (
        f"[flockrl.app.results.loggers][INFO] - logger={logger}: {tmp_path / logger}"
        in (tmp_path / "flockrl-train.log").read_text()
    )
    scalars = read(tmp_path)
    rows = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert [r["episode"] for r in rows] == [2, 4]
    for row in rows:
        for key, value in row.items():
            if key != "episode":
                assert scalars[f"train/{key}"][row["episode"]] == pytest.approx(value, rel=1e-6)
    results = json.loads((tmp_path / "results.json").read_text())["controllers"]
    for controller in ("gnn", "local_expert", "global_expert"):
        for key in ("cost_mean", "cost_std"):
            assert scalars[f"eval/{controller}/{key}"] == {4: pytest.approx(results[controller][key], rel=1e-6)}


def _wandb_records(path):
    """The records of a W&B run file (LevelDB's log format: 32 KiB blocks of checksummed chunks)."""
    from wandb.proto import wandb_internal_pb2

    data, pos, pending = path.read_bytes(), 7, b""  # after the ':W&B' header
    while pos + 7 <= len(data):
        if 32768 - pos % 32768 < 7:  # a block's tail too short for a chunk header is padding
            pos += 32768 - pos % 32768
            continue
        _, length, kind = struct.unpack("<IHB", data[pos : pos + 7])
        pending += data[pos + 7 : pos + 7 + length]
        pos += 7 + length
        if kind in (1, 4):  # a whole record, or the last chunk of one
            record = wandb_internal_pb2.Record()
            record.ParseFromString(pending)
            yield record
            pending = b""


def test_evaluation_is_tracked_by_an_offline_wandb_run(tmp_path):
    pytest.importorskip("wandb")
    proc = run(
        "flockrl-eval",
        *EXPERT_EVAL,
        "logger=wandb",
        "logger.offline=true",
        "logger.project=swarms",
        f"hydra.run.dir={tmp_path}",
        env={"WANDB_SILENT": "true"},
    )
    assert (tmp_path / "flockrl-eval.log").is_file(), proc.stdout[-2000:]
    (run_file,) = tmp_path.glob("wandb/offline-run-*/run-*.wandb")
    records = list(_wandb_records(run_file))
    (started,) = [r.run for r in records if r.WhichOneof("record_type") == "run"]
    assert started.project == "swarms" and started.display_name == f"{tmp_path.parent.name}/{tmp_path.name}"
    history = {}
    for r in records:
        if r.WhichOneof("record_type") == "history":
            history |= {item.key or "/".join(item.nested_key): json.loads(item.value_json) for item in r.history.item}
    config = {
        item.key: json.loads(item.value_json)
        for r in records
        if r.WhichOneof("record_type") == "config"
        for item in r.config.update
    }
    results = json.loads((tmp_path / "results.json").read_text())["controllers"]
    for controller in ("global_expert", "local_expert"):
        assert history[f"eval/{controller}/cost_mean"] == pytest.approx(results[controller]["cost_mean"])
    assert config["scenario.n_agents"] == 10 and config["policy.name"] == "global_expert"


def test_evaluation_is_tracked_by_an_mlflow_run(tmp_path):
    mlflow = pytest.importorskip("mlflow")  # not in [dev]: pip install 'flockrl[mlflow]'
    store = f"sqlite:///{tmp_path / 'mlflow.db'}"
    out = tmp_path / "run"
    run("flockrl-eval", *EXPERT_EVAL, "logger=mlflow", f"logger.tracking_uri={store}", f"hydra.run.dir={out}")
    mlflow.set_tracking_uri(store)
    (tracked,) = mlflow.search_runs(experiment_names=["flockrl"], output_format="list")
    assert tracked.info.run_name == f"{tmp_path.name}/run" and tracked.data.params["scenario.n_agents"] == "10"
    results = json.loads((out / "results.json").read_text())["controllers"]
    for controller in ("global_expert", "local_expert"):
        assert tracked.data.metrics[f"eval/{controller}/cost_mean"] == pytest.approx(results[controller]["cost_mean"])


def test_a_tracker_that_cannot_be_had_is_a_one_line_error(tmp_path):
    p = run("flockrl-eval", *EXPERT_EVAL, "logger.name=bogus", f"hydra.run.dir={tmp_path}", ok=False)
    assert p.returncode == 2 and "logger.name=bogus is not allowed" in p.stderr and "Traceback" not in p.stderr
    try:
        import mlflow  # noqa: F401
    except ImportError:
        p = run("flockrl-eval", *EXPERT_EVAL, "logger=mlflow", f"hydra.run.dir={tmp_path}", ok=False)
        assert p.returncode == 2
        assert "flockrl: error: logger=mlflow needs the mlflow package: pip install 'flockrl[mlflow]'" in p.stderr
