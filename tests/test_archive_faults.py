"""Archive damage not tried before: an episode that spans several chunks, damaged or cut in the
middle; a file that has lost both its summary and its first chunk (where MCAP keeps the channel
definitions); a damaged metadata record (MCAP gives those no CRC: flockrl's has a checksum). Each
is read with exactly the untouched episodes back, bit for bit, and one warning that names the rest."""

import warnings

import pytest
import torch

from flockrl.archive import ArchiveDamageWarning, ArchiveWriter, archive_info, iter_episodes
from flockrl.archive.check import file_info
from flockrl.keys import Aggregation
from flockrl.learn.experts import GlobalExpert
from flockrl.sim.env import FlockingEnv
from tests.test_archive import flipped, layout, recorder

pytestmark = pytest.mark.fast  # the library layer: make test-fast


def read(path) -> tuple[dict, list[str]]:
    """The intact episodes by number, and the warnings reading them gave."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", ArchiveDamageWarning)
        episodes = {int(e["episode"][0]): e for e in iter_episodes(path)}
    return episodes, [str(w.message) for w in caught if issubclass(w.category, ArchiveDamageWarning)]


def assert_bit_for_bit(got: dict, want: dict) -> None:
    for number, episode in got.items():
        assert set(episode.keys(True, True)) == set(want[number].keys(True, True))
        for key in episode.keys(True, True):
            assert torch.equal(episode[key], want[number][key]), (number, key)


@pytest.fixture(scope="module")
def long_episodes(tmp_path_factory):
    """Three episodes of 40 steps in chunks of at most 1500 bytes: each spans many chunks."""
    path = tmp_path_factory.mktemp("long") / "long.mcap"
    env = FlockingEnv(num_envs=1, n_agents=6, max_steps=40, aggregation=Aggregation(K=2), seed=5)
    with ArchiveWriter(path, topics="training", chunk_size=1500) as writer:
        record = recorder(writer, env)
        for _ in range(3):
            record(env.rollout(40, GlobalExpert()))
    episodes, said = read(path)
    assert sorted(episodes) == [0, 1, 2] and not said
    return path, episodes, layout(path)


def chunks_of(lay, number: int) -> list[tuple[int, int]]:
    return [(start, end) for start, end, held in lay.chunks if number in held]


def test_an_episode_spanning_several_chunks_damaged_in_the_middle_costs_that_episode_alone(long_episodes, tmp_path):
    path, reference, lay = long_episodes
    middle = chunks_of(lay, 1)
    assert len(middle) >= 3  # the episode spans several chunks
    start, end = middle[len(middle) // 2]
    damaged = tmp_path / "damaged.mcap"
    damaged.write_bytes(flipped(path.read_bytes(), (start + 40, start + 48)))
    got, said = read(damaged)
    assert set(got) == {0, 2}
    assert_bit_for_bit(got, reference)
    assert len(said) == 1 and "damaged episodes: 1: 1 (" in said[0] and "every other episode was read" in said[0]
    assert file_info(damaged).damaged.keys() == {1}


def test_an_episode_spanning_several_chunks_cut_in_the_middle_gives_the_episodes_before(long_episodes, tmp_path):
    path, reference, lay = long_episodes
    middle = chunks_of(lay, 1)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[: middle[len(middle) // 2][1]])  # a kill while episode 1 is written
    got, _ = read(cut)
    assert set(got) == {0}
    assert_bit_for_bit(got, reference)
    info = file_info(cut)
    assert info.episodes == 1 and info.partial_steps > 0 and not info.damaged  # unfinished, not damaged


def test_an_archive_without_its_summary_and_its_first_chunk_gives_every_later_episode(tmp_path):
    path = tmp_path / "three.mcap"
    env = FlockingEnv(num_envs=1, n_agents=6, max_steps=8, aggregation=Aggregation(K=2), seed=7)
    with ArchiveWriter(path, topics="training") as writer:  # a chunk per episode
        record = recorder(writer, env)
        for _ in range(3):
            record(env.rollout(8, GlobalExpert()))
    reference, _ = read(path)
    lay = layout(path)
    (first, _, held), *_ = lay.chunks
    assert held == {0} and lay.metadata[1] <= first  # the metadata record lies before the first chunk
    data = path.read_bytes()
    lost = tmp_path / "lost.mcap"
    lost.write_bytes(flipped(data[: lay.summary_start - 13], (first + 60, first + 70)))  # no DataEnd, no summary
    got, said = read(lost)
    assert set(got) == {1, 2}
    assert_bit_for_bit(got, reference)
    assert len(said) == 1 and "damaged episodes: 1: 0 (" in said[0], said
    assert "channels defined in the damaged bytes known from its metadata" in said[0]
    (info,) = archive_info(lost)
    assert info.episodes == 2 and set(info.damaged) == {0}


def test_a_damaged_metadata_record_is_named_not_used(tmp_path):
    path = tmp_path / "meta.mcap"
    env = FlockingEnv(num_envs=1, n_agents=6, max_steps=8, aggregation=Aggregation(K=2), seed=7)
    with ArchiveWriter(path, metadata={"scenario": "random_flock", "seed": 7}, topics="training") as writer:
        recorder(writer, env)(env.rollout(8, GlobalExpert()))
    data = path.read_bytes()
    start, end = layout(path).metadata
    at = data.index(b"random_flock", start, end)
    damaged = tmp_path / "damaged.mcap"
    damaged.write_bytes(data[:at] + b"R" + data[at + 1 :])  # parses, but is not what was written
    got, said = read(damaged)
    assert set(got) == {0}  # the episodes do not depend on it
    assert len(said) == 1 and "its flockrl metadata record (its checksum does not check)" in said[0]
    (info,) = archive_info(damaged)
    assert info.metadata == {}  # not used
