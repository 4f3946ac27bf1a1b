"""Members trained together: S learners updated in one call make each one's updates alone."""

import copy

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn

from flockrl.errors import BadInput
from flockrl.keys import ACTION, EXPERT_ACTION, HISTORY
from flockrl.learn.imitation import ImitationLearner, ImitationLoss, cosine_schedule
from flockrl.learn.members import MemberUpdates
from flockrl.learn.policy import AggregationGNN


def flock_steps(steps, seed, n_agents=7, K=3):
    """Stored steps of a small flock; the label a fixed smooth function of the history."""
    g = torch.Generator().manual_seed(seed)
    history = torch.randn(steps, n_agents, K, 6, generator=g)
    label = torch.tanh(history.flatten(-2) @ torch.randn(K * 6, 2, generator=g) * 0.3)
    return TensorDict({HISTORY: history, EXPERT_ACTION: label}, [steps])


def member(seed, lr, lr_schedule=None, steps=120, activation="tanh", input_norm="none", batch_size=6, **kwargs):
    torch.manual_seed(seed)
    policy = AggregationGNN(K=3, activation=activation, input_norm=input_norm)
    learner = ImitationLearner(
        policy,
        label_key=EXPERT_ACTION,
        action_key=ACTION,
        lr=lr,
        batch_size=batch_size,
        capacity=200,
        seed=seed,
        lr_schedule=lr_schedule,
        **kwargs,
    )
    learner.add(flock_steps(steps, seed))
    return learner


def three(**kwargs):
    """Three members: their own seeds, data, step sizes; one on a cosine schedule."""
    return [
        member(0, 1e-3, **kwargs),
        member(1, 3e-4, cosine_schedule(60, 0.1), steps=150, **kwargs),
        member(2, 5e-3, **kwargs),
    ]


def assert_same_learner(got, alone, got_loss, alone_loss, rtol=1e-5, atol=1e-6):
    torch.testing.assert_close(got_loss, alone_loss, rtol=rtol, atol=1e-7)
    for (name, weight), expected in zip(got.policy.state_dict().items(), alone.policy.state_dict().values()):
        torch.testing.assert_close(weight, expected, rtol=rtol, atol=atol, msg=name)
    state, expected = got.optimizer.state_dict(), alone.optimizer.state_dict()
    assert state["param_groups"] == expected["param_groups"]  # the step size the next update would take
    for p, q in zip(state["state"].values(), expected["state"].values()):
        assert float(p["step"]) == float(q["step"])
        torch.testing.assert_close(p["exp_avg"], q["exp_avg"], rtol=rtol, atol=1e-8)
        torch.testing.assert_close(p["exp_avg_sq"], q["exp_avg_sq"], rtol=rtol, atol=1e-10)
    assert torch.equal(got.generator.get_state(), alone.generator.get_state())


@pytest.mark.parametrize(
    "loss,activation,input_norm",
    [
        (None, "tanh", "none"),
        (ImitationLoss("huber", delta=0.3), "relu", "running"),
        (ImitationLoss("mse", bounds=(-0.5, 0.5)), "tanh", "symlog"),
    ],
)
def test_a_member_updated_together_equals_it_updated_alone(loss, activation, input_norm):
    members = three(loss=loss, activation=activation, input_norm=input_norm)
    alone = copy.deepcopy(members)
    together = MemberUpdates(members)
    for n in (30, 7):  # two calls: a chunk of the hook's and a part of one; the second starts from the state
        losses = together.update(n)
        expected = [learner.update(n) for learner in alone]
        assert all(learner.fused for learner in members)
        for got, lone, loss_got, loss_lone in zip(members, alone, losses, expected):
            assert_same_learner(got, lone, loss_got, loss_lone)
    assert [m.updates_done for m in members] == [37, 37, 37]
    # each stays an ordinary learner: its state resumes it alone
    resumed = member(0, 1e-3, loss=loss, activation=activation, input_norm=input_norm)
    resumed.policy.load_state_dict(members[0].policy.state_dict())
    resumed.load_state_dict(members[0].state_dict())
    assert_same_learner(resumed, members[0], 0.0, 0.0)


@pytest.mark.fast
def test_one_member_is_the_learner_alone_bit_for_bit():
    member_, alone = member(4, 1e-3), member(4, 1e-3)
    assert MemberUpdates([member_]).update(30) == [alone.update(30)]
    for weight, expected in zip(member_.policy.parameters(), alone.policy.parameters()):
        assert torch.equal(weight, expected)
    assert torch.equal(member_.generator.get_state(), alone.generator.get_state())


@pytest.mark.fast
def test_hooks_are_called_once_per_chunk_and_a_plain_member_takes_its_own_path():
    calls = []
    hook = lambda: calls.append(1)  # noqa: E731 - a counter
    members = [member(0, 1e-3, hook=hook), member(1, 1e-3, hook=hook), member(2, 1e-3, fused=False)]
    alone = copy.deepcopy(members)
    losses = MemberUpdates(members).update(30)
    assert len(calls) == 3  # shared by two members: before each chunk of 25 updates and after the last
    assert not members[2].fused
    for got, lone, loss in zip(members, alone, losses):
        assert_same_learner(got, lone, loss, lone.update(30))


@pytest.mark.fast
def test_a_member_that_does_not_fit_the_fused_path_sends_every_member_its_own_way():
    class Scaled(nn.Module):  # the GNN's chain inside, but not the policy's forward
        def __init__(self):
            super().__init__()
            self.mlp = AggregationGNN(K=3).mlp

        def forward(self, x):
            return self.mlp(2.0 * x.flatten(-2))

    def odd(seed):
        torch.manual_seed(seed)
        policy = TensorDictModule(Scaled(), in_keys=[HISTORY], out_keys=[ACTION])
        learner = ImitationLearner(policy, label_key=EXPERT_ACTION, action_key=ACTION, batch_size=6, seed=seed)
        learner.add(flock_steps(100, seed))
        return learner

    members = [odd(0), odd(1)]
    alone = copy.deepcopy(members)
    losses = MemberUpdates(members).update(10)
    assert not any(m.fused for m in members)  # the first batch's check saw the difference
    for got, lone, loss in zip(members, alone, losses):
        assert_same_learner(got, lone, loss, lone.update(10))


@pytest.mark.fast
def test_members_that_do_not_match_are_refused():
    one = member(0, 1e-3)
    for learners, match in [
        ([], "learners=.*non-empty list of ImitationLearners"),
        ([one, 5], "learners=.*non-empty list of ImitationLearners"),
        ([one, one], "learners is not allowed: a learner appears twice"),
        ([one, member(1, 1e-3, activation="relu")], r"learners\[1\] is not allowed: its policy's architecture"),
        ([one, member(1, 1e-3, batch_size=5)], r"learners\[1\] is not allowed: its batch_size is 5, learners\[0\]'s 6"),
        ([one, member(1, 1e-3, loss=ImitationLoss("huber"))], r"learners\[1\] is not allowed: its loss"),
    ]:
        with pytest.raises(BadInput, match=match):
            MemberUpdates(learners)
    smaller = ImitationLearner(AggregationGNN(K=3), label_key=EXPERT_ACTION, action_key=ACTION, batch_size=6)
    together = MemberUpdates([one, smaller])
    with pytest.raises(BadInput, match=r"before add\(\): the replay buffer of learners\[1\] is empty"):
        together.update(3)
    smaller.add(flock_steps(50, 1, n_agents=5))
    with pytest.raises(BadInput, match=r"learners\[1\] is not allowed: its stored-step shape"):
        together.update(3)
    with pytest.raises(BadInput, match="n_updates=0 is not allowed"):
        together.update(0)
