"""flockrl-train, top to bottom (in the manner of TorchRL's sota-implementations): decide how the
run starts in its directory, build the policy, learner and collector, then one ``for batch in
collector`` loop that adds, updates, logs, evaluates and checkpoints; then the final test.

Every round writes one line to ``metrics.jsonl`` (beta, loss, the expert's share, the training
cost, buffer size, timings, the quick evaluation's cost when one ran); a checkpoint (see
:mod:`flockrl.app.resume`) is committed every ``trainer.checkpoint_every`` episodes, at the end,
and when the run is asked to stop.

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

from flockrl.app import checkpoint, loggers, memory, results, resume, rundir
from flockrl.app.factory import Run
from flockrl.app.signals import Stop, StopSignals
from flockrl.errors import BadInput
from flockrl.keys import BETA, EXPERT_ACTED, HISTORY, REWARD
from flockrl.learn.evaluate import measure
from flockrl.learn.imitation import non_finite


def main(run: Run) -> dict:
    out = run.out
    with rundir.lock(out), StopSignals() as stop:
        start = resume.start_training(out, run.config_dict())
        if start.done:
            print(f"flockrl: {out} holds this run complete ({start.episode} episodes, {rundir.RESULTS}): nothing to do")
            return rundir.read_results(out)
        try:
            if run.cfg.algorithm.name != "dagger":
                from flockrl.app import rl_app

                return rl_app.train(run, start, stop)
            return train(run, start, stop)
        except Stop as stopped:
            where = resume.last_checkpoint(out)
            print(
                f"flockrl: stopped by {stopped.args[0]}; {where}; run the same command again to continue",
                file=sys.stderr,
            )
            raise SystemExit(128 + stopped.signum) from None


def train(run: Run, start: resume.Continuation, stop: StopSignals) -> dict:
    cfg, out = run.cfg, run.out
    t = cfg.trainer
    policy = run.gnn()
    memory.check_run(run, "train", policy.aggregation.K)  # a size that cannot fit fails here, not in the OOM killer
    learner = run.learner(policy)
    quick_env = run.env(
        t.eval_episodes,
        policy.aggregation,
        seed=cfg.eval.seed,
        flock_steps=t.eval_episodes * run.scenario.config.max_steps * (t.episodes // t.eval_every + 1),
    )
    if start.here:
        rundir.continue_metrics(out, start.episode, start.metrics_bytes)
    with (
        run.archive(policy.aggregation, first_episode=start.episode, continuing=start.here) as archive,
        run.tracking() as tracker,
        run.viewer() as view,
    ):
        collector = run.collector(policy, archive, view)
        replay = checkpoint.ReplayLog(out, t.buffer_capacity)
        state = resume.TrainingState(out, run.config_dict(), policy, learner, collector, replay)
        if start.data is not None:
            state.restore(start)
        bar = tqdm(total=collector.total_episodes, initial=collector.episodes, desc="training", unit="ep")
        eval_cost, saved_at = math.nan, collector.episodes
        with open(out / rundir.METRICS, "ab") as metrics, bar:  # the bar closed however the loop ends: a line after it
            stop.deferred = True
            round_start = state.elapsed
            for batch in collector:
                collect_s = state.elapsed - round_start
                episode, B = collector.episodes, batch.batch_size[0]
                steps = batch.select(HISTORY, run.expert_cls.label_key).reshape(-1)
                check_finite(run, steps, episode - B, episode)
                learner.add(steps)
                replay.append(episode, steps, resume.last_checkpoint(out))
                update_start = state.elapsed
                loss = learner.update(t.updates_per_episode * B)
                check_loss(run, loss, episode)
                row = {
                    "episode": episode,
                    "beta": float(batch[BETA][:, 0].mean()),
                    "loss": loss,
                    "expert_fraction": float(batch[EXPERT_ACTED].float().mean()),
                    "train_cost": float(-batch["next"][REWARD][..., 0, 0].sum(-1).mean()),
                    "buffer_steps": len(learner.buffer),
                    "collect_s": collect_s,
                    "update_s": state.elapsed - update_start,
                }
                last = episode == collector.total_episodes
                if episode % t.eval_every < B or last:
                    quick = measure(quick_env, policy, quick_env.max_steps, cfg.eval.seed, snapshot_steps=())
                    eval_cost = row["eval_cost"] = float(quick.costs.mean())
                    row["eval_s"] = quick.seconds
                row["elapsed_s"] = state.elapsed
                resume.write_row(out, metrics, row)
                loggers.log_round(tracker, row)
                bar.update(episode - bar.n)
                bar.set_postfix(beta=f"{row['beta']:.3f}", loss=f"{loss:.3g}", eval_cost=f"{eval_cost:.4g}")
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
        print(f"trained in {train_seconds:.1f} s; checkpoint: {out / checkpoint.NAME}")
        summary = results.score(run, "gnn", policy, archive, view)
        loggers.log_evaluation(tracker, summary, step=collector.episodes)
    summary["train_seconds"] = train_seconds
    results.write(out, summary)
    return summary


def check_finite(run: Run, steps, first: int, last: int) -> None:
    """Nothing non-finite enters the replay buffer: it would turn every weight to NaN."""
    key = non_finite(steps)  # the learner's own rule (ImitationLearner.add), said with the episodes and source
    if key is not None:
        source = f"archive={run.cfg.archive!r}" if run.cfg.collector.name == "offline" else "the simulated flocks"
        raise BadInput(
            f"the training data of episodes {first + 1}..{last} holds non-finite {key[-1]!r} values ({source}): "
            "nothing non-finite may enter the replay buffer"
        )


def check_loss(run: Run, loss: float, episode: int) -> None:
    """A loss that is not finite means diverged weights: stop before they are checkpointed."""
    if not math.isfinite(loss):
        lr = run.cfg.trainer.lr
        raise BadInput(
            f"the training loss became {loss} at episode {episode}: the weights diverged; trainer.lr={lr} is too "
            f"large for these batches (try trainer.lr={lr / 10:g})"
        )
