"""``plantfuse replay FILE.mcap --out DIR``: re-run the pipeline from the capture file alone."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("replay", help="re-run the processing pipeline on a recorded capture")
    p.add_argument("file", metavar="FILE.mcap")
    p.add_argument("--out", required=True, metavar="DIR", help="folder for the products")
    p.add_argument(
        "--calibration",
        default=None,
        metavar="CALIB.json",
        help="use this calibration instead of the one recorded in the file",
    )
    p.add_argument(
        "--stages", default=None, help="comma-separated stages (default: the recorded station's)"
    )
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=run_replay)


def run_replay(args: argparse.Namespace) -> int:
    from plantfuse_station.exit_codes import Exit
    from plantfuse_station.recordings.processing_queue import process_capture

    from plantfuse_station.commands._checks import mcap_input_problem, output_dir_problem

    path = Path(args.file)
    problem = mcap_input_problem(path) or output_dir_problem(
        Path(args.out)
    )  # checked first: no stray output
    if problem:
        print(problem, file=sys.stderr)
        return 2
    stages = [s.strip() for s in args.stages.split(",") if s.strip()] if args.stages else None
    summary = process_capture(str(path), args.out, stages, args.calibration)
    if args.json:
        print(json.dumps(summary, indent=2, default=str))
    else:
        print(f"replayed {path} -> {summary['products_dir']}")
        for key, p in sorted(summary["files"].items()):
            print(f"  {key}: {p}")
        if summary.get("products_mcap"):
            print(f"  products MCAP: {summary['products_mcap']}")
        for stage, err in sorted(summary["errors"].items()):
            print(f"  stage {stage} failed: {err}")
        if summary.get("partial"):
            print(
                f"  partial: {summary['completeness']['reason']}; products marked partial, no plant totals"
            )
    if "load" in summary["errors"]:
        return Exit.ERROR
    return Exit.PARTIAL if summary.get("partial") else Exit.OK
