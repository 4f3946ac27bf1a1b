"""Imitation learning from DAgger batches, for any env: a FIFO replay buffer, Adam and MSE.

The buffer keeps only what learning needs (the learner's inputs and the expert's label) per env
step, in a TorchRL :class:`~torchrl.data.ReplayBuffer` over a circular ``LazyTensorStorage``: the
oldest steps are overwritten first. Batches are drawn uniformly with replacement, by the learner
from its own generator, so that its state (``state_dict``) resumes a run exactly.

Two paths do the same Adam step on the same batches. The plain one runs the policy and autograd
and works for any TensorDict policy. The fused one applies where the policy is one chain of
``nn.Linear`` layers and tanh / ReLU activations on one flattened input (the aggregation GNN):
forward, backward and a fused Adam step written out on buffers allocated once, about twice as
fast for the reference protocol's batches. The first update checks the fused forward against
the policy's own output and falls back to the plain path where they differ.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import torch
from tensordict import TensorDictBase
from torch import Tensor, nn
from torchrl.data import LazyTensorStorage, ReplayBuffer

from flockrl.app import threads
from flockrl.errors import BadInput, require
from flockrl.options import LOSSES

#: Updates between two looks at the machine's load (flockrl.app.threads): about 10 ms of work.
THREAD_CHECK_EVERY = 25
#: Activations the fused path differentiates by hand: (in-place forward, backward into a buffer).
FUSED_ACTIVATIONS = {
    nn.Tanh: (Tensor.tanh_, lambda grad, out: torch.ops.aten.tanh_backward.grad_input(grad, out, grad_input=grad)),
    nn.ReLU: (
        Tensor.relu_,
        lambda grad, out: torch.ops.aten.threshold_backward.grad_input(grad, out, 0.0, grad_input=grad),
    ),
}


class ImitationLearner:
    """Fits ``policy`` (a TensorDict module ``obs_keys -> action_key``) to ``label_key``.

    Args:
        obs_keys: the keys the policy reads, stored per step (default: ``policy.in_keys``);
            ``obs_key`` names a single one.
        lr, batch_size, capacity: Adam's step size (betas 0.9, 0.999, eps 1e-8), the steps per
            batch (each with all its agents) and the buffer's size in steps.
        fused: use the fused update where it applies (see the module docstring).
        seed: the batches' random stream.
        loss: what is minimized (:class:`ImitationLoss`; the paper's: MSE).
        lr_schedule: the step size of update k (counted from 0 over the learner's life) is
            ``lr * lr_schedule(k)`` (default: ``lr``; see :func:`cosine_schedule`). k is Adam's
            own step count, so a resumed learner continues the schedule where it stood, at its
            constructor's ``lr``.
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
    ):
        if capacity < batch_size:
            raise BadInput(f"buffer capacity={capacity} is smaller than the batch of {batch_size} steps")
        if batch_size < 1:
            raise BadInput(f"batch_size={batch_size!r} is not allowed: expected >= 1 steps")
        if obs_key is not None and obs_keys is not None:
            raise BadInput(f"give obs_keys={obs_keys!r} or obs_key={obs_key!r}, not both")
        if obs_key is not None:
            obs_keys = [obs_key]
        elif obs_keys is None:
            obs_keys = list(getattr(policy, "in_keys", []))
        if not obs_keys:
            raise BadInput("the learner needs obs_keys: the policy has no in_keys to read them from")
        self.policy = policy
        self.obs_keys, self.label_key, self.action_key = list(obs_keys), label_key, action_key
        self.batch_size = batch_size
        self.loss = ImitationLoss() if loss is None else loss
        self.lr, self.lr_schedule = lr, lr_schedule
        self.optimizer = torch.optim.Adam(policy.parameters(), lr=lr, betas=(0.9, 0.999), eps=1e-8, fused=True)
        self.buffer = ReplayBuffer(storage=LazyTensorStorage(capacity, device=device))
        self.generator = torch.Generator(device=device).manual_seed(seed)
        self.device = torch.device(device)
        self._fused = FusedMLPUpdate.build(policy, self.optimizer) if fused and len(self.obs_keys) == 1 else None
        self._fused_checked = False

    @property
    def fused(self) -> bool:
        """Whether updates take the fused path (known once the first update has checked it)."""
        return self._fused is not None

    def add(self, batch: TensorDictBase, observe: bool = True) -> None:
        """Store every step of a collected batch (any batch shape): learner inputs and label.

        A policy with an ``observe(batch)`` method (the GNN's running input statistics) sees the
        new data first; ``observe=False`` refills a buffer with data it has seen (a resume)."""
        if observe and callable(getattr(self.policy, "observe", None)):
            self.policy.observe(batch)
        self.buffer.extend(batch.select(*self.obs_keys, self.label_key).reshape(-1))

    def update(self, n_updates: int) -> float:
        """``n_updates`` Adam steps on batches of ``batch_size`` steps; returns the mean loss.

        The batches' steps are drawn in one go (with replacement, as independent draws would be).
        """
        if n_updates <= 0 or len(self.buffer) == 0:
            return float("nan")
        index = torch.randint(
            0, len(self.buffer), (n_updates * self.batch_size,), generator=self.generator, device=self.device
        )
        stored = self.buffer.storage.get(slice(None))
        losses, done = [], self.updates_done
        for start in range(0, n_updates, THREAD_CHECK_EVERY):  # the load may change meanwhile
            threads.apply()
            n = min(THREAD_CHECK_EVERY, n_updates - start)
            chunk = index[start * self.batch_size : (start + n) * self.batch_size]
            lrs = [self.lr_at(done + start + k) for k in range(n)]
            if self._fused is not None and not self._fused_checked:
                self._check_fused(stored, chunk[: self.batch_size])
            if self._fused is not None:
                obs, label = stored.get(self.obs_keys[0]), stored.get(self.label_key)
                losses.append(self._fused.run(obs, label, chunk, lrs, self.loss))
            else:
                losses.append(self._plain(stored, chunk, lrs))
        self._set_lr(self.lr_at(done + n_updates))  # what the optimizer's next step would use
        threads.apply()  # for what comes next: the next round's collection
        return float(torch.cat(losses).sum()) / n_updates

    @property
    def updates_done(self) -> int:
        """Adam steps taken so far (its step count: restored with the optimizer's state)."""
        state = self.optimizer.state.get(self.optimizer.param_groups[0]["params"][0], {})
        return int(state["step"]) if "step" in state else 0

    def lr_at(self, k: int) -> float:
        """The step size of update ``k``."""
        return self.lr if self.lr_schedule is None else self.lr * float(self.lr_schedule(k))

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
        self.optimizer.load_state_dict(state["optimizer"])
        self.generator.set_state(state["sampling_rng"])
        self._set_lr(self.lr_at(self.updates_done))


def cosine_schedule(total_updates: int, final_fraction: float = 0.0) -> Callable[[int], float]:
    """An ``lr_schedule``: from 1 at update 0 down a half cosine to ``final_fraction`` at update
    ``total_updates - 1``, and ``final_fraction`` after."""
    require(isinstance(total_updates, int) and total_updates >= 1, "total_updates", total_updates, "an integer >= 1")
    require(0.0 <= final_fraction <= 1.0, "final_fraction", final_fraction, "a number in [0, 1]")
    last = max(total_updates - 1, 1)

    def factor(k: int) -> float:
        return final_fraction + (1.0 - final_fraction) * 0.5 * (1.0 + math.cos(math.pi * min(k, last) / last))

    return factor


class ImitationLoss:
    """The mean over every action component of ``mse`` (e^2) or ``huber`` (e^2 / 2 within
    ``delta``, ``delta * (|e| - delta / 2)`` beyond: torch's ``huber_loss``) of e = y - label.

    y is the prediction, or with ``bounds=(low, high)`` the prediction clipped to them: the action
    the env executes, so that a prediction beyond a saturated label costs nothing (the global
    expert's labels often sit at u_max) and the gradient there is zero, as autograd's through
    ``clamp``.
    """

    def __init__(self, kind: str = "mse", delta: float = 1.0, bounds: tuple[float, float] | None = None):
        require(kind in LOSSES, "loss", kind, f"one of {LOSSES}")
        require(isinstance(delta, (int, float)) and math.isfinite(delta) and delta > 0, "delta", delta, "a number > 0")
        self.kind, self.delta, self.bounds = kind, float(delta), bounds

    def __call__(self, prediction: Tensor, label: Tensor) -> Tensor:
        if self.bounds is not None:
            prediction = prediction.clamp(*self.bounds)
        if self.kind == "huber":
            return nn.functional.huber_loss(prediction, label, delta=self.delta)
        return nn.functional.mse_loss(prediction, label)

    def value_and_gradient_(self, prediction: Tensor, label: Tensor, gradient: Tensor, clipped: Tensor) -> Tensor:
        """The loss of ``prediction``; d loss / d prediction written into ``gradient``
        (``clipped``: a buffer of the prediction's shape)."""
        y = prediction
        if self.bounds is not None:
            y = torch.clamp(prediction, *self.bounds, out=clipped)
        e = torch.sub(y, label, out=gradient)
        if self.kind == "mse":
            value = torch.dot(e.view(-1), e.view(-1))
            e.mul_(2.0 / e.numel())
        else:
            beyond = e.abs().sum()
            e.clamp_(-self.delta, self.delta)  # the Huber gradient, times numel
            inside = e.abs().sum()
            value = 0.5 * torch.dot(e.view(-1), e.view(-1)) + self.delta * (beyond - inside)
            e.div_(e.numel())
        if self.bounds is not None:  # no gradient where the prediction is clipped
            e.mul_((prediction >= self.bounds[0]) & (prediction <= self.bounds[1]))
        return value / e.numel()


class FusedMLPUpdate:
    """Adam on the MSE of a Linear / activation chain, forward and backward written out.

    Buffers are allocated once per batch shape; the Adam state is the optimizer's own, so
    ``optimizer.state_dict()`` and the plain path see the same moments and step counts.
    """

    def __init__(
        self, plan: list[tuple[nn.Linear, type | None]], optimizer: torch.optim.Adam, preprocess: nn.Module | None
    ):
        self.plan, self.optimizer = plan, optimizer  # each Linear with the activation after it
        self.preprocess = preprocess  # a fixed map of the inputs before the chain (no parameters)
        self.in_features, self.out_features = plan[0][0].in_features, plan[-1][0].out_features
        self._rows, self._buffers = None, {}

    @classmethod
    def build(cls, policy: nn.Module, optimizer: torch.optim.Adam) -> FusedMLPUpdate | None:
        """The fused update of ``policy`` if all its parameters sit in one such chain, else None.

        A parameter-free ``policy.preprocess`` module (the GNN's input normalization) is applied to
        the inputs first; the first update's check confirms that this is the policy's forward."""
        groups = optimizer.param_groups
        if len(groups) != 1 or groups[0]["amsgrad"] or groups[0]["weight_decay"] or not groups[0]["fused"]:
            return None
        preprocess = getattr(policy, "preprocess", None)
        if not isinstance(preprocess, nn.Module) or isinstance(preprocess, nn.Identity):
            preprocess = None
        params = {id(p) for p in policy.parameters()}  # all in the chain, so none in preprocess
        for module in policy.modules():
            if params and {id(p) for p in module.parameters()} == params:
                layers = [module] if isinstance(module, nn.Linear) else list(module.children())
                plan = cls._plan(layers) if isinstance(module, (nn.Linear, nn.Sequential)) else None
                if plan is not None:
                    return cls(plan, optimizer, preprocess)
        return None

    @staticmethod
    def _plan(layers: list[nn.Module]) -> list[tuple[nn.Linear, type | None]] | None:
        """Linear layers, each followed by at most one supported activation, widths matching."""
        plan = []
        for layer in layers:
            if isinstance(layer, nn.Linear) and (not plan or plan[-1][0].out_features == layer.in_features):
                plan.append((layer, None))
            elif type(layer) in FUSED_ACTIVATIONS and plan and plan[-1][1] is None:
                plan[-1] = (plan[-1][0], type(layer))
            else:
                return None
        return plan or None

    def _buffers_for(self, steps: int, obs: Tensor) -> dict | None:
        """Inputs, layer outputs and their gradients for a batch of ``steps`` stored steps."""
        per_step = obs[0].numel()
        if per_step % self.in_features:
            return None
        rows = steps * per_step // self.in_features
        if rows != self._rows:  # one batch shape at a time
            widths = [linear.out_features for linear, _ in self.plan]
            self._buffers = {
                "x": obs.new_empty(rows, self.in_features),
                "t": obs.new_empty(rows, self.out_features),
                "y": obs.new_empty(rows, self.out_features),  # the prediction, clipped
                "h": [obs.new_empty(rows, w) for w in widths],  # each layer's (activated) output
                "g": [obs.new_empty(rows, w) for w in widths],  # the loss's gradient there
            }
            self._rows = rows
        return self._buffers

    def forward(self, obs: Tensor) -> Tensor | None:
        """The chain's output on stored steps ``[steps, ...]``, rows flattened; None if they do not fit."""
        b = self._buffers_for(obs.shape[0], obs)
        if b is None:
            return None
        b["x"].copy_(obs.reshape(b["x"].shape))
        self._preprocess(b["x"])
        self._forward(b)
        return b["h"][-1].clone()

    def _preprocess(self, x: Tensor) -> None:
        if self.preprocess is not None:
            x.copy_(self.preprocess(x))

    def _forward(self, b: dict) -> None:
        h = b["x"]
        for (linear, activation), out in zip(self.plan, b["h"]):
            if linear.bias is None:
                torch.mm(h, linear.weight.t(), out=out)
            else:
                torch.addmm(linear.bias, h, linear.weight.t(), out=out)
            if activation is not None:
                FUSED_ACTIVATIONS[activation][0](out)
            h = out

    def _backward(self, b: dict, grads: list[Tensor]) -> None:
        """From ``b["g"][-1]`` (d loss / d output), every parameter's gradient, last layer first."""
        g = iter(grads)
        for i in reversed(range(len(self.plan))):
            (linear, activation), grad_out = self.plan[i], b["g"][i]
            if activation is not None:
                FUSED_ACTIVATIONS[activation][1](grad_out, b["h"][i])
            torch.mm(grad_out.t(), b["x"] if i == 0 else b["h"][i - 1], out=next(g))
            if linear.bias is not None:
                torch.sum(grad_out, 0, out=next(g))
            if i > 0:
                torch.mm(grad_out, linear.weight, out=b["g"][i - 1])

    def _adam_lists(self) -> list[list[Tensor]]:
        """Parameters (last layer first), their gradients, Adam's moments and step counts."""
        params = []
        for linear, _ in reversed(self.plan):
            params += [linear.weight] + ([linear.bias] if linear.bias is not None else [])
        lists = [params, [], [], [], []]
        for p in params:
            if p.grad is None or p.grad.shape != p.shape:
                p.grad = torch.zeros_like(p)
            state = self.optimizer.state[p]
            if not state:  # as torch.optim.Adam(fused=True) starts its state
                state["step"] = torch.zeros((), dtype=torch.float32, device=p.device)
                state["exp_avg"] = torch.zeros_like(p, memory_format=torch.preserve_format)
                state["exp_avg_sq"] = torch.zeros_like(p, memory_format=torch.preserve_format)
            for values, item in zip(lists[1:], (p.grad, state["exp_avg"], state["exp_avg_sq"], state["step"])):
                values.append(item)
        return lists

    @torch.no_grad()
    def run(self, obs: Tensor, label: Tensor, index: Tensor, lrs: list[float], loss: ImitationLoss) -> Tensor:
        """One Adam step per step size of ``lrs``, on the stored steps ``index`` taken as that many
        batches in a row; returns each batch's loss."""
        n_updates = len(lrs)
        steps_per_batch = index.numel() // n_updates
        b = self._buffers_for(steps_per_batch, obs)
        obs, label = obs.reshape(obs.shape[0], -1), label.reshape(label.shape[0], -1)
        x, t = b["x"].view(steps_per_batch, -1), b["t"].view(steps_per_batch, -1)
        error = b["g"][-1]
        params, grads, moments, squares, steps = self._adam_lists()
        group = self.optimizer.param_groups[0]
        (beta1, beta2), eps, maximize = group["betas"], group["eps"], group["maximize"]
        losses = obs.new_empty(n_updates)
        for k, (batch, lr) in enumerate(zip(index.view(n_updates, steps_per_batch), lrs)):
            torch.index_select(obs, 0, batch, out=x)
            self._preprocess(b["x"])
            torch.index_select(label, 0, batch, out=t)
            self._forward(b)
            losses[k] = loss.value_and_gradient_(b["h"][-1], b["t"], error, b["y"])
            self._backward(b, grads)
            torch._foreach_add_(steps, 1.0)
            torch._fused_adam_(
                params, grads, moments, squares, [], steps,
                amsgrad=False, lr=lr, beta1=beta1, beta2=beta2, weight_decay=0.0, eps=eps,
                maximize=maximize, grad_scale=None, found_inf=None,
            )  # fmt: skip
        return losses
