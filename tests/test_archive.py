"""The MCAP archive: bit-exact round trips, generic readers, crash recovery, damage, filters, the apps."""

import io
import json
import resource
import signal
import subprocess
import sys
import warnings
from collections import Counter
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np
import pytest
import torch
from mcap.data_stream import ReadDataStream
from mcap.reader import make_reader
from mcap.records import Chunk, Message
from mcap.stream_reader import breakup_chunk
from mcap_protobuf.decoder import DecoderFactory
from torchrl.data import LazyTensorStorage, ReplayBuffer

from flockrl.archive import (
    ArchiveDamageWarning,
    ArchiveWriter,
    CorruptArchive,
    Recorder,
    archive_info,
    cli,
    foxglove,
    iter_episodes,
    load_into_buffer,
    read_archive,
    schemas,
    validate_archive,
)
from flockrl.errors import BadInput
from flockrl.keys import EXPERT_ACTED, EXPERT_ACTION, Aggregation
from flockrl.learn.collector import DAggerCollector
from flockrl.learn.evaluate import measure
from flockrl.learn.experts import GlobalExpert, LocalExpert
from flockrl.learn.policy import AggregationGNN
from flockrl.sim.env import FlockingEnv
from flockrl.sim.neighbours import pairs_within
from tests.cli import BIN, run
from tests.tiny import tiny_preset

RECORDED = [
    ("privileged", "position"),
    ("privileged", "velocity"),
    ("agents", "action"),
    ("privileged", "expert_action"),
    ("agents", "history"),
    ("next", "agents", "reward"),
    ("next", "done"),
    ("next", "terminated"),
    ("next", "truncated"),
    ("next", "dt"),
    "step_count",
    "expert_acted",
]


def recorder(writer, env, source="rollout", **kwargs):
    kwargs = {"expert_acts": True, "aggregation": env.aggregation, **kwargs}
    return Recorder(
        writer,
        env.scenario,
        source=source,
        policy="global_expert",
        label_key=EXPERT_ACTION,
        episode_steps=env.max_steps,
        **kwargs,
    )


def record_rollouts(path, rounds=3, num_envs=2, n_agents=10, steps=8, seed=0, scenario="random_flock", **kwargs):
    """``rounds`` rollouts of ``num_envs`` expert episodes into ``path``; returns them, ``[B, T]`` each."""
    env = FlockingEnv(
        scenario, num_envs=num_envs, n_agents=n_agents, max_steps=steps, aggregation=Aggregation(K=2), seed=seed
    )
    batches = []
    with ArchiveWriter(path, metadata={"seed": seed}, **kwargs) as writer:
        record = recorder(writer, env)
        for _ in range(rounds):
            batches.append(record(env.rollout(steps, GlobalExpert())))
    return batches


@pytest.fixture(scope="module")
def archive(tmp_path_factory):
    path = tmp_path_factory.mktemp("archive") / "rollouts.mcap"
    return path, record_rollouts(path)


@contextmanager
def deadline(seconds):
    """Fail, rather than hang, if the block takes longer than ``seconds``."""

    def stop(*_):
        raise TimeoutError(f"took longer than {seconds} s")

    old = signal.signal(signal.SIGALRM, stop)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)


def assert_same_episodes(episodes, batches):
    """``episodes`` are the first episodes of ``batches`` (rounds of ``[B, T]``), bit for bit."""
    expected = [row for batch in batches for row in batch.unbind(0)]
    assert len(episodes) <= len(expected)
    for got, want in zip(episodes, expected):
        for key in RECORDED:
            if key in want.keys(True):
                assert torch.equal(got[key], want[key]), key


# ------------------------------------------------------------------------ round trips
def test_dagger_rounds_round_trip_bit_exact(tmp_path):
    env = FlockingEnv("leaders", num_envs=2, n_agents=12, max_steps=10, aggregation=Aggregation(K=3), seed=4)
    path = tmp_path / "dagger.mcap"
    with ArchiveWriter(path, config_yaml="seed: 4\n") as writer:
        record = recorder(writer, env, source="dagger", expert_acts=None)
        collector = DAggerCollector(env, GlobalExpert(), AggregationGNN(K=3), episode_length=10, postproc=record)
        batches = [next(collector).clone() for _ in range(3)]
        collector.shutdown()
    expert_acted = torch.cat([b[EXPERT_ACTED] for b in batches])
    assert expert_acted.any() and not expert_acted.all()  # both policies acted: the flag is carried
    td = read_archive(path)
    ref = torch.cat(batches)
    assert td.batch_size == (6, 10)
    for key in [*RECORDED, "beta", ("privileged", "leader")]:
        assert td[key].dtype == ref[key].dtype and torch.equal(td[key], ref[key]), key
    assert td["episode"][:, 0, 0].tolist() == list(range(6))
    assert torch.equal(td["agents", "history"][..., 0, :], ref["agents", "observation"])


def test_chunked_evaluation_round_trip(tmp_path):
    """Evaluation collects 150-step episodes in chunks of 75: each episode is still one, whole."""
    env = FlockingEnv(num_envs=2, n_agents=10, max_steps=150, aggregation=Aggregation(K=1), seed=0)
    path = tmp_path / "eval.mcap"
    with ArchiveWriter(path) as writer:
        result = measure(env, LocalExpert(), 150, seed=5, snapshot_steps=(), postproc=recorder(writer, env))
    td = read_archive(path)
    assert td.batch_size == (2, 150)
    assert td["step_count"][..., 0].tolist() == [list(range(150))] * 2
    assert td["next", "done"][:, -1].all() and not td["next", "done"][:, :-1].any()
    costs = -td["next", "agents", "reward"][..., 0, 0].double().sum(-1)
    torch.testing.assert_close(costs.float(), result.costs)
    episodes = [json.loads(m.data) for _, _, m in make_reader(open(path, "rb")).iter_messages([schemas.EPISODES_TOPIC])]
    assert [e["steps"] for e in episodes] == [150, 150] and (episodes[0]["K"], episodes[0]["shift"]) == (1, "mean")


# ----------------------------------------------------------------- generic readers
def test_a_generic_reader_decodes_every_message_from_the_file_alone(archive):
    path, batches = archive
    decoded = Counter()
    first_step = None
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        for schema, channel, message in reader.iter_messages():
            if channel.message_encoding == "json":
                assert schema.encoding == "jsonschema"
                value = json.loads(message.data)
            else:
                value = DecoderFactory().decoder_for(channel.message_encoding, schema)(message.data)
            decoded[channel.topic] += 1
            if channel.topic == schemas.TRAINING_TOPIC and first_step is None:
                first_step = value
            if channel.topic == schemas.AGENTS_TOPIC:
                assert [f.name for f in value.fields] == ["x", "y", "speed"] and value.point_stride == 12
                assert len(value.data) == 12 * 10
            if channel.topic == schemas.SCENE_TOPIC:
                assert [e.id for e in value.entities] == ["flock"]
                velocities = value.entities[0].lines[0]
                assert len(velocities.points) == len(velocities.colors) == 20
    steps = 3 * 2 * 8
    shown = steps // 2  # at dt = 10 ms, the 50 Hz view shows every other step
    assert decoded == {
        schemas.TRAINING_TOPIC: steps,
        schemas.AGENTS_TOPIC: shown,
        schemas.SCENE_TOPIC: shown,
        schemas.METRICS_TOPIC: steps,
        schemas.EPISODES_TOPIC: 6,
    }
    assert sum(summary.statistics.channel_message_counts.values()) == sum(decoded.values())
    assert type(first_step).DESCRIPTOR.full_name == "flockrl.TrainingStep"
    np.testing.assert_array_equal(
        np.asarray(first_step.position), batches[0][0, 0]["privileged", "position"].numpy().ravel()
    )
    np.testing.assert_array_equal(np.asarray(first_step.history), batches[0][0, 0]["agents", "history"].numpy().ravel())
    assert (first_step.n_agents, first_step.K, first_step.step) == (10, 2, 0)


def scene_lines(scene):
    """The velocity segments ``[V, 2, 2]`` and the link pairs of a decoded SceneUpdate."""
    velocities, *graph = scene.entities[0].lines
    tips = torch.tensor([(p.x, p.y) for p in velocities.points], dtype=torch.float32).reshape(-1, 2, 2)
    pairs = set()
    if graph:
        indices = list(graph[0].indices)
        pairs = set(zip(indices[0::2], indices[1::2]))
    return tips, pairs, graph


def test_links_and_velocities_in_the_scene(archive):
    path, batches = archive
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        _, _, _, scene = next(reader.iter_decoded_messages([schemas.SCENE_TOPIC]))
    position = batches[0][0, 0]["privileged", "position"]
    velocity = batches[0][0, 0]["privileged", "velocity"]
    tips, pairs, graph = scene_lines(scene)
    assert torch.equal(tips[:, 0], position)
    torch.testing.assert_close(tips[:, 1], position + foxglove.VELOCITY_LINE_SECONDS * velocity)
    points = torch.tensor([(p.x, p.y) for p in graph[0].points], dtype=torch.float32)
    assert torch.equal(points, position)  # the links index every agent's position
    close = torch.cdist(position, position) < 1.0
    expected = {(i, j) for i, j in close.triu(1).nonzero().tolist()}
    assert pairs == expected and len(pairs) > 0


def test_a_large_flock_shows_every_agent_and_the_lines_of_a_subset(tmp_path):
    """Above VIEW_MAX_AGENTS the scene draws every k-th agent's velocity and links; the training topic is whole."""
    n = 2 * foxglove.VIEW_MAX_AGENTS + 1  # k = 3
    env = FlockingEnv(num_envs=1, n_agents=n, max_steps=2, aggregation=Aggregation(K=1), seed=0)
    path = tmp_path / "large.mcap"
    with ArchiveWriter(path, view_hz=0) as writer:
        batch = recorder(writer, env)(env.rollout(2, GlobalExpert()))
    position, velocity = batch[0, 1]["privileged", "position"], batch[0, 1]["privileged", "velocity"]
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        decoded = list(reader.iter_decoded_messages([schemas.AGENTS_TOPIC, schemas.SCENE_TOPIC]))
    scene = [m for _, c, _, m in decoded if c.topic == schemas.SCENE_TOPIC][1]
    cloud = [m for _, c, _, m in decoded if c.topic == schemas.AGENTS_TOPIC][1]
    assert len(cloud.data) == 12 * n
    tips, pairs, _ = scene_lines(scene)
    assert torch.equal(tips[:, 0], position[::3])
    _, i, j, _ = pairs_within(position, env.radius)
    every_link = set(zip(i.tolist(), j.tolist()))
    assert pairs == {(a, b) for a, b in every_link if a % 3 == 0 or b % 3 == 0} and 0 < len(pairs) < len(every_link)
    td = read_archive(path)
    assert torch.equal(td["privileged", "velocity"][0, 1], velocity)


def test_pymcap_cli_doctor_finds_no_errors(archive):
    proc = subprocess.run(
        [str(BIN / "pymcap-cli"), "doctor", "--format", "jsonl", str(archive[0])],
        capture_output=True,
        text=True,
        timeout=120,
    )
    lines = [json.loads(line) for line in proc.stdout.splitlines()]
    summary = next(line for line in lines if line["type"] == "summary")
    assert {f["severity"] for f in lines if f["type"] == "finding"} <= {"info"}
    assert proc.returncode == 0 and summary["errors"] == 0 and summary["warnings"] == 0 and summary["complete"]


def test_metadata_and_config_attachment(tmp_path):
    path = tmp_path / "a.mcap"
    with ArchiveWriter(path, metadata={"scenario": "random_flock", "seed": 3}, config_yaml="seed: 3\n"):
        pass
    with open(path, "rb") as f:
        reader = make_reader(f)
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        attachments = {a.name: (a.media_type, a.data) for a in reader.iter_attachments()}
    assert meta["flockrl"]["scenario"] == "random_flock" and meta["flockrl"]["seed"] == "3"
    assert meta["flockrl"]["code_version"] and meta["flockrl"]["created"]
    assert attachments["config.yaml"] == ("application/yaml", b"seed: 3\n")


# ------------------------------------------------------------------- crash safety
CHILD = """
import sys
from flockrl.archive import ArchiveWriter, Recorder
from flockrl.sim.env import FlockingEnv
from flockrl.learn.experts import GlobalExpert
from flockrl.keys import EXPERT_ACTION, Aggregation
env = FlockingEnv(num_envs=2, n_agents=10, max_steps=8, aggregation=Aggregation(K=2), seed=7)
writer = ArchiveWriter(sys.argv[1])
record = Recorder(writer, env.scenario, source="child", policy="global_expert", label_key=EXPERT_ACTION,
                         aggregation=Aggregation(2, "mean"), episode_steps=8, expert_acts=True)
rounds = 0
while True:
    record(env.rollout(8, GlobalExpert()))
    rounds += 1
    print(rounds, flush=True)
"""


def test_sigkill_mid_collection_leaves_every_completed_episode(tmp_path):
    path = tmp_path / "killed.mcap"
    child = subprocess.Popen([sys.executable, "-c", CHILD, str(path)], stdout=subprocess.PIPE, text=True)
    with deadline(120):
        while int(child.stdout.readline() or 0) < 3:
            assert child.poll() is None, "the writing process died by itself"
        child.send_signal(signal.SIGKILL)
        child.wait()
    with pytest.warns(ArchiveDamageWarning, match="ends without its summary"):
        episodes = list(iter_episodes(path))
    assert len(episodes) >= 6 and len(episodes) % 2 == 0  # rounds of 2, each flushed whole
    assert all(e.batch_size == (8,) and e["next", "done"][-1] for e in episodes)
    env = FlockingEnv(num_envs=2, n_agents=10, max_steps=8, aggregation=Aggregation(K=2), seed=7)
    assert_same_episodes(episodes, [env.rollout(8, GlobalExpert()) for _ in range(len(episodes) // 2)])
    (result,) = validate_archive(path)
    assert result.episodes == len(episodes) and any("recovered" in p for p in result.problems)
    with pytest.raises(CorruptArchive, match="ends without its summary"):
        list(iter_episodes(path, strict=True))


# -------------------------------------------------------------------------- damage
def read_quietly(path):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ArchiveDamageWarning)
        return list(iter_episodes(path))


@dataclass
class Layout:
    """Where an intact file's chunks lie and which episodes each holds messages of (read with mcap's own code)."""

    chunks: list[tuple[int, int, set[int]]]  # [start, end), episode numbers
    summary_start: int
    size: int
    metadata: tuple[int, int]  # [start, end) of flockrl's metadata record

    def intact(self, damaged=(), cut=None) -> set[int]:
        """The episodes none of whose chunks meet ``damaged`` (``[(lo, hi)]``) or lie past ``cut``.

        Bytes 9..25 of a chunk (its message time range) are not covered by its CRC and not used.
        Without the summary (cut, or damage in it) the first chunk holds every channel definition;
        flockrl's metadata record (before it) keeps them too, unless it is damaged as well.
        """
        everything = set().union(*(episodes for *_, episodes in self.chunks))
        lost, first_lost = set(), False
        for k, (start, end, episodes) in enumerate(self.chunks):
            meets = any(lo < end and hi > start and not (start + 9 <= lo and hi <= start + 25) for lo, hi in damaged)
            if meets or (cut is not None and end > cut):
                lost |= episodes
                first_lost |= k == 0
        forward = cut is not None or any(hi > self.summary_start for _, hi in damaged)
        start, end = self.metadata
        mapless = any(lo < end and hi > start for lo, hi in damaged) or (cut is not None and end > cut)
        return set() if forward and first_lost and mapless else everything - lost


def layout(path) -> Layout:
    data = path.read_bytes()
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    topics = {c.id: c.topic for c in summary.channels.values()}
    chunks = []
    for index in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
        start, end = index.chunk_start_offset, index.chunk_start_offset + index.chunk_length
        chunk = Chunk.read(ReadDataStream(io.BytesIO(data[start + 9 : end])))
        episodes = set()
        for m in breakup_chunk(chunk, validate_crc=True):
            if isinstance(m, Message) and topics[m.channel_id] == schemas.TRAINING_TOPIC:
                episodes.add(schemas.WireTrainingStep.FromString(m.data).episode)
            elif isinstance(m, Message):
                episodes.add(json.loads(m.data)["episode"])
        chunks.append((start, end, episodes))
    summary_start = int.from_bytes(data[-8 - 29 + 9 : -8 - 29 + 17], "little")
    (index,) = [m for m in summary.metadata_indexes if m.name == "flockrl"]
    return Layout(chunks, summary_start, len(data), (index.offset, index.offset + index.length))


@pytest.fixture(scope="module")
def forty(tmp_path_factory):
    """40 episodes recorded in halves (as the chunked evaluation does) into small chunks: chunks hold
    parts of one or two episodes. Returns the path, the episodes read back by number, the layout."""
    path = tmp_path_factory.mktemp("forty") / "forty.mcap"
    env = FlockingEnv(num_envs=2, n_agents=6, max_steps=6, aggregation=Aggregation(K=2), seed=3)
    with ArchiveWriter(path, topics="training", chunk_size=1500, config_yaml="seed: 3\n") as writer:
        record = recorder(writer, env)
        for _ in range(20):
            batch = env.rollout(6, GlobalExpert())
            record(batch[:, :3])
            record(batch[:, 3:])
    episodes = {int(e["episode"][0, 0]): e for e in iter_episodes(path)}
    assert sorted(episodes) == list(range(40))
    return path, episodes, layout(path)


def flipped(data: bytes, *ranges) -> bytes:
    out = bytearray(data)
    for lo, hi in ranges:
        out[lo:hi] = bytes(b ^ 0xFF for b in out[lo:hi])
    return bytes(out)


def assert_recovers_exactly(path, reference: dict, expected: set[int], damaged_may_survive: bool = False):
    """The episodes read from ``path`` are exactly ``expected``, each bit for bit as in ``reference``
    (``damaged_may_survive``: at least those; a damaged chunk whose flipped byte its reader never
    depends on may still give its episodes, but only bit for bit)."""
    with deadline(30):
        got = {int(e["episode"][0, 0]): e for e in read_quietly(path)}
    if damaged_may_survive:
        assert expected <= set(got) <= set(reference)
    else:
        assert set(got) == expected
    for number, episode in got.items():
        want = reference[number]
        assert set(episode.keys(True, True)) == set(want.keys(True, True))
        for key in want.keys(True, True):
            assert torch.equal(episode[key], want[key]), (number, key)


def test_damage_anywhere_costs_only_the_chunks_it_touches(forty, tmp_path):
    path, reference, lay = forty
    data = path.read_bytes()
    size, middle = len(data), len(data) // 2
    data_end = lay.summary_start - 13
    chunk = lay.chunks[10]
    cases = {
        "start": [(0, 64)],
        "middle": [(middle, middle + 64)],
        "end of the data": [(data_end - 64, data_end)],
        "summary": [(lay.summary_start + 40, lay.summary_start + 104)],
        "footer": [(size - 64, size)],
        "a byte in a chunk": [((chunk[0] + chunk[1]) // 2, (chunk[0] + chunk[1]) // 2 + 1)],
        "two places": [(size // 4, size // 4 + 64), (3 * size // 4, 3 * size // 4 + 64)],
    }
    bad = tmp_path / "bad.mcap"
    for name, ranges in cases.items():
        bad.write_bytes(flipped(data, *ranges))
        expected = lay.intact(ranges)
        assert_recovers_exactly(bad, reference, expected)
        lost = set(range(40)) - expected
        (info,) = archive_info(bad)
        assert info.episodes == len(expected) and set(info.damaged) <= lost, name
        if lost and max(lost) < max(expected):  # a gap in the numbers: each lost episode is named
            assert set(info.damaged) == lost, name
            with pytest.warns(ArchiveDamageWarning, match=f"damaged episodes: {len(lost)}: .*{min(lost)} \\("):
                list(iter_episodes(bad))
        with pytest.raises(CorruptArchive):
            list(iter_episodes(bad, strict=True))
    # what the brief measured: 64 bytes in the middle of a 40-episode archive cost one or two episodes
    assert len(lay.intact(cases["middle"])) >= 38


def test_truncated_files_give_every_episode_before_the_cut(forty, tmp_path):
    path, reference, lay = forty
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    for size in np.linspace(0, len(data) - 1, 30).astype(int):
        cut.write_bytes(data[:size])
        try:
            assert_recovers_exactly(cut, reference, lay.intact(cut=size))
        except CorruptArchive as err:
            assert size < 8 and "is not an MCAP archive" in str(err)
            continue
        assert validate_archive(cut)[0].problems
    # cut, and damaged before the cut: the forward scan resynchronises on the next intact chunk
    size = int(0.7 * len(data))
    damage = [(len(data) // 3, len(data) // 3 + 64)]
    cut.write_bytes(flipped(data, *damage)[:size])
    expected = lay.intact(damage, cut=size)
    assert_recovers_exactly(cut, reference, expected)
    assert len(expected) >= 24
    # with neither the summary nor the first chunk, the channels are known from flockrl's metadata
    # record: every later intact chunk is read
    first = [(lay.chunks[0][0] + 100, lay.chunks[0][0] + 101)]
    cut.write_bytes(flipped(data, *first)[:size])
    expected = lay.intact(first, cut=size)
    assert expected and not expected & lay.chunks[0][2]
    assert_recovers_exactly(cut, reference, expected)
    assert "channels defined in the damaged bytes known from its metadata" in archive_info(cut)[0].state
    # and without that record too (or from an older flockrl, which wrote none), no channel is
    # defined: nothing can be read, and it says so
    start, end = lay.metadata
    both = [*first, (start + (end - start) // 2, start + (end - start) // 2 + 1)]
    cut.write_bytes(flipped(data, *both)[:size])
    assert lay.intact(both, cut=size) == set()
    assert_recovers_exactly(cut, reference, set())
    assert "messages of channels defined in the damaged bytes cannot be read" in archive_info(cut)[0].state


def test_random_flipped_bytes_cost_only_their_chunk(forty, tmp_path):
    path, reference, lay = forty
    data = path.read_bytes()
    bad = tmp_path / "bad.mcap"
    rng = np.random.default_rng(0)
    for offset in [*rng.integers(0, len(data), 40).tolist(), 9, 17]:
        bad.write_bytes(flipped(data, (offset, offset + 1)))
        assert_recovers_exactly(bad, reference, lay.intact([(offset, offset + 1)]), damaged_may_survive=True)


def test_a_length_beyond_the_file_is_damage_not_a_huge_read(forty, tmp_path):
    path, reference, lay = forty
    huge = bytearray(path.read_bytes())
    huge[9:17] = (2**62).to_bytes(8, "little")  # the header record's length
    bad = tmp_path / "huge.mcap"
    bad.write_bytes(bytes(huge))
    assert_recovers_exactly(bad, reference, set(range(40)))  # through the summary's chunk index
    with deadline(30), pytest.raises(CorruptArchive, match="its header: a record needs"):
        list(iter_episodes(bad, strict=True))
    bad.write_bytes(bytes(huge[: lay.summary_start]))  # and front to back: resynchronised after the header
    assert_recovers_exactly(bad, reference, set(range(40)))


def test_not_an_archive(tmp_path):
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"hello, this is not mcap at all" * 10)
    with pytest.raises(BadInput, match="is not an MCAP archive"):
        read_archive(junk, strict=True)
    with pytest.warns(ArchiveDamageWarning, match="is not an MCAP archive"), pytest.raises(BadInput, match="no intact"):
        read_archive(junk)
    (tmp_path / "empty").mkdir()
    with pytest.raises(BadInput, match="no .mcap file"):
        read_archive(tmp_path / "empty")


def archive_cli(capsys, *args) -> tuple[int, str]:
    """``flockrl-archive ARGS`` in this process: exit status and stdout."""
    with pytest.raises(SystemExit) as exit:
        cli.main([str(a) for a in args])
    return exit.value.code, capsys.readouterr().out


def test_a_folder_with_a_bad_file_is_read_file_by_file(forty, tmp_path, capsys):
    path, reference, lay = forty
    data = path.read_bytes()
    (tmp_path / "a_good.mcap").write_bytes(data)
    (tmp_path / "b_junk.mcap").write_bytes(b"not an archive" * 20)
    damage = [(len(data) // 2, len(data) // 2 + 64)]
    (tmp_path / "c_damaged.mcap").write_bytes(flipped(data, *damage))
    with pytest.warns(ArchiveDamageWarning) as caught:
        episodes = list(iter_episodes(tmp_path))
    assert len(episodes) == 40 + len(lay.intact(damage))
    messages = [str(w.message) for w in caught]
    assert any("b_junk.mcap: cannot be read" in m for m in messages)
    assert any("c_damaged.mcap" in m and "damaged episodes" in m for m in messages)
    code, info = archive_cli(capsys, "info", tmp_path)
    assert code == 1 and "b_junk.mcap: 0.00 MB, cannot be read" in info
    assert f"episodes: {len(lay.intact(damage))} (rollout" in info and "damaged episodes" in info
    assert "total: 3 files" in info and "1 files cannot be read" in info
    code, valid = archive_cli(capsys, "validate", tmp_path)
    assert code == 1 and "a_good.mcap: OK (40 episodes)" in valid
    assert "b_junk.mcap: INVALID" in valid and "c_damaged.mcap: INVALID" in valid


def test_validate_finds_damage_that_costs_no_episode(forty, tmp_path):
    path, reference, lay = forty
    data = path.read_bytes()
    end_of_first_chunk = lay.chunks[0][1]
    bad = tmp_path / "index.mcap"
    bad.write_bytes(flipped(data, (end_of_first_chunk + 2, end_of_first_chunk + 3)))  # a message index
    assert_recovers_exactly(bad, reference, set(range(40)))
    (result,) = validate_archive(bad)
    assert any("data section's CRC does not check" in p for p in result.problems)


# ---------------------------------------------------------------- filters, buffers
def test_filters_folders_and_replay_buffers(archive, tmp_path):
    path, batches = archive
    other = tmp_path / "more" / "leaders.mcap"
    record_rollouts(other, rounds=1, scenario="leaders", seed=1)
    folder = tmp_path
    (tmp_path / "rollouts.mcap").write_bytes(path.read_bytes())
    assert read_archive(path, episodes=[1, 4])["episode"][:, 0, 0].tolist() == [1, 4]
    assert len(list(iter_episodes(folder))) == 8
    assert len(list(iter_episodes(folder, scenario="leaders"))) == 2
    assert len(list(iter_episodes(folder, source=["nothing"]))) == 0
    starts = [
        schemas.time_ns(json.loads(m.data)["start_time"])
        for _, _, m in make_reader(open(path, "rb")).iter_messages([schemas.EPISODES_TOPIC])
    ]
    window = read_archive(path, time_range=(starts[2], starts[4]))
    assert window["episode"][:, 0, 0].tolist() == [2, 3]
    with pytest.raises(BadInput, match="of 2 kinds.*scenario='leaders'.*e.g. with scenario="):
        read_archive(folder)  # leaders carry an extra agent key
    buffer = ReplayBuffer(storage=LazyTensorStorage(1000))
    keys = [("agents", "history"), ("privileged", "expert_action")]
    assert load_into_buffer(path, buffer, keys=keys, episodes=range(3)) == 24 and len(buffer) == 24
    assert set(buffer.sample(4).keys(True, True)) == set(keys)
    with pytest.raises(BadInput, match="have no \\[\\('privileged', 'local_expert_action'\\)\\]"):
        read_archive(path, keys=[("privileged", "local_expert_action")])
    with pytest.raises(BadInput, match="time_range"):
        read_archive(path, time_range=(5, 1))


def test_thinning_and_training_topics_only(tmp_path):
    path = tmp_path / "thin.mcap"
    batches = record_rollouts(path, rounds=3, every=2, topics="training")
    td = read_archive(path)
    assert td["episode"][:, 0, 0].tolist() == [0, 2, 4]
    expected = torch.cat(batches)[0::2]
    for key in RECORDED[:-1]:
        assert torch.equal(td[key], expected[key]), key
    (info,) = archive_info(path)
    assert set(info.topics) == set(schemas.TRAINING_TOPICS) and info.episodes == 3 and info.state == "complete"
    every_step = tmp_path / "every_step.mcap"
    record_rollouts(every_step, rounds=1, view_hz=0)
    assert archive_info(every_step)[0].topics[schemas.AGENTS_TOPIC] == 2 * 8
    with pytest.raises(BadInput, match="every=0 is not allowed"):
        ArchiveWriter(tmp_path / "x.mcap", every=0)
    with pytest.raises(BadInput, match="topics='view' is not allowed"):
        ArchiveWriter(tmp_path / "x.mcap", topics="view")


def test_recorder_refuses_what_it_cannot_record_exactly(tmp_path):
    env = FlockingEnv(num_envs=1, n_agents=5, max_steps=3, aggregation=Aggregation(K=1), seed=0)
    batch = env.rollout(3, GlobalExpert())
    with ArchiveWriter(tmp_path / "a.mcap") as writer:
        with pytest.raises(BadInput, match="expert_acts"):
            recorder(writer, env, expert_acts=None)(batch)
        with pytest.raises(BadInput, match="float32"):
            recorder(writer, env)(batch.apply(lambda t: t.double() if t.is_floating_point() else t))
        with pytest.raises(BadInput, match="history has 1 slots of 6 features.*K=3"):
            recorder(writer, env, aggregation=Aggregation(3, "mean"))(batch)
        with pytest.raises(BadInput, match="aggregation=3 is not allowed: expected a flockrl.keys.Aggregation"):
            recorder(writer, env, aggregation=3)
    with pytest.raises(BadInput, match="closed"):
        recorder(writer, env)(batch)


def test_json_times_are_exact_in_javascript(archive):
    """No JSON number in the archive exceeds 2^53 (JavaScript readers round those); times are {sec, nsec}."""
    path, _ = archive

    def numbers(value):
        if isinstance(value, dict):
            return [n for v in value.values() for n in numbers(v)]
        return [value] if isinstance(value, (int, float)) and not isinstance(value, bool) else []

    first_log_time = {}
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            if channel.topic == schemas.TRAINING_TOPIC:
                step = schemas.WireTrainingStep.FromString(message.data)
                first_log_time.setdefault(step.episode, message.log_time)
            if channel.message_encoding == "json":
                value = json.loads(message.data)
                assert all(abs(n) < 2**53 for n in numbers(value)), value
                assert all(abs(n) < 2**53 for n in numbers(json.loads(schema.data))), schema.name
                if channel.topic == schemas.EPISODES_TOPIC:
                    assert set(value["start_time"]) == {"sec", "nsec"} and 0 <= value["start_time"]["nsec"] < 10**9
                    assert schemas.time_ns(value["start_time"]) == first_log_time[value["episode"]]
    assert first_log_time[0] > 2**53  # the times this guards are real


def test_reading_a_training_run_whole_names_its_kinds_of_episodes(tmp_path):
    """DAgger episodes at K=3 beside expert test episodes at K=1: a clear error, and the filter to use."""
    path = tmp_path / "run.mcap"
    dagger = FlockingEnv(num_envs=2, n_agents=6, max_steps=4, aggregation=Aggregation(K=3), seed=0)
    expert = FlockingEnv(num_envs=1, n_agents=6, max_steps=4, aggregation=Aggregation(K=1), seed=1)
    with ArchiveWriter(path, topics="training") as writer:
        recorder(writer, dagger, source="dagger")(dagger.rollout(4, GlobalExpert()))
        recorder(writer, expert, source="eval/global_expert")(expert.rollout(4, GlobalExpert()))
    with pytest.raises(BadInput) as err:
        read_archive(path)
    message = str(err.value)
    assert "of 2 kinds" in message and "e.g. with source='dagger'" in message
    assert "source='dagger' scenario='random_flock' K=3 N=6 length 4 (2 episodes)" in message
    assert "source='eval/global_expert' scenario='random_flock' K=1 N=6 length 4 (1 episodes)" in message
    assert read_archive(path, source="dagger")["agents", "history"].shape == (2, 4, 6, 3, 6)


# --------------------------------------------------------------------------- apps
TINY = tiny_preset(
    "scenario.n_agents=12",
    "scenario.max_steps=10",
    "trainer.updates_per_episode=3",
    "trainer.eval_every=2",
    "trainer.eval_episodes=2",
    "eval.episodes=2",
    "eval.baselines=[local_expert]",
    "eval.plots=false",
    without=("trainer.episodes",),
)


def test_train_records_by_default_and_trains_offline_from_the_archive(tmp_path):
    run("flockrl-train", *TINY, "trainer.episodes=4", "collector.num_envs=2", f"hydra.run.dir={tmp_path / 'a'}")
    path = tmp_path / "a" / "archive.mcap"
    info = run("flockrl-archive", "info", str(path)).stdout
    assert "episodes: 8 (dagger 4, eval/gnn 2, eval/local_expert 2)" in info and "complete" in info
    assert "steps: 80 (960 agent-steps)" in info and schemas.SCENE_TOPIC in info
    assert "OK (8 episodes)" in run("flockrl-archive", "validate", str(tmp_path / "a")).stdout
    assert read_archive(path, source="dagger").batch_size == (4, 10)

    run("flockrl-train", *TINY, "collector=offline", f"archive={path}", f"hydra.run.dir={tmp_path / 'b'}")
    rows = [json.loads(line) for line in (tmp_path / "b" / "metrics.jsonl").read_text().splitlines()]
    assert [r["episode"] for r in rows] == [1, 2, 3, 4] and rows[-1]["buffer_steps"] == 40
    assert torch.load(tmp_path / "b" / "checkpoint.pt", weights_only=True)["episode"] == 4
    (b_info,) = archive_info(tmp_path / "b" / "archive.mcap")
    assert dict(b_info.sources) == {"eval/gnn": 2, "eval/local_expert": 2}

    p = run("flockrl-train", *TINY, "collector=offline", f"hydra.run.dir={tmp_path / 'c'}", ok=False)
    assert p.returncode == 2 and "collector=offline needs archive=PATH" in p.stderr
    p = run("flockrl-train", *TINY, "collector=offline", f"archive={path}", "policy.K=2", ok=False)
    assert p.returncode == 2 and "holds histories of K=3 but policy.K=2" in p.stderr
    p = run("flockrl-archive", "info", str(tmp_path / "nothing.mcap"), ok=False)
    assert p.returncode == 2 and "does not exist" in p.stderr


def test_a_full_disk_stops_the_recording_not_the_run(tmp_path):
    limit = 150_000  # bytes per file: the archive outgrows it during training, nothing else does

    def small_files():  # in the app's own process (process=True): the tests' process keeps its limits
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit fails (EFBIG), as on a full disk
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    small = ["trainer.episodes=16", "collector.num_envs=2", "trainer.buffer_capacity=50"]
    proc = run("flockrl-train", *TINY, *small, f"hydra.run.dir={tmp_path}", preexec_fn=small_files, process=True)
    assert "recording stopped, the run goes on" in proc.stderr and "(incomplete: File too large" in proc.stdout
    assert json.loads((tmp_path / "results.json").read_text())["controllers"]["gnn"]["cost_mean"] > 0
    assert torch.load(tmp_path / "checkpoint.pt", weights_only=True)["episode"] == 16
    (info,) = archive_info(tmp_path / "archive.mcap")  # the episodes flushed before the failure
    assert 0 < info.sources["dagger"] < 16 and "eval/gnn" not in info.sources

    # a checkpoint that does not fit (a wide network's): a one-line error
    args = [*TINY, "record.enabled=false", "policy.hidden=[256,256]", f"hydra.run.dir={tmp_path / 'wide'}"]
    proc = run("flockrl-train", *args, ok=False, preexec_fn=small_files, process=True)
    assert proc.returncode == 2 and "flockrl: error: cannot write" in proc.stderr and "Traceback" not in proc.stderr


def test_eval_records_unless_switched_off(tmp_path):
    args = ["policy=global_expert", "eval.baselines=[]", *TINY[:3], "eval.episodes=2"]
    run("flockrl-eval", *args, "record.topics=training", f"hydra.run.dir={tmp_path / 'on'}")
    (info,) = archive_info(tmp_path / "on" / "archive.mcap")
    assert dict(info.sources) == {"eval/global_expert": 2} and set(info.topics) == set(schemas.TRAINING_TOPICS)
    run("flockrl-eval", *args, "record.enabled=false", f"hydra.run.dir={tmp_path / 'off'}")
    assert not (tmp_path / "off" / "archive.mcap").exists()
