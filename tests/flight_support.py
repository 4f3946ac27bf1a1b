"""Helpers of the flight tests: checkpoints, batched rollouts and their agent-by-agent replay."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from flockrl.app.rundir import trained
from flockrl.flight.controller import Inputs
from flockrl.keys import POSITION, VELOCITY
from flockrl.learn.policy import AggregationGNN
from flockrl.sim.env import FlockingEnv
from flockrl.sim.scenario import make_scenario

#: The policy of ``make demo`` (K = 3, mean shift, 2 x 32 tanh; trained 100 DAgger episodes on the
#: random flock, N = 100): the checkpoint's policy and scenario only.
TRAINED = Path(__file__).parent / "data" / "flight_gnn_k3.pt"
TOLERANCE = 1e-5


def flown(scenario: str | None = None, checkpoint: Path = TRAINED, **params):
    """The policy of ``checkpoint`` and the scenario to fly it in (see ``policy_and_scenario``)."""
    return trained.policy_and_scenario(checkpoint, scenario, **params)


def write_checkpoint(path: Path, policy: AggregationGNN, scenario: dict) -> Path:
    """A checkpoint.pt holding ``policy`` and the training scenario ``scenario`` (name and parameters)."""
    data = {
        "flockrl_checkpoint": 3,
        "policy": {"arch": policy.config(), "state_dict": policy.state_dict()},
        "config": {"scenario": scenario},
        "episode": 0,
    }
    torch.save(data, path)
    return path


def rollout(policy: AggregationGNN, scenario: str, steps: int, seed: int = 0, **params):
    """A batched episode (one flock, ideal comms): positions, velocities ``[T, N, 2]`` and the
    applied commands ``[T, N, 2]`` (m/s^2: the policy's action times l, clipped)."""
    scen = make_scenario(scenario, **params)
    env = FlockingEnv(scen, aggregation=policy.aggregation, seed=seed)
    with torch.no_grad():
        traj = env.rollout(steps, policy, break_when_any_done=False)
    u = (traj["agents", "action"][0] * scen.command_scale).clamp(-scen.config.u_max, scen.config.u_max)
    return traj[POSITION][0].numpy(), traj[VELOCITY][0].numpy(), u.numpy()


def replay(step, positions, velocities, K: int, M: int, radius: float, messages: bool = True) -> np.ndarray:
    """Every agent, step by step, through ``step(*one agent's arrays) -> (action [2], message [K-1, 6])``:
    each agent senses the others within R and hears the messages they computed one step earlier
    (zeros at step 0). ``messages=False`` hears none (a control: the messages must matter)."""
    T, N, _ = positions.shape
    actions = np.zeros((T, N, 2), np.float32)
    sent = [None] * N
    inputs = Inputs(K, M, radius)
    for t in range(T):
        now = [None] * N
        for i in range(N):
            near = inputs.fill(i, positions[t], velocities[t])
            for slot, j in enumerate(near):
                if messages:
                    inputs.set_message(slot, sent[j])
            action, message = step(*inputs.arrays())
            actions[t, i], now[i] = action, (None if message is None else np.array(message))
        sent = now
    return actions


def mixed_error(actual: np.ndarray, expected: np.ndarray) -> float:
    """max |a - b| / max(1, |b|): relative where the action is large, absolute where it is small."""
    return float((np.abs(actual - expected) / np.maximum(1.0, np.abs(expected))).max())
