"""The status web page: an aiohttp server on its own thread and event loop.

Pages (server-rendered HTML, one small inline script on the status page that refreshes the
live figures from the JSON API; no build chain):

- ``/``: station state, the running capture's phase and progress, next slots, device health,
  free disk and how many captures still fit, warnings;
- ``/captures``: the last captures with thumbnail, outcome, duration, warnings;
- ``/captures/{id}``: every picture, the traits table, the spectra, downloads (MCAP, PLY, ENVI);
- ``/plants`` and ``/plants/{id}``: a plant's traits over time (plots) and ``traits.csv``;
- ``/api/...``: the same as JSON; ``/files/<path>``: files under the output folder only.

Security: read-only by default. Binding to anything but loopback needs ``web.token`` (refused at
start otherwise); with a token every request needs it (``Authorization: Bearer``, or once as
``?token=`` which sets a cookie). Control actions (``POST /api/control/capture``, ``/cancel``)
need the separate ``web.control_token`` and are refused when none is configured.

The daemon hands the server its status and progress through the observer calls (references
stored, nothing computed on the daemon's loop); every request's work is bounded (a listed number
of captures, files streamed by the server's sendfile, catalogue reads on a worker thread).
"""

from __future__ import annotations

import asyncio
import csv
import hmac
import io
import json
import logging
import math
import shutil
import statistics
import threading
import time
from html import escape
from pathlib import Path
from typing import TYPE_CHECKING, Any
from urllib.parse import quote

from aiohttp import web

from plantfuse_station.monitor.catalog import Catalog, CaptureInfo, UnsafePath, capture_bytes_estimate, safe_path
from plantfuse_station.monitor.config import WebConfig, is_loopback
from plantfuse_station.monitor.observer import DaemonObserver
from plantfuse_station.monitor.svg import band_chart, line_chart

if TYPE_CHECKING:  # pragma: no cover
    from plantfuse_station.operation.daemon import Daemon

log = logging.getLogger(__name__)

COOKIE = "plantfuse_token"

TRAIT_PLOTS = [  # key, title, axis label, note (reference), smallest y span shown
    ("leaf_area_cm2", "Leaf area", "leaf area (cm²)", "sum of the leaves' surface areas (depth grid triangulated "
                                                      "inside each leaf; processing/traits.py)", 1.0),
    ("inclination_deg", "Leaf inclination", "inclination (deg)", "area-weighted mean of the leaves' plane normals "
                                                                 "against vertical", 1.0),
    ("ndvi", "NDVI", "NDVI (1)", "(R800 − R670)/(R800 + R670); Rouse et al. 1974", 0.02),
    ("pri", "PRI", "PRI (1)", "(R531 − R570)/(R531 + R570); Gamon et al. 1992", 0.01),
    ("ci_red_edge", "Chlorophyll index red-edge", "CI red-edge (1)", "R800/R710 − 1; Gitelson et al. 2003", 0.05),
    ("rep_nm", "Red-edge position", "REP (nm)", "linear four-point method; Guyot & Baret 1988", 1.0),
]

CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Roboto,sans-serif;margin:0;color:#222;background:#fafafa}
header{background:#1b4d2e;color:#fff;padding:.6rem 1rem;display:flex;gap:1rem;flex-wrap:wrap;align-items:baseline}
header a{color:#fff;text-decoration:none;margin-right:.8rem}header h1{font-size:1.1rem;margin:0}
main{padding:1rem;max-width:1100px;margin:auto}
.cards{display:grid;grid-template-columns:repeat(auto-fit,minmax(240px,1fr));gap:.8rem}
.card{background:#fff;border:1px solid #ddd;border-radius:6px;padding:.7rem}
.card h2{font-size:1rem;margin:.1rem 0 .5rem}
table{border-collapse:collapse;width:100%;font-size:.9rem}th,td{text-align:left;padding:.25rem .4rem;border-bottom:1px solid #eee}
td.num,th.num{text-align:right;font-variant-numeric:tabular-nums}
.tablewrap{overflow-x:auto}
progress{width:100%;height:1.2rem}
.state{font-weight:bold;text-transform:uppercase}
.outcome-completed{color:#1b7837}.outcome-failed,.outcome-aborted,.outcome-refused{color:#b2182b}
.outcome-incomplete{color:#e08214}
.warn{color:#8a4b00;background:#fff4e0;border-left:3px solid #e08214;padding:.3rem .5rem;margin:.3rem 0}
.thumb{width:96px;height:64px;object-fit:contain;background:#eee}
.pictures{display:grid;grid-template-columns:repeat(auto-fit,minmax(280px,1fr));gap:.8rem}
.pictures figure{margin:0;background:#fff;border:1px solid #ddd;padding:.4rem}
.pictures img{width:100%;height:auto}
.charts{display:grid;grid-template-columns:repeat(auto-fit,minmax(320px,1fr));gap:.8rem}
svg.chart{width:100%;height:auto;background:#fff;border:1px solid #ddd}
svg .frame{fill:none;stroke:#999}svg .grid{stroke:#eee}svg .tick{font-size:11px;fill:#444}
svg .axis{font-size:12px;fill:#222}svg .title{font-size:13px;font-weight:bold}svg .empty{fill:#888}
.note{font-size:.8rem;color:#555;margin:.2rem 0 .6rem}
"""

STATUS_JS = """
(function(){
  const every = %(refresh_ms)d;
  const url = "api/status";
  function txt(id, v){ const e = document.getElementById(id); if (e) e.textContent = v; }
  async function tick(){
    try {
      const r = await fetch(url, {credentials: "same-origin", cache: "no-store"});
      if (r.ok) {
        const s = await r.json();
        txt("state", s.state);
        const p = s.progress;
        const bar = document.getElementById("progress");
        if (p && s.current) {
          bar.value = p.fraction; bar.hidden = false;
          txt("phase", p.phase); txt("percent", Math.round(100 * p.fraction) + " %%");
          txt("detail", p.detail); txt("current", s.current.plant_id + " (" + s.current.source + ")");
        } else {
          bar.hidden = true; txt("phase", "-"); txt("percent", ""); txt("detail", ""); txt("current", "none");
        }
        txt("disk", s.disk.free_gb.toFixed(1) + " GB free");
        txt("fit", s.disk.captures_fit === null ? "?" : String(s.disk.captures_fit));
        txt("updated", s.updated_utc || "");
      }
    } catch (e) { txt("updated", "no answer from the station"); }
    setTimeout(tick, every);
  }
  setTimeout(tick, every);
})();
"""


class WebRefused(ValueError):
    """The web section asks for something unsafe (non-loopback without a token, ...)."""


def check_web_config(web_cfg: WebConfig) -> None:
    """Refuse at start what must not run: a network bind without a token, one token for both."""
    if not is_loopback(web_cfg.host) and not web_cfg.token:
        raise WebRefused(f"web.host {web_cfg.host!r} is not loopback: refusing to serve the station on the network "
                         f"without web.token (set a token of 16+ characters, or bind 127.0.0.1)")
    if web_cfg.control_token and web_cfg.token and hmac.compare_digest(web_cfg.control_token, web_cfg.token):
        raise WebRefused("web.control_token must differ from web.token (control is a separate right)")


def parse_host_port(value: str, default_port: int) -> tuple[str, int]:
    """``HOST:PORT``, ``:PORT``, ``HOST`` or ``[v6]:PORT``; raises ValueError naming the value."""
    v = value.strip()
    if v.startswith("["):
        host, _, rest = v[1:].partition("]")
        port_s = rest.lstrip(":")
    elif v.count(":") == 1:
        host, port_s = v.split(":")
    else:
        host, port_s = v, ""
    host = host or "127.0.0.1"
    try:
        port = int(port_s) if port_s else default_port
    except ValueError:
        raise ValueError(f"{value!r}: port {port_s!r} is not a number") from None
    if not 0 <= port <= 65535:
        raise ValueError(f"{value!r}: port {port} out of range")
    return host, port


def _num(v: Any, digits: int = 3) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    if isinstance(v, float):
        return f"{v:.{digits}g}" if abs(v) < 1e4 else f"{v:.0f}"
    return str(v)


class WebServer(DaemonObserver):
    """The page as a daemon observer; ``start`` binds (``port`` 0: any free one, see ``.port``)."""

    def __init__(self, cfg: WebConfig, out_dir: Path | None = None, station_cfg: Any = None) -> None:
        check_web_config(cfg)
        self.cfg = cfg
        self.out_dir = out_dir
        self.station_cfg = station_cfg
        self.port: int | None = None
        self.catalog: Catalog | None = None
        self._status: dict[str, Any] = {"state": "starting", "current": None}
        self._progress: dict[str, Any] | None = None
        self._health: dict[str, dict[str, Any]] = {}
        self._daemon: Daemon | None = None
        self._daemon_loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._runner: web.AppRunner | None = None
        self._health_task: asyncio.Task | None = None
        self._capture_bytes = 0

    # ------------------------------------------------------------------ observer side (daemon loop)
    async def start(self, daemon: Daemon) -> None:
        self._daemon = daemon
        self._daemon_loop = asyncio.get_running_loop()
        self.out_dir = Path(daemon.out_dir)
        self.station_cfg = daemon.cfg
        self._status = daemon.status()
        self.start_thread()
        self._health_task = asyncio.ensure_future(self._poll_health())

    def start_thread(self) -> None:
        """Serve (also without a daemon: the pages over an output folder)."""
        assert self.out_dir is not None
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.catalog = Catalog(self.out_dir)
        if self.station_cfg is not None:
            self._capture_bytes = capture_bytes_estimate(self.station_cfg)
        ready = threading.Event()
        err: list[BaseException] = []
        self._thread = threading.Thread(target=self._thread_main, args=(ready, err), name="web", daemon=True)
        self._thread.start()
        ready.wait(15.0)
        if err:
            raise err[0]
        log.info("status page on http://%s:%s/", self.cfg.host, self.port)

    async def stop(self) -> None:
        if self._health_task is not None:
            self._health_task.cancel()
            await asyncio.gather(self._health_task, return_exceptions=True)
        self.stop_thread()

    def stop_thread(self) -> None:
        if self._loop is not None and self._thread is not None and self._thread.is_alive():
            fut = asyncio.run_coroutine_threadsafe(self._shutdown(), self._loop)
            try:
                fut.result(10.0)
            except Exception:  # noqa: BLE001
                log.exception("web server shutdown")
            self._loop.call_soon_threadsafe(self._loop.stop)
            self._thread.join(10.0)

    def on_status(self, status: dict[str, Any]) -> None:
        self._status = status
        if status.get("current") is None:
            self._progress = None

    def on_progress(self, plant_id: str, phase: str, fraction: float, detail: str) -> None:
        self._progress = {"plant_id": plant_id, "phase": phase, "fraction": round(float(fraction), 4),
                          "detail": detail, "wall_ns": time.time_ns()}

    async def _poll_health(self) -> None:
        """Device health every 30 s while no capture holds the hardware (never during one)."""
        assert self._daemon is not None
        while True:
            d = self._daemon
            if d.station is not None and not d.lock.locked():
                out: dict[str, dict[str, Any]] = {}
                for name, dev in d.station.devices().items():
                    try:
                        h = await asyncio.wait_for(dev.health(), 5.0)
                        out[name] = {"ok": bool(h.ok), "detail": h.detail}
                    except Exception as e:  # noqa: BLE001
                        out[name] = {"ok": False, "detail": f"{type(e).__name__}: {e}"}
                self._health = out
            await asyncio.sleep(30.0)

    # ------------------------------------------------------------------ server thread
    def _thread_main(self, ready: threading.Event, err: list[BaseException]) -> None:
        loop = asyncio.new_event_loop()
        self._loop = loop
        asyncio.set_event_loop(loop)
        try:
            loop.run_until_complete(self._startup())
        except BaseException as e:  # noqa: BLE001
            err.append(e if isinstance(e, OSError) else RuntimeError(f"web server: {e!r}"))
            ready.set()
            loop.close()
            return
        ready.set()
        try:
            loop.run_forever()
        finally:
            loop.close()

    async def _startup(self) -> None:
        app = web.Application(middlewares=[self._auth], client_max_size=64 * 1024)
        r = app.router
        r.add_get("/", self.page_status)
        r.add_get("/captures", self.page_captures)
        r.add_get("/captures/{cid}", self.page_capture)
        r.add_get("/plants", self.page_plants)
        r.add_get("/plants/{pid}", self.page_plant)
        r.add_get("/plants/{pid}/traits.csv", self.plant_csv)
        r.add_get("/files/{path:.+}", self.file)
        r.add_get("/api/status", self.api_status)
        r.add_get("/api/captures", self.api_captures)
        r.add_get("/api/captures/{cid}", self.api_capture)
        r.add_get("/api/plants/{pid}", self.api_plant)
        r.add_post("/api/control/capture", self.control_capture)
        r.add_post("/api/control/cancel", self.control_cancel)
        self._runner = web.AppRunner(app, access_log=None, handle_signals=False)
        await self._runner.setup()
        site = web.TCPSite(self._runner, self.cfg.host, self.cfg.port, backlog=256)
        await site.start()
        addresses = self._runner.addresses  # the bound port when asked for port 0
        self.port = int(addresses[0][1]) if addresses else self.cfg.port

    async def _shutdown(self) -> None:
        if self._runner is not None:
            await self._runner.cleanup()

    # ------------------------------------------------------------------ auth
    @web.middleware
    async def _auth(self, request: web.Request, handler):
        tok = self.cfg.token
        if tok:
            given = ""
            h = request.headers.get("Authorization", "")
            if h.startswith("Bearer "):
                given = h[7:]
            given = given or request.cookies.get(COOKIE, "") or request.query.get("token", "")
            if not hmac.compare_digest(given.encode(), tok.encode()):
                if request.path.startswith("/api/") or request.path.startswith("/files/"):
                    return web.json_response({"ok": False, "error": "token required"}, status=401)
                return web.Response(status=401, text="401: this station needs its token (open the page with "
                                                     "?token=...)", content_type="text/plain")
            resp = await handler(request)
            if request.query.get("token") and COOKIE not in request.cookies:
                resp.set_cookie(COOKIE, tok, httponly=True, samesite="Strict")
            return resp
        return await handler(request)

    def _control_allowed(self, request: web.Request) -> web.Response | None:
        ct = self.cfg.control_token
        if not ct:
            return web.json_response({"ok": False, "error": "read-only station: no web.control_token configured"},
                                     status=403)
        h = request.headers.get("X-Control-Token", "")
        if not hmac.compare_digest(h.encode(), ct.encode()):
            return web.json_response({"ok": False, "error": "control token required (X-Control-Token)"}, status=403)
        if self._daemon is None or self._daemon_loop is None:
            return web.json_response({"ok": False, "error": "no daemon behind this page"}, status=503)
        return None

    # ------------------------------------------------------------------ data
    def disk(self) -> dict[str, Any]:
        assert self.out_dir is not None
        try:
            u = shutil.disk_usage(self.out_dir)
        except OSError:
            return {"free_gb": float("nan"), "total_gb": float("nan"), "captures_fit": None}
        fit = None
        if self._capture_bytes > 0 and self.station_cfg is not None:
            reserve = self.station_cfg.storage.min_free_mb * 1e6
            fit = max(0, int((u.free - reserve) // self._capture_bytes))
        return {"free_gb": round(u.free / 1e9, 2), "total_gb": round(u.total / 1e9, 2), "captures_fit": fit,
                "capture_mb": round(self._capture_bytes / 1e6, 1)}

    def status_doc(self) -> dict[str, Any]:
        st = dict(self._status)
        prog = self._progress
        st["progress"] = prog if st.get("current") else None
        st["disk"] = self.disk()
        st["devices"] = dict(self._health)
        warnings: list[str] = []
        fit = st["disk"]["captures_fit"]
        if fit is not None and fit < 3:
            warnings.append(f"disk: only {fit} more capture(s) fit")
        for name, h in st["devices"].items():
            if not h.get("ok"):
                warnings.append(f"{name}: {h.get('detail') or 'not healthy'}")
        for rec in (st.get("last") or [])[-3:]:
            if rec.get("outcome") not in ("completed", None):
                warnings.append(f"capture {rec.get('capture_id')}: {rec.get('outcome')} {rec.get('reason') or ''}".strip())
        for s in (st.get("skipped") or [])[-3:]:
            warnings.append(f"slot {s.get('entry', '')} for {s.get('plant_id', '')} skipped: {s.get('reason', '')}")
        st["warnings"] = warnings
        return st

    async def _catalog(self, fn, *args):
        return await asyncio.to_thread(fn, *args)

    # ------------------------------------------------------------------ html helpers
    def _page(self, title: str, body: str, script: str = "") -> web.Response:
        sid = escape(str(self._status.get("station_id", "")))
        html = (f'<!doctype html><html lang="en"><head><meta charset="utf-8">'
                f'<meta name="viewport" content="width=device-width, initial-scale=1">'
                f'<title>{escape(title)} · {sid}</title><style>{CSS}</style></head><body>'
                f'<header><h1>{sid}</h1><nav><a href="/">status</a><a href="/captures">captures</a>'
                f'<a href="/plants">plants</a></nav></header><main>{body}</main>'
                + (f"<script>{script}</script>" if script else "") + "</body></html>")
        return web.Response(text=html, content_type="text/html")

    @staticmethod
    def _file_url(rel: str) -> str:
        return "/files/" + quote(rel)

    # ------------------------------------------------------------------ pages
    async def page_status(self, request: web.Request) -> web.Response:
        s = self.status_doc()
        p = s.get("progress")
        cur = s.get("current")
        nxt = "".join(f"<tr><td>{escape(str(n.get('due_utc', '')))}</td><td>{escape(str(n.get('entry', '')))}</td>"
                      f"<td>{escape(', '.join(map(str, n.get('plants') or [])))}</td></tr>"
                      for n in (s.get("next") or [])[:5]) or '<tr><td colspan="3">no schedule</td></tr>'
        dev = "".join(f"<tr><td>{escape(k)}</td><td>{'ok' if v.get('ok') else 'PROBLEM'}</td>"
                      f"<td>{escape(str(v.get('detail', '')))}</td></tr>" for k, v in s["devices"].items()) \
            or '<tr><td colspan="3">not checked yet</td></tr>'
        warn = "".join(f'<div class="warn">{escape(w)}</div>' for w in s["warnings"]) or "<p>none</p>"
        last = "".join(f'<tr><td><a href="/captures/{quote(str(r.get("capture_id", "")))}">'
                       f'{escape(str(r.get("capture_id", "")))}</a></td>'
                       f'<td class="outcome-{escape(str(r.get("outcome")))}">{escape(str(r.get("outcome")))}</td></tr>'
                       for r in reversed((s.get("last") or [])[-5:])) or '<tr><td colspan="2">none yet</td></tr>'
        d = s["disk"]
        body = f"""
<div class="cards">
<section class="card"><h2>Station</h2><p>state: <span id="state" class="state">{escape(str(s.get('state')))}</span></p>
<p>capture: <span id="current">{escape(f"{cur['plant_id']} ({cur['source']})") if cur else 'none'}</span></p>
<progress id="progress" max="1" value="{p['fraction'] if p else 0}" {'' if p and cur else 'hidden'}></progress>
<p><span id="phase">{escape(p['phase']) if p and cur else '-'}</span> <span id="percent">{f"{100 * p['fraction']:.0f} %" if p and cur else ''}</span>
<span id="detail">{escape(p['detail']) if p and cur else ''}</span></p>
<p class="note">updated <span id="updated">{escape(str(s.get('updated_utc', '')))}</span></p></section>
<section class="card"><h2>Disk</h2><p id="disk">{d['free_gb']:.1f} GB free</p>
<p>captures that still fit: <b id="fit">{d['captures_fit'] if d['captures_fit'] is not None else '?'}</b>
<span class="note">({d.get('capture_mb', '?')} MB each, keeping the reserve)</span></p></section>
<section class="card"><h2>Next slots</h2><table>{nxt}</table></section>
<section class="card"><h2>Devices</h2><table>{dev}</table></section>
<section class="card"><h2>Warnings</h2>{warn}</section>
<section class="card"><h2>Last captures</h2><table>{last}</table></section>
</div>"""
        return self._page("status", body, STATUS_JS % {"refresh_ms": int(self.cfg.refresh_s * 1000)})

    async def page_captures(self, request: web.Request) -> web.Response:
        assert self.catalog is not None
        caps = await self._catalog(self.catalog.captures, self.cfg.captures_listed)
        rows = []
        for c in caps:
            thumb = (f'<img class="thumb" loading="lazy" alt="preview of {escape(c.capture_id)}" '
                     f'src="{self._file_url(c.thumbnail)}">' if c.thumbnail else "")
            nwarn = len(c.warnings) + sum(len(v) for v in c.processing_warnings.values()) + len(c.processing_errors)
            rows.append(f'<tr><td>{thumb}</td><td><a href="/captures/{quote(c.capture_id)}">{escape(c.capture_id)}</a>'
                        f'<br><a href="/plants/{quote(c.plant_id)}">{escape(c.plant_id)}</a></td>'
                        f'<td>{escape(c.started_utc or "")}</td>'
                        f'<td class="outcome-{escape(c.outcome)}">{escape(c.outcome)}</td>'
                        f'<td class="num">{_num(c.duration_s)}</td><td class="num">{nwarn}</td></tr>')
        body = ('<h2>Captures</h2><div class="tablewrap"><table id="captures"><tr><th></th><th>capture / plant</th>'
                '<th>started (UTC)</th><th>outcome</th><th class="num">duration (s)</th><th class="num">warnings</th>'
                '</tr>' + "".join(rows) + "</table></div>")
        return self._page("captures", body)

    async def page_capture(self, request: web.Request) -> web.Response:
        assert self.catalog is not None
        c = await self._catalog(self.catalog.capture, request.match_info["cid"])
        if c is None:
            raise web.HTTPNotFound(text="no such capture")
        pics = "".join(f'<figure><img alt="{escape(Path(i).name)}" src="{self._file_url(i)}">'
                       f'<figcaption>{escape(Path(i).name)}</figcaption></figure>' for i in c.images) \
            or "<p>no pictures (no processing products)</p>"
        warn = "".join(f'<div class="warn">{escape(w)}</div>' for w in
                       [*([f"partial: {c.partial}; no plant totals"] if c.partial else []), *c.warnings, *c.safe_errors, *(f"{k}: {v}" for k, v in c.processing_errors.items()),
                        *(f"{k}: {w}" for k, ws in c.processing_warnings.items() for w in ws)])
        q = c.quantity or "?"
        trows = "".join(f'<tr><td>{r.leaf_id}</td><td class="num">{_num(r.area_cm2)}</td>'
                        f'<td class="num">{_num(r.inclination_deg)}</td><td class="num">{_num(r.ndvi)}</td>'
                        f'<td class="num">{_num(r.pri)}</td><td class="num">{_num(r.ci_red_edge)}</td>'
                        f'<td class="num">{_num(r.rep_nm, 4)}</td></tr>' for r in c.leaves)
        traits = ('<div class="tablewrap"><table id="traits"><tr><th>leaf</th><th class="num">area (cm²)</th>'
                  '<th class="num">inclination (deg)</th><th class="num">NDVI</th><th class="num">PRI</th>'
                  '<th class="num">CI red-edge</th><th class="num">REP (nm)</th></tr>' + trows + "</table></div>"
                  f'<p class="note">indices from each leaf\'s mean spectrum ({escape(q)})'
                  + ("; not corrected reflectance: compare between captures with care" if q != "reflectance" else "")
                  + "</p>") if c.leaves else "<p>no traits (the traits stage did not run or found no leaves)</p>"
        spectra = ""
        if c.leaf_spectra and c.wavelengths_nm:
            cols = list(zip(*c.leaf_spectra))
            med = [statistics.median(v) for v in cols]
            q1 = [_quantile(v, 0.25) for v in cols]
            q3 = [_quantile(v, 0.75) for v in cols]
            spectra = band_chart(c.wavelengths_nm, med, q1, q3, y_label=f"{q}",
                                 title="Leaf spectra: median and interquartile range",
                                 note=f"n = {len(c.leaf_spectra)} leaves (mask: leaf points of the traits stage); "
                                      f"each leaf's mean spectrum")
        dl = "".join(f'<li><a href="{self._file_url(rel)}" download>{escape(kind)}: {escape(Path(rel).name)}</a></li>'
                     for kind, rel in c.downloads)
        dur = f"{c.duration_s:.1f} s" if c.duration_s else "?"
        body = (f'<h2>{escape(c.capture_id)}</h2><p>plant <a href="/plants/{quote(c.plant_id)}">{escape(c.plant_id)}'
                f'</a> · started {escape(c.started_utc or "?")} · <span class="outcome-{escape(c.outcome)}">'
                f'{escape(c.outcome)}</span> {escape(c.reason)} · {dur} · {c.lines_recorded} lines, '
                f'{c.lines_lost} lost</p>{warn}<h3>Pictures</h3><div class="pictures">{pics}</div>'
                f'<h3>Traits</h3>{traits}{spectra}<h3>Downloads</h3><ul id="downloads">{dl}</ul>')
        return self._page(c.capture_id, body)

    async def page_plants(self, request: web.Request) -> web.Response:
        assert self.catalog is not None
        plants = await self._catalog(self.catalog.plants)
        rows = "".join(f'<tr><td><a href="/plants/{quote(p)}">{escape(p)}</a></td><td class="num">{n}</td></tr>'
                       for p, n in sorted(plants.items()))
        return self._page("plants", f'<h2>Plants</h2><table><tr><th>plant</th><th class="num">captures</th></tr>'
                                    f'{rows}</table>')

    def _plant_series(self, caps: list[CaptureInfo]) -> list[dict[str, Any]]:
        out = []
        for c in caps:
            t = c.plant_traits()
            if not t:
                continue
            out.append({"capture_id": c.capture_id, "plant_id": c.plant_id, "time_utc": c.started_utc,
                        "time_ns": c.started_ns, "quantity": c.quantity, **t})
        return out

    async def page_plant(self, request: web.Request) -> web.Response:
        assert self.catalog is not None
        pid = request.match_info["pid"]
        caps = await self._catalog(self.catalog.plant, pid)
        if not caps:
            raise web.HTTPNotFound(text="no captures of this plant")
        rows = self._plant_series(caps)
        charts = []
        if rows:
            x = [r["time_ns"] / 1e9 for r in rows]
            labels = [str(r["time_utc"]).replace("T", " ").rstrip("Z") for r in rows]
            for key, title, ylab, note, span in TRAIT_PLOTS:
                charts.append(line_chart(x, {title: [r.get(key, float("nan")) for r in rows]}, x_labels=labels,
                                         y_label=ylab, title=title, note=note, css_id=f"chart-{key}", min_span=span))
        caplist = "".join(f'<li><a href="/captures/{quote(c.capture_id)}">{escape(c.capture_id)}</a> '
                          f'<span class="outcome-{escape(c.outcome)}">{escape(c.outcome)}</span></li>' for c in caps)
        nonrefl = any(r["quantity"] != "reflectance" for r in rows)
        body = (f'<h2>Plant {escape(pid)}</h2><p>{len(caps)} captures, {len(rows)} with traits · '
                f'<a href="/plants/{quote(pid)}/traits.csv" download>traits over time (CSV)</a></p>'
                + ('<div class="warn">some spectra are not corrected reflectance: their indices are indicative only'
                   '</div>' if nonrefl else "")
                + f'<div class="charts">{"".join(charts) or "<p>no traits yet</p>"}</div>'
                f'<h3>Captures</h3><ul>{caplist}</ul>')
        return self._page(f"plant {pid}", body)

    async def plant_csv(self, request: web.Request) -> web.Response:
        assert self.catalog is not None
        pid = request.match_info["pid"]
        rows = self._plant_series(await self._catalog(self.catalog.plant, pid))
        buf = io.StringIO()
        cols = ["capture_id", "plant_id", "time_utc", "leaf_count", "leaf_area_cm2", "inclination_deg", "ndvi", "pri",
                "ci_red_edge", "rep_nm", "quantity"]
        w = csv.DictWriter(buf, fieldnames=cols, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: _round(r.get(k)) for k in cols})
        return web.Response(text=buf.getvalue(), content_type="text/csv",
                            headers={"Content-Disposition": f'attachment; filename="{quote(pid)}_traits.csv"'})

    async def file(self, request: web.Request) -> web.StreamResponse:
        assert self.out_dir is not None
        try:
            p = await asyncio.to_thread(safe_path, self.out_dir, request.match_info["path"])
        except UnsafePath as e:
            return web.json_response({"ok": False, "error": str(e)}, status=404)
        return web.FileResponse(p)

    # ------------------------------------------------------------------ api
    async def api_status(self, request: web.Request) -> web.Response:
        return web.json_response(self.status_doc(), dumps=_dumps)

    async def api_captures(self, request: web.Request) -> web.Response:
        assert self.catalog is not None
        try:
            limit = min(int(request.query.get("limit", self.cfg.captures_listed)), self.cfg.captures_listed)
        except ValueError:
            return web.json_response({"ok": False, "error": "limit must be an integer"}, status=400)
        caps = await self._catalog(self.catalog.captures, limit)
        return web.json_response([c.to_dict() for c in caps], dumps=_dumps)

    async def api_capture(self, request: web.Request) -> web.Response:
        assert self.catalog is not None
        c = await self._catalog(self.catalog.capture, request.match_info["cid"])
        if c is None:
            return web.json_response({"ok": False, "error": "no such capture"}, status=404)
        return web.json_response(c.to_dict(), dumps=_dumps)

    async def api_plant(self, request: web.Request) -> web.Response:
        assert self.catalog is not None
        pid = request.match_info["pid"]
        caps = await self._catalog(self.catalog.plant, pid)
        if not caps:
            return web.json_response({"ok": False, "error": "no captures of this plant"}, status=404)
        return web.json_response({"plant_id": pid, "captures": [c.capture_id for c in caps],
                                  "traits": self._plant_series(caps)}, dumps=_dumps)

    async def control_capture(self, request: web.Request) -> web.Response:
        refused = self._control_allowed(request)
        if refused is not None:
            return refused
        try:
            req = await request.json()
        except ValueError:
            return web.json_response({"ok": False, "error": "body must be JSON"}, status=400)
        plant = req.get("plant_id") if isinstance(req, dict) else None
        if not isinstance(plant, str) or not plant:
            return web.json_response({"ok": False, "error": "capture needs a non-empty 'plant_id'"}, status=400)
        d = self._daemon
        assert d is not None and self._daemon_loop is not None
        # the reply of a capture request comes when it is done: queue it and answer now
        asyncio.run_coroutine_threadsafe(d._dispatch({"cmd": "capture", "plant_id": plant}),  # noqa: SLF001
                                         self._daemon_loop)
        return web.json_response({"ok": True, "queued": plant}, status=202)

    async def control_cancel(self, request: web.Request) -> web.Response:
        refused = self._control_allowed(request)
        if refused is not None:
            return refused
        d = self._daemon
        assert d is not None and self._daemon_loop is not None
        cancel = getattr(d, "cancel_current", None)
        if cancel is None:
            return web.json_response({"ok": False, "error": "this daemon cannot cancel a single capture"}, status=501)
        self._daemon_loop.call_soon_threadsafe(cancel, "cancelled on the web page")
        return web.json_response({"ok": True}, status=202)


def _quantile(vals, q: float) -> float:
    s = sorted(v for v in vals if math.isfinite(v))
    if not s:
        return float("nan")
    k = (len(s) - 1) * q
    lo, hi = math.floor(k), math.ceil(k)
    return s[lo] + (s[hi] - s[lo]) * (k - lo)


def _round(v: Any) -> Any:
    if isinstance(v, float):
        if not math.isfinite(v):
            return ""
        return f"{v:.4g}"
    return v


def _dumps(obj: Any) -> str:
    return json.dumps(obj, default=str, allow_nan=False) if _all_finite(obj) else json.dumps(_clean(obj), default=str)


def _all_finite(o: Any) -> bool:
    if isinstance(o, float):
        return math.isfinite(o)
    if isinstance(o, dict):
        return all(_all_finite(v) for v in o.values())
    if isinstance(o, (list, tuple)):
        return all(_all_finite(v) for v in o)
    return True


def _clean(o: Any) -> Any:
    if isinstance(o, float):
        return o if math.isfinite(o) else None
    if isinstance(o, dict):
        return {k: _clean(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_clean(v) for v in o]
    return o
