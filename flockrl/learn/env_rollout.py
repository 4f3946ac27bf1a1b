"""Rollouts of any TorchRL env through its public API, as TorchRL's Collector makes them.

:class:`EnvRollout` is the generic path of DAgger's collection and of the evaluations, for envs
:class:`~flockrl.learn.rollout.FlockRollout` does not step (a transformed or batched env, VMAS,
``PendulumEnv``): per step the policy writes into the carrier and ``env.step_and_maybe_reset``
steps it, resetting the envs that are done; the steps are stacked along a time dimension after
the env's batch dimensions. The batch has the keys and values TorchRL's Collector gives for the
same env and policy (``tests/test_collector.py`` checks it), with the trajectory ids under
``("collector", "traj_ids")`` (new ids, in env order, where an episode begins) and without the
private ``_``-keys. An episode still running at the end of a batch goes on in the next: the
carrier carries over. The rollout owns its carrier and trajectory counter; :meth:`state_dict`
saves them with every random generator the env holds, so a resumed rollout continues exactly.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.envs import EnvBase

from flockrl.keys import TRAJ_IDS


def random_streams(env: EnvBase) -> dict[str, torch.Generator]:
    """Every torch.Generator the env (and the envs it wraps) holds, by attribute path."""
    streams, prefix = {}, ""
    while env is not None:
        streams |= {prefix + name: value for name, value in vars(env).items() if isinstance(value, torch.Generator)}
        env, prefix = getattr(env, "base_env", None), prefix + "base_env."
    return streams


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
            "env_streams": {name: rng.get_state() for name, rng in random_streams(self.env).items()},
            "env": self.env.state_dict(),
        }

    def load_state_dict(self, state: dict) -> None:
        self.carrier = self.carrier.update(state["carrier"])  # plain tensors into the carrier's layout
        self.next_trajectory = state["next_trajectory"]
        streams = random_streams(self.env)
        for name, rng_state in state["env_streams"].items():
            streams[name].set_state(rng_state)
        self.env.load_state_dict(state["env"])


def _private(key) -> bool:
    return any(part.startswith("_") for part in (key if isinstance(key, tuple) else (key,)))
