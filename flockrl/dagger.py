"""DAgger on TorchRL, for any env: a mixture policy, the beta schedule and a data source.

Nothing here knows about flocking. The mixture runs an expert and a learner (two TensorDict
policies writing the same action key) and, for each env of the batch and each step, executes the
expert's action with probability beta and the learner's otherwise. The data source is a TorchRL
:class:`~torchrl.collectors.Collector` driving that mixture: each iteration yields one ordinary
TorchRL batch of B whole episodes (one per env), with the expert's label, what the learner
observed, and which policy acted.
"""

from __future__ import annotations

import functools
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.collectors import Collector
from torchrl.envs import EnvBase
from torchrl.weight_update import SharedMemWeightSyncScheme

from flockrl.errors import BadInput
from flockrl.keys import BETA, EXPERT_ACTED

COLLECTOR_BACKENDS = ("direct", "process", "ray")


@dataclass
class BetaSchedule:
    """beta <- max(beta * decay, minimum) at the start of every episode (the first included)."""

    start: float = 1.0
    decay: float = 0.993
    minimum: float = 0.5
    episodes: int = 0  # episodes started so far

    def __post_init__(self):
        for name, value in (("start", self.start), ("minimum", self.minimum)):
            if not 0.0 <= value <= 1.0:
                raise BadInput(f"beta {name}={value!r} is not allowed: expected a probability in [0, 1]")
        if not 0.0 < self.decay <= 1.0:
            raise BadInput(f"beta decay={self.decay!r} is not allowed: expected 0 < decay <= 1")

    def value(self, episode: int) -> float:
        """beta during episode ``episode`` (0-based)."""
        return max(self.start * self.decay ** (episode + 1), self.minimum)

    def next(self, n_episodes: int) -> torch.Tensor:
        """The betas of the next ``n_episodes`` episodes, in order; advances the schedule."""
        betas = torch.tensor([self.value(self.episodes + k) for k in range(n_episodes)])
        self.episodes += n_episodes
        return betas


class MixturePolicy(TensorDictModuleBase):
    """Per env and per step: the expert's action with probability beta, else the learner's.

    Writes ``action_key``, ``"expert_acted"`` (``[*batch, 1]`` bool) and ``"beta"`` (``[*batch, 1]``);
    with ``label_key``, also the expert's action, whichever acted. ``beta`` is a buffer of shape ``[*batch]`` (or a
    scalar), so it travels with the weights to remote collectors.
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
    ):
        super().__init__()
        self.expert, self.learner = expert, learner
        self.action_key, self.label_key, self.batch_dims = action_key, label_key, batch_dims
        self.register_buffer("beta", torch.as_tensor(beta, dtype=torch.float32).clone())
        self.rng = torch.Generator().manual_seed(seed)
        self.in_keys = sorted(set(expert.in_keys) | set(learner.in_keys), key=str)
        self.out_keys = [action_key, EXPERT_ACTED, BETA] + ([label_key] if label_key is not None else [])

    def set_beta(self, beta: float | torch.Tensor) -> None:
        self.beta = torch.as_tensor(beta, dtype=torch.float32, device=self.beta.device).clone()

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        batch = tensordict.batch_size[: self.batch_dims]
        coin = torch.rand(batch, generator=self.rng).to(self.beta.device)
        use_expert = coin < self.beta
        expert_action = self.expert(tensordict.copy()).get(self.action_key)
        if use_expert.all():
            action = expert_action
        else:
            learner_action = self.learner(tensordict.copy()).get(self.action_key)
            mask = use_expert.reshape(*batch, *([1] * (expert_action.ndim - len(batch))))
            action = torch.where(mask, expert_action, learner_action)
        tensordict.set(self.action_key, action)
        tensordict.set(EXPERT_ACTED, use_expert.unsqueeze(-1))
        tensordict.set(BETA, self.beta.expand(batch).unsqueeze(-1).clone())
        if self.label_key is not None:
            tensordict.set(self.label_key, expert_action)
        return tensordict


class DAggerCollector:
    """A DAgger data source: each iteration, one batch ``[B, T]`` of B whole episodes.

    Built on :class:`~torchrl.collectors.Collector`; beta follows ``schedule`` per episode, each
    of the B episodes of a round getting its own. The env must end its episodes after
    ``episode_length`` steps. ``action_key`` defaults to the env's; ``postproc`` sees every batch.
    Iteration ends after ``total_episodes`` episodes (None: never); :meth:`state_dict` and
    :meth:`load_state_dict` carry what an exact resume needs (the schedule, every random
    stream, the env's pending initial state).

    ``backend="direct"`` steps ``env`` (an env) in this process. ``backend="process"`` or
    ``"ray"`` runs ``num_workers`` copies through TorchRL's multi-process or Ray collector: then
    ``env`` is a picklable ``env_fn(worker) -> EnvBase``, each worker has its own mixture (its own
    coin flips) and a round is ``num_workers * B`` episodes; the learner's weights and the betas
    are sent to the workers before every round (worker w's flock b flies with the b-th beta).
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
        seed: int = 0,
        postproc=None,
        backend: str = "direct",
        num_workers: int = 1,
        backend_options: dict | None = None,
    ):
        if backend not in COLLECTOR_BACKENDS:
            raise BadInput(f"collector backend={backend!r} is not one of {COLLECTOR_BACKENDS}")
        remote = backend != "direct"
        if remote and num_workers < 1:
            raise BadInput(f"num_workers={num_workers!r} is not allowed: expected >= 1 collector workers")
        probe = env(0) if remote else env
        if len(probe.batch_size) != 1:
            raise BadInput(f"DAggerCollector needs an env with one batch dimension, got batch_size={probe.batch_size}")
        if episode_length < 1:
            raise BadInput(f"episode_length={episode_length!r} is not allowed: expected >= 1 steps")
        self.num_envs = probe.batch_size[0]
        self.remote = remote
        self.num_workers = num_workers if remote else 1
        self.episode_length = episode_length
        self.schedule = schedule or BetaSchedule()
        self.total_episodes = total_episodes
        self.postproc = postproc
        action_key = probe.action_key if action_key is None else action_key
        mixture = functools.partial(MixturePolicy, expert, learner, torch.ones(self.num_envs), action_key, label_key)
        self.mixture = mixture(seed=seed)
        frames = self.num_workers * self.num_envs * episode_length
        if not remote:
            self.collector = Collector(
                env, self.mixture, frames_per_batch=frames, total_frames=-1, auto_register_policy_transforms=False
            )
        else:
            workers = range(self.num_workers)
            if backend == "ray":
                options = {"collector_kwargs": {"auto_register_policy_transforms": False}, **(backend_options or {})}
            else:  # worker processes read the mixture's weights and betas from shared memory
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
                    **(backend_options or {}),
                }
            with warnings.catch_warnings():
                warnings.filterwarnings("ignore", message=".*is not an nn.Module.*")
                self.collector = Collector(
                    [functools.partial(env, w) for w in workers],
                    policy_factory=[functools.partial(mixture, seed=seed + 1 + w) for w in workers],
                    backend=backend,
                    num_collectors=self.num_workers,
                    sync=True,
                    frames_per_batch=frames,
                    total_frames=2**62,  # endless; remote collectors need a bound
                    backend_options=options,
                )
        self._iterator = None

    def __iter__(self) -> Iterator[TensorDictBase]:
        return self

    def __next__(self) -> TensorDictBase:
        if self.total_episodes is not None and self.episodes >= self.total_episodes:
            raise StopIteration
        betas = self.schedule.next(self.num_workers * self.num_envs)
        self.mixture.set_beta(betas[: self.num_envs])
        if self.remote:  # the direct collector steps this very mixture
            self.collector.update_policy_weights_(TensorDict.from_module(self.mixture))
        if self._iterator is None:
            self._iterator = iter(self.collector)
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=".*iteration started before weight synchronization.*")
            batch = next(self._iterator)
        batch = batch.reshape(-1, self.episode_length)  # workers' flocks side by side
        return batch if self.postproc is None else self.postproc(batch)

    def shutdown(self) -> None:
        self.collector.shutdown()

    @property
    def episodes(self) -> int:
        """Episodes collected so far."""
        return self.schedule.episodes

    def state_dict(self) -> dict:
        """The schedule's position, the coin flips' and the env's random streams, and the
        collector's carried tensordict (the initial flocks of the next round, drawn already)."""
        if self.remote:
            raise BadInput("a DAggerCollector with a remote backend cannot be checkpointed: use backend='direct'")
        env = self.collector.env
        state = {"episodes": self.schedule.episodes, "mixture_rng": self.mixture.rng.get_state()}
        if hasattr(env, "rng"):
            state["env_rng"] = env.rng.get_state()
        if hasattr(env, "comms_rng"):
            state["env_comms_rng"] = env.comms_rng.get_state()
        state["carrier"] = self.collector._carrier.to_dict()  # TorchRL does not save it; plain tensors load safely
        return state

    def load_state_dict(self, state: dict) -> None:
        if self.remote:
            raise BadInput("a DAggerCollector with a remote backend cannot be resumed: use backend='direct'")
        env = self.collector.env
        self.schedule.episodes = state["episodes"]
        self.mixture.rng.set_state(state["mixture_rng"])
        if "env_rng" in state:
            env.rng.set_state(state["env_rng"])
        if "env_comms_rng" in state:
            env.comms_rng.set_state(state["env_comms_rng"])
        self.collector._carrier.update(state["carrier"], inplace=True)
