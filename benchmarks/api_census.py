"""Every misuse of tests/api_inputs.py tried on the Python API, and every good value: what each got.

    python benchmarks/api_census.py [--valid] [--show KIND]

A misuse should get a ``BadInput`` that names the argument ("named"); a good value should be
accepted and give finite numbers ("accepted"). Prints the counts per outcome, the share named,
the silent ones (NaN or nothing) and the cases that got anything else. The command line's
counterpart is benchmarks/bad_input_census.py.
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the repository: its tests/ hold the values
from tests.api_inputs import census, params  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--valid", action="store_true", help="also try every good value")
    parser.add_argument("--show", default=None, help="print the message of the cases of this outcome")
    args = parser.parse_args()
    start = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        bad, good = census(valid=args.valid)
    total = sum(bad.counts.values())
    named = bad.counts.get("named", 0)
    silent = bad.counts.get("nan", 0) + bad.counts.get("nothing", 0)
    apis = sorted({p.api.split(".")[0] for p in params()})
    print(f"{len(params())} arguments of {len(apis)} APIs, {total} misuses: {bad.counts}")
    print(f"named: {named}/{total} = {100 * named / total:.1f}%; silent (NaN or nothing): {silent}")
    if args.valid:
        print(f"{sum(good.counts.values())} good values: {good.counts}")
    for label, value, outcome in bad.odd + good.odd:
        print(f"  {outcome.kind}: {label} = {value!r}: {outcome.detail[:200]}")
        if args.show and args.show == outcome.kind:
            print(outcome.detail)
    print(f"({time.perf_counter() - start:.0f} s)")


if __name__ == "__main__":
    main()
