"""Torch's thread count: every idle core while the machine is quiet, one thread while it is not.

Collection and updates are many small parallel regions. With torch's defaults (a thread per
core; OpenMP threads that spin for a while after each region) they are fastest on a quiet
machine and collapse beside one other busy process: each region waits for its preempted thread,
and the spinning thread takes the core the main thread needs. One thread is steady under load
but slower alone; OpenMP's other waits (``OMP_WAIT_POLICY=PASSIVE``) are slower still alone, so
OpenMP is left as it is (``benchmarks/bench_dagger.py`` measures the settings side by side; the
README's "Speed and threads" has the figures).

So by default :func:`apply` gives torch the cores the rest of the machine left idle over the
last quarter second or more (at least one; at the first look, the cores not claimed by threads
ready to run): all of them on a quiet machine, one beside a busy process. The apps hand it as
the ``hook`` of the learner (called every few updates and after the last, which sets the next
round's collection) and of the evaluation (before each controller); :func:`configure`
(``flockrl.app.machine.setup``) calls it first. Kernels compiled by inductor read the count when
they run (``cpp.dynamic_threads``) instead of keeping the one they were compiled with.
``configure(threads=N)`` fixes N threads instead.
"""

from __future__ import annotations

import os
import sys
import time

import torch

from flockrl.errors import require

#: The load is re-read at most this often (seconds): /proc/stat counts in 10 ms ticks.
SAMPLE_S = 0.25
#: Inductor's switch for kernels that read the thread count when they run (read when it loads).
DYNAMIC_THREADS = "TORCHINDUCTOR_CPP_DYNAMIC_THREADS"


def cores() -> int:
    """The cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def runnable_others() -> int | None:
    """Threads ready to run on the machine now, besides the one asking (``procs_running``), or
    None where it cannot be read: the load at an instant, before there are two looks to compare."""
    try:
        with open("/proc/stat") as stat:
            for line in stat:
                if line.startswith("procs_running "):
                    return max(0, int(line.split()[1]) - 1)
    except (OSError, ValueError):
        pass
    return None


def machine_busy_seconds() -> float | None:
    """CPU seconds the whole machine has been busy since boot, or None where it cannot be read."""
    try:
        with open("/proc/stat") as stat:
            ticks = [int(v) for v in stat.readline().split()[1:9]]
    except (OSError, ValueError):
        return None
    return (sum(ticks) - ticks[3] - ticks[4]) / os.sysconf("SC_CLK_TCK")  # all but idle and iowait


class LoadMonitor:
    """The cores that other processes used between two looks (this process's threads excluded)."""

    def __init__(self):
        self._last = None  # (wall, machine busy, own CPU) at the last look
        self.others = 0.0

    @staticmethod
    def _look() -> tuple[float, float, float] | None:
        busy = machine_busy_seconds()
        return None if busy is None else (time.monotonic(), busy, time.process_time())

    def update(self) -> float:
        """Others' cores since the last look, once a quarter second has passed; until then the
        last figure. The first look, having nothing to compare, counts the other threads ready
        to run (rather than wait a quarter second at every start). 0 where the load is unknown."""
        if self._last is None:
            self._last = self._look()
            self.others = float(runnable_others() or 0) if self._last is not None else self.others
            return self.others
        if time.monotonic() - self._last[0] >= SAMPLE_S and (now := self._look()) is not None:
            wall, busy, own = (a - b for a, b in zip(now, self._last))
            self.others = max(0.0, busy - own) / wall
            self._last = now
        return self.others


class ThreadPolicy:
    """``fixed``: that many threads; None: the idle cores (see the module docstring)."""

    def __init__(self, fixed: int | None, load: LoadMonitor | None = None):
        self.fixed = fixed
        self.load = LoadMonitor() if load is None else load

    def threads(self) -> int:
        if self.fixed is not None:
            return self.fixed
        return max(1, min(cores(), int(cores() - self.load.update() + 0.5)))

    def describe(self) -> str:
        if self.fixed is not None:
            return f"threads={self.fixed} in every phase"
        return f"the cores others left idle, of {cores()} (at least one), re-read every {SAMPLE_S} s or more"

    def apply(self) -> int:
        n = self.threads()
        if n != torch.get_num_threads():
            torch.set_num_threads(n)
        return n


_policy: ThreadPolicy | None = None  # until configure(), flockrl leaves torch's threads alone
_load = LoadMonitor()  # one per process: a run configured again keeps its looks


def configure(threads: int | None = None) -> int:
    """``threads=N``: N torch threads from now on; None: the default policy. Applies it now."""
    global _policy
    ok = threads is None or (isinstance(threads, int) and not isinstance(threads, bool) and threads >= 1)
    require(ok, "threads", threads, "an integer >= 1, or null for the default policy")
    if threads is None:  # compiled kernels follow the count (set before inductor's config loads, or on it)
        os.environ.setdefault(DYNAMIC_THREADS, "1")
        inductor = sys.modules.get("torch._inductor.config")
        if inductor is not None:
            inductor.cpp.dynamic_threads = os.environ[DYNAMIC_THREADS] == "1"
    _policy = ThreadPolicy(threads, _load)
    return _policy.apply()


def apply() -> int:
    """Set torch's thread count by the configured policy (cheap: the load is re-read at most
    every SAMPLE_S); returns it. Before :func:`configure`, it changes nothing."""
    return torch.get_num_threads() if _policy is None else _policy.apply()


def describe() -> str:
    """The configured policy in words."""
    if _policy is None:
        return f"not configured: torch's {torch.get_num_threads()} threads"
    return _policy.describe()
