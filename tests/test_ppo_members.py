"""PPO members trained together: S PPO learners updated in one call make each one's updates alone."""

import pytest
import torch

from flockrl.errors import BadInput
from flockrl.learn.onpolicy import PolicyCollector
from flockrl.learn.policy import AggregationGNN
from flockrl.learn.ppo import LOC, PPOLearner, make_critic
from flockrl.learn.ppo_members import PPOMemberUpdates
from flockrl.sim.env import FlockingEnv

N, T = 6, 8


def member(seed, critic="local", centralised=False, input_norm="symlog", epochs=2, **kwargs):
    torch.manual_seed(seed)
    gnn = AggregationGNN(K=2, hidden=[16], input_norm=input_norm, out_key=LOC)
    critic = make_critic(2, N, critic=critic, centralised=centralised, hidden=[16])
    return PPOLearner(gnn, critic, minibatch_frames=5, epochs=epochs, seed=seed, **kwargs)


def batch_of(learner, seed):
    env = FlockingEnv(
        num_envs=2, n_agents=N, max_steps=T, seed=seed, reward="agent", aggregation=learner.gnn.aggregation
    )
    torch.manual_seed(seed)
    return next(iter(PolicyCollector(env, learner.actor, steps=T)))


def assert_same_learner(got, alone, rtol=1e-5):
    """The same weights and Adam state to float rounding (of each tensor's scale: the gradients reach 100)."""

    def close(p, q, name=""):
        torch.testing.assert_close(p, q, rtol=rtol, atol=rtol * float(q.detach().abs().max()), msg=name)

    for net, expected in ((got.actor, alone.actor), (got.critic, alone.critic)):
        for (name, p), q in zip(net.named_parameters(), expected.parameters()):
            close(p, q, name)
    state, expected = got.optimizer.state_dict(), alone.optimizer.state_dict()
    assert state["param_groups"] == expected["param_groups"]
    for p, q in zip(state["state"].values(), expected["state"].values()):
        assert float(p["step"]) == float(q["step"])
        close(p["exp_avg"], q["exp_avg"])
        close(p["exp_avg_sq"], q["exp_avg_sq"])
    assert torch.equal(got.generator.get_state(), alone.generator.get_state())
    assert got.updates == alone.updates


@pytest.mark.parametrize("critic,centralised", [("local", False), ("global", True)])
def test_a_ppo_member_updated_together_equals_it_updated_alone(critic, centralised):
    def three():  # twins made afresh: a deep copy of a PPOLearner loses its loss's link to its networks
        return [
            member(0, critic, centralised),
            member(1, critic, centralised, lr=1e-3, clip_epsilon=0.1),
            member(2, critic, centralised, entropy_coeff=0.01, max_grad_norm=0.5),
        ]

    members, alone = three(), three()
    together = PPOMemberUpdates(members)
    assert together._batched
    for round_ in range(2):  # the second round starts from the first's state
        batches = [batch_of(m, 10 * round_ + s) for s, m in enumerate(members)]
        figures = together.update([b.clone() for b in batches])
        expected = [learner.update(b) for learner, b in zip(alone, batches)]
        for got, lone, got_figures, lone_figures in zip(members, alone, figures, expected):
            assert_same_learner(got, lone)
            assert got_figures.keys() == lone_figures.keys()
            for key, value in lone_figures.items():
                assert got_figures[key] == pytest.approx(value, rel=1e-4, abs=1e-5), key


@pytest.mark.fast
def test_ppo_members_with_buffers_or_alone_take_each_learners_own_update():
    members = [member(0, input_norm="running"), member(1, input_norm="running")]
    assert not PPOMemberUpdates(members)._batched
    alone = [member(0, input_norm="running"), member(1, input_norm="running")]
    batches = [batch_of(m, s) for s, m in enumerate(members)]
    figures = PPOMemberUpdates(members).update([b.clone() for b in batches])
    for got, lone, got_figures, b in zip(members, alone, figures, batches):
        assert got_figures == lone.update(b)
        assert_same_learner(got, lone, rtol=0)


@pytest.mark.fast
def test_ppo_members_that_do_not_match_are_refused():
    one = member(0)
    for learners, match in [
        ([], "learners=.*non-empty list of PPOLearners"),
        ([one, one], "a learner appears twice"),
        ([one, member(1, critic="global")], r"learners\[1\] is not allowed: its actor's and critic's architecture"),
        ([one, member(1, epochs=3)], r"learners\[1\] is not allowed: its epochs is 3, not learners\[0\]'s"),
    ]:
        with pytest.raises(BadInput, match=match):
            PPOMemberUpdates(learners)
    two = PPOMemberUpdates([one, member(1)])
    batch = batch_of(one, 0)
    for batches in ([batch], [batch, 5], [batch, batch[:, :4]]):
        with pytest.raises(BadInput, match=r"batches=.* is not allowed: expected a list of 2 collected batches"):
            two.update(batches)
