"""The schemas of the ``algorithm`` config group: how flockrl-train learns. ``algorithm=dagger``
(the default, the paper's: imitation of the expert, :class:`DAggerAlgorithmConfig`) or PPO,
``algorithm=mappo`` or ``algorithm=ippo`` (:class:`PPOConfig`, flockrl.learn.ppo). Types and
meanings here, values in ``conf/algorithm/*.yaml``; each checks its own fields against
:mod:`flockrl.options`. Torch-free.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

from omegaconf import MISSING

from flockrl import rules
from flockrl.errors import check


@dataclass
class AlgorithmConfig:
    """The base of every ``algorithm=`` option's schema: flockrl's own and a plugin's (an
    algorithm plugin's ``Config``, see flockrl.learn.algorithms, derives from it and adds its fields)."""

    #: The options outside ``algorithm.*`` it reads (flockrl.app.config.command_line.refuse_unread refuses
    #: the others where another algorithm reads them); None: any.
    READS: ClassVar[tuple[str, ...] | None] = None

    name: str = MISSING


@dataclass
class DAggerAlgorithmConfig(AlgorithmConfig):
    """algorithm=dagger: DAgger, the paper's: the GNN imitates the expert's action (trainer.* is its
    learner, collector=dagger or offline its data)."""

    READS = ("trainer", "collector", "expert", "archive", "policy.input_norm")


@dataclass
class PPOConfig(AlgorithmConfig):
    """algorithm=mappo|ippo: clipped PPO from TorchRL's parts (ClipPPOLoss, GAE, MultiAgentMLP), the
    aggregation GNN as the actor, on collector.num_envs flocks per round (trainer.episodes,
    eval_every, checkpoint_every and seconds as for DAgger; trainer.lr and the replay buffer are
    DAgger's)."""

    #: The options outside ``algorithm.*`` it reads: no imitation learner (trainer.lr, loss, ...),
    #: no expert, no beta mixture, no archive, and no running input norm (PPO never feeds it).
    READS = (
        "trainer.episodes",
        "trainer.eval_every",
        "trainer.eval_episodes",
        "trainer.checkpoint_every",
        "trainer.resume",
        "collector.num_envs",
        "collector.backend=direct",
        "policy.input_norm=none",
        "policy.input_norm=symlog",
    )

    critic: str = (
        MISSING  # local: the agent's own history (IPPO); global: with its privileged place in the flock (MAPPO)
    )
    centralised: bool = MISSING  # critic=global: one MultiAgentMLP(centralised=True) over every agent (reward=flock)
    reward: str = MISSING  # agent: each agent minus its own share of the velocity variance; flock: the flock's
    gamma: float = MISSING  # discount
    lmbda: float = MISSING  # GAE's lambda
    clip_epsilon: float = MISSING
    entropy_coeff: float = MISSING
    epochs: int = MISSING  # passes over each round's batch
    minibatch_frames: int = MISSING  # flock-steps (every agent of a flock at one step) per Adam step
    lr: float = MISSING  # Adam's step size (actor and critic)
    max_grad_norm: float = MISSING
    action_unit: float = MISSING  # the command (policy units) that a GNN output of 1 stands for
    init_sigma: float = MISSING  # the actor's initial spread (policy units, per axis)
    critic_hidden: list[int] = MISSING  # the critic's hidden widths
    critic_activation: str = MISSING

    def __post_init__(self):
        check(
            "algorithm",
            [
                (rules.CRITIC, "critic", self.critic),
                (rules.FLAG, "centralised", self.centralised),
                (rules.REWARD, "reward", self.reward),
                (rules.DISCOUNT, "gamma", self.gamma),
                (rules.GAE_LAMBDA, "lmbda", self.lmbda),
                (rules.CLIP_EPSILON, "clip_epsilon", self.clip_epsilon),
                (rules.ENTROPY_COEFF, "entropy_coeff", self.entropy_coeff),
                (rules.EPOCHS, "epochs", self.epochs),
                (rules.COUNT, "minibatch_frames", self.minibatch_frames),
                (rules.LR, "lr", self.lr),
                (rules.MAX_GRAD_NORM, "max_grad_norm", self.max_grad_norm),
                (rules.SCALE, "action_unit", self.action_unit),
                (rules.SCALE, "init_sigma", self.init_sigma),
                (rules.HIDDEN, "critic_hidden", list(self.critic_hidden)),
                (rules.ACTIVATION, "critic_activation", self.critic_activation),
                (
                    not self.centralised or (self.critic == "global" and self.reward == "flock"),
                    "centralised",
                    self.centralised,
                    "false, or true with critic=global and reward=flock (one value per flock: the flock's reward)",
                ),
            ],
        )


@dataclass
class IPPOConfig(PPOConfig):
    """algorithm=ippo: PPO with each agent's critic of its own history (algorithm.critic=local)."""

    READS = (*PPOConfig.READS, "algorithm.critic=local")


@dataclass
class MAPPOConfig(PPOConfig):
    """algorithm=mappo: PPO with a critic of privileged flock state (algorithm.critic=global)."""

    READS = (*PPOConfig.READS, "algorithm.critic=global")
