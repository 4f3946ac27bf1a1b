"""PPO (``algorithm=ippo`` and ``algorithm=mappo``) as an :class:`~flockrl.learn.algorithm.Algorithm`
of flockrl-train's one round loop: :class:`~flockrl.learn.ppo.PPOLearner` on
:class:`~flockrl.learn.onpolicy.PolicyCollector`'s batches."""

from __future__ import annotations

from tensordict import TensorDictBase

from flockrl.keys import REWARD
from flockrl.learn.algorithm import Algorithm
from flockrl.learn.policy import AggregationGNN
from flockrl.learn.ppo import PPOLearner
from flockrl.learn.ppo_members import PPOMemberUpdates, alike


class PPO(Algorithm):
    """PPO (``ippo``, ``mappo``) as an :class:`~flockrl.learn.algorithm.Algorithm` of flockrl-train's round loop.

    Each batch of whole episodes sampled from the actor is one :meth:`PPOLearner.update`; the controller is the
    actor's mean (:meth:`PPOLearner.controller`). It keeps no replay buffer.

    Args:
        learner (PPOLearner): the PPO learner (actor, critic, loss, Adam).
        collector (PolicyCollector): on-policy batches from the learner's actor.

    Examples:
        >>> from flockrl import AggregationGNN, FlockingEnv
        >>> from flockrl.learn.onpolicy import PolicyCollector
        >>> from flockrl.learn.ppo import LOC, PPOLearner, make_critic
        >>> from flockrl.learn.ppo_algorithm import PPO
        >>> env = FlockingEnv(num_envs=2, n_agents=10, max_steps=5, compile=False)
        >>> critic = make_critic(K=3, n_agents=10, critic="local")
        >>> learner = PPOLearner(AggregationGNN(K=3, out_key=LOC), critic, epochs=1, minibatch_frames=5)
        >>> ppo = PPO(learner, PolicyCollector(env, learner.actor, steps=5, total_episodes=4))
        >>> rounds = [ppo.learn(batch) for batch in ppo.collector]
        >>> len(rounds), "loss_objective" in rounds[0], "train_cost" in rounds[0]
        (2, True, True)
    """

    diverged_hint = ", or policy.input_norm=symlog"

    def __init__(self, learner: PPOLearner, collector):
        super().__init__(collector, lr=learner.optimizer.param_groups[0]["lr"])
        self.learner = learner

    @classmethod
    def from_run(cls, run, archive, view) -> PPO:
        """flockrl-train's PPO: ``policy=gnn``'s architecture as the actor, ``algorithm.*``'s learner,
        ``collector.num_envs`` flocks of whole episodes a round (the archive records the final test only)."""
        learner = run.ppo()
        return cls(learner, run.policy_collector(learner))

    def learn(self, batch: TensorDictBase) -> dict[str, float]:
        return {**self.learner.update(batch), "train_cost": _train_cost(batch)}

    @classmethod
    def learn_together(cls, algorithms: list[PPO], batches: list[TensorDictBase]) -> list[dict[str, float]]:
        """Every member's PPO update in one call where their learners are alike
        (:class:`~flockrl.learn.ppo_members.PPOMemberUpdates`): each one's is the one it makes alone."""
        if len(algorithms) == 1 or not alike([a.learner for a in algorithms]):
            return super().learn_together(algorithms, batches)
        updated = PPOMemberUpdates([a.learner for a in algorithms]).update(batches)
        return [{**said, "train_cost": _train_cost(batch)} for said, batch in zip(updated, batches)]

    def controller(self) -> AggregationGNN:
        return self.learner.controller()

    def state_dict(self) -> dict:
        return self.learner.state_dict()

    def load_state_dict(self, state: dict, policy: dict) -> None:
        self.learner.load_state_dict(state)  # the controller is the actor's mean: ``policy`` follows from it


def _train_cost(batch: TensorDictBase) -> float:
    return float(-batch["next"][REWARD].mean(-2)[..., 0].sum(-1).mean())  # the flock's, per episode
