"""Faults, each ending in one clear line with nothing lost: a full disk (ENOSPC), a failing fsync
and a failing rename anywhere on the write path (injected through flockrl.files' seam: no
LD_PRELOAD), SIGINT and SIGTERM, a Slurm requeue inside a sweep and the sweep rerun, the Ray
back-end stopped and continued, a scenario plugin that fails to import. "Nothing lost": the
same command again continues to the uninterrupted run's weights, metrics, archive and results."""

import errno
import importlib.util
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from flockrl import files
from flockrl.app import rundir
from tests.bad_inputs import run_app
from tests.cli import BIN, run
from tests.test_resume import assert_same_run

RUN = [
    "threads=1",
    "env.compile=false",
    "scenario.n_agents=6",
    "scenario.max_steps=6",
    "trainer.episodes=12",
    "trainer.updates_per_episode=5",
    "trainer.batch_size=4",
    "trainer.buffer_capacity=40",
    "trainer.eval_every=4",
    "trainer.eval_episodes=1",
    "eval.episodes=2",
    "eval.baselines=[local_expert]",
    "eval.plots=false",
]


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The uninterrupted run."""
    out = tmp_path_factory.mktemp("reference")
    outcome = run_app("flockrl-train", RUN, out)
    assert outcome.code == 0, outcome.stderr
    return out


def lines(stderr: str) -> list[str]:
    """What the app said (the progress bar's redraws left out)."""
    return [said for line in stderr.splitlines() if (said := line.rsplit("\r", 1)[-1]).startswith("flockrl")]


def _path(call: str, args) -> str:
    if call == "replace":
        return str(args[1])
    return str(getattr(args[0], "name", ""))


def inject(monkeypatch, call: str, target: str, nth: int, code: int) -> None:
    """Fail the ``nth`` call of ``flockrl.files.<call>`` on a path holding ``target`` with ``code``."""
    real, seen = getattr(files, call), []

    def faulty(*args):
        path = _path(call, args)
        if target in path:
            seen.append(path)
            if len(seen) == nth:
                raise OSError(code, os.strerror(code), path)
        return real(*args)

    monkeypatch.setattr(files, call, faulty)


FAULTS = [
    # (the call that fails, on which file, its n-th time, the error, what the one line says was intact)
    ("write", "checkpoint.pt", 5, errno.ENOSPC, "the last complete checkpoint, {out}/checkpoint.pt at episode 4"),
    ("write", "replay/", 6, errno.ENOSPC, "the last complete checkpoint, {out}/checkpoint.pt at episode 5"),
    ("write", "metrics.jsonl", 7, errno.ENOSPC, "the last complete checkpoint, {out}/checkpoint.pt at episode 6"),
    ("write", "run.json", 1, errno.ENOSPC, ""),
    ("write", "results.json", 1, errno.ENOSPC, "nothing else is lost: run the same command again"),
    ("fsync", "checkpoint.pt", 3, errno.EIO, "the last complete checkpoint, {out}/checkpoint.pt at episode 2"),
    ("fsync", "replay/", 2, errno.EIO, "the last complete checkpoint, {out}/checkpoint.pt at episode 1"),
    ("replace", "checkpoint.pt", 4, errno.EACCES, "the last complete checkpoint, {out}/checkpoint.pt at episode 3"),
    ("replace", "replay/", 1, errno.EIO, "no checkpoint of this run was written yet"),
]


@pytest.mark.parametrize("call, target, nth, code, intact", FAULTS, ids=[f"{f[0]}-{f[1]}" for f in FAULTS])
def test_a_failing_write_ends_in_one_line_and_the_rerun_loses_nothing(
    reference, tmp_path, monkeypatch, call, target, nth, code, intact
):
    out = tmp_path / "run"
    with monkeypatch.context() as patch:
        inject(patch, call, target, nth, code)
        outcome = run_app("flockrl-train", RUN, out)
    said = lines(outcome.stderr)
    assert outcome.code == 2 and len(said) == 1, outcome.stderr
    assert said[0].startswith("flockrl: error: cannot write ") and f"({os.strerror(code)})" in said[0], said[0]
    assert intact.format(out=out) in said[0]
    assert "Traceback" not in outcome.stderr
    assert not list(out.glob("*.tmp")) and not list(out.glob("replay/*.tmp"))  # nothing half-written left
    again = run_app("flockrl-train", RUN, out)
    assert again.code == 0, again.stderr
    assert_same_run(reference, out)


def test_a_full_disk_under_the_archive_stops_the_recording_not_the_run(reference, tmp_path, monkeypatch):
    out = tmp_path / "run"
    with monkeypatch.context() as patch:
        inject(patch, "write", "archive.mcap", 12, errno.ENOSPC)  # mid-run, past the writer's start
        outcome = run_app("flockrl-train", RUN, out)
    said = lines(outcome.stderr)
    assert outcome.code == 0 and len(said) == 1, outcome.stderr
    assert "No space left on device" in said[0] and "recording stopped, the run goes on" in said[0]
    for name in ("checkpoint.pt",):  # the training is the uninterrupted one's
        a, b = (torch.load(d / name, weights_only=True)["policy"]["state_dict"] for d in (reference, out))
        assert all(torch.equal(a[k], b[k]) for k in a)
    ra, rb = (json.loads((d / "results.json").read_text())["controllers"] for d in (reference, out))
    assert {k: v["costs"] for k, v in ra.items()} == {k: v["costs"] for k, v in rb.items()}


# ------------------------------------------------------------------------------ signals
def start(out: Path, *args, env=None) -> subprocess.Popen:
    command = [str(BIN / "flockrl-train"), *RUN, *args, f"hydra.run.dir={out}"]
    return subprocess.Popen(
        command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env={**os.environ, **(env or {})}
    )


def rows(out: Path) -> int:
    path = out / "metrics.jsonl"
    return path.read_text().count("\n") if path.is_file() else 0


def wait_for_rows(proc, out: Path, n: int, timeout: float = 600) -> None:
    deadline = time.monotonic() + timeout
    while rows(out) < n and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.02)
    assert proc.poll() is None, f"the run ended before {n} rounds: {proc.communicate()[1][-2000:]}"


@pytest.mark.parametrize("stop", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_a_stop_signal_ends_the_round_with_one_line_and_the_rerun_loses_nothing(reference, tmp_path, stop):
    proc = start(tmp_path)
    wait_for_rows(proc, tmp_path, 3)
    proc.send_signal(stop)
    _, stderr = proc.communicate(timeout=600)
    done = rows(tmp_path)
    assert proc.returncode == 128 + stop and 3 <= done < 12, stderr
    assert lines(stderr) == [
        f"flockrl: stopped by {stop.name}; the last complete checkpoint, {tmp_path / 'checkpoint.pt'} at episode "
        f"{done}, is intact; run the same command again to continue"
    ]
    proc = run("flockrl-train", *RUN, f"hydra.run.dir={tmp_path}")
    assert f"from episode {done} of 12" in proc.stdout
    assert_same_run(reference, tmp_path)


# --------------------------------------------------------------------------- a Slurm sweep
def test_a_slurm_sweep_with_a_job_requeued_and_then_rerun_loses_nothing(reference, tmp_path):
    command = [str(BIN / "flockrl-train"), "-m", "hydra/launcher=slurm_local", *RUN, "policy.K=2,3"]
    command.append(f"hydra.sweep.dir={tmp_path}")
    sweep = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    job = tmp_path / "1"  # policy.K=3: the reference's
    wait_for_rows(sweep, job, 3)
    pid = int((job / rundir.LOCK).read_text().split()[1])
    os.kill(pid, signal.SIGUSR2)  # submitit's preemption: checkpoint and requeue
    _, stderr = sweep.communicate(timeout=900)
    assert sweep.returncode == 0, stderr[-3000:]
    log = "\n".join(p.read_text() for p in tmp_path.glob(".submitit/*/*_log.*"))
    assert "Requeued job" in log and "continuing" in log
    assert_same_run(reference, job)
    assert (tmp_path / "0" / "results.json").is_file()
    before = {d: (d / "results.json").read_bytes() for d in (tmp_path / "0", job)}
    run("flockrl-train", *command[1:])  # the sweep requeued whole (its jobs are the launcher's processes)
    logs = "\n".join(p.read_text() for p in tmp_path.glob(".submitit/*/*_log.out"))
    assert logs.count("holds this run complete") >= 2
    assert {d: (d / "results.json").read_bytes() for d in before} == before


# --------------------------------------------------------------------------------- Ray
@pytest.mark.slow
@pytest.mark.skipif(importlib.util.find_spec("ray") is None, reason="Ray is not installed (pip install 'flockrl[ray]')")
def test_a_run_collected_on_ray_stopped_by_sigterm_continues_exactly(tmp_path):
    workers = ["collector.backend=ray", "collector.num_workers=2", "collector.num_envs=1"]
    uninterrupted = tmp_path / "uninterrupted"
    run("flockrl-train", *RUN, *workers, f"hydra.run.dir={uninterrupted}")
    stopped = tmp_path / "stopped"
    proc = start(stopped, *workers)
    wait_for_rows(proc, stopped, 4)
    proc.send_signal(signal.SIGTERM)
    _, stderr = proc.communicate(timeout=600)
    assert proc.returncode == 128 + signal.SIGTERM, stderr[-3000:]
    assert lines(stderr)[-1].startswith("flockrl: stopped by SIGTERM; the last complete checkpoint")
    run("flockrl-train", *RUN, *workers, f"hydra.run.dir={stopped}")
    assert_same_run(uninterrupted, stopped)


# ----------------------------------------------------------------- a plugin that fails to import
def broken_plugin(root: Path, source: str) -> dict:
    """A scenario plugin ``broken`` whose module is ``source``; the environment that installs it."""
    dist = root / "broken_plugin-0.0.dist-info"
    dist.mkdir(parents=True, exist_ok=True)
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: broken-plugin\nVersion: 0.0\n")
    (dist / "entry_points.txt").write_text("[flockrl.scenarios]\nbroken = broken_scenario:Broken\n")
    (root / "broken_scenario.py").write_text(source)
    return {"PYTHONPATH": str(root), "FLOCKRL_CACHE_DIR": str(root / "cache")}


RING = (Path(__file__).parents[1] / "plugins" / "flockrl-ring" / "flockrl_ring.py").read_text()


def test_a_scenario_plugin_that_fails_to_import_is_one_line_and_its_run_continues_once_fixed(tmp_path, monkeypatch):
    env = broken_plugin(tmp_path / "site", RING.replace("class Ring(Scenario)", "class Broken(Scenario)"))
    args = ["scenario=broken", *RUN[1:4], "trainer.episodes=6", "trainer.updates_per_episode=2", "eval.plots=false"]
    out = tmp_path / "run"
    proc = subprocess.Popen(
        [str(BIN / "flockrl-train"), *args, "threads=1", f"hydra.run.dir={out}"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env={**os.environ, **env},
    )  # fmt: skip
    wait_for_rows(proc, out, 2)
    proc.send_signal(signal.SIGTERM)
    proc.communicate(timeout=600)
    done = rows(out)
    # The apps below run in this process, the plugin installed here as PYTHONPATH installs it for a process.
    monkeypatch.syspath_prepend(env["PYTHONPATH"])
    cache = {"FLOCKRL_CACHE_DIR": env["FLOCKRL_CACHE_DIR"]}

    def install(source: str) -> None:  # the plugin's new source, imported afresh by the next app
        (tmp_path / "site" / "broken_scenario.py").write_text(source)
        sys.modules.pop("broken_scenario", None)
        importlib.invalidate_caches()

    from flockrl.errors import PluginError
    from flockrl.sim.plugins import load_plugin

    try:
        for failure in ("raise RuntimeError('the plugin is broken')\n", "def broken(:\n", "import no_such_module\n"):
            install(failure)
            failed = run("flockrl-train", *args, "threads=1", f"hydra.run.dir={out}", env=cache, ok=False)
            said = lines(failed.stderr)
            assert failed.returncode == 2 and len(said) == 1 and "Traceback" not in failed.stderr, failed.stderr
            assert said[0].startswith(
                "flockrl: error: scenario plugin 'broken' (entry point 'broken_scenario:Broken' in group "
                "'flockrl.scenarios') failed to import: "
            )
            other = run("flockrl-eval", "policy=local_expert", *RUN[1:4], "eval.episodes=1", "eval.baselines=[]",
                        f"hydra.run.dir={tmp_path / f'other{len(failure)}'}", env=cache)  # fmt: skip
            assert lines(other.stderr) == [said[0].replace("flockrl: error: ", "flockrl: ")]  # the others work, once
            with pytest.raises(PluginError, match="scenario plugin 'broken' .* failed to import"):
                load_plugin("broken")  # the library says the same
        assert rows(out) == done and rundir.CHECKPOINT in os.listdir(out)  # nothing was touched
        install(RING.replace("class Ring(Scenario)", "class Broken(Scenario)"))
        fixed = run("flockrl-train", *args, "threads=1", f"hydra.run.dir={out}", env=cache)
        assert f"from episode {done} of 6" in fixed.stdout and (out / "results.json").is_file()
    finally:
        sys.modules.pop("broken_scenario", None)
