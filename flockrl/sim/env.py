"""FlockingEnv: B flocks of N agents stepped together as one TorchRL env.

The env is stateless in TorchRL's sense (like ``torchrl.envs.PendulumEnv`` or the Brax envs): what it carries from
step to step lives under ``"state"``, declared in ``state_spec``, and ``_step`` reads it back from the input
tensordict; a step is a pure function of that state and the action (random step lengths come from a key the state
carries, :mod:`flockrl.sim.noise`). What an agent may observe is under the agent group ``"agents"`` (batch
``[B, N]``): the features x_i and the causal aggregation history z_i (``[B, N, K, 6]``, slot 0 = x_i), beside its
action and reward. What no agent observes is under ``"privileged"`` (batch ``[B, N]``): the global positions and
velocities, any scenario state and both experts' actions. Every observation is a tensor of its own, shared with
nothing the env carries: transforms may rewrite them in place or drop them, and the flock's trajectory stays bit for
bit what it was. docs/design.md gives the whole TensorDict contract.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torch import Tensor
from torchrl.envs import EnvBase

from flockrl import rules
from flockrl.errors import BadInput, check
from flockrl.keys import AGENT_OBSERVATIONS, GROUP, N_FEATURES, PRIVILEGED, Aggregation
from flockrl.sim import devices
from flockrl.sim.channel import Channel
from flockrl.sim.comms import CommsConfig
from flockrl.sim.compiling import CompiledTransition
from flockrl.sim.diagnose import check_finite, check_observed, check_step
from flockrl.sim.dynamics import FlockDynamics
from flockrl.sim.neighbours import resolve_backend
from flockrl.sim.noise import FlockNoise
from flockrl.sim.scenario import Scenario, available_scenarios, make_scenario
from flockrl.sim.specs import make_specs

#: The experts' actions, computed at every state (privileged: no agent observes them).
EXPERT_ENTRIES = ("expert_action", "local_expert_action")


class FlockingEnv(CompiledTransition, EnvBase):
    """B flocks of N agents stepped together: a stateless TorchRL env (see the module docstring).

    Args:
        scenario (str or Scenario, optional): a scenario's name (an entry point of ``flockrl.scenarios``) or a
            :class:`~flockrl.Scenario`. Defaults to ``"random_flock"``.

    Keyword Args:
        num_envs (int, optional): B, the number of flocks stepped together. Defaults to ``1``.
        aggregation (Aggregation, optional): the history the controller observes (K slots, the shift operator);
            build it from the policy's, ``policy.aggregation``. Defaults to ``None``: K = 3, the neighbours' mean.
        neighbours (str, optional): the back-end, ``"auto"``, ``"dense"`` or ``"cell_list"``. Defaults to ``"auto"``.
        comms (CommsConfig, optional): the radio (loss, delay, failures). Defaults to ``None``: the ideal channel.
        action_scale (float, optional): None (the paper's semantics): the action is the command in the policy's units,
            bounded by ``u_max / l``. A number s: the action spec is [-1, 1] and an action a asks for the command s a
            (scaled by l and saturated at u_max as always), the experts' in the same units (above 1 where s is below
            ``u_max / l``); ``scenario.action_limit`` maps [-1, 1] onto the whole range. Defaults to ``None``.
        observation_norm (str, optional): ``"none"`` (the paper's features) or ``"symlog"``: the agents are shown
            sign(x) log(1 + |x|) of their features and history, bounded by +-89 (the sums of d / s^2 reach 1e8
            when agents nearly meet); the history the env carries stays the raw recursion. Defaults to ``"none"``.
        reward (str, optional): ``"flock"``: every agent's reward is the flock's, minus its velocity variance c =
            (1/N) sum_i ||v_i - mean v||^2 (the paper's cost, step by step: a flock's return is minus its episode
            cost). ``"agent"``: agent i's is minus its own share, ||v_i - mean v||^2, whose mean is the flock's (a
            credit its own action moves, for IPPO's per-agent critics). Defaults to ``"flock"``.
        pair_kernel (str, optional): the ideal channel's dense pair pass as :mod:`flockrl.sim.pair_kernel`'s C++ kernel:
            ``"auto"`` where it builds (else torch's ops, warned once), ``"on"`` or ``"off"``. Defaults to ``"auto"``.
        device (str or torch.device, optional): where the flocks live. Defaults to ``"cpu"``.
        seed (int, optional): the env's own random stream. Defaults to ``None``: a random seed.
        compile (bool or dict, optional): TorchRL's constructor flag (True, or a dict of :meth:`compile`'s arguments):
            ``torch.compile`` the dense transition after a one-off compilation per shape. Defaults to ``False``.
        **scenario_params: with a scenario's name, its parameters (``n_agents``, ``radius``, ``rho``, ``dt``,
            ``u_max``, ``max_steps``, ``v_init``, ...; None keeps a default).

    Examples:
        >>> from flockrl import FlockingEnv, GlobalExpert
        >>> env = FlockingEnv("random_flock", num_envs=2, n_agents=10, compile=False, seed=0)
        >>> rollout = env.rollout(5, GlobalExpert())
        >>> rollout["agents", "history"].shape  # [B, T, N, K, 6]
        torch.Size([2, 5, 10, 3, 6])
    """

    _supports_set_state = True

    def __init__(
        self,
        scenario: str | Scenario = "random_flock",
        *,
        num_envs: int = 1,
        aggregation: Aggregation | None = None,
        neighbours: str = "auto",
        comms: CommsConfig | None = None,
        action_scale: float | None = None,
        observation_norm: str = "none",
        reward: str = "flock",
        pair_kernel: str = "auto",
        device: str | torch.device = "cpu",
        seed: int | None = None,
        **scenario_params,
    ):
        if not isinstance(scenario, (str, Scenario)):
            raise BadInput(
                f"scenario={scenario!r} is not allowed: expected a scenario's name "
                f"({', '.join(available_scenarios())}) or a flockrl.Scenario"
            )
        if isinstance(scenario, str):
            scenario = make_scenario(scenario, **scenario_params)
        elif scenario_params:
            raise BadInput("pass parameters to the Scenario object itself, not to FlockingEnv, when giving one")
        aggregation = Aggregation() if aggregation is None else aggregation
        check(
            "",
            [
                (rules.COUNT, "num_envs", num_envs),
                (rules.instance(Aggregation, "a flockrl.keys.Aggregation"), "aggregation", aggregation),
                (rules.NEIGHBOURS, "neighbours", neighbours),
                (rules.instance(CommsConfig, "a flockrl.CommsConfig").or_none("the ideal channel"), "comms", comms),
                (rules.RANDOM_SEED.or_none("a random seed"), "seed", seed),
                (rules.ACTION_SCALE.or_none("the paper's units"), "action_scale", action_scale),
                (rules.OBSERVATION_NORM, "observation_norm", observation_norm),
                (rules.REWARD, "reward", reward),
                (rules.PAIR_KERNEL, "pair_kernel", pair_kernel),
            ],
        )
        device = devices.device(device)
        if comms is not None:  # a radio that cannot show anything in these episodes
            comms.fits(scenario.config.n_agents, scenario.config.max_steps)
        super().__init__(batch_size=torch.Size([num_envs]), device=device)
        self.scenario, cfg = scenario, scenario.config
        self.n_agents, self.radius = cfg.n_agents, cfg.radius
        self.rho = cfg.radius if cfg.rho is None else cfg.rho
        self.aggregation, self.max_steps = aggregation, cfg.max_steps
        self.backend = resolve_backend(neighbours, cfg.n_agents)
        self.channel = Channel(comms) if comms is not None and comms.faulty else None  # else: the ideal one
        self.action_scale = None if action_scale is None else float(action_scale)
        self.observation_norm, self.reward_mode = observation_norm, reward
        dtype = "float32" if comms is None else comms.message_dtype
        settings = (self.action_scale, observation_norm, reward, dtype, pair_kernel)
        self.dynamics = FlockDynamics(scenario, aggregation, self.backend, self.channel, *settings)
        self.observation_delay = self.dynamics.observation_delay
        self._compiled_transition, self._compile_after = None, 0
        self.transitions = 0  # steps made so far (compile's warm-up counts them)
        self.rng = torch.Generator(device=self.device)
        self.comms_rng = torch.Generator(device=self.device)  # keeps the channel off the env's stream
        self._set_seed(int(torch.randint(0, 2**62, ())) if seed is None else seed)
        self._make_specs()
        self._shown = None  # the last output of reset() or step(), for render()

    @property
    def group_map(self) -> dict[str, list[str]]:
        """The one agent group, as TorchRL's multi-agent tools read it."""
        return {GROUP: [f"agent_{i}" for i in range(self.n_agents)]}

    @property
    def agent_observation_keys(self) -> list[tuple[str, str]]:
        """What an agent may observe: every observation under ``"agents"`` (what the GNN reads)."""
        return [(GROUP, name) for name in AGENT_OBSERVATIONS]

    @property
    def privileged_keys(self) -> list[tuple[str, str]]:
        """What no agent observes: global positions and velocities, scenario state, the experts."""
        return [(PRIVILEGED, name) for name in self.observation_spec[PRIVILEGED].keys()]

    # ----------------------------------------------------------------------------- specs
    @property
    def packet_size(self) -> int:
        """What an agent broadcasts per step: position, velocity and K - 1 slots of features."""
        return 4 + (self.aggregation.K - 1) * N_FEATURES

    def _make_specs(self) -> None:
        specs = make_specs(self)
        self.observation_spec, self.state_spec = specs["observation"], specs["state"]
        self.action_spec, self.reward_spec, self.full_done_spec = specs["action"], specs["reward"], specs["done"]

    # ------------------------------------------------------------------------- stepping
    def _state_of(self, tensordict: TensorDictBase) -> TensorDictBase:
        state = tensordict.get("state", None)
        if state is None:
            raise BadInput(
                "FlockingEnv.step needs the carried state under 'state' (declared in env.state_spec): pass "
                "the tensordict that reset() or the previous step returned, with the action set in it"
            )
        return state

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        state = self._state_of(tensordict)
        agents = state["agents"]
        carried = {key: agents[key] for key in agents.keys()}
        flock = {key: state[key] for key in state.keys() if key != GROUP}
        self._shown = self._output(*self.transition(carried, flock, tensordict["agents", "action"]))
        return self._shown

    def transition(
        self, carried: dict[str, Tensor], flock: dict[str, Tensor], action: Tensor
    ) -> tuple[dict, dict, dict, Tensor, Tensor]:
        """One step on plain tensors: what :meth:`step` does, without the TensorDicts.

        ``carried`` and ``flock`` are the carried state's per-agent and per-flock entries (as under
        ``("state", "agents")`` and ``"state"``), ``action`` ``[B, N, 2]``. A pure function of them: dt comes from the
        scenario, random ones from the flock's noise key. Checks that the action and the new state are finite, and
        returns the new carried entries, the observations (with ``"reward"``; the history may be the carried tensor),
        the new per-flock entries, dt and truncated (``[B, 1]``): what :meth:`_output` assembles."""
        step = flock["step"]
        noise = FlockNoise(flock["noise_key"].squeeze(-1), step.squeeze(-1)) if self.scenario.random_steps else None
        dt = self.scenario.draw_dt(step.shape[0], noise, self.device)
        key = flock["comms_key"].squeeze(-1) if self.channel is not None else None
        with torch.no_grad():  # one grad mode: a compiled step would recompile on the other
            carried, observed, finite = self._transition_step(carried, action, dt, key, step.squeeze(-1))
        if not finite:
            check_finite("action", action=action)
            check_step(self.scenario, carried, observed, int(step.max()) + 1)
        step = step + 1
        return carried, observed, {**flock, "step": step}, dt.unsqueeze(-1), step >= self.max_steps

    def _output(
        self, carried: dict, observed: dict, flock: dict, dt: Tensor, truncated: Tensor, fresh: bool = True
    ) -> TensorDict:
        """The tensordict of one step or reset (or of a stack of them, ``truncated`` ``[*batch, 1]``): observations,
        privileged entries, carried state, done flags. ``fresh``: every observation that is a tensor the state carries
        (position, velocity, the history) is a copy, so that nothing done to an observation reaches the dynamics; a
        rollout that stacks steps itself and never hands these tensors to anyone's transform may share them."""
        batch = truncated.shape[:-1]
        seen = {name: observed[name] for name in (*AGENT_OBSERVATIONS, "reward") if name in observed}
        privileged = {name: observed[name] for name in EXPERT_ENTRIES}
        privileged |= {name: carried[name] for name in ("position", "velocity", *self.scenario.extra_state)}
        step_count = flock["step"]
        if fresh:
            carried_ids = {id(value) for value in (*carried.values(), *flock.values())}

            def own(value: Tensor) -> Tensor:
                return value.clone() if id(value) in carried_ids else value

            seen = {name: own(value) for name, value in seen.items()}
            privileged = {name: own(value) for name, value in privileged.items()}
            step_count = own(step_count)
        agents_shape, device = (*batch, self.n_agents), self.device
        return TensorDict(
            {
                GROUP: TensorDict(seen, batch_size=agents_shape, device=device),
                PRIVILEGED: TensorDict(privileged, batch_size=agents_shape, device=device),
                "state": TensorDict(
                    {GROUP: TensorDict(carried, batch_size=agents_shape, device=device), **flock},
                    batch_size=batch,
                    device=device,
                ),
                "step_count": step_count,
                "dt": dt,
                "done": truncated,
                "terminated": torch.zeros_like(truncated),
                "truncated": truncated,
            },
            batch_size=batch,
            device=device,
        )

    # ---------------------------------------------------------------------------- reset
    def _reset(self, tensordict: TensorDictBase | None = None, set_state: bool = False, **kwargs) -> TensorDictBase:
        B, N = self.batch_size[0], self.n_agents
        reset = None if tensordict is None else tensordict.get("_reset", None)
        flocks = None if reset is None or reset.all() else reset.reshape(B).nonzero().squeeze(-1)
        n_new = B if flocks is None else flocks.numel()

        if set_state:  # from the given privileged entries (an older flockrl's: under "agents")
            group = PRIVILEGED if PRIVILEGED in tensordict.keys() else GROUP
            given = tensordict[group] if flocks is None else tensordict[group][flocks]
            carried = {k: given[k] for k in ("position", "velocity", *self.scenario.extra_state)}
        else:
            carried = self.scenario.initial_state(n_new, self.rng, self.device)
        check_finite("initial state", position=carried["position"], velocity=carried["velocity"])
        if tuple(carried["position"].shape) != (n_new, N, 2):
            raise BadInput(
                f"scenario {self.scenario.name!r} gave positions of shape {tuple(carried['position'].shape)}, "
                f"expected {(n_new, N, 2)}"
            )
        position, velocity = carried["position"], carried["velocity"]
        carried["history"] = position.new_zeros(n_new, N, self.aggregation.K, N_FEATURES)
        if self.observation_delay is not None:
            carried["past_states"] = self.observation_delay.start(torch.cat([position, velocity], -1))
        step = torch.zeros(n_new, 1, dtype=torch.int64, device=self.device)
        flock, key = {"step": step}, None
        if self.scenario.random_steps:  # the flock's own noise key: its steps' randomness, carried
            flock["noise_key"] = torch.randint(0, 2**32, (n_new, 1), generator=self.rng, device=self.device)
        if self.channel is not None:
            scale = self.scenario.command_scale
            seen = carried["past_states"][..., 0, :] if self.observation_delay is not None else None
            first = torch.cat([position, velocity], -1) if seen is None else seen
            packet = torch.cat([first / scale, position.new_zeros(n_new, N, self.packet_size - 4)], -1)
            channel_agent, channel_flock = self.channel.reset(packet, self.comms_rng)
            carried |= channel_agent
            flock |= channel_flock
            key = flock["comms_key"].squeeze(-1)
        observed, updates = self.dynamics.observe(carried, step.squeeze(-1), key)
        check_observed(self.scenario, observed, position, "at reset")
        carried |= updates
        carried["history"] = observed["history"]
        observed = self.dynamics.present(observed)
        new = self._output(
            carried, observed, flock, position.new_zeros(n_new, 1), torch.zeros_like(step, dtype=torch.bool)
        )
        if flocks is None:
            self._shown = new
            return new
        # Partial reset: TorchRL keeps the entries of the flocks that were not reset.
        out = new.new_zeros(self.batch_size)
        out[flocks] = new
        return out

    def _set_seed(self, seed: int | None) -> None:
        if seed is not None:
            self.rng.manual_seed(int(seed))
            self.comms_rng.manual_seed(int(seed) ^ 0x5EED)

    # ---------------------------------------------------------------------------- render
    def render(self, tensordict: TensorDictBase | None = None, mode: str = "rgb_array", flock: int = 0, **view):
        """One flock drawn as an image (``mode="rgb_array"``: ``[H, W, 3]`` uint8), as TorchRL's
        ``PixelRenderTransform`` (``pass_tensordict=True``) and ``VideoRecorder`` take it: the state of ``tensordict``
        (any batch shape; its privileged positions and velocities, else its carried state) or else the last state
        ``reset()`` or ``step()`` returned. ``flock`` picks one of the flattened batch; ``view`` sets the figure
        (``size`` in inches, ``dpi``)."""
        if mode != "rgb_array":
            raise BadInput(f"render(mode={mode!r}) is not allowed: FlockingEnv renders mode='rgb_array' only")
        td = tensordict if tensordict is not None else self._shown
        if td is None:
            raise BadInput("render() has nothing to draw yet: reset the env first, or pass a tensordict")
        from flockrl.sim.view import state_image  # matplotlib loads only to draw

        return state_image(td, self.n_agents, self.radius, flock, **view)
