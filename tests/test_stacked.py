"""Sweeps trained as one job (``hydra/launcher=stacked``): the members of a group collect in one
batch of flocks and learn in one call, yet each one's run is the one it makes alone, bit for bit;
changing one member changes nothing in another; a stopped group continues exactly."""

import json
import signal
import subprocess
from pathlib import Path

import pytest
import torch

from flockrl import AggregationGNN, BetaSchedule, CommsConfig, FlockingEnv, GlobalExpert, MixturePolicy
from flockrl.errors import BadInput
from flockrl.keys import ACTION, EXPERT_ACTION
from flockrl.learn.flock_rollout import FlockRollout, collect_together, steps_alike
from hydra_plugins.flockrl_stacked_launcher.stacked_launcher import groups, settings
from tests.cli import BIN, run
from tests.test_resume import RUN, assert_same_run, rows, wait_for_rows
from tests.test_rl_app import PPO_RUN, RL

#: Thirty rounds of a tiny DAgger run (tests/test_resume.py's), with an archive.
SWEEP = [*RUN, "record.enabled=true"]


def rollout(seed: int, comms: CommsConfig | None) -> FlockRollout:
    torch.manual_seed(seed)
    gnn = AggregationGNN(K=3)
    env = FlockingEnv(num_envs=3, n_agents=12, max_steps=10, aggregation=gnn.aggregation, seed=seed, comms=comms)
    mixture = MixturePolicy(
        GlobalExpert(), gnn, torch.ones(3), ACTION, EXPERT_ACTION, seed=seed, schedule=BetaSchedule(0.5, 0.9)
    )
    return FlockRollout(env.eager(), mixture)


@pytest.mark.fast
@pytest.mark.parametrize("comms", [None, CommsConfig(name="lossy", loss=0.3, delay=1)], ids=["ideal", "lossy"])
def test_rollouts_collected_together_give_each_the_batches_it_collects_alone(comms):
    alone, together = [rollout(s, comms) for s in (0, 1, 2)], [rollout(s, comms) for s in (0, 1, 2)]
    for _ in range(3):  # across an episode's end: the resets are each env's own
        for a, b in zip([r.collect(5) for r in alone], collect_together(together, 5)):
            assert set(a.keys(True, True)) == set(b.keys(True, True))
            assert all(torch.equal(a[k], b[k]) for k in a.keys(True, True))
    for a, b in zip(alone, together):
        assert a.next_trajectory == b.next_trajectory and torch.equal(a.env.rng.get_state(), b.env.rng.get_state())


@pytest.mark.fast
def test_rollouts_of_unlike_flocks_are_refused():
    other = FlockingEnv(num_envs=3, n_agents=8, max_steps=10, seed=0).eager()
    mixture = rollout(0, None).policy
    with pytest.raises(BadInput, match=r"rollouts \[1\] step other flocks"):
        collect_together([rollout(0, None), FlockRollout(other, mixture)], 5)


@pytest.mark.fast
def test_jobs_are_grouped_by_everything_but_the_stacked_keys():
    jobs = [["seed=0", "policy.K=3"], ["seed=1", "policy.K=3"], ["seed=0", "policy.K=4"], ["policy.K=3", "seed=2"]]
    assert groups(jobs, ["seed"], None) == [[0, 1, 3], [2]]
    assert groups(jobs, ["seed"], 2) == [[0, 1], [3], [2]]
    assert settings("seed", None, None)[0] == ["seed"]  # one key, as hydra.launcher.stack=seed gives it
    assert groups([["seed=0", "trainer.lr=1e-3"], ["seed=0", "trainer.lr=1e-4"]], ["seed", "trainer.lr"], None) == [
        [0, 1]
    ]


@pytest.mark.fast
@pytest.mark.parametrize(
    "given, said",
    [
        ({"stack": ["policy.K"]}, r"hydra.launcher.stack=\['policy.K'\] is not allowed: expected a list of keys among"),
        ({"stack": []}, r"hydra.launcher.stack=\[\] is not allowed"),
        ({"stack": "policy.K"}, r"hydra.launcher.stack='policy.K' is not allowed: expected a list of keys among"),
        ({"stack": 3}, r"hydra.launcher.stack=3 is not allowed"),
        ({"group_size": 0}, r"hydra.launcher.group_size=0 is not allowed"),
        ({"submitit": {"cluster": "pbs"}}, r"hydra.launcher.submitit=\{'cluster': 'pbs'\} is not allowed"),
    ],
)
def test_bad_launcher_settings_are_refused_in_one_line(given, said):
    with pytest.raises(BadInput, match=said):
        settings(**{"stack": ["seed"], "group_size": None, "submitit": None, **given})


def train(*args, **kwargs):
    return run("flockrl-train", *args, **kwargs)


@pytest.fixture(scope="module")
def apart(tmp_path_factory):
    """Seeds 0 and 1 as separate jobs (Hydra's basic launcher)."""
    out = tmp_path_factory.mktemp("apart")
    train("-m", "seed=0,1", *SWEEP, f"hydra.sweep.dir={out}")
    return out


def test_a_stacked_sweep_gives_each_member_the_run_of_its_own_job(apart, tmp_path):
    done = train("-m", "seed=0,1", "hydra/launcher=stacked", *SWEEP, f"hydra.sweep.dir={tmp_path}")
    assert "training (dagger, 2 runs together)" in done.stderr
    for k in (0, 1):  # the same files, the same weights, metrics, archive and results
        assert sorted(p.name for p in (tmp_path / str(k)).iterdir()) == sorted(
            p.name for p in (apart / str(k)).iterdir()
        )
        assert_same_run(apart / str(k), tmp_path / str(k))
    evaluated = run("flockrl-eval", f"checkpoint={tmp_path / '0'}", "eval.episodes=1", "eval.baselines=[]")
    assert "gnn" in evaluated.stdout


def test_changing_one_members_seed_changes_nothing_in_anothers(apart, tmp_path):
    train("-m", "seed=0,7", "hydra/launcher=stacked", *SWEEP, f"hydra.sweep.dir={tmp_path}")
    assert_same_run(apart / "0", tmp_path / "0")
    costs = [
        json.loads((d / "results.json").read_text())["controllers"]["gnn"]["costs"]
        for d in (apart / "1", tmp_path / "1")
    ]
    assert costs[0] != costs[1]


def test_a_stacked_group_stopped_by_sigterm_continues_exactly(apart, tmp_path):
    command = [str(BIN / "flockrl-train"), "-m", "seed=0,1", "hydra/launcher=stacked", *SWEEP]
    command.append(f"hydra.sweep.dir={tmp_path}")
    proc = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    wait_for_rows(proc, tmp_path / "1", 4)
    proc.send_signal(signal.SIGTERM)
    _, stderr = proc.communicate(timeout=300)
    assert proc.returncode == 128 + signal.SIGTERM
    stopped = [rows(tmp_path / str(k)) for k in (0, 1)]
    assert stopped[0] == stopped[1] and 4 <= stopped[0] < 30
    assert stderr.count("flockrl: stopped by SIGTERM;") == 2  # one line per member, naming its checkpoint
    train("-m", "seed=0,1", "hydra/launcher=stacked", *SWEEP, f"hydra.sweep.dir={tmp_path}")
    for k in (0, 1):
        assert_same_run(apart / str(k), tmp_path / str(k))


def test_a_bad_launcher_setting_on_the_command_line_is_one_line(tmp_path):
    done = train("-m", "seed=0,1", "hydra/launcher=stacked", "hydra.launcher.stack=policy.K", *SWEEP,
                 f"hydra.sweep.dir={tmp_path}", ok=False)  # fmt: skip
    assert done.returncode == 2
    assert done.stderr.strip().splitlines()[-1].startswith("flockrl: error: hydra.launcher.stack='policy.K' is not")


def test_the_stacked_launcher_runs_flockrl_train_only(tmp_path: Path):
    done = run("flockrl-eval", "-m", "seed=0,1", "hydra/launcher=stacked", "policy=local_expert", "eval.episodes=1",
               f"hydra.sweep.dir={tmp_path}", ok=False)  # fmt: skip
    assert done.returncode == 2
    assert "flockrl: error: hydra/launcher=stacked runs flockrl-train sweeps, not flockrl-eval's" in done.stderr


def test_each_group_runs_as_one_submitit_job(apart, tmp_path):
    # The Slurm preset's dry run: the same submitit code path, the group one local subprocess.
    train("-m", "seed=0,1", "hydra/launcher=stacked_slurm_local", *SWEEP, f"hydra.sweep.dir={tmp_path}")
    assert len(list((tmp_path / ".submitit").glob("*/*_result.pkl"))) == 1
    for k in (0, 1):
        assert_same_run(apart / str(k), tmp_path / str(k))


def test_a_group_takes_one_compile_decision_per_env_for_all_its_work(tmp_path):
    # One transition steps every member's flocks: the plan decides once, for the group's steps.
    tiny = [o for o in SWEEP if not o.startswith("env.compile")] + ["env.compile=true"]
    train("-m", "seed=0,1", "hydra/launcher=stacked", *tiny, f"hydra.sweep.dir={tmp_path / 'group'}")
    train(*tiny, f"hydra.run.dir={tmp_path / 'alone'}")
    plans = [json.loads((d / "run.json").read_text())["compile_plan"] for d in (tmp_path / "group" / "0",
             tmp_path / "group" / "1", tmp_path / "alone")]  # fmt: skip
    assert plans[0] == plans[1]
    assert plans[0]["training"]["steps"] == 2 * plans[2]["training"]["steps"]


@pytest.mark.fast
def test_flocks_that_differ_in_what_only_resets_read_step_alike():
    def env(**config):
        return FlockingEnv(num_envs=2, n_agents=10, max_steps=10, seed=0, **config)

    assert steps_alike([env(v_init=1.0), env(v_init=2.0, v_bias=0.5)])
    assert not steps_alike([env(radius=1.0), env(radius=1.5)])
    assert env(v_init=1.0).graph_key() == env(v_init=2.0).graph_key()


def test_members_of_other_initial_speeds_and_layers_train_together_as_they_do_apart(tmp_path):
    sweep = ["-m", "policy.hidden=[16],[32]", "scenario.v_init=1,2", *SWEEP]
    train(*sweep, f"hydra.sweep.dir={tmp_path / 'apart'}")
    stack = "hydra.launcher.stack=[policy.hidden,scenario.v_init]"
    done = train(*sweep, "hydra/launcher=stacked", stack, f"hydra.sweep.dir={tmp_path / 'together'}")
    assert "training (dagger, 4 runs together)" in done.stderr
    for k in range(4):
        assert_same_run(tmp_path / "apart" / str(k), tmp_path / "together" / str(k))


def test_ppo_members_draw_their_own_samples_and_update_as_in_their_own_jobs(tmp_path):
    # An actor samples from torch's global stream: a member keeps its own beside the others. Their
    # updates run in one vmap (PPOMemberUpdates), whose sums round differently from one member's.
    sweep = ["-m", "seed=0,1", *PPO_RUN, *RL]
    train(*sweep, f"hydra.sweep.dir={tmp_path / 'apart'}")
    train(*sweep, "hydra/launcher=stacked", f"hydra.sweep.dir={tmp_path / 'together'}")
    for k in (0, 1):
        a, b = tmp_path / "apart" / str(k), tmp_path / "together" / str(k)
        wa, wb = (torch.load(d / "checkpoint.pt", weights_only=True)["policy"]["state_dict"] for d in (a, b))
        assert all(torch.allclose(wa[n], wb[n], rtol=1e-4, atol=1e-5) for n in wa)
        ra, rb = (json.loads((d / "results.json").read_text())["controllers"]["gnn"]["costs"] for d in (a, b))
        assert ra == pytest.approx(rb, rel=1e-4)
