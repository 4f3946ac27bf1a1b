"""The training loop of flockrl-train, top to bottom (in the manner of TorchRL's
sota-implementations): build the policy, learner and collector, then one ``for batch in
collector`` loop that adds, updates, logs, evaluates and checkpoints; then the evaluation.

Every round writes one line to ``metrics.jsonl`` (beta, loss, the expert's share, the training
cost, buffer size, timings, the quick evaluation's cost when one ran); a checkpoint is written
every ``trainer.checkpoint_every`` episodes and at the end.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import torch
from tqdm.auto import tqdm

from flockrl import checkpoint, loggers
from flockrl.build import Run
from flockrl.errors import BadInput
from flockrl.evaluate import evaluate_controller
from flockrl.keys import BETA, EXPERT_ACTED, REWARD
from flockrl.memory import check_run


def train(run: Run) -> dict:
    cfg, out = run.cfg, run.out
    t = cfg.trainer
    policy = run.gnn()
    check_run(run, "train", policy.aggregation.K)  # a size that cannot fit fails here, not in the OOM killer
    learner = run.learner(policy)
    quick_env = run.env(t.eval_episodes, policy.aggregation, seed=cfg.eval.seed)
    with run.archive(policy.aggregation) as archive, run.tracking() as tracker:
        collector = run.collector(policy, archive)
        if t.resume:
            resume(run, t.resume, policy, learner, collector)
        bar = tqdm(total=collector.total_episodes, initial=collector.episodes, desc="training", unit="ep")
        start = round_start = time.perf_counter()
        eval_cost, saved_at = math.nan, collector.episodes
        with open(out / "metrics.jsonl", "a") as metrics:
            for batch in collector:
                collect_s = time.perf_counter() - round_start
                episode, B = collector.episodes, batch.batch_size[0]
                learner.add(batch)
                update_start = time.perf_counter()
                loss = learner.update(t.updates_per_episode * B)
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
                row["elapsed_s"] = time.perf_counter() - start
                metrics.write(json.dumps(row) + "\n")
                metrics.flush()
                loggers.log_round(tracker, row)
                bar.update(episode - bar.n)
                bar.set_postfix(beta=f"{row['beta']:.3f}", loss=f"{loss:.3g}", eval_cost=f"{eval_cost:.4g}")
                if episode % t.checkpoint_every < B or last:
                    save(run, out, policy, learner, collector)
                    saved_at = episode
                round_start = time.perf_counter()
        bar.close()
        if saved_at != collector.episodes:  # the last round fell between checkpoints
            save(run, out, policy, learner, collector)
        collector.shutdown()
        train_seconds = time.perf_counter() - start
        print(f"trained in {train_seconds:.1f} s; checkpoint: {out / 'checkpoint.pt'}")
        summary = run.evaluate("gnn", policy, archive)
        loggers.log_evaluation(tracker, summary, step=collector.episodes)
    summary["train_seconds"] = train_seconds
    (out / "results.json").write_text(json.dumps(summary, indent=1))
    return summary


def save(run: Run, out: Path, policy, learner, collector) -> None:
    """The checkpoint (policy, config, learner and collector state) and the replay buffer beside it."""
    state = {"episode": collector.episodes, "learner": learner.state_dict()}
    if not getattr(collector, "remote", False):
        state["collector"] = collector.state_dict()
    checkpoint.save(out / "checkpoint.pt", policy, run.config_dict(), **state)
    checkpoint.write_atomically(learner.buffer.state_dict(), out / "buffer.pt")


def resume(run: Run, path: str, policy, learner, collector) -> None:
    """Continue from ``path``: weights, optimizer, collector (schedule, random streams), buffer."""
    data = checkpoint.load(path)
    kind, now = data["config"]["collector"]["name"], run.cfg.collector.name
    if "collector" not in data or kind != now:
        raise BadInput(f"trainer.resume={path!r} continues a collector={kind} run, not collector={now}")
    checkpoint.check_architecture(data["policy"]["arch"], run.cfg.policy, path, set(checkpoint.ARCH_KEYS))
    policy.load_state_dict(checkpoint.policy_from(data, path).state_dict())
    learner.load_state_dict(data["learner"])
    collector.load_state_dict(data["collector"])
    buffer = Path(path).with_name("buffer.pt")
    if buffer.is_file():
        learner.buffer.load_state_dict(torch.load(buffer, map_location=run.cfg.device, weights_only=True))
    else:
        print(f"flockrl: no {buffer} beside the checkpoint; resuming with an empty replay buffer")
