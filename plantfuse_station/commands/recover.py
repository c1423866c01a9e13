"""``plantfuse recover FILE.mcap [--out FIXED.mcap] [--partial] [--json]``: rewrite a truncated or damaged
recording as a complete, indexed MCAP and report what was recovered."""

from __future__ import annotations

import argparse
import json
import sys

from plantfuse_station.recordings.salvage import McapFormatError


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "recover", help="rewrite a truncated/damaged MCAP as a complete, indexed file"
    )
    p.add_argument("file", metavar="FILE.mcap")
    p.add_argument(
        "--out",
        "-o",
        metavar="FIXED.mcap",
        default=None,
        help="output file (default: FILE.recovered.mcap beside the input)",
    )
    p.add_argument(
        "--partial",
        action="store_true",
        help="also keep the complete messages at the start of a torn last chunk (no CRC covers them)",
    )
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from plantfuse_station.recordings.recover import recover

    try:
        result = recover(args.file, args.out, partial=args.partial)
    except McapFormatError as e:
        print(f"plantfuse recover: {e}", file=sys.stderr)
        return 2
    except (OSError, ValueError) as e:
        print(f"plantfuse recover: {args.file}: {e}", file=sys.stderr)
        return 2
    if args.json:
        print(
            json.dumps(
                {
                    **result.report.to_dict(),
                    "output": str(result.output),
                    "messages_written": result.messages_written,
                },
                indent=2,
            )
        )
    else:
        print(result.describe())
    return 0
