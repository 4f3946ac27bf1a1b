"""Running flockrl's console scripts as a user does, from the tests."""

import os
import subprocess
import sys
from pathlib import Path

BIN = Path(sys.executable).parent


def run(tool, *args, ok=True, env=None, cwd=None, timeout=900, preexec_fn=None):
    """Run ``tool`` (a console script of this venv, or a path) and return the finished process.

    With ``ok``, a non-zero exit fails the test with the tool's output.
    """
    command = [str(tool if Path(str(tool)).is_absolute() else BIN / tool), *map(str, args)]
    proc = subprocess.run(
        command,
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=cwd,
        preexec_fn=preexec_fn,
        env={**os.environ, **(env or {})},
    )
    if ok and proc.returncode != 0:
        raise AssertionError(f"{' '.join(command)} failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}")
    return proc
