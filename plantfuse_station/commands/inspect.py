"""``plantfuse inspect FILE.mcap [--json]``: channels, counts, time span, lines, outcome."""

from __future__ import annotations

import argparse
import json
import sys


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("inspect", help="summarise a capture file")
    p.add_argument("file", metavar="FILE.mcap")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=run_inspect)


def run_inspect(args: argparse.Namespace) -> int:
    from plantfuse_station.recordings.inspect import format_inspection, inspect_capture
    from plantfuse_station.recordings.replay import CaptureFileError

    try:
        d = inspect_capture(args.file)
    except CaptureFileError as e:
        print(e, file=sys.stderr)
        return 2
    print(json.dumps(d, indent=2) if args.json else format_inspection(d))
    return 0
