"""flockrl-train algorithm=ippo|mappo: PPO runs through the same app as DAgger, into the same run
directory (metrics.jsonl, a checkpoint flockrl-eval flies, results.json against the experts), and
a stopped RL run continues bit for bit."""

import json
import signal

import pytest
import torch

from flockrl.app import rundir
from tests.bad_inputs import run_app
from tests.cli import run
from tests.test_resume import RUN, assert_same_run, checkpoint_episode, rows, start, wait_for_rows

#: Four rounds of two flocks of 8 agents for 12 steps; PPO's minibatches of 6 flock-steps.
SMALL = [
    "env.compile=false",
    "threads=1",
    "scenario.n_agents=8",
    "scenario.max_steps=12",
    "trainer.episodes=8",
    "collector.num_envs=2",
    "trainer.eval_every=4",
    "trainer.eval_episodes=2",
    "eval.episodes=3",
    "eval.plots=false",
    "policy.input_norm=symlog",
    "algorithm.minibatch_frames=6",
]


@pytest.mark.parametrize(
    "algorithm",
    [
        ["algorithm=ippo"],
        ["algorithm=mappo"],
        ["algorithm=mappo", "algorithm.centralised=true", "algorithm.reward=flock"],
    ],
)
def test_an_rl_run_writes_what_a_dagger_run_writes_and_flockrl_eval_repeats_its_test(algorithm, tmp_path):
    train, evaluated = tmp_path / "train", tmp_path / "eval"
    outcome = run_app("flockrl-train", [*SMALL, *algorithm], train)
    assert outcome.code == 0, outcome.stderr[-3000:]
    lines = [json.loads(line) for line in (train / "metrics.jsonl").read_text().splitlines()]
    assert [row["episode"] for row in lines] == [2, 4, 6, 8]
    assert all(key in lines[0] for key in ("loss_objective", "loss_critic", "action_sigma", "train_cost"))
    assert [row["episode"] for row in lines if "eval_cost" in row] == [4, 8]
    results = json.loads((train / "results.json").read_text())
    assert set(results["controllers"]) == {"gnn", "local_expert", "global_expert"}
    assert results["training"]["algorithm"] == algorithm[0].split("=")[1]
    assert len(results["controllers"]["gnn"]["costs"]) == 3
    saved = torch.load(train / rundir.CHECKPOINT, weights_only=True)
    assert saved["episode"] == 8 and saved["policy"]["arch"]["input_norm"] == "symlog"
    # The checkpoint's policy is the deterministic controller: flockrl-eval flies it to the run's own costs.
    outcome = run_app("flockrl-eval", [f"checkpoint={train}", "env.compile=false", "threads=1"], evaluated)
    assert outcome.code == 0, outcome.stderr[-3000:]
    again = json.loads((evaluated / "results.json").read_text())
    assert again["controllers"]["gnn"]["costs"] == results["controllers"]["gnn"]["costs"]
    assert again["training"]["algorithm"] == results["training"]["algorithm"]


def test_the_rl_run_learns_from_its_batches(tmp_path):
    """Another seed of PPO gives other weights, and the weights move from their start (the updates happen)."""
    a, b = tmp_path / "a", tmp_path / "b"
    for out, seed in ((a, 0), (b, 1)):
        assert (
            run_app("flockrl-train", [*SMALL, "algorithm=ippo", "record.enabled=false", f"seed={seed}"], out).code == 0
        )
    wa, wb = (torch.load(d / rundir.CHECKPOINT, weights_only=True)["policy"]["state_dict"] for d in (a, b))
    assert any(not torch.equal(wa[k], wb[k]) for k in wa)
    rows_a = [json.loads(line) for line in (a / "metrics.jsonl").read_text().splitlines()]
    assert all(row["grad_norm"] > 0 and row["loss"] == row["loss"] for row in rows_a)


#: test_resume's thirty rounds of one flock, learned by IPPO instead.
RL = ["algorithm=ippo", "policy.input_norm=symlog", "algorithm.minibatch_frames=5"]
#: test_resume's run without DAgger's learner options, which PPO does not read (and refuses).
PPO_RUN = [o for o in RUN if not o.startswith(("trainer.updates_per_episode", "trainer.batch_size", "trainer.buffer"))]


def test_an_rl_run_stopped_by_sigterm_continues_to_the_uninterrupted_run(tmp_path):
    reference, stopped = tmp_path / "reference", tmp_path / "stopped"
    run("flockrl-train", *PPO_RUN, *RL, f"hydra.run.dir={reference}")
    proc = start(stopped, *RL, base=PPO_RUN)
    wait_for_rows(proc, stopped, 4)
    proc.send_signal(signal.SIGTERM)
    _, stderr = proc.communicate(timeout=300)
    assert proc.returncode == 128 + signal.SIGTERM, stderr[-2000:]
    done = rows(stopped)
    assert 4 <= done < 30 and checkpoint_episode(stopped) == done
    proc = run("flockrl-train", *PPO_RUN, *RL, f"hydra.run.dir={stopped}")
    assert f"continuing {stopped / 'checkpoint.pt'} from episode {done} of 30" in proc.stdout
    assert_same_run(reference, stopped)
    learner = [torch.load(d / rundir.CHECKPOINT, weights_only=True)["learner"] for d in (reference, stopped)]
    for part in ("actor", "critic"):  # the critic too, which the controller does not show
        assert all(torch.equal(learner[0][part][k], learner[1][part][k]) for k in learner[0][part])


@pytest.mark.parametrize(
    "overrides,names",
    [
        (["algorithm=sac"], "algorithm"),
        (["algorithm=ippo", "algorithm.critic=oracle"], "algorithm.critic"),
        (["algorithm=ippo", "algorithm.reward=team"], "algorithm.reward"),
        (["algorithm=ippo", "algorithm.centralised=true"], "algorithm.centralised"),
        (["algorithm=ippo", "algorithm.name=mappo"], "algorithm.name"),
        (["algorithm=ippo", "collector.backend=process"], "collector.backend"),
        (["algorithm=mappo", "algorithm.gamma=1.5"], "algorithm.gamma"),
    ],
)
def test_a_bad_algorithm_value_gets_one_line_naming_it(overrides, names, tmp_path):
    outcome = run_app("flockrl-train", [*SMALL, *overrides], tmp_path)
    assert outcome.code == 2 and "Traceback" not in outcome.stderr, outcome.stderr[-2000:]
    errors = [line for line in outcome.stderr.splitlines() if line.startswith("flockrl: error:")]
    if errors:
        assert len(errors) == 1 and names in errors[0], errors
    else:  # Hydra's own message for an option that does not exist lists the ones that do
        assert "algorithm" in outcome.stderr and "dagger" in outcome.stderr and "mappo" in outcome.stderr
