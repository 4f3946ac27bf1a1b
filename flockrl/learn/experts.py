"""The two expert controllers as TensorDict policies, and their registry.

The env computes both experts at every state from the same pass over the neighbour pairs that
gives the features (see :func:`flockrl.sim.flocking.flock_terms`), so an expert policy is the read of
its key: it costs nothing and always sees exactly what the env's scenario makes it see (scaled
units, delayed observations). It needs no aggregation history: it observes ``K = 1``. For the
experts as plain functions of positions and velocities, see :func:`flockrl.sim.flocking.global_expert`
and :func:`flockrl.sim.flocking.local_expert`.
"""

from __future__ import annotations

from typing import ClassVar

from tensordict.nn import TensorDictModuleBase

from flockrl import rules
from flockrl.keys import ACTION, EXPERT_ACTION, LOCAL_EXPERT_ACTION, Aggregation


class Expert(TensorDictModuleBase):
    """Writes ``action_key`` from the env's entry ``label_key``, where the env holds its action."""

    name: ClassVar[str]
    label_key: ClassVar[tuple[str, str]]
    aggregation = Aggregation(K=1)

    def __init__(self, action_key=ACTION):
        super().__init__()
        rules.KEY("action_key", action_key)
        self.in_keys = [self.label_key]
        self.out_keys = [action_key]

    def forward(self, tensordict):
        return tensordict.set(self.out_keys[0], tensordict.get(self.in_keys[0]).clone())


class GlobalExpert(Expert):
    """The clairvoyant centralized controller u*_i (it needs every agent's state): DAgger's teacher.

    It reads the env's ``("privileged", "expert_action")`` and observes ``K = 1``.

    Args:
        action_key (NestedKey, optional): where it writes its action. Defaults to ``("agents", "action")``.

    Examples:
        >>> from flockrl import FlockingEnv, GlobalExpert
        >>> env = FlockingEnv(num_envs=2, n_agents=10, compile=False, seed=0)
        >>> rollout = env.rollout(5, GlobalExpert())
        >>> (rollout["agents", "action"] == rollout["privileged", "expert_action"]).all()
        tensor(True)
    """

    name = "global_expert"
    label_key = EXPERT_ACTION


class LocalExpert(Expert):
    """The decentralized controller u+_i: the global expert's sums over the neighbours N_i only.

    It reads the env's ``("privileged", "local_expert_action")`` and observes ``K = 1``.

    Args:
        action_key (NestedKey, optional): where it writes its action. Defaults to ``("agents", "action")``.

    Examples:
        >>> from flockrl import FlockingEnv, LocalExpert
        >>> env = FlockingEnv(num_envs=2, n_agents=10, compile=False, seed=0)
        >>> rollout = env.rollout(5, LocalExpert())
        >>> cost = -rollout["next", "agents", "reward"][..., 0, 0].sum(-1)  # per flock: its velocity variance, summed
        >>> cost.shape
        torch.Size([2])
    """

    name = "local_expert"
    label_key = LOCAL_EXPERT_ACTION


#: Every expert by its name (the config's ``expert=`` and ``policy=`` options, the results' names).
EXPERTS: dict[str, type[Expert]] = {cls.name: cls for cls in (GlobalExpert, LocalExpert)}
