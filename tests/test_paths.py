"""Every path an app writes is checked before any work, with one line naming its option; a folder
holding anything but a run (or what Hydra writes for the job) is not written into; a folder of
symbolically linked runs is a folder of runs, for flockrl-eval, flockrl-report and the reader."""

import os
from pathlib import Path

import pytest

from flockrl.archive import cli as archive_cli
from flockrl.archive import iter_episodes
from tests.bad_inputs import TINY, TINY_EVAL, run_app


def error_line(outcome) -> str:
    said = [line for line in outcome.stderr.splitlines() if line.startswith("flockrl")]
    assert outcome.code == 2 and len(said) == 1 and said[0].startswith("flockrl: error: "), outcome.stderr
    assert "Traceback" not in outcome.stderr
    return said[0]


@pytest.mark.parametrize(
    "where, said",
    [
        ("file", "is a file, not a directory: give a directory"),
        ("under_a_file", "is a file): give another hydra.run.dir"),
        ("/proc/flockrl-no-such/run", "cannot be created (No such file or directory)"),
    ],
)
def test_a_run_directory_that_cannot_be_made_is_one_line(tmp_path, where, said):
    (tmp_path / "file").write_text("x")
    path = {"file": tmp_path / "file", "under_a_file": tmp_path / "file" / "run"}.get(where, where)
    outcome = run_app("flockrl-train", [*TINY, f"hydra.run.dir={path}"], tmp_path / "unused")
    line = error_line(outcome)
    assert line.startswith(f"flockrl: error: hydra.run.dir='{path}' ") and said in line


def test_a_sweep_directory_that_is_a_file_is_one_line(tmp_path):
    (tmp_path / "file").write_text("x")
    argv = ["-m", *TINY, "trainer.lr=1e-3,1e-4", f"hydra.sweep.dir={tmp_path / 'file'}"]
    outcome = run_app("flockrl-train", [*argv, "hydra.run.dir=unused"], tmp_path)
    assert "hydra.sweep.dir=" in error_line(outcome) and "is a file" in error_line(outcome)


def test_an_archive_path_that_cannot_be_written_is_refused_before_any_work(tmp_path):
    out = tmp_path / "run"
    outcome = run_app("flockrl-train", [*TINY, "record.enabled=true", "record.path=/proc/version/a.mcap"], out)
    assert "record.path='/proc/version/a.mcap' cannot be created (/proc/version is a file)" in error_line(outcome)
    assert not (out / "run.json").exists()  # nothing was started


def test_render_to_a_place_that_cannot_be_written_is_one_line(tiny_run, capsys):
    with pytest.raises(SystemExit) as stop:
        archive_cli.main(["render", str(tiny_run / "archive.mcap"), "--out", "/proc/flockrl-no-such/flock.gif"])
    err = capsys.readouterr().err
    assert stop.value.code == 2 and err.count("\n") == 1 and "Traceback" not in err
    assert err.startswith("flockrl-archive: error: --out='/proc/flockrl-no-such/flock.gif' cannot be created")


def test_a_folder_with_foreign_files_and_no_run_json_is_not_written_into(tmp_path):
    for name, make in [("notes.txt", Path.write_text), (".DS_Store", Path.write_text), ("data", None)]:
        folder = tmp_path / name.strip(".")
        folder.mkdir()
        (folder / name).mkdir() if make is None else make(folder / name, "mine")
        before = sorted(os.listdir(folder))
        line = error_line(run_app("flockrl-train", TINY, folder))
        assert f"holds {name} but no run.json" in line and "does not write into them" in line
        assert sorted(os.listdir(folder)) == before  # nothing written there, not even Hydra's files
    hydras = tmp_path / "hydras"  # what Hydra and a killed start leave is no foreign file
    hydras.mkdir()
    (hydras / ".flockrl.lock").write_text("pid 1 on elsewhere\n")
    (hydras / "run.json.tmp").write_text("{")
    assert run_app("flockrl-train", TINY, hydras).code == 0


def test_a_folder_of_symlinked_runs_is_searched(tiny_run, tmp_path):
    runs = tmp_path / "runs"
    runs.mkdir()
    os.symlink(tiny_run, runs / "k3")
    os.symlink(runs, runs / "loop")  # a loop costs nothing
    outcome = run_app("flockrl-eval", [*TINY_EVAL, f"checkpoint={runs}", "policy.K=3"], tmp_path / "eval")
    assert outcome.code == 0, outcome.stderr
    assert [int(e["episode"][0]) for e in iter_episodes(runs, source="dagger")] == [0, 1]
    from flockrl.app.results.report import report

    assert report(runs, figure_view=False)["jobs"] == 1
