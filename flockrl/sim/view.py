"""A flock drawn with matplotlib: agents, velocity arrows and communication links in a square window
that follows the flock's centre. :class:`FlockView` is one figure, drawn again for every frame:
``FlockingEnv.render`` makes one image of it, ``flockrl.archive.render`` an animation.

It stays readable and affordable at 10,000 agents: the marker size shrinks with N, at most
:data:`MAX_ARROWS` velocity arrows are drawn (every k-th agent), and the links are the caller's
to give (``flockrl.archive.render`` leaves them out above 1,000 agents).
"""

from __future__ import annotations

import math

import numpy as np
import torch
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import LineCollection
from matplotlib.figure import Figure

from flockrl.keys import GROUP, PRIVILEGED
from flockrl.sim.neighbours import pairs_within

MAX_ARROWS = 500
#: Arrows are velocity times a fixed time: the one that makes the median first speed this share of the view.
ARROW_SHARE = 0.04


def window(position: np.ndarray, centre: np.ndarray) -> float:
    """The half-width of a view of ``position`` ``[..., N, 2]`` around ``centre`` ``[..., 2]`` (at least 1 m)."""
    return max(float(np.abs(position - centre[..., None, :]).max()) * 1.05, 1.0)


def links_of(position: np.ndarray, radius: float) -> np.ndarray:
    """The pairs ``i < j`` of one flock ``[N, 2]`` closer than ``radius``, ``[L, 2]``."""
    _, i, j, _ = pairs_within(torch.from_numpy(np.ascontiguousarray(position)), radius)
    return torch.stack([i, j], -1).numpy()


class FlockView:
    """One square figure of a flock of ``n_agents``: ``half`` is the view's half-width (m), the
    arrows are velocities times ``arrow_seconds``; ``size`` (inches) and ``dpi`` the image's."""

    def __init__(self, n_agents: int, half: float, arrow_seconds: float, *, size: float = 6.0, dpi: int = 100):
        self.half = half
        self.fig = Figure(figsize=(size, size), dpi=dpi)
        self.canvas = FigureCanvasAgg(self.fig)
        self.ax = self.fig.add_axes((0.12, 0.09, 0.84, 0.84))
        self.ax.set_aspect("equal")
        self.ax.set_xlabel("x (m)")
        self.ax.set_ylabel("y (m)")
        width_points = 0.84 * size * 72
        marker = float(np.clip((0.5 * width_points / math.sqrt(n_agents)) ** 2, 0.3, 30.0))  # area in points^2
        self.graph = LineCollection([], colors="0.75", linewidths=0.5, zorder=1)
        self.ax.add_collection(self.graph)
        zero = np.zeros((n_agents, 2))
        self.flock = self.ax.scatter(zero[:, 0], zero[:, 1], s=marker, c="tab:blue", linewidths=0, zorder=2)
        self.arrowed = np.arange(0, n_agents, math.ceil(n_agents / MAX_ARROWS))
        self.arrows = self.ax.quiver(
            zero[self.arrowed, 0],
            zero[self.arrowed, 1],
            zero[self.arrowed, 0],
            zero[self.arrowed, 1],
            angles="xy",
            scale_units="xy",
            scale=1 / arrow_seconds,
            width=0.003,
            color="tab:red",
            zorder=3,
        )

    @classmethod
    def of(cls, position: np.ndarray, velocity: np.ndarray, **figure) -> FlockView:
        """A view fitted to one state (``[N, 2]`` each): the window around it, arrows by its speeds."""
        half = window(position, position.mean(0))
        speed = float(np.median(np.sqrt((velocity**2).sum(-1))))
        return cls(position.shape[0], half, ARROW_SHARE * 2 * half / max(speed, 1e-6), **figure)

    def draw(self, position: np.ndarray, velocity: np.ndarray, title: str, links: np.ndarray | None = None) -> None:
        """One frame: the flock ``[N, 2]`` at ``position`` with ``velocity``, the ``links`` ``[L, 2]`` if any."""
        centre = position.mean(0)
        self.flock.set_offsets(position)
        self.arrows.set_offsets(position[self.arrowed])
        self.arrows.set_UVC(velocity[self.arrowed, 0], velocity[self.arrowed, 1])
        if links is not None:
            self.graph.set_segments(position[links])
        self.ax.set_xlim(centre[0] - self.half, centre[0] + self.half)
        self.ax.set_ylim(centre[1] - self.half, centre[1] + self.half)
        self.ax.set_title(title, fontsize=9)

    def image(self) -> np.ndarray:
        """The figure as drawn: ``[H, W, 3]`` uint8."""
        self.canvas.draw()
        return np.ascontiguousarray(np.asarray(self.canvas.buffer_rgba())[..., :3])


def flock_image(position, velocity, *, radius: float | None = None, title: str = "", **figure) -> np.ndarray:
    """One state of a flock (``[N, 2]`` tensors or arrays) as an ``[H, W, 3]`` uint8 image, with
    its links closer than ``radius`` where given."""
    position = np.asarray(torch.as_tensor(position).detach().cpu(), dtype=np.float32)
    velocity = np.asarray(torch.as_tensor(velocity).detach().cpu(), dtype=np.float32)
    view = FlockView.of(position, velocity, **figure)
    view.draw(position, velocity, title, links_of(position, radius) if radius is not None else None)
    return view.image()


def state_image(td, n_agents: int, radius: float, flock: int = 0, **figure) -> np.ndarray:
    """Flock ``flock`` of the flattened batch of a FlockingEnv's ``td`` drawn (``FlockingEnv.render``):
    its privileged positions and velocities, else its carried state."""
    group = (PRIVILEGED,) if (PRIVILEGED, "position") in td.keys(True) else ("state", GROUP)
    position = td.get((*group, "position")).reshape(-1, n_agents, 2)[flock]
    velocity = td.get((*group, "velocity")).reshape(-1, n_agents, 2)[flock]
    title = f"step {int(td.get('step_count').reshape(-1)[flock])}" if "step_count" in td.keys() else ""
    return flock_image(position, velocity, radius=radius, title=title, **figure)
