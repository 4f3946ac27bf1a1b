"""The evaluation's pictures: cost per controller, the paper's Fig. 2 curves and flock snapshots."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402

COLORS = {"global_expert": "tab:green", "local_expert": "tab:red"}
#: A snapshot draws every agent but at most this many velocity arrows (every k-th agent's), so
#: that a flock of 100,000 stays a picture, drawn in seconds.
MAX_ARROWS = 1000


def _color(name: str, k: int):
    return COLORS.get(name, plt.get_cmap("tab10")(k % 10))


def plot_costs(results: dict, path: Path, title: str = "") -> Path:
    names = list(results)
    means = [results[n].costs.mean().item() for n in names]
    stds = [results[n].costs.std().item() if results[n].costs.numel() > 1 else 0.0 for n in names]
    fig, ax = plt.subplots(figsize=(1.6 + 1.3 * len(names), 3.6))
    ax.bar(names, means, yerr=stds, capsize=4, color=[_color(n, k) for k, n in enumerate(names)])
    ax.set_yscale("log")
    ax.set_ylabel("cost (sum of velocity variance)")
    ax.set_title(title or "cost per controller (mean, std over test episodes)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_curves(results: dict, dt: float, path: Path) -> Path:
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    for k, (name, r) in enumerate(results.items()):
        for ax, series in zip(axes, (r.velocity_difference, r.min_distance)):
            t = torch.arange(series.shape[1]) * dt
            mean = series.mean(0)
            std = series.std(0) if series.shape[0] > 1 else torch.zeros_like(mean)
            ax.plot(t, mean, label=name, color=_color(name, k))
            ax.fill_between(t, mean - std, mean + std, alpha=0.2, color=_color(name, k))
    axes[0].set(xlabel="time (s)", ylabel="mean ||v_i - mean v|| (m/s)", title="velocity difference", yscale="log")
    axes[1].set(xlabel="time (s)", ylabel="mean distance to nearest agent (m)", title="minimum neighbour distance")
    axes[0].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_snapshots(results: dict, names: list[str], path: Path) -> Path | None:
    names = [n for n in names if n in results and results[n].snapshots]
    if not names:
        return None
    fig, axes = plt.subplots(1, len(names), figsize=(5 * len(names), 4.6), squeeze=False)
    for ax, name in zip(axes[0], names):
        snapshots = results[name].snapshots
        n = next(iter(snapshots.values()))[0].shape[0]
        every = -(-n // MAX_ARROWS)  # arrows of every `every`-th agent
        size = 6 / every  # marker area: the flock's ink stays about that of MAX_ARROWS agents
        for k, (step, (r, v)) in enumerate(sorted(snapshots.items())):
            color = plt.get_cmap("viridis")(k / max(1, len(snapshots) - 1))
            big = every > 1  # thousands of dots: no edges, one raster image
            ax.scatter(
                r[:, 0],
                r[:, 1],
                s=size,
                linewidths=0 if big else None,
                color=color,
                label=f"n = {step}",
                rasterized=big,
            )
            p, u = r[::every], v[::every]
            ax.quiver(
                p[:, 0], p[:, 1], u[:, 0], u[:, 1], angles="xy", scale_units="xy", scale=4, width=0.002, alpha=0.6
            )
        arrows = f" (arrows: 1 agent in {every})" if every > 1 else ""
        ax.set(
            title=f"{name}: flock at n = {', '.join(map(str, sorted(snapshots)))}{arrows}",
            xlabel="x (m)",
            ylabel="y (m)",
            aspect="equal",
        )
        ax.legend(loc="best", fontsize=8, markerscale=(6 / size) ** 0.5)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
