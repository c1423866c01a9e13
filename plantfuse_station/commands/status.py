"""``plantfuse status --config STATION``: last and next captures of the station's daemon."""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("status", help="show the daemon's state, last and next captures")
    p.add_argument("--config", required=True, metavar="STATION")
    p.add_argument("--out", default=None, metavar="DIR", help="output folder the daemon writes to")
    p.add_argument("--socket", default=None)
    p.add_argument("--status", default=None, help="status JSON path")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=run_status)


def format_status(st: dict, live: bool) -> str:
    rows = [f"station {st['station_id']}: {st['state']}" + ("" if live else " (from the status file; daemon not "
                                                              "reachable)") + f", updated {st.get('updated_utc')}"]
    if st.get("stop_reason"):
        rows.append(f"  stop reason: {st['stop_reason']}")
    if st.get("current"):
        c = st["current"]
        rows.append(f"  capturing: {c['plant_id']} ({c['source']} {c['entry']})")
    rows.append(f"  queued: {st.get('queued', 0)}, processing: {st.get('processing_pending', 0)}, "
                f"stats: {st.get('stats')}")
    rows.append("  last captures:")
    for r in reversed(st.get("last", [])[-5:]):
        rows.append(f"    {r.get('started_utc')}  {r['plant_id']:<12} {r['outcome']:<9} {r.get('source', '')}"
                    f" {r.get('entry', '')}  processing {r.get('processing')}  {r.get('mcap') or ''}"
                    + (f"  ({r['reason']})" if r.get("reason") else ""))
        for stage, msgs in sorted((r.get("processing_warnings") or {}).items()):
            rows.extend(f"      {stage} warning: {m}" for m in msgs)
    if not st.get("last"):
        rows.append("    none")
    rows.append("  next slots:")
    for n in st.get("next", []):
        rows.append(f"    {n['due_utc']}  {n['entry']}: {', '.join(n['plants'])}")
    if not st.get("next"):
        rows.append("    none scheduled")
    return "\n".join(rows)


def run_status(args: argparse.Namespace) -> int:
    from ..config import ConfigError, load_station
    from ..control import daemon_listening, request, socket_path, status_path

    try:
        cfg = load_station(args.config)
    except ConfigError as e:
        print(e, file=sys.stderr)
        return 2
    sock = socket_path(cfg, args.socket)
    st, live = None, False
    if daemon_listening(sock):
        try:
            reply = asyncio.run(request(sock, {"cmd": "status"}, timeout=10.0))
            st, live = reply.get("status"), True
        except (OSError, ValueError, asyncio.TimeoutError) as e:
            print(f"{sock}: {e}", file=sys.stderr)
    if st is None:
        path = Path(args.status) if args.status else status_path(cfg, args.out)
        try:
            st = json.loads(path.read_text())
        except (OSError, ValueError) as e:
            print(f"no daemon on {sock} and no readable status file {path}: {e}", file=sys.stderr)
            return 1
    if args.json:
        print(json.dumps({"live": live, **st}, indent=2))
    else:
        print(format_status(st, live))
    return 0
