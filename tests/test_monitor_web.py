"""The status web page: security (tokens, loopback, downloads), the JSON API, and the pages
driven in a real headless browser (Debian's chromium + chromedriver through selenium)."""

from __future__ import annotations

import json
import time
import urllib.error
import urllib.request
from pathlib import Path

import pytest
from jsonschema import Draft202012Validator, ValidationError

from monitor_helpers import DaemonThread, add_traits
from plantfuse_station.config import load_station
from plantfuse_station.messages import CaptureList, CaptureSummary
from plantfuse_station.monitor.catalog import UnsafePath, safe_path
from plantfuse_station.monitor_config import WebConfig
from plantfuse_station.monitor.setup import build_observers
from plantfuse_station.monitor.web import WebRefused, WebServer, check_web_config, parse_host_port
from processing.indices import spectral_indices

CONFIGS = Path(__file__).parent / "configs"
TOKEN = "read-token-0123456789"
CONTROL = "control-token-0123456789"


def _get(url: str, headers: dict | None = None) -> tuple[int, bytes]:
    req = urllib.request.Request(url, headers=headers or {})
    try:
        with urllib.request.urlopen(req, timeout=10) as r:
            return r.status, r.read()
    except urllib.error.HTTPError as e:
        return e.code, e.read()


def _post(url: str, body: dict, headers: dict | None = None) -> tuple[int, dict]:
    req = urllib.request.Request(
        url,
        data=json.dumps(body).encode(),
        method="POST",
        headers={"Content-Type": "application/json", **(headers or {})},
    )
    try:
        with urllib.request.urlopen(req, timeout=10) as r:
            return r.status, json.loads(r.read())
    except urllib.error.HTTPError as e:
        return e.code, json.loads(e.read())


# ---------------------------------------------------------------------------- security, unit
def test_non_loopback_bind_without_token_is_refused_at_start():
    with pytest.raises(WebRefused, match="web.token"):
        check_web_config(WebConfig(host="0.0.0.0"))
    with pytest.raises(WebRefused, match="web.token"):
        WebServer(WebConfig(host="192.168.1.20"))
    check_web_config(WebConfig(host="0.0.0.0", token=TOKEN))  # with a token: allowed
    check_web_config(WebConfig(host="::1"))
    with pytest.raises(WebRefused, match="differ"):
        check_web_config(WebConfig(token=TOKEN, control_token=TOKEN))


def test_run_refuses_a_network_web_option_without_token_in_one_line(capsys):
    from plantfuse_station.cli import main

    code = main(
        ["run", "--config", str(CONFIGS / "daemon_pushbroom.yaml"), "--web", "0.0.0.0:8123"]
    )
    err = capsys.readouterr().err
    assert code == 2
    assert "web.token" in err and "Traceback" not in err
    code = main(
        ["run", "--config", str(CONFIGS / "daemon_pushbroom.yaml"), "--web", "127.0.0.1:port"]
    )
    assert code == 2 and "not a number" in capsys.readouterr().err


def test_run_with_a_taken_web_port_ends_safe_in_one_line(capsys, tmp_path):
    import socket

    from plantfuse_station.cli import main

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        code = main(
            [
                "run",
                "--config",
                str(CONFIGS / "daemon_pushbroom.yaml"),
                "--web",
                f"127.0.0.1:{port}",
                "--out",
                str(tmp_path),
                "--socket",
                str(tmp_path / "ctl.sock"),
            ]
        )
    err = capsys.readouterr().err
    assert code == 2 and "WebServer did not start" in err and "Traceback" not in err
    assert not (tmp_path / "ctl.sock").exists()  # the daemon cleaned up


def test_parse_host_port():
    assert parse_host_port("0.0.0.0:9000", 1) == ("0.0.0.0", 9000)
    assert parse_host_port(":9000", 1) == ("127.0.0.1", 9000)
    assert parse_host_port("[::1]:9000", 1) == ("::1", 9000)
    assert parse_host_port("localhost", 8780) == ("localhost", 8780)
    with pytest.raises(ValueError, match="out of range"):
        parse_host_port("h:70000", 1)


def test_build_observers_from_station_file_section():
    cfg = load_station(CONFIGS / "daemon_pushbroom.yaml")
    assert build_observers(cfg) == []
    obs = build_observers(cfg, web="127.0.0.1:0")
    assert len(obs) == 1 and isinstance(obs[0], WebServer) and obs[0].cfg.port == 0


def test_safe_path_refuses_traversal_and_symlinks(tmp_path):
    root = tmp_path / "out"
    (root / "cap").mkdir(parents=True)
    (root / "cap" / "a.png").write_bytes(b"x")
    secret = tmp_path / "secret.txt"
    secret.write_text("no")
    (root / "cap" / "link.txt").symlink_to(secret)
    (root / "linkdir").symlink_to(tmp_path)
    assert safe_path(root, "cap/a.png") == (root / "cap" / "a.png").resolve()
    for bad in (
        "../secret.txt",
        "cap/../../secret.txt",
        "/etc/passwd",
        "cap/link.txt",
        "linkdir/secret.txt",
        "cap/./a.png",
        "cap//a.png",
        "cap\\a.png",
        "cap",
        "cap/a.png\x00",
    ):
        with pytest.raises(UnsafePath):
            safe_path(root, bad)


def test_spectral_indices_of_a_green_leaf_and_out_of_range():
    import numpy as np

    wl = np.linspace(400, 1000, 121)
    r = 0.05 + 0.45 / (1 + np.exp(-(wl - 715) / 12))
    idx = spectral_indices(wl, r)
    assert 0.7 < idx["ndvi"] < 0.9
    assert 700 < idx["rep_nm"] < 730  # the sigmoid's edge at 715 nm
    assert idx["ci_red_edge"] > 1.0
    narrow = spectral_indices(
        np.linspace(650, 950, 25), np.interp(np.linspace(650, 950, 25), wl, r)
    )
    assert np.isnan(narrow["pri"])  # 531 nm not sampled: NaN, not an extrapolation
    assert np.isfinite(narrow["ndvi"])


# ---------------------------------------------------------------------------- the server, with a daemon
@pytest.fixture(scope="module")
def station(tmp_path_factory):
    """A daemon (real time: the progress must change while a browser watches) with the page, with
    three captures of plant-a whose products get a traits table."""
    cfg = load_station(CONFIGS / "daemon_pushbroom.yaml")
    out = tmp_path_factory.mktemp("web")
    web = WebServer(WebConfig(port=0, token=TOKEN, control_token=CONTROL, refresh_s=0.2))
    with DaemonThread(cfg, out, [web], virtual=False) as d:
        for k in range(3):
            r = d.capture("plant-a")
            assert r["ok"], r
            mcap = Path(r["result"]["mcap_path"])
            add_traits(mcap.with_suffix(""), "plant-a", mcap.stem, 1.0 + 0.25 * k)
        yield d, web, out


def _url(web: WebServer, path: str) -> str:
    return f"http://127.0.0.1:{web.port}{path}"


def test_reading_needs_the_token(station):
    d, web, out = station
    assert _get(_url(web, "/api/status"))[0] == 401
    assert _get(_url(web, "/"))[0] == 401
    assert _get(_url(web, "/api/status"), {"Authorization": "Bearer wrong-token-000000"})[0] == 401
    code, body = _get(_url(web, "/api/status"), {"Authorization": f"Bearer {TOKEN}"})
    assert code == 200 and json.loads(body)["station_id"] == "daemon-pb"
    assert _get(_url(web, f"/?token={TOKEN}"))[0] == 200


def test_control_without_the_control_token_is_refused(station):
    d, web, out = station
    auth = {"Authorization": f"Bearer {TOKEN}"}
    n = d.daemon.stats.captures
    assert _post(_url(web, "/api/control/capture"), {"plant_id": "x"}, auth)[0] == 403
    assert (
        _post(
            _url(web, "/api/control/capture"), {"plant_id": "x"}, {**auth, "X-Control-Token": TOKEN}
        )[0]
        == 403
    )
    assert _post(_url(web, "/api/control/cancel"), {}, auth)[0] == 403
    assert (
        _post(_url(web, "/api/control/capture"), {"plant_id": "x"}, {"X-Control-Token": CONTROL})[0]
        == 401
    )
    code, body = _post(
        _url(web, "/api/control/capture"), {"plant_id": ""}, {**auth, "X-Control-Token": CONTROL}
    )
    assert code == 400 and "plant_id" in body["error"]
    time.sleep(0.3)
    assert d.daemon.stats.captures == n and d.daemon.current is None  # nothing was started


def test_read_only_station_refuses_control(tmp_path):
    web = WebServer(WebConfig(port=0), out_dir=tmp_path)
    web.start_thread()
    try:
        code, body = _post(
            f"http://127.0.0.1:{web.port}/api/control/capture",
            {"plant_id": "x"},
            {"X-Control-Token": CONTROL},
        )
        assert code == 403 and "read-only" in body["error"]
    finally:
        web.stop_thread()


def test_status_page_shows_next_slots_devices_and_warnings(tmp_path):
    web = WebServer(WebConfig(port=0), out_dir=tmp_path)
    web.start_thread()
    try:
        web.on_status(
            {
                "station_id": "st-1",
                "state": "idle",
                "current": None,
                "next": [
                    {
                        "entry": "morning",
                        "due_ns": 1,
                        "due_utc": "2026-12-17T06:00:00Z",
                        "plants": ["p1", "p2"],
                    }
                ],
                "last": [{"capture_id": "c9", "outcome": "failed", "reason": "stage timeout"}],
                "skipped": [
                    {"entry": "noon", "plant_id": "p3", "reason": "waited 700 s for the hardware"}
                ],
            }
        )
        web._health = {
            "stage": {"ok": False, "detail": "no reply"},
            "depth": {"ok": True, "detail": ""},
        }
        code, body = _get(f"http://127.0.0.1:{web.port}/")
        html = body.decode()
        assert code == 200
        assert "2026-12-17T06:00:00Z" in html and "morning" in html and "p1, p2" in html
        assert (
            "stage: no reply" in html
            and "c9: failed stage timeout" in html
            and "waited 700 s" in html
        )
        st = json.loads(_get(f"http://127.0.0.1:{web.port}/api/status")[1])
        assert st["disk"]["free_gb"] > 0 and len(st["warnings"]) == 3
    finally:
        web.stop_thread()


def test_downloads_refuse_path_traversal(station, tmp_path):
    d, web, out = station
    auth = {"Authorization": f"Bearer {TOKEN}"}
    (out / "escape.txt").symlink_to("/etc/hostname")
    for bad in (
        "../../../../etc/passwd",
        "%2e%2e/%2e%2e/etc/passwd",
        "..%2fetc%2fpasswd",
        "escape.txt",
        "%2Fetc%2Fpasswd",
    ):
        code, body = _get(_url(web, "/files/" + bad), auth)
        assert code in (400, 404), (bad, code)
        assert b"root:" not in body
    caps = json.loads(_get(_url(web, "/api/captures"), auth)[1])
    mcap = caps[0]["mcap"]
    code, body = _get(_url(web, "/files/" + mcap), auth)
    assert code == 200 and body[:8] == b"\x89MCAP0\r\n"


def test_api_gives_captures_and_plant_traits(station):
    d, web, out = station
    auth = {"Authorization": f"Bearer {TOKEN}"}
    caps = json.loads(_get(_url(web, "/api/captures"), auth)[1])
    assert len(caps) == 3 and all(c["outcome"] == "completed" for c in caps)
    # the replies are the messages /api/schema describes
    schema = json.loads(_get(_url(web, "/api/schema"), auth)[1])
    Draft202012Validator(schema["CaptureList"]).validate(caps)
    listed = CaptureList.model_validate(caps).root
    assert all(c.leaves and c.plant["leaf_area_cm2"] for c in listed)
    code, one = _get(_url(web, f"/api/captures/{caps[0]['capture_id']}"), auth)
    assert code == 200
    Draft202012Validator(schema["CaptureSummary"]).validate(json.loads(one))
    assert CaptureSummary.model_validate_json(one) == listed[0]
    with pytest.raises(ValidationError):  # the schema is strict: a stray field does not fit
        Draft202012Validator(schema["CaptureSummary"]).validate({**caps[0], "extra": 1})
    plant = json.loads(_get(_url(web, "/api/plants/plant-a"), auth)[1])
    areas = [t["leaf_area_cm2"] for t in plant["traits"]]
    assert len(areas) == 3 and areas == sorted(areas)  # the fixture's plant grows
    code, csv_body = _get(_url(web, "/plants/plant-a/traits.csv"), auth)
    lines = csv_body.decode().strip().splitlines()
    assert code == 200 and lines[0].startswith(
        "capture_id,plant_id,time_utc,leaf_count,leaf_area_cm2"
    )
    assert len(lines) == 4
    assert _get(_url(web, "/api/captures/nope"), auth)[0] == 404


# ---------------------------------------------------------------------------- a real browser


def test_browser_status_page_shows_a_running_capture_progress_changing(station, browser):
    d, web, out = station
    browser.get(_url(web, f"/?token={TOKEN}"))
    assert browser.find_element("id", "state").text.lower() == "idle"
    d.capture("plant-b", wait=False)
    seen: list[tuple[str, str]] = []
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        prog = browser.find_element("id", "progress")
        phase = browser.find_element("id", "phase").text
        if prog.is_displayed():
            seen.append((phase, prog.get_attribute("value")))
        if (  # the page has shown the scan with its progress moving (not only warm-up/depth)
            len({v for _, v in seen}) >= 3
            and any(p == "scan" for p, _ in seen)
            and browser.find_element("id", "state").text.lower() == "capturing"
        ):
            break
        time.sleep(0.15)
    values = [float(v) for _, v in seen]
    assert len(set(values)) >= 3, seen
    assert any(p == "scan" for p, _ in seen), seen
    assert browser.find_element("id", "current").text.startswith("plant-b"), (
        browser.find_element("id", "current").text,
        browser.find_element("id", "state").text,
        seen[-3:],
    )
    while d.daemon.current is not None and time.monotonic() < deadline + 30:
        time.sleep(0.1)
    time.sleep(0.6)
    assert not browser.find_element("id", "progress").is_displayed()


def test_browser_capture_page_shows_its_pictures(station, browser):
    d, web, out = station
    browser.get(_url(web, f"/captures?token={TOKEN}"))
    links = browser.find_elements("css selector", "#captures a[href^='/captures/']")
    assert links
    links[-1].click()
    imgs = browser.find_elements("css selector", ".pictures img")
    assert len(imgs) >= 2
    for img in imgs:  # every picture really loaded and decoded by the browser
        assert (
            browser.execute_script("return arguments[0].complete && arguments[0].naturalWidth", img)
            > 0
        )
    rows = browser.find_elements("css selector", "#traits tr")
    assert len(rows) == 4  # header + 3 leaves
    assert browser.find_element("id", "spectra").is_displayed()
    kinds = [a.text.split(":")[0] for a in browser.find_elements("css selector", "#downloads a")]
    assert "MCAP" in kinds


def test_browser_plant_page_plots_traits_over_three_captures(station, browser):
    d, web, out = station
    browser.get(_url(web, f"/plants/plant-a?token={TOKEN}"))
    for key in ("leaf_area_cm2", "inclination_deg", "ndvi", "pri", "ci_red_edge", "rep_nm"):
        chart = browser.find_element("id", f"chart-{key}")
        assert chart.is_displayed()
        assert len(chart.find_elements("css selector", "circle.pt")) == 3, key
    ys = [
        float(c.get_attribute("cy"))
        for c in browser.find_element("id", "chart-leaf_area_cm2").find_elements(
            "css selector", "circle.pt"
        )
    ]
    assert ys[0] > ys[1] > ys[2]  # growing area: higher on the chart (smaller y) each capture
    browser.set_window_size(390, 844)  # phone width: no horizontal scrolling of the page
    browser.get(_url(web, "/plants/plant-a"))
    assert browser.execute_script("return document.documentElement.scrollWidth") <= 400
    browser.set_window_size(1280, 900)
