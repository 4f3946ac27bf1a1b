"""Large flocks at small N: the measures' sparse and dense paths agree, the cell list's blocks and
Verlet list change nothing, snapshots stay small, and a run that cannot fit is refused up front."""

import math

import pytest
import torch

import flockrl.sim.cell_list
import flockrl.sim.measures
from flockrl.app.machine.memory import Estimate, buffer_bytes, pairs_per_agent, require_fits
from flockrl.app.results import plots
from flockrl.errors import BadInput
from flockrl.keys import Aggregation
from flockrl.learn.evaluate import ControllerResult, bytes_per_agent_step, chunk_steps, measure
from flockrl.learn.experts import LocalExpert
from flockrl.sim.cell_list import CellListPairs, CellStructure, NeighbourList
from flockrl.sim.env import FlockingEnv
from flockrl.sim.measures import nearest_neighbour_distance, velocity_difference
from flockrl.sim.neighbours import DensePairs
from flockrl.sim.sampling import uniform_disc
from flockrl.sim.scenario import make_scenario
from tests.cli import run


def flocks(n_flocks, n_agents, seed=0):
    g = torch.Generator().manual_seed(seed)
    return uniform_disc((n_flocks, n_agents), n_agents**0.25, g, "cpu") + 40.0


@pytest.mark.parametrize("n_agents", [2, 3, 50, 300])
def test_nearest_neighbour_paths_agree_bit_for_bit(n_agents):
    position = flocks(3, n_agents, n_agents)
    dense = nearest_neighbour_distance(position, dense=True)
    for hint in (None, 1.0, 0.01):  # where the sparse search starts changes nothing
        assert torch.equal(nearest_neighbour_distance(position, hint, dense=False), dense)
    # Against all pairs in float64.
    d = torch.cdist(position.double(), position.double()) + torch.diag(torch.full((n_agents,), math.inf))
    torch.testing.assert_close(dense.double(), d.amin(-1), rtol=1e-6, atol=1e-6)
    assert dense.shape == (3, n_agents)


def test_nearest_neighbour_far_agents_and_shapes():
    # A lone agent 500 m from two tight clusters 1000 m apart: the sparse radius must grow for it alone.
    g = torch.Generator().manual_seed(1)
    position = torch.cat([uniform_disc((1, 400), 1.0, g, "cpu"), uniform_disc((1, 400), 1.0, g, "cpu") + 1000.0], 1)
    position = torch.cat([position, torch.tensor([[[500.0, 0.0]]])], 1)
    dense, sparse = (nearest_neighbour_distance(position, dense=d) for d in (True, False))
    assert torch.equal(dense, sparse)
    assert 499.0 < float(sparse[0, -1]) < 501.0
    # Leading dimensions (episodes x steps) and coincident agents.
    batch = flocks(6, 40).reshape(2, 3, 40, 2)
    assert torch.equal(nearest_neighbour_distance(batch, dense=False), nearest_neighbour_distance(batch, dense=True))
    assert torch.equal(nearest_neighbour_distance(torch.zeros(1, 5, 2), dense=False), torch.zeros(1, 5))
    assert torch.isinf(nearest_neighbour_distance(torch.zeros(1, 1, 2))).all()


def test_velocity_difference():
    v = torch.tensor([[[1.0, 0.0], [-1.0, 0.0], [0.0, 3.0], [0.0, -3.0]]])
    torch.testing.assert_close(velocity_difference(v), torch.tensor([2.0]))


def test_evaluation_measures_agree_on_both_paths(monkeypatch):
    env = FlockingEnv(num_envs=2, n_agents=30, aggregation=Aggregation(K=1), max_steps=12, seed=0)
    dense = measure(env, LocalExpert(), 12, seed=5, snapshot_steps=(0, 7, 12))
    monkeypatch.setattr(flockrl.sim.measures, "DENSE_MAX_AGENTS", 0)  # every flock on the cell-list search
    sparse = measure(env, LocalExpert(), 12, seed=5, snapshot_steps=(0, 7, 12))
    assert dense.min_distance.shape == dense.velocity_difference.shape == (2, 13)
    assert torch.equal(dense.min_distance, sparse.min_distance)
    assert torch.equal(dense.velocity_difference, sparse.velocity_difference)
    assert torch.equal(dense.costs, sparse.costs)
    assert sorted(dense.snapshots) == [0, 7, 12]
    # The measures of the recorded snapshots are the series' own.
    r, v = dense.snapshots[7]
    torch.testing.assert_close(nearest_neighbour_distance(r).mean(), dense.min_distance[0, 7])
    torch.testing.assert_close(velocity_difference(v), dense.velocity_difference[0, 7])


def test_cell_list_blocks_change_nothing(monkeypatch):
    position = flocks(3, 700, 3).reshape(-1, 2)
    queries = torch.tensor([0, 5, 699, 700, 1500, 2099])
    whole = [CellStructure(position, 700, 1.1), CellStructure(position, 700, 1.1, queries)]
    monkeypatch.setattr(flockrl.sim.cell_list, "CANDIDATE_BLOCK", 37)
    monkeypatch.setattr(flockrl.sim.cell_list, "QUERY_BLOCK", 11)
    blocked = [CellStructure(position, 700, 1.1), CellStructure(position, 700, 1.1, queries)]
    for a, b in zip(whole, blocked):
        assert a.row.numel() > 0
        assert torch.equal(a.row, b.row) and torch.equal(a.col, b.col) and torch.equal(a.crow, b.crow)


def test_cell_list_on_a_wide_grid_agrees_with_all_pairs():
    # Agents kilometres apart: more cells than a table of the grid is kept for, so runs come
    # from a binary search; pairs must still be exactly the dense back-end's.
    g = torch.Generator().manual_seed(2)
    position = torch.cat([uniform_disc((2, 300), 1500.0, g, "cpu"), uniform_disc((2, 300), 2.0, g, "cpu")], 1)
    cells, dense = CellListPairs(position, 1.0), DensePairs(position, 1.0)
    assert int((cells.sq_dist < 1.0).sum()) > 0
    assert torch.equal(cells.adjacency((cells.sq_dist < 1.0).float()), (dense.sq_dist < 1.0).float())


def test_verlet_list_without_skin_for_fast_agents_gives_the_same_pairs():
    g = torch.Generator().manual_seed(4)
    position = uniform_disc((2, 400), 6.0, g, "cpu")
    verlet = NeighbourList(1.0, 0.25)
    skins = []
    for step in range(12):
        speed = 0.01 if step < 4 or step >= 8 else 0.5  # slow, then far more than skin / 4 per step, then slow
        position = position + speed * torch.randn(position.shape, generator=g)
        got = verlet.pairs(position)
        skins.append(verlet._skin)
        fresh = CellListPairs(position, 1.0)
        close = got.sq_dist < 1.0
        assert sorted(zip(got.index_i[close].tolist(), got.index_j[close].tolist())) == sorted(
            zip(fresh.index_i.tolist(), fresh.index_j.tolist())
        )
    assert skins[3] == 0.25 and 0.0 in skins[4:8] and skins[-1] == 0.25


def test_snapshots_draw_at_most_max_arrows(monkeypatch, tmp_path):
    drawn = []
    quiver = plots.plt.Axes.quiver
    monkeypatch.setattr(plots.plt.Axes, "quiver", lambda ax, x, *a, **k: drawn.append(len(x)) or quiver(ax, x, *a, **k))
    g = torch.Generator().manual_seed(0)
    big = {s: (uniform_disc((20_000,), 80.0, g, "cpu"), torch.randn(20_000, 2)) for s in (0, 100)}
    results = {"gnn": ControllerResult(torch.ones(1), torch.ones(1, 2), torch.ones(1, 2), big)}
    assert plots.plot_snapshots(results, ["gnn"], tmp_path / "s.png").stat().st_size > 10_000
    assert drawn and max(drawn) <= plots.MAX_ARROWS


def test_memory_sizes():
    assert buffer_bytes(10_000, 100, 4) == 10_000 * 100 * 26 * 4  # the README's ~100 MB
    assert bytes_per_agent_step(3) == 4 * (31 + 36)
    for n_agents, steps in [(100, 200), (10_000, 200), (100_000, 200), (10**7, 199)]:
        chunk = chunk_steps(1, n_agents, 3, steps)
        assert steps % chunk == 0 and 1 <= chunk <= 100
    assert chunk_steps(1, 100_000, 3, 200) < chunk_steps(1, 10_000, 3, 200) < chunk_steps(1, 100, 3, 200)


@pytest.mark.parametrize("params", [{}, {"disc_radius": 12.0}])
def test_expected_pairs_match_a_drawn_flock(params):
    # The random flock's formula against the pairs one drawn flock has, and the count the
    # estimate falls back on for scenarios without a formula (a grid: 8 within 1.25 m inside).
    scenario = make_scenario("random_flock", n_agents=2000, **params)
    drawn = (
        float(
            CellListPairs(
                scenario.initial_state(1, torch.Generator().manual_seed(0), "cpu")["position"], 1.25
            ).sq_dist.numel()
        )
        / 2000
    )
    assert 0.7 * drawn < pairs_per_agent(scenario) < 1.3 * drawn
    grid = make_scenario("grid_radial", n_agents=2000, rows=40)
    assert 6.0 < pairs_per_agent(grid) <= 8.0


def test_estimate_beyond_memory_is_a_clear_error():
    estimate = Estimate(
        env=30 * 1024**3,
        buffer=2 * 1024**3,
        batches=0,
        advice={"env": "use fewer agents", "buffer": "b", "batches": ""},
    )
    with pytest.raises(
        BadInput, match=r"needs about 32.* GB \(env 30, buffer 2, batches 0\), .* GB are available: use"
    ):
        require_fits(estimate, available=4 * 1024**3)
    require_fits(Estimate(env=1024**2, buffer=0, batches=0, advice={}), available=4 * 1024**3)


@pytest.mark.parametrize(
    "tool,args,names",
    [
        ("flockrl-eval", ["policy=local_expert", "scenario.n_agents=1000000"], "scenario.n_agents=1000000"),
        ("flockrl-train", ["scenario.n_agents=10000", "trainer.buffer_capacity=10000000"], "trainer.buffer_capacity"),
    ],
)
def test_apps_refuse_a_run_that_cannot_fit(tool, args, names, tmp_path):
    proc = run(tool, *args, "record.enabled=false", f"hydra.run.dir={tmp_path}", ok=False, timeout=120)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    line = proc.stderr.strip().splitlines()[-1]
    assert line.startswith("flockrl: error: this run needs about ") and "GB are available" in line and names in line
    assert all(line.count(remedy) == 1 for remedy in line.split(": ", 2)[-1].split("; "))  # each said once
    assert not (tmp_path / "results.json").exists()
