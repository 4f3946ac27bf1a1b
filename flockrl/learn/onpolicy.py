"""On-policy collection for RL learners: :class:`PolicyCollector`, a TorchRL collector
(:class:`~torchrl.collectors.BaseCollector`) that yields the batches TorchRL's ``Collector`` yields
for the same env and policy, and resumes exactly.

Each iteration is one batch ``[*batch, T]`` of ``steps`` steps of every env under ``policy``,
sampled (``ExplorationType.RANDOM``, as TorchRL's Collector samples); through
:class:`~flockrl.learn.flock_rollout.FlockRollout` for a bare FlockingEnv (the fast path DAgger takes)
and :class:`~flockrl.learn.env_rollout.EnvRollout` for any other env. ``tests/test_ppo.py`` checks
the batches against ``torchrl.collectors.Collector``'s bit for bit. The state (:meth:`state_dict`)
is the episode count, the rollout's carrier, trajectory counter and the env's random streams,
and torch's global stream, which a ProbabilisticActor samples from: a resumed collector gives
the uninterrupted one's batches.
"""

from __future__ import annotations

from collections.abc import Iterator

import torch
from tensordict import TensorDictBase
from torch.utils._pytree import tree_map
from torchrl.collectors import BaseCollector
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from flockrl.errors import BadInput, require
from flockrl.keys import TRAJ_IDS
from flockrl.learn.env_rollout import EnvRollout
from flockrl.learn.flock_rollout import FlockRollout, episodes_begun


class PolicyCollector(BaseCollector):
    """On-policy batches for RL learners, as a TorchRL collector: ``steps`` steps of every env under ``policy``.

    The batches are those TorchRL's ``Collector`` yields for the same env and policy (see the module docstring), and
    a resumed collector (:meth:`state_dict`) gives the uninterrupted one's.

    Args:
        env (EnvBase): a batched env (``batch_size=[B]``, ``[W, B]``, ...).
        policy (TensorDictModule): the learner's own module (nothing to send), sampled from.

    Keyword Args:
        steps (int): T, the steps of each env per batch.
        total_episodes (int, optional): iteration ends once this many episodes have begun. Defaults to ``None``:
            never.
        postproc (callable, optional): sees every batch. Defaults to ``None``.
        fast_path (bool, optional): as for :class:`~flockrl.DAggerCollector`: None takes the fused flocking
            rollout where it applies, False never, True requires it. Defaults to ``None``.
        exploration_type (ExplorationType, optional): how the policy acts. Defaults to ``ExplorationType.RANDOM``:
            it samples, as TorchRL's Collector does.

    Examples:
        >>> from flockrl import AggregationGNN, FlockingEnv, PolicyCollector
        >>> env = FlockingEnv(num_envs=2, n_agents=10, max_steps=5, compile=False, seed=0)
        >>> collector = PolicyCollector(env, AggregationGNN(K=3), steps=5, total_episodes=4)
        >>> [batch.shape for batch in collector], collector.episodes
        ([torch.Size([2, 5]), torch.Size([2, 5])], 4)
    """

    def __init__(
        self,
        env: EnvBase,
        policy,
        *,
        steps: int,
        total_episodes: int | None = None,
        postproc=None,
        fast_path: bool | None = None,
        exploration_type: ExplorationType = ExplorationType.RANDOM,
    ):
        super().__init__()
        require(isinstance(steps, int) and steps >= 1, "steps", steps, "an integer >= 1")
        if len(env.batch_size) == 0:
            raise BadInput("PolicyCollector needs a batched env (batch_size=[B], [W, B], ...), got batch_size=[]")
        self.env, self.policy, self.steps = env, policy, steps
        self.total_episodes, self.postproc, self.exploration_type = total_episodes, postproc, exploration_type
        why_not = FlockRollout.unsupported(env, policy, steps)
        if fast_path and why_not is not None:
            raise BadInput(f"fast_path=True is not possible here: {why_not}")
        with set_exploration_type(exploration_type):
            self.rollout = (
                FlockRollout(env, policy) if fast_path is not False and why_not is None else EnvRollout(env, policy)
            )
        self.num_envs = env.batch_size.numel()
        self.frames_per_batch = self.requested_frames_per_batch = self.num_envs * steps
        self.total_frames = -1  # bounded by episodes, not frames
        self.init_random_frames = 0
        self._episodes = 0
        self._trajectories = torch.full((self.num_envs,), -1)  # each env's last trajectory

    @property
    def fast(self) -> bool:
        return isinstance(self.rollout, FlockRollout)

    @property
    def episodes(self) -> int:
        """Episodes begun in the batches collected so far."""
        return self._episodes

    def iterator(self) -> Iterator[TensorDictBase]:
        while True:
            try:
                yield next(self)
            except StopIteration:
                return

    def __next__(self) -> TensorDictBase:
        if self.total_episodes is not None and self._episodes >= self.total_episodes:
            raise StopIteration
        with set_exploration_type(self.exploration_type):
            batch = self.rollout.collect(self.steps)
        begun, self._trajectories = episodes_begun(self._trajectories, batch.get(TRAJ_IDS))
        self._episodes += begun
        return batch if self.postproc is None else self.postproc(batch)

    def __len__(self) -> int:
        raise TypeError("a PolicyCollector has no len(): it ends after total_episodes episodes")

    # ----------------------------------------------------------- TorchRL's collector API
    def _maybe_fallback_update(self, policy_or_weights=None, *, model_id=None) -> None:
        """The policy is the learner's own module: there are no weights to send."""

    def set_seed(self, seed: int, static_seed: bool = False) -> int:
        return self.env.set_seed(seed, static_seed=static_seed)

    def shutdown(self, timeout: float | None = None, close_env: bool = True, raise_on_error: bool = True) -> None:
        if close_env:
            self.env.close()

    def state_dict(self) -> dict:
        state = {
            "episodes": self._episodes,
            "trajectories": self._trajectories,
            "rollout": self.rollout.state_dict(),
            "torch_rng": torch.get_rng_state(),
        }
        return tree_map(lambda x: x.clone() if isinstance(x, torch.Tensor) else x, state)  # a snapshot, not views

    def load_state_dict(self, state: dict) -> None:
        self._episodes, self._trajectories = state["episodes"], state["trajectories"].clone()
        self.rollout.load_state_dict(state["rollout"])
        torch.set_rng_state(state["torch_rng"])
