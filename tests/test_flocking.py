"""The flocking formulas against a hand-computed three-agent flock, and the back-ends against each other."""

import math

import pytest
import torch

from flockrl.sim.cell_list import CellListPairs
from flockrl.sim.flocking import (
    features,
    global_expert,
    local_expert,
    neighbour_count,
    point_mass_step,
    velocity_variance,
)
from flockrl.sim.neighbours import DensePairs
from flockrl.sim.sampling import offending_agents, sample_flock_positions, uniform_disc

# r1 - r2 = (-0.5, 0): neighbours. r2 - r3 = (0, -0.9): neighbours. |r1 - r3| = 1.0296 > R = 1.
POS = torch.tensor([[0.0, 0.0], [0.5, 0.0], [0.5, 0.9]])
VEL = torch.tensor([[1.0, 0.0], [0.0, 1.0], [-1.0, -1.0]])  # mean velocity (0, 0)
A = 0.9 / 0.81**2  # |d23| / s23^2
B = 0.9 / 0.81  # |d23| / s23


def close(a, b):
    torch.testing.assert_close(a, torch.tensor(b, dtype=torch.float32), rtol=1e-5, atol=1e-5)


@pytest.mark.fast
@pytest.mark.parametrize("backend", ["dense", "cell_list"])
def test_features_by_hand(backend):
    x = features(POS, VEL, radius=1.0, backend=backend)
    close(x, [[1, -1, -8, 0, -2, 0], [0, 3, 8, -A, 2, -B], [-1, -2, 0, A, 0, B]])
    close(neighbour_count(POS, 1.0, backend), [1, 2, 1])


@pytest.mark.fast
@pytest.mark.parametrize("backend", ["dense", "cell_list"])
def test_experts_by_hand(backend):
    # grad U(r_i, r_j) = -2 d/s^2 + 2 d/s. Pair 12: (12, 0) for agent 1; pair 23: (0, 2A - 2B) for agent 2.
    g = 2 * A - 2 * B
    close(global_expert(POS, VEL, 1.0, backend=backend), [[-3 - 12, 0], [12, -3 - g], [3, 3 + g]])
    close(local_expert(POS, VEL, 1.0, backend=backend), [[-1 - 12, 1], [12, -3 - g], [1, 2 + g]])
    # Saturation per axis.
    close(global_expert(POS, VEL, 1.0, u_max=10.0, backend=backend), [[-10, 0], [10, -3 - g], [3, 3 + g]])


@pytest.mark.fast
@pytest.mark.parametrize("backend", ["dense", "cell_list"])
def test_rho_separate_from_radius(backend):
    # rho = 0.7 < R: pair 23 (0.9 m) leaves both potentials but stays a neighbour for the velocity term.
    close(global_expert(POS, VEL, 1.0, rho=0.7, backend=backend), [[-15, 0], [12, -3], [3, 3]])
    close(local_expert(POS, VEL, 1.0, rho=0.7, backend=backend), [[-13, 1], [12, -3], [1, 2]])
    # rho = 1.1 > R: pair 13 (1.0296 m) enters the global expert's potential only.
    d13 = POS[0] - POS[2]
    s13 = float(d13 @ d13)
    g13 = (-2 / s13**2 + 2 / s13) * d13
    g = 2 * A - 2 * B
    expected = torch.tensor([[-15.0, 0.0], [12, -3 - g], [3, 3 + g]])
    expected[0] -= g13
    expected[2] += g13
    torch.testing.assert_close(global_expert(POS, VEL, 1.0, rho=1.1, backend=backend), expected)
    close(local_expert(POS, VEL, 1.0, rho=1.1, backend=backend), [[-13, 1], [12, -3 - g], [1, 2 + g]])


@pytest.mark.fast
def test_local_expert_is_linear_in_features():
    g = torch.Generator().manual_seed(3)
    pos = uniform_disc((4, 60), 2.8, g, "cpu")
    vel = torch.randn(4, 60, 2, generator=g) * 3
    x = features(pos, vel, 1.0)
    expected = (-x[..., 0:2] + 2 * x[..., 2:4] - 2 * x[..., 4:6]).clamp(-100, 100)
    torch.testing.assert_close(local_expert(pos, vel, 1.0), expected)


@pytest.mark.fast
def test_global_velocity_term_is_through_the_mean():
    # Far-apart agents: no potential; u*_i = -sum_j (v_i - v_j) = -N (v_i - mean v).
    pos = torch.tensor([[0.0, 0.0], [5.0, 0.0], [0.0, 7.0], [9.0, 9.0]])
    vel = torch.randn(4, 2, generator=torch.Generator().manual_seed(0))
    explicit = -(vel[:, None, :] - vel[None, :, :]).sum(1)
    torch.testing.assert_close(global_expert(pos, vel, 1.0), explicit)


@pytest.mark.fast
def test_variance_and_dynamics():
    close(velocity_variance(VEL), 4 / 3)
    u = torch.tensor([[1.0, 2.0], [0.0, 0.0], [-4.0, 0.5]])
    r, v = point_mass_step(POS, VEL, u, 0.1)
    torch.testing.assert_close(r, POS + 0.1 * VEL + 0.005 * u)
    torch.testing.assert_close(v, VEL + 0.1 * u)


@pytest.mark.fast
def test_leading_batch_dimensions():
    g = torch.Generator().manual_seed(1)
    pos = uniform_disc((2, 3, 40), 2.5, g, "cpu")
    vel = torch.randn(2, 3, 40, 2, generator=g)
    x = features(pos, vel, 1.0)
    assert x.shape == (2, 3, 40, 6)
    torch.testing.assert_close(x[1, 2], features(pos[1, 2], vel[1, 2], 1.0))
    torch.testing.assert_close(features(pos, vel, 1.0, backend="cell_list"), x, rtol=1e-4, atol=1e-3)


@pytest.mark.parametrize("n_agents", [3, 50, 300, 2000])
def test_backends_agree(n_agents):
    g = torch.Generator().manual_seed(n_agents)
    flocks = 2 if n_agents < 2000 else 1
    pos = uniform_disc((flocks, n_agents), n_agents**0.25, g, "cpu") + 40.0  # far from the origin
    vel = torch.randn(flocks, n_agents, 2, generator=g) * 3
    dense = DensePairs(pos, 1.2)
    cells = CellListPairs(pos, 1.2)
    w = (dense.sq_dist < 1.0).float()
    assert int(w.sum()) == int((cells.sq_dist < 1.0).sum())
    torch.testing.assert_close(cells.adjacency((cells.sq_dist < 1.0).float()), w)
    for fn, kw in [(features, {}), (global_expert, {"rho": 1.2}), (local_expert, {"rho": 0.8})]:
        a = fn(pos, vel, 1.0, backend="dense", **kw)
        b = fn(pos, vel, 1.0, backend="cell_list", **kw)
        # The d/s^2 sums reach 1e4 where agents are 0.1 m apart: compare relative to their scale.
        torch.testing.assert_close(b, a, rtol=1e-4, atol=1e-4 * float(a.abs().max()))


@pytest.mark.fast
def test_cell_list_queries_are_the_rows_of_the_full_list():
    g = torch.Generator().manual_seed(0)
    pos = uniform_disc((3, 500), 5.0, g, "cpu")
    full = CellListPairs(pos, 1.0)
    queries = torch.tensor([0, 7, 499, 500, 1234, 1499])
    part = CellListPairs(pos, 1.0, queries=queries)
    rows = torch.isin(full.index_i, queries)
    assert sorted(zip(part.index_i.tolist(), part.index_j.tolist())) == sorted(
        zip(full.index_i[rows].tolist(), full.index_j[rows].tolist())
    )


@pytest.mark.parametrize("n_agents,method", [(20, "flock"), (100, "flock"), (100, "agent"), (3000, "auto")])
def test_initial_positions_obey_the_rule(n_agents, method):
    g = torch.Generator().manual_seed(0)
    disc = n_agents**0.25
    pos = sample_flock_positions(3, n_agents, disc, 1.0, 0.1, method, g)
    assert pos.shape == (3, n_agents, 2)
    assert not offending_agents(pos, 1.0, 0.1).any()
    assert (pos.norm(dim=-1) <= disc + 1e-5).all()


def test_whole_flock_rejection_is_uniform_conditioned():
    # Exact rejection keeps the disc's radial law among accepted flocks except where the rule
    # bites: with a rule that always holds (R huge, no min distance) it is the plain disc law.
    g = torch.Generator().manual_seed(0)
    pos = sample_flock_positions(400, 10, 2.0, 100.0, 0.0, "flock", g)
    r2 = pos.norm(dim=-1).square() / 4.0  # uniform on [0, 1] for a uniform disc
    assert abs(float(r2.mean()) - 0.5) < 0.02
    assert abs(float((r2 < 0.25).float().mean()) - 0.25) < 0.02


def test_impossible_rule_is_a_clear_error():
    with pytest.raises(ValueError, match="could not sample"):
        sample_flock_positions(1, 30, 50.0, 0.2, 0.1, "flock", torch.Generator().manual_seed(0), max_tries=200)
    with pytest.raises(ValueError, match="rounds of redrawing"):
        # 400 agents with 0.1 m exclusion cannot fit a 0.5 m disc (a round of redrawing them takes ~0.5 s).
        sample_flock_positions(1, 400, 0.5, 1.0, 0.1, "agent", torch.Generator().manual_seed(0), max_tries=3)


@pytest.mark.fast
def test_sampling_bad_arguments():
    with pytest.raises(ValueError, match="init_method='nope'"):
        sample_flock_positions(1, 10, 1.0, 1.0, method="nope")
    with pytest.raises(ValueError, match="n_agents=2"):
        sample_flock_positions(1, 2, 1.0, 1.0)
    assert math.isfinite(float(sample_flock_positions(1, 3, 0.5, 1.0).sum()))
