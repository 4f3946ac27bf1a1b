"""The delayed aggregation GNN: one MLP, shared by every agent, on its aggregation sequence z_i.

The graph part of the GNN (the K - 1 neighbour exchanges) is the env's causal history
(``("agents", "history")``, ``[..., N, K, 6]``); what is learned is the per-agent map
u_i = pi(z_i), applied to every agent at once.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn
from torchrl.modules import MLP

from flockrl import rules
from flockrl.errors import BadInput, check
from flockrl.keys import ACTION, HISTORY, N_FEATURES, Aggregation
from flockrl.options import ACTIVATIONS

#: The activation modules, in the order of flockrl.options.ACTIVATIONS.
ACTIVATION_CLASSES = dict(zip(ACTIVATIONS, (nn.Tanh, nn.ReLU, nn.ELU, nn.GELU, nn.SiLU), strict=True))


class RunningNorm(nn.Module):
    """Standardizes each input by the mean and std of every input it has observed.

    The statistics are buffers (they travel in the state_dict, so checkpoints, evaluation and the
    agent-by-agent runtime apply exactly the same map); :meth:`observe` merges a batch of inputs
    into them (Chan et al.'s parallel update), :meth:`forward` does not change them.
    """

    def __init__(self, n_inputs: int, eps: float = 1e-6):
        super().__init__()
        self.eps = eps
        self.register_buffer("count", torch.zeros((), dtype=torch.float64))
        self.register_buffer("mean", torch.zeros(n_inputs, dtype=torch.float64))
        self.register_buffer("m2", torch.zeros(n_inputs, dtype=torch.float64))

    @torch.no_grad()
    def observe(self, inputs: torch.Tensor) -> None:
        x = inputs.reshape(-1, self.mean.numel()).to(torch.float64)
        n, mean = x.shape[0], x.mean(0)
        if n == 0:
            return
        total = self.count + n
        delta = mean - self.mean
        self.m2 += ((x - mean) ** 2).sum(0) + delta**2 * self.count * n / total
        self.mean += delta * n / total
        self.count.copy_(total)

    def forward(self, inputs: torch.Tensor) -> torch.Tensor:
        if self.count == 0:
            return inputs
        std = (self.m2 / self.count + self.eps).sqrt()
        return (inputs - self.mean.to(inputs.dtype)) / std.to(inputs.dtype)


class SymLog(nn.Module):
    """sign(x) log(1 + |x|): the features' 1/r^3 and 1/r^2 terms span orders of magnitude."""

    def forward(self, inputs: torch.Tensor) -> torch.Tensor:
        return torch.sign(inputs) * torch.log1p(inputs.abs())


class AggregationGNN(TensorDictModuleBase):
    """The paper's aggregation GNN: one MLP, shared by every agent, of its own aggregation history z_i.

    Reads ``("agents", "history")`` ``[..., N, K, 6]`` and writes ``("agents", "action")`` ``[..., N, 2]``; an agent's
    action depends on what its K - 1 neighbour exchanges brought it, nothing else.

    Args:
        K (int, optional): the slots of the aggregation sequence it expects (K - 1 neighbour exchanges).
            Defaults to ``3``.
        hidden (sequence of int, optional): the widths of the hidden layers. Defaults to ``(32, 32)``, the paper's.
        activation (str, optional): one of :data:`flockrl.options.ACTIVATIONS`. Defaults to ``"tanh"``, the paper's.
        shift (str, optional): the graph shift operator the env builds its history with, ``"mean"`` or ``"sum"``.
            Defaults to ``"mean"``.
        input_norm (str, optional): what is done to z_i before the MLP: ``"none"`` (the paper's), ``"running"``
            standardizes each input with the statistics of the training data (:class:`RunningNorm`, fed by
            :meth:`observe`), ``"symlog"`` compresses it (:class:`SymLog`). Defaults to ``"none"``.
        n_actions (int, optional): the action's size per agent. Defaults to ``2``.
        in_key (NestedKey, optional): what it reads. Defaults to ``("agents", "history")``.
        out_key (NestedKey, optional): what it writes. Defaults to ``("agents", "action")``.

    Examples:
        >>> from flockrl import AggregationGNN, FlockingEnv
        >>> policy = AggregationGNN(K=3, hidden=[32, 32], activation="tanh")
        >>> env = FlockingEnv(num_envs=2, n_agents=10, aggregation=policy.aggregation, compile=False, seed=0)
        >>> env.rollout(5, policy)["agents", "action"].shape
        torch.Size([2, 5, 10, 2])
    """

    def __init__(
        self,
        K: int = 3,
        hidden: Sequence[int] = (32, 32),
        activation: str = "tanh",
        shift: str = "mean",
        input_norm: str = "none",
        n_actions: int = 2,
        in_key=HISTORY,
        out_key=ACTION,
    ):
        super().__init__()
        check(
            "",
            [
                (rules.K, "K", K),
                (rules.HIDDEN, "hidden", hidden),
                (rules.ACTIVATION, "activation", activation),
                (rules.SHIFT, "shift", shift),
                (rules.INPUT_NORM, "input_norm", input_norm),
                (rules.COUNT, "n_actions", n_actions),
                (rules.KEY, "in_key", in_key),
                (rules.KEY, "out_key", out_key),
            ],
        )
        self.aggregation = Aggregation(K=K, shift=shift)
        self.hidden, self.activation, self.input_norm = list(hidden), activation, input_norm
        self.in_keys, self.out_keys = [in_key], [out_key]
        n_inputs = K * N_FEATURES
        self.preprocess = {"none": nn.Identity, "running": lambda: RunningNorm(n_inputs), "symlog": SymLog}[
            input_norm
        ]()
        self.mlp = MLP(
            in_features=n_inputs,
            out_features=n_actions,
            num_cells=self.hidden,
            activation_class=ACTIVATION_CLASSES[activation],
        )

    @property
    def K(self) -> int:
        return self.aggregation.K

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        history = tensordict.get(self.in_keys[0])
        if history.shape[-2:] != (self.K, N_FEATURES):
            raise BadInput(
                f"the policy was built for K={self.K} but the history {self.in_keys[0]} has shape "
                f"{tuple(history.shape)} (K={history.shape[-2]}): build the env with "
                f"aggregation=policy.aggregation"
            )
        return tensordict.set(self.out_keys[0], self.mlp(self.preprocess(history.flatten(-2))))

    def observe(self, tensordict: TensorDictBase) -> None:
        """Let the input statistics see training data (a no-op unless ``input_norm="running"``)."""
        rules.instance(TensorDictBase, f"a TensorDict holding {self.in_keys[0]}")("tensordict", tensordict)
        if isinstance(self.preprocess, RunningNorm):
            self.preprocess.observe(tensordict.get(self.in_keys[0]).flatten(-2))

    def config(self) -> dict:
        """What rebuilds this architecture (stored in checkpoints)."""
        arch = {**self.aggregation.as_dict(), "hidden": self.hidden, "activation": self.activation}
        return arch | ({"input_norm": self.input_norm} if self.input_norm != "none" else {})
