"""What ``plantfuse run`` prints on its terminal: what the daemon serves once it is up (control
socket, status page, Foxglove address, output folder, schedule), then one line per capture and
one per failed processing. Everything else goes to the log."""

from __future__ import annotations

import sys
from typing import TYPE_CHECKING, Any, TextIO

from plantfuse_station.messages import CaptureRecord
from plantfuse_station.operation.observer import DaemonObserver

if TYPE_CHECKING:  # pragma: no cover
    from plantfuse_station.operation.daemon import Daemon


def _url_host(host: str) -> str:
    return f"[{host}]" if ":" in host else host


class TerminalReport(DaemonObserver):
    """Prints to ``stream`` (stderr by default); give it after the other observers, so the ports
    they bound are known when it starts."""

    def __init__(self, observers: list[DaemonObserver], stream: TextIO | None = None) -> None:
        self.others = list(observers)
        self.stream = stream

    def _say(self, line: str) -> None:
        try:
            print(line, file=self.stream or sys.stderr, flush=True)
        except (
            OSError,
            ValueError,
        ):  # the terminal is gone: the log and the status file have it all
            pass

    def serving_lines(self, daemon: Daemon) -> list[str]:
        """The addresses and folders the daemon serves, one a line."""
        from plantfuse_station.monitor.foxglove_bridge import FoxgloveBridge
        from plantfuse_station.monitor.web import WebServer

        st = daemon.status()
        clock = " on simulated time" if st.simulated_time else ""
        rows = [
            f"{daemon.cfg.station_id}: daemon {st.pid} serving{clock}",
            f"  control socket: {daemon.socket_path}",
        ]
        for o in self.others:
            if isinstance(o, WebServer):
                rows.append(
                    f"  status page:    http://{_url_host(o.cfg.host)}:{o.port}/"
                    + (" (needs web.token)" if o.cfg.token else "")
                )
            elif isinstance(o, FoxgloveBridge):
                rows.append(
                    f"  Foxglove:       ws://{_url_host(o.cfg.host)}:{o.port} "
                    f"(Foxglove: Open connection, Foxglove WebSocket)"
                )
        rows.append(f"  captures to:    {daemon.out_dir}")
        nxt = st.next
        if daemon.schedule is not None:
            rows.append(
                f"  schedule:       {daemon.schedule.source_path or 'given'}"
                + (f"; next slot {nxt[0].due_utc} {nxt[0].entry}" if nxt else "; no slot ahead")
            )
        else:
            rows.append(
                "  schedule:       none (captures on request: plantfuse capture --config ...)"
            )
        return rows

    async def start(self, daemon: Daemon) -> None:
        for line in self.serving_lines(daemon):
            self._say(line)

    def on_capture_done(self, record: dict[str, Any]) -> None:
        self._say(capture_line(record))

    def on_processing_done(self, record: dict[str, Any]) -> None:
        rec = CaptureRecord.model_validate(record)
        if rec.processing != "ok":
            failed = ", ".join(sorted(rec.processing_errors)) or rec.processing
            self._say(f"{rec.capture_id}: processing {rec.processing} ({failed})")


def capture_line(record: dict[str, Any] | CaptureRecord) -> str:
    """``2026-12-22T01:02:03Z capture ID (scheduled morning, plant p): completed, 911 lines, 0 lost: MCAP``."""
    rec = record if isinstance(record, CaptureRecord) else CaptureRecord.model_validate(record)
    when = rec.ended_utc or rec.started_utc or ""
    who = " ".join(x for x in (rec.source, rec.entry) if x)
    counts = (
        f", {rec.views_recorded} views"
        if rec.views_recorded
        else f", {rec.lines_recorded} lines, {rec.lines_lost} lost"
        if rec.lines_recorded
        else ""
    )
    why = f" ({rec.reason})" if rec.reason else ""
    safe = f"; SAFETY: {'; '.join(rec.safe_errors)}" if rec.safe_errors else ""
    where = f": {rec.mcap}" if rec.mcap else ""
    return (
        f"{when} capture {rec.capture_id or '-'} ({who + ', ' if who else ''}plant {rec.plant_id}): "
        f"{rec.outcome}{why}{counts}{safe}{where}"
    ).strip()
