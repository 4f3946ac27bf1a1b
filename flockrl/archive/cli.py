"""``flockrl-archive``: what an archive holds, and whether it is sound.

flockrl-archive info PATH        episodes, steps, scenarios, topics, size (a file or a folder)
flockrl-archive validate PATH    every record readable, every message decodable from the
                                 schemas in the file, every episode whole; exit 1 if not
"""

from __future__ import annotations

import argparse
import sys
from datetime import datetime, timezone

from flockrl.archive.check import FileInfo, archive_info, validate_archive
from flockrl.errors import BadInput


def _time(ns: int | None) -> str:
    return "-" if ns is None else datetime.fromtimestamp(ns / 1e9, timezone.utc).isoformat(timespec="seconds")


def _counts(counter) -> str:
    return ", ".join(f"{name} {n}" for name, n in sorted(counter.items())) or "none"


def print_info(info: FileInfo) -> None:
    meta = info.metadata
    print(f"{info.path}: {info.size / 1e6:.2f} MB, {info.state}")
    if meta:
        what = ", ".join(
            f"{key} {meta[key]}" for key in ("scenario", "seed", "n_agents", "code_version") if key in meta
        )
        print(f"  recorded {meta.get('created', '?')}: {what}")
    print(f"  episodes: {info.episodes} ({_counts(info.sources)})")
    print(
        f"  steps: {info.steps} ({info.agent_steps} agent-steps)"
        + (f", {info.partial_steps} in unfinished episodes" if info.partial_steps else "")
    )
    print(f"  scenarios: {_counts(info.scenarios)}")
    print(f"  topics: {_counts(info.topics)}")
    print(f"  log time: {_time(info.start_ns)} .. {_time(info.end_ns)}")
    if info.agent_steps:
        print(f"  bytes per agent-step: {info.size / info.agent_steps:.1f}")


def info_command(path: str) -> int:
    files = archive_info(path)
    for info in files:
        print_info(info)
    if len(files) > 1:
        episodes, steps = sum(f.episodes for f in files), sum(f.steps for f in files)
        size = sum(f.size for f in files)
        print(f"total: {len(files)} files, {size / 1e6:.2f} MB, {episodes} episodes, {steps} steps")
    return 0


def validate_command(path: str) -> int:
    bad = 0
    for result in validate_archive(path):
        if result.problems:
            bad += 1
            print(f"{result.path}: INVALID")
            for problem in result.problems:
                print(f"  - {problem}")
        else:
            print(f"{result.path}: OK ({result.episodes} episodes)")
    return 1 if bad else 0


def main(argv: list[str] | None = None) -> None:
    """Console script ``flockrl-archive``."""
    parser = argparse.ArgumentParser(
        prog="flockrl-archive", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    commands = parser.add_subparsers(dest="command", required=True)
    for name, help in (("info", "what the archive holds"), ("validate", "check that the archive is sound")):
        sub = commands.add_parser(name, help=help)
        sub.add_argument("path", help="an .mcap file or a folder of them")
    args = parser.parse_args(argv)
    try:
        code = {"info": info_command, "validate": validate_command}[args.command](args.path)
    except BadInput as err:
        print(f"flockrl-archive: error: {err}", file=sys.stderr)
        code = 2
    sys.exit(code)
