"""The observation contract in one place: every TensorDict key flockrl reads or writes, the
feature count, and what a controller observes (:class:`Aggregation`).

An env step carries, under the agent group ``"agents"`` (batch ``[B, N]``), what the agents
observe: :data:`POSITION`, :data:`VELOCITY` and any scenario state, the features
:data:`OBSERVATION` x_i, the aggregation history :data:`HISTORY` z_i (``[B, N, K, N_FEATURES]``,
slot 0 = x_i, see :class:`Aggregation`) and both experts' actions; from the policy,
:data:`ACTION`; per flock, :data:`STEP_COUNT` and :data:`DT`; and, under :data:`STATE`, what the
env carries from step to step. DAgger adds, per flock, :data:`EXPERT_ACTED` and :data:`BETA`.
docs/design.md has the whole table.
"""

from __future__ import annotations

from dataclasses import dataclass

from flockrl import rules
from flockrl.errors import check

GROUP = "agents"
POSITION = (GROUP, "position")
VELOCITY = (GROUP, "velocity")
OBSERVATION = (GROUP, "observation")
HISTORY = (GROUP, "history")
ACTION = (GROUP, "action")
#: The clairvoyant global expert's action at this state: the DAgger label.
EXPERT_ACTION = (GROUP, "expert_action")
LOCAL_EXPERT_ACTION = (GROUP, "local_expert_action")
REWARD = (GROUP, "reward")
STEP_COUNT = "step_count"
DT = "dt"
#: The env's carried state (its ``state_spec``): what ``_step`` reads back.
STATE = "state"
#: Written by DAgger's mixture, per flock and step: whether the expert's action was executed, and beta.
EXPERT_ACTED = "expert_acted"
BETA = "beta"
#: Where TorchRL's collectors (and flockrl's rollouts) number the trajectories, per env and step.
TRAJ_IDS = ("collector", "traj_ids")

#: x_i = [sum (v_i - v_j), sum d_ij / s_ij^2, sum d_ij / s_ij]: three 2-vectors.
N_FEATURES = 6


@dataclass(frozen=True)
class Aggregation:
    """What a controller observes: the aggregation history of ``K`` slots (K - 1 neighbour
    exchanges) built with the graph shift operator ``shift`` (``"mean"``: the neighbours'
    average, ``"sum"``: binary adjacency). Policies and experts expose theirs as
    ``.aggregation``; the env is built from it; checkpoints and archives store it. The experts
    read their action from the env's own state and observe ``K = 1``."""

    K: int = 3
    shift: str = "mean"

    def __post_init__(self):
        check("", [(rules.K, "K", self.K), (rules.SHIFT, "shift", self.shift)])

    def as_dict(self) -> dict:
        return {"K": self.K, "shift": self.shift}
