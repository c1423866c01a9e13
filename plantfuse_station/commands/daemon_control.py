"""``plantfuse stop``, ``plantfuse cancel`` and ``plantfuse queue``: talk to a station's daemon.

* ``stop``: the daemon finishes the running capture (if any), takes no new one and exits;
* ``cancel``: the running capture is aborted safely (stage stopped, lamps off, file closed
  with outcome ``aborted``); the daemon goes on serving;
* ``queue``: the running capture, the pending requests and the next schedule slots.

Exit codes: 0 done, 2 a bad station file, 7 no daemon runs for the station (see README).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys

from plantfuse_station.messages import (
    CancelReply,
    CancelRequest,
    ErrorReply,
    Message,
    QueueReply,
    QueueRequest,
    StopRequest,
)


def register(sub: argparse._SubParsersAction) -> None:
    for name, helptext, fn in (
        ("stop", "stop the station's daemon (after its running capture)", run_stop),
        ("cancel", "abort the daemon's running capture, safely", run_cancel),
        ("queue", "show the daemon's running capture, pending requests and next slots", run_queue),
    ):
        p = sub.add_parser(name, help=helptext)
        p.add_argument("--config", required=True, metavar="STATION")
        p.add_argument(
            "--socket", default=None, help="control socket (default: per-user runtime dir)"
        )
        p.add_argument("--json", action="store_true")
        p.set_defaults(func=fn)


def _ask(
    args: argparse.Namespace, req: StopRequest | CancelRequest | QueueRequest
) -> tuple[int, Message | None, str]:
    """Send ``req`` to the station's daemon: (exit code, its reply model or None, station id)."""
    from plantfuse_station.config import ConfigError, load_station
    from plantfuse_station.exit_codes import Exit
    from plantfuse_station.operation.control import ask, daemon_listening, socket_path

    try:
        cfg = load_station(args.config)
    except ConfigError as e:
        print(e, file=sys.stderr)
        return Exit.USAGE, None, ""
    sock = socket_path(cfg, args.socket)
    if not daemon_listening(sock):
        print(
            f"no daemon runs for station {cfg.station_id} (nothing listens on {sock})",
            file=sys.stderr,
        )
        return Exit.DAEMON, None, cfg.station_id
    try:
        reply = asyncio.run(ask(sock, req, timeout=30.0))
    except (OSError, ValueError, TimeoutError) as e:
        print(f"daemon on {sock} did not answer: {e}", file=sys.stderr)
        return Exit.DAEMON, None, cfg.station_id
    if isinstance(reply, ErrorReply):
        print(f"daemon: {reply.error}", file=sys.stderr)
        return Exit.DAEMON, None, cfg.station_id
    return Exit.OK, reply, cfg.station_id


def run_stop(args: argparse.Namespace) -> int:
    code, reply, station = _ask(args, StopRequest(cmd="stop", reason="plantfuse stop"))
    if reply is not None:
        print(
            json.dumps(reply.to_wire())
            if args.json
            else f"daemon for {station}: stopping (after its running capture)"
        )
    return code


def run_cancel(args: argparse.Namespace) -> int:
    code, reply, station = _ask(args, CancelRequest(cmd="cancel"))
    if isinstance(reply, CancelReply):
        job = reply.cancelled
        if args.json:
            print(json.dumps(reply.to_wire()))
        elif job:
            print(
                f"daemon for {station}: cancelling the capture of {job.plant_id} ({job.source}); "
                "the station is made safe and the file closed as aborted"
            )
        else:
            print(f"daemon for {station}: no capture running, nothing cancelled")
    return code


def run_queue(args: argparse.Namespace) -> int:
    code, reply, station = _ask(args, QueueRequest(cmd="queue"))
    if not isinstance(reply, QueueReply):
        return code
    if args.json:
        print(json.dumps(reply.to_wire(), indent=2))
        return code
    cur = reply.current
    print(
        f"station {station}: "
        + (f"capturing {cur.plant_id} ({cur.source} {cur.entry})".rstrip() if cur else "idle")
    )
    print(f"  pending requests: {len(reply.pending)}")
    for job in reply.pending:
        print(f"    {job.due_utc}  {job.plant_id:<12} {job.source} {job.entry}".rstrip())
    print("  next slots:" + ("" if reply.next else " none scheduled"))
    for n in reply.next:
        print(f"    {n.due_utc}  {n.entry}: {', '.join(n.plants)}")
    return code
