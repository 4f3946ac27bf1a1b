"""The learner: the fused update is the plain one, any policy trains, state resumes exactly."""

import copy

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn

from flockrl.errors import BadInput
from flockrl.keys import ACTION, EXPERT_ACTION, HISTORY
from flockrl.learn.imitation import FusedMLPUpdate, ImitationLearner, ImitationLoss, cosine_schedule
from flockrl.learn.policy import AggregationGNN


def flock_batch(steps=300, n_agents=7, K=3, seed=1):
    """Stored steps of a small flock; the label is a fixed smooth function of the history."""
    g = torch.Generator().manual_seed(seed)
    history = torch.randn(steps, n_agents, K, 6, generator=g)
    label = torch.tanh(history.flatten(-2) @ torch.randn(K * 6, 2, generator=g) * 0.3)
    return TensorDict({HISTORY: history, EXPERT_ACTION: label}, [steps])


def gnn_learner(fused, activation="tanh", seed=0, **kwargs):
    torch.manual_seed(0)
    policy = AggregationGNN(K=3, activation=activation)
    learner = ImitationLearner(
        policy, label_key=EXPERT_ACTION, action_key=ACTION, capacity=400, fused=fused, seed=seed, **kwargs
    )
    return policy, learner


@pytest.mark.parametrize("activation,schedule", [("tanh", None), ("relu", None), ("tanh", "cosine")])
def test_fused_update_gives_the_plain_updates_weights(activation, schedule):
    results = {}
    for fused in (True, False):
        lr_schedule = cosine_schedule(500, 0.1) if schedule else None
        policy, learner = gnn_learner(fused, activation, lr=1e-3, batch_size=8, lr_schedule=lr_schedule)
        learner.add(flock_batch())
        losses = [learner.update(100) for _ in range(5)]
        assert learner.fused == fused
        moments = [learner.optimizer.state[p]["exp_avg_sq"] for p in policy.parameters()]
        results[fused] = (losses, copy.deepcopy(policy.state_dict()), moments)
    (fused_losses, fused_weights, fused_moments), (plain_losses, plain_weights, plain_moments) = results.values()
    assert plain_losses[-1] < 0.5 * plain_losses[0]  # it does learn, so the comparison means something
    torch.testing.assert_close(fused_losses, plain_losses, rtol=1e-5, atol=1e-7)
    for name, weight in plain_weights.items():
        torch.testing.assert_close(fused_weights[name], weight, rtol=1e-5, atol=1e-6)
    for got, expected in zip(fused_moments, plain_moments):
        torch.testing.assert_close(got, expected, rtol=1e-5, atol=1e-9)
    # The optimizer's own state holds the fused path's step count: one per update.
    assert all(float(s["step"]) == 500 for s in learner.optimizer.state.values())


@pytest.mark.fast
def test_the_fused_path_takes_only_chains_it_computes_exactly():
    for chain, fits in [
        (nn.Sequential(nn.Linear(4, 3), nn.Tanh(), nn.Linear(3, 1), nn.ReLU()), True),
        (nn.Linear(4, 1, bias=False), True),
        (nn.Sequential(nn.Linear(4, 3), nn.GELU(), nn.Linear(3, 1)), False),
        (nn.Sequential(nn.Linear(4, 3), nn.Tanh(), nn.Tanh(), nn.Linear(3, 1)), False),
        (nn.Sequential(nn.Linear(4, 3), nn.Linear(2, 1)), False),
    ]:
        adam = torch.optim.Adam(chain.parameters(), fused=True)
        assert (FusedMLPUpdate.build(chain, adam) is not None) == fits, chain
    policy, learner = gnn_learner(True, "gelu")
    learner.add(flock_batch(40))
    learner.update(3)
    assert not learner.fused

    class Scaled(nn.Module):  # a Linear chain inside, but the policy is not the chain alone
        def __init__(self):
            super().__init__()
            self.linear = nn.Linear(2, 1)

        def forward(self, x):
            return self.linear(2.0 * x)

    trained = {}
    for fused in (True, False):
        torch.manual_seed(0)
        policy = TensorDictModule(Scaled(), in_keys=["observation"], out_keys=["action"])
        learner = ImitationLearner(policy, label_key="label", action_key="action", capacity=64, fused=fused)
        x = torch.randn(64, 2)
        learner.add(TensorDict({"observation": x, "label": x.sum(-1, keepdim=True)}, [64]))
        learner.update(20)
        assert not learner.fused  # the check on the first batch saw the difference
        trained[fused] = policy.module.linear.weight.detach().clone()
    torch.testing.assert_close(trained[True], trained[False], rtol=0, atol=0)


@pytest.mark.fast
def test_obs_keys_default_to_the_policys_and_several_are_stored():
    class Sum(nn.Module):
        def __init__(self):
            super().__init__()
            self.linear = nn.Linear(1, 1, bias=False)

        def forward(self, a, b):
            return self.linear(a) + self.linear(b)

    policy = TensorDictModule(Sum(), in_keys=["a", "b"], out_keys=["action"])
    learner = ImitationLearner(policy, label_key="label", action_key="action", lr=0.05, batch_size=16, capacity=256)
    assert learner.obs_keys == ["a", "b"] and not learner.fused
    a, b = torch.randn(256, 1), torch.randn(256, 1)
    learner.add(TensorDict({"a": a, "b": b, "label": 3.0 * (a + b), "ignored": a}, [256]))
    assert set(learner.buffer.storage.get(slice(None)).keys()) == {"a", "b", "label"}
    for _ in range(10):
        learner.update(50)
    torch.testing.assert_close(policy.module.linear.weight.detach(), torch.tensor([[3.0]]), atol=0.05, rtol=0)


def test_the_cosine_schedule_sets_each_updates_step_size():
    factor = cosine_schedule(101, 0.1)
    assert factor(0) == 1.0 and factor(50) == pytest.approx(0.55) and factor(100) == pytest.approx(0.1)
    assert factor(10_000) == pytest.approx(0.1)  # after the last update it stays at the end
    steps = []
    policy, learner = gnn_learner(False, lr=1e-3, batch_size=8, lr_schedule=factor)
    step = learner.optimizer.step

    def recorded_step(*args, **kwargs):
        steps.append(learner.optimizer.param_groups[0]["lr"])
        return step(*args, **kwargs)

    learner.optimizer.step = recorded_step
    learner.add(flock_batch())
    learner.update(60)
    learner.update(41)
    assert steps == pytest.approx([1e-3 * factor(k) for k in range(101)])
    assert learner.updates_done == 101 and learner.optimizer.param_groups[0]["lr"] == pytest.approx(1e-4)
    with pytest.raises(BadInput, match="total_updates"):
        cosine_schedule(0)


@pytest.mark.parametrize("fused", [True, False])
@pytest.mark.parametrize("schedule", [None, "cosine"])
def test_state_dict_resumes_the_updates_exactly(fused, schedule):
    def gnn_learner_(seed):  # the schedule is the constructor's; its position is restored
        return gnn_learner(
            fused, lr=1e-3, batch_size=8, seed=seed, lr_schedule=cosine_schedule(120) if schedule else None
        )

    policy, learner = gnn_learner_(5)
    learner.add(flock_batch())
    learner.update(30)
    saved = copy.deepcopy(
        {"policy": policy.state_dict(), "learner": learner.state_dict(), "buffer": learner.buffer.state_dict()}
    )
    learner.update(30)
    learner.add(flock_batch(50, seed=2))
    learner.update(30)
    # A fresh learner on another seed, given the state, continues exactly as the first did.
    resumed_policy, resumed = gnn_learner_(99)
    resumed_policy.load_state_dict(saved["policy"])
    resumed.load_state_dict(saved["learner"])
    resumed.buffer.load_state_dict(saved["buffer"])
    resumed.update(30)
    resumed.add(flock_batch(50, seed=2))
    resumed.update(30)
    for name, weight in policy.state_dict().items():
        torch.testing.assert_close(resumed_policy.state_dict()[name], weight, rtol=0, atol=0)


@pytest.mark.fast
def test_learner_bad_input():
    policy = AggregationGNN(K=3)
    with pytest.raises(BadInput, match="obs_keys=.*or obs_key=.*not both"):
        ImitationLearner(policy, obs_key=HISTORY, obs_keys=[HISTORY], label_key=EXPERT_ACTION, action_key=ACTION)
    bare = TensorDictModule(nn.Linear(2, 1), in_keys=["x"], out_keys=["y"])
    bare.in_keys = []
    with pytest.raises(BadInput, match="needs obs_keys"):
        ImitationLearner(bare, label_key="label", action_key="y")
    with pytest.raises(BadInput, match="batch_size=0"):
        ImitationLearner(policy, label_key=EXPERT_ACTION, action_key=ACTION, batch_size=0)
    # A history of the wrong K gets the policy's own error, on the fused path as on the plain one.
    learner = ImitationLearner(policy, label_key=EXPERT_ACTION, action_key=ACTION, capacity=40)
    learner.add(flock_batch(40, K=2))
    with pytest.raises(BadInput, match="built for K=3"):
        learner.update(1)


@pytest.mark.parametrize("input_norm", ["running", "symlog"])
def test_input_norm_is_fed_by_add_and_kept_by_the_fused_path(input_norm):
    trained = {}
    for fused in (True, False):
        torch.manual_seed(0)
        policy = AggregationGNN(K=3, input_norm=input_norm)
        learner = ImitationLearner(policy, label_key=EXPERT_ACTION, action_key=ACTION, capacity=400, fused=fused)
        data = flock_batch() * 50.0  # far from standardized
        learner.add(data)
        learner.update(20)
        assert learner.fused == fused
        trained[fused] = copy.deepcopy(policy.state_dict())
        if input_norm == "running":  # the statistics are the data's, seen once
            assert float(policy.preprocess.count) == data.numel() * 7
            torch.testing.assert_close(
                policy.preprocess.mean.float(), data[HISTORY].flatten(-2).reshape(-1, 18).mean(0), atol=1e-3, rtol=0
            )
            learner.add(data, observe=False)  # a resume's refill: seen before
            assert float(policy.preprocess.count) == data.numel() * 7
    for name, weight in trained[False].items():
        torch.testing.assert_close(trained[True][name], weight, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize(
    "loss",
    [
        ImitationLoss("huber", delta=0.3),
        ImitationLoss("mse", bounds=(-0.2, 0.2)),
        ImitationLoss("huber", 0.1, (-0.2, 0.2)),
    ],
)
def test_the_fused_path_minimizes_every_loss_as_autograd_does(loss):
    results = {}
    for fused in (True, False):
        policy, learner = gnn_learner(fused, lr=1e-3, batch_size=8, loss=loss)
        learner.add(flock_batch())
        losses = [learner.update(50) for _ in range(3)]
        assert learner.fused == fused
        results[fused] = (losses, copy.deepcopy(policy.state_dict()))
    torch.testing.assert_close(results[True][0], results[False][0], rtol=1e-5, atol=1e-7)
    for name, weight in results[False][1].items():
        torch.testing.assert_close(results[True][1][name], weight, rtol=1e-5, atol=1e-6)


@pytest.mark.fast
def test_a_clipped_prediction_beyond_a_saturated_label_costs_nothing():
    loss = ImitationLoss("mse", bounds=(-1.0, 1.0))
    prediction = torch.tensor([3.0, 0.5, -2.0], requires_grad=True)
    value = loss(prediction, torch.tensor([1.0, 0.0, 0.0]))
    value.backward()
    torch.testing.assert_close(value, torch.tensor((0.25 + 1.0) / 3))  # 3 -> 1 meets the label
    torch.testing.assert_close(prediction.grad, torch.tensor([0.0, 1.0 / 3, 0.0]))
    with pytest.raises(BadInput, match="kind='l1'"):
        ImitationLoss("l1")
