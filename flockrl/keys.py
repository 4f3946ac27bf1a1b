"""The observation contract in one place: every TensorDict key flockrl reads or writes, the
feature count, and what a controller observes (:class:`Aggregation`).

An env step carries, under the agent group ``"agents"`` (batch ``[B, N]``), exactly what an
agent may observe: the features :data:`OBSERVATION` x_i and the aggregation history :data:`HISTORY`
z_i (``[B, N, K, N_FEATURES]``, slot 0 = x_i, see :class:`Aggregation`); from the policy,
:data:`ACTION`; the per-agent :data:`REWARD`. Under :data:`PRIVILEGED` (batch ``[B, N]`` too),
what no agent observes: the global :data:`POSITION` and :data:`VELOCITY`, any scenario state and
both experts' actions (:data:`EXPERT_ACTION`, DAgger's label, and :data:`LOCAL_EXPERT_ACTION`).
Per flock, :data:`STEP_COUNT` and :data:`DT`; under :data:`STATE`, what the env carries from step
to step. DAgger adds, per flock, :data:`EXPERT_ACTED` and :data:`BETA`. docs/design.md has the
whole table; :func:`legacy` maps the keys of what an older flockrl wrote (archives, checkpoints).
"""

from __future__ import annotations

from dataclasses import dataclass

from flockrl import rules
from flockrl.errors import check

#: The agent group: what an agent may observe (and its action and reward), nothing else.
GROUP = "agents"
OBSERVATION = (GROUP, "observation")
HISTORY = (GROUP, "history")
ACTION = (GROUP, "action")
#: Per agent, minus the flock's velocity variance after the step (every agent of a flock gets the same).
REWARD = (GROUP, "reward")
#: Per agent too (batch ``[B, N]``), but no agent observes it: the global state, scenario state
#: (leaders' mask, quadrotor attitude) and the experts' actions. A critic may read it; an actor
#: that is to fly on what its agent hears may not.
PRIVILEGED = "privileged"
POSITION = (PRIVILEGED, "position")
VELOCITY = (PRIVILEGED, "velocity")
#: The clairvoyant global expert's action at this state: the DAgger label.
EXPERT_ACTION = (PRIVILEGED, "expert_action")
LOCAL_EXPERT_ACTION = (PRIVILEGED, "local_expert_action")
#: The observations an agent may have (under GROUP) and the privileged entries (under PRIVILEGED),
#: besides a scenario's own state (privileged).
AGENT_OBSERVATIONS = ("observation", "history")
PRIVILEGED_ENTRIES = ("position", "velocity", "expert_action", "local_expert_action")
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


def legacy(key):
    """Where an agent-group key of a flockrl before the privileged group now lives: ``("agents",
    "expert_action")`` -> ``("privileged", "expert_action")``; any other key is returned as it is.
    Archives and checkpoints written before keep their meaning through it (the carried state,
    ``("state", "agents", ...)``, kept its layout)."""
    if (
        isinstance(key, tuple)
        and len(key) >= 2
        and key[:-2] in ((), ("next",))
        and key[-2] == GROUP
        and key[-1] not in (*AGENT_OBSERVATIONS, "action", "reward")
    ):
        return (*key[:-2], PRIVILEGED, key[-1])
    return key


def upgraded(entries: dict) -> dict:
    """Nested entries (a TensorDict's ``to_dict()``) an older flockrl wrote, in today's layout
    (each key moved where :func:`legacy` says); entries already in it are returned as they are."""
    moved: dict = {}
    for key, value in _leaves(entries):
        node = moved
        key = legacy(key)
        for part in key[:-1]:
            node = node.setdefault(part, {})
        node[key[-1]] = value
    return moved


def _leaves(entries: dict, prefix: tuple = ()):
    for name, value in entries.items():
        if isinstance(value, dict) and value:
            yield from _leaves(value, (*prefix, name))
        else:
            yield (*prefix, name), value


@dataclass(frozen=True)
class Aggregation:
    """What a controller observes: the aggregation history of K slots (K - 1 neighbour exchanges).

    Policies and experts expose theirs as ``.aggregation``; the env is built from it; checkpoints and archives store
    it. The experts read their action from the env's own state and observe ``K = 1``.

    Args:
        K (int, optional): the history's slots. Defaults to ``3``.
        shift (str, optional): the graph shift operator: ``"mean"``, the neighbours' average, or ``"sum"``, binary
            adjacency. Defaults to ``"mean"``.

    Examples:
        >>> from flockrl import Aggregation, AggregationGNN, FlockingEnv
        >>> policy = AggregationGNN(K=4, shift="sum")
        >>> policy.aggregation
        Aggregation(K=4, shift='sum')
        >>> env = FlockingEnv(num_envs=2, n_agents=10, aggregation=policy.aggregation, compile=False, seed=0)
        >>> env.reset()["agents", "history"].shape  # [B, N, K, 6]
        torch.Size([2, 10, 4, 6])
    """

    K: int = 3
    shift: str = "mean"

    def __post_init__(self):
        check("", [(rules.K, "K", self.K), (rules.SHIFT, "shift", self.shift)])

    def as_dict(self) -> dict:
        return {"K": self.K, "shift": self.shift}
