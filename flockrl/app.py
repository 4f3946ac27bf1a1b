"""The Hydra apps: ``flockrl-train`` (DAgger, then evaluation) and ``flockrl-eval``.

    flockrl-train                                # the paper's method at its defaults
    flockrl-train experiment=reference           # the original code's protocol
    flockrl-train -m policy.K=1,2,3,4            # one run per K under outputs/multirun/
    flockrl-eval checkpoint=outputs/runs/.../checkpoint.pt scenario=leaders scenario.v_init=2
    flockrl-eval policy=local_expert scenario.radius=2

Every run writes into its Hydra directory: ``metrics.jsonl`` (one line per DAgger round),
``checkpoint.pt`` (policy weights, resolved config, trainer state) and ``buffer.pt`` (the replay
buffer, for resuming), ``results.json`` and the plots under ``plots/``.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import logging
import math
import sys
import time
from pathlib import Path

import hydra
import torch
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf
from tqdm.auto import tqdm

from flockrl import plots
from flockrl.config import register_configs
from flockrl.dagger import EXPERT_ACTED_KEY, BetaSchedule, DAggerCollector
from flockrl.env import FlockingEnv
from flockrl.errors import BadInput
from flockrl.evaluate import evaluate, evaluate_controller
from flockrl.experts import GLOBAL_EXPERT_KEY, LOCAL_EXPERT_KEY, GlobalExpert, LocalExpert
from flockrl.imitation import ImitationLearner
from flockrl.policy import ACTION_KEY, HISTORY_KEY, AggregationGNN
from flockrl.scenario import Scenario, make_scenario

CONFIG_PATH = "pkg://flockrl_conf"
CHECKPOINT_FORMAT = 1
EXPERTS = {"global": (GlobalExpert, GLOBAL_EXPERT_KEY), "local": (LocalExpert, LOCAL_EXPERT_KEY)}
EXPERT_POLICIES = {"global_expert": GlobalExpert, "local_expert": LocalExpert}


# ------------------------------------------------------------------------------ building
def scenario_from(cfg: DictConfig, **overrides) -> Scenario:
    """The configured scenario, validated (a broken plugin or a bad value fails here, first)."""
    return make_scenario(**{**OmegaConf.to_container(cfg.scenario, resolve=True), **overrides})


def make_env(
    cfg: DictConfig, num_envs: int, K: int, shift: str = "mean", max_steps: int | None = None, seed: int | None = None
) -> FlockingEnv:
    scenario = scenario_from(cfg, **({} if max_steps is None else {"max_steps": max_steps}))
    return FlockingEnv(
        scenario,
        num_envs=num_envs,
        history_length=K,
        shift=shift,
        backend=cfg.backend,
        compile_dense=cfg.compile,
        device=cfg.device,
        seed=cfg.seed if seed is None else seed,
    )


def build_gnn(policy_cfg) -> AggregationGNN:
    return AggregationGNN(K=policy_cfg.K, hidden=list(policy_cfg.hidden), activation=policy_cfg.activation)


def output_dir() -> Path:
    return Path(HydraConfig.get().runtime.output_dir)


def setup_torch(cfg: DictConfig) -> None:
    logging.getLogger("torchrl").setLevel(logging.WARNING)
    if cfg.threads is not None:
        torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)


# --------------------------------------------------------------------------- checkpoints
def save_checkpoint(path: Path, policy: AggregationGNN, cfg: DictConfig, **state) -> None:
    data = {
        "flockrl_checkpoint": CHECKPOINT_FORMAT,
        "policy": {"arch": policy.config(), "shift": cfg.policy.shift, "state_dict": policy.state_dict()},
        "config": OmegaConf.to_container(cfg, resolve=True),
        **state,
    }
    tmp = path.with_suffix(".tmp")
    torch.save(data, tmp)
    tmp.replace(path)  # never leave a half-written checkpoint behind


def load_checkpoint(path: str | Path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise BadInput(f"checkpoint={str(path)!r} does not exist: give the checkpoint.pt a flockrl-train run wrote")
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # noqa: BLE001 - any unreadable file gets the same clear message
        raise BadInput(
            f"checkpoint={str(path)!r} is not a readable flockrl checkpoint ({type(err).__name__}: the file is "
            f"truncated, corrupt or not a checkpoint): give the checkpoint.pt a flockrl-train run wrote"
        ) from None
    if not isinstance(data, dict) or data.get("flockrl_checkpoint") != CHECKPOINT_FORMAT or "policy" not in data:
        raise BadInput(
            f"checkpoint={str(path)!r} is not a flockrl checkpoint (format {CHECKPOINT_FORMAT}): "
            f"give the checkpoint.pt a flockrl-train run wrote"
        )
    return data


def policy_from_checkpoint(data: dict, path) -> AggregationGNN:
    arch = data["policy"]["arch"]
    policy = AggregationGNN(K=arch["K"], hidden=arch["hidden"], activation=arch["activation"])
    try:
        policy.load_state_dict(data["policy"]["state_dict"])
    except RuntimeError as err:
        raise BadInput(f"checkpoint={str(path)!r}: its weights do not fit its architecture {arch}: {err}") from None
    return policy


def check_architecture(arch: dict, policy_cfg, path, asked: set[str]) -> None:
    """A checkpoint fixes K, hidden and activation: refuse a config that asks for others."""
    for key in ("K", "hidden", "activation"):
        want = list(policy_cfg[key]) if key == "hidden" else policy_cfg[key]
        if key in asked and want != arch[key]:
            raise BadInput(
                f"checkpoint={str(path)!r} was trained with policy.{key}={arch[key]!r} but "
                f"policy.{key}={want!r} was asked: drop the policy.{key} override or use a "
                f"checkpoint trained with policy.{key}={want!r}"
            )


def asked_policy_keys() -> set[str]:
    """The policy.* keys given on the command line (or by an experiment preset)."""
    overrides = HydraConfig.get().overrides.task
    return {o.split("=", 1)[0].lstrip("+~").split(".", 1)[1] for o in overrides if o.lstrip("+~").startswith("policy.")}


# ---------------------------------------------------------------------------- evaluation
def run_evaluation(cfg: DictConfig, name: str, policy, K: int, shift: str, out: Path) -> dict:
    """Evaluate ``policy`` and the baselines on the same flocks; write results.json and plots."""
    scenario = scenario_from(cfg)
    steps = cfg.eval.steps or scenario.config.max_steps
    controllers = {name: (policy, K)}
    for baseline in cfg.eval.baselines:
        if baseline not in EXPERT_POLICIES:
            raise BadInput(f"eval.baselines has {baseline!r}; allowed: {sorted(EXPERT_POLICIES)}")
        if baseline != name:
            controllers[baseline] = (EXPERT_POLICIES[baseline](), 1)

    def env_for(k: int) -> FlockingEnv:
        return make_env(cfg, cfg.eval.episodes, k, shift, max_steps=steps, seed=cfg.eval.seed)

    results = evaluate(controllers, env_for, steps, cfg.eval.seed, tuple(cfg.eval.snapshot_steps))
    scenario = dataclasses.asdict(scenario.config)
    summary = {
        "scenario": scenario,
        "policy": {"name": name, "K": K, "shift": shift},
        "eval": {"episodes": cfg.eval.episodes, "steps": steps, "seed": cfg.eval.seed},
        "controllers": {n: r.summary() for n, r in results.items()},
    }
    (out / "results.json").write_text(json.dumps(summary, indent=1))
    if cfg.eval.plots:
        pdir = out / "plots"
        pdir.mkdir(exist_ok=True)
        title = f"{scenario['name']}, N={scenario['n_agents']}, R={scenario['radius']}, {steps} steps"
        plots.plot_costs(results, pdir / "costs.png", title)
        plots.plot_curves(results, scenario.get("dt", 0.01), pdir / "curves.png")
        plots.plot_snapshots(results, [name, "local_expert"], pdir / "snapshots.png")
    print_table(summary)
    return summary


def print_table(summary: dict) -> None:
    e = summary["eval"]
    print(
        f"\n{e['episodes']} test episodes of {e['steps']} steps, {summary['scenario']['name']}, "
        f"N={summary['scenario']['n_agents']}, R={summary['scenario']['radius']}"
    )
    print(f"| {'controller':<16} | {'cost mean':>12} | {'cost std':>12} |")
    print(f"|{'-' * 18}|{'-' * 14}|{'-' * 14}|")
    for name, r in summary["controllers"].items():
        print(f"| {name:<16} | {r['cost_mean']:12.2f} | {r['cost_std']:12.2f} |")


# ------------------------------------------------------------------------------ training
def train(cfg: DictConfig) -> dict:
    setup_torch(cfg)
    scenario_from(cfg)
    out = output_dir()
    if cfg.policy.name != "gnn":
        raise BadInput(
            f"policy={cfg.policy.name} has nothing to train: use policy=gnn, or flockrl-eval "
            f"policy={cfg.policy.name} to evaluate it"
        )
    B, episodes = cfg.collector.num_envs, cfg.trainer.episodes
    if B < 1 or episodes < 1 or episodes % B:
        raise BadInput(f"trainer.episodes={episodes} must be a positive multiple of collector.num_envs={B}")
    policy = build_gnn(cfg.policy).to(cfg.device)
    expert_cls, label_key = EXPERTS[cfg.expert.name]
    env = make_env(cfg, B, policy.K, cfg.policy.shift)
    schedule = BetaSchedule(cfg.collector.beta_start, cfg.collector.beta_decay, cfg.collector.beta_min)
    collector = DAggerCollector(
        env, expert_cls(), policy, episode_length=env.max_steps, schedule=schedule, action_key=ACTION_KEY, seed=cfg.seed
    )
    learner = ImitationLearner(
        policy,
        obs_key=HISTORY_KEY,
        label_key=label_key,
        action_key=ACTION_KEY,
        lr=cfg.trainer.lr,
        batch_size=cfg.trainer.batch_size,
        capacity=cfg.trainer.buffer_capacity,
        device=cfg.device,
        seed=cfg.seed,
    )
    if cfg.trainer.resume:
        resume(cfg, cfg.trainer.resume, policy, learner, collector)
    quick_env = make_env(cfg, cfg.trainer.eval_episodes, policy.K, cfg.policy.shift, seed=cfg.eval.seed)

    def checkpoint():
        save_checkpoint(
            out / "checkpoint.pt",
            policy,
            cfg,
            episode=collector.episodes,
            trainer=learner.state_dict(),
            mixture_rng=collector.mixture.rng.get_state(),
            env_rng=env.rng.get_state(),
        )
        torch.save(learner.buffer.state_dict(), out / "buffer.pt")

    eval_cost = math.nan
    start = time.perf_counter()
    bar = tqdm(total=episodes, initial=collector.episodes, desc="DAgger", unit="ep", dynamic_ncols=True)
    with open(out / "metrics.jsonl", "a") as log:
        while collector.episodes < episodes:
            t0 = time.perf_counter()
            batch = next(collector)  # B whole episodes under the mixture
            learner.add(batch)
            t1 = time.perf_counter()
            loss = learner.update(cfg.trainer.updates_per_episode * B)
            t2 = time.perf_counter()
            episode = collector.episodes
            row = {
                "episode": episode,
                "beta": float(batch["beta"][:, 0].mean()),
                "loss": loss,
                "expert_fraction": float(batch[EXPERT_ACTED_KEY].float().mean()),
                "train_cost": float(-batch["next", "agents", "reward"][..., 0, 0].sum(-1).mean()),
                "buffer_steps": len(learner.buffer),
                "collect_s": t1 - t0,
                "update_s": t2 - t1,
            }
            if episode % cfg.trainer.eval_every < B or episode == episodes:
                quick = evaluate_controller(quick_env, policy, quick_env.max_steps, cfg.eval.seed, snapshot_steps=())
                eval_cost = row["eval_cost"] = float(quick.costs.mean())
                row["eval_s"] = quick.seconds
            row["elapsed_s"] = time.perf_counter() - start
            log.write(json.dumps(row) + "\n")
            log.flush()
            bar.update(B)
            bar.set_postfix(beta=f"{row['beta']:.3f}", loss=f"{loss:.3g}", eval_cost=f"{eval_cost:.4g}")
            if episode % cfg.trainer.checkpoint_every < B or episode == episodes:
                checkpoint()
    bar.close()
    collector.shutdown()
    train_seconds = time.perf_counter() - start
    print(f"trained {episodes} episodes in {train_seconds:.1f} s; checkpoint: {out / 'checkpoint.pt'}")
    summary = run_evaluation(cfg, "gnn", policy, policy.K, cfg.policy.shift, out)
    summary["train_seconds"] = train_seconds
    (out / "results.json").write_text(json.dumps(summary, indent=1))
    return summary


def resume(
    cfg: DictConfig, path: str, policy: AggregationGNN, learner: ImitationLearner, collector: DAggerCollector
) -> None:
    data = load_checkpoint(path)
    check_architecture(data["policy"]["arch"], cfg.policy, path, {"K", "hidden", "activation"})
    policy.load_state_dict(policy_from_checkpoint(data, path).state_dict())
    learner.load_state_dict(data["trainer"])
    collector.schedule.episodes = data["episode"]
    collector.mixture.rng.set_state(data["mixture_rng"])
    collector.collector.env.rng.set_state(data["env_rng"])
    buffer = Path(path).with_name("buffer.pt")
    if buffer.is_file():
        learner.buffer.load_state_dict(torch.load(buffer, map_location=cfg.device, weights_only=True))
    else:
        print(f"flockrl: no {buffer} beside the checkpoint; resuming with an empty replay buffer")


def evaluate_app(cfg: DictConfig) -> dict:
    setup_torch(cfg)
    scenario_from(cfg)
    out = output_dir()
    if cfg.policy.name == "gnn":
        if cfg.checkpoint is None:
            raise BadInput(
                "policy=gnn needs checkpoint=PATH (a checkpoint.pt written by flockrl-train), "
                "or evaluate an expert with policy=global_expert or policy=local_expert"
            )
        data = load_checkpoint(cfg.checkpoint)
        check_architecture(data["policy"]["arch"], cfg.policy, cfg.checkpoint, asked_policy_keys())
        policy = policy_from_checkpoint(data, cfg.checkpoint).to(cfg.device)
        return run_evaluation(cfg, "gnn", policy, policy.K, data["policy"]["shift"], out)
    return run_evaluation(cfg, cfg.policy.name, EXPERT_POLICIES[cfg.policy.name](), 1, "mean", out)


def _exit_on_bad_input(task):
    """Bad input ends the app with its one-line message and status 2, not a traceback."""

    @functools.wraps(task)
    def run(cfg: DictConfig):
        try:
            return task(cfg)
        except BadInput as err:
            print(f"flockrl: error: {err}", file=sys.stderr)
            sys.exit(2)

    return run


_hydra_main = hydra.main(config_path=CONFIG_PATH, config_name="config", version_base="1.3")
_train_main = _hydra_main(_exit_on_bad_input(train))
_eval_main = _hydra_main(_exit_on_bad_input(evaluate_app))


def train_cli() -> None:
    """Console script ``flockrl-train``."""
    register_configs()
    _train_main()


def eval_cli() -> None:
    """Console script ``flockrl-eval``."""
    register_configs()
    _eval_main()
