"""The MCAP archive: bit-exact round trips, generic readers, crash recovery, damage, filters, the apps."""

import json
import resource
import signal
import subprocess
import sys
import warnings
from collections import Counter
from contextlib import contextmanager

import numpy as np
import pytest
import torch
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
from torchrl.data import LazyTensorStorage, ReplayBuffer

from flockrl.archive import (
    ArchiveDamageWarning,
    ArchiveWriter,
    CorruptArchive,
    archive_info,
    iter_episodes,
    load_into_buffer,
    read_archive,
    schemas,
    validate_archive,
)
from flockrl.dagger import DAggerCollector
from flockrl.env import FlockingEnv
from flockrl.errors import BadInput
from flockrl.evaluate import evaluate_controller
from flockrl.experts import GlobalExpert, LocalExpert
from flockrl.keys import EXPERT_ACTED, EXPERT_ACTION, Aggregation
from flockrl.policy import AggregationGNN
from tests.cli import BIN, run

RECORDED = [
    ("agents", "position"),
    ("agents", "velocity"),
    ("agents", "action"),
    ("agents", "expert_action"),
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
    kwargs = {"expert_acts": True, **kwargs}
    return writer.recorder(
        env.scenario,
        source=source,
        policy="global_expert",
        label_key=EXPERT_ACTION,
        history_length=env.aggregation.K,
        shift=env.aggregation.shift,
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
    for key in [*RECORDED, "beta", ("agents", "leader")]:
        assert td[key].dtype == ref[key].dtype and torch.equal(td[key], ref[key]), key
    assert td["episode"][:, 0, 0].tolist() == list(range(6))
    assert torch.equal(td["agents", "history"][..., 0, :], ref["agents", "observation"])


def test_chunked_evaluation_round_trip(tmp_path):
    """Evaluation collects 150-step episodes in chunks of 75: each episode is still one, whole."""
    env = FlockingEnv(num_envs=2, n_agents=10, max_steps=150, aggregation=Aggregation(K=1), seed=0)
    path = tmp_path / "eval.mcap"
    with ArchiveWriter(path) as writer:
        result = evaluate_controller(env, LocalExpert(), 150, seed=5, snapshot_steps=(), postproc=recorder(writer, env))
    td = read_archive(path)
    assert td.batch_size == (2, 150)
    assert td["step_count"][..., 0].tolist() == [list(range(150))] * 2
    assert td["next", "done"][:, -1].all() and not td["next", "done"][:, :-1].any()
    costs = -td["next", "agents", "reward"][..., 0, 0].double().sum(-1)
    torch.testing.assert_close(costs.float(), result.costs)
    episodes = [json.loads(m.data) for _, _, m in make_reader(open(path, "rb")).iter_messages([schemas.EPISODES_TOPIC])]
    assert [e["steps"] for e in episodes] == [150, 150] and episodes[0]["history_length"] == 1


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
                assert len(value.entities[0].lines[0].points) == len(value.entities[0].lines[0].colors) == 20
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
        np.asarray(first_step.position), batches[0][0, 0]["agents", "position"].numpy().ravel()
    )
    np.testing.assert_array_equal(np.asarray(first_step.history), batches[0][0, 0]["agents", "history"].numpy().ravel())
    assert (first_step.n_agents, first_step.history_length, first_step.step) == (10, 2, 0)


def test_links_and_velocities_in_the_scene(archive):
    path, batches = archive
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        _, _, _, scene = next(reader.iter_decoded_messages([schemas.SCENE_TOPIC]))
    position = batches[0][0, 0]["agents", "position"]
    velocity = batches[0][0, 0]["agents", "velocity"]
    line = scene.entities[0].lines[0]
    points = torch.tensor([(p.x, p.y) for p in line.points], dtype=torch.float32)
    assert torch.equal(points[0::2], position)
    torch.testing.assert_close(points[1::2], position + schemas.VELOCITY_LINE_SECONDS * velocity)
    indices = list(line.indices)
    assert indices[:20] == list(range(20))  # the velocity segments (2i, 2i + 1)
    pairs = {(i // 2, j // 2) for i, j in zip(indices[20::2], indices[21::2])}
    close = torch.cdist(position, position) < 1.0
    expected = {(i, j) for i, j in close.triu(1).nonzero().tolist()}
    assert pairs == expected and len(pairs) > 0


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
from flockrl.archive import ArchiveWriter
from flockrl.env import FlockingEnv
from flockrl.experts import GlobalExpert
from flockrl.keys import EXPERT_ACTION, Aggregation
env = FlockingEnv(num_envs=2, n_agents=10, max_steps=8, aggregation=Aggregation(K=2), seed=7)
writer = ArchiveWriter(sys.argv[1])
record = writer.recorder(env.scenario, source="child", policy="global_expert", label_key=EXPERT_ACTION,
                         history_length=2, shift="mean", episode_steps=8, expert_acts=True)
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


def test_truncated_files_give_their_complete_episodes(archive, tmp_path):
    path, batches = archive
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    counts = []
    for size in np.linspace(0, len(data) - 1, 40).astype(int):
        cut.write_bytes(data[:size])
        with deadline(30):
            try:
                episodes = read_quietly(cut)
            except CorruptArchive as err:
                assert size < 64 and "is not an MCAP archive" in str(err)
                continue
            assert_same_episodes(episodes, batches)
            counts.append(len(episodes))
            assert validate_archive(cut)[0].problems
    assert counts == sorted(counts) and counts[-1] >= 4 and counts[0] == 0


def test_corrupted_files_give_a_clear_error_or_a_prefix(archive, tmp_path):
    path, batches = archive
    data = path.read_bytes()
    bad = tmp_path / "bad.mcap"
    rng = np.random.default_rng(0)
    damaged = []
    for offset in [*rng.integers(0, len(data), 40), 9, 17]:
        corrupted = bytearray(data)
        corrupted[offset] ^= 0xFF
        bad.write_bytes(bytes(corrupted))
        with deadline(30):
            try:
                episodes = read_quietly(bad)
            except BadInput as err:
                assert "not an MCAP archive" in str(err)
                continue
            assert_same_episodes(episodes, batches)
            damaged.append(len(episodes) < 6)
    assert any(damaged)
    # A length field claiming far more than the file holds: damage, not a MemoryError.
    huge = bytearray(data)
    first_record = 8  # after the magic: opcode (1 byte), then the length (8 bytes)
    huge[first_record + 1 : first_record + 9] = (2**62).to_bytes(8, "little")
    bad.write_bytes(bytes(huge))
    with deadline(30), pytest.raises(CorruptArchive, match="exceeds limit|needs"):
        list(iter_episodes(bad, strict=True))


def test_not_an_archive(tmp_path):
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"hello, this is not mcap at all" * 10)
    with pytest.raises(CorruptArchive, match="is not an MCAP archive"):
        read_archive(junk)
    (tmp_path / "empty").mkdir()
    with pytest.raises(BadInput, match="no .mcap file"):
        read_archive(tmp_path / "empty")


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
        json.loads(m.data)["start_ns"]
        for _, _, m in make_reader(open(path, "rb")).iter_messages([schemas.EPISODES_TOPIC])
    ]
    window = read_archive(path, time_range=(starts[2], starts[4]))
    assert window["episode"][:, 0, 0].tolist() == [2, 3]
    with pytest.raises(BadInput, match="differ in length, N or keys"):
        read_archive(folder)  # leaders carry an extra agent key
    buffer = ReplayBuffer(storage=LazyTensorStorage(1000))
    keys = [("agents", "history"), ("agents", "expert_action")]
    assert load_into_buffer(path, buffer, keys=keys, episodes=range(3)) == 24 and len(buffer) == 24
    assert set(buffer.sample(4).keys(True, True)) == set(keys)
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
    with pytest.raises(BadInput, match="record.every=0"):
        ArchiveWriter(tmp_path / "x.mcap", every=0)
    with pytest.raises(BadInput, match="record.topics='view'"):
        ArchiveWriter(tmp_path / "x.mcap", topics="view")


def test_recorder_refuses_what_it_cannot_record_exactly(tmp_path):
    env = FlockingEnv(num_envs=1, n_agents=5, max_steps=3, aggregation=Aggregation(K=1), seed=0)
    batch = env.rollout(3, GlobalExpert())
    with ArchiveWriter(tmp_path / "a.mcap") as writer:
        with pytest.raises(BadInput, match="expert_acts"):
            recorder(writer, env, expert_acts=None)(batch)
        with pytest.raises(BadInput, match="float32"):
            recorder(writer, env)(batch.apply(lambda t: t.double() if t.is_floating_point() else t))
    with pytest.raises(BadInput, match="closed"):
        recorder(writer, env)(batch)


# --------------------------------------------------------------------------- apps
TINY = [
    "env.compile=false",
    "scenario.n_agents=12",
    "scenario.max_steps=10",
    "trainer.updates_per_episode=3",
    "trainer.eval_every=2",
    "trainer.eval_episodes=2",
    "eval.episodes=2",
    "eval.baselines=[local_expert]",
    "eval.plots=false",
]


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

    def small_files():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit fails (EFBIG), as on a full disk
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    small = ["trainer.episodes=16", "collector.num_envs=2", "trainer.buffer_capacity=50"]
    proc = run("flockrl-train", *TINY, *small, f"hydra.run.dir={tmp_path}", preexec_fn=small_files)
    assert "recording stopped, the run goes on" in proc.stderr and "(incomplete: File too large" in proc.stdout
    assert json.loads((tmp_path / "results.json").read_text())["controllers"]["gnn"]["cost_mean"] > 0
    assert torch.load(tmp_path / "checkpoint.pt", weights_only=True)["episode"] == 16
    (info,) = archive_info(tmp_path / "archive.mcap")  # the episodes flushed before the failure
    assert 0 < info.sources["dagger"] < 16 and "eval/gnn" not in info.sources

    # a checkpoint that does not fit (a wide network's): a one-line error
    args = [*TINY, "record.enabled=false", "policy.hidden=[256,256]", f"hydra.run.dir={tmp_path / 'wide'}"]
    proc = run("flockrl-train", *args, ok=False, preexec_fn=small_files)
    assert proc.returncode == 2 and "flockrl: error: cannot write" in proc.stderr and "Traceback" not in proc.stderr


def test_eval_records_unless_switched_off(tmp_path):
    args = ["policy=global_expert", "eval.baselines=[]", *TINY[:3], "eval.episodes=2"]
    run("flockrl-eval", *args, "record.topics=training", f"hydra.run.dir={tmp_path / 'on'}")
    (info,) = archive_info(tmp_path / "on" / "archive.mcap")
    assert dict(info.sources) == {"eval/global_expert": 2} and set(info.topics) == set(schemas.TRAINING_TOPICS)
    run("flockrl-eval", *args, "record.enabled=false", f"hydra.run.dir={tmp_path / 'off'}")
    assert not (tmp_path / "off" / "archive.mcap").exists()
