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

from flockrl.errors import BadInput, require
from flockrl.keys import ACTION, HISTORY, N_FEATURES, Aggregation

ACTIVATIONS = {"tanh": nn.Tanh, "relu": nn.ReLU, "elu": nn.ELU, "gelu": nn.GELU, "silu": nn.SiLU}


class AggregationGNN(TensorDictModuleBase):
    """Reads ``("agents", "history")`` ``[..., N, K, 6]``, writes ``("agents", "action")`` ``[..., N, 2]``.

    Args:
        K: slots of the aggregation sequence it expects (K - 1 neighbour exchanges).
        hidden: widths of the hidden layers (the paper: two of 32).
        activation: one of :data:`ACTIVATIONS` (the paper: tanh).
        shift: the graph shift operator the env builds its history with (``"mean"``, ``"sum"``).
    """

    def __init__(
        self,
        K: int = 3,
        hidden: Sequence[int] = (32, 32),
        activation: str = "tanh",
        shift: str = "mean",
        n_actions: int = 2,
        in_key=HISTORY,
        out_key=ACTION,
    ):
        super().__init__()
        self.aggregation = Aggregation(K=K, shift=shift)
        require(activation in ACTIVATIONS, "activation", activation, f"one of {sorted(ACTIVATIONS)}")
        hidden = list(hidden)
        require(all(isinstance(h, int) and h >= 1 for h in hidden), "hidden", hidden, "a list of layer widths >= 1")
        self.hidden, self.activation = hidden, activation
        self.in_keys, self.out_keys = [in_key], [out_key]
        self.mlp = MLP(
            in_features=K * N_FEATURES,
            out_features=n_actions,
            num_cells=self.hidden,
            activation_class=ACTIVATIONS[activation],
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
        return tensordict.set(self.out_keys[0], self.mlp(history.flatten(-2)))

    def config(self) -> dict:
        """What rebuilds this architecture (stored in checkpoints)."""
        return {**self.aggregation.as_dict(), "hidden": self.hidden, "activation": self.activation}
