"""Stop signals: SIGTERM (what Slurm sends on preemption, ``kill``) and SIGINT (Ctrl-C).

A training run defers the first one to the end of its round, so that it can commit a checkpoint
and close its archive; a second one, or one outside a round, stops at once (:class:`Stop`).
Either way the app ends with one line, which says what is intact and how to continue.
"""

from __future__ import annotations

import signal

STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT)


class Stop(BaseException):
    """A stop signal that could not wait for the end of a round (not an Exception: nothing catches it by accident)."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


class StopSignals:
    """SIGTERM and SIGINT: while ``deferred``, the first one is noted (``received``) for the loop
    to stop at the end of its round; otherwise, or the second time, :class:`Stop` is raised."""

    def __init__(self):
        self.deferred, self.received, self._previous = False, None, {}

    def _handle(self, signum, frame):
        if self.deferred and self.received is None:  # said once, by the line the run ends with
            self.received = signum
            return
        raise Stop(signum)

    def __enter__(self) -> StopSignals:
        try:
            self._previous = {s: signal.signal(s, self._handle) for s in STOP_SIGNALS}
        except ValueError:  # not the main thread (some launchers): the default handling stays
            self._previous = {}
        return self

    def __exit__(self, *exc) -> None:
        for s, handler in self._previous.items():
            signal.signal(s, handler)
