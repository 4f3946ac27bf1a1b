"""The paths an app writes, checked before any work starts: a Hydra callback that checks the run
directory (``hydra.run.dir``) or the sweep's (``hydra.sweep.dir``) before Hydra makes it, and
ends the app with one line naming the option where it cannot be made or written in (Hydra's own
error there is a traceback), or where it holds another program's files (before Hydra writes
its own beside them). The other paths (``record.path``, ``flockrl-report``'s and
``flockrl-archive render --out``'s outputs) are checked where they are read, with
:func:`flockrl.files.writable`. Torch-free.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

from hydra.experimental.callback import Callback
from omegaconf import DictConfig

from flockrl.app import rundir
from flockrl.app.config.command_line import APP_NAMES
from flockrl.errors import BadInput
from flockrl.files import writable


def check(path: str, option: str) -> None:
    """``path`` can be a run directory (made, and written in), or the app ends with exit status 2."""
    try:
        writable(path, option, folder=True)
    except BadInput as err:
        print(f"flockrl: error: {err}", file=sys.stderr)
        sys.exit(2)


class CheckPaths(Callback):
    """``hydra.run.dir`` (a run) and ``hydra.sweep.dir`` (a sweep), before Hydra makes them.

    conf/config.yaml names it under ``hydra.callbacks``; every app's run is checked so.
    """

    def on_run_start(self, config: DictConfig, **kwargs: Any) -> None:
        path = str(config.hydra.run.dir)
        check(path, "hydra.run.dir")
        app = {name: app for app, name in APP_NAMES.items()}.get(str(config.hydra.job.name))
        if app is not None:  # another program's files: refused before Hydra writes its own beside them
            try:
                rundir.refuse_unclaimed(Path(path), app, rundir.hydra_files(config.hydra))
            except BadInput as err:
                print(f"flockrl: error: {err}", file=sys.stderr)
                sys.exit(2)

    def on_multirun_start(self, config: DictConfig, **kwargs: Any) -> None:
        check(str(config.hydra.sweep.dir), "hydra.sweep.dir")
