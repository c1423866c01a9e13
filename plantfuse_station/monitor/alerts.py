"""Alerts: a failed, aborted, refused or unsafe capture, a slot that waited too long for the
hardware, a low disk -> webhook (HTTP POST of JSON) and/or e-mail (SMTP).

Each alert has a *key* (``capture``, ``unsafe``, ``waiting``, ``low_disk``): while a key is
raised, repeats are sent at most every ``min_interval_s`` (the others are counted and the count
goes with the next message); when the condition clears (a completed capture, the disk back above
the mark) one ``resolved`` message is sent. Delivery runs on its own thread through a bounded
queue with timeouts, so a dead mail server never delays the daemon.
"""

from __future__ import annotations

import asyncio
import json
import logging
import queue
import smtplib
import threading
import time
import urllib.request
from dataclasses import asdict, dataclass, field
from pathlib import Path
from email.message import EmailMessage
from typing import TYPE_CHECKING, Any

from plantfuse_station.messages import CaptureRecord, DaemonStatus
from plantfuse_station.monitor_config import AlertsConfig
from plantfuse_station.operation.observer import DaemonObserver

if TYPE_CHECKING:  # pragma: no cover
    from plantfuse_station.operation.daemon import Daemon

log = logging.getLogger(__name__)


@dataclass
class Alert:
    key: str  # what is wrong: capture | unsafe | waiting | low_disk
    state: str  # "alert" | "resolved"
    station_id: str
    summary: str
    detail: dict[str, Any] = field(default_factory=dict)
    time_utc: str = ""
    suppressed: int = 0  # alerts of this key not sent since the last one (rate limit)

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


class AlertPolicy:
    """The rate limit and the resolved messages, apart from delivery (unit-testable)."""

    def __init__(self, min_interval_s: float, clock=time.monotonic) -> None:
        self.min_interval_s = min_interval_s
        self.clock = clock
        self._raised: dict[str, float] = {}  # key -> time of the last alert sent
        self._suppressed: dict[str, int] = {}

    def raise_(self, alert: Alert) -> Alert | None:
        now = self.clock()
        last = self._raised.get(alert.key)
        if last is not None and now - last < self.min_interval_s:
            self._suppressed[alert.key] = self._suppressed.get(alert.key, 0) + 1
            return None
        alert.suppressed = self._suppressed.pop(alert.key, 0)
        self._raised[alert.key] = now
        return alert

    def resolve(self, alert: Alert) -> Alert | None:
        if alert.key not in self._raised:
            return None
        del self._raised[alert.key]
        alert.suppressed = self._suppressed.pop(alert.key, 0)
        return alert

    def is_raised(self, key: str) -> bool:
        return key in self._raised


def _utc() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())


class Alerts(DaemonObserver):
    def __init__(self, cfg: AlertsConfig, station_id: str = "") -> None:
        self.cfg = cfg
        self.station_id = station_id
        self.policy = AlertPolicy(cfg.min_interval_s)
        self.sent: list[Alert] = []  # what was handed to delivery (for status and tests)
        self.errors: list[str] = []
        self._q: queue.Queue[Alert | None] = queue.Queue(maxsize=100)
        self._thread: threading.Thread | None = None
        self._daemon: Daemon | None = None
        self._disk_task: asyncio.Task | None = None
        self._skipped_seen = 0
        self._lock = threading.Lock()

    # ------------------------------------------------------------------ observer
    async def start(self, daemon: Daemon) -> None:
        self._daemon = daemon
        self.station_id = self.station_id or daemon.cfg.station_id
        self.start_thread()
        if "low_disk" in self.cfg.on:
            self._disk_task = asyncio.ensure_future(self._watch_disk())

    def start_thread(self) -> None:
        self._thread = threading.Thread(target=self._deliver_loop, name="alerts", daemon=True)
        self._thread.start()

    async def stop(self) -> None:
        if self._disk_task is not None:
            self._disk_task.cancel()
            await asyncio.gather(self._disk_task, return_exceptions=True)
        await asyncio.to_thread(self.stop_thread)

    def stop_thread(self, timeout: float = 30.0) -> None:
        if self._thread is not None and self._thread.is_alive():
            self._q.put(None)
            self._thread.join(timeout)

    def on_capture_done(self, record: dict[str, Any]) -> None:
        rec = CaptureRecord.model_validate(record)
        outcome, cid = rec.outcome, rec.capture_id
        detail = rec.model_dump(
            include={
                "capture_id",
                "plant_id",
                "outcome",
                "reason",
                "source",
                "entry",
                "mcap",
                "lines_lost",
            }
        )
        if outcome in self.cfg.on and outcome != "completed":
            self.raise_(
                Alert(
                    "capture",
                    "alert",
                    self.station_id,
                    f"capture {cid} of {rec.plant_id}: {outcome}: {rec.reason}",
                    detail,
                )
            )
        elif outcome == "completed":
            self.resolve(
                Alert(
                    "capture", "resolved", self.station_id, f"capture {cid} completed again", detail
                )
            )
        safe = list(rec.safe_errors)
        if safe and "unsafe" in self.cfg.on:
            self.raise_(
                Alert(
                    "unsafe",
                    "alert",
                    self.station_id,
                    f"capture {cid}: the station may not be safe: {'; '.join(safe)}",
                    {**detail, "problems": safe},
                )
            )
        elif not safe and outcome:
            self.resolve(
                Alert("unsafe", "resolved", self.station_id, f"capture {cid} ended safe", detail)
            )

    def on_status(self, status: dict[str, Any]) -> None:
        if "waiting" not in self.cfg.on or self._daemon is None:
            return
        st = DaemonStatus.model_validate(status)
        n = self._daemon.stats.skipped
        if n > self._skipped_seen:
            new = [s for s in st.skipped if "waited" in s.reason]
            self._skipped_seen = n
            if new:
                s = new[-1]
                self.raise_(
                    Alert(
                        "waiting",
                        "alert",
                        self.station_id,
                        f"slot {s.entry} for {s.plant_id} skipped: {s.reason}",
                        s.to_wire(),
                    )
                )
        elif st.state == "capturing" and self.policy.is_raised("waiting"):
            self.resolve(
                Alert("waiting", "resolved", self.station_id, "scheduled captures run again", {})
            )

    async def _watch_disk(self) -> None:
        from plantfuse_station.acquisition.capacity import disk_capacity

        d = self._daemon
        assert d is not None
        while True:
            try:
                cap = await asyncio.to_thread(
                    disk_capacity, d.cfg, Path(d.out_dir), process=bool(d.process)
                )
                # the same count as `plantfuse status` and the page: the scratch is held back like the reserve
                self.check_disk(
                    cap.free_bytes, max(1, cap.capture_bytes), cap.reserve_bytes + cap.scratch_bytes
                )
            except OSError as e:
                log.error("alerts: cannot read free disk of %s: %s", d.out_dir, e)
                self.check_disk(0, 1, 0)
            await asyncio.sleep(self.cfg.disk_check_s)

    def check_disk(self, free_bytes: int, capture_bytes: int, reserve_bytes: float) -> None:
        fit = max(0, int((free_bytes - reserve_bytes) // max(1, capture_bytes)))
        detail = {
            "free_gb": round(free_bytes / 1e9, 2),
            "captures_fit": fit,
            "capture_mb": round(capture_bytes / 1e6, 1),
        }
        if fit < self.cfg.low_disk_captures:
            self.raise_(
                Alert(
                    "low_disk",
                    "alert",
                    self.station_id,
                    f"low disk: {free_bytes / 1e9:.1f} GB free, {fit} capture(s) still fit",
                    detail,
                )
            )
        else:
            self.resolve(
                Alert(
                    "low_disk",
                    "resolved",
                    self.station_id,
                    f"disk: {free_bytes / 1e9:.1f} GB free, {fit} captures fit",
                    detail,
                )
            )

    # ------------------------------------------------------------------ sending
    def raise_(self, alert: Alert) -> None:
        a = self.policy.raise_(alert)
        if a is not None:
            self._enqueue(a)

    def resolve(self, alert: Alert) -> None:
        a = self.policy.resolve(alert)
        if a is not None:
            self._enqueue(a)

    def _enqueue(self, a: Alert) -> None:
        a.time_utc = a.time_utc or _utc()
        with self._lock:
            self.sent.append(a)
        log.warning("alert %s (%s): %s", a.key, a.state, a.summary)
        try:
            self._q.put_nowait(a)
        except queue.Full:
            log.error("alert queue full: %s not delivered", a.summary)

    def _deliver_loop(self) -> None:
        while True:
            a = self._q.get()
            if a is None:
                return
            self.deliver(a)

    def deliver(self, a: Alert) -> None:
        body = json.dumps(a.to_json()).encode()
        for hook in self.cfg.webhooks:
            req = urllib.request.Request(
                hook.url,
                data=body,
                method="POST",
                headers={
                    "Content-Type": "application/json",
                    "User-Agent": "plantfuse-station alerts",
                },
            )
            try:
                with urllib.request.urlopen(req, timeout=hook.timeout_s) as r:
                    r.read()
            except Exception as e:  # noqa: BLE001 - one dead endpoint must not stop the others
                self.errors.append(f"webhook {hook.url}: {e}")
                log.error("alert webhook %s failed: %s", hook.url, e)
        em = self.cfg.email
        if em is not None:
            msg = EmailMessage()
            tag = "RESOLVED" if a.state == "resolved" else "ALERT"
            msg["Subject"] = f"[{a.station_id}] {tag} {a.key}: {a.summary}"[:200]
            msg["From"] = em.sender
            msg["To"] = ", ".join(em.to)
            lines = [
                a.summary,
                "",
                f"station: {a.station_id}",
                f"time: {a.time_utc}",
                f"state: {a.state}",
            ]
            if a.suppressed:
                lines.append(
                    f"({a.suppressed} more of this kind were not sent: rate limit "
                    f"{self.cfg.min_interval_s:.0f} s)"
                )
            lines += ["", json.dumps(a.detail, indent=2, default=str)]
            msg.set_content("\n".join(lines))
            try:
                with smtplib.SMTP(em.host, em.port, timeout=em.timeout_s) as s:
                    if em.starttls:
                        s.starttls()
                    if em.username:
                        s.login(em.username, em.password or "")
                    s.send_message(msg)
            except Exception as e:  # noqa: BLE001
                self.errors.append(f"smtp {em.host}:{em.port}: {e}")
                log.error("alert e-mail via %s:%s failed: %s", em.host, em.port, e)
