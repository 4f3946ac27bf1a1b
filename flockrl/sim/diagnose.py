"""What went wrong when a flock's numbers stop being finite, said in one line: agents that met
(the features divide by their distance), or a state that overflowed float32 (and which scenario
settings to lower)."""

from __future__ import annotations

import torch
from torch import Tensor

from flockrl.errors import BadInput

#: Beyond this many agents the pairwise search for agents that met is skipped (it is N^2).
MAX_AGENTS_SEARCHED = 1024
OBSERVATIONS = ("observation", "history", "expert_action", "local_expert_action")


def check_finite(what: str, because: str = "states and actions must be finite", **tensors: Tensor) -> None:
    for name, value in tensors.items():
        if not torch.isfinite(value).all():
            bad = (~torch.isfinite(value)).flatten(1).any(-1).nonzero().flatten().tolist()
            raise BadInput(f"non-finite {what} {name!r} in flock(s) {bad[:10]}: {because}")


def settings(scenario) -> str:
    """The scenario settings that make states and costs grow (what to lower when they overflow)."""
    c = scenario.config
    names = ["dt", "u_max"] + [n for n in ("v_init", "v_bias", "speed", "radial_gain") if hasattr(c, n)]
    return ", ".join(f"scenario.{n}={getattr(c, n)!r}" for n in names if getattr(c, n) is not None)


def coincident(position: Tensor, radius: float) -> str | None:
    """Where two agents of a flock share a position (the features divide by their distance)."""
    n_agents = position.shape[-2]
    if n_agents > MAX_AGENTS_SEARCHED:
        return None
    itself = torch.eye(n_agents, dtype=torch.bool, device=position.device)
    position = position.double()  # far-flung flocks overflow float32 distances, and would look coincident
    d = torch.cdist(position, position).nan_to_num(nan=torch.inf).masked_fill(itself, torch.inf)
    flock = int(d.flatten(1).min(-1).values.argmin())
    nearest = d[flock]
    if float(nearest.min()) > 1e-6 * radius:
        return None
    i, j = divmod(int(nearest.argmin()), n_agents)
    return f"agents {i} and {j} of flock {flock} are at the same position ({float(nearest.min()):.3g} m apart)"


def check_observed(scenario, observed: dict, position: Tensor, when: str) -> None:
    """Observations and experts must be finite: say whether agents met, or what overflowed."""
    if all(bool(torch.isfinite(observed[name]).all()) for name in OBSERVATIONS):
        return
    # Beyond ~1e15 m float32 positions lose the metres between agents: that is an overflow, not a meeting.
    met = coincident(position, scenario.config.radius) if float(position.abs().max()) < 1e15 else None
    because = (
        f"{met} {when}: the features divide by their distance (a scenario must keep its agents apart)"
        if met
        else f"{when}, the flocks' state overflowed float32; lower {settings(scenario)}"
    )
    for name in OBSERVATIONS:
        check_finite("observation", because, **{name: observed[name]})


def check_step(scenario, carried: dict, observed: dict, step: int) -> None:
    overflow = f"at step {step} the dynamics overflowed float32; lower {settings(scenario)}"
    check_finite("state", overflow, position=carried["position"], velocity=carried["velocity"])
    check_observed(scenario, observed, carried["position"], f"at step {step}")
    check_finite(
        "reward",
        f"at step {step} the velocity variance overflowed float32; lower {settings(scenario)}",
        reward=observed["reward"],
    )
