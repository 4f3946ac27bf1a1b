"""What the side-by-side benchmarks share on a shared machine: one busy process that loads it
(``python -c "while True: pass"``, started and stopped by the benchmark), and the CPU every
other process used meanwhile, in cores, which says how quiet "quiet" was.

    from machine_load import busy_process, run_counting_others
    with busy_process(True) as busy_pid:
        done, wall_s, others = run_counting_others([sys.executable, "-c", "pass"], None, busy_pid)
"""

from __future__ import annotations

import contextlib
import os
import resource
import subprocess
import sys
import time

from flockrl.app.machine import threads

BUSY = "while True: pass"


def process_cpu_seconds(pid: int) -> float:
    """CPU seconds (user and system) that process ``pid`` has used."""
    fields = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


@contextlib.contextmanager
def busy_process(loaded: bool):
    """One busy process while the block runs, if ``loaded``; yields its pid (None if not)."""
    busy = subprocess.Popen([sys.executable, "-c", BUSY]) if loaded else None
    try:
        yield busy.pid if busy else None
    finally:
        if busy is not None:
            busy.kill()
            busy.wait()


def others_cores(busy_pid: int | None, seconds: float = 2.0) -> float:
    """Cores the machine used over ``seconds``, besides the benchmark's busy process."""
    busy0 = process_cpu_seconds(busy_pid) if busy_pid else 0.0
    machine0, t0 = threads.machine_busy_seconds(), time.perf_counter()
    time.sleep(seconds)
    busy = process_cpu_seconds(busy_pid) - busy0 if busy_pid else 0.0
    return max(0.0, threads.machine_busy_seconds() - machine0 - busy) / (time.perf_counter() - t0)


def run_counting_others(command: list[str], env: dict | None, busy_pid: int | None):
    """Run ``command`` (output captured); returns it done, its wall seconds and the cores every
    other process used meanwhile (not the command, not the busy process)."""
    busy0 = process_cpu_seconds(busy_pid) if busy_pid else 0.0
    machine0, children0, t0 = (
        threads.machine_busy_seconds(),
        resource.getrusage(resource.RUSAGE_CHILDREN),
        time.perf_counter(),
    )
    done = subprocess.run(command, env=env, capture_output=True, text=True)
    wall, children1 = time.perf_counter() - t0, resource.getrusage(resource.RUSAGE_CHILDREN)
    own = children1.ru_utime + children1.ru_stime - children0.ru_utime - children0.ru_stime
    busy = process_cpu_seconds(busy_pid) - busy0 if busy_pid else 0.0
    return done, wall, max(0.0, threads.machine_busy_seconds() - machine0 - own - busy) / wall
