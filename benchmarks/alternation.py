"""What the members' benchmarks share: runs timed alternately at each thread count, and the table
of members updated together against in turn.

    from alternation import alternated, members_header, members_row
"""

from __future__ import annotations

import statistics
import time

from flockrl.app.machine import threads


def alternated(runs: dict, repeats: int, per_run: int, counts: list[int]) -> dict:
    """Milliseconds per unit of each ``runs[name]()`` at each thread count, the order reversed every other repeat."""
    times = {(name, n): [] for name in runs for n in counts}
    for r in range(repeats):
        for name, n in times if r % 2 == 0 else reversed(list(times)):
            threads.configure(n)
            start = time.perf_counter()
            runs[name]()
            times[name, n].append((time.perf_counter() - start) / per_run * 1e3)
    threads.configure(None)
    return times


def members_header() -> None:
    columns = ("S", "threads", "together", "alone", "ratio", "best together", "best alone", "ratio")
    print(" ".join(f"{name:>{width}}" for name, width in zip(columns, (3, 7, 9, 9, 6, 14, 11, 6))))


def members_row(S: int, times: dict, counts: list[int], digits: int) -> None:
    """One line per thread count: S members' ms per member-update together and alone (``times`` of
    :func:`alternated` with runs ``"together"`` and ``"alone"``), medians and bests, and their ratios."""
    for n in counts:
        (joint, lone), (best_joint, best_lone) = (
            [pick(times[name, n]) for name in ("together", "alone")] for pick in (statistics.median, min)
        )
        d = digits
        print(
            f"{S:>3} {n:>7} {joint:9.{d}f} {lone:9.{d}f} {lone / joint:6.2f} {best_joint:14.{d}f} "
            f"{best_lone:11.{d}f} {best_lone / best_joint:6.2f}"
        )
