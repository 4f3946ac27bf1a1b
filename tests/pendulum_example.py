"""DAgger on a TorchRL env nobody here wrote: torchrl.envs.PendulumEnv, swung up and balanced by an
energy-shaping expert, imitated by an MLP through DAggerCollector and ImitationLearner.

    python -m tests.pendulum_example          # README's "Reusing the pieces"; tests/test_dagger.py runs it small
"""

from __future__ import annotations

import torch
from tensordict.nn import TensorDictModule
from torchrl.data import Unbounded
from torchrl.envs import PendulumEnv, SerialEnv, StepCounter, Transform, TransformedEnv
from torchrl.modules import MLP

from flockrl.learn.collector import DAggerCollector
from flockrl.learn.imitation import ImitationLearner
from flockrl.learn.mixture import BetaSchedule

STEPS = 200  # 10 s at PendulumEnv's dt = 0.05 s


class AngleFeatures(Transform):
    """observation = [cos th, sin th, thdot]: the angle without its jump at +-pi."""

    def __init__(self):
        super().__init__(in_keys=["th", "thdot"], out_keys=["observation"])

    def _call(self, td):
        th, thdot = td["th"], td["thdot"]
        return td.set("observation", torch.stack([th.cos(), th.sin(), thdot], -1))

    def _reset(self, td, td_reset):
        return self._call(td_reset)

    def transform_observation_spec(self, spec):
        spec["observation"] = Unbounded((*spec.shape, 3), device=spec.device)
        return spec


def make_env(num_envs: int = 8, seed: int = 0, steps: int = STEPS):
    """``num_envs`` pendulums (a SerialEnv: each holds its own rng), episodes of ``steps`` steps."""
    env = SerialEnv(num_envs, lambda: TransformedEnv(PendulumEnv(), AngleFeatures()))
    env = TransformedEnv(env, StepCounter(max_steps=steps))
    env.set_seed(seed)
    return env


def swing_up(observation: torch.Tensor) -> torch.Tensor:
    """The expert: pump energy up to the upright rest's, then a PD hold near the top.

    PendulumEnv's dynamics are thdot' = 15 sin th + 3 u (th = 0 upright), so E = thdot^2 / 2 +
    15 cos th grows at dE/dt = 3 u thdot and is 15 upright at rest."""
    cos, sin, thdot = observation.unbind(-1)
    th = torch.atan2(sin, cos)
    energy = 0.5 * thdot**2 + 15.0 * cos
    pump = 0.5 * (15.0 - energy) * thdot
    hold = -(12.0 * th + 3.0 * thdot)
    return torch.where(cos > 0.85, hold, pump).clamp(-2.0, 2.0).unsqueeze(-1)


def expert() -> TensorDictModule:
    return TensorDictModule(swing_up, in_keys=["observation"], out_keys=["action"])


def train(rounds: int = 30, num_envs: int = 8, updates: int = 200, steps: int = STEPS, seed: int = 0):
    """DAgger: ``rounds`` batches of ``num_envs`` episodes of ``steps`` steps, ``updates`` Adam steps
    after each; returns the learner and the losses."""
    torch.manual_seed(seed)
    env = make_env(num_envs, seed, steps)
    learner = TensorDictModule(
        MLP(in_features=3, out_features=1, num_cells=[64, 64]), in_keys=["observation"], out_keys=["action"]
    )
    collector = DAggerCollector(  # the learner's action is clamped to the spec's [-2, 2]
        env, expert(), learner, episode_length=steps, label_key="expert_action",
        schedule=BetaSchedule(start=1.0, decay=0.9, minimum=0.2), total_episodes=rounds * num_envs, seed=seed,
    )  # fmt: skip
    fit = ImitationLearner(
        learner, obs_key="observation", label_key="expert_action", action_key="action",
        lr=3e-3, batch_size=256, capacity=50_000,
    )  # fmt: skip
    losses = []
    for batch in collector:
        fit.add(batch)
        losses.append(fit.update(updates))
    collector.shutdown()
    return learner, losses


def cost(policy, num_envs: int = 16, seed: int = 1234) -> float:
    """The mean episode cost (PendulumEnv's: angle^2 + 0.1 thdot^2 + 0.001 u^2, summed) of ``policy``."""
    with torch.no_grad():
        rollout = make_env(num_envs, seed).rollout(STEPS, policy, break_when_any_done=False)
    return float(-rollout["next", "reward"].sum(1).mean())


if __name__ == "__main__":
    torch.set_num_threads(1)
    learner, losses = train()
    print("loss per round:", " ".join(f"{loss:.3f}" for loss in losses))
    print(f"episode cost: expert {cost(expert()):.0f}, MLP {cost(learner):.0f}")
