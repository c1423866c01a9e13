"""Alerts: delivered to a local HTTP server (webhook) and a local SMTP server (aiosmtpd), rate
limited, with a resolved message; and raised by the daemon for a failed capture."""

from __future__ import annotations

import json
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import pytest

from plantfuse_station.monitor.alerts import Alert, AlertPolicy, Alerts
from plantfuse_station.monitor_config import AlertsConfig

CONFIGS = Path(__file__).parent / "configs"


@pytest.fixture
def webhook():
    got: list[dict] = []

    class H(BaseHTTPRequestHandler):
        def do_POST(self):  # noqa: N802
            n = int(self.headers["Content-Length"])
            got.append(
                {"body": json.loads(self.rfile.read(n)), "type": self.headers["Content-Type"]}
            )
            self.send_response(204)
            self.end_headers()

        def log_message(self, *a):
            pass

    srv = ThreadingHTTPServer(("127.0.0.1", 0), H)
    t = threading.Thread(target=srv.serve_forever, daemon=True)
    t.start()
    yield f"http://127.0.0.1:{srv.server_address[1]}/hook", got
    srv.shutdown()


@pytest.fixture
def smtp():
    from aiosmtpd.controller import Controller

    got: list = []

    class Handler:
        async def handle_DATA(self, server, session, envelope):  # noqa: N802
            got.append(envelope)
            return "250 OK"

    import socket

    with socket.socket() as s:  # a free port (the controller checks its server by connecting to it)
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    c = Controller(Handler(), hostname="127.0.0.1", port=port)
    c.start()
    yield "127.0.0.1", port, got
    c.stop()


def _wait(cond, timeout=10.0):
    t = time.monotonic() + timeout
    while not cond() and time.monotonic() < t:
        time.sleep(0.02)
    return cond()


def test_policy_rate_limits_and_resolves_once():
    now = [0.0]
    p = AlertPolicy(60.0, clock=lambda: now[0])
    assert p.raise_(Alert("capture", "alert", "s", "1")) is not None
    assert p.raise_(Alert("capture", "alert", "s", "2")) is None
    now[0] = 30.0
    assert p.raise_(Alert("capture", "alert", "s", "3")) is None
    now[0] = 61.0
    a = p.raise_(Alert("capture", "alert", "s", "4"))
    assert a is not None and a.suppressed == 2
    r = p.resolve(Alert("capture", "resolved", "s", "ok"))
    assert r is not None and r.state == "resolved"
    assert p.resolve(Alert("capture", "resolved", "s", "ok")) is None  # only once
    assert (
        p.raise_(Alert("capture", "alert", "s", "5")) is not None
    )  # a new problem is news at once


def test_webhook_and_email_get_the_alert_and_the_resolved_message(webhook, smtp):
    url, hooks = webhook
    host, port, mails = smtp
    cfg = AlertsConfig(
        webhooks=[{"url": url}],
        email={
            "host": host,
            "port": port,
            "sender": "station@lab.example",
            "to": ["grower@lab.example"],
        },
        min_interval_s=3600,
    )
    al = Alerts(cfg, "pb-1")
    al.start_thread()
    try:
        rec = {
            "capture_id": "pb-1_p7_x",
            "plant_id": "p7",
            "outcome": "failed",
            "reason": "stage timeout",
            "safe_errors": [],
        }
        al.on_capture_done(rec)
        al.on_capture_done({**rec, "capture_id": "pb-1_p7_y"})  # within the interval: held back
        al.on_capture_done({**rec, "outcome": "completed", "reason": "", "capture_id": "pb-1_p7_z"})
        assert _wait(lambda: len(hooks) == 2 and len(mails) == 2)
    finally:
        al.stop_thread()
    first, resolved = hooks[0]["body"], hooks[1]["body"]
    assert hooks[0]["type"] == "application/json"
    assert (
        first["key"] == "capture"
        and first["state"] == "alert"
        and "stage timeout" in first["summary"]
    )
    assert first["detail"]["capture_id"] == "pb-1_p7_x"
    assert resolved["state"] == "resolved" and resolved["suppressed"] == 1
    assert mails[0].rcpt_tos == ["grower@lab.example"]
    text0, text1 = mails[0].content.decode(), mails[1].content.decode()
    assert "Subject: [pb-1] ALERT capture" in text0 and "stage timeout" in text0
    assert "Subject: [pb-1] RESOLVED capture" in text1 and "1 more of this kind" in text1
    assert not al.errors


def test_low_disk_alert_and_resolved(webhook):
    url, hooks = webhook
    al = Alerts(AlertsConfig(webhooks=[{"url": url}], low_disk_captures=3), "pb-1")
    al.start_thread()
    try:
        al.check_disk(free_bytes=int(2.5e9), capture_bytes=int(1e9), reserve_bytes=0)  # 2 fit < 3
        al.check_disk(free_bytes=int(2.4e9), capture_bytes=int(1e9), reserve_bytes=0)
        al.check_disk(free_bytes=int(9e9), capture_bytes=int(1e9), reserve_bytes=0)
        assert _wait(lambda: len(hooks) == 2)
    finally:
        al.stop_thread()
    assert [h["body"]["state"] for h in hooks] == ["alert", "resolved"]
    assert hooks[0]["body"]["detail"]["captures_fit"] == 2


def test_unreachable_endpoints_do_not_block_and_are_reported():
    al = Alerts(
        AlertsConfig(
            webhooks=[{"url": "http://127.0.0.1:9/x", "timeout_s": 1}],
            email={
                "host": "127.0.0.1",
                "port": 9,
                "sender": "a@b.c",
                "to": ["d@e.f"],
                "timeout_s": 1,
            },
        ),
        "s",
    )
    al.start_thread()
    t0 = time.monotonic()
    al.on_capture_done(
        {"capture_id": "c", "plant_id": "p", "outcome": "aborted", "reason": "SIGTERM"}
    )
    assert time.monotonic() - t0 < 0.1  # the caller (the daemon's loop) never waits for delivery
    assert _wait(lambda: len(al.errors) == 2)
    al.stop_thread()
    assert "webhook" in al.errors[0] and "smtp" in al.errors[1]


def test_daemon_failed_capture_raises_an_alert(webhook, tmp_path):
    """A real daemon capture that fails (the line camera stops sending) reaches the webhook."""
    from monitor_helpers import DaemonThread
    from plantfuse_station.config import load_station

    url, hooks = webhook
    cfg = load_station(CONFIGS / "daemon_pushbroom.yaml")
    al = Alerts(AlertsConfig(webhooks=[{"url": url}], on=["failed", "aborted", "unsafe"]))
    with DaemonThread(cfg, tmp_path, [al]) as d:
        cam = d.daemon.station.line_camera

        async def broken_start():
            from drivers.errors import DeviceFault

            raise DeviceFault(cam.name, "sensor disconnected")

        cam.start = broken_start
        r = d.capture("p-fail")
        assert r["ok"] and r["result"]["outcome"]["outcome"] == "failed"
        assert _wait(lambda: len(hooks) >= 1)
    body = hooks[0]["body"]
    assert body["key"] == "capture" and body["detail"]["outcome"] == "failed"
    assert "sensor disconnected" in body["summary"]
