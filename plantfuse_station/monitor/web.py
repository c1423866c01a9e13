"""The status web page: an aiohttp server on its own thread and event loop.

Pages (server-rendered HTML from the Jinja2 templates in ``monitor/templates``, see
:mod:`plantfuse_station.monitor.pages`; one small inline script on the status page refreshes the
live figures from the JSON API; no build chain):

- ``/``: station state, the running capture's phase and progress, the lamps (on/off), next slots,
  device health with controller flags in words, free disk and how many captures still fit (the
  count of ``plantfuse status``), warnings; a "simulated time" marker on a simulated clock;
- ``/captures``: the last captures with thumbnail, outcome, duration, warnings;
- ``/captures/{id}``: every picture, the traits table, the spectra, downloads (MCAP, PLY, ENVI,
  glTF), and a 3-D view of the plant model (raw WebGL, ``/static/model_view.js``) coloured by
  RGB, NDVI or a band; ``/api/captures/{id}/model`` describes the model and
  ``/api/captures/{id}/model/values?field=ndvi|band=K`` gives one value per model vertex
  (float32; :mod:`plantfuse_station.monitor.model_api`);
- ``/plants`` and ``/plants/{id}``: a plant's traits over time (plots) and ``traits.csv``;
- ``/api/...``: the same as JSON (``/api/status`` a :class:`~plantfuse_station.messages.PageStatus`);
  ``/api/schema``: the JSON Schema of every message model (control requests and replies, status,
  progress, products, and the capture MCAP's JSON channels), one document keyed by model name;
  ``/files/<path>``: files under the output folder only.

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
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal
from urllib.parse import quote

from aiohttp import web
from markupsafe import Markup

from drivers.base import Light
from plantfuse_station import messages as msg
from plantfuse_station.acquisition.capacity import disk_capacity, existing_parent
from plantfuse_station.monitor.catalog import Catalog, CaptureInfo, UnsafePath, safe_path
from plantfuse_station.monitor_config import WebConfig, is_loopback
from plantfuse_station.operation.observer import DaemonObserver
from plantfuse_station.monitor.health_words import explain_health
from plantfuse_station.monitor import model_api
from plantfuse_station.monitor.pages import render
from plantfuse_station.monitor.svg import band_chart, line_chart
from plantfuse_station.recordings import messages as mcap_messages
from plantfuse_station.recordings.schemas import TOPIC_LIGHTS

if TYPE_CHECKING:  # pragma: no cover
    from plantfuse_station.operation.daemon import Daemon

log = logging.getLogger(__name__)

COOKIE = "plantfuse_token"

TRAIT_PLOTS = [  # key, title, axis label, note (reference), smallest y span shown
    (
        "leaf_area_cm2",
        "Leaf area",
        "leaf area (cm²)",
        "sum of the leaves' surface areas (depth grid triangulated "
        "inside each leaf; processing/traits.py)",
        1.0,
    ),
    (
        "inclination_deg",
        "Leaf inclination",
        "inclination (deg)",
        "area-weighted mean of the leaves' plane normals against vertical",
        1.0,
    ),
    ("ndvi", "NDVI", "NDVI (1)", "(R800 − R670)/(R800 + R670); Rouse et al. 1974", 0.02),
    ("pri", "PRI", "PRI (1)", "(R531 − R570)/(R531 + R570); Gamon et al. 1992", 0.01),
    (
        "ci_red_edge",
        "Chlorophyll index red-edge",
        "CI red-edge (1)",
        "R800/R710 − 1; Gitelson et al. 2003",
        0.05,
    ),
    (
        "rep_nm",
        "Red-edge position",
        "REP (nm)",
        "linear four-point method; Guyot & Baret 1988",
        1.0,
    ),
]


class WebRefused(ValueError):
    """The web section asks for something unsafe (non-loopback without a token, ...)."""


def check_web_config(web_cfg: WebConfig) -> None:
    """Refuse at start what must not run: a network bind without a token, one token for both."""
    if not is_loopback(web_cfg.host) and not web_cfg.token:
        raise WebRefused(
            f"web.host {web_cfg.host!r} is not loopback: refusing to serve the station on the network "
            f"without web.token (set a token of 16+ characters, or bind 127.0.0.1)"
        )
    if (
        web_cfg.control_token
        and web_cfg.token
        and hmac.compare_digest(web_cfg.control_token, web_cfg.token)
    ):
        raise WebRefused(
            "web.control_token must differ from web.token (control is a separate right)"
        )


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


class WebServer(DaemonObserver):
    """The page as a daemon observer; ``start`` binds (``port`` 0: any free one, see ``.port``)."""

    wants_records = True  # the lamp switchings a capture records, for the lamp card

    def __init__(
        self, cfg: WebConfig, out_dir: Path | None = None, station_cfg: Any = None
    ) -> None:
        check_web_config(cfg)
        self.cfg = cfg
        self.out_dir = out_dir
        self.station_cfg = station_cfg
        self.port: int | None = None
        self.catalog: Catalog | None = None
        self._status = msg.DaemonStatus()
        self._progress: msg.ProgressEvent | None = None
        self._health: dict[str, dict[str, Any]] = {}
        self._daemon: Daemon | None = None
        self._daemon_loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._runner: web.AppRunner | None = None
        self._health_task: asyncio.Task | None = None
        self._lamps: dict[str, msg.LampCard] = {}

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
        ready = threading.Event()
        err: list[BaseException] = []
        self._thread = threading.Thread(
            target=self._thread_main, args=(ready, err), name="web", daemon=True
        )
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

    def on_status(self, status: dict[str, Any] | msg.DaemonStatus) -> None:
        st = (
            status
            if isinstance(status, msg.DaemonStatus)
            else msg.DaemonStatus.model_validate(status)
        )
        self._status = st
        if st.current is None:
            self._progress = None

    def on_progress(self, plant_id: str, phase: str, fraction: float, detail: str) -> None:
        self._progress = msg.ProgressEvent(
            plant_id=plant_id,
            phase=phase,
            fraction=min(max(round(float(fraction), 4), 0.0), 1.0),
            detail=detail,
            wall_ns=time.time_ns(),
        )

    def on_record(self, item: tuple) -> None:
        """A lamp switched during a capture (``("json", "/lights", payload, time_ns)``, a
        :class:`~plantfuse_station.recordings.messages.LampState`)."""
        if item[0] == "json" and item[1] == TOPIC_LIGHTS and isinstance(item[2], dict):
            try:
                lamp = mcap_messages.LampState.model_validate(item[2])
            except ValueError:
                log.warning("lamp record that is not a LampState: %r", item[2])
                return
            self._set_lamp(lamp.name, lamp.on, "as the capture recorded it")

    def _set_lamp(self, name: str, on: bool | None, source: str) -> None:
        state: Literal["on", "off", "unknown"] = (
            "unknown" if on is None else ("on" if on else "off")
        )
        self._lamps = {
            **self._lamps,
            name: msg.LampCard(on=on, state=state, source=source, wall_ns=time.time_ns()),
        }

    async def _poll_health(self) -> None:
        """Device health and lamp states every 30 s while no capture holds the hardware (never
        during one: then the lamps come from the capture's own records)."""
        assert self._daemon is not None
        while True:
            d = self._daemon
            if d.station is not None and not d.lock.locked():
                out: dict[str, dict[str, Any]] = {}
                for name, dev in d.station.devices().items():
                    try:
                        h = await asyncio.wait_for(dev.health(), 5.0)
                        out[name] = {
                            "ok": bool(h.ok),
                            "detail": h.detail,
                            "values": _plain(h.values),
                        }
                    except Exception as e:  # noqa: BLE001
                        out[name] = {"ok": False, "detail": f"{type(e).__name__}: {e}"}
                    if isinstance(dev, Light):
                        try:
                            self._set_lamp(
                                name,
                                await asyncio.wait_for(dev.is_on(), 5.0),
                                "read from the relay",
                            )
                        except Exception:  # noqa: BLE001
                            self._set_lamp(name, None, "the relay did not answer")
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
        r.add_get("/api/schema", self.api_schema)
        r.add_get("/api/captures", self.api_captures)
        r.add_get("/api/captures/{cid}", self.api_capture)
        r.add_get("/api/captures/{cid}/model", self.api_model)
        r.add_get("/api/captures/{cid}/model/values", self.api_model_values)
        r.add_get("/static/model_view.js", self.static_model_view)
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
                return web.Response(
                    status=401,
                    text="401: this station needs its token (open the page with ?token=...)",
                    content_type="text/plain",
                )
            resp = await handler(request)
            if request.query.get("token") and COOKIE not in request.cookies:
                resp.set_cookie(COOKIE, tok, httponly=True, samesite="Strict")
            return resp
        return await handler(request)

    def _control_allowed(self, request: web.Request) -> web.Response | None:
        ct = self.cfg.control_token
        if not ct:
            return web.json_response(
                {"ok": False, "error": "read-only station: no web.control_token configured"},
                status=403,
            )
        h = request.headers.get("X-Control-Token", "")
        if not hmac.compare_digest(h.encode(), ct.encode()):
            return web.json_response(
                {"ok": False, "error": "control token required (X-Control-Token)"}, status=403
            )
        if self._daemon is None or self._daemon_loop is None:
            return web.json_response(
                {"ok": False, "error": "no daemon behind this page"}, status=503
            )
        return None

    # ------------------------------------------------------------------ data
    def disk(self) -> msg.DiskInfo:
        """Free disk and the captures that still fit, counted as ``plantfuse status`` counts them."""
        assert self.out_dir is not None
        if self.station_cfg is None:
            try:
                u = shutil.disk_usage(existing_parent(self.out_dir))
            except OSError:
                return msg.DiskInfo()
            return msg.DiskInfo(free_gb=round(u.free / 1e9, 2), total_gb=round(u.total / 1e9, 2))
        process = bool(getattr(self._daemon, "process", True))
        try:
            return msg.DiskInfo.model_validate(
                disk_capacity(self.station_cfg, self.out_dir, process=process).to_dict()
            )
        except OSError:
            return msg.DiskInfo()

    def _devices(self) -> dict[str, msg.DeviceHealth]:
        out = {}
        for name, h in self._health.items():
            words = explain_health(bool(h.get("ok")), str(h.get("detail") or ""), h.get("values"))
            out[name] = msg.DeviceHealth(
                ok=bool(h.get("ok")),
                detail=str(h.get("detail") or ""),
                values=_plain(h.get("values") or {}),
                level=words.level,
                summary=words.summary,
                explained=list(words.explained),
            )
        return out

    def status_doc(self) -> msg.PageStatus:
        """The daemon's last status with the page's figures: progress, disk, devices, lamps, warnings."""
        st = self._status
        disk = self.disk()
        devices = self._devices()
        warnings: list[str] = []
        fit = disk.captures_fit
        if fit is not None and fit < 3:
            warnings.append(f"disk: only {fit} more capture(s) fit")
        for name, h in devices.items():
            if not h.ok:
                warnings.append(f"{name}: {h.detail or 'not healthy'}")
            elif h.level == "warning":
                warnings.append(f"{name}: {'; '.join(h.explained)}")
        for rec in st.last[-3:]:
            if rec.outcome not in ("completed", ""):
                warnings.append(f"capture {rec.capture_id}: {rec.outcome} {rec.reason}".strip())
        for s in st.skipped[-3:]:
            warnings.append(f"slot {s.entry} for {s.plant_id} skipped: {s.reason}")
        return msg.PageStatus(
            **dict(st),
            progress=self._progress if st.current else None,
            disk=disk,
            devices=devices,
            lamps=dict(self._lamps),
            warnings=warnings,
        )

    async def _catalog(self, fn, *args):
        return await asyncio.to_thread(fn, *args)

    # ------------------------------------------------------------------ html
    def _page(self, template: str, title: str, **context: Any) -> web.Response:
        html = render(
            template,
            title=title,
            station_id=self._status.station_id,
            simulated_time=self._status.simulated_time,
            **context,
        )
        return web.Response(text=html, content_type="text/html")

    # ------------------------------------------------------------------ pages
    async def page_status(self, request: web.Request) -> web.Response:
        s = self.status_doc()
        p, cur = s.progress, s.current
        return self._page(
            "status.html",
            "status",
            s=s,
            p=p,
            cur=cur,
            running=bool(p and cur),
            next=s.next[:5],
            devices=s.devices,
            lamps=s.lamps,
            d=s.disk,
            last=list(reversed(s.last[-5:])),
            refresh_ms=int(self.cfg.refresh_s * 1000),
        )

    async def page_captures(self, request: web.Request) -> web.Response:
        assert self.catalog is not None
        caps = await self._catalog(self.catalog.captures, self.cfg.captures_listed)
        rows = [
            {
                "capture_id": c.capture_id,
                "plant_id": c.plant_id,
                "thumbnail": c.thumbnail,
                "started_utc": c.started_utc,
                "outcome": c.outcome,
                "duration_s": c.duration_s,
                "n_warnings": len(c.warnings)
                + sum(len(v) for v in c.processing_warnings.values())
                + len(c.processing_errors),
            }
            for c in caps
        ]
        return self._page("captures.html", "captures", caps=rows)

    async def page_capture(self, request: web.Request) -> web.Response:
        assert self.catalog is not None
        c = await self._catalog(self.catalog.capture, request.match_info["cid"])
        if c is None:
            raise web.HTTPNotFound(text="no such capture")
        warnings = [
            *([f"partial: {c.partial}; no plant totals"] if c.partial else []),
            *c.warnings,
            *c.safe_errors,
            *(f"{k}: {v}" for k, v in c.processing_errors.items()),
            *(f"{k}: {w}" for k, ws in c.processing_warnings.items() for w in ws),
        ]
        q = c.quantity or "?"
        spectra = ""
        if c.leaf_spectra and c.wavelengths_nm:
            cols = list(zip(*c.leaf_spectra))
            med = [statistics.median(v) for v in cols]
            q1 = [_quantile(v, 0.25) for v in cols]
            q3 = [_quantile(v, 0.75) for v in cols]
            spectra = band_chart(
                c.wavelengths_nm,
                med,
                q1,
                q3,
                y_label=f"{q}",
                title="Leaf spectra: median and interquartile range",
                note=f"n = {len(c.leaf_spectra)} leaves (mask: leaf points of the traits stage); "
                f"each leaf's mean spectrum",
            )
        model = await asyncio.to_thread(self._model_info, c)
        return self._page(
            "capture.html",
            c.capture_id,
            c=c,
            model=model,
            warnings=warnings,
            quantity=q,
            spectra=Markup(spectra),
            duration=f"{c.duration_s:.1f} s" if c.duration_s else "?",
        )

    async def page_plants(self, request: web.Request) -> web.Response:
        assert self.catalog is not None
        plants = await self._catalog(self.catalog.plants)
        return self._page("plants.html", "plants", plants=sorted(plants.items()))

    def _plant_series(self, caps: list[CaptureInfo]) -> list[dict[str, Any]]:
        out = []
        for c in caps:
            t = c.plant_traits()
            if not t:
                continue
            out.append(
                {
                    "capture_id": c.capture_id,
                    "plant_id": c.plant_id,
                    "time_utc": c.started_utc,
                    "time_ns": c.started_ns,
                    "quantity": c.quantity,
                    **t,
                }
            )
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
                charts.append(
                    Markup(
                        line_chart(
                            x,
                            {title: [r.get(key, float("nan")) for r in rows]},
                            x_labels=labels,
                            y_label=ylab,
                            title=title,
                            note=note,
                            css_id=f"chart-{key}",
                            min_span=span,
                        )
                    )
                )
        return self._page(
            "plant.html",
            f"plant {pid}",
            pid=pid,
            caps=caps,
            n_traits=len(rows),
            charts=charts,
            not_reflectance=any(r["quantity"] != "reflectance" for r in rows),
        )

    async def plant_csv(self, request: web.Request) -> web.Response:
        assert self.catalog is not None
        pid = request.match_info["pid"]
        rows = self._plant_series(await self._catalog(self.catalog.plant, pid))
        buf = io.StringIO()
        cols = [
            "capture_id",
            "plant_id",
            "time_utc",
            "leaf_count",
            "leaf_area_cm2",
            "inclination_deg",
            "ndvi",
            "pri",
            "ci_red_edge",
            "rep_nm",
            "quantity",
        ]
        w = csv.DictWriter(buf, fieldnames=cols, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: _round(r.get(k)) for k in cols})
        return web.Response(
            text=buf.getvalue(),
            content_type="text/csv",
            headers={"Content-Disposition": f'attachment; filename="{quote(pid)}_traits.csv"'},
        )

    async def file(self, request: web.Request) -> web.StreamResponse:
        assert self.out_dir is not None
        try:
            p = await asyncio.to_thread(safe_path, self.out_dir, request.match_info["path"])
        except UnsafePath as e:
            return web.json_response({"ok": False, "error": str(e)}, status=404)
        return web.FileResponse(p)

    def _model_dir(self, c: CaptureInfo) -> Path:
        assert self.out_dir is not None
        if not c.products:
            raise model_api.ModelNotFound(f"capture {c.capture_id} has no products")
        return safe_path(self.out_dir, f"{c.products}/{model_api.GLB_NAME}").parent

    def _model_info(self, c: CaptureInfo) -> dict[str, Any] | None:
        """The capture's plant model for the page (None: there is none)."""
        try:
            return model_api.model_info(self._model_dir(c))
        except (model_api.ModelNotFound, UnsafePath):
            return None

    async def static_model_view(self, request: web.Request) -> web.Response:
        js = (Path(__file__).parent / "templates" / "model_view.js").read_text()
        return web.Response(text=js, content_type="application/javascript")

    async def api_model(self, request: web.Request) -> web.Response:
        assert self.catalog is not None
        c = await self._catalog(self.catalog.capture, request.match_info["cid"])
        if c is None:
            return web.json_response({"ok": False, "error": "no such capture"}, status=404)
        info = await asyncio.to_thread(self._model_info, c)
        if info is None:
            return web.json_response({"ok": False, "error": "no plant model"}, status=404)
        rel = f"{c.products}/"
        info = {
            **info,
            "glb": "/files/" + quote(rel + info["glb"]),
            "ply": "/files/" + quote(rel + info["ply"]),
        }
        return web.json_response(info, dumps=_dumps)

    async def api_model_values(self, request: web.Request) -> web.Response:
        assert self.catalog is not None
        c = await self._catalog(self.catalog.capture, request.match_info["cid"])
        if c is None:
            return web.json_response({"ok": False, "error": "no such capture"}, status=404)
        q = request.query
        try:
            band = int(q["band"]) if "band" in q else None
        except ValueError:
            return web.json_response({"ok": False, "error": "band must be an integer"}, status=400)

        def read() -> bytes:
            return model_api.model_values(self._model_dir(c), q.get("field"), band)

        try:
            data = await asyncio.to_thread(read)
        except (model_api.ModelNotFound, UnsafePath) as e:
            return web.json_response({"ok": False, "error": str(e)}, status=404)
        except model_api.BadModelRequest as e:
            return web.json_response({"ok": False, "error": str(e)}, status=400)
        return web.Response(body=data, content_type="application/octet-stream")

    # ------------------------------------------------------------------ api
    async def api_status(self, request: web.Request) -> web.Response:
        return web.json_response(self.status_doc().to_wire(), dumps=_dumps)

    async def api_schema(self, request: web.Request) -> web.Response:
        return web.json_response(schema_document(), dumps=_dumps)

    async def api_captures(self, request: web.Request) -> web.Response:
        assert self.catalog is not None
        try:
            limit = min(
                int(request.query.get("limit", self.cfg.captures_listed)), self.cfg.captures_listed
            )
        except ValueError:
            return web.json_response({"ok": False, "error": "limit must be an integer"}, status=400)
        caps = await self._catalog(self.catalog.captures, limit)
        listed = msg.CaptureList([c.summary() for c in caps])
        return web.json_response(listed.model_dump(mode="json"), dumps=_dumps)

    async def api_capture(self, request: web.Request) -> web.Response:
        assert self.catalog is not None
        c = await self._catalog(self.catalog.capture, request.match_info["cid"])
        if c is None:
            return web.json_response({"ok": False, "error": "no such capture"}, status=404)
        return web.json_response(c.summary().to_wire(), dumps=_dumps)

    async def api_plant(self, request: web.Request) -> web.Response:
        assert self.catalog is not None
        pid = request.match_info["pid"]
        caps = await self._catalog(self.catalog.plant, pid)
        if not caps:
            return web.json_response(
                {"ok": False, "error": "no captures of this plant"}, status=404
            )
        return web.json_response(
            {
                "plant_id": pid,
                "captures": [c.capture_id for c in caps],
                "traits": self._plant_series(caps),
            },
            dumps=_dumps,
        )

    async def control_capture(self, request: web.Request) -> web.Response:
        refused = self._control_allowed(request)
        if refused is not None:
            return refused
        try:
            body = await request.json()
        except ValueError:
            return _error(400, "body must be JSON")
        if not isinstance(body, dict):
            return _error(
                400, f"body must be a JSON object with a 'plant_id', got {type(body).__name__}"
            )
        try:  # the page may ask for a plant (and a position), nothing else
            req = msg.CaptureRequest(cmd="capture", **body)
        except (ValueError, TypeError) as e:
            return _error(400, f"bad request: {msg.validation_text(e)}")
        # the reply of a capture request comes when it is done: queue it and answer now
        self._to_daemon(req)
        return web.json_response(msg.CaptureQueued(queued=req.plant_id).to_wire(), status=202)

    async def control_cancel(self, request: web.Request) -> web.Response:
        refused = self._control_allowed(request)
        if refused is not None:
            return refused
        self._to_daemon(msg.CancelRequest(cmd="cancel", reason="cancelled on the web page"))
        return web.json_response(msg.OkReply().to_wire(), status=202)

    def _to_daemon(self, req: msg.CaptureRequest | msg.CancelRequest) -> None:
        """Hand a control request to the daemon's loop (its reply goes to the log)."""
        d = self._daemon
        assert d is not None and self._daemon_loop is not None
        fut = asyncio.run_coroutine_threadsafe(d.handle_request(req), self._daemon_loop)

        def done(f: Any) -> None:
            try:
                reply = f.result()
            except Exception:  # noqa: BLE001
                log.exception("page control request %s failed", req.cmd)
                return
            if isinstance(reply, msg.ErrorReply):
                log.warning("page control request %s refused: %s", req.cmd, reply.error)

        fut.add_done_callback(done)


def schema_document() -> dict[str, Any]:
    """``/api/schema``: the JSON Schema of every message model, keyed by model name (those of
    :mod:`plantfuse_station.messages` and the capture MCAP's JSON channels)."""
    return msg.schema_document([*msg.MODELS, *mcap_messages.MODELS])


def _error(status: int, error: str) -> web.Response:
    return web.json_response(msg.ErrorReply(error=error).to_wire(), status=status)


def _plain(values: dict[str, Any]) -> dict[str, Any]:
    """Health values the JSON API can carry (numbers, text, lists of them)."""
    out: dict[str, Any] = {}
    for k, v in (values or {}).items():
        if isinstance(v, (str, int, float, bool)) or v is None:
            out[k] = v
        elif isinstance(v, (list, tuple)):
            out[k] = [x if isinstance(x, (str, int, float, bool)) else str(x) for x in v]
        else:
            out[k] = str(v)
    return out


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
    return (
        json.dumps(obj, default=str, allow_nan=False)
        if _all_finite(obj)
        else json.dumps(_clean(obj), default=str)
    )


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
