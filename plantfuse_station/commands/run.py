"""``plantfuse run --config STATION [--schedule SCHEDULE]``: the station daemon."""

from __future__ import annotations

import argparse
import sys
from datetime import datetime, timezone


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "run", help="run the station daemon (schedule + manual requests on the control socket)"
    )
    p.add_argument("--config", required=True, metavar="STATION")
    p.add_argument(
        "--schedule",
        default=None,
        metavar="SCHEDULE",
        help="schedule file (YAML); none: manual only",
    )
    p.add_argument(
        "--out", default=None, metavar="DIR", help="output folder (default: storage.output_dir)"
    )
    p.add_argument(
        "--socket", default=None, help="control socket path (default: per-user runtime dir)"
    )
    p.add_argument("--status", default=None, help="status JSON path (default: beside the captures)")
    p.add_argument(
        "--realtime",
        action="store_true",
        help="sim stations: paced like hardware, stamped with the wall clock (the default)",
    )
    p.add_argument(
        "--virtual-time",
        action="store_true",
        help="sim stations: run on the simulator's virtual clock, which jumps over idle waits (a night "
        "of schedule in minutes; captures stamped ahead of the wall clock, named ...Z-sim.mcap)",
    )
    p.add_argument(
        "--max-captures",
        type=int,
        default=None,
        help="stop after this many scheduled captures (retries count; manual captures do not)",
    )
    p.add_argument(
        "--until",
        default=None,
        help="stop at this UTC time (ISO 8601) or after this duration (e.g. 2h, 1d)",
    )
    p.add_argument("--no-process", action="store_true", help="record only")
    p.add_argument(
        "--web",
        default=None,
        metavar="HOST:PORT",
        help="serve the status web page (default 127.0.0.1; other hosts need web.token in the station file)",
    )
    p.add_argument(
        "--foxglove",
        default=None,
        metavar="HOST:PORT",
        help="stream the capture live to Foxglove (WebSocket; rates in the station's foxglove: section)",
    )
    p.set_defaults(func=run_daemon)


def _until_ns(value: str | None, start_ns: int) -> int | None:
    from plantfuse_station.operation.scheduler import parse_duration_s

    if value is None:
        return None
    try:
        return start_ns + int(parse_duration_s(value) * 1e9)
    except ValueError:
        pass
    dt = datetime.fromisoformat(value)
    if dt.tzinfo is None:
        dt = dt.replace(tzinfo=timezone.utc)
    return int(dt.timestamp() * 1e9)


def run_daemon(args: argparse.Namespace) -> int:
    from drivers.clock import now_ns

    from plantfuse_station.config import ConfigError, load_station
    from plantfuse_station.operation.daemon import Daemon
    from plantfuse_station.operation.scheduler import load_schedule

    try:
        cfg = load_station(args.config)
        schedule = load_schedule(args.schedule) if args.schedule else None
        if schedule is not None:
            from plantfuse_station.operation.scheduler import check_positions

            check_positions(schedule, cfg.devices)
    except ConfigError as e:
        print(e, file=sys.stderr)
        return 2
    try:
        from plantfuse_station.monitor.setup import build_observers

        observers = build_observers(cfg, web=args.web, foxglove=args.foxglove)
    except ValueError as e:
        print(f"plantfuse run: {e}", file=sys.stderr)
        return 2
    from plantfuse_station.commands.daemon_terminal import TerminalReport

    observers.append(TerminalReport(observers))  # last: the others' ports are bound when it prints
    virtual = cfg.is_simulated and args.virtual_time and not args.realtime
    if virtual:
        print(
            f"{cfg.station_id}: simulated station on virtual time: its clock runs ahead of the wall clock "
            f"(without --virtual-time: paced in real time)",
            file=sys.stderr,
        )

    async def main() -> int:
        until = None
        try:
            until = _until_ns(args.until, now_ns())
        except ValueError as e:
            print(f"--until: {e}", file=sys.stderr)
            return 2
        d = Daemon(
            cfg,
            schedule,
            out_dir=args.out,
            socket=args.socket,
            status=args.status,
            max_captures=args.max_captures,
            until_ns=until,
            process=not args.no_process,
            observers=observers,
        )
        from plantfuse_station.operation.observer import ObserverError
        from plantfuse_station.commands.status import stats_line

        try:
            code = await d.run()
        except ObserverError as e:
            print(f"plantfuse run: {e}", file=sys.stderr)
            return 2
        print(f"daemon stopped: {d.stop_reason}; {stats_line(d.stats)}", file=sys.stderr)
        return code

    from plantfuse_station.acquisition.station import run_on_station_clock

    return run_on_station_clock(cfg, main(), virtual=virtual)
