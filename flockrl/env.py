"""FlockingEnv: B flocks of N agents stepped together as one TorchRL env.

Every step carries, under the group ``"agents"`` (batch ``[B, N]``): the state (position,
velocity and any scenario state), the observation x_i, the causal aggregation history z_i
(``[B, N, K, 6]``, slot 0 = x_i), the global expert's action (the DAgger label) and the local
expert's action. The reward is minus the velocity variance after the step, shared by all agents.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torch import Tensor
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from flockrl.comms import Channel, CommsConfig
from flockrl.errors import BadInput, require
from flockrl.flocking import aggregate, flock_terms, global_expert_action, velocity_variance
from flockrl.neighbours import NeighbourList, find_pairs, resolve_backend
from flockrl.scenario import Scenario, make_scenario

SHIFTS = ("mean", "sum")
N_FEATURES = 6
#: The cell list's Verlet skin, as a fraction of the cut-off: larger means fewer rebuilds of the
#: neighbour list but more candidate pairs per step.
NEIGHBOUR_SKIN = 0.25


class FlockingEnv(EnvBase):
    """Batched flocking env; see the module docstring and DESIGN.md's TensorDict contract.

    Args:
        scenario: a scenario name (an entry point of ``flockrl.scenarios``) or a Scenario.
        num_envs: B, the number of flocks stepped together.
        n_agents, radius, rho, dt, u_max, max_steps: override the scenario's defaults.
        history_length: K, the slots of the aggregation history (K - 1 neighbour exchanges).
        shift: the graph shift operator, ``"mean"`` (neighbour average) or ``"sum"``.
        backend: neighbour back-end, ``"auto"``, ``"dense"`` or ``"cell_list"``.
        compile_dense: ``torch.compile`` the dense step (about 10x faster at B = 64, N = 100 on CPU,
            after a one-off compilation of ~20 s per shape). The cell list does not compile.
        comms: the radio between neighbours (:class:`~flockrl.comms.CommsConfig`: loss, delay,
            failures); None is the ideal channel.
        device: where the flocks live. seed: the env's own random stream.
        **scenario_params: the scenario's own parameters (``v_init``, ``v_bias``, ...).
    """

    _supports_set_state = True

    def __init__(
        self,
        scenario: str | Scenario = "random_flock",
        *,
        num_envs: int = 1,
        n_agents: int | None = None,
        radius: float | None = None,
        rho: float | None = None,
        dt: float | None = None,
        u_max: float | None = None,
        max_steps: int | None = None,
        history_length: int = 3,
        shift: str = "mean",
        backend: str = "auto",
        compile_dense: bool = False,
        comms: CommsConfig | None = None,
        device: str | torch.device = "cpu",
        seed: int | None = None,
        **scenario_params,
    ):
        if isinstance(scenario, str):
            scenario = make_scenario(
                scenario,
                n_agents=n_agents,
                radius=radius,
                rho=rho,
                dt=dt,
                u_max=u_max,
                max_steps=max_steps,
                **scenario_params,
            )
        elif any(v is not None for v in (n_agents, radius, rho, dt, u_max, max_steps)) or scenario_params:
            raise BadInput("pass parameters to the Scenario object itself, not to FlockingEnv, when giving one")
        require(isinstance(num_envs, int) and num_envs >= 1, "num_envs", num_envs, "an integer >= 1")
        require(
            isinstance(history_length, int) and history_length >= 1,
            "history_length",
            history_length,
            "an integer K >= 1 (K = 1: local features only)",
        )
        require(shift in SHIFTS, "shift", shift, f"one of {SHIFTS}")
        super().__init__(batch_size=torch.Size([num_envs]), device=device)
        self.scenario = scenario
        cfg = scenario.config
        self.n_agents = cfg.n_agents
        self.radius = cfg.radius
        self.rho = cfg.radius if cfg.rho is None else cfg.rho
        self.history_length = history_length
        self.shift = shift
        self.backend = resolve_backend(backend, cfg.n_agents)
        cutoff = max(self.radius, self.rho) / scenario.command_scale
        self._neighbours = NeighbourList(cutoff, NEIGHBOUR_SKIN * cutoff) if self.backend == "cell_list" else None
        self.channel = None if comms is None else Channel(comms)
        self._carried = self._carried_state()
        self._step_inputs = ["action", "position", "velocity", "history", *self._carried]
        # Steps have one shape, [B, N]; resets of a few flocks stay eager rather than recompile.
        compiled = compile_dense and self.backend == "dense"
        if compiled:
            # One graph per (B, N, K): a sweep builds a few envs per job (training, quick and full
            # evaluation), more than dynamo's default of 8 graphs per function before it gives up.
            torch._dynamo.config.recompile_limit = max(torch._dynamo.config.recompile_limit, 64)
        self._transition_step = torch.compile(self._transition, dynamic=False) if compiled else self._transition
        self.max_steps = cfg.max_steps
        self.rng = torch.Generator(device=self.device)
        self.comms_rng = torch.Generator(device=self.device)  # keeps the channel off the env's stream
        self._set_seed(int(torch.randint(0, 2**62, ())) if seed is None else seed)
        self._make_specs()

    # ----------------------------------------------------------------------------- specs
    def _make_specs(self) -> None:
        B, N, K = self.batch_size[0], self.n_agents, self.history_length
        s = self.scenario
        scale = s.command_scale
        agent = {
            "position": Unbounded((B, N, 2), device=self.device),
            "velocity": Unbounded((B, N, 2), device=self.device),
            "observation": Unbounded((B, N, N_FEATURES), device=self.device),
            "history": Unbounded((B, N, K, N_FEATURES), device=self.device),
            "expert_action": Unbounded((B, N, 2), device=self.device),
            "local_expert_action": Unbounded((B, N, 2), device=self.device),
        }
        for name, (tail, dtype) in self._carried.items():
            if dtype == torch.bool:
                agent[name] = Categorical(2, (B, N, *tail), dtype=torch.bool, device=self.device)
            else:
                agent[name] = Unbounded((B, N, *tail), dtype=dtype, device=self.device)
        per_flock = {
            "step_count": Unbounded((B, 1), dtype=torch.int64, device=self.device),
            "dt": Unbounded((B, 1), device=self.device),
        }
        if self.channel is not None:
            per_flock["comms_key"] = Unbounded((B, 1), dtype=torch.int64, device=self.device)
        self.observation_spec = Composite(agents=Composite(agent, shape=(B, N)), **per_flock, shape=(B,))
        limit = s.config.u_max / scale
        self.action_spec = Composite(
            agents=Composite(action=Bounded(-limit, limit, (B, N, 2), device=self.device), shape=(B, N)),
            shape=(B,),
        )
        self.reward_spec = Composite(
            agents=Composite(reward=Unbounded((B, N, 1), device=self.device), shape=(B, N)), shape=(B,)
        )
        done = Categorical(2, (B, 1), dtype=torch.bool, device=self.device)
        self.full_done_spec = Composite(done=done, terminated=done.clone(), truncated=done.clone(), shape=(B,))

    def _carried_state(self) -> dict[str, tuple[tuple[int, ...], torch.dtype]]:
        """Per-agent state carried from step to step besides position, velocity and history."""
        carried = dict(self.scenario.extra_state)
        if d := self.scenario.observation_delay:  # the d states before this one, oldest first
            carried |= {"past_position": ((d, 2), torch.float32), "past_velocity": ((d, 2), torch.float32)}
        if self.channel is not None:
            carried["fails"] = ((), torch.bool)
            if k := self.channel.delay:  # the packets in flight, oldest first
                carried |= {"sent_position": ((k, 2), torch.float32), "sent_velocity": ((k, 2), torch.float32)}
                if self.history_length > 1:
                    carried["sent_history"] = ((k, (self.history_length - 1) * N_FEATURES), torch.float32)
        return carried

    # ------------------------------------------------------------------------- stepping
    def _observe(self, state: dict[str, Tensor], history: Tensor | None, comms: dict[str, Tensor] | None) -> dict:
        """Features, history and both experts at the (observed) state, in the policy's units.

        ``history`` is every agent's previous sequence (None at reset); ``comms`` the channel's
        per-flock ``key`` and ``step`` and the ``failed`` agents (None: the ideal channel). Also
        returns the packets still in flight, to be carried.
        """
        s = self.scenario
        position, velocity = self._observed_state(state)
        scale, K = s.command_scale, self.history_length
        radius, rho, u_max = self.radius / scale, self.rho / scale, s.config.u_max / scale
        if K == 1:
            messages = None
        elif history is None:
            messages = position.new_zeros(*position.shape[:-1], (K - 1) * N_FEATURES)
        else:
            messages = history[..., : K - 1, :].flatten(-2)
        pairs = find_pairs(position / scale, max(radius, rho), self.backend, self._neighbours)
        out = {}
        if comms is None:
            terms = flock_terms(pairs, velocity / scale, radius, rho, u_max, messages)
            global_action = terms.global_action
        else:
            global_action = global_expert_action(pairs, velocity / scale, rho, u_max)
            packet = {"position": position, "velocity": velocity, "history": messages}
            received = self._in_flight(state, packet, out) if self.channel.delay else packet
            if self.channel.delay:  # neighbours are where their packets say they were
                pairs = find_pairs(
                    position / scale, max(radius, rho), self.backend, senders=received["position"] / scale
                )
            delivered = self.channel.delivered(pairs, comms["key"], comms["step"], comms["failed"])
            terms = flock_terms(
                pairs,
                velocity / scale,
                radius,
                rho,
                u_max,
                received.get("history"),
                delivered,
                received["velocity"] / scale,
                with_global=False,
            )
        slots = [terms.features.unsqueeze(-2)]
        if K > 1:
            slots.append(aggregate(terms.received, terms.degree, self.shift).unflatten(-1, (K - 1, N_FEATURES)))
        out |= {
            "observation": terms.features,
            "history": torch.cat(slots, -2),
            "expert_action": global_action,
            "local_expert_action": terms.local_action,
        }
        return out

    @staticmethod
    def _in_flight(state: dict[str, Tensor], packet: dict[str, Tensor | None], out: dict) -> dict[str, Tensor]:
        """With a delayed channel: the oldest packets in flight arrive, this step's join the queue."""
        received = {}
        for key, value in packet.items():
            if value is not None:
                queue = state[f"sent_{key}"]
                received[key] = queue[..., 0, :]
                out[f"sent_{key}"] = torch.cat([queue[..., 1:, :], value.unsqueeze(-2)], -2)
        return received

    def _observed_state(self, agents: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
        if self.scenario.observation_delay:
            return agents["past_position"][..., 0, :], agents["past_velocity"][..., 0, :]
        return agents["position"], agents["velocity"]

    def _check_finite(self, what: str, **tensors: Tensor) -> None:
        for name, value in tensors.items():
            if not torch.isfinite(value).all():
                bad = (~torch.isfinite(value)).flatten(1).any(-1).nonzero().flatten().tolist()
                raise BadInput(f"non-finite {what} {name!r} in flock(s) {bad[:10]}: states and actions must be finite")

    def _radio_obeys(self, agents: dict[str, Tensor], step: Tensor) -> Tensor | None:
        return None if self.channel is None else self.channel.obeys(self.channel.failed(agents["fails"], step))

    def _comms(self, agents: dict[str, Tensor], key: Tensor, step: Tensor) -> dict[str, Tensor] | None:
        if self.channel is None:
            return None
        return {"key": key, "step": step, "failed": self.channel.failed(agents["fails"], step)}

    def _transition(
        self, agents: dict[str, Tensor], dt: Tensor, key: Tensor | None, step: Tensor
    ) -> tuple[dict[str, Tensor], Tensor]:
        """One step's physics and observation as a pure function of tensors (compiled on request).

        ``step`` ``[B]`` counts the steps before this one. Returns the new ("agents", ...)
        entries and whether the action and the new state are finite.
        """
        s = self.scenario
        action = agents["action"]
        command = (action * s.command_scale).clamp(-s.config.u_max, s.config.u_max)
        for obeys in (s.obeys_commands(agents), self._radio_obeys(agents, step)):
            if obeys is not None:  # leaders, crashed agents: their commands do nothing
                command = command * obeys.unsqueeze(-1)
        state = dict(s.move(agents, command, dt))
        finite = (
            torch.isfinite(action).all()
            & torch.isfinite(state["position"]).all()
            & torch.isfinite(state["velocity"]).all()
        )
        for name in self._carried:
            state.setdefault(name, agents[name])
        if s.observation_delay:  # the d states before this one, oldest first: the oldest is seen
            for name in ("position", "velocity"):
                past = agents[f"past_{name}"]
                state[f"past_{name}"] = torch.cat([past[..., 1:, :], agents[name].unsqueeze(-2)], -2)
        state.update(self._observe(state, agents["history"], self._comms(agents, key, step + 1)))
        cost = velocity_variance(state["velocity"])
        state["reward"] = (-cost).reshape(-1, 1, 1).expand(-1, self.n_agents, 1)
        return state, finite

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        agents = tensordict["agents"]
        inputs = {key: agents[key] for key in self._step_inputs}
        dt = self.scenario.draw_dt(self.batch_size[0], self.rng, self.device)
        key = tensordict["comms_key"].squeeze(-1) if self.channel is not None else None
        with torch.no_grad():  # one grad mode: a compiled step would recompile on the other
            state, finite = self._transition_step(inputs, dt, key, tensordict["step_count"].squeeze(-1))
        if not finite:
            self._check_finite("action", action=inputs["action"])
            self._check_finite("state", position=state["position"], velocity=state["velocity"])
        step_count = tensordict["step_count"] + 1
        truncated = step_count >= self.max_steps
        per_flock = {} if key is None else {"comms_key": tensordict["comms_key"]}
        return TensorDict(
            {
                "agents": TensorDict(state, batch_size=(*self.batch_size, self.n_agents), device=self.device),
                "step_count": step_count,
                "dt": dt.unsqueeze(-1),
                "done": truncated,
                "terminated": torch.zeros_like(truncated),
                "truncated": truncated,
                **per_flock,
            },
            batch_size=self.batch_size,
            device=self.device,
        )

    # ---------------------------------------------------------------------------- reset
    def _reset(self, tensordict: TensorDictBase | None = None, set_state: bool = False, **kwargs) -> TensorDictBase:
        B, N = self.batch_size[0], self.n_agents
        reset = None if tensordict is None else tensordict.get("_reset", None)
        flocks = None if reset is None or reset.all() else reset.reshape(B).nonzero().squeeze(-1)
        n_new = B if flocks is None else flocks.numel()

        if set_state:
            given = tensordict["agents"] if flocks is None else tensordict["agents"][flocks]
            state = {k: given[k] for k in ("position", "velocity", *self.scenario.extra_state)}
        else:
            state = self.scenario.initial_state(n_new, self.rng, self.device)
        self._check_finite("initial state", position=state["position"], velocity=state["velocity"])
        if tuple(state["position"].shape) != (n_new, N, 2):
            raise BadInput(
                f"scenario {self.scenario.name!r} gave positions of shape {tuple(state['position'].shape)}, "
                f"expected {(n_new, N, 2)}"
            )
        if d := self.scenario.observation_delay:
            state["past_position"] = state["position"].unsqueeze(-2).expand(-1, -1, d, -1).clone()
            state["past_velocity"] = state["velocity"].unsqueeze(-2).expand(-1, -1, d, -1).clone()
        per_flock, comms = {}, None
        step = torch.zeros(n_new, dtype=torch.int64, device=self.device)
        if self.channel is not None:
            faults = self.channel.draw_faults(n_new, N, self.comms_rng, self.device)
            state["fails"] = faults["fails"]
            per_flock["comms_key"] = faults["comms_key"].unsqueeze(-1)
            comms = self._comms(state, faults["comms_key"], step)
            if k := self.channel.delay:  # in flight before the start: the packet of step 0
                position, velocity = self._observed_state(state)
                state["sent_position"] = position.unsqueeze(-2).expand(-1, -1, k, -1).clone()
                state["sent_velocity"] = velocity.unsqueeze(-2).expand(-1, -1, k, -1).clone()
                if self.history_length > 1:
                    zeros = position.new_zeros(n_new, N, k, (self.history_length - 1) * N_FEATURES)
                    state["sent_history"] = zeros
        state.update(self._observe(state, None, comms))
        new = TensorDict(
            {
                "agents": TensorDict(state, batch_size=(n_new, N), device=self.device),
                "step_count": step.unsqueeze(-1),
                "dt": torch.zeros(n_new, 1, device=self.device),
                "done": torch.zeros(n_new, 1, dtype=torch.bool, device=self.device),
                "terminated": torch.zeros(n_new, 1, dtype=torch.bool, device=self.device),
                "truncated": torch.zeros(n_new, 1, dtype=torch.bool, device=self.device),
                **per_flock,
            },
            batch_size=(n_new,),
            device=self.device,
        )
        if flocks is None:
            return new
        # Partial reset: TorchRL keeps the entries of the flocks that were not reset.
        out = new.new_zeros(self.batch_size)
        out[flocks] = new
        return out

    def _set_seed(self, seed: int | None) -> None:
        if seed is not None:
            self.rng.manual_seed(int(seed))
            self.comms_rng.manual_seed(int(seed) ^ 0x5EED)
