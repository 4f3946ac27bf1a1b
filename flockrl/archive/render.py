"""Watching a flock: one episode as an animated GIF (or an MP4, where ffmpeg is installed).

:func:`render_episode` draws an episode TensorDict ``[T]`` as the reader (or a collector) gives
it, so an evaluation can call it too; ``flockrl-archive render`` draws one episode of an archive.
It stays readable and affordable at 10,000 agents: the marker size shrinks with N, at most
500 velocity arrows are drawn (every k-th agent), the communication links only up to
:data:`MAX_LINKS_AGENTS` agents, and the view is a window of fixed size that follows the
flock's centre (the figure is :class:`flockrl.sim.view.FlockView`, which ``FlockingEnv.render``
draws too). GIF frames are kept as 8-bit palette images (a quarter of the RGB memory); an MP4
streams to ffmpeg.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from matplotlib import animation
from PIL import Image
from tensordict import TensorDictBase

from flockrl import rules
from flockrl.archive.foxglove import communication_links
from flockrl.errors import BadInput, check, number
from flockrl.files import why, writable
from flockrl.keys import DT, POSITION, STEP_COUNT, VELOCITY
from flockrl.sim.flocking import velocity_variance
from flockrl.sim.view import ARROW_SHARE, FlockView, window

#: What :func:`render_episode` reads of an episode.
RENDER_KEYS = [POSITION, VELOCITY, STEP_COUNT, ("next", DT)]
#: Above this many agents the links would cover the view: they are left out (``links=True`` forces them).
MAX_LINKS_AGENTS = 1000
#: The default frame count: ``every`` is chosen so that an episode gives at most this many frames.
DEFAULT_FRAMES = 100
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
    half = window(position[frames], centre[frames])
    speed = np.sqrt((velocity[0] ** 2).sum(-1))
    arrow_seconds = ARROW_SHARE * 2 * half / max(float(np.median(speed)), 1e-6)
    view = FlockView(N, half, arrow_seconds, size=size, dpi=dpi)
    draw_links = radius is not None and (links if links is not None else N <= MAX_LINKS_AGENTS)
    pairs = communication_links(position[frames], radius) if draw_links else None
    heading = (title + "  ") if title else ""

    def draw(t: int) -> None:
        view.draw(
            position[t],
            velocity[t],
            f"{heading}step {steps[t]}   t = {seconds[t]:.2f} s   velocity variance {variance[t]:.3g}",
            next(pairs) if pairs is not None else None,
        )

    if out.suffix == ".mp4":
        writer = animation.FFMpegWriter(fps=fps)
        with writer.saving(view.fig, str(out), dpi):
            for t in frames:
                draw(t)
                writer.grab_frame()
        return len(frames)
    images = []
    for t in frames:
        draw(t)
        images.append(Image.fromarray(view.image()).quantize(colors=64))
    try:
        images[0].save(out, save_all=True, append_images=images[1:], duration=round(1000 / fps), loop=0)
    except OSError as error:
        raise BadInput(f"out={str(out)!r} cannot be written ({why(error)}): give another out") from None
    return len(images)
