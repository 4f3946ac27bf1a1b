"""flockrl-train, top to bottom (in the manner of TorchRL's sota-implementations and CleanRL):
decide how the run starts in its directory, build the algorithm (``algorithm=``: DAgger, PPO or a
plugin's, :mod:`flockrl.learn.algorithms`), then one ``for batch in collector`` loop that hands
each batch to the algorithm, logs what it returns, evaluates and checkpoints; then the final
test. The loop knows nothing of the algorithm but :class:`~flockrl.learn.algorithm.Algorithm`'s
interface.

Every round writes one line to ``metrics.jsonl`` (the algorithm's figures: DAgger's beta, loss,
the expert's share, the training cost and buffer size, PPO's losses and the actor's spread; the
timings; the quick evaluation's cost when one ran); a checkpoint (see :mod:`flockrl.app.rundir.resume`)
is committed every ``trainer.checkpoint_every`` episodes, at the end, and when the run is asked
to stop.

A run continues where it stands: rerun into its directory, it resumes from its checkpoint and
its result is the uninterrupted run's, bit for bit at a fixed thread count (weights, metrics but
their timings, archived episodes). SIGTERM (Slurm's preemption, ``kill``) and Ctrl-C end the
round in flight, commit a checkpoint, close the archive and exit with one line; a second one
stops at once.

Members of a sweep that differ only in their seeds train together (flockrl's stacked launcher,
``hydra/launcher=stacked``): :func:`train_together` runs the same loop over a group of runs, each
with its own directory, files, algorithm and flocks, collected in one batch of flocks
(:func:`~flockrl.learn.members.collect_together`) and learned from in one call
(:meth:`~flockrl.learn.algorithm.Algorithm.learn_together`). A run alone is a group of one.
"""

from __future__ import annotations

import contextlib
import math
import sys
from collections.abc import Iterator
from dataclasses import dataclass, field

import torch
from tqdm.auto import tqdm

from flockrl.app import rundir
from flockrl.app.factory import Run
from flockrl.app.machine import memory
from flockrl.app.machine.signals import Stop, StopSignals
from flockrl.app.results import final_test, loggers
from flockrl.app.rundir import checkpoint, resume
from flockrl.errors import BadInput
from flockrl.keys import Aggregation
from flockrl.learn.algorithm import Algorithm
from flockrl.learn.algorithms import algorithm_class
from flockrl.learn.evaluate import measure
from flockrl.learn.members import collect_together, lockstep


def main(run: Run) -> dict:
    return train_together([run])[0]


def train_together(runs: list[Run]) -> list[dict]:
    """Train ``runs`` (a group: configs alike but for their seeds) side by side; each one's results.

    Each run continues where it stands in its directory; runs that stand at the same episode train
    together (on a fresh start, all of them), a complete one is only read back."""
    with contextlib.ExitStack() as locks, StopSignals() as stop:
        for run in runs:
            locks.enter_context(rundir.lock(run.out))
        starts = [resume.start_training(run.out, run.config_dict(), run.hydras) for run in runs]
        results = {}
        for k, (run, start) in enumerate(zip(runs, starts)):
            if start.done:
                print(
                    f"flockrl: {run.out} holds this run complete ({start.episode} episodes, {rundir.RESULTS}): "
                    "nothing to do"
                )
                results[k] = rundir.read_results(run.out)
        waves = {}  # the runs to train, by the episode they stand at
        for k, start in enumerate(starts):
            if k not in results:
                waves.setdefault(start.episode, []).append(k)
        try:
            for wave in waves.values():
                summaries = train([runs[k] for k in wave], [starts[k] for k in wave], stop)
                results.update(zip(wave, summaries))
        except Stop as stopped:
            for run in runs:
                where = checkpoint.last_checkpoint(run.out)
                print(
                    f"flockrl: stopped by {stopped.args[0]}; {where}; run the same command again to continue",
                    file=sys.stderr,
                )
            raise SystemExit(128 + stopped.signum) from None
    return [results[k] for k in range(len(runs))]


@dataclass
class Member:
    """One run of a group as the round loop keeps it: its algorithm, state, files and last evaluation."""

    run: Run
    algorithm: Algorithm
    state: resume.TrainingState
    replay: checkpoint.ReplayLog
    quick_env: object
    archive: object
    view: object
    tracker: object
    metrics: object = None
    eval_cost: float = math.nan
    saved_at: int = 0
    figures: dict = field(default_factory=dict)


def train(runs: list[Run], starts: list[resume.Continuation], stop: StopSignals) -> list[dict]:
    """The round loop of every algorithm: collect, learn, log, evaluate, checkpoint; then the final
    test. ``runs`` (standing at one episode: ``starts``) go round by round together."""
    cfg = runs[0].cfg
    algorithm_cls = algorithm_class(cfg.algorithm.name)
    aggregation = Aggregation(K=cfg.policy.K, shift=cfg.policy.shift)
    runs[0].compile_plan.lead([run.compile_plan for run in runs[1:]])  # one transition steps all their flocks
    with contextlib.ExitStack() as held:
        members = [
            enter(held, run, start, algorithm_cls, aggregation, len(runs) > 1) for run, start in zip(runs, starts)
        ]
        collectors = [m.algorithm.collector for m in members]
        rounds(members, collectors, algorithm_cls, stop)
        for m in members:
            if m.saved_at != collectors[0].episodes:  # nothing was collected after the resumed checkpoint
                with m.algorithm.own_stream():
                    m.state.save()
            m.algorithm.collector.shutdown()
        if stop.received:
            raise Stop(stop.received)
        train_seconds = [m.state.elapsed for m in members]
        for m, seconds in zip(members, train_seconds):
            print(f"trained in {seconds:.1f} s; checkpoint: {m.run.out / rundir.CHECKPOINT}")
        controllers = [m.algorithm.controller() for m in members]
        summaries = final_test.score_together(
            runs, "gnn", controllers, [m.archive for m in members], [m.view for m in members]
        )
        for m, summary, seconds in zip(members, summaries, train_seconds):
            loggers.log_evaluation(m.tracker, summary, step=collectors[0].episodes)
            summary["train_seconds"] = seconds
    for m, summary in zip(members, summaries):
        final_test.write(m.run.out, summary)
    return summaries


def rounds(members: list[Member], collectors: list, algorithm_cls, stop: StopSignals) -> None:
    """Round after round until the collectors end or a stop is asked: collect, learn, log,
    evaluate, checkpoint, for every member."""
    with contextlib.ExitStack() as held:  # the bar and metrics files closed however the loop ends: a line after it
        _rounds(members, collectors, algorithm_cls, stop, held)


def _rounds(members, collectors, algorithm_cls, stop, held) -> None:
    first, t, cfg = collectors[0], members[0].run.cfg.trainer, members[0].run.cfg
    together = f", {len(members)} runs together" if len(members) > 1 else ""
    bar = held.enter_context(
        tqdm(total=first.total_episodes, initial=first.episodes, desc=f"training ({cfg.algorithm.name}{together})",
             unit="ep")
    )  # fmt: skip
    for m in members:
        m.metrics = held.enter_context(open(m.run.out / rundir.METRICS, "ab"))
        m.saved_at = first.episodes
    stop.deferred = True
    clock = members[0].state
    round_start = clock.elapsed
    for batches in batches_of(members):
        collect_s = clock.elapsed - round_start
        episode, B = first.episodes, batches[0].batch_size[0]
        update_start = clock.elapsed
        figures = algorithm_cls.learn_together([m.algorithm for m in members], batches)
        update_s = clock.elapsed - update_start
        last = episode == first.total_episodes
        for m, said in zip(members, figures):
            check_loss(m.algorithm, said["loss"], episode)
            if m.algorithm.stored is not None:  # on disk, for a resume to rebuild the replay buffer
                m.replay.append(episode, m.algorithm.stored, checkpoint.last_checkpoint(m.run.out))
            row = {"episode": episode, **said, "collect_s": collect_s, "update_s": update_s}
            if episode % t.eval_every < B or last:
                with m.algorithm.own_stream():
                    quick = measure(
                        m.quick_env, m.algorithm.controller(), m.quick_env.max_steps, cfg.eval.seed, snapshot_steps=()
                    )
                m.eval_cost = row["eval_cost"] = float(quick.costs.mean())
                row["eval_s"] = quick.seconds
            row["elapsed_s"] = m.state.elapsed
            resume.write_row(m.run.out, m.metrics, row)
            loggers.log_round(m.tracker, row)
            if episode % t.checkpoint_every < B or last or stop.received:
                with m.algorithm.own_stream():  # the checkpoint keeps this run's stream
                    m.state.save()
                m.saved_at = episode
            m.figures = said
        bar.update(episode - bar.n)
        shown = {key: f"{mean(m.figures[key] for m in members):.3g}" for key in algorithm_cls.progress}
        bar.set_postfix(**shown, eval_cost=f"{mean(m.eval_cost for m in members):.4g}")
        if stop.received:
            break
        round_start = clock.elapsed
    stop.deferred = False


def batches_of(members: list[Member]) -> Iterator[list]:
    """Each round's batches, one per member: in lockstep where the collectors can
    (:func:`~flockrl.learn.members.collect_together`), else in turns, each within its own stream."""
    collectors = [m.algorithm.collector for m in members]
    if len(members) == 1 or lockstep(collectors):
        yield from collect_together(collectors)
        return
    iterators = [iter(c) for c in collectors]
    while True:
        batches = []
        for m, batches_of_member in zip(members, iterators):
            with m.algorithm.own_stream():
                batch = next(batches_of_member, None)
            if batch is None:
                return
            batches.append(batch)
        yield batches


def enter(
    held: contextlib.ExitStack, run: Run, start: resume.Continuation, algorithm_cls, aggregation, group: bool
) -> Member:
    """One run of the loop: its quick-evaluation env, archive, tracker and viewer (closed by
    ``held``), its algorithm and state, restored from its checkpoint where it continues; in a
    ``group``, with its own draws from torch's global stream."""
    cfg, out, t = run.cfg, run.out, run.cfg.trainer
    memory.check_run(run, "train", aggregation.K)  # a size that cannot fit fails here, not in the OOM killer
    quick_env = run.env(
        t.eval_episodes,
        aggregation,
        seed=cfg.eval.seed,
        role="quick evaluation",
        flock_steps=t.eval_episodes * run.scenario.config.max_steps * (t.episodes // t.eval_every + 1),
    )
    if start.here:
        rundir.continue_metrics(out, start.episode, start.metrics_bytes)
    # Without the training's episodes, the archive's final test is numbered after them.
    first_episode = start.episode if algorithm_cls.records_training else t.episodes
    archive = held.enter_context(run.archive(aggregation, first_episode=first_episode, continuing=start.here))
    tracker = held.enter_context(run.tracking())
    view = held.enter_context(run.viewer())
    torch.manual_seed(cfg.seed)  # as in its own job: a group's members are made one after another
    algorithm = algorithm_cls.from_run(run, archive, view)
    replay = checkpoint.ReplayLog(out, t.buffer_capacity)
    state = resume.TrainingState(out, run.config_dict(), algorithm, replay)
    if start.data is not None:
        state.restore(start)
    if group:  # beside others, each run draws from torch's global stream as in its own job
        algorithm.stream = torch.get_rng_state()
    return Member(run, algorithm, state, replay, quick_env, archive, view, tracker)


def mean(values) -> float:
    values = list(values)
    return sum(values) / len(values)


def check_loss(algorithm: Algorithm, loss: float, episode: int) -> None:
    """A loss that is not finite means diverged weights: stop before they are checkpointed."""
    if not math.isfinite(loss):
        option, lr = algorithm.lr_option, algorithm.lr
        raise BadInput(
            f"the training loss became {loss} at episode {episode}: the weights diverged; {option}={lr} is too "
            f"large for these batches (try {option}={lr / 10:g}{algorithm.diverged_hint})"
        )
