"""DAgger as an :class:`~flockrl.learn.algorithm.Algorithm`: the paper's method. Each batch of
the collector (:class:`~flockrl.learn.collector.DAggerCollector`'s expert/learner mixture, or an
archive's episodes through :class:`~flockrl.learn.offline.OfflineCollector`) gives every step's
aggregation history and the expert's label to the :class:`~flockrl.learn.imitation.ImitationLearner`'s
replay buffer, then ``updates_per_episode`` updates per episode of the batch fit the GNN to it.
"""

from __future__ import annotations

from tensordict import TensorDictBase

from flockrl.errors import BadInput
from flockrl.keys import BETA, EXPERT_ACTED, HISTORY, REWARD
from flockrl.learn.algorithm import Algorithm
from flockrl.learn.imitation import ImitationLearner, non_finite
from flockrl.learn.members import MemberUpdates, alike


class DAgger(Algorithm):
    """DAgger: imitation of an expert on the learner's own state distribution, as an :class:`~flockrl.Algorithm`.

    Args:
        learner (ImitationLearner): the imitation learner around the GNN (its policy is the controller).
        collector (DAggerCollector or OfflineCollector): DAgger rounds, or an archive's episodes.

    Keyword Args:
        updates_per_episode (int, optional): learner updates per episode of a batch. Defaults to ``200``, the
            paper's.
        source (str, optional): what the data is, as an error about it says. Defaults to ``"the simulated
            flocks"``.

    Examples:
        >>> from flockrl import AggregationGNN, DAggerCollector, FlockingEnv, GlobalExpert, ImitationLearner
        >>> from flockrl.keys import ACTION, EXPERT_ACTION, HISTORY
        >>> from flockrl.learn.dagger import DAgger
        >>> env = FlockingEnv(num_envs=2, n_agents=10, max_steps=5, compile=False)
        >>> gnn = AggregationGNN(K=3)
        >>> learner = ImitationLearner(gnn, obs_key=HISTORY, label_key=EXPERT_ACTION, action_key=ACTION)
        >>> collector = DAggerCollector(env, GlobalExpert(), gnn, episode_length=5, total_episodes=2)
        >>> dagger = DAgger(learner, collector, updates_per_episode=3)
        >>> figures = [dagger.learn(batch) for batch in dagger.collector]
        >>> figures[0]["buffer_steps"], dagger.learner.updates_done
        (10, 6)
    """

    lr_option = "trainer.lr"
    records_training = True
    progress = ("beta", "loss")

    def __init__(
        self,
        learner: ImitationLearner,
        collector,
        *,
        updates_per_episode: int = 200,
        source: str = "the simulated flocks",
    ):
        super().__init__(collector, lr=learner.lr)
        self.learner, self.updates_per_episode, self.source = learner, updates_per_episode, source

    @classmethod
    def from_run(cls, run, archive, view) -> DAgger:
        """flockrl-train's DAgger: ``policy=gnn``, ``trainer.*``'s learner, ``collector=dagger|offline``."""
        learner = run.learner(run.gnn())
        cfg = run.cfg
        source = f"archive={cfg.archive!r}" if cfg.collector.name == "offline" else "the simulated flocks"
        collector = run.collector(learner.policy, archive, view)
        return cls(learner, collector, updates_per_episode=cfg.trainer.updates_per_episode, source=source)

    def learn(self, batch: TensorDictBase) -> dict[str, float]:
        """Add the batch's steps to the buffer, then ``updates_per_episode`` updates per episode."""
        self._add(batch)
        return self._figures(batch, self.learner.update(self.updates_per_episode * batch.batch_size[0]))

    @classmethod
    def learn_together(cls, algorithms: list[DAgger], batches: list[TensorDictBase]) -> list[dict[str, float]]:
        """Each member adds its batch, then the updates of the members whose learners are alike (one
        architecture, batch size, loss) and make as many run in one call
        (:class:`~flockrl.learn.members.MemberUpdates`): each one's are the ones it makes alone."""
        if len(algorithms) == 1:
            return [algorithms[0].learn(batches[0])]
        for algorithm, batch in zip(algorithms, batches):
            algorithm._add(batch)
        n_updates = [a.updates_per_episode * b.batch_size[0] for a, b in zip(algorithms, batches)]
        losses = {}
        for part in alike([a.learner for a in algorithms]):
            for n in dict.fromkeys(n_updates[k] for k in part):
                same = [k for k in part if n_updates[k] == n]
                losses |= dict(zip(same, MemberUpdates([algorithms[k].learner for k in same]).update(n)))
        return [a._figures(b, losses[k]) for k, (a, b) in enumerate(zip(algorithms, batches))]

    def _add(self, batch: TensorDictBase) -> None:
        episode, B = self.collector.episodes, batch.batch_size[0]
        steps = batch.select(HISTORY, self.learner.label_key).reshape(-1)
        key = non_finite(steps)  # the learner's own rule (ImitationLearner.add), said with the episodes and source
        if key is not None:
            raise BadInput(
                f"the training data of episodes {episode - B + 1}..{episode} holds non-finite {key[-1]!r} values "
                f"({self.source}): nothing non-finite may enter the replay buffer"
            )
        self.learner.add(steps)
        self.stored = steps

    def _figures(self, batch: TensorDictBase, loss: float) -> dict[str, float]:
        return {
            "beta": float(batch[BETA][:, 0].mean()),
            "loss": loss,
            "expert_fraction": float(batch[EXPERT_ACTED].float().mean()),
            "train_cost": float(-batch["next"][REWARD][..., 0, 0].sum(-1).mean()),
            "buffer_steps": len(self.learner.buffer),
        }

    def controller(self):
        return self.learner.policy

    def state_dict(self) -> dict:
        return self.learner.state_dict()

    def load_state_dict(self, state: dict, policy: dict) -> None:
        self.learner.policy.load_state_dict(policy)
        self.learner.load_state_dict(state)

    def replay(self, steps: TensorDictBase) -> None:
        self.learner.add(steps, observe=False)  # seen before: the running norm has counted them
