"""DAgger's collector for any TorchRL env: :class:`DAggerCollector`, a TorchRL collector
(:class:`~torchrl.collectors.BaseCollector`) driving the expert/learner mixture, in this process
or on worker processes or Ray actors, and checkpointable exactly in every case.

Each iteration yields one ordinary TorchRL batch ``[*batch, T]`` (``[B, T]`` for a FlockingEnv,
``[W, B, T]`` for a SerialEnv or ParallelEnv of W batched envs, as TorchRL's collectors stack
them): the mixture's action, whether the expert acted, beta and (with ``label_key``) the
expert's action at every step, beside everything the env gives. :class:`LocalDAgger` is the
collection itself, in one process: the mixture on one env, through
:class:`~flockrl.learn.flock_rollout.FlockRollout` for a bare FlockingEnv and
:class:`~flockrl.learn.env_rollout.EnvRollout` for any other env (the same batches).
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Iterator

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn
from torch.utils._pytree import tree_map
from torchrl.collectors import BaseCollector
from torchrl.data import Bounded
from torchrl.envs import EnvBase

from flockrl import rules
from flockrl.errors import BadInput, check
from flockrl.keys import TRAJ_IDS
from flockrl.learn.env_rollout import EnvRollout
from flockrl.learn.flock_rollout import FlockRollout, episodes_begun
from flockrl.learn.mixture import BetaSchedule, MixturePolicy
from flockrl.learn.workers import WorkerPool


class LocalDAgger:
    """DAgger's collection on ``env`` in this process: batches of ``steps`` steps under the mixture
    of ``expert`` and ``learner``. Worker ``offset`` of ``stride`` flies the schedule's episodes
    ``k * stride + offset`` (its k-th episode); ``fast_path``: None takes FlockRollout where it
    applies, False never, True requires it."""

    def __init__(
        self,
        env: EnvBase,
        expert,
        learner,
        *,
        steps: int,
        schedule: BetaSchedule,
        seed: int,
        action_key=None,
        label_key=None,
        bound_learner_action: bool | None = None,
        fast_path: bool | None = None,
        stride: int = 1,
        offset: int = 0,
    ):
        if len(env.batch_size) == 0:
            raise BadInput("DAggerCollector needs a batched env (batch_size=[B], [W, B], ...), got batch_size=[]")
        self.env, self.steps = env, steps
        action_key = env.action_key if action_key is None else action_key
        if action_key not in env.full_action_spec.keys(True, True):
            actions = list(env.full_action_spec.keys(True, True))
            raise BadInput(f"action_key={action_key!r} is not allowed: expected one of the env's actions {actions}")
        spec = env.full_action_spec[action_key]
        if bound_learner_action is None:
            bound_learner_action = isinstance(spec, Bounded)
        elif bound_learner_action and not isinstance(spec, Bounded):
            raise BadInput(f"bound_learner_action=True needs a Bounded action spec; {action_key!r} has {spec}")
        bounds = (spec.space.low, spec.space.high) if bound_learner_action else None
        self.mixture = MixturePolicy(
            expert, learner, torch.ones(env.batch_size), action_key, label_key, len(env.batch_size), seed=seed,
            schedule=schedule, action_bounds=bounds, stride=stride, offset=offset,
        )  # fmt: skip
        try:  # both policies act once on the env's spec before anything is collected (as TorchRL's Collector does)
            self.mixture(env.fake_tensordict())
        except (KeyError, RuntimeError, TypeError, IndexError) as err:
            raise BadInput(
                f"the expert and the learner must act on the env's observations ({env.observation_keys}): "
                f"{type(err).__name__}: {err}"
            ) from None
        why_not = FlockRollout.unsupported(env, self.mixture, steps)
        if fast_path and why_not is not None:
            raise BadInput(f"fast_path=True is not possible here: {why_not}")
        fast = fast_path is not False and why_not is None
        self.rollout = FlockRollout(env, self.mixture) if fast else EnvRollout(env, self.mixture)

    @property
    def fast(self) -> bool:
        return isinstance(self.rollout, FlockRollout)

    def collect(self, weights: TensorDictBase | None = None) -> TensorDictBase:
        """The next batch; ``weights`` (the learner's, as a TensorDict) first, where given."""
        if weights is not None:
            weights.to_module(self.mixture.learner)
        return self.rollout.collect(self.steps)

    def set_seed(self, seed: int, static_seed: bool = False) -> int:
        self.mixture.rng.manual_seed(seed)
        return self.env.set_seed(seed, static_seed=static_seed)

    def state_dict(self) -> dict:
        """The mixture's state (coin flips' stream, betas in flight, schedule position), the
        rollout's (carrier, trajectory counter, the env's random streams and module state) and
        torch's global stream of this process (which envs like VMAS draw from)."""
        state = {
            "mixture": self.mixture.get_extra_state(),
            "rollout": self.rollout.state_dict(),
            "torch_rng": torch.get_rng_state(),
        }
        return tree_map(lambda x: x.clone() if isinstance(x, torch.Tensor) else x, state)  # a snapshot, not views

    def load_state_dict(self, state: dict) -> None:
        self.mixture.set_extra_state(state["mixture"])
        self.rollout.load_state_dict(state["rollout"])
        if "torch_rng" in state:  # states saved before it was kept lack it
            torch.set_rng_state(state["torch_rng"])

    def close(self) -> None:
        self.env.close()


class DAggerCollector(BaseCollector):
    """A DAgger data source, as a TorchRL collector: each iteration, one batch ``[*batch, T]``.

    Each batch holds ``episode_length`` (T) steps of each of the env's copies (any batch shape), with the mixture's
    ``action_key``, ``"expert_acted"``, ``"beta"`` and, with ``label_key``, the expert's action at every step. beta
    follows ``schedule`` per episode begun, in env order; with envs whose episodes last T steps, each row is one whole
    episode. **Episodes that end early**: an env that is done is reset at once (as by any TorchRL collector) and
    begins its next episode with the schedule's next beta, so a row may hold the end of one episode and the start of
    others, every trajectory with its own beta; ``("collector", "traj_ids")`` tells them apart
    (:func:`torchrl.collectors.utils.split_trajectories` splits a batch into them) and an episode still running at
    the end of a batch goes on, with its beta, in the next.

    :meth:`state_dict` and :meth:`load_state_dict` carry what an exact resume needs, on every backend: the episode
    count and, per collection, the schedule's position and betas in flight, the coin flips' stream, the rollout's
    carrier and trajectory counter, every random stream and the module state of the env (a transformed, serial or
    parallel env's workers' too) and torch's global stream.

    Args:
        env (EnvBase or callable): the env stepped in this process; with a remote ``backend``, a picklable
            ``env_fn(worker) -> EnvBase`` (a module-level function or a ``functools.partial`` of one).
        expert (TensorDictModule): the policy that acts with probability beta and gives the labels.
        learner (TensorDictModule): the policy being trained; with a remote ``backend`` its weights go to the
            workers before every batch.

    Keyword Args:
        episode_length (int): T, the steps per batch.
        schedule (BetaSchedule, optional): beta per episode begun. Defaults to ``None``: the paper's,
            ``BetaSchedule()``.
        total_episodes (int, optional): iteration ends once this many episodes have begun. Defaults to ``None``:
            never.
        action_key (NestedKey, optional): where the policies write their action. Defaults to ``None``: the env's.
        label_key (NestedKey, optional): where the expert's action is written at every step. Defaults to ``None``:
            no label.
        bound_learner_action (bool, optional): clamp the learner's action to the env's action spec. Defaults to
            ``None``: where that spec is :class:`~torchrl.data.Bounded`.
        seed (int, optional): the coin flips' stream; remote worker w has its own, ``seed + 1 + w``. Defaults to
            ``0``.
        postproc (callable, optional): sees every batch. Defaults to ``None``: the batches as they are.
        fast_path (bool, optional): None takes the fused flocking rollout where it applies, False never, True
            requires it (:class:`LocalDAgger`). Defaults to ``None``.
        backend (str, optional): ``"direct"`` steps ``env`` in this process; ``"process"`` and ``"ray"`` run
            ``num_workers`` collections on worker processes or Ray actors (:mod:`flockrl.learn.workers`): worker w
            flies its share of the schedule (its k-th episode is the schedule's ``k * num_workers + w``), and a
            batch is ``[num_workers * B, T]`` with worker w's trajectory ids ``k * num_workers + w``. Defaults to
            ``"direct"``.
        num_workers (int, optional): the remote backends' workers. Defaults to ``1``.

    Examples:
        >>> from flockrl import AggregationGNN, BetaSchedule, DAggerCollector, FlockingEnv, GlobalExpert
        >>> learner = AggregationGNN(K=3)
        >>> env = FlockingEnv(num_envs=2, n_agents=10, max_steps=5, aggregation=learner.aggregation, compile=False)
        >>> collector = DAggerCollector(
        ...     env, GlobalExpert(), learner, episode_length=5, schedule=BetaSchedule(decay=0.9), total_episodes=4,
        ...     label_key=("privileged", "expert_action"),
        ... )
        >>> for batch in collector:  # two batches of two whole episodes
        ...     print(batch.shape, batch["beta"][:, 0, 0])
        torch.Size([2, 5]) tensor([0.9000, 0.8100])
        torch.Size([2, 5]) tensor([0.7290, 0.6561])
    """

    def __init__(
        self,
        env: EnvBase | Callable[[int], EnvBase],
        expert,
        learner,
        *,
        episode_length: int,
        schedule: BetaSchedule | None = None,
        total_episodes: int | None = None,
        action_key=None,
        label_key=None,
        bound_learner_action: bool | None = None,
        seed: int = 0,
        postproc=None,
        fast_path: bool | None = None,
        backend: str = "direct",
        num_workers: int = 1,
    ):
        super().__init__()
        rules.BACKEND("backend", backend)
        self.remote = backend != "direct"
        where = (
            rules.Rule(lambda e: callable(e) and not isinstance(e, EnvBase), "a picklable env_fn(worker) -> EnvBase")
            if self.remote
            else rules.instance(EnvBase, "a TorchRL env (EnvBase), or with backend='process' or 'ray' an env_fn")
        )
        check(
            "",
            [
                (where, "env", env),
                (rules.POLICY, "expert", expert),
                (rules.POLICY, "learner", learner),
                (rules.counted("steps per batch"), "episode_length", episode_length),
                (rules.instance(BetaSchedule, "a flockrl.BetaSchedule").or_none("the paper's"), "schedule", schedule),
                (rules.COUNT.or_none("never ends"), "total_episodes", total_episodes),
                (rules.KEY.or_none("the env's"), "action_key", action_key),
                (rules.KEY.or_none("no label"), "label_key", label_key),
                (rules.FLAG.or_none("where the action spec is Bounded"), "bound_learner_action", bound_learner_action),
                (rules.RANDOM_SEED, "seed", seed),
                (rules.CALLABLE.or_none("the batches as they are"), "postproc", postproc),
                (rules.FLAG.or_none("where it applies"), "fast_path", fast_path),
                (rules.COUNT, "num_workers", num_workers),
            ],
        )
        self.num_workers = num_workers if self.remote else 1
        self.episode_length = episode_length
        self.schedule = schedule or BetaSchedule()
        self.total_episodes = total_episodes
        self.postproc = postproc
        self.learner = learner
        local = functools.partial(
            LocalDAgger, expert=expert, learner=learner, steps=episode_length, schedule=self.schedule,
            action_key=action_key, label_key=label_key, bound_learner_action=bound_learner_action,
            fast_path=fast_path,
        )  # fmt: skip
        if self.remote:
            self.source = WorkerPool(backend, env, num_workers, functools.partial(local, stride=num_workers), seed)
            self.num_envs = self.source.num_envs
            self.mixture = None  # each worker holds its own
        else:
            self.source = local(env, seed=seed)
            self.num_envs = env.batch_size.numel()
            self.mixture = self.source.mixture
        self.frames_per_batch = self.requested_frames_per_batch = self.num_workers * self.num_envs * episode_length
        self.total_frames = -1  # bounded by episodes, not frames
        self.init_random_frames = 0
        self._episodes = 0
        self._trajectories = torch.full((self.num_workers * self.num_envs,), -1)  # each row's last trajectory

    @property
    def fast(self) -> bool:
        """Whether the batches come through FlockRollout (on every worker, for a remote backend)."""
        return self.source.fast

    # --------------------------------------------------------------------- iteration
    def iterator(self) -> Iterator[TensorDictBase]:
        while True:
            try:
                yield next(self)
            except StopIteration:
                return

    def __next__(self) -> TensorDictBase:
        if self.total_episodes is not None and self._episodes >= self.total_episodes:
            raise StopIteration
        return self._took(self.source.collect(TensorDict.from_module(self.learner) if self.remote else None))

    def _took(self, batch: TensorDictBase) -> TensorDictBase:
        """A batch collected: its episodes counted, then post-processed."""
        begun, self._trajectories = episodes_begun(self._trajectories, batch.get(TRAJ_IDS))
        self._episodes += begun
        return batch if self.postproc is None else self.postproc(batch)

    def __len__(self) -> int:
        raise TypeError(
            "a DAggerCollector has no len(): it ends after total_episodes episodes, not after a set number of batches"
        )

    @property
    def episodes(self) -> int:
        """Episodes begun in the batches collected so far."""
        return self._episodes

    # ----------------------------------------------------------- TorchRL's collector API
    def _maybe_fallback_update(self, policy_or_weights=None, *, model_id=None) -> None:
        """:meth:`update_policy_weights_`: ``policy_or_weights`` (a module like the learner, its
        weights as a TensorDict or a state_dict; the learner itself or None: nothing to copy) into
        the learner. Remote workers receive the learner's weights before every batch."""
        if model_id not in (None, "policy"):
            raise BadInput(f"model_id={model_id!r}: a DAggerCollector has one model, 'policy' (the learner)")
        if policy_or_weights is None or policy_or_weights is self.learner:
            return
        if isinstance(policy_or_weights, nn.Module):
            policy_or_weights = TensorDict.from_module(policy_or_weights)
        if isinstance(policy_or_weights, TensorDictBase):
            policy_or_weights.to_module(self.learner, inplace=True)
        else:  # a state_dict
            self.learner.load_state_dict(policy_or_weights)

    def set_seed(self, seed: int, static_seed: bool = False) -> int:
        """Seed the env(s) (TorchRL's convention: returns the last seed used) and the coin flips;
        worker w takes ``seed + w``. The flocks already drawn for the next batch stay."""
        rules.RANDOM_SEED("seed", seed)
        return self.source.set_seed(seed, static_seed=static_seed)

    def shutdown(self, timeout: float | None = None, close_env: bool = True, raise_on_error: bool = True) -> None:
        if self.remote or close_env:
            self.source.close()

    def state_dict(self) -> dict:
        """The episode count, each row's last trajectory and the collection's state (see the class docstring)."""
        return {
            "episodes": self._episodes,
            "trajectories": self._trajectories.clone(),
            "source": self.source.state_dict(),
        }

    def load_state_dict(self, state: dict) -> None:
        rules.instance(dict, "a DAggerCollector's state_dict()")("state", state)
        if "source" not in state:
            raise BadInput(
                "this collector state comes from an older flockrl (no collection state): it cannot be resumed"
            )
        if not {"episodes", "trajectories"} <= set(state):
            raise BadInput(f"state={state!r} is not allowed: expected a DAggerCollector's state_dict()")
        self._episodes, self._trajectories = state["episodes"], state["trajectories"]
        self.source.load_state_dict(state["source"])
