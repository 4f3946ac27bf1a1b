"""The learner's loss and its fused update: forward, backward and Adam written out for a chain of
``nn.Linear`` layers and tanh / ReLU activations on one flattened input (the aggregation GNN).

:class:`ImitationLoss` is what the learner minimizes (the paper's MSE, or Huber; optionally of
the clipped, executed action); it gives its value for autograd's path and its value and
gradient in place for the fused one. :class:`FusedMLPUpdate` is the same Adam step as autograd's
on the same batches (same lr, betas, eps, step counts; the optimizer's own state), on buffers
allocated once per batch shape, for one learner or for S learners of the same architecture at
once (their layers as batched products: :class:`~flockrl.learn.members.MemberUpdates`).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from flockrl import kernels, rules
from flockrl.errors import check, number

#: Activations the fused path differentiates by hand: (in-place forward, backward into a buffer). Tanh's forward is
#: flockrl's C++ one where it builds (:func:`flockrl.kernels.tanh_`, within 1.5e-7 of torch's); its backward,
#: 1 - y^2 on the stored output, is the gradient of what the forward computed either way.
FUSED_ACTIVATIONS = {
    nn.Tanh: (kernels.tanh_, lambda grad, out: torch.ops.aten.tanh_backward.grad_input(grad, out, grad_input=grad)),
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
        """The loss of each member's ``prediction[s]`` (``[S, ...]``), as ``[S]``; d loss / d prediction written
        into ``gradient`` (``clipped``: a buffer of the prediction's shape)."""
        y = prediction
        if self.bounds is not None:
            y = torch.clamp(prediction, *self.bounds, out=clipped)
        e = torch.sub(y, label, out=gradient)
        rows, n = e.view(e.shape[0], -1), e[0].numel()
        if self.kind == "mse":
            value = _squares(rows)
            e.mul_(2.0 / n)
        else:
            beyond = rows.abs().sum(1)
            e.clamp_(-self.delta, self.delta)  # the Huber gradient, times n
            inside = rows.abs().sum(1)
            value = 0.5 * _squares(rows) + self.delta * (beyond - inside)
            e.div_(n)
        if self.bounds is not None:  # no gradient where the prediction is clipped
            e.mul_((prediction >= self.bounds[0]) & (prediction <= self.bounds[1]))
        return value / n


def _squares(rows: Tensor) -> Tensor:
    """Each row's sum of squares, by torch.dot: a learner alone sums its errors so (bit for bit, its golden runs)."""
    return torch.stack([torch.dot(row, row) for row in rows])


class FusedMLPUpdate:
    """Adam on the loss of Linear / activation chains, forward and backward written out, for S members at once.

    A member is one learner's chain, its optimizer and its input map; with S > 1 the members' chains have the same
    widths and activations (:class:`~flockrl.learn.members.MemberUpdates` checks it). Their layers run as batched
    products over ``[S, rows, width]`` (at S = 1 the plain products, the same sums a dispatch cheaper), the loss
    and its gradient per member, and Adam per member: torch's fused Adam on the member's slice, with its own step
    size, moments and step counts. For a run the members' parameters, gradients and moments are gathered into
    stacked ``[S, ...]`` tensors and written back at its end (at S = 1 those are views of the member's own), so the
    Adam state stays each optimizer's own: ``optimizer.state_dict()`` and the plain path see the same moments and
    step counts. Buffers are allocated once per batch shape.
    """

    def __init__(self, members: list[tuple[list[tuple[nn.Linear, type | None]], torch.optim.Adam, nn.Module | None]]):
        # each member: (each Linear with the activation after it, its optimizer, a fixed map of the inputs before
        # the chain (no parameters))
        self.members = members
        plan = members[0][0]
        self.activations = [activation for _, activation in plan]
        self.in_features, self.out_features = plan[0][0].in_features, plan[-1][0].out_features
        self._rows, self._buffers = None, {}
        self._stacked = None  # S > 1: the stacked parameters, gradients and moments, allocated once

    @classmethod
    def build(cls, policy: nn.Module, optimizer: torch.optim.Adam) -> FusedMLPUpdate | None:
        """The fused update of ``policy`` alone (one member) if all its parameters sit in one such chain, else None.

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
                    return cls([(plan, optimizer, preprocess)])
        return None

    @classmethod
    def stack(cls, updates: list[FusedMLPUpdate]) -> FusedMLPUpdate:
        """One update of the members of ``updates`` (chains of the same widths and activations), in that order."""
        return updates[0] if len(updates) == 1 else cls([member for update in updates for member in update.members])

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
        """Each member's inputs, layer outputs and their gradients for a batch of ``steps`` stored steps."""
        per_step = obs[0].numel()
        if per_step % self.in_features:
            return None
        rows, members = steps * per_step // self.in_features, len(self.members)
        if rows != self._rows:  # one batch shape at a time
            widths = [linear.out_features for linear, _ in self.members[0][0]]
            self._buffers = {
                "x": obs.new_empty(members, rows, self.in_features),
                "t": obs.new_empty(members, rows, self.out_features),
                "y": obs.new_empty(members, rows, self.out_features),  # the prediction, clipped
                "h": [obs.new_empty(members, rows, w) for w in widths],  # each layer's (activated) output
                "g": [obs.new_empty(members, rows, w) for w in widths],  # the loss's gradient there
            }
            self._rows = rows
        return self._buffers

    def forward(self, obs: Tensor) -> Tensor | None:
        """A one-member update's chain output on stored steps ``[steps, ...]``, rows flattened; None if they do not
        fit."""
        b = self._buffers_for(obs.shape[0], obs)
        if b is None:
            return None
        b["x"].copy_(obs.reshape(b["x"].shape))
        self._preprocess(b["x"])
        params = [p.unsqueeze(0) for p in self._params(self.members[0][0])]
        self._forward(b, self._layers(params, [None] * len(params)))
        return b["h"][-1][0].clone()

    def _preprocess(self, x: Tensor) -> None:
        """Each member's input map on its rows of ``x`` ``[S, rows, in]``."""
        for (_, _, preprocess), rows in zip(self.members, x):
            if preprocess is not None:
                rows.copy_(preprocess(rows))

    @staticmethod
    def _params(plan: list[tuple[nn.Linear, type | None]]) -> list[Tensor]:
        """A chain's parameters, last layer first: the order of the backward's gradients."""
        params = []
        for linear, _ in reversed(plan):
            params += [linear.weight] + ([linear.bias] if linear.bias is not None else [])
        return params

    def _layers(self, params: list[Tensor], grads: list[Tensor]) -> list[tuple]:
        """(weight, bias, their gradients) per layer, first layer first, from stacked tensors last layer first."""
        layers, at = [], 0
        for linear, _ in reversed(self.members[0][0]):
            n = 1 if linear.bias is None else 2
            bias, bias_grad = (params[at + 1], grads[at + 1]) if n == 2 else (None, None)
            layers.append((params[at], bias, grads[at], bias_grad))
            at += n
        return layers[::-1]

    def _forward(self, b: dict, layers: list[tuple]) -> None:
        h = b["x"]
        for (weight, bias, _, _), activation, out in zip(layers, self.activations, b["h"]):
            _matmul(h, weight.transpose(1, 2), out, bias)
            if activation is not None:
                FUSED_ACTIVATIONS[activation][0](out)
            h = out

    def _backward(self, b: dict, layers: list[tuple]) -> None:
        """From ``b["g"][-1]`` (d loss / d output), every parameter's gradient into ``layers``' gradients."""
        for i in reversed(range(len(layers))):
            (weight, bias, weight_grad, bias_grad), grad_out = layers[i], b["g"][i]
            if self.activations[i] is not None:
                FUSED_ACTIVATIONS[self.activations[i]][1](grad_out, b["h"][i])
            _matmul(grad_out.transpose(1, 2), b["x"] if i == 0 else b["h"][i - 1], weight_grad)
            if bias is not None:
                torch.sum(grad_out, 1, out=bias_grad)
            if i > 0:
                _matmul(grad_out, weight, b["g"][i - 1])

    @staticmethod
    def _adam_lists(plan: list[tuple[nn.Linear, type | None]], optimizer: torch.optim.Adam) -> list[list[Tensor]]:
        """A member's parameters (last layer first), their gradients, Adam's moments and step counts."""
        params = FusedMLPUpdate._params(plan)
        lists = [params, [], [], [], []]
        for p in params:
            if p.grad is None or p.grad.shape != p.shape:
                p.grad = torch.zeros_like(p)
            state = optimizer.state[p]
            if not state:  # as torch.optim.Adam(fused=True) starts its state
                state["step"] = torch.zeros((), dtype=torch.float32, device=p.device)
                state["exp_avg"] = torch.zeros_like(p, memory_format=torch.preserve_format)
                state["exp_avg_sq"] = torch.zeros_like(p, memory_format=torch.preserve_format)
            for values, item in zip(lists[1:], (p.grad, state["exp_avg"], state["exp_avg_sq"], state["step"])):
                values.append(item)
        return lists

    def _gather(self) -> tuple[list[list[list[Tensor]]], list[list[Tensor]]]:
        """Each member's Adam lists, and its parameters, gradients and moments stacked ``[S, ...]``."""
        own = [self._adam_lists(plan, optimizer) for plan, optimizer, _ in self.members]
        if len(own) == 1:
            return own, [[t.unsqueeze(0) for t in kind] for kind in own[0][:4]]
        if self._stacked is None:
            self._stacked = [[t.new_empty(len(own), *t.shape) for t in kind] for kind in own[0][:4]]
        for kind in (0, 2, 3):  # the gradients are written before they are read
            for j, stacked in enumerate(self._stacked[kind]):
                torch.stack([lists[kind][j] for lists in own], out=stacked)
        return own, self._stacked

    def _scatter(self, own: list[list[list[Tensor]]], stacked: list[list[Tensor]]) -> None:
        """The stacked tensors back into each member's own (at S = 1 they are those)."""
        if len(own) > 1:
            pairs = [(lists[kind][j], stacked[kind][j][s]) for s, lists in enumerate(own) for kind in range(4)
                     for j in range(len(lists[kind]))]  # fmt: skip
            torch._foreach_copy_([target for target, _ in pairs], [source for _, source in pairs])

    @torch.no_grad()
    def run(
        self, obs: list[Tensor], label: list[Tensor], index: Tensor, lrs: list[list[float]], loss: ImitationLoss
    ) -> Tensor:
        """One Adam step of each member per step size of its ``lrs[s]``, on its stored steps (``obs[s]``,
        ``label[s]``) ``index[s]`` taken as that many batches in a row; returns each batch's loss ``[S, updates]``."""
        members, n_updates = len(self.members), len(lrs[0])
        steps_per_batch = index.shape[1] // n_updates
        b = self._buffers_for(steps_per_batch, obs[0])
        obs = [o.reshape(o.shape[0], -1) for o in obs]
        label = [t.reshape(t.shape[0], -1) for t in label]
        x, t = b["x"].view(members, steps_per_batch, -1), b["t"].view(members, steps_per_batch, -1)
        error = b["g"][-1]
        own, stacked = self._gather()
        layers = self._layers(stacked[0], stacked[1])
        adam = [[[tensor[s] for tensor in kind] for kind in stacked] + [lists[4]] for s, lists in enumerate(own)]
        steps = [step for lists in own for step in lists[4]]
        groups = [optimizer.param_groups[0] for _, optimizer, _ in self.members]
        losses = obs[0].new_empty(members, n_updates)
        batches = index.view(members, n_updates, steps_per_batch)
        for k in range(n_updates):
            for s in range(members):
                torch.index_select(obs[s], 0, batches[s, k], out=x[s])
            self._preprocess(b["x"])
            for s in range(members):
                torch.index_select(label[s], 0, batches[s, k], out=t[s])
            self._forward(b, layers)
            losses[:, k] = loss.value_and_gradient_(b["h"][-1], b["t"], error, b["y"])
            self._backward(b, layers)
            torch._foreach_add_(steps, 1.0)
            for (params, grads, moments, squares, member_steps), group, lr in zip(adam, groups, lrs):
                (beta1, beta2), eps, maximize = group["betas"], group["eps"], group["maximize"]
                torch._fused_adam_(
                    params, grads, moments, squares, [], member_steps,
                    amsgrad=False, lr=lr[k], beta1=beta1, beta2=beta2, weight_decay=0.0, eps=eps,
                    maximize=maximize, grad_scale=None, found_inf=None,
                )  # fmt: skip
        self._scatter(own, stacked)
        return losses


def _matmul(a: Tensor, b: Tensor, out: Tensor, bias: Tensor | None = None) -> None:
    """``bias + a @ b`` per member (``[S, m, k] @ [S, k, n]``, bias ``[S, n]``) into ``out``; at S = 1 by
    torch.mm, the same sums as bmm's a dispatch cheaper."""
    if out.shape[0] == 1:
        if bias is None:
            torch.mm(a[0], b[0], out=out[0])
        else:
            torch.addmm(bias[0], a[0], b[0], out=out[0])
    elif bias is None:
        torch.bmm(a, b, out=out)
    else:
        torch.baddbmm(bias.unsqueeze(1), a, b, out=out)
