"""Rollouts of any TorchRL env through its public API, as TorchRL's Collector makes them.

:class:`EnvRollout` is the generic path of DAgger's collection and of the evaluations, for envs
:class:`~flockrl.learn.flock_rollout.FlockRollout` does not step (a transformed or batched env, VMAS,
``PendulumEnv``): per step the policy writes into the carrier and ``env.step_and_maybe_reset``
steps it, resetting the envs that are done; the steps are stacked along a time dimension after
the env's batch dimensions. The batch has the keys and values TorchRL's Collector gives for the
same env and policy (``tests/test_collector.py`` checks it), with the trajectory ids under
``("collector", "traj_ids")`` (new ids, in env order, where an episode begins) and without the
private ``_``-keys. An episode still running at the end of a batch goes on in the next: the
carrier carries over. The rollout owns its carrier and trajectory counter; :meth:`state_dict`
saves them with every random generator the env holds (:func:`random_streams`: transformed,
serial and parallel workers' too), so a resumed rollout continues exactly.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from tensordict import TensorDictBase
from torchrl.envs import EnvBase, ParallelEnv
from torchrl.envs.batched_envs import BatchedEnvBase

from flockrl.errors import BadInput
from flockrl.keys import TRAJ_IDS


class Stream:
    """One random stream of an env, saved and restored through ``get_state`` / ``set_state``."""

    def __init__(self, get_state: Callable[[], torch.Tensor], set_state: Callable[[torch.Tensor], None]):
        self.get_state, self.set_state = get_state, set_state


def random_streams(env: EnvBase) -> dict[str, Stream]:
    """Every torch.Generator the env holds, by path: its own, those of the envs it wraps
    (``base_env``: transformed envs) and those of a batched env's workers (``worker<i>.<name>``:
    a ``SerialEnv``'s or ``ParallelEnv``'s, reached through TorchRL's public ``env[i]`` and its
    attribute dispatch, which a ``ParallelEnv`` sends to the worker's process). A worker's
    generators are found on a probe built from its ``create_env_fn``, by the names its env
    answers to (a transformed env answers for its base env's). torch's global stream is the
    rollout's to save, not the env's."""
    streams, prefix = {}, ""
    while env is not None:
        for name, value in vars(env).items():
            if isinstance(value, torch.Generator):
                streams[prefix + name] = Stream(value.get_state, value.set_state)
        if isinstance(env, BatchedEnvBase):
            for worker in range(env.num_workers):
                for name in _worker_generators(env, worker):
                    streams[f"{prefix}worker{worker}.{name}"] = _worker_stream(env, worker, name)
            break
        env, prefix = getattr(env, "base_env", None), prefix + "base_env."
    return streams


def _worker_generators(env: BatchedEnvBase, worker: int) -> list[str]:
    """The names of the generators worker ``worker`` of ``env`` holds, read off a probe env."""
    make, kwargs = env.create_env_fn[worker], env.create_env_kwargs[worker]
    probe = make(**kwargs)
    try:
        names = [path.rsplit(".", 1)[-1] for path in random_streams(probe)]
    finally:
        probe.close()
    return list(dict.fromkeys(names))  # a transformed env answers with the first of a name


def _worker_stream(env: BatchedEnvBase, worker: int, name: str) -> Stream:
    def target():
        if isinstance(env, ParallelEnv):  # dispatched to the worker's process: one answer per worker
            return getattr(env[worker], name)
        return getattr(env[worker], name)[0]  # a SerialEnv answers with the worker's own generator

    def get_state():
        state = target().get_state()
        return state[0] if isinstance(state, list) else state

    return Stream(get_state, lambda state: target().set_state(state))


def _ended(next_td: TensorDictBase, done_keys, batch: torch.Size) -> torch.Tensor:
    """``[*batch]``: where any of the env's done flags is set."""
    ended = torch.zeros(batch, dtype=torch.bool, device=next_td.device)
    for key in done_keys:
        flag = next_td.get(key)
        ended = ended | flag.reshape(*batch, -1).any(-1)
    return ended


class EnvRollout:
    """Batches ``[*env.batch_size, T]`` of any ``env`` under ``policy``; see the module docstring.
    It resets the env when it is made."""

    def __init__(self, env: EnvBase, policy):
        self.env, self.policy = env, policy
        self.next_trajectory = 0
        self.carrier = env.reset()
        self.carrier.set(TRAJ_IDS, self._new_trajectories(env.batch_size.numel()).reshape(env.batch_size))
        self.streams = random_streams(env)  # found once (a batched env's workers are probed)

    def _new_trajectories(self, n: int) -> torch.Tensor:
        ids = torch.arange(self.next_trajectory, self.next_trajectory + n)
        self.next_trajectory += n
        return ids

    @torch.no_grad()
    def collect(self, steps: int) -> TensorDictBase:
        """The next ``steps`` steps of every env, stacked after the env's batch dimensions."""
        env, batch = self.env, self.env.batch_size
        frames = []
        td = self.carrier
        for _ in range(steps):
            td = self.policy(td)
            out, following = env.step_and_maybe_reset(td)
            ids = out.get(TRAJ_IDS)
            ended = _ended(out.get("next"), env.done_keys, batch)
            if ended.any():  # the envs reset: new trajectories, numbered in env order
                ids = ids.masked_scatter(ended, self._new_trajectories(int(ended.sum())).to(ids.device))
            following.set(TRAJ_IDS, ids)
            frames.append(out.exclude(*[k for k in out.keys(True) if _private(k)]))
            td = following
        self.carrier = td
        return torch.stack(frames, len(batch))

    def state_dict(self) -> dict:
        """The carrier, the trajectory counter and the env's state (random streams, module state)."""
        return {
            "carrier": self.carrier.to_dict(),
            "next_trajectory": self.next_trajectory,
            "env_streams": {name: stream.get_state() for name, stream in self.streams.items()},
            "env": self.env.state_dict(),
        }

    def load_state_dict(self, state: dict) -> None:
        self.carrier = self.carrier.update(state["carrier"])  # plain tensors into the carrier's layout
        self.next_trajectory = state["next_trajectory"]
        missing = sorted(set(self.streams) - set(state["env_streams"]))
        if missing:
            raise BadInput(f"this rollout state has no state of the env's random streams {missing}: another env's")
        for name, rng_state in state["env_streams"].items():
            self.streams[name].set_state(rng_state)
        self.env.load_state_dict(state["env"])


def _private(key) -> bool:
    return any(part.startswith("_") for part in (key if isinstance(key, tuple) else (key,)))
