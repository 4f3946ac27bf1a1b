"""A new algorithm is one module and one entry point: a toy algorithm defined here, installed as
a plugin (a distribution's entry point of group ``flockrl.algorithms`` on sys.path), trains
through ``flockrl-train algorithm=toy`` in the one round loop and writes what every run writes."""

import json
import sys
import textwrap

import pytest
import torch

from flockrl.app import rundir
from tests.bad_inputs import run_app

#: On-policy behaviour cloning: each round the GNN flies its own flocks, and one Adam step fits it
#: to the global expert's actions at the states it reached (no replay buffer, no beta).
TOY = textwrap.dedent(
    """
    from dataclasses import dataclass

    import torch

    from flockrl.app.config.algorithm_schemas import AlgorithmConfig
    from flockrl.keys import ACTION, EXPERT_ACTION, HISTORY
    from flockrl.learn.algorithm import Algorithm
    from flockrl.learn.onpolicy import PolicyCollector


    @dataclass
    class ToyConfig(AlgorithmConfig):
        lr: float = 1e-3


    class Toy(Algorithm):
        Config = ToyConfig

        def __init__(self, gnn, collector, lr):
            super().__init__(collector, lr=lr)
            self.gnn, self.optimizer = gnn, torch.optim.Adam(gnn.parameters(), lr=lr)

        @classmethod
        def from_run(cls, run, archive, view):
            gnn, steps, episodes = run.gnn(), run.scenario.config.max_steps, run.cfg.trainer.episodes
            env = run.env(run.cfg.collector.num_envs, gnn.aggregation, flock_steps=episodes * steps)
            return cls(gnn, PolicyCollector(env, gnn, steps=steps, total_episodes=episodes), run.cfg.algorithm.lr)

        def learn(self, batch):
            loss = torch.nn.functional.mse_loss(self.gnn(batch.select(HISTORY))[ACTION], batch[EXPERT_ACTION])
            loss.backward()
            self.optimizer.step()
            self.optimizer.zero_grad()
            cost = -batch["next", "agents", "reward"][..., 0, 0].sum(-1).mean()
            return {"loss": float(loss.detach()), "train_cost": float(cost)}

        def controller(self):
            return self.gnn

        def state_dict(self):
            return {"optimizer": self.optimizer.state_dict()}

        def load_state_dict(self, state, policy):
            self.gnn.load_state_dict(policy)
            self.optimizer.load_state_dict(state["optimizer"])
    """
)

SMALL = [
    "env.compile=false",
    "threads=1",
    "scenario.n_agents=8",
    "scenario.max_steps=10",
    "trainer.episodes=6",
    "collector.num_envs=2",
    "trainer.eval_every=2",
    "trainer.eval_episodes=2",
    "eval.episodes=2",
    "eval.plots=false",
    "record=off",
]


@pytest.fixture
def toy_plugin(tmp_path, monkeypatch):
    """The toy algorithm installed as a plugin: its module and its distribution's entry point."""
    site = tmp_path / "site"
    (site / "toy_algorithm-0.1.dist-info").mkdir(parents=True)
    (site / "flockrl_toy_algorithm.py").write_text(TOY)
    (site / "toy_algorithm-0.1.dist-info" / "METADATA").write_text("Metadata-Version: 2.1\nName: toy-algorithm\n")
    (site / "toy_algorithm-0.1.dist-info" / "entry_points.txt").write_text(
        "[flockrl.algorithms]\ntoy = flockrl_toy_algorithm:Toy\n"
    )
    monkeypatch.syspath_prepend(str(site))
    yield site
    sys.modules.pop("flockrl_toy_algorithm", None)


def test_a_toy_algorithm_plugin_trains_through_flockrl_train_and_resumes(toy_plugin, tmp_path):
    out = tmp_path / "run"
    outcome = run_app("flockrl-train", [*SMALL, "algorithm=toy", "algorithm.lr=0.01"], out)
    assert outcome.code == 0, outcome.stderr[-3000:]
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [row["episode"] for row in rows] == [2, 4, 6]
    assert all(row["loss"] > 0 and "eval_cost" in row for row in rows)
    results = json.loads((out / "results.json").read_text())
    assert results["training"]["algorithm"] == "toy"
    assert set(results["controllers"]) == {"gnn", "local_expert", "global_expert"}
    saved = torch.load(out / rundir.CHECKPOINT, weights_only=True)
    assert saved["episode"] == 6
    assert int(saved["learner"]["optimizer"]["state"][0]["step"]) == 3  # one Adam step a round, saved
    # A longer run continues from its checkpoint through the plugin's own state.
    outcome = run_app("flockrl-train", [*SMALL, "algorithm=toy", "algorithm.lr=0.01", "trainer.episodes=8"], out)
    assert outcome.code == 0, outcome.stderr[-3000:]
    assert "continuing" in outcome.stdout + outcome.stderr
    assert [json.loads(line)["episode"] for line in (out / "metrics.jsonl").read_text().splitlines()][-1] == 8


def test_an_unknown_algorithm_names_the_plugins_there_are(toy_plugin, tmp_path):
    outcome = run_app("flockrl-train", [*SMALL, "algorithm=nope"], tmp_path / "run")
    assert outcome.code == 2
    assert "algorithm" in outcome.stderr and "toy" in outcome.stderr
