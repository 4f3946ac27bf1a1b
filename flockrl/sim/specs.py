"""FlockingEnv's specs: the carried state (``state_spec``), the observations of the agents and the
privileged entries (``observation_spec``), the action, reward and done flags. docs/design.md
gives the whole TensorDict contract.
"""

from __future__ import annotations

import torch
from torchrl.data import Bounded, Categorical, Composite, Unbounded

from flockrl.keys import GROUP, N_FEATURES, PRIVILEGED

#: Any finite float32 observation shown through symlog lies within this bound.
SYMLOG_BOUND = 89.0


def carried_entries(env) -> tuple[dict, dict]:
    """The carried state's entries of ``env``, per agent and per flock: ``name -> (trailing shape, dtype)``."""
    K = env.aggregation.K
    agent = {
        "position": ((2,), torch.float32),
        "velocity": ((2,), torch.float32),
        "history": ((K, N_FEATURES), torch.float32),
        **env.scenario.extra_state,
    }
    flock = {"step": ((1,), torch.int64)}
    if env.scenario.random_steps:
        flock["noise_key"] = ((1,), torch.int64)
    if env.observation_delay is not None:
        agent["past_states"] = ((env.observation_delay.length, 4), torch.float32)
    if env.channel is not None:
        channel_agent, channel_flock = env.channel.state_spec(env.packet_size)
        agent |= channel_agent
        flock |= channel_flock
    return agent, flock


def make_specs(env) -> dict[str, Composite]:
    """``observation``, ``state``, ``action``, ``reward`` and ``done`` specs of ``env``."""
    B, N, K = env.batch_size[0], env.n_agents, env.aggregation.K
    dev = env.device

    def spec(shape, dtype):
        if dtype == torch.bool:
            return Categorical(2, shape, dtype=torch.bool, device=dev)
        return Unbounded(shape, dtype=dtype, device=dev)

    def seen(shape):
        if env.observation_norm == "symlog":
            return Bounded(-SYMLOG_BOUND, SYMLOG_BOUND, shape, device=dev)
        return spec(shape, torch.float32)

    agent, flock = carried_entries(env)
    state = Composite(
        agents=Composite({k: spec((B, N, *tail), dt) for k, (tail, dt) in agent.items()}, shape=(B, N)),
        **{k: spec((B, *tail), dt) for k, (tail, dt) in flock.items()},
        shape=(B,),
    )
    observed = {"observation": seen((B, N, N_FEATURES)), "history": seen((B, N, K, N_FEATURES))}
    privileged = {
        "position": spec((B, N, 2), torch.float32),
        "velocity": spec((B, N, 2), torch.float32),
        "expert_action": spec((B, N, 2), torch.float32),
        "local_expert_action": spec((B, N, 2), torch.float32),
        **{k: spec((B, N, *tail), dt) for k, (tail, dt) in env.scenario.extra_state.items()},
    }
    observation = Composite(
        {
            GROUP: Composite(observed, shape=(B, N)),
            PRIVILEGED: Composite(privileged, shape=(B, N)),
            "step_count": spec((B, 1), torch.int64),
            "dt": spec((B, 1), torch.float32),
            "state": state.clone(),
        },
        shape=(B,),
    )
    limit = env.scenario.action_limit if env.action_scale is None else 1.0
    action = Bounded(-limit, limit, (B, N, 2), device=dev)
    done = Categorical(2, (B, 1), dtype=torch.bool, device=dev)
    return {
        "observation": observation,
        "state": Composite(state=state, shape=(B,)),
        "action": Composite(agents=Composite(action=action, shape=(B, N)), shape=(B,)),
        "reward": Composite(agents=Composite(reward=spec((B, N, 1), torch.float32), shape=(B, N)), shape=(B,)),
        "done": Composite(done=done, terminated=done.clone(), truncated=done.clone(), shape=(B,)),
    }
