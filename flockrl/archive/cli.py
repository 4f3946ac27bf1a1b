"""``flockrl-archive``: what an archive holds, whether it is sound, and what its flocks did.

flockrl-archive info PATH        episodes, steps, scenarios, topics, size, damage (a file or a folder)
flockrl-archive validate PATH    every record readable, every message decodable from the
                                 schemas in the file, every episode whole; exit 1 if not
flockrl-archive render PATH      one episode as an animated GIF (or MP4, with ffmpeg):
                                 --episode N --source S --every K --fps F --out flock.gif

A folder is checked file by file: a file that cannot be read is reported and the others go on.
"""

from __future__ import annotations

import argparse
import sys
from datetime import datetime, timezone
from pathlib import Path

from flockrl.archive.check import FileInfo, archive_info, validate_archive
from flockrl.archive.reader import read_files
from flockrl.errors import BadInput
from flockrl.files import writable


def _time(ns: int | None) -> str:
    return "-" if ns is None else datetime.fromtimestamp(ns / 1e9, timezone.utc).isoformat(timespec="seconds")


def _counts(counter) -> str:
    return ", ".join(f"{name} {n}" for name, n in sorted(counter.items())) or "none"


def print_info(info: FileInfo) -> None:
    meta = info.metadata
    print(f"{info.path}: {info.size / 1e6:.2f} MB, {info.state}")
    if not info.readable:
        return
    if meta:
        what = ", ".join(
            f"{key} {meta[key]}" for key in ("scenario", "seed", "n_agents", "K", "code_version") if key in meta
        )
        print(f"  recorded {meta.get('created', '?')}: {what}")
    print(f"  episodes: {info.episodes} ({_counts(info.sources)})")
    if info.damaged:
        listed = ", ".join(f"{n} ({why})" for n, why in sorted(info.damaged.items())[:8])
        more = f", and {len(info.damaged) - 8} more" if len(info.damaged) > 8 else ""
        print(f"  damaged episodes: {len(info.damaged)}: {listed}{more}")
    print(
        f"  steps: {info.steps} ({info.agent_steps} agent-steps)"
        + (f", {info.partial_steps} in unfinished episodes" if info.partial_steps else "")
    )
    print(f"  scenarios: {_counts(info.scenarios)}")
    print(f"  topics: {_counts(info.topics)}")
    print(f"  log time: {_time(info.start_ns)} .. {_time(info.end_ns)}")
    if info.agent_steps:
        print(f"  bytes per agent-step: {info.size / info.agent_steps:.1f}")


def info_command(args) -> int:
    files = archive_info(args.path)
    for info in files:
        print_info(info)
    if len(files) > 1:
        episodes, steps = sum(f.episodes for f in files), sum(f.steps for f in files)
        size = sum(f.size for f in files)
        unreadable = sum(not f.readable for f in files)
        print(
            f"total: {len(files)} files, {size / 1e6:.2f} MB, {episodes} episodes, {steps} steps"
            + (f"; {unreadable} files cannot be read" if unreadable else "")
        )
    return 1 if any(not f.readable for f in files) else 0


def validate_command(args) -> int:
    bad = 0
    for result in validate_archive(args.path):
        if result.problems:
            bad += 1
            print(f"{result.path}: INVALID")
            for problem in result.problems:
                print(f"  - {problem}")
        else:
            print(f"{result.path}: OK ({result.episodes} episodes)")
    return 1 if bad else 0


def render_command(args) -> int:
    from flockrl.archive.render import RENDER_KEYS, default_every, render_episode  # matplotlib: only here

    writable(args.out, "--out")  # before anything is decoded
    filters = {"source": args.source} if args.source else {}
    path = args.path
    if args.episode is None:  # the first episode (of the source): its record, no tensor decoded
        first = next(read_files(path, keys=[], **filters), None)
        if first is None:
            raise BadInput(
                f"archive={path!r} holds no intact episode" + (f" of source {args.source!r}" if filters else "")
            )
        path, number = first[0], first[1]["episode"]
    else:
        number = args.episode
    found = next(read_files(path, episodes=[number], keys=RENDER_KEYS, **filters), None)
    if found is None:
        what = f"episode {number}" + (f" of source {args.source!r}" if filters else "")
        raise BadInput(f"archive={str(path)!r} holds no intact {what}: see flockrl-archive info {path}")
    file, record, episode = found
    every = args.every or default_every(episode.batch_size[0])
    title = f"{record['source']} episode {number}, N={record['n_agents']}"
    frames = render_episode(episode, args.out, radius=record["radius"], every=every, fps=args.fps, title=title)
    print(f"{args.out}: {frames} frames (every {every} steps) of episode {number} ({record['source']}) of {file}")
    return 0


def main(argv: list[str] | None = None) -> None:
    """Console script ``flockrl-archive``."""
    parser = argparse.ArgumentParser(
        prog="flockrl-archive", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    commands = parser.add_subparsers(dest="command", required=True)
    for name, help in (("info", "what the archive holds"), ("validate", "check that the archive is sound")):
        sub = commands.add_parser(name, help=help)
        sub.add_argument("path", help="an .mcap file or a folder of them")
    render = commands.add_parser("render", help="one episode as an animated GIF or MP4")
    render.add_argument("path", help="an .mcap file or a run folder")
    render.add_argument("--episode", type=int, help="the archive's episode number (default: the first intact one)")
    render.add_argument("--source", help="only episodes of this source, e.g. dagger or eval/gnn")
    render.add_argument("--every", type=int, help="draw every k-th step (default: at most 100 frames)")
    render.add_argument("--fps", type=float, default=20.0, help="frames per second (default 20)")
    render.add_argument("--out", type=Path, default=Path("flock.gif"), help="a .gif, or an .mp4 (default flock.gif)")
    args = parser.parse_args(argv)
    try:
        code = {"info": info_command, "validate": validate_command, "render": render_command}[args.command](args)
    except BadInput as err:
        print(f"flockrl-archive: error: {err}", file=sys.stderr)
        code = 2
    sys.exit(code)
