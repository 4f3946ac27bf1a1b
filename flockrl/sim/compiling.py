"""How :class:`~flockrl.sim.env.FlockingEnv` compiles its transition, and times it.

The dense transition (:meth:`~flockrl.sim.dynamics.FlockDynamics.transition`, the tensor math of
a step) is compiled on request, after a warm-up of eager steps; the step count the warm-up counts
is part of the env's module state, so a resumed env compiles where the first one did. Whether a
run compiles is the app's to decide (its compile plan, :mod:`flockrl.app.machine.compile_plan`),
from the steps a run makes and what :meth:`~CompiledTransition.step_seconds` measures; the graph
it would compile is named by :meth:`~CompiledTransition.graph_key`.
"""

from __future__ import annotations

import dataclasses
import json
import time

import torch

from flockrl import rules
from flockrl.errors import BadInput, check
from flockrl.keys import GROUP


class CompiledTransition:
    """FlockingEnv's compiling and timing of its transition (a mixin: it reads the env's
    ``dynamics``, ``backend``, streams and specs)."""

    def compile(self, *, warmup: int | None = None, **kwargs) -> CompiledTransition:
        """``torch.compile`` the dense transition, the tensor math of a step; returns the env.

        TorchRL's ``compile=`` flag (True, or a dict of these arguments) calls this in place of EnvBase's, which
        would compile the TensorDict plumbing around an eager transition. ``warmup`` steps run eagerly first;
        ``kwargs`` go to ``torch.compile``. Steps have one shape, ``[B, N]``; resets of a few flocks stay eager. The
        cell list does not compile."""
        rules.NATURAL.or_none("no eager steps first")("warmup", warmup)
        if self.backend == "dense":
            # One graph per (B, N, K): a sweep builds a few envs per job (training, quick and full
            # evaluation), more than dynamo's default of 8 graphs per function before it gives up.
            torch._dynamo.config.recompile_limit = max(torch._dynamo.config.recompile_limit, 64)
            if self.dynamics.half_messages:  # else inductor keeps a fused kernel's float16 rounding in float32
                kwargs["options"] = {"emulate_precision_casts": True, **kwargs.get("options", {})}
            self._compiled_transition = torch.compile(self.dynamics.transition, dynamic=False, **kwargs)
            self._compile_after = self.transitions + (warmup or 0)
        return self

    def eager(self) -> CompiledTransition:
        """Undo :meth:`compile`."""
        self._compiled_transition = None
        return self

    def step_seconds(self, steps: int = 10, *, compiled: bool = False) -> list[float]:
        """The wall time of each of ``steps`` transitions of this env's shape, eager or compiled (the
        first compiled one of a new shape compiles), timed on a throwaway reset under zero actions: the
        env's random streams, step count and last output stay as they were, so a run that measures its
        envs flies the flocks it would have flown.

        Args:
            steps (int, optional): the transitions timed. Defaults to ``10``.

        Keyword Args:
            compiled (bool, optional): time the compiled transition (after :meth:`compile`). Defaults to
                ``False``: the eager one.

        Examples:
            >>> from flockrl import FlockingEnv
            >>> env = FlockingEnv(num_envs=2, n_agents=10, seed=0)
            >>> len(env.step_seconds(3))
            3
        """
        check("", [(rules.COUNT, "steps", steps), (rules.FLAG, "compiled", compiled)])
        if compiled and self._compiled_transition is None:
            raise BadInput("step_seconds(compiled=True) needs a compiled env: call env.compile() first")
        kept = (self.rng.get_state(), self.comms_rng.get_state(), self._shown, self.transitions)
        kept_compiled = self._compiled_transition, self._compile_after
        try:
            if not compiled:
                self._compiled_transition = None
            self._compile_after = -1
            state = self.reset()["state"]
            carried = {key: state["agents", key] for key in state["agents"].keys()}
            flock = {key: state[key] for key in state.keys() if key != GROUP}
            action = torch.zeros(*self.batch_size, self.n_agents, 2, device=self.device)
            seconds = []
            for _ in range(steps):
                start = time.perf_counter()
                carried, _, flock, _, _ = self.transition(carried, flock, action)
                seconds.append(time.perf_counter() - start)
        finally:
            self.rng.set_state(kept[0])
            self.comms_rng.set_state(kept[1])
            self._shown, self.transitions = kept[2], kept[3]
            self._compiled_transition, self._compile_after = kept_compiled
        return seconds

    def graph_key(self) -> str:
        """What the compiled transition's graph is made from, as one JSON line: the scenario and its config,
        the flocks, the aggregation, the neighbour back-end (and whether its pair pass is the kernel), the radio,
        the action and observation units, the reward and the device (torch's version and the machine are the
        caller's to add)."""
        described = {
            "scenario": self.scenario.name,
            "config": self.scenario.step_config(),  # what only the resets read is no part of the step
            "num_envs": self.batch_size[0],
            "aggregation": self.aggregation.as_dict(),
            "backend": self.backend,
            "channel": None if self.channel is None else dataclasses.asdict(self.channel.config),
            "half_messages": self.dynamics.half_messages,
            "pair_kernel": self.dynamics.fused_pairs,
            "action_scale": self.action_scale,
            "observation_norm": self.observation_norm,
            "reward": self.reward_mode,
            "device": str(self.device),
        }
        return json.dumps(described, sort_keys=True, default=str)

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
