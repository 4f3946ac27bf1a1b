"""Watching a flock: an archive's episode as an animated GIF, frame count read back with PIL."""

import math

import pytest
from matplotlib import animation
from PIL import Image

from flockrl.archive import ArchiveWriter, Recorder, cli, read_archive
from flockrl.archive.render import RENDER_KEYS, default_every, render_episode
from flockrl.errors import BadInput
from flockrl.keys import EXPERT_ACTION, Aggregation
from flockrl.learn.experts import GlobalExpert, LocalExpert
from flockrl.sim.env import FlockingEnv
from tests.cli import run

STEPS = 10


def render(capsys, *args) -> tuple[int, str, str]:
    """``flockrl-archive render ARGS`` in this process: exit status, stdout, stderr."""
    with pytest.raises(SystemExit) as exit:
        cli.main(["render", *map(str, args)])
    out = capsys.readouterr()
    return exit.value.code, out.out, out.err


def frames_of(path) -> int:
    with Image.open(path) as gif:
        return gif.n_frames


@pytest.fixture(scope="module")
def archive(tmp_path_factory):
    """Episodes 0, 1 by the global expert (source "a"), 2 by the local expert (source "b")."""
    path = tmp_path_factory.mktemp("render") / "run" / "archive.mcap"
    with ArchiveWriter(path, topics="training") as writer:
        for source, policy, envs in (("a", GlobalExpert(), 2), ("b", LocalExpert(), 1)):
            env = FlockingEnv(
                num_envs=envs, n_agents=12, max_steps=STEPS, aggregation=Aggregation(K=1), seed=len(source)
            )
            record = Recorder(
                writer,
                env.scenario,
                source=source,
                policy=source,
                label_key=EXPERT_ACTION,
                aggregation=Aggregation(1, "mean"),
                episode_steps=STEPS,
                expert_acts=True,
            )
            record(env.rollout(STEPS, policy))
    return path


def test_render_writes_the_frames_asked_for(archive, tmp_path, capsys):
    out = tmp_path / "flock.gif"
    proc = run("flockrl-archive", "render", archive.parent, "--episode", "1", "--every", "3", "--out", out)
    assert frames_of(out) == math.ceil(STEPS / 3) == 4
    assert "4 frames (every 3 steps) of episode 1 (a)" in proc.stdout
    assert render(capsys, archive, "--source", "b", "--every", "1", "--fps", "5", "--out", out)[0] == 0
    with Image.open(out) as gif:
        assert gif.n_frames == STEPS and gif.info["duration"] == 200
    code, stdout, _ = render(capsys, archive, "--source", "b", "--out", out)  # the default stride
    assert code == 0 and "of episode 2 (b)" in stdout
    assert frames_of(out) == math.ceil(STEPS / default_every(STEPS))


def test_render_episode_takes_a_tensordict(archive, tmp_path):
    episode = read_archive(archive, episodes=[0], keys=RENDER_KEYS)[0]
    assert render_episode(episode, tmp_path / "a.gif", radius=1.0, every=2, title="links drawn") == 5
    assert render_episode(episode, tmp_path / "b.gif", every=5) == frames_of(tmp_path / "b.gif") == 2
    with pytest.raises(BadInput, match="every=0 is not allowed"):
        render_episode(episode, tmp_path / "c.gif", every=0)
    with pytest.raises(BadInput, match="out='.*c.png' is not allowed"):
        render_episode(episode, tmp_path / "c.png")
    with pytest.raises(BadInput, match="the episode has no"):
        render_episode(episode.exclude(("privileged", "velocity")), tmp_path / "c.gif")
    if animation.writers.is_available("ffmpeg"):
        assert render_episode(episode, tmp_path / "a.mp4") == STEPS and (tmp_path / "a.mp4").stat().st_size > 0
    else:
        with pytest.raises(BadInput, match="an .mp4 needs ffmpeg"):
            render_episode(episode, tmp_path / "a.mp4")


def test_render_says_what_is_missing(archive, tmp_path, capsys):
    code, _, err = render(capsys, archive, "--episode", "7", "--out", tmp_path / "x.gif")
    assert code == 2 and err.startswith("flockrl-archive: error: ") and "holds no intact episode 7" in err
    code, _, err = render(capsys, archive, "--source", "c", "--out", tmp_path / "x.gif")
    assert code == 2 and "of source 'c'" in err and len(err.splitlines()) == 1
