"""The learner's loss and its fused update: forward, backward and Adam written out for a chain of
``nn.Linear`` layers and tanh / ReLU activations on one flattened input (the aggregation GNN).

:class:`ImitationLoss` is what the learner minimizes (the paper's MSE, or Huber; optionally of
the clipped, executed action); it gives its value for autograd's path and its value and
gradient in place for the fused one. :class:`FusedMLPUpdate` is the same Adam step as autograd's
on the same batches (same lr, betas, eps, step counts; the optimizer's own state), on buffers
allocated once per batch shape.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from flockrl import rules
from flockrl.errors import check, number

#: Activations the fused path differentiates by hand: (in-place forward, backward into a buffer).
FUSED_ACTIVATIONS = {
    nn.Tanh: (Tensor.tanh_, lambda grad, out: torch.ops.aten.tanh_backward.grad_input(grad, out, grad_input=grad)),
    nn.ReLU: (
        Tensor.relu_,
        lambda grad, out: torch.ops.aten.threshold_backward.grad_input(grad, out, 0.0, grad_input=grad),
    ),
}


class ImitationLoss:
    """The mean over every action component of ``mse`` (e^2) or ``huber`` (e^2 / 2 within
    ``delta``, ``delta * (|e| - delta / 2)`` beyond: torch's ``huber_loss``) of e = y - label.

    y is the prediction, or with ``bounds=(low, high)`` the prediction clipped to them: the action
    the env executes, so that a prediction beyond a saturated label costs nothing (the global
    expert's labels often sit at u_max) and the gradient there is zero, as autograd's through
    ``clamp``.
    """

    def __init__(self, kind: str = "mse", delta: float = 1.0, bounds: tuple[float, float] | None = None):
        # the rules of trainer.loss and trainer.huber_delta; bounds: the clipped action's (trainer.clip_prediction)
        check("", [(rules.LOSS, "kind", kind), (rules.HUBER_DELTA, "delta", delta)])
        ordered = rules.Rule(
            lambda b: len(b) == 2 and all(number(x, -math.inf) for x in b) and b[0] < b[1],
            "(low, high), finite, low < high",
        )
        ordered.or_none("unclipped")("bounds", bounds)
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
