"""PPO for flocks, built from TorchRL's own parts in the manner of TorchRL's
``sota-implementations/multiagent/mappo_ippo.py``: a ``ProbabilisticActor`` around the
aggregation GNN, a ``MultiAgentMLP`` critic (centralised for MAPPO), ``ClipPPOLoss`` with a GAE
value estimator, Adam and gradient clipping, over minibatches of each collected batch.

The actor observes exactly what the GNN observes: the aggregation history z_i of its own agent
(the same K, the same delayed exchanges), nothing privileged. Its mean action is the GNN's output
times ``action_unit`` (the command an output of 1 stands for: the GNN's last layer starts near 1,
the experts' commands are tens of m/s^2), its spread a learned state-independent scale; the
deterministic controller (what is evaluated, checkpointed and flown at any N) is that mean, an
:class:`~flockrl.learn.policy.AggregationGNN` with ``action_unit`` folded into its last layer
(:meth:`PPOLearner.controller`).

The critic may see more. IPPO's (``critic="local"``) reads the agent's own history, as the actor.
MAPPO's (``critic="global"``) reads, per agent, its history and its place in the whole flock,
privileged: its position and velocity less the flock's means; with the flock's reward (every
agent the same) it is one ``MultiAgentMLP(centralised=True)`` over every agent's inputs at once,
with per-agent rewards one shared MLP per agent over those global inputs (MAPPO's agent-specific
global state). The critic trains only: it is never flown.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictSequential
from tensordict.nn.distributions import AddStateIndependentNormalScale
from torch import nn
from torch.utils._pytree import tree_map
from torchrl.modules import IndependentNormal, MultiAgentMLP, ProbabilisticActor, ValueOperator
from torchrl.objectives import ClipPPOLoss, ValueEstimators

from flockrl import rules
from flockrl.errors import check, require
from flockrl.keys import ACTION, GROUP, HISTORY, N_FEATURES, POSITION, REWARD, VELOCITY
from flockrl.learn.policy import ACTIVATION_CLASSES, AggregationGNN

LOC, SCALE = (GROUP, "loc"), (GROUP, "scale")
LOG_PROB = (GROUP, "action_log_prob")
VALUE = (GROUP, "state_value")
CRITIC_INPUT = (GROUP, "critic_input")


def symlog(x: torch.Tensor) -> torch.Tensor:
    return torch.sign(x) * torch.log1p(x.abs())


class _Spread(nn.Module):
    """The actor's head: the GNN's output times ``unit`` as the mean, a learned scale times ``unit``."""

    def __init__(self, unit: float, init_sigma: float):
        super().__init__()
        self.unit = unit
        self.scale = AddStateIndependentNormalScale(2, scale_mapping="exp", init_value=math.log(init_sigma / unit))

    def forward(self, loc: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        loc, scale = self.scale(loc)
        return loc * self.unit, scale * self.unit


class _CriticInput(nn.Module):
    """What a critic reads per agent: symlog of its history, and with ``place`` (MAPPO's) symlog of
    its position and velocity less the flock's means (privileged: the whole flock's state)."""

    def __init__(self, place: bool):
        super().__init__()
        self.place = place

    def forward(self, history, position=None, velocity=None):
        parts = [symlog(history.flatten(-2))]
        if self.place:
            for x in (position, velocity):
                parts.append(symlog(x - x.mean(-2, keepdim=True)))
        return torch.cat(parts, -1)


def make_actor(gnn: AggregationGNN, action_unit: float, init_sigma: float) -> ProbabilisticActor:
    """A Gaussian PPO actor around ``gnn`` (which must write :data:`LOC`): see the module docstring."""
    require(gnn.out_keys == [LOC], "gnn", gnn.out_keys, f"a GNN writing {LOC} (AggregationGNN(out_key=LOC))")
    head = TensorDictModule(_Spread(action_unit, init_sigma), in_keys=[LOC], out_keys=[LOC, SCALE])
    return ProbabilisticActor(
        TensorDictSequential(gnn, head),
        in_keys={"loc": LOC, "scale": SCALE},
        out_keys=[ACTION],
        distribution_class=IndependentNormal,
        return_log_prob=True,
        log_prob_key=LOG_PROB,
    )


def make_critic(
    K: int,
    n_agents: int,
    *,
    critic: str = "local",
    centralised: bool = False,
    hidden: Sequence[int] = (64, 64),
    activation: str = "tanh",
) -> TensorDictSequential:
    """PPO's value network: a ``MultiAgentMLP`` that writes each agent's value, :data:`VALUE`.

    It trains only: it is never flown, so it may read what no agent observes.

    Args:
        K (int): the aggregation history's slots the critic reads (the actor's K).
        n_agents (int): the agents of a flock.

    Keyword Args:
        critic (str, optional): ``"local"`` (IPPO: the agent's own history) or ``"global"`` (MAPPO: with its
            privileged place in the flock, its position and velocity less the flock's means). Defaults to
            ``"local"``.
        centralised (bool, optional): with ``critic="global"``, one value per flock from every agent's inputs at
            once (what the flock's reward calls for). Defaults to ``False``: one shared MLP per agent.
        hidden (sequence of int, optional): the MLP's hidden widths. Defaults to ``(64, 64)``.
        activation (str, optional): one of :data:`flockrl.options.ACTIVATIONS`. Defaults to ``"tanh"``.

    Examples:
        >>> from flockrl import FlockingEnv
        >>> from flockrl.learn.ppo import make_critic
        >>> critic = make_critic(3, 10, critic="global", centralised=False, hidden=[64, 64], activation="tanh")
        >>> critic.out_keys
        [('agents', 'critic_input'), ('agents', 'state_value')]
        >>> env = FlockingEnv(num_envs=2, n_agents=10, compile=False, seed=0)
        >>> critic(env.reset())["agents", "state_value"].shape
        torch.Size([2, 10, 1])
    """
    check(
        "",
        [
            (rules.K, "K", K),
            (rules.COUNT, "n_agents", n_agents),
            (rules.CRITIC, "critic", critic),
            (rules.FLAG, "centralised", centralised),
            (rules.HIDDEN, "hidden", hidden),
            (rules.ACTIVATION, "activation", activation),
        ],
    )
    place = critic == "global"
    keys = [HISTORY] + ([POSITION, VELOCITY] if place else [])
    inputs = N_FEATURES * K + (4 if place else 0)
    net = MultiAgentMLP(
        n_agent_inputs=inputs,
        n_agent_outputs=1,
        n_agents=n_agents,
        centralised=centralised,
        share_params=True,
        depth=len(hidden),
        num_cells=list(hidden),
        activation_class=ACTIVATION_CLASSES[activation],
    )
    return TensorDictSequential(
        TensorDictModule(_CriticInput(place), in_keys=keys, out_keys=[CRITIC_INPUT]),
        ValueOperator(net, in_keys=[CRITIC_INPUT], out_keys=[VALUE]),
    )


class PPOLearner:
    """Clipped PPO on collected batches ``[*batch, T]`` of a multi-agent env, from TorchRL's parts.

    Reward and value are per agent, done flags per env, expanded to the agents as mappo_ippo's ``DoneTransform``
    does. Each :meth:`update` computes GAE with the critic, then ``epochs`` passes over the batch's frames in
    minibatches drawn without replacement from the learner's own generator, each an Adam step on the objective, the
    critic's loss and the entropy bonus, gradients clipped. :meth:`state_dict` holds every weight, Adam and the
    generator: a resumed learner continues bit for bit. :meth:`controller` is the deterministic controller flown.

    Args:
        gnn (AggregationGNN): the actor's network, writing :data:`LOC` (``AggregationGNN(out_key=LOC)``).
        critic (TensorDictSequential): the value network (:func:`make_critic`).

    Keyword Args:
        action_unit (float, optional): the command an output of 1 stands for (m/s^2): the actor's mean is the GNN's
            output times it (the GNN's last layer starts near 1, the experts' commands are tens of m/s^2).
            Defaults to ``10.0``.
        init_sigma (float, optional): the actor's initial spread (m/s^2), a learned state-independent scale.
            Defaults to ``3.0``.
        gamma (float, optional): the discount. Defaults to ``0.9``.
        lmbda (float, optional): GAE's lambda. Defaults to ``0.9``.
        clip_epsilon (float, optional): PPO's clip. Defaults to ``0.2``.
        entropy_coeff (float, optional): the entropy bonus's weight. Defaults to ``0.0``.
        epochs (int, optional): the passes over each batch. Defaults to ``2``.
        minibatch_frames (int, optional): the frames (env steps) of a minibatch. Defaults to ``400``.
        lr (float, optional): Adam's step size. Defaults to ``3e-4``.
        max_grad_norm (float, optional): where gradients are clipped. Defaults to ``40.0``.
        seed (int, optional): the minibatches' generator. Defaults to ``0``.

    Examples:
        >>> from flockrl import AggregationGNN, FlockingEnv, PolicyCollector, PPOLearner, make_critic
        >>> from flockrl.learn.ppo import LOC
        >>> env = FlockingEnv(num_envs=2, n_agents=10, max_steps=5, compile=False, seed=0)
        >>> learner = PPOLearner(AggregationGNN(K=3, out_key=LOC), make_critic(3, 10), epochs=1, minibatch_frames=5)
        >>> batch = next(iter(PolicyCollector(env, learner.actor, steps=5)))
        >>> figures = learner.update(batch)  # GAE, then 2 minibatches of 5 frames
        >>> learner.updates, "loss" in figures, "action_sigma" in figures
        (2, True, True)
        >>> learner.controller().out_keys  # the actor's mean, flown as a GNN
        [('agents', 'action')]
    """

    def __init__(
        self,
        gnn: AggregationGNN,
        critic: TensorDictSequential,
        *,
        action_unit: float = 10.0,
        init_sigma: float = 3.0,
        gamma: float = 0.9,
        lmbda: float = 0.9,
        clip_epsilon: float = 0.2,
        entropy_coeff: float = 0.0,
        epochs: int = 2,
        minibatch_frames: int = 400,
        lr: float = 3e-4,
        max_grad_norm: float = 40.0,
        seed: int = 0,
    ):
        check(
            "",
            [
                (rules.instance(AggregationGNN, "an AggregationGNN writing LOC"), "gnn", gnn),
                (rules.instance(TensorDictSequential, "a value network (make_critic)"), "critic", critic),
                (rules.SCALE, "action_unit", action_unit),
                (rules.SCALE, "init_sigma", init_sigma),
                (rules.DISCOUNT, "gamma", gamma),
                (rules.GAE_LAMBDA, "lmbda", lmbda),
                (rules.CLIP_EPSILON, "clip_epsilon", clip_epsilon),
                (rules.ENTROPY_COEFF, "entropy_coeff", entropy_coeff),
                (rules.EPOCHS, "epochs", epochs),
                (rules.COUNT, "minibatch_frames", minibatch_frames),
                (rules.LR, "lr", lr),
                (rules.MAX_GRAD_NORM, "max_grad_norm", max_grad_norm),
                (rules.RANDOM_SEED, "seed", seed),
            ],
        )
        self.gnn, self.critic, self.action_unit = gnn, critic, action_unit
        self.actor = make_actor(gnn, action_unit, init_sigma)
        self.epochs, self.minibatch_frames, self.max_grad_norm = epochs, minibatch_frames, max_grad_norm
        self.loss = ClipPPOLoss(
            self.actor, critic, clip_epsilon=clip_epsilon, entropy_coeff=entropy_coeff, normalize_advantage=False
        )
        self.loss.set_keys(
            reward=REWARD,
            action=ACTION,
            done=(GROUP, "done"),
            terminated=(GROUP, "terminated"),
            value=VALUE,
            sample_log_prob=LOG_PROB,
        )
        self.loss.make_value_estimator(ValueEstimators.GAE, gamma=gamma, lmbda=lmbda)
        self.optimizer = torch.optim.Adam(self.loss.parameters(), lr=lr)
        self.generator = torch.Generator().manual_seed(seed)
        self.updates = 0

    def set_lr(self, lr: float) -> None:
        for group in self.optimizer.param_groups:
            group["lr"] = lr

    def update(self, batch: TensorDictBase) -> dict[str, float]:
        """Learn from one collected batch; returns the means of the losses and diagnostics."""
        frames = self.frames(batch)
        figures = []
        for _ in range(self.epochs):
            order = torch.randperm(frames.shape[0], generator=self.generator)
            for start in range(0, frames.shape[0], self.minibatch_frames):
                losses = self.loss(frames[order[start : start + self.minibatch_frames]])
                total = losses["loss_objective"] + losses["loss_critic"] + losses["loss_entropy"]
                total.backward()
                figures.append(self.step(losses, total))
        return self.summary(figures)

    def frames(self, batch: TensorDictBase) -> TensorDictBase:
        """The batch's frames, flattened, with GAE's advantages and value targets (the critic's, no gradient)."""
        n_agents = batch.get(("next", *REWARD)).shape[-2]
        after = batch.get("next")
        for name in ("done", "terminated"):  # per agent, as the reward
            flag = after.get(name)
            after.set((GROUP, name), flag.unsqueeze(-2).expand(*flag.shape[:-1], n_agents, 1))
        with torch.no_grad():
            self.loss.value_estimator(
                batch, params=self.loss.critic_network_params, target_params=self.loss.target_critic_network_params
            )
        return batch.reshape(-1)

    def step(self, losses, total: torch.Tensor) -> dict[str, float]:
        """The Adam step of the gradients the parameters hold (clipped first); the minibatch's figures from its
        ``losses`` (a mapping of the loss's outputs) and their ``total``."""
        grad_norm = nn.utils.clip_grad_norm_(self.loss.parameters(), self.max_grad_norm)
        self.optimizer.step()
        self.optimizer.zero_grad()
        figures = {k: float(v.detach().mean()) for k, v in losses.items() if v.is_floating_point()}
        return figures | {"loss": float(total.detach()), "grad_norm": float(grad_norm)}

    def summary(self, figures: list[dict[str, float]]) -> dict[str, float]:
        """Count the minibatches' steps; the means of their ``figures`` and the actor's spread."""
        self.updates += len(figures)
        mean = {key: sum(f[key] for f in figures) / len(figures) for key in figures[0]}
        mean["action_sigma"] = float(self.actor_sigma())
        return mean

    def actor_sigma(self) -> torch.Tensor:
        """The actor's current spread (m/s^2, per action axis, mean)."""
        head = next(m for m in self.actor.modules() if isinstance(m, _Spread))
        return (next(head.scale.parameters()).detach().exp() * head.unit).mean()

    def controller(self) -> AggregationGNN:
        """The deterministic controller: the actor's mean, as a GNN of the same architecture
        writing ``("agents", "action")``, ``action_unit`` folded into its last layer."""
        arch = self.gnn.config()
        policy = AggregationGNN(**arch).to(next(self.gnn.parameters()).device)
        policy.load_state_dict(self.gnn.state_dict())
        last = policy.mlp[-1]
        with torch.no_grad():
            last.weight.mul_(self.action_unit)
            last.bias.mul_(self.action_unit)
        return policy

    def state_dict(self) -> dict:
        """A snapshot (copies, not the live tensors) of every weight, Adam's state and the generator."""
        state = {
            "actor": self.actor.state_dict(),
            "critic": self.critic.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "sampling_rng": self.generator.get_state(),
            "updates": self.updates,
        }
        return tree_map(lambda x: x.clone() if isinstance(x, torch.Tensor) else x, state)

    def load_state_dict(self, state: dict, lr: float | None = None) -> None:
        """Continue from ``state``; ``lr``: the step size from here on (a continued run may change it)."""
        state = tree_map(lambda x: x.clone() if isinstance(x, torch.Tensor) else x, state)  # never the caller's
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.generator.set_state(state["sampling_rng"])
        self.updates = state["updates"]
        if lr is not None:
            self.set_lr(lr)
