"""One step of B flocks as a pure function of tensors (what :class:`~flockrl.sim.env.FlockingEnv`
compiles): the vehicles move under the commands, then what the agents observe at the new state
(features, the aggregation history, both experts) is computed, through the radio where there is
one. The env wraps it in TorchRL's TensorDicts, specs and resets.
"""

from __future__ import annotations

import torch
from torch import Tensor

from flockrl.keys import N_FEATURES, Aggregation
from flockrl.sim import pair_kernel as pair_kernels
from flockrl.sim.cell_list import NeighbourList
from flockrl.sim.channel import Channel
from flockrl.sim.comms import FLOAT16_MAX
from flockrl.sim.delay import DelayLine
from flockrl.sim.flocking import aggregate, flock_terms, global_expert_action, velocity_variance
from flockrl.sim.neighbours import find_pairs
from flockrl.sim.scenario import Scenario

#: The cell list's Verlet skin, as a fraction of the cut-off: larger means fewer rebuilds of the
#: neighbour list but more candidate pairs per step.
NEIGHBOUR_SKIN = 0.25


def symlog(x: Tensor) -> Tensor:
    """sign(x) log(1 + |x|): within +-88.8 for any finite float32."""
    return torch.sign(x) * torch.log1p(x.abs())


class FlockDynamics:
    """The step of ``scenario``'s flocks for a controller observing ``aggregation``, with pairs
    found by ``backend`` ("dense" or "cell_list"), the radio ``channel`` (None: ideal), messages
    whose floats travel as ``message_dtype`` (float16: rounded to it, saturated at its largest
    finite value) and the scenario's observation delay. ``action_scale`` (None: the paper's units)
    is the command, in the policy's units, that an action of 1 asks for; the experts' actions are
    given in the same units. ``observation_norm="symlog"`` shows the agents their features and
    history through :func:`symlog` (the history the env carries stays the raw recursion).
    ``reward``: ``"flock"`` gives every agent minus the flock's velocity variance, ``"agent"``
    minus its own share of it, ``||v_i - mean v||^2``. ``pair_kernel`` (FlockingEnv's): whether the ideal channel's
    dense pair pass runs as :mod:`~flockrl.sim.pair_kernel`'s kernel where it takes the inputs (CPU tensors)."""

    def __init__(
        self,
        scenario: Scenario,
        aggregation: Aggregation,
        backend: str,
        channel: Channel | None,
        action_scale: float | None = None,
        observation_norm: str = "none",
        reward: str = "flock",
        message_dtype: str = "float32",
        pair_kernel: str = "off",
    ):
        cfg = scenario.config
        self.scenario, self.aggregation, self.backend, self.channel = scenario, aggregation, backend, channel
        self.action_scale, self.observation_norm, self.reward = action_scale, observation_norm, reward
        self.half_messages = message_dtype == "float16"
        # Built here, at the env's construction, not in a step (where torch.compile would trace the build).
        self.fused_pairs = (
            pair_kernel != "off"
            and backend == "dense"
            and channel is None
            and pair_kernels.load(required=pair_kernel == "on")
        )
        self.n_agents = cfg.n_agents
        self.radius = cfg.radius
        self.rho = cfg.radius if cfg.rho is None else cfg.rho
        cutoff = max(self.radius, self.rho) / scenario.command_scale
        self.neighbours = NeighbourList(cutoff, NEIGHBOUR_SKIN * cutoff) if backend == "cell_list" else None
        d = scenario.observation_delay
        self.observation_delay = DelayLine(d) if d else None  # the true (position, velocity) d steps ago

    def observe(self, state: dict[str, Tensor], step: Tensor, key: Tensor | None) -> tuple[dict, dict]:
        """What the agents observe at the carried ``state`` (at ``step``, ``[B]``): features,
        history and both experts, in the policy's units; and the carried entries that changed
        (delay lines). ``state["history"]`` is the previous step's history (zeros at reset)."""
        s = self.scenario
        scale, K = s.command_scale, self.aggregation.K
        radius, rho, u_max = self.radius / scale, self.rho / scale, s.config.u_max / scale
        cutoff = max(radius, rho)
        updates = {}
        position, velocity = state["position"], state["velocity"]
        if self.observation_delay is not None:  # the agents see the state of d steps ago
            seen, updates["past_states"] = self.observation_delay.push(
                state["past_states"], torch.cat([position, velocity], -1)
            )
            position, velocity = seen[..., 0:2], seen[..., 2:4]
        position, velocity = position / scale, velocity / scale
        messages = state["history"][..., : K - 1, :].flatten(-2) if K > 1 else None
        if messages is not None and self.half_messages:  # what a neighbour receives of a float16 message
            messages = messages.clamp(-FLOAT16_MAX, FLOAT16_MAX).to(torch.float16).to(messages.dtype)
        if self.channel is None:
            if self.fused_pairs and pair_kernels.takes(position, velocity, messages):
                terms = pair_kernels.flock_terms(position, velocity, radius, rho, u_max, messages)
            else:
                pairs = find_pairs(position, cutoff, self.backend, self.neighbours)
                terms = flock_terms(pairs, velocity, radius, rho, u_max, messages)
            global_action = terms.global_action
        else:
            pairs = find_pairs(position, cutoff, self.backend, self.neighbours)
            global_action = global_expert_action(pairs, velocity, rho, u_max)
            packet = torch.cat([position, velocity] + ([messages] if messages is not None else []), -1)
            heard, radio = self.channel.transmit(
                state,
                key,
                step,
                packet,
                pairs,
                lambda senders: find_pairs(position, cutoff, self.backend, senders=senders),
            )
            updates |= radio
            terms = flock_terms(
                heard.pairs,
                velocity,
                radius,
                rho,
                u_max,
                heard.messages,
                heard.delivered,
                heard.velocity,
                with_global=False,
            )
        slots = [terms.features.unsqueeze(-2)]
        if K > 1:
            shifted = aggregate(terms.received, terms.degree, self.aggregation.shift)
            slots.append(shifted.unflatten(-1, (K - 1, N_FEATURES)))
        local_action = terms.local_action
        if self.action_scale is not None:  # the experts speak the policy's (scaled) units
            global_action, local_action = global_action / self.action_scale, local_action / self.action_scale
        observed = {
            "observation": terms.features,
            "history": torch.cat(slots, -2),
            "expert_action": global_action,
            "local_expert_action": local_action,
        }
        return observed, updates

    def present(self, observed: dict[str, Tensor]) -> dict[str, Tensor]:
        """The observations as the agents are shown them (``observation_norm``)."""
        if self.observation_norm == "symlog":
            return {**observed, "observation": symlog(observed["observation"]), "history": symlog(observed["history"])}
        return observed

    def transition(
        self, state: dict[str, Tensor], action: Tensor, dt: Tensor, key: Tensor | None, step: Tensor
    ) -> tuple[dict[str, Tensor], dict[str, Tensor], Tensor]:
        """One step as a pure function of tensors (compiled on request).

        ``state`` holds the carried per-agent entries, ``step`` ``[B]`` counts the steps before
        this one. Returns the new carried entries, the new observations (the history, unless
        shown through ``observation_norm``, is the carried tensor: the env copies what it hands
        out) and whether the action and the new state are finite.
        """
        s = self.scenario
        scale = s.command_scale if self.action_scale is None else self.action_scale * s.command_scale
        command = (action * scale).clamp(-s.config.u_max, s.config.u_max)
        radio_obeys = None if self.channel is None else self.channel.obeys(state["fails"], step)
        for obeys in (s.obeys_commands(state), radio_obeys):
            if obeys is not None:  # leaders, crashed agents: their commands do nothing
                command = command * obeys.unsqueeze(-1)
        moved = s.move(state, command, dt)
        carried = {**state, **moved}
        observed, updates = self.observe(carried, step + 1, key)
        carried |= updates
        carried["history"] = observed["history"]
        observed = self.present(observed)
        cost = velocity_variance(carried["velocity"])
        if self.reward == "agent":  # each agent's share: ||v_i - mean v||^2, whose mean over agents is the cost
            velocity = carried["velocity"]
            observed["reward"] = -(velocity - velocity.mean(-2, keepdim=True)).square().sum(-1, keepdim=True)
        else:
            observed["reward"] = (-cost).reshape(-1, 1, 1).expand(-1, self.n_agents, 1)
        finite = torch.isfinite(action).all() & torch.isfinite(cost).all()
        for name in ("position", "velocity"):
            finite = finite & torch.isfinite(moved[name]).all()
        for name in ("history", "expert_action", "local_expert_action"):
            finite = finite & torch.isfinite(observed[name]).all()
        return carried, observed, finite
