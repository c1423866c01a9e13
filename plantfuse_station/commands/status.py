"""``plantfuse status --config STATION``: last and next captures of the station's daemon."""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
from pathlib import Path

from plantfuse_station.messages import (
    CaptureRecord,
    DaemonStats,
    DaemonStatus,
    ErrorReply,
    StatusReply,
    StatusRequest,
)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("status", help="show the daemon's state, last and next captures")
    p.add_argument("--config", required=True, metavar="STATION")
    p.add_argument("--out", default=None, metavar="DIR", help="output folder the daemon writes to")
    p.add_argument("--socket", default=None)
    p.add_argument("--status", default=None, help="status JSON path")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=run_status)


DISK_WARN_CAPTURES = 10  # fewer captures than this still fit: a warning


def stats_line(stats: DaemonStats | dict | None) -> str:
    st = stats if isinstance(stats, DaemonStats) else DaemonStats.model_validate(stats or {})
    if not st.captures and not st.skipped and not st.missed:
        return "no captures yet"
    parts = [
        f"{getattr(st, k)} {k}"
        for k in (
            "completed",
            "incomplete",
            "failed",
            "refused",
            "aborted",
            "skipped",
            "missed",
            "retries",
        )
        if getattr(st, k)
    ]
    return f"{st.captures} capture(s)" + (f": {', '.join(parts)}" if parts else "")


def processing_on_disk(rec: CaptureRecord) -> str:
    """A capture's processing as its files say (not as a stopped daemon last knew it)."""
    if not rec.mcap:
        return "none"
    from plantfuse_station.recordings.processing_queue import products_dir_for

    manifest = products_dir_for(Path(rec.mcap)) / "products.json"
    if manifest.exists():
        try:
            errors = json.loads(manifest.read_text()).get("errors") or {}
        except (OSError, ValueError):
            return "products.json unreadable"
        return "done" if not errors else f"done with failed stages: {', '.join(sorted(errors))}"
    if not Path(rec.mcap).exists():
        return "capture file missing"
    return rec.processing or "not processed"


def disk_lines(cfg, out_dir: Path) -> list[str]:
    """Free disk where the captures go and how many captures (with their processing) still fit
    (:func:`~plantfuse_station.acquisition.capacity.disk_capacity`, the page's figure too)."""
    from plantfuse_station.acquisition.capacity import disk_capacity

    try:
        cap = disk_capacity(cfg, out_dir)
    except OSError as e:
        return [f"  disk: cannot read free space of {out_dir}: {e.strerror}"]
    fits = cap.captures_fit
    rows = [
        f"  disk: {cap.free_bytes / 1e9:.1f} GB free in {cap.probe}; {fits} more capture(s) fit "
        f"({cap.capture_bytes / 1e6:.0f} MB each with processing, keeping storage.min_free_mb {cfg.storage.min_free_mb:.0f} MB)"
    ]
    if fits < DISK_WARN_CAPTURES:
        rows.append(f"  WARNING: disk space for only {fits} more capture(s)")
    return rows


def _head_line(st: DaemonStatus, live: bool) -> str:
    simulated = " (simulated time)" if st.simulated_time else ""
    if st.state == "stopped":
        return (
            f"station {st.station_id}: stopped since {st.stopped_utc or st.updated_utc}{simulated}"
        )
    where = "" if live else " (from the status file; daemon not reachable)"
    return f"station {st.station_id}: {st.state}{where}, updated {st.updated_utc}{simulated}"


def _state_lines(st: DaemonStatus) -> list[str]:
    """Clock, pause, config, stop reason, devices waited for, the capture running, the queue."""
    rows = []
    if st.clock:
        rows.append(
            "  clock: simulated (the simulator's virtual time, ahead of the wall clock)"
            if st.clock == "simulated"
            else "  clock: wall clock"
        )
    if st.paused:
        rows.append(f"  schedule paused: {st.paused}")
    if st.config_path:
        rows.append(f"  config: {st.config_path}" + (f" (user {st.user})" if st.user else ""))
    if st.stop_reason:
        rows.append(f"  stop reason: {st.stop_reason}")
    rows.extend(
        f"  waiting for device {name}: {why}" for name, why in sorted(st.devices_waiting.items())
    )
    if st.state != "stopped":
        if st.current:
            c = st.current
            rows.append(f"  capturing: {c.plant_id} ({c.source} {c.entry})")
        rows.append(f"  queued: {st.queued}, processing: {st.processing_pending}")
    return rows


def _last_capture_lines(st: DaemonStatus, live: bool) -> list[str]:
    """The last five captures, newest first, with their processing (as the files say when the
    daemon is not reachable) and its warnings."""
    rows = ["  last captures:"]
    for r in reversed(st.last[-5:]):
        processing = r.processing if live else processing_on_disk(r)
        reason = f"  ({r.reason})" if r.reason else ""
        rows.append(
            f"    {r.started_utc}  {r.plant_id:<12} {r.outcome:<9} {r.source}"
            f" {r.entry}  processing {processing}  {r.mcap or ''}{reason}"
        )
        for stage, msgs in sorted(r.processing_warnings.items()):
            rows.extend(f"      {stage} warning: {m}" for m in msgs)
    if not st.last:
        rows.append("    none")
    return rows


def _next_slot_lines(st: DaemonStatus) -> list[str]:
    rows = ["  next slots:"]
    rows.extend(f"    {n.due_utc}  {n.entry}: {', '.join(n.plants)}" for n in st.next)
    if not st.next:
        rows.append("    none scheduled")
    return rows


def format_status(
    status: DaemonStatus | dict, live: bool, cfg=None, out_dir: Path | None = None
) -> str:
    """The status as ``plantfuse status`` prints it (a dict is read as a :class:`DaemonStatus`)."""
    st = status if isinstance(status, DaemonStatus) else DaemonStatus.model_validate(status)
    rows = [_head_line(st, live), *_state_lines(st), f"  stats: {stats_line(st.stats)}"]
    if cfg is not None and out_dir is not None:
        rows.extend(disk_lines(cfg, out_dir))
    rows.extend(_last_capture_lines(st, live))
    if st.state != "stopped":
        rows.extend(_next_slot_lines(st))
    return "\n".join(rows)


def _read_status_file(path: Path) -> DaemonStatus | None:
    """The status file at ``path``; None when there is none, a line on stderr when it is not one."""
    try:
        text = path.read_text()
    except OSError:
        return None
    try:
        return DaemonStatus.model_validate_json(text)
    except ValueError as e:
        print(f"{path}: not a daemon status file: {e}".splitlines()[0], file=sys.stderr)
        return None


def run_status(args: argparse.Namespace) -> int:
    from plantfuse_station.config import ConfigError, load_station
    from plantfuse_station.operation.control import (
        ask,
        daemon_listening,
        output_dir,
        runtime_status_path,
        socket_path,
        status_path,
    )
    from plantfuse_station.exit_codes import Exit

    try:
        cfg = load_station(args.config)
    except ConfigError as e:
        print(e, file=sys.stderr)
        return Exit.USAGE
    sock = socket_path(cfg, args.socket)
    st: DaemonStatus | None = None
    live = False
    if daemon_listening(sock):
        try:
            reply = asyncio.run(ask(sock, StatusRequest(cmd="status"), timeout=10.0))
            if isinstance(reply, StatusReply):
                st, live = reply.status, True
            elif isinstance(reply, ErrorReply):
                print(f"{sock}: {reply.error}", file=sys.stderr)
        except (OSError, ValueError, asyncio.TimeoutError) as e:
            print(f"{sock}: {e}", file=sys.stderr)
    if st is None:
        candidates = (
            [Path(args.status)]
            if args.status
            else (
                [status_path(cfg, args.out)]
                if args.out
                else [runtime_status_path(cfg), status_path(cfg)]
            )
        )
        for path in candidates:
            st = _read_status_file(path)
            if st is not None:
                break
        if st is None:
            print(
                f"station {cfg.station_id}: no daemon on {sock} and no status file "
                f"({', '.join(str(p) for p in candidates)}); has the daemon run? (plantfuse run --config ...)",
                file=sys.stderr,
            )
            return Exit.DAEMON
        if st.state != "stopped":
            st.state = f"{st.state} (daemon gone without stopping)"
    if not live:
        for r in st.last:
            r.processing = processing_on_disk(r)
        st.next = []
    out = Path(st.output_dir or output_dir(cfg, args.out))
    if args.json:
        print(json.dumps({"live": live, **st.to_wire()}, indent=2))
    else:
        print(format_status(st, live, cfg, out))
    return Exit.OK
