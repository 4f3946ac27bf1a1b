"""FlockingEnv: specs, the causal history, seeding, partial resets, TorchRL interop, bad input."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.envs.utils import check_env_specs

from flockrl.keys import Aggregation
from flockrl.learn.experts import GlobalExpert, LocalExpert
from flockrl.sim.decentralized import run_decentralized
from flockrl.sim.env import FlockingEnv
from flockrl.sim.flocking import velocity_variance
from flockrl.sim.neighbours import DensePairs


def trajectory(roll):
    """The states x_0 .. x_T of a rollout ``[B, T]`` as ``[B, T + 1]``."""
    keys = [("privileged", "position"), ("privileged", "velocity"), ("agents", "observation"), ("agents", "history")]
    return torch.cat([roll[:, :1].select(*keys), roll["next"].select(*keys)], dim=1)


def small_env(**kw):
    kw = {"num_envs": 2, "n_agents": 12, "max_steps": 30, "seed": 0, **kw}
    return FlockingEnv(**kw)


@pytest.mark.fast
@pytest.mark.parametrize("B,N,K", [(1, 5, 1), (3, 12, 3), (2, 40, 4), (2, 300, 2)])
def test_check_env_specs(B, N, K):
    env = FlockingEnv(num_envs=B, n_agents=N, aggregation=Aggregation(K=K), max_steps=10, seed=1)
    check_env_specs(env)
    td = env.reset()
    assert td["agents", "history"].shape == (B, N, K, 6)
    assert env.backend == ("dense" if N <= 256 else "cell_list")


@pytest.mark.fast
def test_history_is_causal_recursion():
    """Slot k at step n is S_n S_(n-1) ... S_(n-k+1) x_(n-k), newest graph applied last."""
    env = small_env(num_envs=1, n_agents=15, aggregation=Aggregation(K=4), v_init=4.0)
    roll = env.rollout(6, GlobalExpert(), break_when_any_done=False)
    states = trajectory(roll)[0]  # x_0 .. x_6
    pos, x, hist = states["privileged", "position"], states["agents", "observation"], states["agents", "history"]
    shifts = []
    for p in pos:
        adj = (DensePairs(p, 1.0).sq_dist < 1.0).float()
        shifts.append(adj / adj.sum(-1, keepdim=True).clamp(min=1))
    n = 5
    for k in range(4):
        y = x[n - k]
        for m in range(n - k + 1, n + 1):  # S_(n-k+1) first, S_n last
            y = shifts[m] @ y
        torch.testing.assert_close(hist[n, :, k], y, rtol=1e-4, atol=1e-4)
    # At reset only slot 0 is filled.
    assert (hist[0, :, 1:] == 0).all()


@pytest.mark.fast
@pytest.mark.parametrize("shift", ["mean", "sum"])
@pytest.mark.parametrize("backend", ["dense", "cell_list"])
def test_history_equals_decentralized_agents(shift, backend):
    env = small_env(num_envs=1, n_agents=20, aggregation=Aggregation(4, shift), neighbours=backend, v_init=4.0)
    roll = env.rollout(25, LocalExpert(), break_when_any_done=False)
    states = trajectory(roll)[0]
    pos, vel = states["privileged", "position"], states["privileged", "velocity"]
    adjacency = [(DensePairs(p, 1.0).sq_dist < 1.0) for p in pos]
    changes = sum(int((a != b).sum()) for a, b in zip(adjacency, adjacency[1:]))
    assert changes > 0, "the graph must change during the rollout for this test to mean something"
    reference, _ = run_decentralized(pos.double(), vel.double(), 1.0, Aggregation(4, shift))
    got = states["agents", "history"].double()
    torch.testing.assert_close(got, reference, rtol=1e-4, atol=1e-4 * float(reference.abs().max()))


@pytest.mark.fast
def test_reward_is_minus_variance_and_done_at_max_steps():
    env = small_env(max_steps=7)
    roll = env.rollout(7, GlobalExpert(), break_when_any_done=False)
    vel = roll["next", "privileged", "velocity"]
    torch.testing.assert_close(roll["next", "agents", "reward"][..., 0, 0], -velocity_variance(vel))
    assert roll["next", "done"][:, :-1].sum() == 0 and roll["next", "truncated"][:, -1].all()
    assert not roll["next", "terminated"].any()
    assert (roll["next", "step_count"][:, -1] == 7).all()


@pytest.mark.fast
def test_dynamics_follow_the_command():
    env = small_env(dt=0.05)
    td = env.reset()
    u = torch.randn(2, 12, 2, generator=torch.Generator().manual_seed(0))
    td["agents", "action"] = u
    out = env.step(td)["next"]
    r, v = td["privileged", "position"], td["privileged", "velocity"]
    torch.testing.assert_close(out["privileged", "position"], r + 0.05 * v + 0.5 * 0.05**2 * u)
    torch.testing.assert_close(out["privileged", "velocity"], v + 0.05 * u)
    # Commands saturate at u_max per axis.
    td["agents", "action"] = torch.full((2, 12, 2), 1e4)
    out = env.step(td)["next"]
    torch.testing.assert_close(out["privileged", "velocity"], v + 0.05 * 100.0)


@pytest.mark.fast
def test_same_seed_same_rollout_bit_for_bit():
    rolls = []
    for _ in range(2):
        env = small_env(seed=123)
        rolls.append(env.rollout(40, GlobalExpert(), break_when_any_done=False))
    assert (rolls[0] == rolls[1]).all()
    other = small_env(seed=124).rollout(5, GlobalExpert())
    assert not torch.equal(other["privileged", "position"], rolls[0][:, :5]["privileged", "position"])
    # set_seed on a live env replays too.
    env = small_env(seed=5)
    env.set_seed(123)
    again = env.rollout(40, GlobalExpert(), break_when_any_done=False)
    assert (again == rolls[0]).all()


@pytest.mark.fast
def test_partial_reset_touches_only_the_reset_flocks():
    env = small_env(num_envs=4)
    td = env.rollout(5, GlobalExpert(), break_when_any_done=False)[..., -1]["next"].clone()
    before = td.clone()
    td["_reset"] = torch.tensor([[True], [False], [False], [True]])
    after = env.reset(td, set_state=False)  # new flocks, not the given state
    for b in (1, 2):
        assert (after[b] == before[b]).all()
    for b in (0, 3):
        assert not torch.equal(after[b]["privileged", "position"], before[b]["privileged", "position"])
        assert int(after[b]["step_count"]) == 0
        assert (after[b]["agents", "history"][:, 1:] == 0).all()


@pytest.mark.fast
def test_reset_to_a_given_state():
    env = small_env()
    start = env.reset()
    pos, vel = start["privileged", "position"] + 1.0, start["privileged", "velocity"] * 0.5
    given = TensorDict({"privileged": TensorDict({"position": pos, "velocity": vel}, [2, 12])}, [2])
    td = env.reset(given, set_state=True)
    torch.testing.assert_close(td["privileged", "position"], pos)
    x0, x = start["agents", "observation"], td["agents", "observation"]
    torch.testing.assert_close(x[..., 2:], x0[..., 2:], rtol=1e-4, atol=1e-3)  # translation-invariant
    torch.testing.assert_close(x[..., :2], 0.5 * x0[..., :2])


@pytest.mark.fast
def test_rollout_and_collector_with_experts():
    env = small_env(max_steps=10)
    collector = Collector(env, LocalExpert(), frames_per_batch=2 * 20, total_frames=2 * 40)
    batches = list(collector)
    collector.shutdown()
    assert len(batches) == 2 and batches[0].shape == (2, 20)
    b = batches[0]
    torch.testing.assert_close(b["agents", "action"], b["privileged", "local_expert_action"])
    assert b["next", "done"].sum() == 2 * 2  # two episodes of 10 steps per flock


def test_global_expert_beats_local_expert():
    env = FlockingEnv(num_envs=4, n_agents=50, max_steps=200, seed=0)
    costs = {}
    for name, policy in [("global", GlobalExpert()), ("local", LocalExpert())]:
        env.set_seed(7)
        roll = env.rollout(200, policy)
        costs[name] = float(-roll["next", "agents", "reward"][..., 0, 0].sum(-1).mean())
    assert costs["global"] < costs["local"]


@pytest.mark.fast
@pytest.mark.parametrize(
    "kwargs,match",
    [
        ({"n_agents": 1}, "n_agents=1"),
        ({"n_agents": 2}, "n_agents=2"),  # the random flock needs 3
        ({"radius": 0.0}, "radius=0.0"),
        ({"radius": -1.0}, "radius=-1.0"),
        ({"rho": 0.0}, "rho=0.0"),
        ({"dt": 0.0}, "dt=0.0"),
        ({"neighbours": "gpu"}, "neighbours='gpu' is not allowed"),
        ({"aggregation": 3}, "aggregation=3"),
        ({"num_envs": 0}, "num_envs=0"),
        ({"v_init": -1.0}, "v_init=-1.0"),
        ({"bogus": 1}, r"no parameter\(s\) \['bogus'\]"),
    ],
)
def test_bad_parameters_are_named(kwargs, match):
    with pytest.raises(ValueError, match=match):
        FlockingEnv(**{"n_agents": 10, **kwargs})


@pytest.mark.fast
@pytest.mark.parametrize("kwargs,match", [({"K": 0}, "K=0"), ({"K": 2.5}, "K=2.5"), ({"shift": "max"}, "shift='max'")])
def test_bad_aggregations_are_named(kwargs, match):
    with pytest.raises(ValueError, match=match):
        Aggregation(**kwargs)


@pytest.mark.fast
def test_unknown_scenario_lists_the_available_ones():
    with pytest.raises(ValueError, match="unknown scenario name 'nope'.*random_flock"):
        FlockingEnv("nope")


@pytest.mark.fast
def test_non_finite_action_and_unsampleable_start():
    env = small_env()
    td = env.reset()
    td["agents", "action"] = torch.zeros(2, 12, 2)
    td["agents", "action"][1, 3, 0] = float("nan")
    with pytest.raises(ValueError, match=r"non-finite action 'action' in flock\(s\) \[1\]"):
        env.step(td)
    bad = FlockingEnv(n_agents=30, radius=0.2, init_method="flock", init_max_tries=2000)
    with pytest.raises(ValueError, match="could not sample"):
        bad.reset()
    given = TensorDict(
        {
            "agents": TensorDict(
                {"position": torch.full((2, 12, 2), float("inf")), "velocity": torch.zeros(2, 12, 2)}, [2, 12]
            )
        },
        [2],
    )
    with pytest.raises(ValueError, match="non-finite initial state 'position'"):
        env.reset(given, set_state=True)


@pytest.mark.parametrize("rho", [None, 0.8])
def test_compiled_step_matches_eager(rho):
    # torch.compile's vectorized CPU code once summed a masked weight wrongly here: keep a check.
    eager = FlockingEnv(num_envs=2, n_agents=40, rho=rho, aggregation=Aggregation(K=3), max_steps=30, seed=3)
    compiled = FlockingEnv(
        num_envs=2, n_agents=40, rho=rho, aggregation=Aggregation(K=3), max_steps=30, seed=3, compile=True
    )
    a = eager.rollout(30, GlobalExpert())
    b = compiled.rollout(30, GlobalExpert())
    for key in [("privileged", "position"), ("privileged", "velocity"), ("agents", "history")] + [
        ("privileged", "expert_action"),
        ("privileged", "local_expert_action"),
    ]:
        scale = float(a[("next", *key)].abs().max())
        torch.testing.assert_close(b[("next", *key)], a[("next", *key)], rtol=1e-4, atol=1e-5 * scale)


@pytest.mark.fast
def test_transforms_rewrite_observations_without_touching_the_dynamics():
    """The carried state lives under "state" (env.state_spec): a TorchRL transform stack that
    normalizes the history in place, drops an observation, counts steps and sums rewards leaves
    the flock's trajectory bit for bit what it is without transforms."""
    from torchrl.envs import Compose, ExcludeTransform, ObservationNorm, RewardSum, StepCounter, TransformedEnv

    def base():
        return FlockingEnv(num_envs=2, n_agents=15, max_steps=20, seed=3)

    env = TransformedEnv(
        base(),
        Compose(
            ObservationNorm(loc=5.0, scale=3.0, in_keys=[("agents", "history")], standard_normal=True),
            ExcludeTransform(("agents", "observation")),
            StepCounter(max_steps=20),
            RewardSum(in_keys=[("agents", "reward")], out_keys=[("agents", "episode_reward")]),
        ),
    )
    check_env_specs(env)
    env.set_seed(3)
    got = env.rollout(20, GlobalExpert(), break_when_any_done=False)
    want = base().rollout(20, GlobalExpert(), break_when_any_done=False)
    for key in ("position", "velocity", "expert_action"):
        assert torch.equal(got["next", "privileged", key], want["next", "privileged", key]), key
    torch.testing.assert_close(got["next", "agents", "history"] * 3.0 + 5.0, want["next", "agents", "history"])
    assert ("agents", "observation") not in got.keys(True)
    rewards = want["next", "agents", "reward"].sum(1)
    torch.testing.assert_close(got["next", "agents", "episode_reward"][:, -1], rewards)
    assert env.base_env.group_map == {"agents": [f"agent_{i}" for i in range(15)]}


@pytest.mark.fast
def test_state_is_declared_and_step_needs_it():
    env = small_env()
    assert set(env.state_spec["state", "agents"].keys()) == {"position", "velocity", "history"}
    td = env.reset()
    action_only = TensorDict({"agents": TensorDict({"action": torch.zeros(2, 12, 2)}, [2, 12])}, [2])
    with pytest.raises(ValueError, match="needs the carried state under 'state'"):
        env.step(action_only)
    td["agents", "action"] = torch.zeros(2, 12, 2)
    assert env.step(td)["next", "step_count"].eq(1).all()
