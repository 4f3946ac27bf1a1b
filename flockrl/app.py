"""The Hydra apps: ``flockrl-train`` (DAgger, then evaluation) and ``flockrl-eval``.

    flockrl-train                                # the paper's method at its defaults
    flockrl-train experiment=reference           # the original code's protocol
    flockrl-train -m policy.K=1,2,3,4            # one run per K under outputs/multirun/
    flockrl-eval checkpoint=outputs/runs/.../checkpoint.pt scenario=leaders scenario.v_init=2
    flockrl-eval policy=local_expert scenario.radius=2

    flockrl-train collector=offline archive=outputs/runs/.../archive.mcap   # from archived data alone

Every run writes into its Hydra directory: ``metrics.jsonl`` (one line per DAgger round),
``checkpoint.pt`` (policy weights, resolved config, trainer state) and ``buffer.pt`` (the replay
buffer, for resuming), ``results.json``, the plots under ``plots/`` and ``archive.mcap`` (every
collected step, see :mod:`flockrl.archive`; ``record.enabled=false`` turns it off).
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import json
import logging
import math
import multiprocessing
import os
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import hydra
import torch
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDictBase
from tqdm.auto import tqdm

from flockrl import plots
from flockrl.archive import ArchiveWriter, iter_episodes
from flockrl.archive.reader import archive_files
from flockrl.comms import CommsConfig, bytes_per_packet
from flockrl.config import register_configs
from flockrl.dagger import BetaSchedule, DAggerCollector
from flockrl.env import FlockingEnv
from flockrl.errors import BadInput
from flockrl.evaluate import evaluate, evaluate_controller
from flockrl.experts import GlobalExpert, LocalExpert
from flockrl.imitation import ImitationLearner
from flockrl.keys import ACTION, EXPERT_ACTED, EXPERT_ACTION, HISTORY, LOCAL_EXPERT_ACTION
from flockrl.memory import check_run
from flockrl.policy import AggregationGNN
from flockrl.scenario import Scenario, make_scenario

CONFIG_PATH = "pkg://flockrl_conf"
CHECKPOINT_FORMAT = 1
EXPERTS = {"global": (GlobalExpert, EXPERT_ACTION), "local": (LocalExpert, LOCAL_EXPERT_ACTION)}
EXPERT_POLICIES = {"global_expert": GlobalExpert, "local_expert": LocalExpert}


# ------------------------------------------------------------------------------ building
def scenario_from(cfg: DictConfig, **overrides) -> Scenario:
    """The configured scenario, validated (a broken plugin or a bad value fails here, first)."""
    return make_scenario(**{**OmegaConf.to_container(cfg.scenario, resolve=True), **overrides})


def comms_from(cfg: DictConfig) -> CommsConfig | None:
    """The configured radio; None when it has no fault (exactly the ideal channel, and cheaper)."""
    comms = CommsConfig(**OmegaConf.to_container(cfg.comms, resolve=True))
    faulty = comms.loss > 0 or comms.delay > 0 or comms.failed_agents > 0
    return comms if faulty else None


def make_env(
    cfg: DictConfig,
    num_envs: int,
    K: int,
    shift: str = "mean",
    seed: int | None = None,
    **scenario_overrides,
) -> FlockingEnv:
    return FlockingEnv(
        scenario_from(cfg, **scenario_overrides),
        num_envs=num_envs,
        history_length=K,
        shift=shift,
        backend=cfg.backend,
        compile_dense=cfg.compile,
        comms=comms_from(cfg),
        device=cfg.device,
        seed=cfg.seed if seed is None else seed,
    )


def worker_env(cfg: DictConfig, num_envs: int, K: int, shift: str, worker: int) -> FlockingEnv:
    """The env of one remote collector worker (picklable through functools.partial)."""
    return make_env(cfg, num_envs, K, shift, seed=cfg.seed + 1000 * (worker + 1))


def build_gnn(policy_cfg) -> AggregationGNN:
    return AggregationGNN(K=policy_cfg.K, hidden=list(policy_cfg.hidden), activation=policy_cfg.activation)


def output_dir() -> Path:
    return Path(HydraConfig.get().runtime.output_dir)


def setup_torch(cfg: DictConfig) -> None:
    logging.getLogger("torchrl").setLevel(logging.WARNING)
    threads = cfg.threads
    if threads is None:  # jobs run side by side under a parallel launcher: share the cores
        jobs = OmegaConf.select(HydraConfig.get(), "launcher.n_jobs", default=None)
        if jobs:
            threads = max(1, (os.cpu_count() or 1) // (jobs if jobs > 0 else os.cpu_count() or 1))
    if threads is not None:
        torch.set_num_threads(threads)
    torch.manual_seed(cfg.seed)


# --------------------------------------------------------------------------- checkpoints
def save_checkpoint(path: Path, policy: AggregationGNN, cfg: DictConfig, **state) -> None:
    data = {
        "flockrl_checkpoint": CHECKPOINT_FORMAT,
        "policy": {"arch": policy.config(), "shift": cfg.policy.shift, "state_dict": policy.state_dict()},
        "config": OmegaConf.to_container(cfg, resolve=True),
        **state,
    }
    save_atomically(data, path)


def save_atomically(data, path: Path) -> None:
    """``torch.save`` through a temporary file: never a half-written checkpoint or buffer behind."""
    tmp = path.with_suffix(".tmp")
    try:
        torch.save(data, tmp)
    except (OSError, RuntimeError) as error:  # torch reports a full disk as an iostream RuntimeError
        raise BadInput(
            f"cannot write {tmp} ({error}): free some space; {path}, the last one written, is intact"
        ) from error
    tmp.replace(path)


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


def resolve_checkpoint(path: str, policy_cfg, asked: set[str]) -> Path:
    """``checkpoint`` is a file, or a directory of runs: then the one trained with the asked
    policy keys (``policy.K=3``, say) is used, and any other choice is an error that lists them."""
    path = Path(path)
    if not path.is_dir():
        return path
    found = sorted(path.rglob("checkpoint.pt"))
    archs = {f: load_checkpoint(f)["policy"]["arch"] for f in found}

    def matches(arch: dict) -> bool:
        return all((list(policy_cfg[k]) if k == "hidden" else policy_cfg[k]) == arch[k] for k in asked & set(arch))

    chosen = [f for f, arch in archs.items() if matches(arch)]
    if len(chosen) != 1:
        listing = "; ".join(f"{f.parent.relative_to(path)}: {archs[f]}" for f in found) or "none"
        want = ", ".join(f"policy.{k}={policy_cfg[k]}" for k in sorted(asked)) or "no policy key"
        raise BadInput(
            f"checkpoint={str(path)!r} is a directory with {len(chosen)} checkpoints matching {want} "
            f"(it holds: {listing}): ask the policy keys that pick one run, or give a checkpoint.pt"
        )
    return chosen[0]


def asked_policy_keys() -> set[str]:
    """The policy.* keys given on the command line (or by an experiment preset)."""
    overrides = HydraConfig.get().overrides.task
    return {o.split("=", 1)[0].lstrip("+~").split(".", 1)[1] for o in overrides if o.lstrip("+~").startswith("policy.")}


# ----------------------------------------------------------------------------- recording
@contextlib.contextmanager
def recording(cfg: DictConfig, out: Path, K: int):
    """The run's archive (None with ``record.enabled=false``), completed however the run ends."""
    if not cfg.record.enabled:
        yield None
        return
    path = Path(cfg.record.path) if cfg.record.path else out / "archive.mcap"
    scenario = scenario_from(cfg).config
    metadata = {
        "scenario": scenario.name,
        "seed": cfg.seed,
        "n_agents": scenario.n_agents,
        "history_length": K,
        "dt": scenario.dt,
        "radius": scenario.radius,
        "expert": cfg.expert.name,
        "policy": cfg.policy.name,
    }
    config = OmegaConf.to_yaml(cfg, resolve=True)
    try:
        archive = ArchiveWriter(
            path,
            metadata=metadata,
            config_yaml=config,
            topics=cfg.record.topics,
            every=cfg.record.every,
            view_hz=cfg.record.view_hz,
        )
    except OSError as error:
        raise BadInput(
            f"cannot create the archive {path}: {error.strerror or error}; free some space, or set "
            "record.path=..., record.every=N (every N-th episode) or record.enabled=false"
        ) from error
    with archive:
        yield archive
    print(f"archive: {path}" + (f" (incomplete: {archive.failure})" if archive.failure else ""))


# ---------------------------------------------------------------------------- evaluation
def run_evaluation(
    cfg: DictConfig, name: str, policy, K: int, shift: str, out: Path, archive: ArchiveWriter | None = None
) -> dict:
    """Evaluate ``policy`` and the baselines on the same flocks; write results.json and plots.

    With an ``archive``, every test episode of every controller is recorded (source ``eval/<name>``).
    """
    test_scenario = OmegaConf.to_container(cfg.eval.scenario, resolve=True) if cfg.eval.scenario else {}
    scenario = scenario_from(cfg, **test_scenario)
    steps = cfg.eval.steps or scenario.config.max_steps
    controllers = {name: (policy, K)}
    for baseline in cfg.eval.baselines:
        if baseline not in EXPERT_POLICIES:
            raise BadInput(f"eval.baselines has {baseline!r}; allowed: {sorted(EXPERT_POLICIES)}")
        if baseline != name:
            controllers[baseline] = (EXPERT_POLICIES[baseline](), 1)

    def env_for(k: int) -> FlockingEnv:
        return make_env(cfg, cfg.eval.episodes, k, shift, seed=cfg.eval.seed, **{**test_scenario, "max_steps": steps})

    record = None
    if archive is not None:
        record = functools.partial(evaluation_recorder, archive, cfg, scenario, controllers, shift, steps)
    results = evaluate(controllers, env_for, steps, cfg.eval.seed, tuple(cfg.eval.snapshot_steps), record)
    scenario = dataclasses.asdict(scenario.config)
    summary = {
        "scenario": scenario,
        "policy": {"name": name, "K": K, "shift": shift},
        "eval": {"episodes": cfg.eval.episodes, "steps": steps, "seed": cfg.eval.seed},
        "comms": OmegaConf.to_container(cfg.comms, resolve=True),
        "bytes_per_packet": bytes_per_packet(K),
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


def evaluation_recorder(archive: ArchiveWriter, cfg: DictConfig, scenario: Scenario, controllers, shift, steps, name):
    """The recorder of controller ``name``'s test episodes."""
    return archive.recorder(
        scenario,
        source=f"eval/{name}",
        policy=name,
        label_key=EXPERTS[cfg.expert.name][1],
        history_length=controllers[name][1],
        shift=shift,
        episode_steps=steps,
        expert_acts=name in EXPERT_POLICIES,
    )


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
    check_run(cfg, "train", cfg.policy.K)  # a size that cannot fit fails here, not in the OOM killer
    policy = build_gnn(cfg.policy).to(cfg.device)
    expert_cls, label_key = EXPERTS[cfg.expert.name]
    learner = ImitationLearner(
        policy,
        obs_key=HISTORY,
        label_key=label_key,
        action_key=ACTION,
        lr=cfg.trainer.lr,
        batch_size=cfg.trainer.batch_size,
        capacity=cfg.trainer.buffer_capacity,
        device=cfg.device,
        seed=cfg.seed,
    )
    quick_env = make_env(cfg, cfg.trainer.eval_episodes, policy.K, cfg.policy.shift, seed=cfg.eval.seed)
    offline = offline_source(cfg, policy.K, label_key) if cfg.collector.name == "offline" else None
    with recording(cfg, out, policy.K) as archive:
        source = offline or dagger_source(cfg, policy, learner, expert_cls(), label_key, archive)
        train_seconds = fit(cfg, policy, learner, quick_env, source, out)
        source.close()
        print(f"trained in {train_seconds:.1f} s; checkpoint: {out / 'checkpoint.pt'}")
        summary = run_evaluation(cfg, "gnn", policy, policy.K, cfg.policy.shift, out, archive)
    summary["train_seconds"] = train_seconds
    (out / "results.json").write_text(json.dumps(summary, indent=1))
    return summary


@dataclass
class DataSource:
    """What ``fit`` trains from: rounds of ``(episodes so far, batch [B, T], collection seconds)``."""

    rounds: Iterator[tuple[int, TensorDictBase, float]]
    total: int | None = None  # the episodes it will give, where known
    state: Callable[[], dict] = dict  # what a checkpoint keeps of it
    close: Callable[[], None] = lambda: None


def dagger_source(cfg: DictConfig, policy, learner, expert, label_key, archive: ArchiveWriter | None) -> DataSource:
    """DAgger rounds (resumed with ``trainer.resume``); with an archive, each round is recorded."""
    c, episodes = cfg.collector, cfg.trainer.episodes
    remote = c.backend != "direct"
    per_round = c.num_envs * (c.num_workers if remote else 1)
    if c.num_envs < 1 or episodes < 1 or episodes % per_round:
        raise BadInput(
            f"trainer.episodes={episodes} must be a positive multiple of the episodes per round, "
            f"{per_round} (collector.num_envs={c.num_envs}"
            + (f" x collector.num_workers={c.num_workers})" if remote else ")")
        )
    if remote and cfg.trainer.resume:
        raise BadInput(f"trainer.resume continues a run of collector.backend=direct, not {c.backend}")
    if c.backend == "process":  # TorchRL's process collectors need spawned workers (joblib, CUDA)
        multiprocessing.set_start_method("spawn", force=True)
    env = make_env(cfg, c.num_envs, policy.K, cfg.policy.shift)
    schedule = BetaSchedule(cfg.collector.beta_start, cfg.collector.beta_decay, cfg.collector.beta_min)
    recorder = None
    if archive is not None:
        recorder = archive.recorder(
            env.scenario,
            source="dagger",
            policy=f"mixture:{cfg.expert.name}_expert+gnn",
            label_key=label_key,
            history_length=policy.K,
            shift=cfg.policy.shift,
            episode_steps=env.max_steps,
        )
    collector = DAggerCollector(
        functools.partial(worker_env, cfg, c.num_envs, policy.K, cfg.policy.shift) if remote else env,
        expert,
        policy,
        episode_length=env.max_steps,
        schedule=schedule,
        action_key=ACTION,
        seed=cfg.seed,
        postproc=recorder,
        backend=c.backend,
        num_workers=c.num_workers,
        backend_options=ray_options(cfg) if c.backend == "ray" else None,
    )
    if cfg.trainer.resume:
        resume(cfg, cfg.trainer.resume, policy, learner, collector)

    def rounds():
        while collector.episodes < episodes:
            t0 = time.perf_counter()
            batch = next(collector)  # B whole episodes under the mixture
            yield collector.episodes, batch, time.perf_counter() - t0

    def state():
        return {} if remote else {"mixture_rng": collector.mixture.rng.get_state(), "env_rng": env.rng.get_state()}

    return DataSource(rounds(), episodes, state, collector.shutdown)


def ray_options(cfg: DictConfig) -> dict:
    """Ray for the collector: a local instance sized to the workers unless one is running."""
    return {
        "ray_init_config": {"num_cpus": max(cfg.collector.num_workers, 1), "include_dashboard": False},
        "remote_configs": {"num_cpus": 1, "num_gpus": 0, "memory": 2 * 1024**3},
    }


def offline_source(cfg: DictConfig, K: int, label_key) -> DataSource:
    """The archive's episodes, one per round, ``collector.epochs`` times over."""
    if cfg.archive is None:
        raise BadInput("collector=offline needs archive=PATH: an archive.mcap (or a folder of them) a run recorded")
    if cfg.trainer.resume:
        raise BadInput("trainer.resume continues a DAgger run; collector=offline starts from the archive alone")
    if cfg.collector.epochs < 1:
        raise BadInput(f"collector.epochs={cfg.collector.epochs} is not allowed: expected >= 1 passes over the archive")
    archive_files(cfg.archive)  # fails now, not at the first round, if there is nothing there
    sources = None if cfg.collector.sources is None else list(cfg.collector.sources)

    def rounds():
        done = 0
        for _ in range(cfg.collector.epochs):
            t0 = time.perf_counter()
            for episode in iter_episodes(cfg.archive, source=sources):
                check_archived(episode, cfg.archive, K, label_key)
                done += 1
                yield done, episode.unsqueeze(0), time.perf_counter() - t0
                t0 = time.perf_counter()
        if done == 0:
            raise BadInput(f"archive={cfg.archive!r} holds no complete episode from collector.sources={sources}")

    return DataSource(rounds())


def check_archived(episode, path: str, K: int, label_key) -> None:
    """An archived episode must carry the history and the label the learner is set up for."""
    if label_key not in episode.keys(True):
        held = [k for k in episode["agents"].keys() if k.endswith("expert_action")]
        raise BadInput(
            f"archive={path!r} holds labels {held}, not {label_key[-1]!r}: choose the expert the archive was "
            f"recorded with (expert=global for 'expert_action', expert=local for 'local_expert_action')"
        )
    held_k = episode["agents", "history"].shape[-2]
    if held_k != K:
        raise BadInput(f"archive={path!r} holds histories of K={held_k} but policy.K={K}: use policy.K={held_k}")


def fit(cfg: DictConfig, policy, learner: ImitationLearner, quick_env, source: DataSource, out: Path) -> float:
    """The training loop: each round's batch into the buffer, updates, log, quick evaluations,
    checkpoints; returns the training seconds."""
    eval_cost = math.nan
    start = time.perf_counter()
    episode = saved_at = None

    def checkpoint(episode: int):
        save_checkpoint(
            out / "checkpoint.pt", policy, cfg, episode=episode, trainer=learner.state_dict(), **source.state()
        )
        save_atomically(learner.buffer.state_dict(), out / "buffer.pt")

    bar = tqdm(total=source.total, desc="training", unit="ep", dynamic_ncols=True)
    with open(out / "metrics.jsonl", "a") as log:
        for episode, batch, collect_s in source.rounds:
            B = batch.batch_size[0]
            learner.add(batch)
            t1 = time.perf_counter()
            loss = learner.update(cfg.trainer.updates_per_episode * B)
            row = {
                "episode": episode,
                "beta": float(batch["beta"][:, 0].mean()),
                "loss": loss,
                "expert_fraction": float(batch[EXPERT_ACTED].float().mean()),
                "train_cost": float(-batch["next", "agents", "reward"][..., 0, 0].sum(-1).mean()),
                "buffer_steps": len(learner.buffer),
                "collect_s": collect_s,
                "update_s": time.perf_counter() - t1,
            }
            last = episode == source.total
            if episode % cfg.trainer.eval_every < B or last:
                quick = evaluate_controller(quick_env, policy, quick_env.max_steps, cfg.eval.seed, snapshot_steps=())
                eval_cost = row["eval_cost"] = float(quick.costs.mean())
                row["eval_s"] = quick.seconds
            row["elapsed_s"] = time.perf_counter() - start
            log.write(json.dumps(row) + "\n")
            log.flush()
            bar.n = episode
            bar.set_postfix(beta=f"{row['beta']:.3f}", loss=f"{loss:.3g}", eval_cost=f"{eval_cost:.4g}")
            if episode % cfg.trainer.checkpoint_every < B or last:
                checkpoint(episode)
                saved_at = episode
    bar.close()
    if saved_at != episode:  # the last round fell between checkpoints
        checkpoint(episode)
    return time.perf_counter() - start


def resume(
    cfg: DictConfig, path: str, policy: AggregationGNN, learner: ImitationLearner, collector: DAggerCollector
) -> None:
    data = load_checkpoint(path)
    if "mixture_rng" not in data:
        raise BadInput(
            f"trainer.resume={path!r} was trained offline (collector=offline): it has no DAgger run to continue"
        )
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
        asked = asked_policy_keys()
        path = resolve_checkpoint(cfg.checkpoint, cfg.policy, asked)
        data = load_checkpoint(path)
        check_architecture(data["policy"]["arch"], cfg.policy, path, asked)
        policy = policy_from_checkpoint(data, path).to(cfg.device)
        name, K, shift = "gnn", policy.K, data["policy"]["shift"]
    else:
        name, policy, K, shift = cfg.policy.name, EXPERT_POLICIES[cfg.policy.name](), 1, "mean"
    check_run(cfg, "eval", K)  # a size that cannot fit fails here, not in the OOM killer
    with recording(cfg, out, K) as archive:
        return run_evaluation(cfg, name, policy, K, shift, out, archive)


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
