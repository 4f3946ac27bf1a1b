"""Watching a flock: one episode as an animated GIF (or an MP4, where ffmpeg is installed).

:func:`render_episode` draws an episode TensorDict ``[T]`` as the reader (or a collector) gives
it, so an evaluation can call it too; ``flockrl-archive render`` draws one episode of an archive.
It stays readable and affordable at 10,000 agents: the marker size shrinks with N, at most
:data:`MAX_ARROWS` velocity arrows are drawn (every k-th agent), the communication links only
up to :data:`MAX_LINKS_AGENTS` agents, and the view is a window of fixed size that follows the
flock's centre. GIF frames are kept as 8-bit palette images (a quarter of the RGB memory); an
MP4 streams to ffmpeg.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from matplotlib import animation
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import LineCollection
from matplotlib.figure import Figure
from PIL import Image
from tensordict import TensorDictBase

from flockrl import rules
from flockrl.archive.foxglove import communication_links
from flockrl.errors import BadInput, check, number
from flockrl.files import why, writable
from flockrl.keys import DT, POSITION, STEP_COUNT, VELOCITY
from flockrl.sim.flocking import velocity_variance

#: What :func:`render_episode` reads of an episode.
RENDER_KEYS = [POSITION, VELOCITY, STEP_COUNT, ("next", DT)]
MAX_ARROWS = 500
#: Above this many agents the links would cover the view: they are left out (``links=True`` forces them).
MAX_LINKS_AGENTS = 1000
#: The default frame count: ``every`` is chosen so that an episode gives at most this many frames.
DEFAULT_FRAMES = 100
#: Arrows are velocity times a fixed time: the one that makes the median first speed this share of the view.
ARROW_SHARE = 0.04
FORMATS = (".gif", ".mp4")


def default_every(steps: int) -> int:
    return max(1, math.ceil(steps / DEFAULT_FRAMES))


def render_episode(
    episode: TensorDictBase,
    out: str | Path,
    *,
    radius: float | None = None,
    every: int = 1,
    fps: float = 20.0,
    title: str = "",
    links: bool | None = None,
    size: float = 6.0,
    dpi: int = 100,
) -> int:
    """Draw ``episode`` (``[T]``: positions, velocities, ``step_count``, ``("next", "dt")``) to ``out``.

    Args:
        radius: the communication radius; with it, the links are drawn (up to
            :data:`MAX_LINKS_AGENTS` agents unless ``links`` says otherwise).
        every: draw every ``every``-th step.
        fps: frames per second of the animation.
        title: the title's first part (the step, the time and the velocity variance follow).
        size, dpi: the square figure's side in inches, and its resolution.

    Returns the number of frames written.
    """
    positive = rules.Rule(lambda v: number(v, 0.0, above=True), "a finite number > 0")
    check(
        "",
        [
            (rules.instance(TensorDictBase, "an episode TensorDict [T] (as the reader gives it)"), "episode", episode),
            (rules.PATH, "out", out),
            (rules.Rule(lambda v: Path(v).suffix in FORMATS, f"a file ending in one of {FORMATS}"), "out", str(out)),
            (positive.or_none("no links"), "radius", radius),
            (rules.counted("1: every step"), "every", every),
            (positive, "fps", fps),
            (rules.instance(str, "a string"), "title", title),
            (rules.FLAG.or_none("up to MAX_LINKS_AGENTS agents"), "links", links),
            (positive, "size", size),
            (rules.COUNT, "dpi", dpi),
        ],
    )
    out = writable(out, "out")  # before any frame is drawn
    missing = [key for key in RENDER_KEYS if key not in episode.keys(True)]
    if missing:
        raise BadInput(f"the episode has no {missing}: render_episode needs {RENDER_KEYS}")
    if out.suffix == ".mp4" and not animation.writers.is_available("ffmpeg"):
        raise BadInput(f"out={str(out)!r}: an .mp4 needs ffmpeg, which matplotlib does not find here; write a .gif")
    position = episode[POSITION].detach().cpu().numpy()
    velocity = episode[VELOCITY].detach().cpu()
    T, N = position.shape[:2]
    frames = np.arange(0, T, every)
    dt = episode["next", DT].detach().cpu().double().reshape(T).numpy()
    steps = episode[STEP_COUNT].detach().cpu().reshape(T).numpy()
    seconds = steps[0] * dt[0] + np.concatenate([[0.0], np.cumsum(dt)[:-1]])
    variance = velocity_variance(velocity).numpy()
    velocity = velocity.numpy()

    centre = position.mean(1)  # [T, 2]: the view follows it
    half = max(float(np.abs(position[frames] - centre[frames, None]).max()) * 1.05, 1.0)
    fig = Figure(figsize=(size, size), dpi=dpi)
    canvas = FigureCanvasAgg(fig)
    ax = fig.add_axes((0.12, 0.09, 0.84, 0.84))
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    width_points = 0.84 * size * 72
    marker = float(np.clip((0.5 * width_points / math.sqrt(N)) ** 2, 0.3, 30.0))  # area in points^2
    draw_links = radius is not None and (links if links is not None else N <= MAX_LINKS_AGENTS)
    graph = LineCollection([], colors="0.75", linewidths=0.5, zorder=1)
    ax.add_collection(graph)
    flock = ax.scatter(position[0, :, 0], position[0, :, 1], s=marker, c="tab:blue", linewidths=0, zorder=2)
    arrowed = np.arange(0, N, math.ceil(N / MAX_ARROWS))
    speed = np.sqrt((velocity[0] ** 2).sum(-1))
    arrow_seconds = ARROW_SHARE * 2 * half / max(float(np.median(speed)), 1e-6)
    arrows = ax.quiver(
        position[0, arrowed, 0],
        position[0, arrowed, 1],
        velocity[0, arrowed, 0],
        velocity[0, arrowed, 1],
        angles="xy",
        scale_units="xy",
        scale=1 / arrow_seconds,
        width=0.003,
        color="tab:red",
        zorder=3,
    )
    pairs = communication_links(position[frames], radius) if draw_links else None
    heading = (title + "  ") if title else ""

    def draw(t: int) -> None:
        r = position[t]
        flock.set_offsets(r)
        arrows.set_offsets(r[arrowed])
        arrows.set_UVC(velocity[t, arrowed, 0], velocity[t, arrowed, 1])
        if pairs is not None:
            graph.set_segments(r[next(pairs)])
        ax.set_xlim(centre[t, 0] - half, centre[t, 0] + half)
        ax.set_ylim(centre[t, 1] - half, centre[t, 1] + half)
        ax.set_title(
            f"{heading}step {steps[t]}   t = {seconds[t]:.2f} s   velocity variance {variance[t]:.3g}", fontsize=9
        )

    if out.suffix == ".mp4":
        writer = animation.FFMpegWriter(fps=fps)
        with writer.saving(fig, str(out), dpi):
            for t in frames:
                draw(t)
                writer.grab_frame()
        return len(frames)
    images = []
    for t in frames:
        draw(t)
        canvas.draw()
        rgb = np.ascontiguousarray(np.asarray(canvas.buffer_rgba())[..., :3])
        images.append(Image.fromarray(rgb).quantize(colors=64))
    try:
        images[0].save(out, save_all=True, append_images=images[1:], duration=round(1000 / fps), loop=0)
    except OSError as error:
        raise BadInput(f"out={str(out)!r} cannot be written ({why(error)}): give another out") from None
    return len(images)
