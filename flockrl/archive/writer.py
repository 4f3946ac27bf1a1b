"""Recording collections into an MCAP archive as they are collected.

:class:`ArchiveWriter` owns the file: its channels, metadata, the config attachment, and the
timeline. :meth:`ArchiveWriter.recorder` gives a :class:`Recorder`, the TorchRL way in: a
collector ``postproc`` (or any callable that sees collected batches ``[B, T]``) that writes every
step it sees and passes the batch on unchanged.

Streaming and crash safety: messages go into zstd chunks of at most ``chunk_size`` bytes; when an
episode's last step is written, so is its episode record (``/flockrl/episodes``), and the chunk
is closed and flushed to the OS. A run killed at any moment thus leaves a file whose readable
prefix holds every episode that has its record. :meth:`ArchiveWriter.close` writes the indexes
and summary that make the file complete (a ``with`` block does it on errors too).

The timeline: each episode gets its own window of log time, ``episode_steps + 1`` nominal
steps long, in the order episodes start, beginning at the wall-clock time the archive was opened;
step ``t`` of an episode is logged ``t`` nominal steps into its window. Foxglove thus plays the
episodes one after another at simulated speed, even those collected side by side.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from collections.abc import Mapping
from dataclasses import dataclass
from datetime import datetime, timezone
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

import numpy as np
import torch
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType, IndexType, Writer
from mcap_protobuf.schema import register_schema as register_protobuf_schema
from tensordict import TensorDictBase

from flockrl.archive import schemas
from flockrl.errors import BadInput
from flockrl.keys import EXPERT_ACTED
from flockrl.neighbours import DENSE_MAX_AGENTS, CellStructure
from flockrl.scenario import Scenario

TOPIC_SETS = {"all": schemas.TRAINING_TOPICS + schemas.VIEW_TOPICS, "training": schemas.TRAINING_TOPICS}
#: Chunks close at this size (and at every episode's end): bounds what the writer holds in memory.
CHUNK_SIZE = 4 * 2**20
VIEW_HZ = 50.0
EXTRA_DTYPES = {torch.float32: "float32", torch.int32: "int32", torch.bool: "bool"}


def code_commit() -> str | None:
    """The git commit of flockrl's own checkout (``-dirty`` with local changes), where it is one."""
    try:
        git = ["git", "-C", str(Path(__file__).parent), "describe", "--always", "--dirty"]
        out = subprocess.run(git, capture_output=True, text=True, timeout=5)
    except (OSError, subprocess.TimeoutExpired):
        return None
    return out.stdout.strip() if out.returncode == 0 and out.stdout.strip() else None


def code_version() -> str:
    try:
        return version("flockrl")
    except PackageNotFoundError:
        return "unknown"


@dataclass
class _Episode:
    """An episode in progress on one env of the batch."""

    number: int
    recorded: bool  # False: thinned out by ``every``
    origin_ns: int = 0  # log time of its first step
    first_step: int = 0
    steps: int = 0
    cost: float = 0.0


class ArchiveWriter:
    """One MCAP archive being written.

    Args:
        path: the ``.mcap`` file (its folder is created).
        metadata: written at the start as the ``flockrl`` metadata record (values become strings);
            the code's version is added.
        config_yaml: the resolved config, attached as ``config.yaml``.
        topics: ``"all"`` (training data and the Foxglove view) or ``"training"`` (training data
            and episode records only).
        every: record every ``every``-th episode only (episodes are numbered whether recorded or not).
        view_hz: the agents and the scene are shown at most this often in simulated time (every
            step where dt is longer; 0: every step): a screen shows no more, and at dt = 10 ms it
            halves what the view costs. The metrics are written every step.
        first_episode: the first episode's number (a continued run numbers on from its checkpoint).
        held: per source, the highest episode number an earlier segment of the run holds
            complete: those episodes are not written again (a killed run's round in flight, redone).
    """

    def __init__(
        self,
        path: str | Path,
        *,
        metadata: Mapping[str, object] | None = None,
        config_yaml: str | None = None,
        topics: str = "all",
        every: int = 1,
        view_hz: float = VIEW_HZ,
        chunk_size: int = CHUNK_SIZE,
        first_episode: int = 0,
        held: Mapping[str, int] | None = None,
    ):
        if topics not in TOPIC_SETS:
            raise BadInput(f"record.topics={topics!r} is not allowed: expected one of {sorted(TOPIC_SETS)}")
        if not isinstance(every, int) or every < 1:
            raise BadInput(f"record.every={every!r} is not allowed: expected an integer >= 1 (1 records every episode)")
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if view_hz < 0:
            raise BadInput(f"record.view_hz={view_hz!r} is not allowed: expected a rate >= 0 (0: every step)")
        self.every, self.view_hz = every, view_hz
        self.views = topics == "all"
        self._file = open(self.path, "wb")
        # No attachment index without an attachment: pymcap-cli doctor flags an empty group's offset.
        indexes = IndexType.ALL if config_yaml is not None else IndexType.ALL & ~IndexType.ATTACHMENT
        self._mcap = Writer(
            self._file,
            chunk_size=chunk_size,
            compression=CompressionType.ZSTD,
            index_types=indexes,
            enable_data_crcs=True,
        )
        self._mcap.start(library=f"flockrl {code_version()}")
        self.start_ns = time.time_ns()
        self._cursor_ns = self.start_ns
        self._episodes, self.held = first_episode, dict(held or {})
        self._channels = self._register(TOPIC_SETS[topics])
        created = datetime.fromtimestamp(self.start_ns / 1e9, timezone.utc).isoformat(timespec="seconds")
        commit = code_commit()
        header = {
            "code_version": code_version() + (f"+{commit}" if commit else ""),
            "created": created,
            **{k: str(v) for k, v in (metadata or {}).items()},
        }
        self._mcap.add_metadata("flockrl", header)
        if config_yaml is not None:
            self._mcap.add_attachment(
                self.start_ns, self.start_ns, "config.yaml", "application/yaml", config_yaml.encode()
            )
        self._file.flush()
        self.closed = False
        self.failure: str | None = None  # why recording stopped early (a full disk), if it did

    def _register(self, topics) -> dict[str, int]:
        json_schemas = {schemas.EPISODES_TOPIC: schemas.EPISODE_SCHEMA, schemas.METRICS_TOPIC: schemas.METRICS_SCHEMA}
        channels = {}
        for topic in topics:
            if topic in json_schemas:
                schema = json_schemas[topic]
                sid = self._mcap.register_schema(
                    schema["title"], SchemaEncoding.JSONSchema, schemas.json_schema(schema)
                )
                encoding = MessageEncoding.JSON
            elif topic == schemas.TRAINING_TOPIC:
                sid = self._mcap.register_schema(
                    schemas.TRAINING_SCHEMA_NAME, SchemaEncoding.Protobuf, schemas.training_schema()
                )
                encoding = MessageEncoding.Protobuf
            else:
                sid = register_protobuf_schema(self._mcap, schemas.FOXGLOVE_MESSAGES[topic])
                encoding = MessageEncoding.Protobuf
            channels[topic] = self._mcap.register_channel(topic, encoding, sid)
        return channels

    def recorder(self, scenario: Scenario, **kwargs) -> Recorder:
        """A collector post-processing step recording into this archive; see :class:`Recorder`."""
        return Recorder(self, scenario, **kwargs)

    # ----------------------------------------------------------- used by the recorders
    def _new_episode(self, steps: int, tick_ns: int, source: str) -> _Episode:
        number = self._episodes
        self._episodes += 1
        recorded = number % self.every == 0 and number > self.held.get(source, -1)
        episode = _Episode(number, recorded=recorded, origin_ns=self._cursor_ns)
        if episode.recorded:
            self._cursor_ns += (steps + 1) * tick_ns
        return episode

    def _write(self, topic: str, log_time: int, data: bytes, sequence: int = 0) -> None:
        self._mcap.add_message(self._channels[topic], log_time, data, log_time, sequence)

    def _end_episode(self, log_time: int, record: dict) -> None:
        """The episode record, then the chunk to disk: the episode is now recoverable."""
        self._write(schemas.EPISODES_TOPIC, log_time, json.dumps(record).encode())
        self._mcap.flush()

    def _stop(self, error: OSError) -> None:
        """The disk is full (or the file cannot grow): stop recording and let the run go on.

        What was flushed, every episode before the one being written, stays recoverable
        (``flockrl-archive info`` reads the prefix); losing the training to the archive would be worse.
        """
        self.failure = f"{error.strerror or error} at episode {self._episodes - 1}"
        self.closed = True
        print(
            f"flockrl: warning: archive {self.path}: {self.failure}; recording stopped, the run goes on",
            file=sys.stderr,
        )
        try:
            self._file.close()
        except OSError:
            pass  # the buffered tail is lost either way; the flushed episodes are on disk

    # ------------------------------------------------------------------------- closing
    def close(self) -> None:
        """Write the indexes and summary; the file is then a complete MCAP file."""
        if not self.closed:
            try:
                self._mcap.finish()
                self._file.close()
            except OSError as error:
                self._stop(error)
            self.closed = True

    def __enter__(self) -> ArchiveWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


@dataclass
class _Columns:
    """One batch as numpy arrays ``[B, T, ...]`` (views of the tensors where they are on the CPU)."""

    step: np.ndarray
    done: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    dt: np.ndarray
    beta: np.ndarray
    expert_acted: np.ndarray
    tensors: dict[str, np.ndarray]  # position, velocity, action, label, history, reward
    extra: dict[str, np.ndarray]  # the scenario's extra agent state


class Recorder:
    """Records the batches of a collection; use it as a TorchRL collector's ``postproc``.

    It follows each env of the batch across calls, so batches may hold whole episodes (DAgger
    rounds) or consecutive pieces of them (chunked evaluation): an episode starts where the env's
    ``step_count`` is 0 and ends at ``done``. Batches are ``[B, T]`` (``[B]``: one step).

    Args:
        writer: the archive.
        scenario: the collection's scenario (name, N, R, dt, extra agent state).
        source: what collected it, e.g. ``"dagger"`` or ``"eval/gnn"``.
        policy: which controller(s) acted, e.g. ``"mixture"`` or ``"local_expert"``.
        label_key: the agent key of the imitation label, e.g. ``("agents", "expert_action")``.
        history_length, shift: the history's K and shift operator (stored with each episode).
        episode_steps: the episode length (the timeline's window per episode).
        expert_acts: where the batch has no ``"expert_acted"``: whether the expert acted.
        The batch's ``"beta"`` is recorded where it has one (DAgger's mixture writes it per step);
        otherwise 1 where the expert acts, 0 where not.
    """

    def __init__(
        self,
        writer: ArchiveWriter,
        scenario: Scenario,
        *,
        source: str,
        policy: str,
        label_key,
        history_length: int,
        shift: str,
        episode_steps: int,
        expert_acts: bool | None = None,
    ):
        self.writer = writer
        self.scenario = scenario
        self.label_key = label_key
        self.expert_acts = expert_acts
        self.episode_steps = episode_steps
        self.tick_ns = round(scenario.config.dt * 1e9)
        rate = writer.view_hz * scenario.config.dt
        self.view_every = max(1, round(1 / rate)) if rate > 0 else 1  # steps between shown steps
        for name, (_, dtype) in scenario.extra_state.items():
            if dtype not in EXTRA_DTYPES:
                raise BadInput(
                    f"extra agent state {name!r} has dtype {dtype}; the archive records {list(EXTRA_DTYPES)}"
                )
        self.episode_info = {
            "source": source,
            "policy": policy,
            "scenario": scenario.name,
            "n_agents": scenario.config.n_agents,
            "history_length": history_length,
            "shift": shift,
            "label": label_key[-1] if isinstance(label_key, tuple) else label_key,
            "extra": {name: EXTRA_DTYPES[dtype] for name, (_, dtype) in scenario.extra_state.items()},
        }
        self._open: dict[int, _Episode] = {}  # env index -> its episode in progress

    def __call__(self, batch: TensorDictBase) -> TensorDictBase:
        view = batch.unsqueeze(-1) if batch.batch_dims == 1 else batch
        if self.writer.failure is not None:
            return batch  # recording stopped on a full disk; the collection goes on
        if self.writer.closed:
            raise BadInput(f"the archive {self.writer.path} is closed: a recorder cannot write to it any more")
        columns = self._columns(view)
        try:
            for env in range(view.batch_size[0]):
                self._record_env(env, columns)
        except OSError as error:
            self.writer._stop(error)
        return batch

    # ------------------------------------------------------------------------- columns
    def _columns(self, batch: TensorDictBase) -> _Columns:
        B, T = batch.batch_size[:2]
        nxt = batch["next"]

        def floats(tensor: torch.Tensor, what) -> np.ndarray:
            if tensor.dtype != torch.float32:
                raise BadInput(
                    f"{what} is {tensor.dtype}; the archive records float32 tensors (run the env in float32)"
                )
            return tensor.detach().cpu().numpy()

        if EXPERT_ACTED in batch.keys():
            expert_acted = batch[EXPERT_ACTED].reshape(B, T).cpu().numpy()
        elif self.expert_acts is not None:
            expert_acted = np.full((B, T), self.expert_acts)
        else:
            raise BadInput(
                f"the batch has no {EXPERT_ACTED!r}: tell the recorder whether the expert acts (expert_acts=)"
            )
        if "beta" in batch.keys():
            beta = batch["beta"].reshape(B, T).cpu().numpy()
        else:
            beta = expert_acted.astype(np.float32)
        tensors = {
            "position": floats(batch["agents", "position"], "position"),
            "velocity": floats(batch["agents", "velocity"], "velocity"),
            "action": floats(batch["agents", "action"], "action"),
            "label": floats(batch[self.label_key], f"label {self.label_key}"),
            "history": floats(batch["agents", "history"], "history"),
            "reward": floats(nxt["agents", "reward"], "reward")[..., 0],
        }
        return _Columns(
            step=batch["step_count"].reshape(B, T).cpu().numpy(),
            done=nxt["done"].reshape(B, T).cpu().numpy(),
            terminated=nxt["terminated"].reshape(B, T).cpu().numpy(),
            truncated=nxt["truncated"].reshape(B, T).cpu().numpy(),
            dt=floats(nxt["dt"], "dt").reshape(B, T),
            beta=beta,
            expert_acted=expert_acted,
            tensors=tensors,
            extra={name: batch["agents", name].cpu().numpy() for name in self.scenario.extra_state},
        )

    # ---------------------------------------------------------------------- recording
    def _record_env(self, env: int, c: _Columns) -> None:
        """Split env ``env``'s row into its episodes' pieces and record each."""
        steps, done = c.step[env], c.done[env]
        T = len(steps)
        cuts = sorted({0, T} | set(np.flatnonzero(steps == 0).tolist()) | set((np.flatnonzero(done) + 1).tolist()))
        for start, stop in zip(cuts[:-1], cuts[1:]):
            episode = self._open.get(env)
            if episode is None or steps[start] == 0:
                episode = self._open[env] = self.writer._new_episode(
                    self.episode_steps, self.tick_ns, self.episode_info["source"]
                )
                episode.first_step = int(steps[start])
            if episode.recorded:
                self._write_steps(episode, env, start, stop, c)
            if done[stop - 1]:
                del self._open[env]
                if episode.recorded:
                    self._end_episode(episode)

    def _log_time(self, episode: _Episode, step) -> int:
        return episode.origin_ns + (int(step) - episode.first_step) * self.tick_ns

    def _write_steps(self, episode: _Episode, env: int, start: int, stop: int, c: _Columns) -> None:
        """Steps ``start:stop`` of env ``env``: per step, its training message, then its view."""
        info = self.episode_info
        rows = {name: array[env, start:stop] for name, array in c.tensors.items()}
        extra = {name: array[env, start:stop] for name, array in c.extra.items()}
        steps = c.step[env, start:stop]
        views = self._views(rows, steps) if self.writer.views else None
        for t in range(stop - start):
            s = start + t
            step = int(c.step[env, s])
            log_time = self._log_time(episode, step)
            message = schemas.WireTrainingStep(
                episode=episode.number,
                step=step,
                n_agents=info["n_agents"],
                history_length=info["history_length"],
                beta=float(c.beta[env, s]),
                expert_acted=bool(c.expert_acted[env, s]),
                dt=float(c.dt[env, s]),
                done=bool(c.done[env, s]),
                terminated=bool(c.terminated[env, s]),
                truncated=bool(c.truncated[env, s]),
                extra=[_extra_tensor(name, info["extra"][name], array[t]) for name, array in extra.items()],
                **{name: array[t].tobytes() for name, array in rows.items()},
            )
            self.writer._write(schemas.TRAINING_TOPIC, log_time, message.SerializeToString(), step)
            if views is not None:
                self._write_view(log_time, episode.number, step, t, rows, views, message)
        episode.steps += stop - start
        episode.cost += float(-rows["reward"][:, 0].astype(np.float64).sum())  # the flock shares its reward

    def _views(self, rows: dict[str, np.ndarray], steps: np.ndarray) -> dict:
        """What the Foxglove topics show, for all the steps of a piece at once (links: shown steps only)."""
        velocity = rows["velocity"]
        shown = np.flatnonzero(steps % self.view_every == 0)
        links = communication_links(rows["position"][shown], self.scenario.config.radius)
        return {
            "links": dict(zip(shown.tolist(), links)),
            "mean_speed": np.sqrt((velocity * velocity).sum(-1)).mean(-1),
            "mean_command": np.sqrt((rows["action"] ** 2).sum(-1)).mean(-1),
        }

    def _write_view(self, log_time: int, episode: int, step: int, t: int, rows, views, message) -> None:
        """Step ``t`` of a piece on the Foxglove topics: metrics, and if shown, agents, velocities and links."""
        if t in views["links"]:
            position, velocity = rows["position"][t], rows["velocity"][t]
            self.writer._write(schemas.AGENTS_TOPIC, log_time, schemas.point_cloud(log_time, position, velocity))
            scene = schemas.scene_update(log_time, position, velocity, views["links"][t])
            self.writer._write(schemas.SCENE_TOPIC, log_time, scene)
        metrics = {
            "episode": episode,
            "step": step,
            "velocity_variance": float(-rows["reward"][t, 0]),
            "mean_speed": float(views["mean_speed"][t]),
            "mean_command": float(views["mean_command"][t]),
            "beta": message.beta,
            "expert_acted": message.expert_acted,
        }
        self.writer._write(schemas.METRICS_TOPIC, log_time, json.dumps(metrics).encode())

    def _end_episode(self, episode: _Episode) -> None:
        last = episode.first_step + episode.steps - 1
        record = {
            "episode": episode.number,
            **self.episode_info,
            "steps": episode.steps,
            "first_step": episode.first_step,
            "cost": episode.cost,
            "start_ns": episode.origin_ns,
        }
        self.writer._end_episode(self._log_time(episode, last), record)


def _extra_tensor(name: str, dtype: str, array: np.ndarray):
    """One step's extra agent state ``[N, *shape]`` as a wire ``Tensor`` (bool and int32 as sfixed32)."""
    data = {"float32": array.tobytes()} if dtype == "float32" else {"int32": array.astype("<i4").tobytes()}
    return schemas.WireTensor(name=name, dtype=dtype, shape=np.asarray(array.shape[1:], "<i4").tobytes(), **data)


def communication_links(position: np.ndarray, radius: float) -> list[np.ndarray]:
    """Per step of ``position`` ``[T, N, 2]``: the pairs ``i < j`` closer than ``radius``, ``[L_t, 2]``.

    Up to 256 agents all pairs are compared (blocks of steps bound the memory); beyond, the
    neighbour module's cell list finds them in time proportional to the pairs.
    """
    T, N = position.shape[:2]
    flat = torch.from_numpy(np.ascontiguousarray(position))
    if N <= DENSE_MAX_AGENTS:
        block = max(1, 2**22 // (N * N))
        upper = torch.ones(N, N, dtype=torch.bool).triu(1)
        found = [
            (torch.cdist(p, p) < radius).logical_and_(upper).nonzero() + torch.tensor([start, 0, 0])
            for start, p in zip(range(0, T, block), flat.split(block))
        ]
        step, i, j = torch.cat(found).numpy().T
    else:
        cells = CellStructure(flat.reshape(-1, 2), N, radius)
        i = cells.order.index_select(0, cells.row).numpy()
        j = cells.order.index_select(0, cells.col).numpy()
        i, j = i[i < j], j[i < j]
        step, i, j = i // N, i % N, j % N
    order = np.argsort(step, kind="stable")
    pairs = np.stack([i, j], -1)[order]
    return np.split(pairs, np.cumsum(np.bincount(step, minlength=T))[:-1])
