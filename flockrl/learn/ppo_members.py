"""PPO members trained together: S PPO learners of one architecture updated in one call.

Each member keeps its own actor, critic, Adam state and generator (its own minibatch order) and
learns from its own batch; what is shared is the work. Each minibatch step runs the S members'
clipped PPO losses and their gradients as one ``torch.func.vmap`` of ``torch.func.grad`` over
their stacked parameters (``torch.func.stack_module_state``), then each member clips its
gradients and takes its Adam step as it would alone.

TorchRL's ``ClipPPOLoss`` cannot run under vmap (it checks values in Python, e.g. that the
entropy is finite), so :func:`clipped_ppo_loss` writes out the same terms for the learner's
Gaussian actor and critic: the clipped objective, the critic's smooth-L1 loss, the entropy bonus
and the diagnostics (``tests/test_ppo_members.py`` holds it to ``ClipPPOLoss``).
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn

from flockrl import rules
from flockrl.errors import BadInput
from flockrl.keys import ACTION
from flockrl.learn.ppo import LOC, LOG_PROB, SCALE, VALUE, PPOLearner

HALF_LOG_2PI = 0.5 * math.log(2 * math.pi)
LEARNERS = rules.Rule(
    lambda v: isinstance(v, (list, tuple)) and len(v) > 0 and all(isinstance(x, PPOLearner) for x in v),
    "a non-empty list of PPOLearners",
)


def clipped_ppo_loss(learner: PPOLearner, actor: dict, critic: dict, frames: TensorDictBase, settings: torch.Tensor):
    """``learner``'s clipped PPO loss on ``frames`` with the actor's and critic's parameters ``actor`` and ``critic``
    (name -> tensor) and ``settings`` (log clip bounds, entropy coefficient): the total, and the terms and diagnostics
    ``ClipPPOLoss`` gives (in its order)."""
    low, high, entropy_coeff = settings
    body = learner.actor.module[0]  # the GNN and its Gaussian head: loc and scale
    with TensorDict(actor).unflatten_keys(".").to_module(body):
        out = body(frames.select(*body.in_keys))
    loc, scale = out.get(LOC), out.get(SCALE)
    log_prob = (-((frames.get(ACTION) - loc) ** 2) / (2 * scale**2) - scale.log() - HALF_LOG_2PI).sum(-1)
    log_weight = (log_prob - frames.get(LOG_PROB)).unsqueeze(-1)
    keys = learner.loss.tensor_keys
    advantage = frames.get(keys.advantage)
    clipped = log_weight.clamp(low, high)
    gain = torch.minimum(log_weight.exp() * advantage, clipped.exp() * advantage)
    entropy = (0.5 + HALF_LOG_2PI + scale.log()).sum(-1, keepdim=True)
    with TensorDict(critic).unflatten_keys(".").to_module(learner.critic):
        value = learner.critic(frames.select(*learner.critic.in_keys)).get(VALUE)
    target = frames.get(keys.value_target)
    losses = {
        "loss_objective": (-gain).mean(),
        "loss_entropy": (-entropy_coeff * entropy).mean(),
        "loss_critic": learner.loss.critic_coeff * nn.functional.smooth_l1_loss(target, value, reduction="none").mean(),
    }
    total = losses["loss_objective"] + losses["loss_critic"] + losses["loss_entropy"]
    lw, error = log_weight.detach(), (target - value).detach()
    flat = lw.squeeze(-1)
    explained = 1.0 - error.var(0, correction=0) / (target.var(0, correction=0) + torch.finfo(target.dtype).eps)
    figures = {
        "loss_objective": losses["loss_objective"].detach(),
        "clip_fraction": (clipped != log_weight).to(lw.dtype).mean(),
        "kl_approx": (-lw).mean(),
        "entropy": entropy.detach().mean(),
        "loss_entropy": losses["loss_entropy"].detach(),
        "loss_critic": losses["loss_critic"].detach(),
        "explained_variance": explained.mean(),
        "ESS": ((2 * flat.logsumexp(0) - (2 * flat).logsumexp(0)).exp() / lw.shape[0]).mean(),
        "max_ratio": lw.exp().max(),
        "mean_ratio": lw.exp().mean(),
    }
    return total, figures


def _architecture(learner: PPOLearner) -> tuple:
    """What a member's networks must share with the others': their modules' kinds and parameters' shapes."""
    nets = (learner.actor, learner.critic)
    return tuple(
        (tuple(type(m).__name__ for m in net.modules()), tuple((n, tuple(p.shape)) for n, p in net.named_parameters()))
        for net in nets
    )


#: What members share, each as (what an error calls it, its value of a learner).
SHARED = (
    ("actor's and critic's architecture (modules, parameter shapes)", _architecture),
    ("epochs", lambda m: m.epochs),
    ("minibatch_frames", lambda m: m.minibatch_frames),
)


def alike(learners: list[PPOLearner]) -> bool:
    """Whether ``learners`` can update in one :class:`PPOMemberUpdates` call: they share :data:`SHARED`."""
    return len({tuple(value(m) for _, value in SHARED) for m in learners}) == 1


class PPOMemberUpdates:
    """S PPO learners of one architecture updated in one call: the seeds of a sweep trained together.

    Each member learns from its own batch with its own actor, critic, Adam state and generator, as
    :meth:`~flockrl.learn.ppo.PPOLearner.update` would alone (the same minibatches; the same weights and Adam state
    to float rounding); each minibatch step computes every member's loss and gradient in one
    ``torch.func.vmap``. Members whose networks hold buffers (``input_norm="running"``) are updated one after
    another, with the same results.

    Args:
        learners (list of PPOLearner): the members, of the same actor and critic architecture, ``epochs`` and
            ``minibatch_frames``.

    Examples:
        >>> from flockrl import AggregationGNN, FlockingEnv, PolicyCollector, PPOLearner, PPOMemberUpdates, make_critic
        >>> from flockrl.learn.ppo import LOC
        >>> def member(seed):
        ...     gnn = AggregationGNN(K=3, out_key=LOC)
        ...     return PPOLearner(gnn, make_critic(3, 10), epochs=1, minibatch_frames=5, seed=seed)
        >>> members = [member(0), member(1)]
        >>> env = FlockingEnv(num_envs=2, n_agents=10, max_steps=5, compile=False, seed=0)
        >>> batches = [next(iter(PolicyCollector(env, m.actor, steps=5))) for m in members]
        >>> figures = PPOMemberUpdates(members).update(batches)  # each member: 2 minibatches of 5 frames
        >>> [m.updates for m in members], "loss" in figures[1]
        ([2, 2], True)
    """

    def __init__(self, learners: list[PPOLearner]):
        LEARNERS("learners", learners)
        if len({id(learner) for learner in learners}) < len(learners):
            raise BadInput("learners is not allowed: a learner appears twice in it (each member is its own learner)")
        first = learners[0]
        for i, learner in enumerate(learners[1:], 1):
            for what, value in SHARED:
                if value(learner) != value(first):
                    differs = "differs from" if what.startswith("actor") else f"is {value(learner)}, not"
                    raise BadInput(
                        f"learners[{i}] is not allowed: its {what} {differs} learners[0]'s; members share the actor's "
                        "and critic's architecture, epochs and minibatch_frames"
                    )
        self.learners = list(learners)
        self._step = torch.func.vmap(
            torch.func.grad_and_value(
                lambda actor, critic, frames, settings: clipped_ppo_loss(first, actor, critic, frames, settings),
                argnums=(0, 1),
                has_aux=True,
            )
        )
        body, loss_keys = first.actor.module[0], first.loss.tensor_keys
        # what the loss reads: the minibatches gather only these
        self._keys = {
            *body.in_keys,
            *first.critic.in_keys,
            ACTION,
            LOG_PROB,
            loss_keys.advantage,
            loss_keys.value_target,
        }
        self._batched = len(learners) > 1 and not any(
            True for learner in learners for net in (learner.actor, learner.critic) for _ in net.buffers()
        )

    def update(self, batches: list[TensorDictBase]) -> list[dict[str, float]]:
        """Each member learns from its batch, ``batches[s]`` (``[*batch, T]`` as :meth:`PPOLearner.update`'s, every
        one with as many frames); returns each one's means of the losses and diagnostics.

        Args:
            batches (list of TensorDict): one collected batch per member.
        """
        sizes = (
            [b.numel() if isinstance(b, TensorDictBase) else type(b).__name__ for b in batches]
            if isinstance(batches, (list, tuple))
            else None
        )
        if sizes is None or len(sizes) != len(self.learners) or len(set(sizes)) != 1 or isinstance(sizes[0], str):
            shown = type(batches).__name__ if sizes is None else f"{sizes} (the frames of each)"
            raise BadInput(
                f"batches={shown} is not allowed: expected a list of {len(self.learners)} collected batches, one per "
                "member, each with as many frames"
            )
        if not self._batched:
            return [learner.update(batch) for learner, batch in zip(self.learners, batches)]
        first, keys = self.learners[0], self._keys
        frames = [learner.frames(batch).select(*keys) for learner, batch in zip(self.learners, batches)]
        settings = torch.stack(  # ClipPPOLoss's clip bounds of log_weight, and the entropy's weight
            [
                torch.stack([(-m.loss.clip_epsilon).log1p(), m.loss.clip_epsilon.log1p(), m.loss.entropy_coeff])
                for m in self.learners
            ]
        ).float()
        n, size = frames[0].shape[0], first.minibatch_frames
        figures = [[] for _ in self.learners]
        for _ in range(first.epochs):
            orders = [torch.randperm(n, generator=learner.generator) for learner in self.learners]
            for start in range(0, n, size):
                minibatches = torch.stack([f[order[start : start + size]] for f, order in zip(frames, orders)])
                actors, _ = torch.func.stack_module_state([m.actor.module[0] for m in self.learners])
                critics, _ = torch.func.stack_module_state([m.critic for m in self.learners])
                (actor_grads, critic_grads), (totals, terms) = self._step(actors, critics, minibatches, settings)
                for s, learner in enumerate(self.learners):
                    for net, grads in ((learner.actor.module[0], actor_grads), (learner.critic, critic_grads)):
                        for name, p in net.named_parameters():
                            p.grad = grads[name][s]
                    figures[s].append(learner.step({k: v[s] for k, v in terms.items()}, totals[s]))
        return [learner.summary(f) for learner, f in zip(self.learners, figures)]
