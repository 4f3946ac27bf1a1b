"""Training data from an archive alone: its episodes replayed in recorded order, as batches of one.

:class:`OfflineCollector` is what ``collector=offline`` trains from, in the same loop as DAgger:
each iteration yields one archived episode ``[1, T]``, ``epochs`` times over the archive.
"""

from __future__ import annotations

from collections.abc import Iterator

from tensordict import TensorDictBase

from flockrl import rules
from flockrl.archive import iter_episodes
from flockrl.archive.reader import archive_files
from flockrl.errors import BadInput, check
from flockrl.keys import HISTORY, PRIVILEGED, Aggregation


class OfflineCollector:
    """Training data from an archive alone: its complete episodes in recorded order, one ``[1, T]`` per iteration.

    What ``collector=offline`` trains from, in the same loop as DAgger. Each episode must carry the history of
    ``aggregation.K`` slots and ``label_key``; :meth:`state_dict` is the episodes given so far.

    Args:
        path (str): an ``.mcap`` archive, or a folder of them.

    Keyword Args:
        aggregation (Aggregation): what the learner observes: the archived histories must have its K.
        label_key (NestedKey): the expert's action the learner is fitted to.
        epochs (int, optional): the passes over the archive. Defaults to ``1``.
        sources (str or list of str, optional): the collections replayed (``"dagger"``, ``"eval/gnn"``, ...).
            Defaults to ``None``: all.

    Examples:
        >>> import os, tempfile
        >>> from flockrl import AggregationGNN, DAggerCollector, FlockingEnv, GlobalExpert, OfflineCollector
        >>> from flockrl.archive.recorder import Recorder
        >>> from flockrl.archive.writer import ArchiveWriter
        >>> label, policy = ("privileged", "expert_action"), AggregationGNN(K=3)
        >>> env = FlockingEnv(num_envs=2, n_agents=10, max_steps=5, aggregation=policy.aggregation, compile=False)
        >>> folder = tempfile.TemporaryDirectory()
        >>> path = os.path.join(folder.name, "archive.mcap")
        >>> with ArchiveWriter(path, topics="training") as writer:  # two DAgger episodes, recorded
        ...     recorder = Recorder(writer, env.scenario, source="dagger", policy="mixture", label_key=label,
        ...                         aggregation=policy.aggregation, episode_steps=5)
        ...     for _ in DAggerCollector(env, GlobalExpert(), policy, episode_length=5, total_episodes=2,
        ...                              label_key=label, postproc=recorder):
        ...         pass
        >>> offline = OfflineCollector(path, aggregation=policy.aggregation, label_key=label, epochs=2)
        >>> [episode.shape for episode in offline]
        [torch.Size([1, 5]), torch.Size([1, 5]), torch.Size([1, 5]), torch.Size([1, 5])]
        >>> folder.cleanup()
    """

    def __init__(self, path: str, *, aggregation: Aggregation, label_key, epochs: int = 1, sources=None):
        sources_rule = rules.Rule(
            lambda v: isinstance(v, str) or rules.KEYS.ok(v), "a collection name or a list of them"
        )
        check(
            "",
            [
                (rules.PATH, "path", path),
                (rules.instance(Aggregation, "a flockrl.keys.Aggregation"), "aggregation", aggregation),
                (rules.KEY, "label_key", label_key),
                (rules.counted("passes over the archive"), "epochs", epochs),  # the rule of collector.epochs
                (sources_rule.or_none("all"), "sources", sources),
            ],
        )
        archive_files(path)  # fails now, not at the first round, if there is nothing there
        self.path, self.aggregation, self.label_key = path, aggregation, label_key
        self.epochs, self.sources = epochs, sources
        self.episodes = 0  # episodes given so far
        self._agents = None  # the archive's flock size
        self.total_episodes = None  # not known before the archive is read
        self._iterator: Iterator[TensorDictBase] | None = None

    def __iter__(self) -> Iterator[TensorDictBase]:
        return self

    def __next__(self) -> TensorDictBase:
        if self._iterator is None:
            self._iterator = self._episodes(skip=self.episodes)
        episode = next(self._iterator)
        self.episodes += 1
        return episode.unsqueeze(0)

    def _episodes(self, skip: int) -> Iterator[TensorDictBase]:
        given = 0
        for _ in range(self.epochs):
            for episode in iter_episodes(self.path, source=self.sources):
                self._check(episode)
                given += 1
                if given > skip:
                    yield episode
        if given == 0:
            raise BadInput(f"archive={self.path!r} holds no complete episode from collector.sources={self.sources}")

    def _check(self, episode: TensorDictBase) -> None:
        """An archived episode must carry the history and the label the learner is set up for."""
        if self.label_key not in episode.keys(True):
            held = [k for k in episode[PRIVILEGED].keys() if k.endswith("expert_action")]
            raise BadInput(
                f"archive={self.path!r} holds labels {held}, not {self.label_key[-1]!r}: choose the expert the "
                f"archive was recorded with (expert=global_expert for 'expert_action', expert=local_expert for "
                f"'local_expert_action')"
            )
        agents = episode[HISTORY].shape[-3]
        if self._agents is None:
            self._agents = agents
        elif agents != self._agents:  # the replay buffer holds steps of one flock size
            raise BadInput(
                f"archive={self.path!r} holds episodes of {self._agents} and of {agents} agents: the replay buffer "
                "holds steps of one flock size; give an archive of one (collector.sources, or one run's archive)"
            )
        held_k = episode[HISTORY].shape[-2]
        if held_k != self.aggregation.K:
            raise BadInput(
                f"archive={self.path!r} holds histories of K={held_k} but policy.K={self.aggregation.K}: "
                f"use policy.K={held_k}"
            )

    def state_dict(self) -> dict:
        return {"episodes": self.episodes}

    def load_state_dict(self, state: dict) -> None:
        """Continue after the first ``state["episodes"]`` episodes of the replay."""
        self.episodes = state["episodes"]
        self._iterator = None

    def shutdown(self) -> None:
        self._iterator = None
