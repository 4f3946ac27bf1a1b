"""Runs you can trust: a stopped, killed or requeued run continues to the uninterrupted run's
result bit for bit; a checkpoint is one unit; nothing a run wrote is lost or overwritten."""

import importlib.util
import json
import os
import random
import resource
import shutil
import signal
import subprocess
import time
import warnings
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from flockrl.app import rundir
from flockrl.app.rundir import checkpoint, resume
from flockrl.archive import iter_episodes
from flockrl.archive.check import file_info
from flockrl.errors import BadInput
from flockrl.keys import ACTION, EXPERT_ACTION, HISTORY
from flockrl.learn.imitation import ImitationLearner
from flockrl.learn.policy import AggregationGNN
from tests.bad_inputs import run_app
from tests.cli import BIN, run
from tests.tiny import tiny_preset

#: Thirty rounds of one short episode, a buffer of 25 steps (it wraps, off the rounds' edges).
RUN = [
    "env.compile=false",
    "scenario.n_agents=10",
    "scenario.max_steps=10",
    "trainer.episodes=30",
    "trainer.updates_per_episode=20",
    "trainer.batch_size=5",
    "trainer.buffer_capacity=25",
    "trainer.eval_every=5",
    "trainer.eval_episodes=2",
    "eval.episodes=2",
    "eval.plots=false",
    "threads=1",
]
TIMINGS = {"collect_s", "update_s", "eval_s", "elapsed_s"}


def metrics(run_dir: Path) -> list[dict]:
    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    return [{k: v for k, v in row.items() if k not in TIMINGS} for row in rows]


def episodes(run_dir: Path) -> dict[tuple[str, int], TensorDict]:
    """Every archived episode of a run (all its segments), by source and number."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a killed run's segment ends without its summary
        found = {}
        for path in sorted(run_dir.glob("*.mcap")):
            info = file_info(path)
            for source in info.sources:
                for episode in iter_episodes(path, source=source):
                    key = (source, int(episode["episode"][0]))
                    assert key not in found, f"episode {key} recorded twice"
                    found[key] = episode
    return found


def assert_same_run(a: Path, b: Path, first_row: int = 0) -> None:
    """Weights, metrics (but timings), archived episodes and results: bit for bit."""
    wa, wb = (torch.load(d / rundir.CHECKPOINT, weights_only=True)["policy"]["state_dict"] for d in (a, b))
    assert all(torch.equal(wa[k], wb[k]) for k in wa)
    assert metrics(a)[first_row:] == metrics(b)
    ea, eb = episodes(a), episodes(b)
    assert set(eb) <= set(ea) and len(eb) >= len(ea) - first_row
    for key, episode in eb.items():
        assert set(episode.keys(True, True)) == set(ea[key].keys(True, True))
        assert all(torch.equal(episode[k], ea[key][k]) for k in episode.keys(True, True)), key
    ra, rb = (json.loads((d / "results.json").read_text())["controllers"] for d in (a, b))
    assert {k: v["costs"] for k, v in ra.items()} == {k: v["costs"] for k, v in rb.items()}


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The uninterrupted run."""
    out = tmp_path_factory.mktemp("reference")
    run("flockrl-train", *RUN, f"hydra.run.dir={out}")
    return out


def start(out: Path, *args, base: list[str] = RUN) -> subprocess.Popen:
    command = [str(BIN / "flockrl-train"), *base, *args, f"hydra.run.dir={out}"]
    return subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def rows(out: Path) -> int:
    path = out / "metrics.jsonl"
    return path.read_text().count("\n") if path.is_file() else 0


def wait_for_rows(proc: subprocess.Popen, out: Path, n: int, timeout: float = 300) -> None:
    deadline = time.monotonic() + timeout
    while rows(out) < n and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.02)
    assert proc.poll() is None, f"the run ended before {n} rounds: {proc.communicate()[1][-2000:]}"


def checkpoint_episode(out: Path) -> int:
    return torch.load(out / rundir.CHECKPOINT, weights_only=True)["episode"]


RAY = pytest.mark.skipif(importlib.util.find_spec("ray") is None, reason="ray is not installed (pip install '.[ray]')")


@pytest.mark.parametrize("backend", ["process", pytest.param("ray", marks=RAY)])
def test_a_run_collected_on_workers_stopped_by_sigterm_continues_exactly(tmp_path, backend):
    # The same run, collected by two workers, one flock each per round.
    workers = [f"collector.backend={backend}", "collector.num_workers=2", "collector.num_envs=1"]
    uninterrupted = tmp_path / "uninterrupted"
    run("flockrl-train", *RUN, *workers, f"hydra.run.dir={uninterrupted}")
    stopped = tmp_path / "stopped"
    proc = start(stopped, *workers)
    wait_for_rows(proc, stopped, 3)
    proc.send_signal(signal.SIGTERM)
    proc.communicate(timeout=300)
    assert proc.returncode == 128 + signal.SIGTERM and 3 <= rows(stopped) < 15
    run("flockrl-train", *RUN, *workers, f"hydra.run.dir={stopped}")
    assert_same_run(uninterrupted, stopped)


def test_sigterm_ends_the_round_checkpoints_and_the_rerun_equals_the_uninterrupted_run(reference, tmp_path):
    proc = start(tmp_path)
    wait_for_rows(proc, tmp_path, 4)
    proc.send_signal(signal.SIGTERM)
    _, stderr = proc.communicate(timeout=300)
    assert proc.returncode == 128 + signal.SIGTERM
    done = rows(tmp_path)
    assert 4 <= done < 30 and checkpoint_episode(tmp_path) == done  # the round in flight ended, then a checkpoint
    last = stderr.strip().splitlines()[-1]
    assert last == (
        f"flockrl: stopped by SIGTERM; the last complete checkpoint, {tmp_path / 'checkpoint.pt'} at episode {done}, "
        "is intact; run the same command again to continue"
    )
    assert file_info(tmp_path / "archive.mcap").state == "complete"  # closed, not cut off
    proc = run("flockrl-train", *RUN, f"hydra.run.dir={tmp_path}")
    assert f"continuing {tmp_path / 'checkpoint.pt'} from episode {done} of 30" in proc.stdout
    assert_same_run(reference, tmp_path)
    assert sorted(p.name for p in tmp_path.glob("*.mcap")) == ["archive.mcap", "archive_001.mcap"]


@pytest.mark.parametrize("kills", [1, pytest.param(4, marks=pytest.mark.slow)])
def test_sigkill_at_any_instant_then_rerun_is_bit_exact_redoing_at_most_the_round_in_flight(reference, tmp_path, kills):
    chance = random.Random(kills)
    for _ in range(kills):
        proc = start(tmp_path)
        wait_for_rows(proc, tmp_path, min(rows(tmp_path) + chance.randint(2, 5), 28))
        time.sleep(chance.uniform(0, 0.15))  # anywhere in a round: collecting, updating, writing
        proc.kill()
        proc.communicate()
        # what the kill leaves: the last complete checkpoint, at most one round behind
        assert rows(tmp_path) - checkpoint_episode(tmp_path) <= 1
    run("flockrl-train", *RUN, f"hydra.run.dir={tmp_path}")
    assert_same_run(reference, tmp_path)


def test_a_preempted_slurm_job_is_requeued_and_continues_by_itself(reference, tmp_path):
    # submitit's protocol, by its local executor: SIGUSR2 makes it checkpoint and requeue the job,
    # which reruns into its own directory and continues there.
    command = [str(BIN / "flockrl-train"), "-m", "hydra/launcher=slurm_local", *RUN, f"hydra.sweep.dir={tmp_path}"]
    sweep = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    job = tmp_path / "0"
    wait_for_rows(sweep, job, 5)
    pid = int((job / rundir.LOCK).read_text().split()[1])
    os.kill(pid, signal.SIGUSR2)
    _, stderr = sweep.communicate(timeout=600)
    assert sweep.returncode == 0, stderr[-3000:]
    log = "\n".join(p.read_text() for p in tmp_path.glob(".submitit/*/*_log.*"))
    assert "Requeued job" in log and "continuing" in log
    assert_same_run(reference, job)


def test_a_complete_run_rerun_does_nothing_and_a_changed_one_is_refused_or_continued(reference, tmp_path):
    run_dir = tmp_path / "run"
    shutil.copytree(reference, run_dir)
    first_segment = (run_dir / "archive.mcap").read_bytes()
    outcome = run_app("flockrl-train", RUN, run_dir)
    assert outcome.code == 0 and "holds this run complete (30 episodes, results.json): nothing to do" in outcome.stdout

    outcome = run_app("flockrl-train", [*RUN, "scenario.n_agents=12", "policy.K=2"], run_dir)
    assert outcome.code == 2 and outcome.stderr.count("\n") == 1
    assert "policy.K: 3 -> 2, scenario.n_agents: 10 -> 12 cannot change when a run continues" in outcome.stderr
    outcome = run_app("flockrl-train", [*RUN, "trainer.episodes=10"], run_dir)
    assert outcome.code == 2 and "trainer.episodes=10 is not allowed: expected >= 30, the episodes" in outcome.stderr

    outcome = run_app("flockrl-train", [*RUN, "trainer.episodes=32", "trainer.lr=1e-3"], run_dir)
    assert "from episode 30 of 32, applying trainer.episodes: 30 -> 32, trainer.lr: 5e-05 -> 0.001" in outcome.stdout
    saved = torch.load(run_dir / rundir.CHECKPOINT, weights_only=True)
    assert saved["episode"] == 32 and saved["learner"]["optimizer"]["param_groups"][0]["lr"] == 1e-3
    assert [r["episode"] for r in metrics(run_dir)] == list(range(1, 33))  # continued, nothing twice
    assert (run_dir / "archive.mcap").read_bytes() == first_segment  # untouched: the new episodes are beside it
    assert {k for k in episodes(run_dir) if k[0] == "dagger"} == {("dagger", n) for n in range(32)}


def test_trainer_resume_branches_off_a_run_into_a_new_directory(reference, tmp_path):
    trunk, branch = tmp_path / "trunk", tmp_path / "branch"
    assert run_app("flockrl-train", [*RUN, "trainer.episodes=10"], trunk).code == 0
    assert run_app("flockrl-train", [*RUN, f"trainer.resume={trunk}"], branch).code == 0
    assert_same_run(reference, branch, first_row=10)  # the branch holds episodes 11..30
    assert checkpoint_episode(trunk) == 10
    outcome = run_app("flockrl-train", [*RUN, f"trainer.resume={trunk}"], reference)
    assert outcome.code == 2 and "continues another run, but hydra.run.dir=" in outcome.stderr


#: A round of one flock of 5 agents for 4 steps, by either algorithm (each with only its own options).
ANY_ALGORITHM = ["env.compile=false", "threads=1", "scenario.n_agents=5", "scenario.max_steps=4"]
ANY_ALGORITHM += ["trainer.episodes=1", "trainer.eval_episodes=1", "eval.episodes=1", "eval.baselines=[]"]
ANY_ALGORITHM += ["eval.plots=false", "record.enabled=false"]
ALGORITHMS = {
    "dagger": ["algorithm=dagger", "trainer.updates_per_episode=1", "trainer.batch_size=2"],
    "ippo": ["algorithm=ippo", "algorithm.minibatch_frames=4"],
}


@pytest.mark.parametrize("trained, asked", [("dagger", "ippo"), ("ippo", "dagger")])
def test_a_run_continued_by_another_algorithm_is_refused_in_one_line_saying_so(trained, asked, tmp_path):
    run_dir, branch = tmp_path / "run", tmp_path / "branch"
    assert run_app("flockrl-train", [*ANY_ALGORITHM, *ALGORITHMS[trained]], run_dir).code == 0
    said = (
        f"{run_dir / rundir.CHECKPOINT} holds a run trained by algorithm={trained}: it cannot continue as "
        f"algorithm={asked}; continue it with algorithm={trained}, or give a new hydra.run.dir to start an "
        f"algorithm={asked} run"
    )
    for overrides, out in (([], run_dir), ([f"trainer.resume={run_dir}"], branch)):  # in place, and branched off
        outcome = run_app("flockrl-train", [*ANY_ALGORITHM, *ALGORITHMS[asked], *overrides], out)
        assert outcome.code == 2 and outcome.stderr == f"flockrl: error: {said}\n", outcome.stderr


def learner(capacity: int = 25) -> ImitationLearner:
    policy = AggregationGNN(K=2, hidden=[4])
    return ImitationLearner(
        policy, obs_key=HISTORY, label_key=EXPERT_ACTION, action_key=ACTION, batch_size=5, capacity=capacity
    )


def round_steps(k: int, n: int = 10) -> TensorDict:
    history = torch.arange(n * 3 * 2 * 6, dtype=torch.float32).reshape(n, 3, 2, 6) + 1000 * k
    agents = TensorDict({"history": history}, [n, 3])
    privileged = TensorDict({"expert_action": history[..., 0, :2].clone()}, [n, 3])
    return TensorDict({"agents": agents, "privileged": privileged}, [n])


def test_the_buffer_comes_back_slot_for_slot_from_its_replay_files(tmp_path):
    live, log = learner(), checkpoint.ReplayLog(tmp_path, 25)
    for k in range(1, 8):  # 70 steps through 25 slots, rounds of 10
        live.add(round_steps(k))
        log.append(k, round_steps(k), "")
    assert len(list((tmp_path / "replay").iterdir())) <= 4  # rounds out of the window are gone
    again = learner()
    checkpoint.ReplayLog(tmp_path, 25).load(log.state_dict(), tmp_path, again.add)
    assert torch.equal(again.buffer[:]["agents", "history"], live.buffer[:]["agents", "history"])
    again.policy.load_state_dict(live.policy.state_dict())
    again.load_state_dict(live.state_dict())  # Adam's state and the batches' random stream
    assert again.update(3) == live.update(3)  # the same batches, drawn from the same slots
    live.add(round_steps(8))  # and it goes on in the same slots
    again.add(round_steps(8))
    assert torch.equal(again.buffer[:]["agents", "history"], live.buffer[:]["agents", "history"])


def test_a_kill_between_the_files_of_a_checkpoint_leaves_the_previous_one_whole(tmp_path):
    policy, log = AggregationGNN(K=2, hidden=[4]), checkpoint.ReplayLog(tmp_path, 25)
    config = {"collector": {"name": "dagger"}}
    log.append(1, round_steps(1), "")
    checkpoint.save(tmp_path, _state(policy, config, 1, collector={}, learner={}), log, "")
    log.append(2, round_steps(2), "")  # the next round's file is written ...
    (tmp_path / "checkpoint.pt.tmp").write_bytes(b"half a checkpoint")  # ... and the kill comes mid-commit
    path, data = resume.load_training(tmp_path)
    assert data["episode"] == 1 and data["replay"]["total"] == 10
    assert [f[:3] for f in data["replay"]["files"]] == [["replay/000000001.pt", 0, 10]]
    buffer = learner()
    checkpoint.ReplayLog(tmp_path, 25).load(data["replay"], tmp_path, buffer.add)
    assert len(buffer.buffer) == 10
    (tmp_path / "replay" / "000000001.pt").write_bytes(b"garbage")
    with pytest.raises(BadInput, match=r"replay/000000001.pt is damaged \(its zip layout does not read"):
        checkpoint.ReplayLog(tmp_path, 25).load(data["replay"], tmp_path, buffer.add)


def _state(policy, config: dict, episode: int, **training) -> dict:
    """A checkpoint's content, as a training run's state gives it."""
    return {
        "policy": {"arch": policy.config(), "state_dict": policy.state_dict()},
        "config": config,
        "episode": episode,
        **training,
    }


def test_a_full_disk_says_what_is_intact(tmp_path):
    policy, log = AggregationGNN(K=2, hidden=[4]), checkpoint.ReplayLog(tmp_path, 25)
    log.append(1, round_steps(1), "no checkpoint of this run was written yet")
    checkpoint.save(tmp_path, _state(policy, {}, 1, collector={}), log, "no checkpoint of this run was written yet")
    soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
    previous = signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit fails, as on a full disk
    resource.setrlimit(resource.RLIMIT_FSIZE, (20_000, hard))
    try:
        wide = AggregationGNN(K=2, hidden=[256, 256])  # its checkpoint does not fit
        last = "the last complete checkpoint, X at episode 1, is intact"
        with pytest.raises(
            BadInput, match=r"cannot write .*checkpoint.pt \(File too large\): free some space; the last"
        ):
            checkpoint.save(tmp_path, _state(wide, {}, 2, collector={}), log, last)
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))
        signal.signal(signal.SIGXFSZ, previous)
    assert torch.load(tmp_path / rundir.CHECKPOINT, weights_only=True)["episode"] == 1
    assert not (tmp_path / "checkpoint.pt.tmp").exists()


# -------------------------------------------------------------------- run directories
TINY = tiny_preset("eval.plots=false")
EVAL = [*TINY[:3], "eval.plots=false", "policy=local_expert"]


def test_nothing_another_run_wrote_is_overwritten(tmp_path):
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "metrics.jsonl").write_text("{}\n")
    outcome = run_app("flockrl-train", TINY, foreign)
    assert outcome.code == 2 and "holds metrics.jsonl but no run.json" in outcome.stderr

    evaluated = tmp_path / "evaluated"
    assert run_app("flockrl-eval", [*EVAL, "eval.episodes=1"], evaluated).code == 0
    before = (evaluated / "results.json").read_bytes()
    outcome = run_app("flockrl-eval", [*EVAL, "eval.episodes=1"], evaluated)
    assert outcome.code == 0 and (evaluated / "results.json").read_bytes() == before
    outcome = run_app("flockrl-eval", [*EVAL, "eval.episodes=2"], evaluated)
    assert (
        outcome.code == 2 and "holds a flockrl-eval run with another config (eval.episodes: 1 -> 2)" in outcome.stderr
    )
    outcome = run_app("flockrl-train", TINY, evaluated)
    assert outcome.code == 2 and "holds a flockrl-eval run: train into another hydra.run.dir" in outcome.stderr

    busy = tmp_path / "busy"
    with rundir.lock(busy):  # another run holds it
        outcome = run_app("flockrl-train", TINY, busy)
    assert outcome.code == 2 and f"is in use by another flockrl run (pid {os.getpid()}" in outcome.stderr


def test_a_damaged_checkpoint_gets_a_clear_error(tmp_path):
    assert run_app("flockrl-train", TINY, tmp_path).code == 0
    data = (tmp_path / "checkpoint.pt").read_bytes()
    (tmp_path / "results.json").unlink()  # not complete: a rerun continues
    (tmp_path / "checkpoint.pt").write_bytes(data[:300])
    outcome = run_app("flockrl-train", TINY, tmp_path)
    assert outcome.code == 2 and "checkpoint.pt is damaged (its zip layout does not read" in outcome.stderr
    assert "Traceback" not in outcome.stderr


#: The fused update's tanh those runs' first episodes had: torch's (flockrl.kernels' switch), bit for bit.
TORCH_PATHS = {"FLOCKRL_KERNELS": "off"}
#: A run the flockrl before the app-layer redesign wrote (checkpoint format 3: its collector's
#: state in TorchRL's layout), 4 episodes of this small setting.
FORMAT_3_RUN = Path(__file__).parent / "data" / "format3_run"
SMALL = [
    "threads=1",
    "env.compile=false",
    "scenario.n_agents=8",
    "scenario.max_steps=16",
    "eval.episodes=2",
    "eval.plots=false",
    "collector.num_envs=2",
    "trainer.updates_per_episode=5",
    "trainer.batch_size=4",
    "trainer.eval_every=2",
    "trainer.eval_episodes=2",
    "env.pair_kernel=off",  # the env those runs' first episodes had: the torch path, bit for bit
    "record=off",
]


def test_a_run_of_the_previous_checkpoint_format_continues_exactly(tmp_path):
    continued = tmp_path / "continued"
    shutil.copytree(FORMAT_3_RUN, continued)
    assert torch.load(continued / rundir.CHECKPOINT, weights_only=True)["flockrl_checkpoint"] == 3
    proc = run("flockrl-train", *SMALL, "trainer.episodes=6", f"hydra.run.dir={continued}", env=TORCH_PATHS)
    assert "continuing" in proc.stdout and "from episode 4 of 6" in proc.stdout
    uninterrupted = tmp_path / "uninterrupted"
    run("flockrl-train", *SMALL, "trainer.episodes=6", f"hydra.run.dir={uninterrupted}", env=TORCH_PATHS)
    wa, wb = (
        torch.load(d / rundir.CHECKPOINT, weights_only=True)["policy"]["state_dict"] for d in (uninterrupted, continued)
    )
    assert all(torch.equal(wa[k], wb[k]) for k in wa)
    assert metrics(uninterrupted) == metrics(continued)


#: A run the flockrl before the privileged group wrote (54bf7a1: checkpoint format 4, every key
#: under "agents"), 4 episodes of the small setting, with its archive (record.topics=training).
FORMAT_4_RUN = Path(__file__).parent / "data" / "format4_run"


def test_a_run_and_an_archive_written_before_the_privileged_group_continue_read_and_train(tmp_path):
    continued = tmp_path / "continued"
    shutil.copytree(FORMAT_4_RUN, continued)
    assert torch.load(continued / rundir.CHECKPOINT, weights_only=True)["flockrl_checkpoint"] == 4
    args = [*SMALL[:-1], "record.topics=training", "trainer.episodes=6"]
    proc = run("flockrl-train", *args, f"hydra.run.dir={continued}", env=TORCH_PATHS)
    assert "continuing" in proc.stdout and "from episode 4 of 6" in proc.stdout
    uninterrupted = tmp_path / "uninterrupted"
    run("flockrl-train", *args, f"hydra.run.dir={uninterrupted}", env=TORCH_PATHS)
    wa, wb = (
        torch.load(d / rundir.CHECKPOINT, weights_only=True)["policy"]["state_dict"] for d in (uninterrupted, continued)
    )
    assert all(torch.equal(wa[k], wb[k]) for k in wa)
    assert metrics(uninterrupted) == metrics(continued)
    # Its archive reads in today's layout, bit for bit what today's flockrl records of the same rounds ...
    old = list(iter_episodes(FORMAT_4_RUN / "archive.mcap", source="dagger"))
    new = list(iter_episodes(uninterrupted / "archive.mcap", source="dagger"))[: len(old)]
    assert len(old) == 4 and ("privileged", "expert_action") in old[0].keys(True)
    for a, b in zip(old, new):
        assert set(a.keys(True, True)) == set(b.keys(True, True))
        assert all(torch.equal(a[k], b[k]) for k in a.keys(True, True))
    # ... and trains a policy offline.
    offline = tmp_path / "offline"
    run(
        "flockrl-train",
        *[arg for arg in SMALL if not arg.startswith("collector.")],
        "collector=offline",
        f"archive={FORMAT_4_RUN / 'archive.mcap'}",
        f"hydra.run.dir={offline}",
    )
    assert json.loads((offline / "results.json").read_text())["controllers"]["gnn"]["cost_mean"] > 0
