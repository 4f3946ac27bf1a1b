"""DAgger on TorchRL, for any env: a mixture policy, the beta schedule and a DAgger collector.

Nothing here knows about flocking. The mixture runs an expert and a learner (two TensorDict
policies writing the same action key) and, for each env of the batch and each step, executes the
expert's action with probability beta and the learner's otherwise; each episode takes its beta
from the schedule when it begins. :class:`DAggerCollector` is a TorchRL collector
(:class:`~torchrl.collectors.BaseCollector`) driving that mixture: each iteration yields one
ordinary TorchRL batch ``[B, T]``, with the expert's label, what the learner observed, which
policy acted and with which beta. For a bare :class:`~flockrl.sim.env.FlockingEnv` it collects through
:mod:`flockrl.learn.rollout`, the same batch without TorchRL's per-step plumbing.
"""

from __future__ import annotations

import functools
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn
from torch.utils._pytree import tree_map
from torchrl.collectors import BaseCollector, Collector
from torchrl.data import Bounded
from torchrl.envs import EnvBase
from torchrl.weight_update import SharedMemWeightSyncScheme

from flockrl.errors import BadInput, require
from flockrl.keys import BETA, EXPERT_ACTED

COLLECTOR_BACKENDS = ("direct", "process", "ray")
#: Where TorchRL's collectors number the trajectories; the mixture sees episodes begin there.
TRAJ_IDS = ("collector", "traj_ids")


@dataclass(frozen=True)
class BetaSchedule:
    """The k-th episode (0-based) flies with beta = max(start * decay^(k + 1), minimum)."""

    start: float = 1.0
    decay: float = 0.993
    minimum: float = 0.5

    def __post_init__(self):
        for name, value in (("start", self.start), ("minimum", self.minimum)):
            require(0.0 <= value <= 1.0, f"beta {name}", value, "a probability in [0, 1]")
        require(0.0 < self.decay <= 1.0, "beta decay", self.decay, "0 < decay <= 1")

    def value(self, episode: int) -> float:
        """beta during episode ``episode`` (0-based)."""
        return max(self.start * self.decay ** (episode + 1), self.minimum)


class MixturePolicy(TensorDictModuleBase):
    """Per env and per step: the expert's action with probability beta, else the learner's.

    Writes ``action_key``, ``"expert_acted"`` (``[*batch, 1]`` bool) and ``"beta"`` (``[*batch, 1]``);
    with ``label_key``, also the expert's action, whichever acted.

    beta is per env (``beta``, ``[*batch]`` or a scalar; :meth:`set_beta`). With a ``schedule``,
    each episode takes the schedule's next beta when it begins, which the mixture sees where an
    env's ``("collector", "traj_ids")`` changes (every TorchRL collector writes it): an env that
    ends its episode early starts the next with the next beta. Episode k of worker ``offset``
    among ``stride`` (remote collectors) is the schedule's episode ``k * stride + offset``.
    ``action_bounds`` (``(low, high)``, broadcast against the action) clamp the learner's action,
    never the expert's. The coin flips come from the mixture's own generator (``seed``).
    """

    def __init__(
        self,
        expert,
        learner,
        beta: float | torch.Tensor = 1.0,
        action_key="action",
        label_key=None,
        batch_dims: int = 1,
        seed: int = 0,
        *,
        schedule: BetaSchedule | None = None,
        action_bounds: tuple[torch.Tensor, torch.Tensor] | None = None,
        stride: int = 1,
        offset: int = 0,
    ):
        super().__init__()
        self.expert, self.learner = expert, learner
        self.action_key, self.label_key, self.batch_dims = action_key, label_key, batch_dims
        self.schedule, self.action_bounds, self.stride, self.offset = schedule, action_bounds, stride, offset
        # A plain tensor (on the CPU, with the coins' generator), not a buffer: the weights sent to
        # remote workers are the learner's alone.
        self.beta = torch.as_tensor(beta, dtype=torch.float32, device="cpu").clone()
        self.rng = torch.Generator().manual_seed(seed)
        self.episodes = 0  # episodes begun under the schedule
        self.trajectories = None  # [*batch]: the trajectory each env was on at the last step
        keys = set(expert.in_keys) | set(learner.in_keys) | ({TRAJ_IDS} if schedule is not None else set())
        self.in_keys = sorted(keys, key=str)
        self.out_keys = [action_key, EXPERT_ACTED, BETA] + ([label_key] if label_key is not None else [])

    def set_beta(self, beta: float | torch.Tensor) -> None:
        self.beta = torch.as_tensor(beta, dtype=torch.float32, device="cpu").clone()

    def begin_episodes(self, trajectories: torch.Tensor, batch: torch.Size) -> None:
        """Envs on a new trajectory take the next betas of the schedule, in env order."""
        trajectories = trajectories.reshape(batch).to(self.beta.device)
        begun = (
            trajectories != self.trajectories
            if self.trajectories is not None
            else torch.ones_like(trajectories, dtype=torch.bool)
        )
        self.trajectories = trajectories.clone()
        if not begun.any():
            return
        n = int(begun.sum())
        betas = [self.schedule.value((self.episodes + k) * self.stride + self.offset) for k in range(n)]
        beta = self.beta.expand(batch).clone()
        beta[begun] = torch.tensor(betas, device=beta.device)
        self.beta = beta
        self.episodes += n

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        batch = tensordict.batch_size[: self.batch_dims]
        if self.schedule is not None and TRAJ_IDS in tensordict.keys(True):
            self.begin_episodes(tensordict.get(TRAJ_IDS), batch)
        outputs = self.act(
            batch,
            lambda: self.expert(tensordict.copy()).get(self.action_key),
            lambda: self.learner(tensordict.copy()).get(self.action_key),
        )
        for key, value in zip(self.out_keys, outputs):
            tensordict.set(key, value)
        return tensordict

    def act(self, batch: torch.Size, expert_action: Callable, learner_action: Callable) -> list[torch.Tensor]:
        """The mixture's outputs, in ``out_keys``' order, from the policies' actions (thunks: the
        learner runs only when it acts somewhere)."""
        expert = expert_action()
        use_expert = (torch.rand(batch, generator=self.rng) < self.beta).to(expert.device)
        if use_expert.all():
            action = expert
        else:
            learner = learner_action()
            if self.action_bounds is not None:
                learner = learner.clamp(*self.action_bounds)
            mask = use_expert.reshape(*batch, *([1] * (expert.ndim - len(batch))))
            action = torch.where(mask, expert, learner)
        beta = self.beta.expand(batch).unsqueeze(-1).to(expert.device, copy=True)
        outputs = [action, use_expert.unsqueeze(-1), beta]
        return outputs + ([expert] if self.label_key is not None else [])

    def get_extra_state(self) -> dict:
        """What an exact resume needs: the coin flips' stream, the betas in flight, the schedule's
        position and the trajectories seen."""
        return {
            "rng": self.rng.get_state(),
            "beta": self.beta,
            "episodes": self.episodes,
            "trajectories": self.trajectories,
        }

    def set_extra_state(self, state: dict) -> None:
        self.rng.set_state(state["rng"])
        self.beta, self.episodes, self.trajectories = state["beta"], state["episodes"], state["trajectories"]


class DAggerCollector(BaseCollector):
    """A DAgger data source, as a TorchRL collector: each iteration, one batch ``[B, T]``.

    Each batch holds ``episode_length`` (T) steps of each of the env's B copies, with the
    mixture's ``action_key``, ``"expert_acted"``, ``"beta"`` and, with ``label_key``, the expert's
    action at every step. beta follows ``schedule`` per episode begun, in env order; with envs
    whose episodes last T steps, each row is one whole episode. **Episodes that end early**: an
    env that is done is reset at once (as by any TorchRL collector) and begins its next episode
    with the schedule's next beta, so a row may hold the end of one episode and the start of
    others, every trajectory with its own beta; ``("collector", "traj_ids")`` tells them apart
    (:func:`torchrl.collectors.utils.split_trajectories` splits a batch into them) and an episode
    still running at the end of a batch goes on, with its beta, in the next. Iteration ends once
    ``total_episodes`` episodes have begun (None: never).

    The learner's action is clamped to the env's action spec when ``bound_learner_action`` (by
    default, when that spec is :class:`~torchrl.data.Bounded`). ``action_key`` defaults to the
    env's; ``postproc`` sees every batch; ``seed`` seeds the coin flips. :meth:`state_dict` and
    :meth:`load_state_dict` carry what an exact resume needs (the schedule's position and betas in
    flight, every random stream, the env's pending initial state and trajectory ids).

    ``backend="direct"`` steps ``env`` (an env) in this process, through TorchRL's
    :class:`~torchrl.collectors.Collector` or, for a bare FlockingEnv, through
    :class:`~flockrl.learn.rollout.FlockRollout` (``fast_path``: None uses it when it applies,
    False never, True requires it), which gives the same batches bit for bit. ``"process"`` and
    ``"ray"`` run ``num_workers`` copies through TorchRL's multi-process or Ray collector: then
    ``env`` is a picklable ``env_fn(worker) -> EnvBase``, each worker has its own mixture (its
    own coin flips, its share of the schedule: worker w's k-th episode is the schedule's
    ``k * num_workers + w``) and a batch is ``[num_workers * B, T]``; the learner's weights go to
    the workers before every batch (or with :meth:`update_policy_weights_`).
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
        backend_options: dict | None = None,
    ):
        super().__init__()
        require(backend in COLLECTOR_BACKENDS, "collector backend", backend, f"one of {COLLECTOR_BACKENDS}")
        remote = backend != "direct"
        if remote and num_workers < 1:
            raise BadInput(f"num_workers={num_workers!r} is not allowed: expected >= 1 collector workers")
        probe = env(0) if remote else env
        if len(probe.batch_size) != 1:
            raise BadInput(f"DAggerCollector needs an env with one batch dimension, got batch_size={probe.batch_size}")
        require(episode_length >= 1, "episode_length", episode_length, ">= 1 steps")
        self.num_envs = probe.batch_size[0]
        self.remote = remote
        self.num_workers = num_workers if remote else 1
        self.episode_length = episode_length
        self.schedule = schedule or BetaSchedule()
        self.total_episodes = total_episodes
        self.postproc = postproc
        action_key = probe.action_key if action_key is None else action_key
        spec = probe.full_action_spec[action_key]
        if bound_learner_action is None:
            bound_learner_action = isinstance(spec, Bounded)
        elif bound_learner_action and not isinstance(spec, Bounded):
            raise BadInput(f"bound_learner_action=True needs a Bounded action spec; {action_key!r} has {spec}")
        bounds = (spec.space.low, spec.space.high) if bound_learner_action else None
        mixture = functools.partial(
            MixturePolicy,
            expert,
            learner,
            torch.ones(self.num_envs),
            action_key,
            label_key,
            schedule=self.schedule,
            action_bounds=bounds,
            stride=self.num_workers,
        )
        self.mixture = mixture(seed=seed)
        self.frames_per_batch = self.requested_frames_per_batch = self.num_workers * self.num_envs * episode_length
        self.total_frames = -1  # bounded by episodes, not frames
        self.init_random_frames = 0
        self._episodes = 0
        self._trajectories = torch.full((self.num_workers * self.num_envs,), -1)  # each row's last trajectory
        self._fast, self._batches = None, None
        if not remote:
            self.collector = Collector(
                env,
                self.mixture,
                frames_per_batch=self.frames_per_batch,
                total_frames=-1,
                auto_register_policy_transforms=False,
            )
            if fast_path is not False:
                from flockrl.learn.rollout import FlockRollout

                why_not = FlockRollout.unsupported(env, self.mixture, episode_length)
                if why_not is None:
                    self._fast = FlockRollout(env, self.mixture, self.collector, episode_length)
                elif fast_path:
                    raise BadInput(f"fast_path=True is not possible here: {why_not}")
        else:
            if fast_path:
                raise BadInput(f"fast_path=True needs backend='direct', not {backend!r}")
            self.collector = self._remote_collector(env, mixture, backend, seed, backend_options)

    def _remote_collector(self, env_fn, mixture, backend: str, seed: int, options: dict | None) -> BaseCollector:
        workers = range(self.num_workers)
        if backend == "ray":
            options = {"collector_kwargs": {"auto_register_policy_transforms": False}, **(options or {})}
        else:  # worker processes read the learner's weights from shared memory
            scheme = SharedMemWeightSyncScheme(strategy="tensordict")
            scheme.init_on_sender(
                model_id="policy",
                weights=TensorDict.from_module(self.mixture),
                devices=[torch.device("cpu")] * self.num_workers,
                num_workers=self.num_workers,
            )
            options = {
                "auto_register_policy_transforms": False,
                "weight_sync_schemes": {"policy": scheme},
                **(options or {}),
            }
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=".*is not an nn.Module.*")
            return Collector(
                [functools.partial(env_fn, w) for w in workers],
                policy_factory=[functools.partial(mixture, seed=seed + 1 + w, offset=w) for w in workers],
                backend=backend,
                num_collectors=self.num_workers,
                sync=True,
                frames_per_batch=self.frames_per_batch,
                # Endless, but remote collectors need a bound: a multiple of the batch, as TorchRL asks.
                total_frames=self.frames_per_batch * (2**62 // self.frames_per_batch),
                backend_options=options,
            )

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
        if self.remote:
            self.collector.update_policy_weights_(TensorDict.from_module(self.mixture))
        if self._fast is not None and self._fast.starts_here():
            batch = self._fast.collect()
        else:
            if self._batches is None:
                self._batches = iter(self.collector)
            with warnings.catch_warnings():
                warnings.filterwarnings("ignore", message=".*iteration started before weight synchronization.*")
                batch = next(self._batches)
            batch = batch.reshape(-1, self.episode_length)  # workers' envs side by side
        self._count_episodes(batch.get(TRAJ_IDS))
        return batch if self.postproc is None else self.postproc(batch)

    def _count_episodes(self, trajectories: torch.Tensor) -> None:
        previous = torch.cat([self._trajectories.unsqueeze(-1), trajectories[:, :-1]], -1)
        self._episodes += int((trajectories != previous).sum())
        self._trajectories = trajectories[:, -1].clone()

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
        weights as a TensorDict or a state_dict; the learner itself or None: nothing to copy) into the
        mixture's learner, then, with a remote backend, the learner's weights to the workers."""
        if model_id not in (None, "policy"):
            raise BadInput(f"model_id={model_id!r}: a DAggerCollector has one model, 'policy' (the learner)")
        learner = self.mixture.learner
        if policy_or_weights is not None and policy_or_weights is not learner:
            if isinstance(policy_or_weights, nn.Module):
                policy_or_weights = TensorDict.from_module(policy_or_weights)
            if isinstance(policy_or_weights, TensorDictBase):
                policy_or_weights.to_module(learner, inplace=True)
            else:  # a state_dict
                learner.load_state_dict(policy_or_weights)
        if self.remote:
            self.collector.update_policy_weights_(TensorDict.from_module(self.mixture))

    def set_seed(self, seed: int, static_seed: bool = False) -> int:
        """Seed the env(s) (TorchRL's convention: returns the last seed used) and the coin flips
        (remote workers keep theirs). The initial states already drawn for the next batch stay."""
        self.mixture.rng.manual_seed(seed)
        return self.collector.set_seed(seed, static_seed=static_seed)

    def shutdown(self, timeout: float | None = None, close_env: bool = True, raise_on_error: bool = True) -> None:
        self.collector.shutdown(timeout=timeout, close_env=close_env, raise_on_error=raise_on_error)

    def state_dict(self) -> dict:
        """The episode count, the mixture's state (coin flips' stream, betas in flight, schedule
        position), the env's (every random stream it holds, its module state) and the pending
        carrier (the next batch's initial states, drawn already) with TorchRL's trajectory ids."""
        if self.remote:
            raise BadInput("a DAggerCollector with a remote backend cannot be checkpointed: use backend='direct'")
        env = self.collector.env
        state = {
            "episodes": self._episodes,
            "trajectories": self._trajectories,
            "mixture": self.mixture.get_extra_state(),
            "env_streams": {name: rng.get_state() for name, rng in _random_streams(env).items()},
            "env": env.state_dict(),
            "carrier": self.collector._carrier.to_dict(),  # TorchRL does not save it; plain tensors load safely
            "traj_pool": self.collector._traj_pool.state_dict(),
        }
        return tree_map(lambda x: x.clone() if isinstance(x, torch.Tensor) else x, state)  # a snapshot, not views

    def load_state_dict(self, state: dict) -> None:
        if self.remote:
            raise BadInput("a DAggerCollector with a remote backend cannot be resumed: use backend='direct'")
        if "mixture" not in state:
            raise BadInput(
                "this collector state comes from an older flockrl (no mixture state): it cannot be resumed exactly"
            )
        env = self.collector.env
        self._episodes, self._trajectories = state["episodes"], state["trajectories"]
        self.mixture.set_extra_state(state["mixture"])
        streams = _random_streams(env)
        for name, rng_state in state["env_streams"].items():
            streams[name].set_state(rng_state)
        env.load_state_dict(state["env"])
        self.collector._carrier.update(state["carrier"], inplace=True)
        self.collector._traj_pool.load_state_dict(state["traj_pool"])


def _random_streams(env: EnvBase) -> dict[str, torch.Generator]:
    """Every torch.Generator the env (and the envs it wraps) holds, by attribute path."""
    streams, prefix = {}, ""
    while env is not None:
        streams |= {prefix + name: value for name, value in vars(env).items() if isinstance(value, torch.Generator)}
        env, prefix = getattr(env, "base_env", None), prefix + "base_env."
    return streams
