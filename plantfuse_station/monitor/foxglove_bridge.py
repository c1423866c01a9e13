"""Live view for engineers: a Foxglove WebSocket server (``foxglove-sdk``) fed by the recorder tap.

Topics (Foxglove schemas, open in Foxglove's Image, 3D, Raw Messages and Log panels):

``/live/line``           foxglove.RawImage (mono16): the latest pushbroom line, pixels x bands, decimated
``/live/waterfall``      foxglove.RawImage (mono16): the last ``waterfall_lines`` lines, band-averaged
``/live/depth``          foxglove.RawImage (32FC1, mm): the latest depth frame
``/live/stage``          foxglove.PoseInFrame: the platform in the station frame (metres)
``/live/lights``         JSON ``{"name", "on"}``: every lamp switch
``/live/events``         JSON: every capture event (started, scan_start, outcome, ...)
``/live/log``            foxglove.Log: the same events as log lines
``/live/cloud``          foxglove.PointCloud: the fused point cloud after processing (decimated)

Bandwidth is bounded: the line, waterfall, depth and pose are sent at the rates of the
``foxglove:`` section, decimated; lamp switches and events (a handful per capture) always. The
daemon's loop only appends references to a bounded deque (oldest dropped); the encoding and
sending run on the bridge's thread and the SDK's own, and every client has a bounded backlog
(``client_backlog``, oldest dropped): a slow or stalled client never slows the recorder.
"""

from __future__ import annotations

import collections
import json
import logging
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from plantfuse_station.messages import CaptureRecord
from plantfuse_station.recordings import messages, schemas
from plantfuse_station.recordings.messages import json_schema_of
from plantfuse_station.monitor_config import FoxgloveConfig
from plantfuse_station.operation.observer import DaemonObserver

if TYPE_CHECKING:  # pragma: no cover
    from plantfuse_station.operation.daemon import Daemon

log = logging.getLogger(__name__)

# the live lamp and event channels carry the same schemas as the capture file's /lights and /capture/events
JSON_SCHEMA_LIGHTS = json_schema_of(messages.LampState)
JSON_SCHEMA_EVENT = json_schema_of(messages.CaptureEvent)


class _Rate:
    def __init__(self, hz: float) -> None:
        self.period = 1.0 / hz
        self.next = 0.0

    def due(self, now: float) -> bool:
        if now >= self.next:
            self.next = max(self.next + self.period, now)
            return True
        return False


class FoxgloveBridge(DaemonObserver):
    wants_records = True

    def __init__(self, cfg: FoxgloveConfig) -> None:
        self.cfg = cfg
        self.port: int | None = None
        self.counts: collections.Counter[str] = collections.Counter()  # messages sent per topic
        self.dropped = 0  # hand-over queue overflows (oldest dropped)
        self._q: collections.deque[tuple] = collections.deque(maxlen=cfg.queue_messages)
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._server: Any = None
        self._ch: dict[str, Any] = {}
        self._line_rate = _Rate(cfg.line_rate_hz)
        self._pose_rate = _Rate(cfg.pose_rate_hz)
        self._depth_rate = _Rate(cfg.depth_rate_hz)
        self._wf_rate = _Rate(cfg.waterfall_rate_hz)
        self._waterfall: collections.deque[np.ndarray] = collections.deque(
            maxlen=cfg.waterfall_lines
        )

    # ------------------------------------------------------------------ observer (daemon loop)
    async def start(self, daemon: Daemon | None = None) -> None:
        self.start_server()

    def start_server(self) -> None:
        import foxglove
        from foxglove.channels import (
            LogChannel,
            PointCloudChannel,
            PoseInFrameChannel,
            RawImageChannel,
        )

        self._ctx = foxglove.Context()
        self._server = foxglove.start_server(
            name="plantfuse-station",
            host=self.cfg.host,
            port=self.cfg.port,
            context=self._ctx,
            message_backlog_size=self.cfg.client_backlog,
        )
        self.port = self._server.port
        c = self._ctx
        self._ch = {
            "line": RawImageChannel("/live/line", context=c),
            "waterfall": RawImageChannel("/live/waterfall", context=c),
            "depth": RawImageChannel("/live/depth", context=c),
            "stage": PoseInFrameChannel("/live/stage", context=c),
            "lights": foxglove.Channel("/live/lights", schema=JSON_SCHEMA_LIGHTS, context=c),
            "events": foxglove.Channel("/live/events", schema=JSON_SCHEMA_EVENT, context=c),
            "log": LogChannel("/live/log", context=c),
            "cloud": PointCloudChannel("/live/cloud", context=c),
        }
        self._thread = threading.Thread(target=self._run, name="foxglove-bridge", daemon=True)
        self._thread.start()
        log.info("Foxglove live stream on ws://%s:%s", self.cfg.host, self.port)

    async def stop(self) -> None:
        self.stop_server()

    def stop_server(self) -> None:
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(10.0)
        if self._server is not None:
            self._server.stop()
            self._server = None

    def on_record(self, item: tuple) -> None:
        """Cheap filter on the daemon's loop: rate-limited topics are dropped here already."""
        kind, topic = item[0], item[1]
        now = time.monotonic()
        if kind == "image" and topic == schemas.TOPIC_LINE:
            want_line = self._line_rate.due(now)
            self._put(("line", item[2], item[4], want_line))  # every line feeds the waterfall
        elif kind == "image" and topic == schemas.TOPIC_DEPTH:
            if self._depth_rate.due(now):
                self._put(("depth", item[2], item[4]))
        elif kind == "proto" and topic in (schemas.TOPIC_STAGE, schemas.TOPIC_HOLDER):
            if self._pose_rate.due(now):
                self._put(("pose", item[2]))
        elif kind == "json" and topic == schemas.TOPIC_LIGHTS:
            self._put(("lights", item[2], item[3]))
        elif kind == "json" and topic == schemas.TOPIC_EVENTS:
            self._put(("event", item[2], item[3]))

    def on_processing_done(self, record: dict[str, Any]) -> None:
        rec = CaptureRecord.model_validate(record)
        if rec.products_dir:
            self._put(("cloud", rec.products_dir))

    def _put(self, msg: tuple) -> None:
        if len(self._q) == self._q.maxlen:
            self.dropped += 1
        self._q.append(msg)
        self._wake.set()

    # ------------------------------------------------------------------ bridge thread
    def _run(self) -> None:
        while not self._stop.is_set():
            self._wake.wait(0.5)
            self._wake.clear()
            while self._q:
                try:
                    msg = self._q.popleft()
                except IndexError:
                    break
                try:
                    self._send(msg)
                except Exception:  # noqa: BLE001 - the live view never takes the daemon down
                    log.exception("foxglove bridge: cannot send %s", msg[0])

    def _send(self, msg: tuple) -> None:
        from foxglove.messages import Log, LogLevel, Pose, PoseInFrame, Quaternion, Vector3

        kind = msg[0]
        if kind == "line":
            _, data, ts, want = msg
            d = self.cfg.line_decimation
            small = np.ascontiguousarray(data[::d, ::d], dtype=np.uint16)  # (pixels, bands)
            self._waterfall.append(small.mean(axis=1).astype(np.uint16))
            if want:
                self._image("line", small, "mono16", ts, "line_camera")
            if self._wf_rate.due(time.monotonic()) and self._waterfall:
                wf = np.stack(list(self._waterfall))[::-1]  # newest row on top
                self._image("waterfall", np.ascontiguousarray(wf), "mono16", ts, "line_camera")
        elif kind == "depth":
            _, depth, ts = msg
            self._image(
                "depth", np.ascontiguousarray(depth, dtype=np.float32), "32FC1", ts, "depth"
            )
        elif kind == "pose":
            ft = msg[1]
            t, r = ft.translation, ft.rotation
            self._ch["stage"].log(
                PoseInFrame(
                    timestamp=_ts(_stamp_ns(ft.timestamp)),
                    frame_id=ft.parent_frame_id,
                    pose=Pose(
                        position=Vector3(x=t.x, y=t.y, z=t.z),
                        orientation=Quaternion(x=r.x, y=r.y, z=r.z, w=r.w),
                    ),
                )
            )
            self.counts["stage"] += 1
        elif kind == "lights":
            _, obj, ts = msg
            messages.LampState.model_validate(
                obj
            )  # what the channel's schema promises (else logged)
            self._ch["lights"].log(json.dumps(obj, default=str).encode(), log_time=int(ts))
            self.counts["lights"] += 1
        elif kind == "event":
            _, obj, ts = msg
            event = messages.CaptureEvent.model_validate(obj)
            self._ch["events"].log(json.dumps(obj, default=str).encode(), log_time=int(ts))
            fields = {
                k: v
                for k, v in event.model_dump(exclude_none=True).items()
                if k not in ("event", "time_ns")
            }
            self._ch["log"].log(
                Log(
                    timestamp=_ts(int(ts)),
                    level=LogLevel.Info,
                    name="capture",
                    message=f"{event.event} {json.dumps(fields, default=str)}",
                )
            )
            self.counts["events"] += 1
        elif kind == "cloud":
            self._cloud(Path(msg[1]))

    def _image(self, key: str, arr: np.ndarray, encoding: str, ts: int, frame: str) -> None:
        from foxglove.messages import RawImage

        h, w = arr.shape[:2]
        self._ch[key].log(
            RawImage(
                timestamp=_ts(int(ts)),
                frame_id=frame,
                width=w,
                height=h,
                encoding=encoding,
                step=w * arr.dtype.itemsize,
                data=arr.tobytes(),
            )
        )
        self.counts[key] += 1

    def _cloud(self, products_dir: Path) -> None:
        """The first PLY of the products, x/y/z (mm -> m) and its colours, decimated to ``cloud_max_points``."""
        from foxglove.messages import (
            PackedElementField,
            PackedElementFieldNumericType,
            PointCloud,
            Pose,
        )
        from plyfile import PlyData

        plys = sorted(products_dir.glob("*.ply")) if products_dir.is_dir() else []
        if not plys:
            return
        v = PlyData.read(str(plys[0]))["vertex"].data
        n = len(v)
        step = max(1, int(np.ceil(n / self.cfg.cloud_max_points)))
        v = v[::step]
        names = v.dtype.names or ()
        pts = np.zeros(
            len(v),
            dtype=[
                ("x", "<f4"),
                ("y", "<f4"),
                ("z", "<f4"),
                ("red", "u1"),
                ("green", "u1"),
                ("blue", "u1"),
                ("alpha", "u1"),
            ],
        )
        for c in "xyz":
            pts[c] = np.asarray(v[c], np.float64) / 1000.0
        for c in ("red", "green", "blue"):
            pts[c] = v[c] if c in names else 200
        pts["alpha"] = 255
        F = PackedElementFieldNumericType
        fields = [
            PackedElementField(name="x", offset=0, type=F.Float32),
            PackedElementField(name="y", offset=4, type=F.Float32),
            PackedElementField(name="z", offset=8, type=F.Float32),
            PackedElementField(name="red", offset=12, type=F.Uint8),
            PackedElementField(name="green", offset=13, type=F.Uint8),
            PackedElementField(name="blue", offset=14, type=F.Uint8),
            PackedElementField(name="alpha", offset=15, type=F.Uint8),
        ]
        self._ch["cloud"].log(
            PointCloud(
                timestamp=_ts(time.time_ns()),
                frame_id="station",
                pose=Pose(),
                point_stride=16,
                fields=fields,
                data=pts.tobytes(),
            )
        )
        self.counts["cloud"] += 1


def _ts(ns: int):
    from foxglove.messages import Timestamp

    return Timestamp(sec=ns // 1_000_000_000, nsec=ns % 1_000_000_000)


def _stamp_ns(ts: Any) -> int:
    return int(ts.seconds) * 1_000_000_000 + int(ts.nanos)
