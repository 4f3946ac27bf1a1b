"""Members trained together: their collectors stepped in lockstep (:func:`collect_together`), and S
imitation learners of one architecture updated in one call (:class:`MemberUpdates`).

A sweep's seeds (or step sizes) are separate learners, each with its own parameters, Adam state,
replay buffer and generator; :class:`MemberUpdates` makes each one's updates as it would alone,
but on the fused path (:class:`~flockrl.learn.imitation_loss.FusedMLPUpdate`) their layers run
as batched matrix products over ``[S, rows, width]``: one loop of wider operations instead of S
loops of skinny ones.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator

from tensordict import TensorDictBase

from flockrl import rules
from flockrl.errors import BadInput
from flockrl.learn.collector import DAggerCollector
from flockrl.learn.flock_rollout import collect_together as collect_rollouts_together
from flockrl.learn.imitation import ImitationLearner, update_together
from flockrl.learn.imitation_loss import FusedMLPUpdate

LEARNERS = rules.Rule(
    lambda v: isinstance(v, (list, tuple)) and len(v) > 0 and all(isinstance(x, ImitationLearner) for x in v),
    "a non-empty list of ImitationLearners",
)


def _architecture(learner: ImitationLearner) -> tuple:
    """What a member's chain must share with the others': its modules' kinds and its parameters' shapes."""
    policy = learner.policy
    kinds = tuple(type(m).__name__ for m in policy.modules())
    return kinds, tuple((name, tuple(p.shape), p.dtype) for name, p in policy.named_parameters())


#: What members share, each as (what an error calls it, its value of a learner, whether the error shows it).
SHARED = (
    ("policy's architecture (modules, parameter shapes)", _architecture, False),
    ("batch_size", lambda m: m.batch_size, True),
    ("loss", lambda m: (m.loss.kind, m.loss.delta, m.loss.bounds), True),
    ("device", lambda m: m.device, True),
)


def alike(learners: list[ImitationLearner]) -> list[list[int]]:
    """The learners (their indices) that can update in one :class:`MemberUpdates` call, in order:
    those that share :data:`SHARED` and the stored-step shape."""
    found: dict[tuple, list[int]] = {}
    for k, m in enumerate(learners):
        found.setdefault((*(value(m) for _, value, _ in SHARED), str(m._shapes)), []).append(k)
    return list(found.values())


class MemberUpdates:
    """S imitation learners of one architecture updated in one call: the seeds of a sweep trained together.

    Each member keeps its own parameters, Adam state, replay buffer, generator, step size and schedule: its
    updates are the ones :meth:`~flockrl.learn.imitation.ImitationLearner.update` would make alone (the same
    batches; the same weights and Adam state to float rounding), and it stays an ordinary learner (``state_dict``,
    checkpoints). What is shared is the work: on the fused path
    (:class:`~flockrl.learn.imitation_loss.FusedMLPUpdate`) the members' layers run as batched matrix products over
    ``[S, rows, width]``; where a member does not take it, each takes its own.

    Args:
        learners (list of ImitationLearner): the members, of the same policy architecture, ``batch_size``,
            ``loss``, device and stored-step shape.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from flockrl import AggregationGNN, ImitationLearner, MemberUpdates
        >>> steps = TensorDict({"z": torch.randn(50, 10, 3, 6), "u": torch.randn(50, 10, 2)}, [50])  # 10 agents, K=3
        >>> def member(seed, lr):
        ...     policy = AggregationGNN(K=3, in_key="z", out_key="a")
        ...     learner = ImitationLearner(policy, label_key="u", action_key="a", lr=lr, batch_size=4, seed=seed)
        ...     learner.add(steps)
        ...     return learner
        >>> members = [member(0, 1e-3), member(1, 3e-4), member(2, 1e-4)]
        >>> losses = MemberUpdates(members).update(30)  # 30 Adam steps of each, in one loop
        >>> len(losses), [m.updates_done for m in members]
        (3, [30, 30, 30])
    """

    def __init__(self, learners: list[ImitationLearner]):
        LEARNERS("learners", learners)
        if len({id(learner) for learner in learners}) < len(learners):
            raise BadInput("learners is not allowed: a learner appears twice in it (each member is its own learner)")
        first = learners[0]
        for i, learner in enumerate(learners[1:], 1):
            for what, value, shown in SHARED:
                self._same(i, what, value, learner, first, shown)
        self.learners = list(learners)
        fused = [learner._fused for learner in learners]
        self._together = FusedMLPUpdate.stack(fused) if all(u is not None for u in fused) else None

    @staticmethod
    def _same(i: int, what: str, value: Callable, learner: ImitationLearner, first: ImitationLearner, shown=True):
        """Refuse ``learners[i]`` where ``value`` of it is not learners[0]'s (``shown``: say both)."""
        got, expected = value(learner), value(first)
        if got != expected:
            differs = f"is {got!r}, learners[0]'s {expected!r}" if shown else "differs from learners[0]'s"
            raise BadInput(
                f"learners[{i}] is not allowed: its {what} {differs}; members share the policy's architecture, "
                "batch_size, loss, device and stored-step shape"
            )

    def update(self, n_updates: int) -> list[float]:
        """``n_updates`` Adam steps of every member, each on batches from its own generator; each one's mean loss.

        Args:
            n_updates (int): the steps of each member.
        """
        rules.COUNT("n_updates", n_updates)
        first = self.learners[0]
        for i, learner in enumerate(self.learners[1:], 1):
            if learner._shapes is not None and first._shapes is not None:
                self._same(i, "stored-step shape", lambda m: m._shapes, learner, first)
        return update_together(self.learners, n_updates, self._together)


def collect_together(collectors: list) -> Iterator[list[TensorDictBase]]:
    """The batches of several collectors, a list per iteration, until the first one ends. DAggerCollectors on
    bare FlockingEnvs in this process collect in lockstep, one transition for all their flocks, each batch and
    state the one it gets alone (:func:`~flockrl.learn.flock_rollout.collect_together`); others take turns.

    Args:
        collectors (list): the collectors (any iterables of batches).

    Examples:
        >>> from flockrl import AggregationGNN, DAggerCollector, FlockingEnv, GlobalExpert
        >>> from flockrl.learn.members import collect_together
        >>> def dagger(seed):
        ...     gnn = AggregationGNN(K=3)
        ...     env = FlockingEnv(num_envs=2, n_agents=10, max_steps=5, aggregation=gnn.aggregation, seed=seed)
        ...     return DAggerCollector(env.eager(), GlobalExpert(), gnn, episode_length=5, total_episodes=4, seed=seed)
        >>> [[batch.shape for batch in batches] for batches in collect_together([dagger(0), dagger(1)])]
        [[torch.Size([2, 5]), torch.Size([2, 5])], [torch.Size([2, 5]), torch.Size([2, 5])]]
    """
    if not lockstep(collectors):
        yield from (list(batches) for batches in zip(*collectors))
        return
    while all(c.total_episodes is None or c.episodes < c.total_episodes for c in collectors):
        batches = collect_rollouts_together([c.source.rollout for c in collectors], collectors[0].episode_length)
        yield [c._took(batch) for c, batch in zip(collectors, batches)]


def lockstep(collectors: list) -> bool:
    """Whether :func:`collect_together` collects ``collectors`` in lockstep (drawing nothing from torch's
    global stream), rather than in turns."""
    fast = [c.episode_length for c in collectors if isinstance(c, DAggerCollector) and not c.remote and c.fast]
    return len(collectors) > 1 and len(fast) == len(collectors) and len(set(fast)) == 1
