"""Every bad value of tests/bad_inputs.py tried on the apps, and every good one: what each got.

    python benchmarks/bad_input_census.py [--valid] [--show KIND]

A bad value should get a clear refusal ("named": exit 2, no traceback, one ``flockrl: error:``
line naming the option, or Hydra's message naming the key); a good one should run ("accepted").
Prints the counts per outcome and the cases that got anything else.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the repository: its tests/ hold the values
from tests.bad_inputs import OPTIONS, tiny_archive, try_value  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--valid", action="store_true", help="also run every good value (tiny jobs)")
    parser.add_argument("--show", default=None, help="print the stderr of the cases of this outcome")
    args = parser.parse_args()
    start = time.perf_counter()
    bad, good, odd = Counter(), Counter(), []
    with tempfile.TemporaryDirectory() as tmp:
        archive = tiny_archive(Path(tmp) / "archive")
        for n, opt in enumerate(OPTIONS):
            names = (opt.key, *opt.names)
            for value in opt.invalid:
                outcome = try_value(opt, value, Path(tmp) / f"bad{n}_{sum(bad.values())}", archive)
                kind = outcome.kind(names)
                bad[kind] += 1
                if kind != "named":
                    odd.append((opt.app, opt.override(value), kind, outcome.stderr))
            for value in opt.valid if args.valid else ():
                outcome = try_value(opt, value, Path(tmp) / f"good{n}_{sum(good.values())}", archive)
                kind = outcome.kind(names)
                good[kind] += 1
                if kind != "accepted":
                    odd.append((opt.app, opt.override(value), f"valid but {kind}", outcome.stderr))
    print(f"{len(OPTIONS)} options, {sum(bad.values())} bad values: {dict(bad)}")
    if args.valid:
        print(f"{sum(good.values())} good values: {dict(good)}")
    for app, override, kind, stderr in odd:
        last = [line for line in stderr.splitlines() if line.strip()][-1:] or [""]
        print(f"  {kind}: {app} {override}: {last[0][:200]}")
        if args.show and args.show in kind:
            print(stderr)
    print(f"({time.perf_counter() - start:.0f} s)")


if __name__ == "__main__":
    main()
