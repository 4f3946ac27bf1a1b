"""The delayed aggregation GNN: one MLP, shared by every agent, on its aggregation sequence z_i.

The graph part of the GNN (the K - 1 neighbour exchanges) is the env's causal history
(``("agents", "history")``, ``[..., N, K, 6]``); what is learned is the per-agent map
u_i = pi(z_i), applied to every agent at once.
"""

from __future__ import annotations

from collections.abc import Sequence

from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn
from torchrl.modules import MLP

from flockrl.errors import BadInput
from flockrl.keys import ACTION, HISTORY

ACTIVATIONS = {"tanh": nn.Tanh, "relu": nn.ReLU, "elu": nn.ELU, "gelu": nn.GELU, "silu": nn.SiLU}


class AggregationGNN(TensorDictModuleBase):
    """Reads ``("agents", "history")`` ``[..., N, K, 6]``, writes ``("agents", "action")`` ``[..., N, 2]``.

    Args:
        K: slots of the aggregation sequence it expects (K - 1 neighbour exchanges).
        hidden: widths of the hidden layers (the paper: two of 32).
        activation: one of :data:`ACTIVATIONS` (the paper: tanh).
    """

    def __init__(
        self,
        K: int = 3,
        hidden: Sequence[int] = (32, 32),
        activation: str = "tanh",
        n_features: int = 6,
        n_actions: int = 2,
        in_key=HISTORY,
        out_key=ACTION,
    ):
        super().__init__()
        if not isinstance(K, int) or K < 1:
            raise BadInput(f"K={K!r} is not allowed: expected an integer >= 1")
        if activation not in ACTIVATIONS:
            raise BadInput(f"activation={activation!r} is not one of {sorted(ACTIVATIONS)}")
        if any(int(h) < 1 for h in hidden):
            raise BadInput(f"hidden={list(hidden)!r} is not allowed: expected positive layer widths")
        self.K, self.hidden, self.activation, self.n_features = K, [int(h) for h in hidden], activation, n_features
        self.in_keys, self.out_keys = [in_key], [out_key]
        self.mlp = MLP(
            in_features=K * n_features,
            out_features=n_actions,
            num_cells=self.hidden,
            activation_class=ACTIVATIONS[activation],
        )

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        history = tensordict.get(self.in_keys[0])
        if history.shape[-2:] != (self.K, self.n_features):
            raise BadInput(
                f"the policy was built for K={self.K} but the history {self.in_keys[0]} has shape "
                f"{tuple(history.shape)} (K={history.shape[-2]}): build the env with "
                f"history_length={self.K}, or the policy with K={history.shape[-2]}"
            )
        return tensordict.set(self.out_keys[0], self.mlp(history.flatten(-2)))

    def config(self) -> dict:
        """What rebuilds this architecture (stored in checkpoints)."""
        return {"K": self.K, "hidden": self.hidden, "activation": self.activation}

    @property
    def n_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())
