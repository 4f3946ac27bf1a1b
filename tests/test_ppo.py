"""PPO from TorchRL's parts on FlockingEnv (flockrl.learn.ppo, flockrl.learn.onpolicy): the
collector gives TorchRL's Collector's batches, the actor observes what the GNN observes, the
learner resumes bit for bit and learns."""

import pytest
import torch
from torchrl.collectors import Collector
from torchrl.envs.utils import ExplorationType, set_exploration_type

from flockrl.keys import ACTION, HISTORY
from flockrl.learn.evaluate import measure
from flockrl.learn.onpolicy import PolicyCollector
from flockrl.learn.policy import AggregationGNN
from flockrl.learn.ppo import LOC, PPOLearner, make_critic
from flockrl.sim.env import FlockingEnv

N, T = 8, 6


def assert_identical(a, b):
    """The same keys and values, bit for bit (TorchRL's Collector leaves the batch's device unset)."""
    assert a.batch_size == b.batch_size and set(a.keys(True, True)) == set(b.keys(True, True))
    for key in a.keys(True, True):
        assert a.get(key).dtype == b.get(key).dtype and torch.equal(a.get(key), b.get(key)), key


def learner(critic="local", centralised=False, seed=0, **kw):
    torch.manual_seed(seed)
    gnn = AggregationGNN(K=2, hidden=[16], input_norm="symlog", out_key=LOC)
    return PPOLearner(
        gnn, make_critic(2, N, critic=critic, centralised=centralised, hidden=[16]), minibatch_frames=4, **kw
    )


def env(reward="agent", num_envs=2):
    return FlockingEnv(
        num_envs=num_envs, n_agents=N, max_steps=T, seed=3, reward=reward, aggregation=learner().gnn.aggregation
    )


@pytest.mark.fast
def test_the_actor_reads_what_the_gnn_reads_and_the_critics_what_they_may():
    ippo, mappo = learner(), learner("global", centralised=True)
    assert ippo.actor.in_keys == [HISTORY] == mappo.actor.in_keys  # nothing privileged
    assert set(ippo.critic.in_keys) == {HISTORY}
    assert set(mappo.critic.in_keys) == {HISTORY, ("privileged", "position"), ("privileged", "velocity")}
    controller = ippo.controller()
    assert isinstance(controller, AggregationGNN) and controller.out_keys == [ACTION]
    td = env().reset()
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        mean = ippo.actor(td.clone())[ACTION]
    torch.testing.assert_close(controller(td.clone())[ACTION], mean)  # the controller is the actor's mean


@pytest.mark.parametrize("fast", [True, False])
def test_the_policy_collector_gives_torchrls_collector_batches(fast):
    ours_env, theirs_env = env(), env()
    ppo = learner()
    torch.manual_seed(11)
    theirs = Collector(
        theirs_env, ppo.actor, frames_per_batch=2 * T, total_frames=-1, auto_register_policy_transforms=False
    )
    want = [batch.clone() for batch, _ in zip(theirs, range(2))]
    theirs.shutdown()
    torch.manual_seed(11)
    ours = PolicyCollector(ours_env, ppo.actor, steps=T, fast_path=fast)
    assert ours.fast == fast
    for w in want:
        assert_identical(next(ours), w)
    assert ours.episodes == 4


def test_a_resumed_learner_and_collector_continue_bit_for_bit():
    def parts():
        ppo = learner("global", centralised=False, seed=1, epochs=2)
        return ppo, PolicyCollector(env(), ppo.actor, steps=T)

    torch.manual_seed(5)
    ppo, collector = parts()
    ppo.update(next(collector))
    state = {"learner": ppo.state_dict()}
    state["collector"] = collector.state_dict()
    want = []
    for _ in range(2):
        batch = next(collector)
        want.append((batch.clone(), ppo.update(batch)))
    torch.rand(10)
    again, resumed = parts()
    again.load_state_dict(state["learner"])
    resumed.load_state_dict(state["collector"])
    for batch_want, figures_want in want:
        batch = next(resumed)
        assert_identical(batch, batch_want)
        assert again.update(batch) == figures_want
    for a, b in zip(ppo.controller().parameters(), again.controller().parameters()):
        assert torch.equal(a, b)


@pytest.mark.slow
def test_ippo_learns_to_flock_below_the_local_expert():
    """A small IPPO run (20 flocks of 20 agents, 40 steps, 25 rounds): the learned controller's
    cost falls below the local expert's on test flocks."""
    from flockrl.learn.experts import LocalExpert

    torch.manual_seed(0)
    gnn = AggregationGNN(K=3, input_norm="symlog", out_key=LOC)
    ppo = PPOLearner(gnn, make_critic(3, 20, critic="local"), minibatch_frames=100, seed=0)
    train = FlockingEnv(num_envs=20, n_agents=20, max_steps=40, seed=0, reward="agent")
    collector = PolicyCollector(train, ppo.actor, steps=40)
    test = FlockingEnv(num_envs=20, n_agents=20, max_steps=40, seed=1234)
    before = float(measure(test, ppo.controller(), 40, 1234, snapshot_steps=()).costs.mean())
    for batch, _ in zip(collector, range(25)):
        ppo.update(batch)
    after = float(measure(test, ppo.controller(), 40, 1234, snapshot_steps=()).costs.mean())
    local = float(measure(test, LocalExpert(), 40, 1234, snapshot_steps=()).costs.mean())
    assert after < min(before, local), (before, after, local)
