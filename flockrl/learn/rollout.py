"""DAgger batches of a FlockingEnv without per-step overhead: bit for bit TorchRL's Collector's.

Through TorchRL's Collector every step assembles TensorDicts (the env's output, ``step_mdp``, the
carrier, the copies each policy is handed) around the flocking math; at one flock of 100 agents
that plumbing costs several times the math. :class:`FlockRollout` collects the same batch from a
bare :class:`~flockrl.sim.env.FlockingEnv` when the batch is whole episodes (rows of T = the env's
episode length, from a reset): per step it calls the mixture on a small TensorDict of just the
keys its policies read and the env's pure step, :meth:`~flockrl.sim.env.FlockingEnv.transition`
(compiled with the env), and keeps the step's tensors; after the last step each entry is
stacked once into ``[B, T + 1]`` (the observations after step t are both the ``"next"`` of step
t and the root of step t + 1: one tensor, two views) and :meth:`FlockingEnv._output` assembles
the batch's TensorDict once. The random streams are drawn in the same order as through the
Collector (the mixture's coins, the env's dt, its resets), and the carrier left for the next
batch and TorchRL's trajectory ids are the same, so the batches are the Collector's bit for bit
(``tests/test_collector.py`` checks it on several scenarios).
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.collectors import Collector

from flockrl.keys import DT, GROUP, STATE, STEP_COUNT
from flockrl.learn.dagger import TRAJ_IDS, MixturePolicy
from flockrl.sim.env import OBSERVED, FlockingEnv

#: What a policy may read, as a function of the step's (carried, observed, flock, dt, trajectories).
Source = Callable[[dict, dict, dict, torch.Tensor, torch.Tensor], torch.Tensor]


def _source(key, env: FlockingEnv) -> Source | None:
    """Where the fast rollout finds the entry ``key`` of the tensordict a policy sees (None: nowhere)."""
    if key == TRAJ_IDS:
        return lambda carried, observed, flock, dt, trajectories: trajectories
    if key == STEP_COUNT:
        return lambda carried, observed, flock, dt, trajectories: flock["step"]
    if key == DT:
        return lambda carried, observed, flock, dt, trajectories: dt
    if isinstance(key, tuple) and len(key) == 2 and key[0] == GROUP:
        name = key[1]
        if name in ("position", "velocity", *env.scenario.extra_state):
            return lambda carried, observed, flock, dt, trajectories: carried[name]
        if name in OBSERVED:
            return lambda carried, observed, flock, dt, trajectories: observed[name]
    return None


class FlockRollout:
    """Collects :class:`~flockrl.learn.dagger.DAggerCollector`'s batches of a bare FlockingEnv; see the
    module docstring. It shares the Collector's carrier and trajectory pool, so batches of either
    path follow one another."""

    def __init__(self, env: FlockingEnv, mixture: MixturePolicy, collector: Collector, steps: int):
        self.env, self.mixture, self.collector, self.steps = env, mixture, collector, steps
        reads = sorted(set(mixture.expert.in_keys) | set(mixture.learner.in_keys), key=str)
        self.inputs = [(key, _source(key, env)) for key in reads]

    @staticmethod
    def unsupported(env, mixture: MixturePolicy, steps: int) -> str | None:
        """Why the fast rollout cannot collect these batches, or None when it can."""
        if type(env) is not FlockingEnv:
            return f"the env is a {type(env).__name__}, not a bare FlockingEnv"
        if steps != env.max_steps:
            return f"episode_length={steps} is not the env's episode length, {env.max_steps}"
        unknown = [key for key in mixture.in_keys if _source(key, env) is None]
        if unknown:
            return f"the policies read {unknown}, which the fast rollout does not hand them"
        if mixture.action_key in mixture.in_keys:
            return f"a policy reads the action {mixture.action_key}, which the other one writes"
        return None

    def starts_here(self) -> bool:
        """Whether the next batch starts with every env at the start of an episode."""
        return not self.collector._carrier[STEP_COUNT].any()

    @torch.no_grad()
    def collect(self) -> TensorDictBase:
        env, mixture, T = self.env, self.mixture, self.steps
        carrier = self.collector._carrier
        state = carrier[STATE]
        carried = {key: state[GROUP, key] for key in state[GROUP].keys()}
        flock = {key: state[key] for key in state.keys() if key != GROUP}
        observed = {name: carrier[GROUP, name] for name in OBSERVED if name not in ("position", "velocity")}
        dt, truncated = carrier[DT], carrier["truncated"]
        trajectories = carrier[TRAJ_IDS]
        B = trajectories.shape[0]
        frames = [(carried, observed, flock, dt, truncated)]  # the state before each step, and after the last
        acted = []  # what the mixture wrote at each step
        if mixture.schedule is not None:
            mixture.begin_episodes(trajectories, torch.Size([B]))  # trajectories change at resets only
        policy_input = TensorDict(batch_size=[B])  # each policy reads its keys and writes the action
        action_key = mixture.action_key

        def expert_action():
            return mixture.expert(policy_input).get(action_key)

        def learner_action():
            return mixture.learner(policy_input).get(action_key)

        for t in range(T):
            for name, source in self.inputs:
                policy_input.set(name, source(carried, observed, flock, dt, trajectories))
            acted.append(mixture.act(policy_input.batch_size, expert_action, learner_action))
            # Every step of a batch has the first step's shapes, dtypes and devices: once that one
            # has passed (and compiled) the guards, the rest skips dynamo's guard evaluation.
            with torch.compiler.set_stance("default", skip_guard_eval_unsafe=t > 0):
                carried, observed, flock, dt, truncated = env.transition(carried, flock, acted[-1][0])
            frames.append((carried, observed, flock, dt, truncated))

        stack = _Stacker()
        carried, flock = (stack.entries([frame[i] for frame in frames]) for i in (0, 2))
        observed = stack.entries([{k: v for k, v in frame[1].items() if k != "reward"} for frame in frames])
        dt, truncated = (stack([frame[i] for frame in frames]) for i in (3, 4))
        trajectory = env._output(carried, observed, flock, dt, truncated)  # [B, T + 1]
        batch, after = trajectory[:, :T], trajectory[:, 1:]
        after.set((GROUP, "reward"), stack([frame[1]["reward"] for frame in frames[1:]]))
        for k, key in enumerate(mixture.out_keys):
            batch.set(key, stack([step[k] for step in acted]))
        batch.set(TRAJ_IDS, trajectories.unsqueeze(1).expand(B, T).clone())
        batch.set("next", after)

        # The Collector's carrier after the last step: the reset flocks, what the mixture wrote
        # at the last step besides the env's own entries (step_mdp keeps it), the next trajectory ids.
        following = env.reset()
        for key, value in zip(mixture.out_keys, acted[-1]):
            if key not in following.keys(True):
                following.set(key, value)
        following.set(TRAJ_IDS, self.collector._traj_pool.get_traj_and_increment(B, device=trajectories.device))
        if carrier.device is None:
            batch.clear_device_()
            following.clear_device_()
        self.collector._carrier = following
        return batch


class _Stacker:
    """``torch.stack(values, 1)``, once per distinct sequence of tensors: entries that hold the
    same tensor at every step (the history the state carries and the agents observe, done and
    truncated) share one stacked tensor."""

    def __init__(self):
        self.done: dict[tuple[int, ...], torch.Tensor] = {}

    def __call__(self, values: list[torch.Tensor]) -> torch.Tensor:
        ids = tuple(map(id, values))
        if ids not in self.done:
            self.done[ids] = torch.stack(values, 1)
        return self.done[ids]

    def entries(self, dicts: list[dict]) -> dict[str, torch.Tensor]:
        return {key: self([d[key] for d in dicts]) for key in dicts[0]}
