"""The DAgger pieces are generic: mixture, schedule, collector and learner on a non-flocking env."""

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn

from flockrl.dagger import BetaSchedule, DAggerCollector, MixturePolicy
from flockrl.imitation import ImitationLearner
from flockrl.keys import EXPERT_ACTED
from tests.linear_env import GAIN, LinearSystemEnv, expert_module


def constant(value):
    return TensorDictModule(
        lambda x: torch.full((*x.shape[:-1], 1), value), in_keys=["observation"], out_keys=["action"]
    )


def test_beta_schedule():
    s = BetaSchedule()
    betas = s.next(3)
    torch.testing.assert_close(betas, torch.tensor([0.993, 0.993**2, 0.993**3]))
    assert s.value(10_000) == 0.5 and s.episodes == 3
    with pytest.raises(ValueError, match="decay=1.5"):
        BetaSchedule(decay=1.5)


def test_mixture_picks_per_env_with_probability_beta():
    mix = MixturePolicy(constant(1.0), constant(-1.0), beta=torch.full((4000,), 0.3), label_key="label")
    td = mix(TensorDict({"observation": torch.zeros(4000, 2)}, [4000]))
    acted = td[EXPERT_ACTED].squeeze(-1)
    assert abs(acted.float().mean() - 0.3) < 0.03
    assert torch.equal(td["action"].squeeze(-1) == 1.0, acted)
    assert (td["label"] == 1.0).all()  # the label is always the expert's
    mix.set_beta(torch.tensor([1.0, 0.0, 1.0, 0.0]))
    td = mix(TensorDict({"observation": torch.zeros(4, 2)}, [4]))
    assert td["action"].flatten().tolist() == [1.0, -1.0, 1.0, -1.0]


def test_dagger_collector_and_learner_learn_a_linear_system():
    env = LinearSystemEnv(num_envs=8, episode_length=40)
    learner = TensorDictModule(nn.Linear(2, 1, bias=False), in_keys=["observation"], out_keys=["action"])
    collector = DAggerCollector(
        env,
        expert_module(),
        learner,
        episode_length=40,
        label_key="label",
        schedule=BetaSchedule(decay=0.9, minimum=0.0),
    )
    fit = ImitationLearner(
        learner, obs_key="observation", label_key="label", action_key="action", lr=0.05, batch_size=32, capacity=2000
    )
    losses = []
    for _, batch in zip(range(12), collector):
        assert batch.shape == (8, 40)
        assert batch["next", "done"][:, -1].all() and not batch["next", "done"][:, :-1].any()
        fit.add(batch)
        losses.append(fit.update(50))
    collector.shutdown()
    assert len(fit.buffer) == 2000  # FIFO: capacity reached, oldest steps gone
    assert losses[-1] < 0.01 * losses[0]
    torch.testing.assert_close(learner.module.weight.detach(), -GAIN, atol=0.05, rtol=0.0)
    # Late rounds mostly let the learner act: the schedule reached the collector.
    assert batch[EXPERT_ACTED].float().mean() < 0.5


def test_collector_sees_the_learners_current_weights():
    env = LinearSystemEnv(num_envs=2, episode_length=5)
    net = nn.Linear(2, 1, bias=False)
    learner = TensorDictModule(net, in_keys=["observation"], out_keys=["action"])
    collector = DAggerCollector(
        env, expert_module(), learner, episode_length=5, schedule=BetaSchedule(start=0.0, minimum=0.0)
    )
    with torch.no_grad():
        net.weight.fill_(0.5)
    batch = next(collector)
    torch.testing.assert_close(batch["action"], batch["observation"].sum(-1, keepdim=True) * 0.5)
    with torch.no_grad():
        net.weight.fill_(-2.0)
    batch = next(collector)
    torch.testing.assert_close(batch["action"], batch["observation"].sum(-1, keepdim=True) * -2.0)
    collector.shutdown()
