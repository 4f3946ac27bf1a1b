"""The radio model: loss rate, bursts, exact delay, silent and crashed agents, the zero-fault identity."""

import pytest
import torch

from flockrl.errors import BadInput
from flockrl.keys import Aggregation
from flockrl.learn.experts import LocalExpert
from flockrl.sim.cell_list import CellListPairs
from flockrl.sim.channel import Channel, link_uniform
from flockrl.sim.comms import CommsConfig, bytes_per_packet
from flockrl.sim.decentralized import run_decentralized
from flockrl.sim.env import FlockingEnv
from flockrl.sim.flocking import features
from flockrl.sim.neighbours import DensePairs
from flockrl.sim.sampling import uniform_disc


def rollout(comms, steps=25, **kw):
    kw = {"num_envs": 2, "n_agents": 24, "max_steps": 100, "seed": 4, "v_init": 3.0, **kw}
    env = FlockingEnv(comms=comms, **kw)
    return env, env.rollout(steps, LocalExpert())


def trajectory(roll):
    keys = [("privileged", k) for k in ("position", "velocity", "local_expert_action")]
    keys += [("agents", "observation"), ("agents", "history")]
    return torch.cat([roll[:, :1].select(*keys), roll["next"].select(*keys)], dim=1)


@pytest.mark.fast
@pytest.mark.parametrize(
    "comms",
    [
        CommsConfig(),
        CommsConfig(name="lossy", loss=0.0),
        CommsConfig(name="delayed", delay=0),
        CommsConfig(name="failures", failed_agents=0, failure="crash"),
        CommsConfig(loss=0.0, burst_length=5),
    ],
)
def test_zero_faults_are_bit_identical_to_the_ideal_channel(comms):
    """A radio without faults is the ideal channel: the env carries no radio state and steps the same."""
    env_ideal, ideal = rollout(None)
    env_same, same = rollout(comms)
    assert env_same.channel is None and env_same.state_spec == env_ideal.state_spec
    keys = [("agents", k) for k in ("observation", "history", "reward")]
    keys += [("privileged", k) for k in ("position", "velocity", "expert_action", "local_expert_action")]
    for key in keys:
        assert torch.equal(same[("next", *key)], ideal[("next", *key)]), key


@pytest.mark.fast
def test_loss_rate_matches_p_and_is_independent():
    g = torch.Generator().manual_seed(0)
    pos = uniform_disc((8, 60), 100.0, g, "cpu")
    pairs = DensePairs(pos, 1.0)
    channel = Channel(CommsConfig(loss=0.3))
    key = torch.randint(0, 2**32, (8,), generator=g)
    failed = torch.zeros(8, 60, dtype=torch.bool)
    masks = torch.stack([channel.delivered(pairs, key, torch.full((8,), t), failed) for t in range(40)])
    off_diagonal = ~torch.eye(60, dtype=torch.bool).expand(40, 8, 60, 60)
    lost = ~masks[off_diagonal]
    assert abs(lost.float().mean() - 0.3) < 0.005
    # Independent in time: a loss says nothing about the next step's loss on the same link.
    a, b = ~masks[:-1], ~masks[1:]
    assert abs((a & b).float().mean() / a.float().mean() - 0.3) < 0.01
    # Independent across the two directions of a link.
    assert abs((~masks & ~masks.transpose(-1, -2)).float().mean() / 0.3 - 0.3) < 0.01


@pytest.mark.fast
def test_bursts_keep_the_rate_and_lose_packets_in_runs():
    g = torch.Generator().manual_seed(1)
    pairs = DensePairs(uniform_disc((4, 50), 100.0, g, "cpu"), 1.0)
    channel = Channel(CommsConfig(loss=0.2, burst_length=8))
    key, failed = torch.randint(0, 2**32, (4,), generator=g), torch.zeros(4, 50, dtype=torch.bool)
    lost = torch.stack([~channel.delivered(pairs, key, torch.full((4,), t), failed) for t in range(400)])
    lost = lost[:, ~torch.eye(50, dtype=torch.bool).expand(4, 50, 50)]
    assert abs(lost.float().mean() - 0.2) < 0.02
    stay = (lost[:-1] & lost[1:]).float().sum() / lost[:-1].float().sum()
    assert stay > 0.85  # within a block of 8 a lost link stays lost (7 of 8 transitions, plus new blocks)


@pytest.mark.fast
def test_dense_and_cell_list_lose_the_same_packets():
    g = torch.Generator().manual_seed(2)
    pos = uniform_disc((3, 200), 4.0, g, "cpu")
    dense, cells = DensePairs(pos, 1.0), CellListPairs(pos, 1.0)
    channel = Channel(CommsConfig(loss=0.4))
    key, step = torch.randint(0, 2**32, (3,), generator=g), torch.tensor([3, 7, 11])
    failed = torch.rand(3, 200, generator=g) < 0.1
    a = channel.delivered(dense, key, step, failed)
    b = channel.delivered(cells, key, step, failed)
    torch.testing.assert_close(cells.adjacency(b.float()), (a & (dense.sq_dist < 1.0)).float())


@pytest.mark.fast
def test_hash_is_uniform():
    u = link_uniform(torch.tensor(12345), torch.arange(1000)[:, None], torch.arange(1000)[None, :], torch.tensor(7))
    assert abs(float(u.mean()) - 0.5) < 0.002 and float(u.min()) >= 0 and float(u.max()) < 1
    counts = torch.histc(u, bins=10, min=0, max=1)
    assert (counts / u.numel() - 0.1).abs().max() < 0.002


@pytest.mark.fast
@pytest.mark.parametrize("delay", [1, 2, 5])
def test_delay_is_exact(delay):
    env, roll = rollout(CommsConfig(delay=delay), steps=12)
    states = trajectory(roll)[0]
    r, v, x = states["privileged", "position"], states["privileged", "velocity"], states["agents", "observation"]
    for n in range(12):
        m = max(0, n - delay)  # agents act on what their neighbours sent `delay` steps ago
        dense = DensePairs(r[n], 1.0, senders=r[m])
        link = (dense.sq_dist < 1.0).float()
        vel = link.sum(-1, keepdim=True) * v[n] - link @ v[m]
        w = torch.where(dense.sq_dist < 1.0, dense.sq_dist.reciprocal(), 0.0)
        d4 = torch.stack([(w * w * dense.dx).sum(-1), (w * w * dense.dy).sum(-1)], -1)
        d2 = torch.stack([(w * dense.dx).sum(-1), (w * dense.dy).sum(-1)], -1)
        torch.testing.assert_close(x[n], torch.cat([vel, d4, d2], -1), rtol=1e-4, atol=1e-3)
    assert not torch.allclose(x[5], features(r[5], v[5], 1.0), atol=1e-3)


@pytest.mark.fast
def test_silent_agents_are_never_heard_but_keep_flying():
    env, roll = rollout(CommsConfig(failed_agents=3, failure="silent", fail_step=4), steps=15, n_agents=20)
    fails = roll[:, 0]["state", "agents", "fails"]
    assert fails.sum() == 2 * 3
    states = trajectory(roll)
    for b in range(2):
        r = states[b]["privileged", "position"]
        x = states[b]["agents", "observation"]
        silent = fails[b].nonzero().flatten()
        for n in (5, 10):
            # Removing the silent agents from the flock gives the others' features exactly.
            keep = ~fails[b]
            x_without = features(r[n][keep], states[b]["privileged", "velocity"][n][keep], 1.0)
            torch.testing.assert_close(x[n][keep], x_without, rtol=1e-4, atol=1e-3)
        # They still act on their own controller: their commands move them.
        a = roll[b]["agents", "action"][6:, silent]
        assert a.abs().sum() > 0 and torch.equal(a, roll[b]["privileged", "local_expert_action"][6:, silent])
        dv = roll[b]["next", "privileged", "velocity"][6:, silent] - roll[b]["privileged", "velocity"][6:, silent]
        assert dv.abs().sum() > 0


@pytest.mark.fast
def test_crashed_agents_stop_obeying_and_transmitting():
    env, roll = rollout(CommsConfig(failed_agents=2, failure="crash", fail_step=3), steps=12, n_agents=20)
    fails = roll[:, 0]["state", "agents", "fails"]
    v, v_next = roll["privileged", "velocity"], roll["next", "privileged", "velocity"]
    crashed = fails[:, None, :, None].expand_as(v)
    assert torch.equal(v_next[:, 3:][crashed[:, 3:]], v[:, 3:][crashed[:, 3:]])  # they coast
    assert not torch.equal(v_next[:, :3][crashed[:, :3]], v[:, :3][crashed[:, :3]])  # obeyed before
    assert not torch.equal(v_next[:, 3:][~crashed[:, 3:]], v[:, 3:][~crashed[:, 3:]])


@pytest.mark.fast
@pytest.mark.parametrize("backend", ["dense", "cell_list"])
def test_history_equals_decentralized_agents_over_a_faulty_channel(backend):
    comms = CommsConfig(loss=0.3, burst_length=3, delay=2, failed_agents=2, fail_step=6)
    env, roll = rollout(comms, steps=20, num_envs=1, n_agents=18, neighbours=backend)
    states = trajectory(roll)[0]
    key = int(roll[0, 0]["state", "comms_key"])
    fails = roll[0, 0]["state", "agents", "fails"].tolist()
    reference, _ = run_decentralized(
        states["privileged", "position"].double(),
        states["privileged", "velocity"].double(),
        1.0,
        Aggregation(K=3),
        channel=env.channel,
        comms_key=key,
        fails=fails,
    )
    got = states["agents", "history"].double()
    torch.testing.assert_close(got, reference, rtol=1e-4, atol=1e-4 * float(reference.abs().max()))
    # The local expert hears the same packets: it is the fixed linear map of the features.
    x, u = states["agents", "observation"], states["privileged", "local_expert_action"]
    torch.testing.assert_close(u, (-x[..., 0:2] + 2 * x[..., 2:4] - 2 * x[..., 4:6]).clamp(-100, 100))


@pytest.mark.fast
def test_global_expert_stays_clairvoyant():
    env, roll = rollout(CommsConfig(loss=0.5, delay=3, failed_agents=4), steps=6, num_envs=1)
    ideal = FlockingEnv(num_envs=1, n_agents=24, aggregation=Aggregation(K=3), max_steps=100, seed=4)
    td = roll[:, -1]["next"].select(("privileged", "position"), ("privileged", "velocity")).clone()
    expected = ideal.reset(td, set_state=True)["privileged", "expert_action"]
    torch.testing.assert_close(roll[:, -1]["next", "privileged", "expert_action"], expected)


@pytest.mark.fast
def test_bytes_per_packet():
    assert [bytes_per_packet(K) for K in (1, 2, 3, 4)] == [16, 40, 64, 88]


@pytest.mark.fast
def test_bad_channel_parameters():
    for kwargs, match in [
        ({"loss": 1.5}, "comms.loss=1.5"),
        ({"delay": -1}, "comms.delay=-1"),
        ({"failure": "explode"}, "comms.failure='explode'"),
        ({"burst_length": 0}, "burst_length=0"),
    ]:
        with pytest.raises(BadInput, match=match):
            CommsConfig(**kwargs)
    with pytest.raises(
        BadInput, match="comms.failed_agents=30 is not allowed: expected at most the flock's scenario.n_agents=24"
    ):
        rollout(CommsConfig(failed_agents=30), steps=1)


@pytest.mark.fast
def test_float16_messages_are_what_a_neighbour_receives():
    """comms.message_dtype=float16: each agent aggregates its neighbours' messages rounded to float16
    (saturated at its largest value), its own features untouched; float32 is the ideal channel."""
    env32, full = rollout(CommsConfig(message_dtype="float32"), steps=5)
    env16, half = rollout(CommsConfig(message_dtype="float16"), steps=5)
    assert env16.channel is None and torch.equal(env32.reset()["agents", "history"], env16.reset()["agents", "history"])
    h32, h16 = full["next", "agents", "history"], half["next", "agents", "history"]
    assert torch.equal(h32[:, 0, :, 0], h16[:, 0, :, 0])  # slot 0: the agent's own features
    assert not torch.equal(h32[:, 0, :, 1:], h16[:, 0, :, 1:])  # the neighbours' slots: rounded
    # Each message is rounded by at most 2^-11 of itself (float16's 11 significant bits), so their mean by
    # at most 2^-11 of the largest message the neighbours sent (the features at reset).
    largest = full["agents", "history"][:, 0, :, 0].abs().amax()
    assert float((h32[:, 0, :, 1:] - h16[:, 0, :, 1:]).abs().max()) <= 2**-11 * float(largest)
    assert bytes_per_packet(3, "float16") == 16 + 24 and bytes_per_packet(3) == 16 + 48


def test_a_compiled_env_rounds_float16_messages_as_the_eager_one():
    """torch.compile fuses the step's kernels, and inductor keeps a fused kernel's intermediates in
    float32 unless told to emulate the casts: a compiled env must round the messages all the same."""
    comms = CommsConfig(message_dtype="float16")
    _, eager = rollout(comms, steps=6, num_envs=2, n_agents=8)
    compiled = FlockingEnv(comms=comms, num_envs=2, n_agents=8, max_steps=100, seed=4, v_init=3.0).compile()
    fused = compiled.rollout(6, LocalExpert())
    h_eager, h_fused = eager["next", "agents", "history"], fused["next", "agents", "history"]
    _, full = rollout(CommsConfig(), steps=6, num_envs=2, n_agents=8)
    rounding = float((full["next", "agents", "history"] - h_eager).abs().max())
    assert rounding > 0 and float((h_fused - h_eager).abs().max()) < rounding / 100
