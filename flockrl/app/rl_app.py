"""flockrl-train's reinforcement learning (``algorithm=mappo`` or ``algorithm=ippo``), top to
bottom as :mod:`flockrl.app.train_app` is for DAgger: the PPO learner (:mod:`flockrl.learn.ppo`)
and its collector, then one ``for batch in collector`` loop that updates, logs, evaluates and
checkpoints; then the same final test against the experts.

Each round is ``collector.num_envs`` flocks of whole episodes (``scenario.max_steps`` steps),
sampled from the actor; ``trainer.episodes``, ``eval_every``, ``eval_episodes`` and
``checkpoint_every`` mean what they mean for DAgger (``trainer.lr``, the replay buffer and the
beta schedule are DAgger's and unused here: PPO's are under ``algorithm.*``). The run directory
holds what a DAgger run's holds: ``metrics.jsonl`` (one line a round: the PPO losses, the actor's
spread, the training cost, timings, the quick evaluation's cost), ``checkpoint.pt`` (the
deterministic controller as the policy, so flockrl-eval flies it as any GNN; the actor, critic,
Adam and every random stream as the training state: a stopped run continues bit for bit) and
``results.json``. The archive records the final test's episodes (the training's are not
recorded: they carry no expert label to learn from), and ``viewer=foxglove`` shows it live.
"""

from __future__ import annotations

import math

from tqdm.auto import tqdm

from flockrl.app import checkpoint, loggers, memory, resume, rundir
from flockrl.app import results as results_
from flockrl.app.factory import Run
from flockrl.app.signals import Stop, StopSignals
from flockrl.errors import BadInput
from flockrl.keys import REWARD
from flockrl.learn.evaluate import measure


def train(run: Run, start: resume.Continuation, stop: StopSignals) -> dict:
    cfg, out = run.cfg, run.out
    t = cfg.trainer
    learner = run.ppo()
    aggregation = learner.gnn.aggregation
    memory.check_run(run, "train", aggregation.K)
    quick_env = run.env(
        t.eval_episodes,
        aggregation,
        seed=cfg.eval.seed,
        flock_steps=t.eval_episodes * run.scenario.config.max_steps * (t.episodes // t.eval_every + 1),
    )
    if start.here:
        rundir.continue_metrics(out, start.episode, start.metrics_bytes)
    # The final test's episodes are numbered after the training's, as in a DAgger run's archive.
    archive_context = run.archive(aggregation, first_episode=t.episodes, continuing=start.here)
    with archive_context as archive, run.tracking() as tracker, run.viewer() as view:
        collector = run.policy_collector(learner)
        replay = checkpoint.ReplayLog(out, t.buffer_capacity)  # stays empty: PPO keeps no replay buffer
        state = resume.TrainingState(out, run.config_dict(), None, learner, collector, replay)
        if start.data is not None:
            state.restore(start)
        bar = tqdm(total=t.episodes, initial=collector.episodes, desc=f"training ({cfg.algorithm.name})", unit="ep")
        eval_cost, saved_at = math.nan, collector.episodes
        with open(out / rundir.METRICS, "ab") as metrics:
            stop.deferred = True
            round_start = state.elapsed
            for batch in collector:
                collect_s = state.elapsed - round_start
                episode, B = collector.episodes, batch.batch_size[0]
                train_cost = float(-batch["next"][REWARD].mean(-2)[..., 0].sum(-1).mean())  # the flock's, per episode
                update_start = state.elapsed
                figures = learner.update(batch)
                check_loss(run, figures["loss"], episode)
                row = {"episode": episode, **figures, "train_cost": train_cost, "collect_s": collect_s}
                row["update_s"] = state.elapsed - update_start
                last = episode >= t.episodes
                if episode % t.eval_every < B or last:
                    quick = measure(
                        quick_env, learner.controller(), quick_env.max_steps, cfg.eval.seed, snapshot_steps=()
                    )
                    eval_cost = row["eval_cost"] = float(quick.costs.mean())
                    row["eval_s"] = quick.seconds
                row["elapsed_s"] = state.elapsed
                resume.write_row(out, metrics, row)
                loggers.log_round(tracker, row)
                bar.update(episode - bar.n)
                bar.set_postfix(
                    loss=f"{figures['loss']:.3g}", train_cost=f"{train_cost:.4g}", eval_cost=f"{eval_cost:.4g}"
                )
                if episode % t.checkpoint_every < B or last or stop.received:
                    state.save()
                    saved_at = episode
                if stop.received:
                    break
                round_start = state.elapsed
            stop.deferred = False
        bar.close()
        if saved_at != collector.episodes:  # nothing was collected after the resumed checkpoint
            state.save()
        collector.shutdown()
        if stop.received:
            raise Stop(stop.received)
        train_seconds = state.elapsed
        print(f"trained in {train_seconds:.1f} s; checkpoint: {out / checkpoint.NAME}")
        summary = results_.score(run, "gnn", learner.controller(), archive, view)
        loggers.log_evaluation(tracker, summary, step=collector.episodes)
    summary["train_seconds"] = train_seconds
    results_.write(out, summary)
    return summary


def check_loss(run: Run, loss: float, episode: int) -> None:
    """A PPO loss that is not finite means diverged weights: stop before they are checkpointed."""
    if not math.isfinite(loss):
        lr = run.cfg.algorithm.lr
        raise BadInput(
            f"the PPO loss became {loss} at episode {episode}: the weights diverged; algorithm.lr={lr} is too large "
            f"for these batches (try algorithm.lr={lr / 10:g}, or policy.input_norm=symlog)"
        )
