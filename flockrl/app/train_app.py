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
"""

from __future__ import annotations

import math
import sys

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


def main(run: Run) -> dict:
    out = run.out
    with rundir.lock(out), StopSignals() as stop:
        start = resume.start_training(out, run.config_dict())
        if start.done:
            print(f"flockrl: {out} holds this run complete ({start.episode} episodes, {rundir.RESULTS}): nothing to do")
            return rundir.read_results(out)
        try:
            return train(run, start, stop)
        except Stop as stopped:
            where = checkpoint.last_checkpoint(out)
            print(
                f"flockrl: stopped by {stopped.args[0]}; {where}; run the same command again to continue",
                file=sys.stderr,
            )
            raise SystemExit(128 + stopped.signum) from None


def train(run: Run, start: resume.Continuation, stop: StopSignals) -> dict:
    """The round loop of every algorithm: collect, learn, log, evaluate, checkpoint; then the final test."""
    cfg, out = run.cfg, run.out
    t = cfg.trainer
    algorithm_cls = algorithm_class(cfg.algorithm.name)
    aggregation = Aggregation(K=cfg.policy.K, shift=cfg.policy.shift)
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
    with (
        run.archive(aggregation, first_episode=first_episode, continuing=start.here) as archive,
        run.tracking() as tracker,
        run.viewer() as view,
    ):
        algorithm = algorithm_cls.from_run(run, archive, view)
        collector = algorithm.collector
        replay = checkpoint.ReplayLog(out, t.buffer_capacity)
        state = resume.TrainingState(out, run.config_dict(), algorithm, replay)
        if start.data is not None:
            state.restore(start)
        total = collector.total_episodes
        bar = tqdm(total=total, initial=collector.episodes, desc=f"training ({cfg.algorithm.name})", unit="ep")
        eval_cost, saved_at = math.nan, collector.episodes
        with open(out / rundir.METRICS, "ab") as metrics, bar:  # the bar closed however the loop ends: a line after it
            stop.deferred = True
            round_start = state.elapsed
            for batch in collector:
                collect_s = state.elapsed - round_start
                episode, B = collector.episodes, batch.batch_size[0]
                update_start = state.elapsed
                figures = algorithm.learn(batch)
                check_loss(algorithm, figures["loss"], episode)
                if algorithm.stored is not None:  # on disk, for a resume to rebuild the replay buffer
                    replay.append(episode, algorithm.stored, checkpoint.last_checkpoint(out))
                row = {"episode": episode, **figures, "collect_s": collect_s, "update_s": state.elapsed - update_start}
                last = episode == total
                if episode % t.eval_every < B or last:
                    quick = measure(
                        quick_env, algorithm.controller(), quick_env.max_steps, cfg.eval.seed, snapshot_steps=()
                    )
                    eval_cost = row["eval_cost"] = float(quick.costs.mean())
                    row["eval_s"] = quick.seconds
                row["elapsed_s"] = state.elapsed
                resume.write_row(out, metrics, row)
                loggers.log_round(tracker, row)
                bar.update(episode - bar.n)
                shown = {key: f"{figures[key]:.3g}" for key in algorithm.progress}
                bar.set_postfix(**shown, eval_cost=f"{eval_cost:.4g}")
                if episode % t.checkpoint_every < B or last or stop.received:
                    state.save()
                    saved_at = episode
                if stop.received:
                    break
                round_start = state.elapsed
            stop.deferred = False
        if saved_at != collector.episodes:  # nothing was collected after the resumed checkpoint
            state.save()
        collector.shutdown()
        if stop.received:
            raise Stop(stop.received)
        train_seconds = state.elapsed
        print(f"trained in {train_seconds:.1f} s; checkpoint: {out / rundir.CHECKPOINT}")
        summary = final_test.score(run, "gnn", algorithm.controller(), archive, view)
        loggers.log_evaluation(tracker, summary, step=collector.episodes)
    summary["train_seconds"] = train_seconds
    final_test.write(out, summary)
    return summary


def check_loss(algorithm: Algorithm, loss: float, episode: int) -> None:
    """A loss that is not finite means diverged weights: stop before they are checkpointed."""
    if not math.isfinite(loss):
        option, lr = algorithm.lr_option, algorithm.lr
        raise BadInput(
            f"the training loss became {loss} at episode {episode}: the weights diverged; {option}={lr} is too "
            f"large for these batches (try {option}={lr / 10:g}{algorithm.diverged_hint})"
        )
