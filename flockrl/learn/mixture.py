"""DAgger's mixture for any TorchRL env: the beta schedule and the policy that executes, per env
and step, the expert's action with probability beta and the learner's otherwise. Nothing here
knows about flocking.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from flockrl import rules
from flockrl.errors import check, integer
from flockrl.keys import BETA, EXPERT_ACTED, TRAJ_IDS

#: Where the learner's action is clamped: (low, high), tensors or numbers with low <= high.
BOUNDS = rules.Rule(
    lambda v: isinstance(v, tuple) and len(v) == 2 and bool((torch.as_tensor(v[0]) <= torch.as_tensor(v[1])).all()),
    "(low, high), tensors or numbers with low <= high",
)


@dataclass(frozen=True)
class BetaSchedule:
    """DAgger's beta per episode: the k-th (0-based) flies with beta = max(start * decay^(k + 1), minimum).

    Args:
        start (float, optional): the probability in [0, 1] that the decay starts from. Defaults to ``1.0``.
        decay (float, optional): the factor per episode. Defaults to ``0.993``, the paper's.
        minimum (float, optional): the floor, at most ``start``. Defaults to ``0.5``, the paper's.

    Examples:
        >>> from flockrl import BetaSchedule
        >>> schedule = BetaSchedule(start=1.0, decay=0.9, minimum=0.5)
        >>> [round(schedule.value(k), 3) for k in range(8)]
        [0.9, 0.81, 0.729, 0.656, 0.59, 0.531, 0.5, 0.5]
    """

    start: float = 1.0
    decay: float = 0.993
    minimum: float = 0.5

    def __post_init__(self):  # the rules of collector.beta_start, beta_decay and beta_min
        check("", [(rules.PROBABILITY, "start", self.start), (rules.BETA_DECAY, "decay", self.decay)])
        rules.floor_at_most(self.start, "start")("minimum", self.minimum)

    def value(self, episode: int) -> float:
        """beta during episode ``episode`` (0-based)."""
        rules.NATURAL("episode", episode)
        return max(self.start * self.decay ** (episode + 1), self.minimum)


def _beta(value) -> bool:
    """A probability, or a tensor of them."""
    if isinstance(value, torch.Tensor):
        return value.is_floating_point() and bool(((value >= 0) & (value <= 1)).all())
    return rules.PROBABILITY.ok(value)


BETA_RULE = rules.Rule(_beta, "a probability in [0, 1], or a tensor of them (one per env)")


class MixturePolicy(TensorDictModuleBase):
    """DAgger's mixture: per env and step, the expert's action with probability beta, else the learner's.

    For any TorchRL env. Writes ``action_key``, ``"expert_acted"`` (``[*batch, 1]`` bool) and ``"beta"``
    (``[*batch, 1]``); with ``label_key``, also the expert's action, whichever acted.

    Args:
        expert (TensorDictModule): the policy that acts with probability beta.
        learner (TensorDictModule): the policy that acts otherwise.
        beta (float or torch.Tensor, optional): the probability, per env (``[*batch]``) or one for all;
            :meth:`set_beta` changes it. Defaults to ``1.0``.
        action_key (NestedKey, optional): where both policies write their action. Defaults to ``"action"``.
        label_key (NestedKey, optional): where the expert's action is also written, whichever acted.
            Defaults to ``None``: nowhere.
        batch_dims (int, optional): the leading dimensions of a tensordict that are envs (one coin flip each).
            Defaults to ``1``.
        seed (int, optional): the coin flips' own generator. Defaults to ``0``.

    Keyword Args:
        schedule (BetaSchedule, optional): each episode takes the schedule's next beta when it begins, which the
            mixture sees where an env's ``("collector", "traj_ids")`` changes (every TorchRL collector writes it):
            an env that ends its episode early starts the next with the next beta. Defaults to ``None``: beta as
            set.
        action_bounds (tuple of torch.Tensor, optional): ``(low, high)``, broadcast against the action: they clamp
            the learner's action, never the expert's. Defaults to ``None``: unclamped.
        stride (int, optional): the workers that share the schedule (remote collectors): episode k of worker
            ``offset`` is the schedule's episode ``k * stride + offset``. Defaults to ``1``.
        offset (int, optional): this worker's place among them, in ``[0, stride - 1]``. Defaults to ``0``.

    Examples:
        >>> from flockrl import AggregationGNN, FlockingEnv, GlobalExpert, MixturePolicy
        >>> learner = AggregationGNN(K=3)
        >>> env = FlockingEnv(num_envs=2, n_agents=10, aggregation=learner.aggregation, compile=False, seed=0)
        >>> mixture = MixturePolicy(GlobalExpert(), learner, beta=0.5, action_key=("agents", "action"))
        >>> rollout = env.rollout(5, mixture)
        >>> rollout["expert_acted"].shape, rollout["beta"][0, 0]
        (torch.Size([2, 5, 1]), tensor([0.5000]))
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
        check(
            "",
            [
                (rules.POLICY, "expert", expert),
                (rules.POLICY, "learner", learner),
                (BETA_RULE, "beta", beta),
                (rules.KEY, "action_key", action_key),
                (rules.KEY.or_none("no label is written"), "label_key", label_key),
                (rules.COUNT, "batch_dims", batch_dims),
                (rules.RANDOM_SEED, "seed", seed),
                (rules.instance(BetaSchedule, "a BetaSchedule").or_none("beta as set"), "schedule", schedule),
                (BOUNDS.or_none("unclamped"), "action_bounds", action_bounds),
                (rules.COUNT, "stride", stride),
            ],
        )
        rules.Rule(lambda v: integer(v, 0, stride - 1), f"an integer in [0, stride - 1 = {stride - 1}]")(
            "offset", offset
        )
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
        BETA_RULE("beta", beta)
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
