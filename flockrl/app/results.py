"""One evaluation's output: ``results.json``, the plots and the table printed at the end.

``results.json`` holds the scenario, the policy (name and what it observes), the evaluation's
settings, the radio and, per controller, the cost mean, std and per episode and the per-step
curves (velocity difference, nearest-neighbour distance).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

from flockrl.app import plots, protocol
from flockrl.learn.evaluate import ControllerResult


def summary(
    results: dict[str, ControllerResult], policy: dict, packet: int, validation: dict | None = None, **protocol
) -> dict:
    """results.json: the ``protocol`` (``scenario``, ``eval``, ``comms``, ``training``; see
    :mod:`flockrl.app.protocol`), the policy, each controller's results and, where the run has
    validation flocks, the controller under test on them."""
    controllers = {name: r.summary() for name, r in results.items()}
    return {**protocol, "policy": policy, "bytes_per_packet": packet, "controllers": controllers} | (
        {"validation": validation} if validation is not None else {}
    )


def strict(value):
    """``value`` with every NaN or infinity as None (null): JSON has no such numbers, and a mean
    over no agents (no neighbour within reach) is no number."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: strict(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [strict(v) for v in value]
    return value


def write(out: Path, summary: dict) -> None:
    """``results.json``, strict JSON, written whole or not at all."""
    tmp = out / "results.json.tmp"
    tmp.write_text(json.dumps(strict(summary), indent=1, allow_nan=False))
    tmp.replace(out / "results.json")


def draw(out: Path, results: dict[str, ControllerResult], summary: dict, learned: str) -> None:
    """``plots/costs.png``, ``curves.png`` (the paper's Fig. 2a/2b) and ``snapshots.png`` (2c/2d)."""
    scenario, steps = summary["scenario"], summary["eval"]["steps"]
    pdir = out / "plots"
    pdir.mkdir(exist_ok=True)
    title = f"{scenario['name']}, N={scenario['n_agents']}, R={scenario['radius']}, {steps} steps"
    plots.plot_costs(results, pdir / "costs.png", title)
    plots.plot_curves(results, scenario.get("dt", 0.01), pdir / "curves.png")
    plots.plot_snapshots(results, [learned, "local_expert"], pdir / "snapshots.png")


def print_table(summary: dict) -> None:
    print(f"\n{protocol.describe(summary)}")
    print(f"| {'controller':<16} | {'cost mean':>12} | {'cost std':>12} |")
    print(f"|{'-' * 18}|{'-' * 14}|{'-' * 14}|")
    for name, r in summary["controllers"].items():
        print(f"| {name:<16} | {r['cost_mean']:12.2f} | {r['cost_std']:12.2f} |")
    validation = summary.get("validation")
    if validation:
        for name, r in validation["controllers"].items():
            print(
                f"validation: {name} {r['cost_mean']:.2f} ± {r['cost_std']:.2f} on {validation['episodes']} flocks "
                f"(eval.validation_seed={validation['seed']})"
            )
