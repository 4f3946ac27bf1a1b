"""FlockingEnv: B flocks of N agents stepped together as one TorchRL env.

The env is stateless in TorchRL's sense (like ``torchrl.envs.PendulumEnv`` or the Brax envs):
what it carries from step to step lives under ``"state"``, declared in ``state_spec``, and
``_step`` reads it back from the input tensordict. The observations are separate entries under
the agent group ``"agents"`` (batch ``[B, N]``): the state as the agents see it (position,
velocity, any scenario state), the features x_i, the causal aggregation history z_i
(``[B, N, K, 6]``, slot 0 = x_i) and both experts' actions. Transforms may rewrite or drop
observations freely; the dynamics only ever read ``"state"`` and the action.
docs/design.md gives the whole TensorDict contract.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torch import Tensor
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from flockrl import rules
from flockrl.errors import BadInput, check
from flockrl.keys import GROUP, N_FEATURES, Aggregation
from flockrl.sim import devices
from flockrl.sim.channel import Channel
from flockrl.sim.comms import CommsConfig
from flockrl.sim.diagnose import check_finite, check_observed, check_step
from flockrl.sim.dynamics import FlockDynamics
from flockrl.sim.neighbours import resolve_backend
from flockrl.sim.scenario import Scenario, available_scenarios, make_scenario

#: What the agents observe of the state, besides the scenario's own state.
OBSERVED = ("position", "velocity", "observation", "history", "expert_action", "local_expert_action")


class FlockingEnv(EnvBase):
    """Batched flocking env; see the module docstring and docs/design.md.

    Args:
        scenario: a scenario name (an entry point of ``flockrl.scenarios``) or a Scenario.
        num_envs: B, the number of flocks stepped together.
        aggregation: the history the controller observes (:class:`~flockrl.keys.Aggregation`:
            K slots, the shift operator; by default K = 3, the neighbours' mean); build it from
            the policy's, ``policy.aggregation``.
        neighbours: neighbour back-end, ``"auto"``, ``"dense"`` or ``"cell_list"``.
        compile: TorchRL's constructor flag (``True`` or a dict of :meth:`compile` arguments):
            ``torch.compile`` the dense transition, after a one-off compilation per shape
            (``benchmarks/bench_env.py`` measures both). The cell list does not compile.
        comms: the radio between neighbours (:class:`~flockrl.sim.comms.CommsConfig`: loss, delay,
            failures); None is the ideal channel.
        device: where the flocks live. seed: the env's own random stream.
        **scenario_params: with a scenario name, its parameters (``n_agents``, ``radius``,
            ``rho``, ``dt``, ``u_max``, ``max_steps``, ``v_init``, ...; None keeps a default).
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
            ],
        )
        device = devices.device(device)
        if comms is not None:  # a radio that cannot show anything in these episodes
            comms.fits(scenario.config.n_agents, scenario.config.max_steps)
        super().__init__(batch_size=torch.Size([num_envs]), device=device)
        self.scenario = scenario
        cfg = scenario.config
        self.n_agents = cfg.n_agents
        self.radius = cfg.radius
        self.rho = cfg.radius if cfg.rho is None else cfg.rho
        self.aggregation = aggregation
        self.max_steps = cfg.max_steps
        self.backend = resolve_backend(neighbours, cfg.n_agents)
        self.channel = Channel(comms) if comms is not None and comms.faulty else None  # else: the ideal one
        message_dtype = "float32" if comms is None else comms.message_dtype
        self.dynamics = FlockDynamics(scenario, aggregation, self.backend, self.channel, message_dtype)
        self.observation_delay = self.dynamics.observation_delay
        self._compiled_transition, self._compile_after = None, 0
        self.transitions = 0  # steps made so far (compile's warm-up counts them)
        self.rng = torch.Generator(device=self.device)
        self.comms_rng = torch.Generator(device=self.device)  # keeps the channel off the env's stream
        self._set_seed(int(torch.randint(0, 2**62, ())) if seed is None else seed)
        self._make_specs()

    # ---------------------------------------------------------------------- compiling
    def compile(self, *, warmup: int | None = None, **kwargs) -> FlockingEnv:
        """``torch.compile`` the dense transition, the tensor math of a step; returns the env.

        TorchRL's ``compile=`` constructor flag calls this (``FlockingEnv(compile=True)``, or a
        dict of these arguments) in place of EnvBase's, which would compile the TensorDict
        plumbing of ``step_and_maybe_reset`` around an eager transition. ``warmup`` steps run
        eagerly first (as EnvBase's ``warmup``); ``kwargs`` go to ``torch.compile``. Steps have one
        shape, ``[B, N]``; resets of a few flocks stay eager rather than recompile. The cell list
        does not compile.
        """
        rules.NATURAL.or_none("no eager steps first")("warmup", warmup)
        if self.backend == "dense":
            # One graph per (B, N, K): a sweep builds a few envs per job (training, quick and full
            # evaluation), more than dynamo's default of 8 graphs per function before it gives up.
            torch._dynamo.config.recompile_limit = max(torch._dynamo.config.recompile_limit, 64)
            self._compiled_transition = torch.compile(self.dynamics.transition, dynamic=False, **kwargs)
            self._compile_after = self.transitions + (warmup or 0)
        return self

    def eager(self) -> FlockingEnv:
        """Undo :meth:`compile`."""
        self._compiled_transition = None
        return self

    def _transition_step(self, *args):
        self.transitions += 1
        if self._compiled_transition is not None and self.transitions > self._compile_after:
            return self._compiled_transition(*args)
        return self.dynamics.transition(*args)

    def get_extra_state(self) -> dict:
        """The step count, in ``state_dict()``: a resumed env compiles where the first one did."""
        return {"transitions": self.transitions}

    def set_extra_state(self, state: dict) -> None:
        self.transitions = state["transitions"]

    @property
    def group_map(self) -> dict[str, list[str]]:
        """The one agent group, as TorchRL's multi-agent tools read it."""
        return {GROUP: [f"agent_{i}" for i in range(self.n_agents)]}

    # ----------------------------------------------------------------------------- specs
    @property
    def packet_size(self) -> int:
        """What an agent broadcasts per step: position, velocity and K - 1 slots of features."""
        return 4 + (self.aggregation.K - 1) * N_FEATURES

    def _carried(self) -> tuple[dict, dict]:
        """The carried state's entries, per agent and per flock: ``name -> (trailing shape, dtype)``."""
        K = self.aggregation.K
        agent = {
            "position": ((2,), torch.float32),
            "velocity": ((2,), torch.float32),
            "history": ((K, N_FEATURES), torch.float32),
            **self.scenario.extra_state,
        }
        flock = {"step": ((1,), torch.int64)}
        if self.observation_delay is not None:
            agent["past_states"] = ((self.observation_delay.length, 4), torch.float32)
        if self.channel is not None:
            channel_agent, channel_flock = self.channel.state_spec(self.packet_size)
            agent |= channel_agent
            flock |= channel_flock
        return agent, flock

    def _make_specs(self) -> None:
        B, N, K = self.batch_size[0], self.n_agents, self.aggregation.K
        dev = self.device

        def spec(shape, dtype):
            if dtype == torch.bool:
                return Categorical(2, shape, dtype=torch.bool, device=dev)
            return Unbounded(shape, dtype=dtype, device=dev)

        agent, flock = self._carried()
        state = Composite(
            agents=Composite({k: spec((B, N, *tail), dt) for k, (tail, dt) in agent.items()}, shape=(B, N)),
            **{k: spec((B, *tail), dt) for k, (tail, dt) in flock.items()},
            shape=(B,),
        )
        observed = {
            "position": spec((B, N, 2), torch.float32),
            "velocity": spec((B, N, 2), torch.float32),
            "observation": spec((B, N, N_FEATURES), torch.float32),
            "history": spec((B, N, K, N_FEATURES), torch.float32),
            "expert_action": spec((B, N, 2), torch.float32),
            "local_expert_action": spec((B, N, 2), torch.float32),
            **{k: spec((B, N, *tail), dt) for k, (tail, dt) in self.scenario.extra_state.items()},
        }
        self.observation_spec = Composite(
            agents=Composite(observed, shape=(B, N)),
            step_count=spec((B, 1), torch.int64),
            dt=spec((B, 1), torch.float32),
            state=state.clone(),
            shape=(B,),
        )
        self.state_spec = Composite(state=state, shape=(B,))
        limit = self.scenario.action_limit
        self.action_spec = Composite(
            agents=Composite(action=Bounded(-limit, limit, (B, N, 2), device=dev), shape=(B, N)), shape=(B,)
        )
        self.reward_spec = Composite(agents=Composite(reward=spec((B, N, 1), torch.float32), shape=(B, N)), shape=(B,))
        done = Categorical(2, (B, 1), dtype=torch.bool, device=dev)
        self.full_done_spec = Composite(done=done, terminated=done.clone(), truncated=done.clone(), shape=(B,))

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
        return self._output(*self.transition(carried, flock, tensordict["agents", "action"]))

    def transition(
        self, carried: dict[str, Tensor], flock: dict[str, Tensor], action: Tensor
    ) -> tuple[dict, dict, dict, Tensor, Tensor]:
        """One step on plain tensors: what :meth:`step` does, without the TensorDicts.

        ``carried`` and ``flock`` are the carried state's per-agent and per-flock entries (as
        under ``("state", "agents")`` and ``"state"``), ``action`` ``[B, N, 2]``. Draws dt from
        the env's stream, checks that the action and the new state are finite, and returns the
        new carried entries, the observations (with ``"reward"``), the new per-flock entries,
        dt and truncated (``[B, 1]``): what :meth:`_output` assembles.
        """
        dt = self.scenario.draw_dt(self.batch_size[0], self.rng, self.device)
        key = flock["comms_key"].squeeze(-1) if self.channel is not None else None
        step = flock["step"]
        with torch.no_grad():  # one grad mode: a compiled step would recompile on the other
            carried, observed, finite = self._transition_step(carried, action, dt, key, step.squeeze(-1))
        if not finite:
            check_finite("action", action=action)
            check_step(self.scenario, carried, observed, int(step.max()) + 1)
        step = step + 1
        return carried, observed, {**flock, "step": step}, dt.unsqueeze(-1), step >= self.max_steps

    def _output(self, carried: dict, observed: dict, flock: dict, dt: Tensor, truncated: Tensor) -> TensorDict:
        """The tensordict of one step or reset (or of a stack of them, ``truncated`` ``[*batch, 1]``):
        observations, carried state, done flags; the observations the state carries are its tensors."""
        batch = truncated.shape[:-1]
        observed = observed | {name: carried[name] for name in ("position", "velocity", *self.scenario.extra_state)}
        agents_shape, device = (*batch, self.n_agents), self.device
        return TensorDict(
            {
                GROUP: TensorDict(observed, batch_size=agents_shape, device=device),
                "state": TensorDict(
                    {GROUP: TensorDict(carried, batch_size=agents_shape, device=device), **flock},
                    batch_size=batch,
                    device=device,
                ),
                "step_count": flock["step"],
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

        if set_state:
            given = tensordict[GROUP] if flocks is None else tensordict[GROUP][flocks]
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
        new = self._output(
            carried, observed, flock, position.new_zeros(n_new, 1), torch.zeros_like(step, dtype=torch.bool)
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
