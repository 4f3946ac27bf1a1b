"""The built-in scenarios: what defines each, and that each works with the env, experts and GNN."""

import math

import pytest
import torch
from torchrl.envs.utils import check_env_specs

from flockrl.keys import Aggregation
from flockrl.learn.experts import GlobalExpert, LocalExpert
from flockrl.learn.policy import AggregationGNN
from flockrl.sim.env import FlockingEnv
from flockrl.sim.flocking import features
from flockrl.sim.noise import FlockNoise
from flockrl.sim.scenario import available_scenarios, make_scenario

pytestmark = pytest.mark.fast  # the library layer: make test-fast

BUILT_IN = ["random_flock", "leaders", "grid_radial", "quadrotor_lite"]


def test_built_ins_are_registered_as_plugins():
    assert set(BUILT_IN) <= set(available_scenarios())


@pytest.mark.parametrize("name", BUILT_IN)
def test_specs_experts_and_gnn(name):
    env = FlockingEnv(name, num_envs=2, n_agents=30, aggregation=Aggregation(K=2), max_steps=12, seed=0)
    check_env_specs(env)
    for policy in (GlobalExpert(), LocalExpert(), AggregationGNN(K=2)):
        roll = env.rollout(12, policy)
        assert roll.shape == (2, 12) and torch.isfinite(roll["next", "agents", "reward"]).all()


def test_scenario_defaults():
    assert make_scenario("leaders").config.max_steps == 200
    assert make_scenario("grid_radial").config.max_steps == 500
    q = make_scenario("quadrotor_lite").config
    assert (q.radius, q.u_max, q.scale, q.spacing) == (9.0, 3.0, 6.0, 4.8)


def test_leaders_keep_their_velocity_whatever_they_are_told():
    env = FlockingEnv("leaders", num_envs=3, n_agents=40, n_leaders=2, max_steps=50, seed=1)
    roll = env.rollout(50)  # random commands up to +-u_max
    leader = roll[:, 0]["privileged", "leader"]
    assert leader.sum() == 3 * 2
    v0 = roll[:, :1]["privileged", "velocity"]
    v = roll["next", "privileged", "velocity"]
    lead = leader[:, None, :, None].expand_as(v)
    assert torch.equal(v[lead], v0.expand_as(v)[lead])
    assert not torch.allclose(v[~lead], v0.expand_as(v)[~lead])
    # One shared (v, v) per flock.
    lv = roll[:, 0]["privileged", "velocity"][leader].view(3, 2, 2)
    assert torch.equal(lv[..., 0], lv[..., 1]) and torch.equal(lv[:, 0], lv[:, 1])


def test_grid_start_is_a_grid_moving_toward_its_centroid():
    env = FlockingEnv("grid_radial", num_envs=2, n_agents=100, seed=2)
    td = env.reset()
    r, v = td["privileged", "position"], td["privileged", "velocity"]
    xs, ys = r[0, :, 0].unique(), r[0, :, 1].unique()
    assert len(ys) == 10 and len(xs) == 10
    torch.testing.assert_close(xs.diff(), torch.full((9,), 0.8))
    bias = v - 0.5 * (r.mean(-2, keepdim=True) - r)  # what is left is the shared bias
    torch.testing.assert_close(bias, bias[:, :1].expand_as(bias))
    assert not torch.allclose(bias[0, 0], bias[1, 0])  # drawn per flock
    assert (bias.abs() <= 1.0).all()


def test_quadrotor_dt_has_the_stated_mean_and_spread():
    s = make_scenario("quadrotor_lite")
    flocks = FlockNoise(torch.arange(200_000), torch.zeros(200_000, dtype=torch.int64))  # over flocks
    steps = FlockNoise(torch.full((200_000,), 12345), torch.arange(200_000))  # over one flock's steps
    for noise in (flocks, steps):
        dt = s.draw_dt(200_000, noise, "cpu")
        assert abs(float(dt.mean()) - 0.12) < 2e-4 and abs(float(dt.std()) - 0.018) < 2e-4
    env = FlockingEnv("quadrotor_lite", num_envs=4, n_agents=16, max_steps=30, seed=0)
    steps = env.rollout(30, GlobalExpert())["next", "dt"]
    assert steps.std() > 0.005 and abs(float(steps.mean()) - 0.12) < 0.01


@pytest.mark.parametrize("vehicle", ["quadrotor", "point_mass"])
def test_quadrotor_attitude_lag(vehicle):
    env = FlockingEnv(
        "quadrotor_lite", vehicle=vehicle, num_envs=1, n_agents=9, max_steps=40, seed=3, v_init=0.0, dt_std=0.0
    )
    td = env.reset()
    command = torch.tensor([0.2, -0.1])  # policy units: l * command = (1.2, -0.6) m/s^2, inside the clip
    velocities = [td["privileged", "velocity"][0, 0]]
    for _ in range(8):
        td["agents", "action"] = command.expand(1, 9, 2).clone()
        td = env.step(td)["next"]
        velocities.append(td["privileged", "velocity"][0, 0])
    acceleration = torch.stack(velocities).diff(dim=0) / 0.12
    target = 6.0 * command
    if vehicle == "point_mass":
        torch.testing.assert_close(acceleration, target.expand(8, 2), rtol=1e-4, atol=1e-4)
    else:
        n = torch.arange(1, 9, dtype=torch.float32)[:, None]
        lagged = target * (1 - math.exp(-0.12 / 0.2) ** n)  # attitude after n first-order steps
        torch.testing.assert_close(acceleration, lagged, rtol=1e-3, atol=1e-4)
        assert acceleration[0].abs().max() < 0.5 * target.abs().max()  # the lag bites at first


@pytest.mark.parametrize("vehicle,delay", [("quadrotor", 1), ("point_mass", 0)])
def test_quadrotor_observations_arrive_a_step_late(vehicle, delay):
    env = FlockingEnv("quadrotor_lite", vehicle=vehicle, num_envs=1, n_agents=9, max_steps=40, seed=3, dt_std=0.0)
    td = env.reset()
    spread = torch.linspace(-0.4, 0.4, 9)[None, :, None].expand(1, 9, 2)  # agents drift apart
    states, observations = [td["privileged"].select("position", "velocity").clone()], []
    for _ in range(6):
        td["agents", "action"] = spread.clone()
        td = env.step(td)["next"]
        states.append(td["privileged"].select("position", "velocity").clone())
        observations.append(td["agents", "observation"])
    for n in range(2, 7):
        seen = states[n - delay]
        x = features(seen["position"] / 6.0, seen["velocity"] / 6.0, 9.0 / 6.0)
        torch.testing.assert_close(observations[n - 1], x, rtol=1e-4, atol=1e-4)
        if delay:
            now = features(states[n]["position"] / 6.0, states[n]["velocity"] / 6.0, 9.0 / 6.0)
            assert not torch.allclose(observations[n - 1], now, rtol=1e-3, atol=1e-3)
