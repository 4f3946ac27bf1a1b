"""The TorchRL way into an archive: a collector ``postproc`` that records every step it sees.

A :class:`Recorder` (from :meth:`ArchiveWriter.recorder <flockrl.archive.writer.ArchiveWriter.recorder>`)
sees collected batches ``[B, T]`` and passes them on unchanged. Per step and flock it writes the
training message (:mod:`flockrl.archive.schemas`) and, with the Foxglove topics on, the view
(:mod:`flockrl.archive.foxglove`); when an episode ends, its episode record.

At large N its own memory is O(N x neighbours): the batch is read through numpy views, and the
links are searched a block of shown steps at a time, as they are written.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import torch
from tensordict import TensorDictBase

from flockrl import rules
from flockrl.archive import foxglove, schemas
from flockrl.errors import BadInput, check
from flockrl.keys import (
    ACTION,
    BETA,
    DT,
    EXPERT_ACTED,
    HISTORY,
    N_FEATURES,
    POSITION,
    PRIVILEGED,
    REWARD,
    STEP_COUNT,
    VELOCITY,
    Aggregation,
)
from flockrl.sim.scenario import Scenario

if TYPE_CHECKING:
    from flockrl.archive.writer import ArchiveWriter, Episode

EXTRA_DTYPES = {torch.float32: "float32", torch.int32: "int32", torch.bool: "bool"}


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
        label_key: the key of the imitation label, e.g. ``("privileged", "expert_action")``.
        aggregation: the history's K and shift operator (stored with each episode; the batch's
            history must have K slots).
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
        aggregation: Aggregation,
        episode_steps: int,
        expert_acts: bool | None = None,
    ):
        from flockrl.archive.writer import ArchiveWriter

        check(
            "",
            [
                (rules.instance(ArchiveWriter, "an ArchiveWriter"), "writer", writer),
                (rules.instance(Scenario, "the collection's flockrl.Scenario (env.scenario)"), "scenario", scenario),
                (rules.NAME, "source", source),
                (rules.NAME, "policy", policy),
                (rules.KEY, "label_key", label_key),
                (rules.instance(Aggregation, "a flockrl.keys.Aggregation(K, shift)"), "aggregation", aggregation),
                (rules.counted("the episode length"), "episode_steps", episode_steps),
                (rules.FLAG.or_none("the batch says"), "expert_acts", expert_acts),
            ],
        )
        self.writer = writer
        self.scenario = scenario
        self.label_key = label_key
        self.expert_acts = expert_acts
        self.episode_steps = episode_steps
        self.tick_ns = round(scenario.config.dt * 1e9)
        rate = writer.view_hz * scenario.config.dt
        self.view_every = max(1, round(1 / rate)) if rate > 0 else 1  # steps between shown steps
        self.view_stride = foxglove.view_stride(scenario.config.n_agents)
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
            "radius": scenario.config.radius,
            "K": aggregation.K,
            "shift": aggregation.shift,
            "label": label_key[-1] if isinstance(label_key, tuple) else label_key,
            "extra": {name: EXTRA_DTYPES[dtype] for name, (_, dtype) in scenario.extra_state.items()},
        }
        self._open: dict[int, Episode] = {}  # env index -> its episode in progress

    def __call__(self, batch: TensorDictBase) -> TensorDictBase:
        if not isinstance(batch, TensorDictBase) or batch.batch_dims not in (1, 2):
            raise BadInput(
                f"batch={type(batch).__name__} is not allowed: expected a collector's TensorDict [B, T] (or [B])"
            )
        needed = [POSITION, VELOCITY, ACTION, HISTORY, STEP_COUNT, ("next", REWARD), ("next", DT)]
        missing = [repr(key) for key in needed if key not in batch.keys(True)]
        missing += [f"label_key={self.label_key!r}"] if self.label_key not in batch.keys(True) else []
        if missing:
            raise BadInput(
                f"batch is not allowed: it has no {', '.join(missing)} (what the recorder records of a FlockingEnv)"
            )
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
            self.writer.stop(error)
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
        if BETA in batch.keys():
            beta = batch[BETA].reshape(B, T).cpu().numpy()
        else:
            beta = expert_acted.astype(np.float32)
        history = batch[HISTORY]
        K = self.episode_info["K"]
        if history.shape[-2:] != (K, N_FEATURES):
            raise BadInput(
                f"the batch's history has {history.shape[-2]} slots of {history.shape[-1]} features, the recorder's "
                f"aggregation says K={K} (of {N_FEATURES}): give the recorder the env's Aggregation"
            )
        tensors = {
            "position": floats(batch[POSITION], "position"),
            "velocity": floats(batch[VELOCITY], "velocity"),
            "action": floats(batch[ACTION], "action"),
            "label": floats(batch[self.label_key], f"label {self.label_key}"),
            "history": floats(history, "history"),
            "reward": floats(nxt[REWARD], "reward")[..., 0],
        }
        return _Columns(
            step=batch[STEP_COUNT].reshape(B, T).cpu().numpy(),
            done=nxt["done"].reshape(B, T).cpu().numpy(),
            terminated=nxt["terminated"].reshape(B, T).cpu().numpy(),
            truncated=nxt["truncated"].reshape(B, T).cpu().numpy(),
            dt=floats(nxt[DT], "dt").reshape(B, T),
            beta=beta,
            expert_acted=expert_acted,
            tensors=tensors,
            extra={name: batch[PRIVILEGED, name].cpu().numpy() for name in self.scenario.extra_state},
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
                episode = self._open[env] = self.writer.new_episode(
                    self.episode_steps, self.tick_ns, self.episode_info["source"]
                )
                episode.first_step = int(steps[start])
            if episode.recorded:
                self._write_steps(episode, env, start, stop, c)
            if done[stop - 1]:
                del self._open[env]
                if episode.recorded:
                    self._end_episode(episode)

    def _log_time(self, episode: Episode, step) -> int:
        return episode.origin_ns + (int(step) - episode.first_step) * self.tick_ns

    def _write_steps(self, episode: Episode, env: int, start: int, stop: int, c: _Columns) -> None:
        """Steps ``start:stop`` of env ``env``: per step, its training message, then its view."""
        info = self.episode_info
        rows = {name: array[env, start:stop] for name, array in c.tensors.items()}
        extra = {name: array[env, start:stop] for name, array in c.extra.items()}
        view = self._piece_view(rows, c.step[env, start:stop]) if self.writer.views else None
        for t in range(stop - start):
            s = start + t
            step = int(c.step[env, s])
            log_time = self._log_time(episode, step)
            message = schemas.WireTrainingStep(
                episode=episode.number,
                step=step,
                n_agents=info["n_agents"],
                K=info["K"],
                beta=float(c.beta[env, s]),
                expert_acted=bool(c.expert_acted[env, s]),
                dt=float(c.dt[env, s]),
                done=bool(c.done[env, s]),
                terminated=bool(c.terminated[env, s]),
                truncated=bool(c.truncated[env, s]),
                extra=[_extra_tensor(name, info["extra"][name], array[t]) for name, array in extra.items()],
                **{name: array[t].tobytes() for name, array in rows.items()},
            )
            self.writer.write(schemas.TRAINING_TOPIC, log_time, message.SerializeToString(), step)
            if view is not None:
                self._write_view(log_time, episode.number, step, rows, t, view, message)
        episode.steps += stop - start
        episode.cost += float(-rows["reward"][:, 0].astype(np.float64).sum())  # the flock shares its reward

    def _piece_view(self, rows: dict[str, np.ndarray], steps: np.ndarray) -> dict:
        """What the Foxglove topics show of a piece: the links of its shown steps (found as they are
        written, a block at a time) and the per-step means."""
        shown = steps % self.view_every == 0
        return {
            "shown": shown,
            "links": foxglove.communication_links(rows["position"][shown], self.scenario.config.radius),
            "mean_speed": foxglove.mean_norm(rows["velocity"]),
            "mean_command": foxglove.mean_norm(rows["action"]),
        }

    def _write_view(self, log_time: int, episode: int, step: int, rows, t: int, view: dict, message) -> None:
        """Step ``t`` of a piece on the Foxglove topics: metrics, and if shown, agents, velocities and links."""
        if view["shown"][t]:
            position, velocity = rows["position"][t], rows["velocity"][t]
            links = foxglove.shown_links(next(view["links"]), self.view_stride)
            self.writer.write(schemas.AGENTS_TOPIC, log_time, foxglove.point_cloud(log_time, position, velocity))
            scene = foxglove.scene_update(log_time, position, velocity, links, self.view_stride)
            self.writer.write(schemas.SCENE_TOPIC, log_time, scene)
        metrics = foxglove.step_metrics(
            episode,
            step,
            float(rows["reward"][t, 0]),
            float(view["mean_speed"][t]),
            float(view["mean_command"][t]),
            message.beta,
            message.expert_acted,
        )
        self.writer.write(schemas.METRICS_TOPIC, log_time, json.dumps(metrics).encode())

    def _end_episode(self, episode: Episode) -> None:
        last = episode.first_step + episode.steps - 1
        record = {
            "episode": episode.number,
            **self.episode_info,
            "steps": episode.steps,
            "first_step": episode.first_step,
            "cost": episode.cost,
            "start_time": schemas.json_time(episode.origin_ns),
        }
        self.writer.end_episode(self._log_time(episode, last), record)


def _extra_tensor(name: str, dtype: str, array: np.ndarray):
    """One step's extra agent state ``[N, *shape]`` as a wire ``Tensor`` (bool and int32 as sfixed32)."""
    data = {"float32": array.tobytes()} if dtype == "float32" else {"int32": array.astype("<i4").tobytes()}
    return schemas.WireTensor(name=name, dtype=dtype, shape=np.asarray(array.shape[1:], "<i4").tobytes(), **data)
