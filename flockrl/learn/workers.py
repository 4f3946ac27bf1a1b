"""DAgger's collection on workers: spawned processes (``backend="process"``) or Ray actors
(``backend="ray"``), each running a :class:`~flockrl.learn.collector.LocalDAgger` on its own env.

Every batch the main process sends each worker the learner's weights and gathers its batch ``[B,
T]``; the batches are joined worker after worker into ``[W * B, T]``, worker w's trajectory ids
renumbered ``k * W + w`` so that they stay distinct. A worker's whole state (its mixture and its
rollout, the env's random streams among them) is asked for and restored by message, so a run
collected on workers checkpoints and resumes exactly as one collected in this process. Tensors
cross between processes through shared memory (torch.multiprocessing), not pickled bytes.
"""

from __future__ import annotations

import signal
import threading
import traceback
from collections.abc import Callable

import torch
import torch.multiprocessing as mp
from tensordict import TensorDictBase

from flockrl.errors import BadInput
from flockrl.keys import TRAJ_IDS

#: What a worker answers, by command: ``(command, argument) -> result``.
_COMMANDS = ("collect", "state_dict", "load_state_dict", "set_seed", "describe")


def _serve(make_local: Callable, env_fn: Callable, worker: int, seed: int, pipe) -> None:
    """A worker process: build the collection, then answer commands until told to stop."""
    torch.set_num_threads(1)  # the workers are the parallelism: one thread each, none waiting on another
    for stop in (signal.SIGINT, signal.SIGTERM):  # Ctrl-C and Slurm reach the whole group: the main process
        signal.signal(stop, signal.SIG_IGN)  # ends the round, saves the workers' state, then closes them
    try:
        local = make_local(env_fn(worker), seed=seed, offset=worker)
        pipe.send(("ready", {"num_envs": local.env.batch_size.numel(), "fast": local.fast}))
    except Exception:  # noqa: BLE001 - the main process raises it, with the worker's traceback
        pipe.send(("error", traceback.format_exc()))
        return
    while True:
        try:
            command, argument = pipe.recv()
        except EOFError:  # the main process is gone
            return
        if command == "close":
            local.close()
            pipe.send(("closed", None))
            return
        try:
            result = _answer(local, command, argument)
        except Exception:  # noqa: BLE001
            pipe.send(("error", traceback.format_exc()))
            continue
        pipe.send(("ok", result))


def _answer(local, command: str, argument):
    if command == "collect":
        return local.collect(argument)
    if command == "state_dict":
        return local.state_dict()
    if command == "load_state_dict":
        return local.load_state_dict(argument)
    if command == "set_seed":
        return local.set_seed(*argument)
    raise BadInput(f"unknown worker command {command!r}; expected one of {_COMMANDS}")


class _ProcessWorker:
    def __init__(self, context, make_local, env_fn, worker: int, seed: int):
        self.worker = worker
        self.pipe, theirs = context.Pipe()
        self.process = context.Process(
            target=_serve, args=(make_local, env_fn, worker, seed, theirs), daemon=True, name=f"flockrl-worker-{worker}"
        )
        self.process.start()
        self.info = self._answer()

    def send(self, command: str, argument=None) -> None:
        self.pipe.send((command, argument))

    def _answer(self):
        try:
            status, result = self.pipe.recv()
        except EOFError:
            raise BadInput(f"collector worker {self.worker} died (exit code {self.process.exitcode})") from None
        if status == "error":
            raise BadInput(f"collector worker {self.worker} failed:\n{result}")
        return result

    def close(self) -> None:
        if self.process.is_alive():
            try:
                self.send("close")
                self._answer()
            except (BadInput, BrokenPipeError, OSError):
                pass
            self.process.join(timeout=10)
        if self.process.is_alive():
            self.process.kill()


class _RayWorker:
    """A Ray actor holding one LocalDAgger (its methods are the worker commands)."""

    def __init__(self, make_local, env_fn, worker: int, seed: int):
        torch.set_num_threads(1)
        self.local = make_local(env_fn(worker), seed=seed, offset=worker)

    def describe(self) -> dict:
        return {"num_envs": self.local.env.batch_size.numel(), "fast": self.local.fast}

    def run(self, command: str, argument=None):
        return _answer(self.local, command, argument)

    def close(self) -> None:
        self.local.close()


def _keeping_signal_handlers(call: Callable) -> None:
    """``call()`` with the process's SIGTERM and SIGINT handlers as they were: ray.init installs its
    own (the driver exits or aborts at once), which would lose a run's stop at the end of its round."""
    if threading.current_thread() is not threading.main_thread():
        return call()
    handlers = {s: signal.getsignal(s) for s in (signal.SIGTERM, signal.SIGINT)}
    call()
    for s, handler in handlers.items():
        signal.signal(s, handler)


class WorkerPool:
    """``num_workers`` collections on ``backend`` ("process" or "ray"); worker w's env is
    ``env_fn(w)``, its coin flips ``seed + 1 + w``. ``make_local(env, seed=, offset=)`` builds a
    worker's :class:`~flockrl.learn.collector.LocalDAgger`."""

    def __init__(self, backend: str, env_fn: Callable, num_workers: int, make_local: Callable, seed: int):
        if not callable(env_fn) or isinstance(env_fn, torch.nn.Module):
            raise BadInput(
                f"a {backend} collector needs env=env_fn(worker) -> EnvBase, a picklable factory, not {env_fn!r}"
            )
        self.backend, self.num_workers = backend, num_workers
        seeds = [seed + 1 + w for w in range(num_workers)]
        if backend == "ray":
            import ray

            if not ray.is_initialized():
                _keeping_signal_handlers(
                    lambda: ray.init(num_cpus=max(num_workers, 1), include_dashboard=False, log_to_driver=False)
                )
            actor = ray.remote(num_cpus=1)(_RayWorker)
            self.workers = [actor.remote(make_local, env_fn, w, s) for w, s in enumerate(seeds)]
            infos = ray.get([w.describe.remote() for w in self.workers])
        else:  # spawned: the parent's threads and CUDA state are not copied into the workers
            context = mp.get_context("spawn")
            self.workers = [_ProcessWorker(context, make_local, env_fn, w, s) for w, s in enumerate(seeds)]
            infos = [w.info for w in self.workers]
        self.num_envs = infos[0]["num_envs"]
        self.fast = all(info["fast"] for info in infos)

    def _all(self, command: str, arguments: list) -> list:
        if self.backend == "ray":
            import ray

            return ray.get([w.run.remote(command, a) for w, a in zip(self.workers, arguments)])
        for worker, argument in zip(self.workers, arguments):
            worker.send(command, argument)
        return [worker._answer() for worker in self.workers]

    def collect(self, weights: TensorDictBase) -> TensorDictBase:
        """Every worker's next batch with the learner's ``weights``, joined ``[W * B, T]``."""
        weights = weights.detach().clone()
        batches = self._all("collect", [weights] * self.num_workers)
        for w, batch in enumerate(batches):
            batch.set(TRAJ_IDS, batch.get(TRAJ_IDS) * self.num_workers + w)
        return torch.cat(batches, 0)

    def set_seed(self, seed: int, static_seed: bool = False) -> int:
        return self._all("set_seed", [(seed + w, static_seed) for w in range(self.num_workers)])[-1]

    def state_dict(self) -> dict:
        return {"workers": self._all("state_dict", [None] * self.num_workers)}

    def load_state_dict(self, state: dict) -> None:
        saved = state.get("workers", [])
        if len(saved) != self.num_workers:
            raise BadInput(
                f"this collector state holds {len(saved)} workers, not num_workers={self.num_workers}: a run "
                "continues with the workers it was started with"
            )
        self._all("load_state_dict", saved)

    def close(self) -> None:
        if self.backend == "ray":
            import ray

            ray.get([w.close.remote() for w in self.workers])
            for w in self.workers:
                ray.kill(w)
        else:
            for worker in self.workers:
                worker.close()
