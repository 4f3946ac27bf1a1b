"""The DAgger pieces are generic: mixture, schedule, collector and learner on non-flocking envs."""

import subprocess
import sys
import warnings

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.collectors import BaseCollector
from torchrl.collectors.utils import split_trajectories
from torchrl.data import Bounded, Composite, LazyTensorStorage, ReplayBuffer

from flockrl.errors import BadInput
from flockrl.keys import BETA, EXPERT_ACTED, TRAJ_IDS
from flockrl.learn.collector import DAggerCollector
from flockrl.learn.imitation import ImitationLearner
from flockrl.learn.mixture import BetaSchedule, MixturePolicy
from tests.linear_env import GAIN, LinearSystemEnv, expert_module


def constant(value):
    return TensorDictModule(
        lambda x: torch.full((*x.shape[:-1], 1), value), in_keys=["observation"], out_keys=["action"]
    )


class EarlyEndingEnv(LinearSystemEnv):
    """The linear system, with episodes of random length (3 to 12 steps, drawn at each reset) that
    end in termination, and an action bounded to [-1, 1]. The lengths are a buffer: module state,
    which the collector's state_dict keeps."""

    def __init__(self, num_envs=4, seed=0):
        super().__init__(num_envs=num_envs, episode_length=12, seed=seed)
        self.action_spec = Composite(action=Bounded(-1.0, 1.0, (num_envs, 1)), shape=(num_envs,))
        self.register_buffer("lengths", torch.zeros(num_envs, dtype=torch.int64))

    def _reset(self, td=None, **kw):
        out = super()._reset(td, **kw)
        reset = (
            td.get("_reset").reshape(-1)
            if td is not None and "_reset" in td.keys()
            else torch.ones(len(out), dtype=bool)
        )
        self.lengths[reset] = torch.randint(3, 13, (int(reset.sum()),), generator=self.rng)
        return out

    def _step(self, td):
        out = super()._step(td)
        ended = out["step_count"] >= self.lengths.unsqueeze(-1)
        out.update({"done": ended, "terminated": ended, "truncated": torch.zeros_like(ended)})
        return out


@pytest.mark.fast
def test_beta_schedule():
    s = BetaSchedule()
    torch.testing.assert_close([s.value(k) for k in range(3)], [0.993, 0.993**2, 0.993**3])
    assert s.value(10_000) == 0.5
    with pytest.raises(ValueError, match="decay=1.5"):
        BetaSchedule(decay=1.5)


@pytest.mark.fast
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


@pytest.mark.fast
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
    assert collector.episodes == 12 * 8
    assert len(fit.buffer) == 2000  # FIFO: capacity reached, oldest steps gone
    assert losses[-1] < 0.01 * losses[0]
    torch.testing.assert_close(learner.module.weight.detach(), -GAIN, atol=0.05, rtol=0.0)
    # Late rounds mostly let the learner act: the schedule reached the collector.
    assert batch[EXPERT_ACTED].float().mean() < 0.5


@pytest.mark.fast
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
    collector.update_policy_weights_(TensorDict({"module": {"weight": torch.full((1, 2), -2.0)}}))  # TorchRL's API
    batch = next(collector)
    torch.testing.assert_close(batch["action"], batch["observation"].sum(-1, keepdim=True) * -2.0)
    collector.update_policy_weights_({"module.weight": torch.full((1, 2), 1.5)})  # a state_dict
    torch.testing.assert_close(net.weight.detach(), torch.full((1, 2), 1.5))
    collector.shutdown()


@pytest.mark.fast
def test_episodes_that_end_early_fly_one_beta_each():
    """Rows hold pieces of several episodes; each trajectory has one beta, the schedule's value
    for its rank among the episodes begun (TorchRL numbers trajectories in the same order), and
    an episode running across batches keeps its beta."""
    schedule = BetaSchedule(start=1.0, decay=0.9, minimum=0.0)
    collector = DAggerCollector(
        EarlyEndingEnv(num_envs=4), expert_module(), constant(0.0), episode_length=10, schedule=schedule
    )
    batches = [next(collector) for _ in range(3)]
    whole = torch.cat(batches, 1)  # [4, 30]: each row, one env's steps in order
    ids = whole[TRAJ_IDS]
    assert (whole["next", "done"].squeeze(-1).sum(1) >= 2).all()  # early endings happened in every row
    for traj in split_trajectories(whole, trajectory_key=TRAJ_IDS).unbind(0):
        valid = traj["collector", "mask"]
        betas = traj[BETA].squeeze(-1)[valid]
        assert (betas == schedule.value(int(traj[TRAJ_IDS][0]))).all()
    begun = int(ids.max()) + 1
    assert collector.episodes == begun == collector.mixture.episodes
    # Trajectories that run across a batch boundary keep their id and their beta.
    for earlier, later in zip(batches, batches[1:]):
        same = earlier[TRAJ_IDS][:, -1] == later[TRAJ_IDS][:, 0]
        assert torch.equal(same, ~earlier["next", "done"][:, -1, 0])
        assert torch.equal(earlier[BETA][:, -1][same], later[BETA][:, 0][same])


@pytest.mark.fast
def test_total_episodes_counts_episodes_begun():
    collector = DAggerCollector(
        EarlyEndingEnv(num_envs=2), expert_module(), constant(0.0), episode_length=6, total_episodes=7
    )
    counts = [collector.episodes for _ in collector]
    assert counts[-2] < 7 <= counts[-1]  # the batch in which the 7th episode began is the last
    with pytest.raises(TypeError, match="no len"):
        len(collector)


@pytest.mark.fast
def test_the_learners_action_is_bounded_by_a_bounded_spec():
    def learner_actions(**kw):
        c = DAggerCollector(
            EarlyEndingEnv(num_envs=3),
            expert_module(),
            constant(5.0),
            episode_length=8,
            schedule=BetaSchedule(0.0, 1.0, 0.0),
            **kw,
        )
        return next(c)["action"]

    assert (learner_actions() == 1.0).all()  # the spec is Bounded(-1, 1): on by default
    assert (learner_actions(bound_learner_action=False) == 5.0).all()
    unbounded = LinearSystemEnv(num_envs=2, episode_length=4)
    c = DAggerCollector(
        unbounded, expert_module(), constant(5.0), episode_length=4, schedule=BetaSchedule(0.0, 1.0, 0.0)
    )
    assert (next(c)["action"] == 5.0).all()
    with pytest.raises(BadInput, match="bound_learner_action=True needs a Bounded action spec"):
        DAggerCollector(unbounded, expert_module(), constant(5.0), episode_length=4, bound_learner_action=True)


@pytest.mark.fast
def test_a_resume_continues_exactly():
    def collector():
        return DAggerCollector(
            EarlyEndingEnv(num_envs=3, seed=5), expert_module(), constant(0.3), episode_length=7,
            schedule=BetaSchedule(decay=0.8, minimum=0.1), seed=2,
        )  # fmt: skip

    first = collector()
    for _ in range(2):
        next(first)
    state = first.state_dict()
    expected = [next(first) for _ in range(2)]
    resumed = collector()
    resumed.load_state_dict(state)
    for want, got in zip(expected, (next(resumed) for _ in range(2))):
        assert (want == got).all()
    assert resumed.episodes == first.episodes
    with pytest.raises(BadInput, match="older flockrl"):
        resumed.load_state_dict({"episodes": 3, "carrier": {}})


@pytest.mark.fast
def test_a_torchrl_trainer_runs_dagger():
    """DAggerCollector is a TorchRL collector: torchrl.trainers.Trainer drives it, with TorchRL's
    replay-buffer hook and an imitation loss, and the learner learns the linear system."""
    from torchrl.trainers import DefaultOptimizationStepper, ReplayBufferTrainer, Trainer

    env = LinearSystemEnv(num_envs=8, episode_length=40)
    learner = TensorDictModule(nn.Linear(2, 1, bias=False), in_keys=["observation"], out_keys=["action"])
    schedule = BetaSchedule(decay=0.9, minimum=0.0)
    collector = DAggerCollector(
        env, expert_module(), learner, episode_length=40, label_key="label", schedule=schedule, total_episodes=96
    )
    assert isinstance(collector, BaseCollector)

    def imitation_loss(sample):
        prediction = learner(sample.select("observation")).get("action")
        return TensorDict({"loss_imitation": nn.functional.mse_loss(prediction, sample["label"])})

    trainer = Trainer(
        collector=collector,
        total_frames=10**9,  # the collector's total_episodes ends the run
        frame_skip=1,
        optim_steps_per_batch=50,
        loss_module=imitation_loss,
        optimizer=torch.optim.Adam(learner.parameters(), lr=0.05),
        optimization_stepper=DefaultOptimizationStepper(),
        progress_bar=False,
        seed=3,
    )
    buffer = ReplayBufferTrainer(ReplayBuffer(storage=LazyTensorStorage(2000)), batch_size=32, flatten_tensordicts=True)
    trainer.register_op("batch_process", buffer.extend)
    trainer.register_op("process_optim_batch", buffer.sample)
    with warnings.catch_warnings():
        warnings.simplefilter("error", FutureWarning)
        trainer.train()
    assert collector.episodes == 96
    torch.testing.assert_close(learner.module.weight.detach(), -GAIN, atol=0.05, rtol=0.0)


@pytest.fixture
def one_thread():
    """Small nets train several times faster on one thread of a busy machine than on two."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def test_an_mlp_imitates_a_pendulum_swing_up(one_thread):
    """README's example on torchrl.envs.PendulumEnv, at a small budget: the imitation loss falls."""
    from tests.pendulum_example import train

    _, losses = train(rounds=8, num_envs=4, updates=200, steps=100)
    assert losses[-1] < 0.4 * losses[0], losses


def test_the_reusable_components_import_without_hydra():
    """Other TorchRL projects take the env, DAgger, the learner and the GNN without the apps."""
    modules = [
        "flockrl.sim.env",
        "flockrl.learn.collector",
        "flockrl.learn.flock_rollout",
        "flockrl.learn.imitation",
        "flockrl.learn.policy",
    ]
    code = f"import sys; import {', '.join(modules)}; print('hydra' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "False"


@pytest.mark.fast
@pytest.mark.parametrize("make_env", ["early_ending", "flocking"])
def test_the_generic_rollout_gives_torchrls_collector_batches(make_env):
    """EnvRollout (the generic path) yields what torchrl.collectors.Collector yields for the same
    env and policy: every key, with its values, bit for bit, episodes that end early included."""
    from torchrl.collectors import Collector

    from flockrl.learn.env_rollout import EnvRollout
    from flockrl.learn.experts import GlobalExpert
    from flockrl.sim.env import FlockingEnv

    def make():
        if make_env == "early_ending":
            return EarlyEndingEnv(num_envs=3, seed=4), constant(0.2), 7
        return FlockingEnv(num_envs=2, n_agents=8, max_steps=6, seed=4), GlobalExpert(), 4

    env, policy, steps = make()
    collector = Collector(env, policy, frames_per_batch=env.batch_size[0] * steps, total_frames=-1,
                          auto_register_policy_transforms=False)  # fmt: skip
    env, policy, steps = make()
    rollout = EnvRollout(env, policy)
    for theirs, _ in zip(collector, range(3)):
        ours = rollout.collect(steps)
        for key in theirs.keys(True, True):
            assert torch.equal(ours.get(key), theirs.get(key)), key
    collector.shutdown()
