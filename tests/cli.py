"""Running flockrl's console scripts from the tests, as a user runs them.

flockrl's own console scripts run in this process by default: their entry point (as pyproject's
``[project.scripts]`` names it) is called with the arguments as ``sys.argv``, its output is
captured and its exit status returned, and every global an app changes is put back, so that one
test's app cannot change another's result. That saves the ~4.5 s of imports a new interpreter
pays. ``process=True`` runs the console script as a real process instead: for the tests where the
process is what is tested (signals and kills, resource limits set in the child, environment
variables read as the interpreter starts such as PYTHONPATH, the scripts' torch-free startup).
"""

from __future__ import annotations

import contextlib
import importlib
import importlib.metadata
import io
import logging
import os
import random
import signal
import subprocess
import sys
import traceback
import warnings
from pathlib import Path

BIN = Path(sys.executable).parent
#: flockrl's console scripts: name -> "module:function".
SCRIPTS = {
    e.name: e.value for e in importlib.metadata.distribution("flockrl").entry_points if e.group == "console_scripts"
}
#: The config groups the plugins' options are stored in (flockrl.app.config.config_store), each app run again.
PLUGIN_GROUPS = ("scenario", "algorithm")
#: The signals an app or a library it uses may take over (stop signals, Slurm's, resource limits').
SIGNALS = (signal.SIGTERM, signal.SIGINT, signal.SIGUSR1, signal.SIGUSR2, signal.SIGXFSZ, signal.SIGALRM)


def run(tool, *args, ok=True, env=None, cwd=None, timeout=900, preexec_fn=None, process=False):
    """Run ``tool`` (a console script of this venv, or a path) and return the finished process
    (a :class:`subprocess.CompletedProcess`: ``returncode``, ``stdout``, ``stderr``).

    A flockrl console script runs in this process unless ``process`` (``timeout`` and
    ``preexec_fn`` are a process's); ``env`` is set on top of this process's environment and
    ``cwd`` is the working directory, for the run only. With ``ok``, a non-zero exit fails the
    test with the tool's output.
    """
    argv = [str(tool), *map(str, args)]
    if process or str(tool) not in SCRIPTS:
        command = [str(tool if Path(str(tool)).is_absolute() else BIN / tool), *argv[1:]]
        proc = subprocess.run(
            command,
            capture_output=True,
            text=True,
            timeout=timeout,
            cwd=cwd,
            preexec_fn=preexec_fn,
            env={**os.environ, **(env or {})},
        )
    else:
        assert preexec_fn is None, "preexec_fn runs in a child process: pass process=True"
        proc = run_in_process(argv, env=env, cwd=cwd)
    if ok and proc.returncode != 0:
        raise AssertionError(f"{' '.join(argv)} failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}")
    return proc


def run_in_process(argv: list[str], env: dict | None = None, cwd=None) -> subprocess.CompletedProcess:
    """Call the entry point of the console script ``argv[0]`` with ``argv`` as ``sys.argv``."""
    module, function = SCRIPTS[argv[0]].split(":")
    entry = getattr(importlib.import_module(module), function)
    out, err = io.StringIO(), io.StringIO()
    code = 0
    with _app_globals_restored(argv, env, cwd), contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            entry()
        except SystemExit as stop:  # what the process would exit with
            code = stop.code if isinstance(stop.code, int) else (0 if stop.code is None else 1)
            if isinstance(stop.code, str):
                print(stop.code, file=sys.stderr)
        except Exception:  # what the interpreter does with an uncaught one
            traceback.print_exc()
            code = 1
    # A pipe read as text (subprocess's text=True) turns a progress bar's "\r" into a new line.
    stdout, stderr = (s.getvalue().replace("\r\n", "\n").replace("\r", "\n") for s in (out, err))
    return subprocess.CompletedProcess(argv, code, stdout, stderr)


@contextlib.contextmanager
def _app_globals_restored(argv: list[str], env: dict | None, cwd):
    """``sys.argv``, ``env`` and ``cwd`` for the app; afterwards every global an app changes as it was:
    the environment, the working directory, torch's threads and random streams (and Python's and
    NumPy's), signal handlers, warnings filters, logging, Hydra's singletons (its config store
    included) and flockrl's thread policy."""
    import numpy as np
    import torch
    from hydra.core.config_store import ConfigStore
    from hydra.core.global_hydra import GlobalHydra
    from hydra.core.hydra_config import HydraConfig

    from flockrl.app.machine import threads

    saved_argv, saved_env, saved_cwd = sys.argv, dict(os.environ), os.getcwd()
    saved_threads, saved_policy = torch.get_num_threads(), threads._policy
    saved_rng = torch.get_rng_state(), random.getstate(), np.random.get_state()
    saved_signals = {s: signal.getsignal(s) for s in SIGNALS}
    saved_hydra, store = HydraConfig.instance().cfg, ConfigStore.instance().repo
    saved_store = {group: dict(store[group]) for group in PLUGIN_GROUPS if group in store}
    loggers = [
        logging.getLogger(),
        *(v for v in logging.Logger.manager.loggerDict.values() if isinstance(v, logging.Logger)),
    ]
    saved_logging = {lg: (lg.level, lg.disabled, lg.propagate, lg.handlers[:]) for lg in loggers}
    sys.argv = argv
    os.environ.update(env or {})
    if cwd is not None:
        os.chdir(cwd)
    try:
        with warnings.catch_warnings():
            yield
    finally:
        sys.argv = saved_argv
        os.chdir(saved_cwd)
        os.environ.clear()
        os.environ.update(saved_env)
        torch.set_num_threads(saved_threads)
        threads._policy = saved_policy
        torch.set_rng_state(saved_rng[0])
        random.setstate(saved_rng[1])
        np.random.set_state(saved_rng[2])
        for s, handler in saved_signals.items():
            if signal.getsignal(s) is not handler and handler is not None:
                signal.signal(s, handler)
        HydraConfig.instance().cfg = saved_hydra
        for group in PLUGIN_GROUPS:  # a plugin's option goes with its test, as with its process
            store = ConfigStore.instance().repo
            store.pop(group, None)
            if group in saved_store:
                store[group] = saved_store[group]
        GlobalHydra.instance().clear()
        for lg, (level, disabled, propagate, handlers) in saved_logging.items():  # Hydra's job logging
            for handler in lg.handlers:
                if handler not in handlers:
                    handler.close()  # the job's log file, its console handler
            lg.setLevel(level)
            lg.disabled, lg.propagate, lg.handlers = disabled, propagate, handlers
