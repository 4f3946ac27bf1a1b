"""The plugin route: a third-party package adds a scenario; a broken plugin hurts only itself.

pip's editable install of a plugin is seen by the interpreters that start after it (its .pth):
that test runs the console scripts as processes, as a user does."""

import json
from pathlib import Path

import pytest

from tests.cli import BIN, run

ROOT = Path(__file__).resolve().parents[1]
RING = ROOT / "plugins" / "flockrl-ring"


@pytest.fixture(scope="module")
def ring_installed():
    pip = [BIN / "python", "-m", "pip", "install", "-q", "--no-deps", "--no-build-isolation", "-e", RING]
    run(*pip)
    yield
    run(BIN / "python", "-m", "pip", "uninstall", "-y", "-q", "flockrl-ring", ok=False)


def test_installed_plugin_is_listed_and_trains(ring_installed, tmp_path):
    helped = run("flockrl-train", "--help", process=True)
    assert "scenario: grid_radial, leaders, quadrotor_lite, random_flock, ring" in helped.stdout
    proc = run(
        "flockrl-train",
        "scenario=ring",
        "scenario.n_agents=24",
        "scenario.speed=1.5",
        "scenario.max_steps=20",
        "env.compile=false",
        "trainer.episodes=2",
        "collector.num_envs=2",
        "trainer.updates_per_episode=5",
        "eval.episodes=2",
        f"hydra.run.dir={tmp_path}",
        process=True,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    results = json.loads((tmp_path / "results.json").read_text())
    assert results["scenario"]["name"] == "ring" and results["scenario"]["speed"] == 1.5
    assert results["controllers"]["gnn"]["cost_mean"] > 0
    bad = run("flockrl-train", "scenario=ring", "scenario.radius_of_ring=3", "--cfg", "job", ok=False, process=True)
    assert bad.returncode != 0 and "radius_of_ring" in bad.stderr


def test_a_broken_plugin_is_named_and_does_not_break_the_others(tmp_path, monkeypatch):
    dist = tmp_path / "broken_plugin-0.0.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: broken-plugin\nVersion: 0.0\n")
    (dist / "entry_points.txt").write_text("[flockrl.scenarios]\nbroken = no_such_module:Broken\n")
    monkeypatch.syspath_prepend(str(tmp_path))  # installed for the apps run in this process
    helped = run("flockrl-train", "--help")
    assert helped.returncode == 0 and "broken, grid_radial, leaders" in helped.stdout
    assert "scenario plugin 'broken' (entry point 'no_such_module:Broken'" in helped.stderr
    ok = run(
        "flockrl-eval",
        "policy=global_expert",
        "eval.baselines=[]",
        "env.compile=false",
        "eval.episodes=1",
        "scenario.max_steps=5",
        "scenario.n_agents=10",
        f"hydra.run.dir={tmp_path / 'ok'}",
    )
    assert ok.returncode == 0, ok.stderr[-2000:]
    proc = run("flockrl-eval", "scenario=broken", "policy=global_expert", "env.compile=false", ok=False)
    assert proc.returncode == 2
    assert (
        "scenario plugin 'broken' (entry point 'no_such_module:Broken' in group 'flockrl.scenarios') "
        "failed to import: ModuleNotFoundError" in proc.stderr
    )
    assert "Traceback" not in proc.stderr
