"""Scaling out: the launcher presets and TorchRL's process and Ray collectors, each at a tiny budget."""

import importlib.util
import json
from pathlib import Path

import pytest

from tests.cli import run
from tests.tiny import tiny_preset

TINY = tiny_preset(
    "trainer.episodes=2",
    "collector.num_envs=2",
    "scenario.n_agents=10",
    "scenario.max_steps=10",
    "trainer.updates_per_episode=2",
    "eval.episodes=2",
    "record.enabled=false",
    without=("trainer.eval_episodes",),
)


def train(*args):
    return run("flockrl-train", *args)


def sweep_results(root: Path) -> dict:
    return {int(p.parent.name): json.loads(p.read_text()) for p in root.glob("*/results.json")}


@pytest.mark.parametrize("launcher", ["parallel", "slurm_local"])
def test_launcher_presets_run_a_sweep(launcher, tmp_path):
    train("-m", f"hydra/launcher={launcher}", "policy.K=1,2", *TINY, f"hydra.sweep.dir={tmp_path}")
    results = sweep_results(tmp_path)
    assert sorted(results) == [0, 1]
    assert [results[k]["policy"]["K"] for k in (0, 1)] == [1, 2]


@pytest.mark.slow
@pytest.mark.skipif(
    importlib.util.find_spec("hydra_plugins.hydra_ray_launcher") is None,
    reason="needs pip install 'flockrl[ray-launcher]'",
)
def test_ray_launcher_preset(tmp_path):
    train("-m", "hydra/launcher=ray_jobs", "policy.K=1,2", *TINY, f"hydra.sweep.dir={tmp_path}")
    assert sorted(sweep_results(tmp_path)) == [0, 1]


def collect_with(backend: str, tmp_path: Path) -> list[dict]:
    args = [f"collector.backend={backend}", "collector.num_workers=2", "collector.num_envs=1", "trainer.episodes=4"]
    train(*TINY, *args, "record.enabled=true", f"hydra.run.dir={tmp_path}")
    return [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]


def test_process_collector_backend(tmp_path):
    rows = collect_with("process", tmp_path)
    assert [r["episode"] for r in rows] == [2, 4]  # 2 workers x 1 flock per round
    assert rows[-1]["buffer_steps"] == 4 * 10


@pytest.mark.slow
@pytest.mark.skipif(importlib.util.find_spec("ray") is None, reason="needs pip install 'flockrl[ray]'")
def test_ray_collector_backend(tmp_path):
    rows = collect_with("ray", tmp_path)
    assert [r["episode"] for r in rows] == [2, 4]
    assert rows[-1]["buffer_steps"] == 4 * 10
