"""Files a run reads back prove their integrity: a damaged checkpoint, replay file, run.json,
metrics.jsonl or results.json is named as damaged, with what is intact and how to go on, never
used (nor misdiagnosed as diverged weights); a file an older flockrl wrote is read unverified."""

import json
import random
import shutil
import struct
import zipfile
from pathlib import Path

import pytest
import torch

from flockrl import files
from flockrl.app import rundir
from tests.bad_inputs import run_app
from tests.test_resume import assert_same_run

RUN = [
    "threads=1",
    "env.compile=false",
    "scenario.n_agents=6",
    "scenario.max_steps=6",
    "trainer.episodes=4",
    "trainer.updates_per_episode=5",
    "trainer.batch_size=4",
    "trainer.buffer_capacity=40",
    "trainer.eval_every=2",
    "trainer.eval_episodes=1",
    "eval.episodes=2",
    "eval.baselines=[local_expert]",
    "eval.plots=false",
]


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """A complete run of four rounds."""
    out = tmp_path_factory.mktemp("reference")
    outcome = run_app("flockrl-train", RUN, out)
    assert outcome.code == 0, outcome.stderr
    return out


def unfinished(reference: Path, tmp_path: Path) -> Path:
    """A copy of the run that has still its final test to do (a rerun continues from its checkpoint)."""
    out = tmp_path / "run"
    shutil.copytree(reference, out)
    (out / "results.json").unlink()
    return out


def damage_inside(path: Path, n: int = 3000, seed: int = 0) -> None:
    """Random bytes over the largest tensor of a torch.save file: torch.load still reads it."""
    data = bytearray(path.read_bytes())
    with zipfile.ZipFile(path) as archive:
        tensors = [info for info in archive.infolist() if "/data/" in info.filename]  # not the pickle
        record = max(tensors, key=lambda info: info.file_size)
    name_length, extra_length = struct.unpack("<HH", data[record.header_offset + 26 : record.header_offset + 30])
    start = record.header_offset + 30 + name_length + extra_length
    n = min(n, record.file_size)
    data[start : start + n] = random.Random(seed).randbytes(n)
    path.write_bytes(data)


def error_line(outcome) -> str:
    lines = [line for line in outcome.stderr.splitlines() if line.strip() and not line.startswith("\r")]
    assert outcome.code == 2 and len(lines) == 1 and lines[0].startswith("flockrl: error: "), outcome.stderr
    return lines[0]


def test_a_damaged_replay_file_is_named_not_diagnosed_as_diverged_weights(reference, tmp_path):
    out = unfinished(reference, tmp_path)
    replay = out / "replay" / "000000001.pt"
    damage_inside(replay)
    assert torch.load(replay, weights_only=True)["steps"]  # what torch.load alone would have used
    line = error_line(run_app("flockrl-train", RUN, out))
    assert (
        f"the replay file {replay}, which its checkpoint {out / 'checkpoint.pt'} (episode 4) needs, is damaged" in line
    )
    assert "the CRC-32 of its record" in line and "does not check" in line
    assert "no other checkpoint of this run is intact: give a new hydra.run.dir to start again" in line
    assert "nan" not in line and "lr" not in line


def test_a_replay_file_replaced_by_another_sound_one_is_named_too(reference, tmp_path):
    out = unfinished(reference, tmp_path)
    shutil.copy(out / "replay" / "000000002.pt", out / "replay" / "000000001.pt")  # sound, but not the one recorded
    line = error_line(run_app("flockrl-train", RUN, out))
    assert "000000001.pt, which its checkpoint" in line and "its SHA-256 is not the one its checkpoint recorded" in line


def test_a_damaged_checkpoint_is_named_and_the_previous_one_redoes_the_last_round_exactly(reference, tmp_path):
    out = unfinished(reference, tmp_path)
    damage_inside(out / rundir.CHECKPOINT)
    assert torch.load(out / rundir.CHECKPOINT, weights_only=True)["episode"] == 4  # torch.load alone reads it
    previous = out / rundir.PREVIOUS_CHECKPOINT
    line = error_line(run_app("flockrl-train", RUN, out))
    assert f"{out / rundir.CHECKPOINT} is damaged (the CRC-32 of its record" in line
    assert f"the previous checkpoint, {previous} at episode 3, is intact with its replay files" in line
    assert f"(mv {previous} {out / rundir.CHECKPOINT})" in line

    evaluated = run_app("flockrl-eval", [*RUN[:4], f"checkpoint={out}", "eval.plots=false"], tmp_path / "eval")
    assert f"evaluate it with checkpoint={previous}" in error_line(evaluated)

    previous.replace(out / rundir.CHECKPOINT)  # what the line says to do
    outcome = run_app("flockrl-train", RUN, out)
    assert outcome.code == 0 and "from episode 3 of 4" in outcome.stdout, outcome.stderr
    assert_same_run(reference, out)  # the last round redone, to the bit


def test_a_damaged_manifest_metrics_or_results_file_is_named(reference, tmp_path):
    out = unfinished(reference, tmp_path)
    metrics = (out / "metrics.jsonl").read_text()
    (out / "metrics.jsonl").write_text(metrics.replace('"episode": 2', '"episode": 7', 1))
    line = error_line(run_app("flockrl-train", RUN, out))
    assert f"{out / 'metrics.jsonl'} is damaged (its SHA-256 is not the one the checkpoint recorded)" in line
    assert f"trainer.resume={out}" in line

    (out / "metrics.jsonl").write_text(metrics)
    manifest = (out / "run.json").read_text()
    (out / "run.json").write_text(manifest.replace('"n_agents": 6', '"n_agents": 7'))
    line = error_line(run_app("flockrl-train", RUN, out))
    assert f"{out / 'run.json'} is damaged (its SHA-256 does not check" in line

    complete = tmp_path / "complete"
    shutil.copytree(reference, complete)
    text = (complete / "results.json").read_text()
    (complete / "results.json").write_text(text.replace('"cost_mean": ', '"cost_mean": 1', 1))
    line = error_line(run_app("flockrl-train", RUN, complete))
    assert f"{complete / 'results.json'} is damaged (its SHA-256 is not the one run.json records)" in line


def test_every_file_a_run_reads_back_carries_a_checksum(reference):
    manifest = json.loads((reference / "run.json").read_text())
    assert files.unseal((reference / "run.json").read_text())[1] is True
    assert manifest["results"] == files.digest((reference / "results.json").read_bytes())
    data = torch.load(reference / rundir.CHECKPOINT, weights_only=True)
    assert data["metrics"] == rundir.metrics_state(reference)
    for name, _, _, sha256 in data["replay"]["files"]:
        assert files.digest((reference / name).read_bytes()) == sha256
    for path in [reference / rundir.CHECKPOINT, *sorted((reference / "replay").iterdir())]:
        assert files.zip_damage(path.read_bytes()) is None
        with zipfile.ZipFile(path) as archive:
            assert all(info.CRC for info in archive.infolist() if info.file_size)


def test_a_file_an_older_flockrl_wrote_is_read_unverified(reference, tmp_path):
    out = unfinished(reference, tmp_path)
    manifest = json.loads((out / "run.json").read_text())
    (out / "run.json").write_text(json.dumps({"app": manifest["app"], "config": manifest["config"]}))  # no checksum
    data = torch.load(out / rundir.CHECKPOINT, weights_only=True)
    data["replay"]["files"] = [f[:3] for f in data["replay"]["files"]]  # format 4: no SHA-256 per replay file
    data["flockrl_checkpoint"] = 4
    del data["metrics"]
    torch.save(data, out / rundir.CHECKPOINT)
    outcome = run_app("flockrl-train", RUN, out)
    assert outcome.code == 0 and "from episode 4 of 4" in outcome.stdout, outcome.stderr
