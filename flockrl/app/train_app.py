"""The training loop of flockrl-train, top to bottom (in the manner of TorchRL's
sota-implementations): build the policy, learner and collector, then one ``for batch in
collector`` loop that adds, updates, logs, evaluates and checkpoints; then the evaluation.

Every round writes one line to ``metrics.jsonl`` (beta, loss, the expert's share, the training
cost, buffer size, timings, the quick evaluation's cost when one ran); a checkpoint (see
:mod:`flockrl.app.checkpoint`) is committed every ``trainer.checkpoint_every`` episodes, at the end,
and when the run is asked to stop.

A run continues where it stands (see :mod:`flockrl.app.rundir`): rerun into its directory, it
resumes from its checkpoint and its result is the uninterrupted run's, bit for bit at a fixed
thread count (weights, metrics but their timings, archived episodes). SIGTERM (Slurm's
preemption, ``kill``) and Ctrl-C end the round in flight, commit a checkpoint, close the archive
and exit with one line; a second one stops at once.
"""

from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path

import torch
from tqdm.auto import tqdm

from flockrl.app import checkpoint, loggers, results, rundir
from flockrl.app.factory import Run
from flockrl.app.memory import check_run
from flockrl.errors import BadInput
from flockrl.keys import BETA, EXPERT_ACTED, HISTORY, REWARD
from flockrl.learn.evaluate import evaluate_controller


def train(run: Run) -> dict:
    out = run.out
    with rundir.lock(out), rundir.StopSignals() as stop:
        start = rundir.start_training(out, run.config_dict())
        if start.done:
            print(f"flockrl: {out} holds this run complete ({start.episode} episodes, {rundir.RESULTS}): nothing to do")
            return json.loads((out / rundir.RESULTS).read_text())
        try:
            return _train(run, start, stop)
        except rundir.Stop as stopped:
            name = stopped.args[0]
            where = _last_checkpoint(out)
            print(f"flockrl: stopped by {name}; {where}; run the same command again to continue", file=sys.stderr)
            raise SystemExit(128 + stopped.signum) from None


def _last_checkpoint(out: Path) -> str:
    """What a failure or a stop leaves: the last committed checkpoint, said truthfully."""
    path = out / checkpoint.NAME
    if not path.is_file():
        return "no checkpoint of this run was written yet"
    try:
        episode = torch.load(path, map_location="cpu", weights_only=True)["episode"]
    except Exception:  # noqa: BLE001 - what it says then is only that the file is there
        return f"the last checkpoint is {path}"
    return f"the last complete checkpoint, {path} at episode {episode}, is intact"


def _train(run: Run, start: rundir.Continuation, stop: rundir.StopSignals) -> dict:
    cfg, out = run.cfg, run.out
    t = cfg.trainer
    policy = run.gnn()
    check_run(run, "train", policy.aggregation.K)  # a size that cannot fit fails here, not in the OOM killer
    learner = run.learner(policy)
    replay = checkpoint.ReplayLog(out, t.buffer_capacity)
    quick_evaluations = t.episodes // t.eval_every + 1
    quick_env = run.env(
        t.eval_episodes,
        policy.aggregation,
        seed=cfg.eval.seed,
        flock_steps=t.eval_episodes * run.scenario.config.max_steps * quick_evaluations,
    )
    data, elapsed = start.data, 0.0
    if start.here:
        rundir.continue_metrics(out, start.episode)
    with (
        run.archive(policy.aggregation, first_episode=start.episode, continuing=start.here) as archive,
        run.tracking() as tracker,
    ):
        collector = run.collector(policy, archive)
        if data is not None:
            restore(run, data, start.source, policy, learner, collector, replay)
            elapsed = data["elapsed_s"]
        bar = tqdm(total=collector.total_episodes, initial=collector.episodes, desc="training", unit="ep")
        clock = time.perf_counter() - elapsed
        round_start = time.perf_counter()
        eval_cost, saved_at = math.nan, collector.episodes

        def save() -> None:
            state = {"learner": learner.state_dict(), "torch_rng": torch.get_rng_state()}
            state["collector"] = None if getattr(collector, "remote", False) else collector.state_dict()
            state["elapsed_s"] = time.perf_counter() - clock
            last = _last_checkpoint(out)
            checkpoint.save(out, policy, run.config_dict(), collector.episodes, replay, last, **state)

        with open(out / rundir.METRICS, "a") as metrics:
            stop.deferred = True
            for batch in collector:
                collect_s = time.perf_counter() - round_start
                episode, B = collector.episodes, batch.batch_size[0]
                steps = batch.select(HISTORY, run.expert_cls.label_key).reshape(-1)
                check_finite(run, steps, episode - B, episode)
                learner.add(steps)
                replay.append(episode, steps, _last_checkpoint(out))
                update_start = time.perf_counter()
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
                    "update_s": time.perf_counter() - update_start,
                }
                last = episode == collector.total_episodes
                if episode % t.eval_every < B or last:
                    quick = evaluate_controller(
                        quick_env, policy, quick_env.max_steps, cfg.eval.seed, snapshot_steps=()
                    )
                    eval_cost = row["eval_cost"] = float(quick.costs.mean())
                    row["eval_s"] = quick.seconds
                row["elapsed_s"] = time.perf_counter() - clock
                metrics.write(json.dumps(row, allow_nan=False) + "\n")
                metrics.flush()
                loggers.log_round(tracker, row)
                bar.update(episode - bar.n)
                bar.set_postfix(beta=f"{row['beta']:.3f}", loss=f"{loss:.3g}", eval_cost=f"{eval_cost:.4g}")
                if episode % t.checkpoint_every < B or last or stop.received:
                    save()
                    saved_at = episode
                if stop.received:
                    break
                round_start = time.perf_counter()
            stop.deferred = False
        bar.close()
        if saved_at != collector.episodes:  # nothing was collected after the resumed checkpoint
            save()
        collector.shutdown()
        if stop.received:
            raise rundir.Stop(stop.received)
        train_seconds = time.perf_counter() - clock
        print(f"trained in {train_seconds:.1f} s; checkpoint: {out / checkpoint.NAME}")
        summary = run.evaluate("gnn", policy, archive)
        loggers.log_evaluation(tracker, summary, step=collector.episodes)
    summary["train_seconds"] = train_seconds
    results.write(out, summary)
    return summary


def check_finite(run: Run, steps, first: int, last: int) -> None:
    """Nothing non-finite enters the replay buffer: it would turn every weight to NaN."""
    for key in steps.keys(True, True):
        if not torch.isfinite(steps.get(key)).all():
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


def restore(run: Run, data: dict, source: Path, policy, learner, collector, replay) -> None:
    """Continue from a loaded checkpoint: weights, optimizer (at the config's learning rate and schedule),
    collector (schedule, random streams, pending flocks), torch's random stream and the buffer."""
    kind, now = data["config"]["collector"]["name"], run.cfg.collector.name
    if kind != now:
        raise BadInput(f"the checkpoint {source} continues a collector={kind} run, not collector={now}")
    policy.load_state_dict(checkpoint.policy_from(data, source).state_dict())
    learner.load_state_dict(data["learner"])  # at the config's lr and schedule: they may change
    collector.load_state_dict(data["collector"])
    replay.load(data["replay"], source, lambda steps: learner.add(steps, observe=False))  # seen before
    torch.set_rng_state(data["torch_rng"])
