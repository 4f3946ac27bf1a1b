"""Imitation learning from DAgger batches, for any env: a FIFO replay buffer, Adam and MSE.

The buffer keeps only what learning needs (the learner's inputs and the expert's label) per env
step, in a TorchRL :class:`~torchrl.data.ReplayBuffer` over a circular ``LazyTensorStorage``: the
oldest steps are overwritten first. Batches are drawn uniformly with replacement, by the learner
from its own generator, so that its state (``state_dict``) resumes a run exactly.

Two paths do the same Adam step on the same batches. The plain one runs the policy and autograd
and works for any TensorDict policy. The fused one applies where the policy is one chain of
``nn.Linear`` layers and tanh / ReLU activations on one flattened input (the aggregation GNN):
forward, backward and a fused Adam step written out on buffers allocated once, about twice as
fast (:mod:`flockrl.learn.imitation_loss`). The first update checks the fused forward against the
policy's own output and falls back to the plain path where they differ.

:func:`update_together` is the update loop of one learner or of several at once
(:class:`~flockrl.learn.members.MemberUpdates`: the seeds of a sweep), each making the updates it
would make alone.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import torch
from tensordict import TensorDictBase
from torch import Tensor, nn
from torchrl.data import LazyTensorStorage, ReplayBuffer

from flockrl import rules
from flockrl.errors import BadInput, check, number
from flockrl.learn.imitation_loss import FusedMLPUpdate, ImitationLoss
from flockrl.sim import devices

#: Updates between two calls of the learner's hook (the apps look at the machine's load there).
HOOK_EVERY = 25
TRAINABLE = "a torch module with parameters to fit (an expert has none)"
LOSS_ARGUMENT = "a flockrl.learn.imitation_loss.ImitationLoss, e.g. ImitationLoss('huber', delta=1.0)"


def non_finite(steps: TensorDictBase):
    """The first key of ``steps`` that holds a non-finite value (None: every value is finite)."""
    for key in steps.keys(True, True):
        value = steps.get(key)
        if value.is_floating_point() and not torch.isfinite(value).all():
            return key
    return None


class ImitationLearner:
    """DAgger's learner: fits ``policy``'s action to the expert's label by Adam on a FIFO replay buffer.

    :meth:`add` stores a collected batch's steps, :meth:`update` makes Adam steps on batches drawn from them; the
    learner's ``state_dict`` (buffer, optimizer, generator) resumes a run exactly.

    Args:
        policy (nn.Module): a TensorDict module ``obs_keys -> action_key`` with parameters to fit.

    Keyword Args:
        label_key (NestedKey): the expert's action in a collected batch, what the policy is fitted to.
        action_key (NestedKey): where the policy writes its prediction, one of its ``out_keys``.
        obs_keys (sequence of NestedKey, optional): the keys the policy reads, stored per step. Defaults to ``None``:
            ``policy.in_keys``.
        obs_key (NestedKey, optional): a single one, in place of ``obs_keys``. Defaults to ``None``.
        lr (float, optional): Adam's step size (betas 0.9, 0.999, eps 1e-8). Defaults to ``5e-5``, the paper's.
        batch_size (int, optional): the steps per update, each with all its agents. Defaults to ``20``.
        capacity (int, optional): the buffer's size in steps; the oldest are overwritten first. Defaults to
            ``10_000``.
        device (str or torch.device, optional): where the buffer and the updates live. Defaults to ``"cpu"``.
        seed (int, optional): the batches' random stream. Defaults to ``0``.
        fused (bool, optional): use the fused update where it applies (see the module docstring). Defaults to
            ``True``.
        loss (ImitationLoss, optional): what is minimized
            (:class:`~flockrl.learn.imitation_loss.ImitationLoss`). Defaults to ``None``: the paper's MSE.
        lr_schedule (callable, optional): the step size of update k (counted from 0 over the learner's life) is
            ``lr * lr_schedule(k)`` (see :func:`cosine_schedule`). k is Adam's own step count, so a resumed learner
            continues the schedule where it stood, at its constructor's ``lr``. Defaults to ``None``: ``lr``.
        hook (callable, optional): called every :data:`HOOK_EVERY` updates and after the last (flockrl's apps set
            torch's thread count there: the machine's load may change while it updates). Defaults to ``None``.

    Examples:
        >>> from flockrl import AggregationGNN, FlockingEnv, GlobalExpert, ImitationLearner
        >>> policy = AggregationGNN(K=3)
        >>> env = FlockingEnv(num_envs=2, n_agents=10, aggregation=policy.aggregation, compile=False, seed=0)
        >>> label, action = ("privileged", "expert_action"), ("agents", "action")
        >>> learner = ImitationLearner(policy, label_key=label, action_key=action, batch_size=4)
        >>> learner.add(env.rollout(5, GlobalExpert()))  # 10 steps: the histories and the expert's labels
        >>> loss = learner.update(3)  # three Adam steps on batches of 4 steps, drawn with replacement
        >>> learner.updates_done
        3
    """

    def __init__(
        self,
        policy: nn.Module,
        *,
        label_key,
        action_key,
        obs_keys: Sequence | None = None,
        obs_key=None,
        lr: float = 5e-5,
        batch_size: int = 20,
        capacity: int = 10_000,
        device="cpu",
        seed: int = 0,
        fused: bool = True,
        loss: ImitationLoss | None = None,
        lr_schedule: Callable[[int], float] | None = None,
        hook: Callable[[], object] | None = None,
    ):
        fits = rules.instance(nn.Module, "a torch module")
        check(
            "",
            [
                (rules.Rule(lambda m: fits.ok(m) and any(True for _ in m.parameters()), TRAINABLE), "policy", policy),
                (rules.KEY, "label_key", label_key),
                (rules.KEY, "action_key", action_key),
                (rules.KEYS.or_none("the policy's in_keys"), "obs_keys", obs_keys),
                (rules.KEY.or_none("obs_keys"), "obs_key", obs_key),
                (rules.LR, "lr", lr),  # the rules of trainer.lr, batch_size and buffer_capacity
                (rules.counted("steps per update"), "batch_size", batch_size),
                (rules.counted("steps"), "capacity", capacity),
                (rules.RANDOM_SEED, "seed", seed),
                (rules.FLAG, "fused", fused),
                (rules.instance(ImitationLoss, LOSS_ARGUMENT).or_none("the MSE"), "loss", loss),
                (rules.CALLABLE.or_none("a constant lr"), "lr_schedule", lr_schedule),
                (rules.CALLABLE.or_none("nothing is called"), "hook", hook),
            ],
        )
        rules.at_most(capacity, "capacity")("batch_size", batch_size)
        device = devices.device(device)
        if obs_key is not None and obs_keys is not None:
            raise BadInput(f"give obs_keys={obs_keys!r} or obs_key={obs_key!r}, not both")
        if obs_key is not None:
            obs_keys = [obs_key]
        elif obs_keys is None:
            obs_keys = list(getattr(policy, "in_keys", []))
        if not obs_keys:
            raise BadInput("the learner needs obs_keys: the policy has no in_keys to read them from")
        reads, writes = list(getattr(policy, "in_keys", []) or []), list(getattr(policy, "out_keys", []) or [])
        missing = [key for key in reads if key not in list(obs_keys)]
        if missing:  # the policy would not find them in a stored step
            given = f"obs_key={obs_key!r}" if obs_key is not None else f"obs_keys={list(obs_keys)!r}"
            raise BadInput(f"{given} is not allowed: it lacks the policy's in_keys {missing}")
        if writes and action_key not in writes:  # the loss would find no prediction
            raise BadInput(f"action_key={action_key!r} is not allowed: expected one of the policy's out_keys {writes}")
        self.policy = policy
        self.obs_keys, self.label_key, self.action_key = list(obs_keys), label_key, action_key
        self.batch_size = batch_size
        self.loss = ImitationLoss() if loss is None else loss
        self.lr, self.lr_schedule = lr, lr_schedule
        self.hook = hook
        self.optimizer = torch.optim.Adam(policy.parameters(), lr=lr, betas=(0.9, 0.999), eps=1e-8, fused=True)
        self.buffer = ReplayBuffer(storage=LazyTensorStorage(capacity, device=device))
        self.generator = torch.Generator(device=device).manual_seed(seed)
        self.device = torch.device(device)
        self._fused = FusedMLPUpdate.build(policy, self.optimizer) if fused and len(self.obs_keys) == 1 else None
        self._fused_checked = False
        self._shapes = None  # what one stored step holds, per key: fixed by the first batch

    @property
    def fused(self) -> bool:
        """Whether updates take the fused path (known once the first update has checked it)."""
        return self._fused is not None

    def add(self, batch: TensorDictBase, observe: bool = True) -> None:
        """Store every step of a collected batch (any batch shape): learner inputs and label.

        A policy with an ``observe(batch)`` method (the GNN's running input statistics) sees the
        new data first; ``observe=False`` refills a buffer with data it has seen (a resume)."""
        rules.FLAG("observe", observe)
        keys = [*self.obs_keys, self.label_key]
        if not isinstance(batch, TensorDictBase) or batch.numel() == 0:
            raise BadInput(f"batch={type(batch).__name__} is not allowed: expected a non-empty TensorDict of steps")
        held = batch.keys(True)
        missing = [f"obs_keys={key!r}" for key in self.obs_keys if key not in held]
        missing += [f"label_key={self.label_key!r}"] if self.label_key not in held else []
        if missing:
            raise BadInput(f"batch is not allowed: it has no {', '.join(missing)} (the learner stores those keys)")
        steps = batch.select(*keys)
        bad = non_finite(steps)
        if bad is not None:
            raise BadInput(
                f"batch is not allowed: its {bad!r} holds non-finite values (nothing non-finite may enter "
                "the replay buffer: it would turn every weight to NaN)"
            )
        flat = steps.reshape(-1)
        shapes = {key: tuple(flat.get(key).shape[1:]) for key in keys}
        if self._shapes is not None and shapes != self._shapes:  # the buffer holds one shape of step
            raise BadInput(f"batch is not allowed: its steps are {shapes}, the replay buffer's {self._shapes}")
        self._shapes = shapes
        if observe and callable(getattr(self.policy, "observe", None)):
            self.policy.observe(batch)
        self.buffer.extend(flat)

    def update(self, n_updates: int) -> float:
        """``n_updates`` Adam steps on batches of ``batch_size`` steps; returns the mean loss.

        The batches' steps are drawn in one go (with replacement, as independent draws would be).
        """
        rules.COUNT("n_updates", n_updates)
        return update_together([self], n_updates, self._fused)[0]

    def _draw(self, n_updates: int) -> Tensor:
        """The stored steps of ``n_updates`` batches in a row, from the learner's generator."""
        return torch.randint(
            0, len(self.buffer), (n_updates * self.batch_size,), generator=self.generator, device=self.device
        )

    def _own(self, stored: TensorDictBase, index: Tensor, lrs: list[float]) -> Tensor:
        """Adam steps on the stored steps ``index`` by the learner's own path, fused or plain; their losses."""
        if self._fused is None:
            return self._plain(stored, index, lrs)
        obs, label = stored.get(self.obs_keys[0]), stored.get(self.label_key)
        return self._fused.run([obs], [label], index[None], [lrs], self.loss)[0]

    @property
    def updates_done(self) -> int:
        """Adam steps taken so far (its step count: restored with the optimizer's state)."""
        state = self.optimizer.state.get(self.optimizer.param_groups[0]["params"][0], {})
        return int(state["step"]) if "step" in state else 0

    def lr_at(self, k: int) -> float:
        """The step size of update ``k``."""
        if self.lr_schedule is None:
            return self.lr
        factor = self.lr_schedule(k)
        try:
            factor = float(factor)
        except (TypeError, ValueError):
            pass
        if not number(factor, 0.0, 1.0 / self.lr):
            raise BadInput(
                f"lr_schedule={self.lr_schedule!r} is not allowed: at update {k} it gives {factor!r}; expected a "
                f"factor in [0, 1 / lr] (the step size lr * factor is Adam's, in (0, 1])"
            )
        return self.lr * factor

    def _set_lr(self, lr: float) -> None:
        for group in self.optimizer.param_groups:
            group["lr"] = lr

    def _plain(self, stored: TensorDictBase, index: Tensor, lrs: list[float]) -> Tensor:
        n_updates = len(lrs)
        draws = stored[index].reshape(n_updates, self.batch_size)
        losses = torch.zeros(n_updates, device=self.device)
        self.policy.train()
        for k, lr in enumerate(lrs):
            sample = draws[k]
            prediction = self.policy(sample.select(*self.obs_keys)).get(self.action_key)
            loss = self.loss(prediction, sample.get(self.label_key))
            self.optimizer.zero_grad(set_to_none=True)
            loss.backward()
            self._set_lr(lr)
            self.optimizer.step()
            losses[k] = loss.detach()
        return losses

    def _check_fused(self, stored: TensorDictBase, index: Tensor) -> None:
        """The fused path only where its forward is the policy's (same values, same shape)."""
        sample = stored[index]
        with torch.no_grad():
            self.policy.train()
            expected = self.policy(sample.select(*self.obs_keys)).get(self.action_key)
            label = sample.get(self.label_key)
            got = self._fused.forward(sample.get(self.obs_keys[0]))
        if not (
            expected.shape == label.shape
            and got is not None
            and got.numel() == expected.numel()
            and torch.allclose(got.reshape(expected.shape), expected, rtol=1e-4, atol=1e-5)
        ):
            self._fused = None
        self._fused_checked = True

    def state_dict(self) -> dict:
        """Adam's state and the batches' random stream: with the buffer's content, an exact resume."""
        return {"optimizer": self.optimizer.state_dict(), "sampling_rng": self.generator.get_state()}

    def load_state_dict(self, state: dict) -> None:
        """Adam's moments and step count and the batches' stream; the step size stays this
        learner's (its ``lr`` and schedule at the restored step count), not the saved one's."""
        shape = rules.Rule(lambda v: isinstance(v, dict) and {"optimizer", "sampling_rng"} <= set(v), "a state_dict()")
        shape("state", state)
        self.optimizer.load_state_dict(state["optimizer"])
        self.generator.set_state(state["sampling_rng"])
        self._set_lr(self.lr_at(self.updates_done))


def update_together(learners: list[ImitationLearner], n_updates: int, together: FusedMLPUpdate | None) -> list[float]:
    """``n_updates`` Adam steps of each learner, each on batches from its own generator; their mean losses.

    ``together`` is the fused update of all ``learners`` (their chains stacked); where one learner does not take the
    fused path, each takes its own (the same results). Each distinct hook is called every :data:`HOOK_EVERY`
    updates and after the last.
    """
    for i, learner in enumerate(learners):
        if len(learner.buffer) == 0:
            whose = f" of learners[{i}]" if len(learners) > 1 else ""
            raise BadInput(
                f"update(n_updates={n_updates}) is not allowed before add(): the replay buffer{whose} is empty"
            )
    indices = [learner._draw(n_updates) for learner in learners]
    stored = [learner.buffer.storage.get(slice(None)) for learner in learners]
    done = [learner.updates_done for learner in learners]
    hooks = list({id(learner.hook): learner.hook for learner in learners if learner.hook is not None}.values())
    losses = []
    for start in range(0, n_updates, HOOK_EVERY):
        for hook in hooks:
            hook()
        n = min(HOOK_EVERY, n_updates - start)
        chunks = [index[start * m.batch_size : (start + n) * m.batch_size] for index, m in zip(indices, learners)]
        lrs = [[learner.lr_at(d + start + k) for k in range(n)] for learner, d in zip(learners, done)]
        for learner, steps, chunk in zip(learners, stored, chunks):
            if learner._fused is not None and not learner._fused_checked:
                learner._check_fused(steps, chunk[: learner.batch_size])
        if together is not None and all(learner.fused for learner in learners):
            obs = [steps.get(learner.obs_keys[0]) for learner, steps in zip(learners, stored)]
            labels = [steps.get(learner.label_key) for learner, steps in zip(learners, stored)]
            losses.append(together.run(obs, labels, torch.stack(chunks), lrs, learners[0].loss))
        else:
            losses.append(torch.stack([m._own(*args) for m, *args in zip(learners, stored, chunks, lrs)]))
    for learner, d in zip(learners, done):
        learner._set_lr(learner.lr_at(d + n_updates))  # what the optimizer's next step would use
    for hook in hooks:  # for what comes next: the next round's collection
        hook()
    return [float(member.sum()) / n_updates for member in torch.cat(losses, 1)]


def cosine_schedule(total_updates: int, final_fraction: float = 0.0) -> Callable[[int], float]:
    """An ``lr_schedule``: from 1 at update 0 down a half cosine to ``final_fraction`` at update
    ``total_updates - 1``, and ``final_fraction`` after (trainer.lr_final / trainer.lr)."""
    check(
        "",
        [
            (rules.COUNT, "total_updates", total_updates),
            (rules.final_lr(1.0, "1 (of lr)"), "final_fraction", final_fraction),
        ],
    )
    last = max(total_updates - 1, 1)

    def factor(k: int) -> float:
        return final_fraction + (1.0 - final_fraction) * 0.5 * (1.0 + math.cos(math.pi * min(k, last) / last))

    return factor
