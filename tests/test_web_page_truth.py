"""The status page tells the truth: lamp states, a simulated-time marker, controller flags in
words, the disk figures of ``plantfuse status``, escaped text, and no overflow at phone and desktop
widths (element boxes measured in Debian's chromium through selenium)."""

from __future__ import annotations

import json
import re
import time
import urllib.request
from pathlib import Path

import pytest

from monitor_helpers import DaemonThread
from plantfuse_station.acquisition.capacity import disk_capacity
from plantfuse_station.acquisition.sequence import estimate_capture_bytes
from plantfuse_station.commands.status import disk_lines
from plantfuse_station.config import load_station
from plantfuse_station.monitor_config import WebConfig
from plantfuse_station.monitor.health_words import explain_health
from plantfuse_station.monitor.web import WebServer

CONFIGS = Path(__file__).parent / "configs"


def _get(url: str) -> tuple[int, str]:
    with urllib.request.urlopen(url, timeout=10) as r:
        return r.status, r.read().decode()


def test_zaber_flags_become_sentences_and_a_level():
    notes = explain_health(
        True, "WR (no reference position), NI (command interrupted)", {"warnings": ["WR", "NI"]}
    )
    assert (
        notes.level == "warning" and notes.summary == "WARNING"
    )  # W*: a warning in Zaber's manual
    assert notes.explained[0].startswith(
        "no reference position: the stage lost its reference position"
    )
    assert (
        "(Zaber flag WR)" in notes.explained[0]
        and "interrupted by a newer command" in notes.explained[1]
    )
    stall = explain_health(False, "FS (stalled and stopped)", {"warnings": ["FS", "NI"]})
    assert (
        stall.level == "problem" and stall.summary == "PROBLEM" and "obstacle" in stall.explained[0]
    )
    notice = explain_health(
        True, "NI (command interrupted), NC (manual control)", {"warnings": ["NI", "NC"]}
    )
    assert notice.level == "note" and notice.summary == "ok, 2 notes"
    plain = explain_health(False, "no reply", {})
    assert plain.level == "problem" and plain.explained == ["no reply"]
    assert explain_health(True, "", {"warnings": []}).summary == "ok"


@pytest.fixture()
def page(tmp_path):
    cfg = load_station(CONFIGS / "daemon_pushbroom.yaml")
    web = WebServer(WebConfig(port=0, refresh_s=0.3), out_dir=tmp_path, station_cfg=cfg)
    web.start_thread()
    try:
        yield web, cfg, tmp_path
    finally:
        web.stop_thread()


LONG_ID = "greenhouse-north-bench-07_plant-A-0123456789_20261222T014501Z_retry-2"


def _truthful_status(web: WebServer) -> None:
    web.on_status(
        {
            "station_id": "st-truth",
            "state": "idle",
            "current": None,
            "simulated_time": True,
            "updated_utc": "2026-12-22T01:45:01Z",
            "next": [
                {
                    "entry": "every-morning-before-the-lights",
                    "due_utc": "2026-12-23T05:00:00Z",
                    "plants": [f"plant-{k:03d}-with-a-long-name" for k in range(12)],
                }
            ],
            "last": [{"capture_id": f"{LONG_ID}-{k}", "outcome": "completed"} for k in range(5)]
            + [
                {
                    "capture_id": "<script>alert(1)</script>",
                    "outcome": "failed",
                    "reason": "<b>x</b>",
                }
            ],
        }
    )
    web._health = {
        "stage": {
            "ok": True,
            "detail": "WR (no reference position), NI (command interrupted)",
            "values": {"warnings": ["WR", "NI"]},
        },
        "depth": {"ok": True, "detail": ""},
    }
    web.on_record(("json", "/lights", {"name": "lamp_w", "on": True}, 1))
    web.on_record(("json", "/lights", {"name": "lamp_e", "on": False}, 2))


def test_status_page_shows_lamps_simulated_time_and_flags_in_words(page):
    web, cfg, out = page
    _truthful_status(web)
    code, html = _get(f"http://127.0.0.1:{web.port}/")
    assert code == 200
    assert 'id="simtime"' in html and "simulated time" in html
    assert re.search(r'id="lamp-lamp_w" class="lamp-on">on<', html)
    assert re.search(r'id="lamp-lamp_e" class="lamp-off">off<', html)
    devices = html.split('id="devices"')[1].split("</table>")[0]
    assert (
        '<td class="level-warning">WARNING</td>' in devices
        and "no reference position: the stage lost its reference" in devices
    )
    assert "(Zaber flag NI)" in devices
    warnings = html.split('id="card-warnings"')[1].split("</section>")[0]
    assert "stage: no reference position" in warnings
    assert (
        "<script>alert(1)</script>" not in html and "&lt;script&gt;alert(1)&lt;/script&gt;" in html
    )
    st = json.loads(_get(f"http://127.0.0.1:{web.port}/api/status")[1])
    assert st["lamps"]["lamp_w"]["state"] == "on" and st["devices"]["stage"]["level"] == "warning"


def test_page_and_status_command_count_the_same_captures(page):
    web, cfg, out = page
    disk = web.disk()
    cap = disk_capacity(cfg, out)
    line = disk_lines(cfg, out)[0]
    fit_cli = int(re.search(r"; (\d+) more capture\(s\) fit", line).group(1))
    assert disk.captures_fit == cap.captures_fit == fit_cli  # the page's messages.DiskInfo
    # a processed capture needs its products and scratch too: more than the recording alone
    assert cap.capture_bytes > estimate_capture_bytes(cfg) and cap.with_processing
    alone = disk_capacity(cfg, out, process=False)
    assert (
        alone.capture_bytes == estimate_capture_bytes(cfg)
        and alone.captures_fit >= cap.captures_fit
    )
    code, html = _get(f"http://127.0.0.1:{web.port}/")
    assert (
        f'<b id="fit">{fit_cli}</b>' in html and "as <code>plantfuse status</code> counts" in html
    )


def test_a_daemon_on_the_serial_zaber_stage_reads_flags_and_lamps(tmp_path):
    cfg = load_station(CONFIGS / "daemon_pushbroom_serial.yaml")
    web = WebServer(WebConfig(port=0, refresh_s=60))
    with DaemonThread(cfg, tmp_path, [web]):
        deadline = time.monotonic() + 20
        while not (web._health and web._lamps) and time.monotonic() < deadline:
            time.sleep(0.05)
        st = json.loads(_get(f"http://127.0.0.1:{web.port}/api/status")[1])
        html = _get(f"http://127.0.0.1:{web.port}/")[1]
    assert st["simulated_time"] is True and 'id="simtime"' in html
    assert {n: v["state"] for n, v in st["lamps"].items()} == {"lamp_w": "off", "lamp_e": "off"}
    assert all(v["source"] == "read from the relay" for v in st["lamps"].values())
    stage = st["devices"]["stage"]
    assert stage["ok"] and stage["level"] in ("ok", "note", "warning")
    for flag in stage["values"].get("warnings", []):  # every flag the controller raised is in words
        assert any(f"(Zaber flag {flag})" in e for e in stage["explained"])
        assert f"Zaber flag {flag}" in html


OVERFLOW_JS = """
const vw = document.documentElement.clientWidth;
const bad = [];
for (const e of document.querySelectorAll("main *")) {
  const r = e.getBoundingClientRect();
  if (r.width === 0 && r.height === 0) continue;
  if (r.right > vw + 0.5 || r.left < -0.5) bad.push(e.tagName + "#" + e.id + " " + r.left + ".." + r.right);
}
for (const c of document.querySelectorAll(".card")) {
  if (c.scrollWidth > c.clientWidth + 1) bad.push("card " + c.id + " scrolls " + c.scrollWidth + ">" + c.clientWidth);
  const cr = c.getBoundingClientRect();
  for (const e of c.querySelectorAll("*")) {
    const r = e.getBoundingClientRect();
    if (r.width && r.right > cr.right + 0.5) bad.push("in " + c.id + ": " + e.tagName + " " + r.right + ">" + cr.right);
  }
}
return {vw: vw, page: document.documentElement.scrollWidth, bad: bad,
        cards: document.querySelectorAll(".card").length};
"""


@pytest.mark.parametrize("width", [390, 1280])
def test_status_page_does_not_overflow(page, browser, width):
    web, cfg, out = page
    _truthful_status(web)
    browser.set_window_size(width, 900)
    browser.get(f"http://127.0.0.1:{web.port}/")
    m = browser.execute_script(OVERFLOW_JS)
    assert m["cards"] == 7
    assert m["page"] <= m["vw"], m
    assert m["bad"] == [], m["bad"][:10]
    assert browser.find_element("id", "simtime").is_displayed()
    assert browser.find_element("id", "lamp-lamp_w").text == "on"


def test_the_lamp_card_follows_a_switching_without_a_reload(page, browser):
    web, cfg, out = page
    _truthful_status(web)
    browser.set_window_size(1280, 900)
    browser.get(f"http://127.0.0.1:{web.port}/")
    lamp = browser.find_element("id", "lamp-lamp_w")
    assert lamp.text == "on" and lamp.get_attribute("class") == "lamp-on"
    web.on_record(
        ("json", "/lights", {"name": "lamp_w", "on": False, "safe": True}, 3)
    )  # the capture's lamps-off
    deadline = time.monotonic() + 10
    while lamp.text != "off" and time.monotonic() < deadline:
        time.sleep(0.1)
    assert lamp.text == "off" and lamp.get_attribute("class") == "lamp-off"
