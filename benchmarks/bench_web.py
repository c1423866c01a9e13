"""The status page and the Foxglove stream under load, during a real-time full-size capture.

The daemon runs the full-size simulated pushbroom station (782 px x 582 bands, 60 Hz) on a
real-time loop with the web page and the Foxglove bridge as observers. Two phases, same run:

* **no clients**: a real-time capture (scan shortened to ``SCAN_S``), then the recorder's
  throughput over a bare ``mcap.writer.Writer`` (as ``bench_daemon``: full-size lines, the
  station's compression, flush + fsync) measured in the daemon's process;
* **clients**: the same, while another process runs 50 HTTP clients (each like a browser with
  the status page open: one request a second, mostly ``/api/status``, also the HTML pages,
  the capture and plant pages and a thumbnail) and 2 Foxglove WebSocket clients subscribed to
  every topic, one reading as fast as it can, one reading a message every 2 s.

Figures: ``lines_lost`` (clients phase) and ``lines_lost_no_clients``;
``recorder_ratio_to_bare_writer`` (median of 4 rounds, alternately without and with clients, so
both see the same background load; min and max given) and ``recorder_ratio_change`` (clients
over no clients, 1.0 = unchanged); ``page_latency_p50_ms``/``p95_ms``/``max_ms`` over the requests made during the real-time
capture with clients (``page_latency_p95_ms_recorder_saturated``: during the recorder
throughput rounds, which keep both cores busy on purpose); requests done, failed; Foxglove messages per client; the machine's load
average at the start and the end (other work on this machine disturbs every real-time figure).

Screenshots for review (phone 390 px and desktop 1280 px wide, headless chromium) of the status
page during a capture, the captures list, a capture page and a plant page with three captures
go to ``benchmarks/results/web_screens/``.
"""

from __future__ import annotations

import asyncio
import json
import multiprocessing as mp
import os
import random
import shutil
import statistics
import tempfile
import time
from pathlib import Path

from benchmarks.common import Figure
from benchmarks.bench_daemon import _bare_mb_s, _lines, _recorder_mb_s
from plantfuse_station.config import load_station

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "configs" / "pushbroom.sim.yaml"
SCREENS = Path(__file__).parent / "results" / "web_screens"
HTTP_CLIENTS = 50
SCAN_S = 10.0


# ---------------------------------------------------------------------------- clients (another process)
def _client_process(
    web_port: int, fox_port: int, pages: list[str], stop: mp.Event, pause: mp.Event, out: mp.Queue
) -> None:
    # the clients stand in for browsers and Foxglove on other machines: their own CPU is not the
    # station's, so they run at the lowest priority (the server's work stays in the daemon's process)
    os.nice(19)
    asyncio.run(_clients(web_port, fox_port, pages, stop, pause, out))


async def _clients(web_port: int, fox_port: int, pages: list[str], stop, pause, out) -> None:
    import aiohttp
    import websockets

    lat: list[float] = []
    failed = [0]
    fox = [0, 0]

    async def http_client(session: aiohttp.ClientSession, k: int) -> None:
        rng = random.Random(k)
        await asyncio.sleep(rng.random())  # spread the clients over the second
        while not stop.is_set():
            if pause.is_set():  # the "no clients" rounds
                await asyncio.sleep(0.1)
                continue
            t_wall = time.time()
            t0 = time.perf_counter()
            path = "/api/status" if rng.random() < 0.6 else rng.choice(pages)
            try:
                async with session.get(f"http://127.0.0.1:{web_port}{path}") as r:
                    await r.read()
                    if r.status != 200:
                        failed[0] += 1
            except Exception:  # noqa: BLE001
                failed[0] += 1
            dt = time.perf_counter() - t0
            lat.append((t_wall, dt))
            await asyncio.sleep(max(0.0, 1.0 - dt))

    async def fox_client(idx: int, delay_s: float) -> None:
        try:
            async with websockets.connect(
                f"ws://127.0.0.1:{fox_port}", subprotocols=["foxglove.sdk.v1"], max_size=64 << 20
            ) as ws:
                while not stop.is_set():
                    try:
                        m = await asyncio.wait_for(ws.recv(), 0.5)
                    except TimeoutError:
                        continue
                    if isinstance(m, str):
                        d = json.loads(m)
                        if d.get("op") == "advertise":
                            await ws.send(
                                json.dumps(
                                    {
                                        "op": "subscribe",
                                        "subscriptions": [
                                            {"id": ch["id"], "channelId": ch["id"]}
                                            for ch in d["channels"]
                                        ],
                                    }
                                )
                            )
                    else:
                        fox[idx] += 1
                    if delay_s:
                        await asyncio.sleep(delay_s)
        except Exception:  # noqa: BLE001
            pass

    conn = aiohttp.TCPConnector(limit=HTTP_CLIENTS + 5)
    async with aiohttp.ClientSession(connector=conn) as session:
        tasks = [asyncio.ensure_future(http_client(session, k)) for k in range(HTTP_CLIENTS)]
        tasks += [
            asyncio.ensure_future(fox_client(0, 0.0)),
            asyncio.ensure_future(fox_client(1, 2.0)),
        ]
        while not stop.is_set():
            await asyncio.sleep(0.1)
        await asyncio.gather(*tasks, return_exceptions=True)
    out.put({"latencies": lat, "failed": failed[0], "fox_fast": fox[0], "fox_slow": fox[1]})


# ---------------------------------------------------------------------------- the daemon side
def _station(scan_s: float):
    cfg = load_station(CONFIG)
    plan = cfg.capture.model_copy(
        update={"scan_end_mm": cfg.capture.scan_start_mm + scan_s * cfg.capture.scan_speed_mm_s}
    )
    return cfg.model_copy(update={"capture": plan})


def _seed_captures(cfg, out: Path, n: int = 3) -> None:
    """Three processed captures of one plant (virtual time; the full pipeline with the shipped
    calibration), for the capture and plant pages."""
    from plantfuse_station.acquisition.capture import capture_once

    small = cfg.model_copy(
        update={"capture": cfg.capture.model_copy(update={"scan_end_mm": 233.68})}
    )
    for _ in range(n):
        capture_once(small, "bench-plant", out, process=True, virtual=True)


def _recorder_ratio(cfg, tmp: Path, n: int, repeat: int = 3) -> float:
    """Best recorder throughput over best bare-writer throughput, interleaved (the machine's other
    load changes from second to second)."""
    lines = _lines(cfg)
    comp = cfg.storage.compression
    ours, bare = 0.0, 0.0
    for k in range(repeat):
        ours = max(ours, _recorder_mb_s(tmp / f"rec{k}.mcap", lines, n, cfg, comp))
        bare = max(bare, _bare_mb_s(tmp / f"bare{k}.mcap", lines, n, comp))
    for p in list(tmp.glob("rec*.mcap")) + list(tmp.glob("bare*.mcap")):
        p.unlink()
    return ours / bare


def _screens(web_port: int, d, plant: str, capture_id: str) -> list[str]:
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    SCREENS.mkdir(parents=True, exist_ok=True)
    opts = webdriver.ChromeOptions()
    opts.binary_location = "/usr/bin/chromium"
    for a in (
        "--headless=new",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-dev-shm-usage",
        "--hide-scrollbars",
    ):
        opts.add_argument(a)
    drv = webdriver.Chrome(service=Service("/usr/bin/chromedriver"), options=opts)
    written = []
    try:
        d.capture("bench-live", wait=False)
        t_end = time.monotonic() + 60
        while time.monotonic() < t_end and not (
            d.daemon.current and (d.web._progress or {}).get("phase") == "scan"
        ):
            time.sleep(0.1)
        pages = [
            ("status", "/"),
            ("captures", "/captures"),
            ("capture", f"/captures/{capture_id}"),
            ("plant", f"/plants/{plant}"),
        ]
        for width, height, tag in ((390, 844, "phone"), (1280, 900, "desktop")):
            drv.set_window_size(width, height)
            for name, path in pages:
                drv.get(f"http://127.0.0.1:{web_port}{path}")
                time.sleep(0.8 if name == "status" else 0.3)
                h = drv.execute_script("return document.documentElement.scrollHeight")
                drv.set_window_size(width, min(max(height, h + 100), 6000))
                p = SCREENS / f"{name}_{tag}.png"
                drv.save_screenshot(str(p))
                written.append(str(p))
                drv.set_window_size(width, height)
        while d.daemon.current is not None and time.monotonic() < t_end + 60:
            time.sleep(0.2)
    finally:
        drv.quit()
    return written


def run(quick: bool = False, smoke: bool = False) -> list[Figure]:
    """``smoke``: 2 s captures, one seeded capture, 30-line recorder rounds, one round each way, no
    screenshots (they go to benchmarks/results)."""
    import sys

    sys.path.insert(0, str(ROOT / "tests"))
    from monitor_helpers import DaemonThread
    from plantfuse_station.monitor_config import FoxgloveConfig, WebConfig
    from plantfuse_station.monitor.foxglove_bridge import FoxgloveBridge
    from plantfuse_station.monitor.web import WebServer

    load0 = os.getloadavg()
    scan_s = 2.0 if smoke else 3.0 if quick else SCAN_S
    n_rec = 30 if smoke else 180 if quick else 600
    cfg = _station(scan_s)
    tmp = Path(tempfile.mkdtemp(prefix="bench-web-"))
    out = tmp / "captures"
    out.mkdir()
    figs: list[Figure] = []
    try:
        t0 = time.perf_counter()
        _seed_captures(cfg, out, 1 if smoke else 3)
        seed_s = time.perf_counter() - t0
        web = WebServer(WebConfig(port=0, refresh_s=1.0))
        fox = FoxgloveBridge(FoxgloveConfig(port=0))
        d = DaemonThread(cfg, out, [web, fox], virtual=False, socket=tmp / "ctl.sock")
        d.daemon.process = False  # the timed captures record only: the web load is what is measured
        d.web = web
        with d:
            caps = web.catalog.captures()
            cid = next(
                (c.capture_id for c in caps if c.plant_id == "bench-plant"), caps[0].capture_id
            )
            thumb = next((c.thumbnail for c in caps if c.thumbnail), None)
            pages = [
                "/",
                "/captures",
                f"/captures/{cid}",
                "/plants/bench-plant",
                "/api/captures",
                "/api/plants/bench-plant",
            ] + ([f"/files/{thumb}"] if thumb else [])
            # one client process for the whole run, paused for the "no clients" parts, so both
            # conditions are measured alternately under the same background load
            ctx = mp.get_context("spawn")
            stop, pause, q = ctx.Event(), ctx.Event(), ctx.Queue()
            pause.set()
            proc = ctx.Process(
                target=_client_process,
                args=(web.port, fox.port, pages, stop, pause, q),
                daemon=True,
            )
            proc.start()
            time.sleep(3.0)  # Foxglove clients connected and subscribed
            results: dict[str, dict] = {}
            for phase in ("no_clients", "clients"):
                if phase == "clients":
                    pause.clear()
                    time.sleep(2.0)  # the 50 clients polling
                t_start = time.time()
                r = d.capture(f"bench-{phase}", timeout=600)
                window = (t_start, time.time())
                o = r["result"]["outcome"]
                results[phase] = {
                    "window": window,
                    "lines_lost": o["lines_lost"],
                    "lines_recorded": o["lines_recorded"],
                    "outcome": o["outcome"],
                    "ratios": [],
                }
            for _ in range(
                1 if smoke else 3 if quick else 4
            ):  # recorder over bare writer, alternately without / with clients
                for phase in ("no_clients", "clients"):
                    (pause.set if phase == "no_clients" else pause.clear)()
                    time.sleep(1.5)
                    results[phase]["ratios"].append(_recorder_ratio(cfg, tmp, n_rec, repeat=1))
            pause.clear()
            stop.set()
            results["clients"].update(q.get(timeout=60))
            proc.join(30)
            for res in results.values():
                res["ratio"] = statistics.median(res["ratios"])
            shots = (
                _screens(web.port, d, "bench-plant", cid)
                if shutil.which("chromium") and not smoke
                else []
            )
        a, b = results["no_clients"], results["clients"]
        w0, w1 = b["window"]
        lat = sorted(
            1e3 * dt for t, dt in b.get("latencies", []) if w0 <= t <= w1
        )  # during the capture
        stress = sorted(
            1e3 * dt for t, dt in b.get("latencies", []) if t > w1
        )  # during the recorder rounds

        def p(q_: float, lat=lat) -> float:
            return lat[min(len(lat) - 1, int(q_ * len(lat)))] if lat else float("nan")

        figs += [
            Figure("lines_lost", b["lines_lost"], "lines"),
            Figure("lines_recorded", b["lines_recorded"], "lines"),
            Figure("lines_lost_no_clients", a["lines_lost"], "lines"),
            Figure(
                "capture_completed",
                float(a["outcome"] == "completed" and b["outcome"] == "completed"),
                "",
            ),
            Figure("recorder_ratio_to_bare_writer", b["ratio"], "x"),
            Figure("recorder_ratio_to_bare_writer_no_clients", a["ratio"], "x"),
            Figure("recorder_ratio_change", b["ratio"] / a["ratio"], "x"),
            Figure("recorder_ratio_no_clients_min", min(a["ratios"]), "x"),
            Figure("recorder_ratio_no_clients_max", max(a["ratios"]), "x"),
            Figure("recorder_ratio_clients_min", min(b["ratios"]), "x"),
            Figure("recorder_ratio_clients_max", max(b["ratios"]), "x"),
            Figure("http_clients", HTTP_CLIENTS, ""),
            Figure("http_requests", len(lat), ""),
            Figure("http_failed", b.get("failed", -1), ""),
            Figure("page_latency_p50_ms", statistics.median(lat) if lat else float("nan"), "ms"),
            Figure("page_latency_p95_ms", p(0.95), "ms"),
            Figure("page_latency_max_ms", lat[-1] if lat else float("nan"), "ms"),
            Figure(
                "page_latency_p95_ms_recorder_saturated",
                stress[min(len(stress) - 1, int(0.95 * len(stress)))] if stress else float("nan"),
                "ms",
            ),
            Figure("foxglove_fast_client_messages", b.get("fox_fast", -1), ""),
            Figure("foxglove_slow_client_messages", b.get("fox_slow", -1), ""),
            Figure("foxglove_bridge_queue_dropped", fox.dropped, ""),
            Figure("screenshots", len(shots), ""),
            Figure("seed_captures_s", seed_s, "s"),
            Figure("load_avg_1min_start", load0[0], ""),
            Figure("load_avg_1min_end", os.getloadavg()[0], ""),
        ]
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return figs
