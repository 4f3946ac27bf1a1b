"""Rollouts of a FlockingEnv without per-step TensorDict plumbing: DAgger's rounds and the
evaluations both collect through :class:`FlockRollout`.

Through TorchRL's per-step plumbing every step assembles TensorDicts (the env's output,
``step_mdp``, the carrier, the copies each policy is handed) around the flocking math; at one
flock of 100 agents that costs several times the math. :class:`FlockRollout` steps a bare
:class:`~flockrl.sim.env.FlockingEnv` through its pure step,
:meth:`~flockrl.sim.env.FlockingEnv.transition` (compiled with the env), handing the policy a small
TensorDict of the keys it reads (what the env carries, as copies: a policy that writes into its
input changes no flock); after the last step each entry is stacked once into ``[B, T + 1]`` (the
observations after step t are both the ``"next"`` of step t and the root of step t + 1: one
tensor, two views; the raw history is one stack for the agents and the carried state) and
:meth:`FlockingEnv._output` assembles the batch. The next batch starts from a copy of the last
step: whatever is done to a batch, in place or not, leaves the flocks' trajectories as they are.

The batch is what TorchRL's Collector yields for the same env and policy, bit for bit: the same
keys and layout, trajectory ids under ``("collector", "traj_ids")``, the random streams drawn in
the same order (the policy's, the env's dt, its resets). The rollout owns what carries over from
one batch to the next, its carrier (the flocks' state and observations where the last batch
ended) and its trajectory counter, and :meth:`state_dict` saves them with the env's random
streams, so a resumed rollout continues bit for bit. Every flock of the env is at the same step
(they start together and are truncated together), so a batch of T steps lies within an episode
when T divides the episode length; after the episode's last step the flocks are reset.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from tensordict import TensorDict, TensorDictBase

from flockrl.errors import BadInput
from flockrl.keys import AGENT_OBSERVATIONS, DT, GROUP, PRIVILEGED, STATE, STEP_COUNT, TRAJ_IDS
from flockrl.learn.mixture import MixturePolicy
from flockrl.sim.env import EXPERT_ENTRIES, FlockingEnv

#: What a policy may read, as a function of the step's (carried, observed, flock, dt, trajectories).
Source = Callable[[dict, dict, dict, torch.Tensor, torch.Tensor], torch.Tensor]


def _source(key, env: FlockingEnv) -> Source | None:
    """Where the rollout finds the entry ``key`` of the tensordict a policy sees (None: nowhere).
    What the env carries is handed out as a copy: a policy that writes into its input in place
    changes nothing of the flocks."""
    if key == TRAJ_IDS:
        return lambda carried, observed, flock, dt, trajectories: trajectories
    if key == STEP_COUNT:
        return lambda carried, observed, flock, dt, trajectories: flock["step"].clone()
    if key == DT:
        return lambda carried, observed, flock, dt, trajectories: dt
    if not (isinstance(key, tuple) and len(key) == 2):
        return None
    group, name = key
    if group == GROUP and name in AGENT_OBSERVATIONS:
        if name in _carried_observations(env):
            return lambda carried, observed, flock, dt, trajectories: observed[name].clone()
        return lambda carried, observed, flock, dt, trajectories: observed[name]
    if group == PRIVILEGED and name in ("position", "velocity", *env.scenario.extra_state):
        return lambda carried, observed, flock, dt, trajectories: carried[name].clone()
    if group == PRIVILEGED and name in EXPERT_ENTRIES:
        return lambda carried, observed, flock, dt, trajectories: observed[name]
    return None


def _carried_observations(env: FlockingEnv) -> tuple[str, ...]:
    """The observations that are the tensors the env carries (the raw history, unless it is shown
    through ``observation_norm``): the rollout stacks them once, for the state and the agents."""
    return ("history",) if env.observation_norm == "none" else ()


def _policy_reads(policy) -> list:
    """The keys a policy reads: a mixture's are its two policies' (it hands each a view)."""
    if isinstance(policy, MixturePolicy):
        return sorted(set(policy.expert.in_keys) | set(policy.learner.in_keys), key=str)
    return list(policy.in_keys)


class FlockRollout:
    """Batches ``[B, T]`` of ``env`` under ``policy`` (any TensorDict module: a mixture, the GNN,
    an expert); see the module docstring. It resets the env when it is made."""

    def __init__(self, env: FlockingEnv, policy):
        why_not = self.unsupported(env, policy)
        if why_not is not None:
            raise BadInput(f"FlockRollout cannot run this: {why_not}")
        self.env, self.policy = env, policy
        self.inputs = [(key, _source(key, env)) for key in _policy_reads(policy)]
        self.out_keys = list(policy.out_keys)
        self.action_at = self.out_keys.index(env.action_key)
        self.next_trajectory = 0
        self.carrier = self._reset()

    @staticmethod
    def unsupported(env, policy, steps: int | None = None) -> str | None:
        """Why the rollout cannot collect batches of ``steps`` steps here, or None when it can."""
        if type(env) is not FlockingEnv:
            return f"the env is a {type(env).__name__}, not a bare FlockingEnv"
        if steps is not None and env.max_steps % steps:
            return f"batches of {steps} steps do not divide the env's episodes of {env.max_steps}"
        unknown = [key for key in _policy_reads(policy) if _source(key, env) is None]
        if unknown:
            return f"the policy reads {unknown}, which the fast rollout does not hand it"
        action = env.action_key
        if action in _policy_reads(policy):
            return f"the policy reads the action {action}, which it writes"
        if action not in policy.out_keys:
            return f"the policy does not write the env's action {action}"
        return None

    def _reset(self) -> TensorDictBase:
        """New flocks, on new trajectories (TorchRL's numbering: env order)."""
        carrier = self.env.reset()
        B = self.env.batch_size[0]
        ids = torch.arange(self.next_trajectory, self.next_trajectory + B, device=carrier.device)
        self.next_trajectory += B
        carrier.set(TRAJ_IDS, ids)
        return carrier

    def _act(self, policy_input: TensorDict) -> list[torch.Tensor]:
        """The policy's outputs, in ``out_keys`` order (a mixture runs the learner only where it acts)."""
        policy = self.policy
        if isinstance(policy, MixturePolicy):
            key = policy.action_key
            return policy.act(
                policy_input.batch_size,
                lambda: policy.expert(policy_input).get(key),
                lambda: policy.learner(policy_input).get(key),
            )
        out = policy(policy_input)
        return [out.get(key) for key in self.out_keys]

    def collect(self, steps: int) -> TensorDictBase:
        """The next ``steps`` steps of every flock (within one episode), as one TorchRL batch."""
        return collect_together([self], steps)[0]

    def _begin(self, steps: int) -> _Lane:
        """Where this rollout's flocks stand before the next ``steps`` steps."""
        state = self.carrier[STATE]
        carried = {key: state[GROUP, key] for key in state[GROUP].keys()}
        flock = {key: state[key] for key in state.keys() if key != GROUP}
        observed = {name: self.carrier[GROUP, name] for name in AGENT_OBSERVATIONS}
        observed |= {name: self.carrier[PRIVILEGED, name] for name in EXPERT_ENTRIES}
        for name in _carried_observations(self.env):  # equal by construction: one tensor, stacked once
            observed[name] = carried[name]
        lane = _Lane(self, [(carried, observed, flock, self.carrier[DT], self.carrier["truncated"])])
        at = int(flock["step"][0])
        if at + steps > self.env.max_steps:
            raise BadInput(f"steps={steps} from step {at} run past the episodes of {self.env.max_steps} steps")
        if isinstance(self.policy, MixturePolicy) and self.policy.schedule is not None:
            self.policy.begin_episodes(lane.trajectories, torch.Size([lane.B]))  # trajectories change at resets only
        return lane

    def _finish(self, lane: _Lane) -> TensorDictBase:
        """The batch of the steps ``lane`` made; the carrier moves to where they ended."""
        env, frames, T, B, trajectories = self.env, lane.frames, len(lane.acted), lane.B, lane.trajectories
        stack = _Stacker()
        carried, flock = (stack.entries([frame[i] for frame in frames]) for i in (0, 2))
        observed = stack.entries([{k: v for k, v in frame[1].items() if k != "reward"} for frame in frames])
        dt, truncated = (stack([frame[i] for frame in frames]) for i in (3, 4))
        trajectory = env._output(carried, observed, flock, dt, truncated, fresh=False)  # [B, T + 1]
        batch, after = trajectory[:, :T], trajectory[:, 1:]
        after.set((GROUP, "reward"), stack([frame[1]["reward"] for frame in frames[1:]]))
        for k, key in enumerate(self.out_keys):
            batch.set(key, stack([step[k] for step in lane.acted]))
        batch.set(TRAJ_IDS, trajectories.unsqueeze(1).expand(B, T).clone())
        batch.set("next", after)
        if int(frames[-1][2]["step"][0]) == env.max_steps:
            self.carrier = self._reset()
        else:
            self.carrier = after[:, -1].clone()
            self.carrier.set(TRAJ_IDS, trajectories)
        return batch

    def state_dict(self) -> dict:
        """The carrier, the trajectory counter and the env's state (random streams, module state)."""
        return {
            "carrier": self.carrier.to_dict(),
            "next_trajectory": self.next_trajectory,
            "env_streams": {"rng": self.env.rng.get_state(), "comms_rng": self.env.comms_rng.get_state()},
            "env": self.env.state_dict(),
        }

    def load_state_dict(self, state: dict) -> None:
        self.carrier = self.carrier.update(state["carrier"])  # plain tensors into the carrier's layout
        self.next_trajectory = state["next_trajectory"]
        self.env.rng.set_state(state["env_streams"]["rng"])
        self.env.comms_rng.set_state(state["env_streams"]["comms_rng"])
        self.env.load_state_dict(state["env"])


class _Lane:
    """One rollout's steps in flight: the state before each step and after the last, and what the
    policy wrote at each step."""

    def __init__(self, rollout: FlockRollout, frames: list):
        self.rollout, self.frames, self.acted = rollout, frames, []
        self.trajectories = rollout.carrier[TRAJ_IDS]
        self.B = self.trajectories.shape[0]
        self.policy_input = TensorDict(batch_size=[self.B])  # each policy reads its keys and writes the action

    def act(self) -> torch.Tensor:
        """The policy's outputs at the last frame; returns the action."""
        carried, observed, flock, dt, _ = self.frames[-1]
        rollout = self.rollout
        for name, source in rollout.inputs:
            self.policy_input.set(name, source(carried, observed, flock, dt, self.trajectories))
        self.acted.append(rollout._act(self.policy_input))
        return self.acted[-1][rollout.action_at]


#: What must be equal for flocks of several envs to make their steps in one transition.
_STEP_ALIKE = ("n_agents", "max_steps", "aggregation", "backend", "action_scale", "observation_norm", "reward_mode")


def steps_alike(envs: list) -> bool:
    """Whether the flocks of ``envs`` (bare FlockingEnvs) can make their steps in one transition."""
    return all(isinstance(e, FlockingEnv) for e in envs) and all(_alike(envs[0], e) for e in envs[1:])


def _alike(a: FlockingEnv, b: FlockingEnv) -> bool:
    same = all(getattr(a, name) == getattr(b, name) for name in _STEP_ALIKE)
    channels = (a.channel is None) == (b.channel is None) and (
        a.channel is None or a.channel.config == b.channel.config
    )
    scenarios = type(a.scenario) is type(b.scenario) and a.scenario.step_config() == b.scenario.step_config()
    return same and channels and scenarios and a.device == b.device


@torch.no_grad()
def collect_together(rollouts: list[FlockRollout], steps: int) -> list[TensorDictBase]:
    """The next ``steps`` steps of several rollouts, in lockstep: each policy acts on its own flocks,
    and one transition steps the flocks of all of them (their envs must step alike: the same
    scenario, radio and observation; the first env's transition, compiled or not, steps them all).

    Each rollout's batch, carrier and random streams are what :meth:`FlockRollout.collect` gives it
    alone: a transition acts on each flock by itself, and every random draw is one env's own (its
    resets) or one flock's (its noise and radio keys). Sweeps of seeds train as one job on this
    (flockrl's stacked launcher): the flocks of a few small jobs make one batch large enough for the
    cores, and the step's fixed costs are paid once.
    """
    first = rollouts[0].env
    unlike = [k for k, r in enumerate(rollouts) if not _alike(first, r.env)]
    if unlike:
        raise BadInput(
            f"rollouts {unlike} step other flocks than rollout 0 (scenario, radio, observation): "
            "only envs that step alike collect together"
        )
    lanes = [rollout._begin(steps) for rollout in rollouts]
    sizes = [lane.B for lane in lanes]
    stacked = None  # the last step of every flock: the lanes' last frames are views of it
    for t in range(steps):
        actions = [lane.act() for lane in lanes]
        if len(lanes) == 1:
            carried, flock, action = lanes[0].frames[-1][0], lanes[0].frames[-1][2], actions[0]
        else:
            if stacked is None:
                frames = [lane.frames[-1] for lane in lanes]
                carried, flock = ({k: torch.cat([f[i][k] for f in frames]) for k in frames[0][i]} for i in (0, 2))
            else:
                carried, flock = stacked[0], stacked[2]
            action = torch.cat(actions)
            for lane in lanes[1:]:  # their compile warm-up counts the steps they made
                lane.rollout.env.transitions += 1
        # Every step of a batch has the first step's shapes, dtypes and devices: once that one
        # has passed (and compiled) the guards, the rest skips dynamo's guard evaluation.
        with torch.compiler.set_stance("default", skip_guard_eval_unsafe=t > 0):
            step = first.transition(carried, flock, action)
        if len(lanes) == 1:
            lanes[0].frames.append(step)
            continue
        stacked = step
        for lane, part in zip(lanes, _split(step, sizes)):
            lane.frames.append(part)
    return [lane.rollout._finish(lane) for lane in lanes]


def _split(step: tuple, sizes: list[int]) -> list[tuple]:
    """Each lane's flocks (``sizes`` of them, in order) of a transition's output, as views; a tensor
    that two entries share (the carried history the agents observe) stays one tensor."""
    parts = {}
    for x in (*step[0].values(), *step[1].values(), *step[2].values(), step[3], step[4]):
        if id(x) not in parts:
            parts[id(x)] = x.split(sizes)
    return [
        (*({k: parts[id(v)][i] for k, v in d.items()} for d in step[:3]), parts[id(step[3])][i], parts[id(step[4])][i])
        for i in range(len(sizes))
    ]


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


def episodes_begun(last: torch.Tensor, trajectories: torch.Tensor) -> tuple[int, torch.Tensor]:
    """The episodes a batch begins, from its trajectory ids (``[..., T]``, any batch shape: a row's id
    that differs from the step before begins one), given each row's ``last`` id before the batch;
    returns their number and each row's last id now (what the collectors count ``episodes`` by)."""
    trajectories = trajectories.reshape(-1, trajectories.shape[-1])
    previous = torch.cat([last.unsqueeze(-1), trajectories[:, :-1]], -1)
    return int((trajectories != previous).sum()), trajectories[:, -1].clone()
