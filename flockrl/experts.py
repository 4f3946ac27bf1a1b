"""The two expert controllers as TensorDict policies.

The env computes both experts at every state from the same pass over the neighbour pairs that
gives the features (see :func:`flockrl.flocking.flock_terms`), so an expert policy is the read of
its key: it costs nothing and always sees exactly what the env's scenario makes it see (scaled
units, delayed observations). For the experts as plain functions of positions and velocities,
see :func:`flockrl.flocking.global_expert` and :func:`flockrl.flocking.local_expert`.
"""

from __future__ import annotations

from tensordict.nn import TensorDictModuleBase

from flockrl.keys import ACTION, EXPERT_ACTION, LOCAL_EXPERT_ACTION


class KeyPolicy(TensorDictModuleBase):
    """Writes ``action_key`` from ``source_key``: an expert whose action the env already holds."""

    def __init__(self, source_key=EXPERT_ACTION, action_key=ACTION):
        super().__init__()
        self.in_keys = [source_key]
        self.out_keys = [action_key]

    def forward(self, tensordict):
        return tensordict.set(self.out_keys[0], tensordict.get(self.in_keys[0]).clone())


class GlobalExpert(KeyPolicy):
    """The clairvoyant centralized controller u*_i (needs every agent's state)."""

    def __init__(self, action_key=ACTION):
        super().__init__(EXPERT_ACTION, action_key)


class LocalExpert(KeyPolicy):
    """The decentralized controller u+_i (sums over the neighbours N_i only)."""

    def __init__(self, action_key=ACTION):
        super().__init__(LOCAL_EXPERT_ACTION, action_key)
