"""``plantfuse config check FILE``: validate a station (or schedule) file."""

from __future__ import annotations

import argparse
import sys

from plantfuse_station.config import ConfigError, load_station, load_yaml


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("config", help="work with configuration files")
    csub = p.add_subparsers(dest="config_command", required=True, metavar="ACTION")
    check = csub.add_parser(
        "check", help="validate station and schedule files; print every error with its field path"
    )
    check.add_argument("files", nargs="+", metavar="FILE")
    check.set_defaults(func=run_check)


def run_check(args: argparse.Namespace) -> int:
    failed = 0
    for path in args.files:
        try:
            data = load_yaml(path)
            if isinstance(data, dict) and "entries" in data and "devices" not in data:
                from plantfuse_station.operation.scheduler import load_schedule

                schedule = load_schedule(path)
                print(f"{path}: ok (schedule, {len(schedule.entries)} entries)")
                continue
            cfg = load_station(path)
        except ConfigError as e:
            print(e, file=sys.stderr)
            failed += 1
            continue
        sim = "simulated" if cfg.is_simulated else "hardware"
        from plantfuse_station.stages.stage_files import stage_file_problems

        from plantfuse_station.stages.pipeline import plan_problems

        # the stages' declarations: known names, this family's, every need given by an earlier stage
        plan = plan_problems(cfg.processing.stages, cfg.family)
        problems = stage_file_problems(cfg)
        missing = [p for p in problems if p.required]
        if plan:
            print(
                f"{path}: processing.stages {list(cfg.processing.stages)} cannot run as listed",
                file=sys.stderr,
            )
            failed += 1
        elif missing:
            print(
                f"{path}: {len(missing)} missing file(s) for the configured stages "
                f"({', '.join(cfg.processing.stages)})",
                file=sys.stderr,
            )
            failed += 1
        else:
            print(f"{path}: ok ({cfg.family} station {cfg.station_id!r}, {sim})")
        for line in plan:
            print(f"  {line}", file=sys.stderr)
        for p in problems:
            print(f"  {p.line()}", file=sys.stderr if p.required else sys.stdout)
        sampling = cfg.scan_sampling()
        if sampling is not None:
            print(
                f"  scan step {sampling.step_mm:.3f} mm/line, across-line footprint {sampling.footprint_mm:.3f} mm "
                f"at the platform ({sampling.ratio:.2f}x); square pixels at "
                f"{sampling.square_speed_mm_s:.2f} mm/s"
            )
            for warning in sampling.warnings():
                print(f"  warning: {warning}")
        for warning in cfg.flicker_warnings():
            print(f"  warning: {warning}")
    return 1 if failed else 0
