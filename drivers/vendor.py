"""Lazy wrappers over vendor SDKs: GenICam line cameras (harvesters), XIMEA snapshot cameras
(ximea API), Kinect V2 (pylibfreenect2) and Azure Kinect (pyk4a).

Constructing a wrapper imports nothing; :meth:`connect` imports the SDK and raises
:class:`drivers.errors.MissingDriverExtra` naming the pyproject extra when it is absent
(``genicam``, ``ximea``, ``kinect-v2``, ``kinect-azure``). Every SDK call runs on the device's
own worker thread with a timeout (:mod:`drivers.blocking`).

These wrappers follow the SDKs' documented Python APIs but have not been run against the
hardware in this repository (no devices on the build machines); what is tested here is the
lazy import, the pure conversions (:func:`demosaic_snapshot`, :func:`depth_mm_from_raw`,
:class:`DeviceClockMap`) and, for Azure Kinect, the capture path against a fake ``pyk4a``.
"""

from __future__ import annotations

import math
from typing import Any, AsyncIterator

import numpy as np
from numpy.typing import NDArray

from .base import (
    DEFAULT_TIMEOUT_S,
    DepthFrame,
    DepthSensor,
    LineFrame,
    LineScanCamera,
    SnapshotCamera,
    SnapshotFrame,
)
from .blocking import BlockingWorker, require_module
from .clock import now_ns
from .errors import DeviceDisconnected, DeviceFault
from .geometry import PinholeIntrinsics


# ------------------------------------------------------------------------------ pure helpers
def demosaic_snapshot(
    raw: NDArray, pattern: int, rows: int | None = None, cols: int | None = None
) -> NDArray:
    """(rows, cols, pattern^2) cube from a snapshot mosaic sensor image: band ``k = pattern *
    i + j`` is the filter at offset (i, j) of each ``pattern x pattern`` tile (e.g. 5x5 for
    the 25-band sensor of 001_...). Partial tiles at the right/bottom edges are dropped; the
    cube is cropped to ``rows`` x ``cols`` when given. Band order is the mosaic order: the
    vendor's calibration maps it to wavelengths."""
    raw = np.asarray(raw)
    if raw.ndim != 2:
        raise ValueError(f"mosaic image must be 2-D, got shape {raw.shape}")
    th, tw = raw.shape[0] // pattern, raw.shape[1] // pattern
    rows = th if rows is None else rows
    cols = tw if cols is None else cols
    if rows > th or cols > tw:
        raise ValueError(
            f"a {raw.shape[0]}x{raw.shape[1]} mosaic of {pattern}x{pattern} tiles gives at most "
            f"{th}x{tw} cube pixels, not {rows}x{cols}"
        )
    tiles = raw[: th * pattern, : tw * pattern].reshape(th, pattern, tw, pattern)
    return tiles.transpose(0, 2, 1, 3).reshape(th, tw, pattern * pattern)[:rows, :cols]


def depth_mm_from_raw(depth: NDArray, min_mm: float, max_mm: float) -> NDArray[np.float32]:
    """Sensor depth (mm, 0 = no return) as float32 with NaN where invalid or out of range."""
    d = np.asarray(depth, dtype=np.float32).copy()
    d[(d <= 0) | (d < min_mm) | (d > max_mm) | ~np.isfinite(d)] = np.nan
    return d


class DeviceClockMap:
    """Maps a device's free-running timestamp (ns since its power-up) to host UTC ns: the
    offset is fixed at the first frame and re-fixed whenever the mapped stamp would lie in
    the future (a frame cannot arrive before it was taken), so transport latency only ever
    shortens the offset. Clock drift (ppm) is not corrected."""

    def __init__(self) -> None:
        self.offset_ns: int | None = None

    def to_host(self, device_ns: int, host_arrival_ns: int) -> int:
        candidate = host_arrival_ns - device_ns
        if self.offset_ns is None or candidate < self.offset_ns:
            self.offset_ns = candidate
        return device_ns + self.offset_ns


# ------------------------------------------------------------------------------ GenICam line camera
class GenicamLineCamera(LineScanCamera):
    """A pushbroom camera on a GenTL producer (``cti_file``) through harvesters. The sensor
    image is (bands rows x pixels columns); each buffer is one line."""

    def __init__(self, name: str, cfg) -> None:  # cfg: GenicamLineCameraConfig
        super().__init__(name)
        self.cfg = cfg
        self.pixels = cfg.pixels
        self.wavelengths_nm = cfg.bands.wavelengths()
        self.max_dn = (1 << cfg.bit_depth) - 1
        self.frame_rate_hz = cfg.frame_rate_hz
        self.integration_ms = cfg.integration_ms
        self._worker = BlockingWorker(name)
        self._h: Any = None
        self._ia: Any = None
        self._clock = DeviceClockMap()
        self._dropped = 0
        self._last_id: int | None = None
        self._counter = 0

    async def connect(self, timeout: float = DEFAULT_TIMEOUT_S) -> None:
        hc = require_module(self.name, "harvesters.core", "genicam")

        def open_():
            h = hc.Harvester()
            h.add_file(self.cfg.cti_file)
            h.update()
            if not h.device_info_list:
                h.reset()
                raise DeviceDisconnected(
                    self.name, f"no GenICam device found through {self.cfg.cti_file}"
                )
            key = {"serial_number": self.cfg.serial_number} if self.cfg.serial_number else 0
            ia = h.create(key)
            nm = ia.remote_device.node_map
            width, height = int(nm.Width.value), int(nm.Height.value)
            if (width, height) != (self.pixels, len(self.wavelengths_nm)):
                ia.destroy()
                h.reset()
                raise DeviceFault(
                    self.name,
                    f"sensor delivers {width} x {height} (pixels x bands); the config "
                    f"says {self.pixels} x {len(self.wavelengths_nm)}",
                )
            return h, ia

        self._h, self._ia = await self._worker.call(open_, timeout, "opening the GenICam camera")
        await self.configure(self.frame_rate_hz, self.integration_ms)

    async def close(self) -> None:
        ia, h, self._ia, self._h = self._ia, self._h, None, None
        if ia is not None:

            def shut():
                try:
                    ia.stop()
                finally:
                    ia.destroy()
                    h.reset()

            try:
                await self._worker.call(shut, DEFAULT_TIMEOUT_S, "closing the GenICam camera")
            except Exception:  # noqa: BLE001 - closing never raises
                pass
        self._worker.shutdown()

    async def describe(self) -> dict[str, Any]:
        return {
            "model": "GenICam pushbroom camera",
            "cti_file": self.cfg.cti_file,
            "serial_number": self.cfg.serial_number,
            "pixels": self.pixels,
            "bands": len(self.wavelengths_nm),
            "wavelengths_nm": self.wavelengths_nm.tolist(),
            "bit_depth": self.cfg.bit_depth,
            "frame_rate_hz": self.frame_rate_hz,
            "integration_ms": self.integration_ms,
        }

    def _require(self) -> Any:
        if self._ia is None:
            raise DeviceDisconnected(self.name, "not connected")
        return self._ia

    async def configure(self, frame_rate_hz: float, integration_ms: float) -> None:
        if integration_ms > 1000.0 / frame_rate_hz:
            raise DeviceFault(
                self.name,
                f"integration {integration_ms} ms exceeds the frame period at {frame_rate_hz} Hz",
            )
        ia = self._require()

        def set_():
            nm = ia.remote_device.node_map
            nm.ExposureTime.value = float(integration_ms * 1000.0)  # SFNC: microseconds
            nm.AcquisitionFrameRate.value = float(frame_rate_hz)

        await self._worker.call(set_, DEFAULT_TIMEOUT_S, "configuring the GenICam camera")
        self.frame_rate_hz, self.integration_ms = frame_rate_hz, integration_ms

    async def start(self) -> None:
        ia = self._require()
        await self._worker.call(ia.start, DEFAULT_TIMEOUT_S, "starting acquisition")

    async def stop(self) -> None:
        if self._ia is not None:
            await self._worker.call(self._ia.stop, DEFAULT_TIMEOUT_S, "stopping acquisition")

    @property
    def dropped_lines(self) -> int:
        return self._dropped

    async def lines(self, timeout: float = 1.0) -> AsyncIterator[LineFrame]:
        ia = self._require()

        def fetch():
            with ia.fetch(timeout=timeout) as buf:
                comp = buf.payload.components[0]
                data = np.array(comp.data, dtype=np.uint16).reshape(comp.height, comp.width)
                return data.T.copy(), int(buf.timestamp_ns), getattr(buf, "frame_id", None)

        while True:
            data, dev_ns, frame_id = await self._worker.call(
                fetch, timeout + 0.5, "waiting for a line"
            )
            if frame_id is not None:
                if self._last_id is not None and frame_id > self._last_id + 1:
                    self._dropped += frame_id - self._last_id - 1
                self._last_id = frame_id
                index = int(frame_id)
            else:
                index = self._counter
            self._counter += 1
            sat = float((data >= self.max_dn).mean())
            yield LineFrame(
                index,
                self._clock.to_host(dev_ns, now_ns()),
                data,
                self.integration_ms,
                saturated_fraction=sat,
            )


# ------------------------------------------------------------------------------ XIMEA snapshot camera
class XimeaSnapshotCamera(SnapshotCamera):
    """A snapshot mosaic camera (e.g. an IMEC 5x5 sensor in a XIMEA housing) through the XIMEA
    Python API; the mosaic is unpacked with :func:`demosaic_snapshot`."""

    def __init__(self, name: str, cfg) -> None:  # cfg: XimeaSnapshotConfig
        super().__init__(name)
        self.cfg = cfg
        self.wavelengths_nm = cfg.bands.wavelengths()
        self.intrinsics = cfg.intrinsics.to_intrinsics()
        self.pattern = int(round(math.sqrt(len(self.wavelengths_nm))))
        if self.pattern * self.pattern != len(self.wavelengths_nm):
            raise ValueError(f"{name}: {len(self.wavelengths_nm)} bands is not a square mosaic")
        self._worker = BlockingWorker(name)
        self._cam: Any = None
        self._xiapi: Any = None
        self._seq = 0

    async def connect(self, timeout: float = DEFAULT_TIMEOUT_S) -> None:
        xiapi = require_module(self.name, "ximea.xiapi", "ximea")

        def open_():
            cam = xiapi.Camera()
            if self.cfg.serial_number:
                cam.open_device_by_SN(self.cfg.serial_number)
            else:
                cam.open_device()
            cam.set_imgdataformat("XI_RAW16")
            w, h = cam.get_width(), cam.get_height()
            if (
                h // self.pattern < self.intrinsics.height
                or w // self.pattern < self.intrinsics.width
            ):
                cam.close_device()
                raise DeviceFault(
                    self.name,
                    f"a {w}x{h} sensor with a {self.pattern}x{self.pattern} mosaic cannot "
                    f"give {self.intrinsics.width}x{self.intrinsics.height} cube pixels",
                )
            return cam

        self._cam = await self._worker.call(open_, timeout, "opening the XIMEA camera")
        self._xiapi = xiapi

    async def close(self) -> None:
        cam, self._cam = self._cam, None
        if cam is not None:
            try:
                await self._worker.call(
                    cam.close_device, DEFAULT_TIMEOUT_S, "closing the XIMEA camera"
                )
            except Exception:  # noqa: BLE001 - closing never raises
                pass
        self._worker.shutdown()

    async def describe(self) -> dict[str, Any]:
        return {
            "model": "XIMEA snapshot mosaic camera",
            "serial_number": self.cfg.serial_number,
            "bands": len(self.wavelengths_nm),
            "mosaic": self.pattern,
            "wavelengths_nm": self.wavelengths_nm.tolist(),
            "bit_depth": self.cfg.bit_depth,
        }

    async def capture(
        self, integration_ms: float, timeout: float = DEFAULT_TIMEOUT_S
    ) -> SnapshotFrame:
        cam = self._cam
        if cam is None:
            raise DeviceDisconnected(self.name, "not connected")
        xiapi = self._xiapi

        def shoot():
            cam.set_exposure(int(round(integration_ms * 1000)))  # microseconds
            img = xiapi.Image()
            cam.start_acquisition()
            try:
                cam.get_image(img, timeout=int(timeout * 1000))
                return np.array(img.get_image_data_numpy(), dtype=np.uint16)
            finally:
                cam.stop_acquisition()

        raw = await self._worker.call(
            shoot, timeout + integration_ms / 1000 + 1.0, "capturing a snapshot"
        )
        cube = demosaic_snapshot(raw, self.pattern, self.intrinsics.height, self.intrinsics.width)
        self._seq += 1
        return SnapshotFrame(
            np.ascontiguousarray(cube),
            self.wavelengths_nm,
            self.intrinsics,
            now_ns(),
            integration_ms,
            self._seq,
        )


# ------------------------------------------------------------------------------ Kinect V2
class KinectV2Sensor(DepthSensor):
    """Kinect V2 time-of-flight sensor (512 x 424 depth + IR amplitude) through pylibfreenect2,
    on its CPU depth pipeline (no OpenGL/OpenCL needed)."""

    modality = "tof"

    def __init__(self, name: str, cfg) -> None:  # cfg: KinectV2Config
        super().__init__(name)
        self.cfg = cfg
        self.intrinsics = cfg.intrinsics.to_intrinsics()
        self._worker = BlockingWorker(name)
        self._fn: Any = None
        self._dev: Any = None
        self._listener: Any = None
        self._seq = 0

    async def connect(self, timeout: float = DEFAULT_TIMEOUT_S) -> None:
        fn2 = require_module(self.name, "pylibfreenect2", "kinect-v2")

        def open_():
            fn = fn2.Freenect2()
            if fn.enumerateDevices() == 0:
                raise DeviceDisconnected(self.name, "no Kinect V2 found")
            serial = self.cfg.serial_number or fn.getDeviceSerialNumber(0)
            dev = fn.openDevice(serial, pipeline=fn2.CpuPacketPipeline())
            listener = fn2.SyncMultiFrameListener(fn2.FrameType.Ir | fn2.FrameType.Depth)
            dev.setIrAndDepthFrameListener(listener)
            dev.startStreams(rgb=False, depth=True)
            p = dev.getIrCameraParams()
            return (
                fn,
                dev,
                listener,
                PinholeIntrinsics(512, 424, float(p.fx), float(p.fy), float(p.cx), float(p.cy)),
            )

        self._fn, self._dev, self._listener, factory = await self._worker.call(
            open_, timeout, "opening the Kinect V2"
        )
        # the factory calibration replaces the nominal config values
        self.intrinsics = factory

    async def close(self) -> None:
        dev, self._dev = self._dev, None
        if dev is not None:

            def shut():
                dev.stop()
                dev.close()

            try:
                await self._worker.call(shut, DEFAULT_TIMEOUT_S, "closing the Kinect V2")
            except Exception:  # noqa: BLE001 - closing never raises
                pass
        self._worker.shutdown()

    async def describe(self) -> dict[str, Any]:
        i = self.intrinsics
        return {
            "model": "Kinect V2 (libfreenect2)",
            "modality": "tof",
            "serial_number": self.cfg.serial_number,
            "intrinsics": {
                "width": i.width,
                "height": i.height,
                "fx": i.fx,
                "fy": i.fy,
                "cx": i.cx,
                "cy": i.cy,
            },
        }

    async def capture(self, timeout: float = DEFAULT_TIMEOUT_S) -> DepthFrame:
        listener = self._listener
        if self._dev is None:
            raise DeviceDisconnected(self.name, "not connected")

        def grab():
            frames = listener.waitForNewFrame()
            try:
                depth = np.array(frames["depth"].asarray(np.float32), copy=True)
                ir = np.array(frames["ir"].asarray(np.float32), copy=True)
            finally:
                listener.release(frames)
            return depth, ir

        depth, ir = await self._worker.call(grab, timeout, "waiting for a depth frame")
        self._seq += 1
        return DepthFrame(
            depth_mm_from_raw(depth, self.cfg.min_range_mm, self.cfg.max_range_mm),
            self.intrinsics,
            now_ns(),
            self._seq,
            amplitude=ir,
        )


# ------------------------------------------------------------------------------ Azure Kinect
_AZURE_COLOR = {
    720: "RES_720P",
    1080: "RES_1080P",
    1440: "RES_1440P",
    1536: "RES_1536P",
    2160: "RES_2160P",
    3072: "RES_3072P",
}
_AZURE_FPS = {5: "FPS_5", 15: "FPS_15", 30: "FPS_30"}


class AzureKinectSensor(DepthSensor):
    """Azure Kinect as an RGB-D sensor through pyk4a: colour plus depth transformed into the
    colour camera, with the colour camera's factory intrinsics."""

    modality = "rgbd"

    def __init__(self, name: str, cfg) -> None:  # cfg: AzureKinectConfig
        super().__init__(name)
        self.cfg = cfg
        self.intrinsics = cfg.intrinsics.to_intrinsics()
        self._worker = BlockingWorker(name)
        self._k4a: Any = None
        self._clock = DeviceClockMap()
        self._seq = 0

    async def connect(self, timeout: float = DEFAULT_TIMEOUT_S) -> None:
        pyk4a = require_module(self.name, "pyk4a", "kinect-azure")
        res = _AZURE_COLOR.get(self.intrinsics.height)
        fps = _AZURE_FPS.get(int(round(self.cfg.frame_rate_hz)))
        if res is None:
            raise DeviceFault(
                self.name,
                f"no Azure Kinect colour mode is {self.intrinsics.height} rows high "
                f"(modes: {sorted(_AZURE_COLOR)})",
            )
        if fps is None:
            raise DeviceFault(
                self.name,
                f"frame_rate_hz {self.cfg.frame_rate_hz} is not one of {sorted(_AZURE_FPS)}",
            )

        def open_():
            config = pyk4a.Config(
                color_resolution=getattr(pyk4a.ColorResolution, res),
                depth_mode=pyk4a.DepthMode.NFOV_UNBINNED,
                camera_fps=getattr(pyk4a.FPS, fps),
                synchronized_images_only=True,
            )
            k4a = pyk4a.PyK4A(config, device_id=self.cfg.device_index)
            k4a.start()
            k = np.asarray(k4a.calibration.get_camera_matrix(pyk4a.CalibrationType.COLOR), float)
            return k4a, k

        self._k4a, k = await self._worker.call(open_, timeout, "opening the Azure Kinect")
        i = self.intrinsics
        self.intrinsics = PinholeIntrinsics(
            i.width, i.height, float(k[0, 0]), float(k[1, 1]), float(k[0, 2]), float(k[1, 2])
        )

    async def close(self) -> None:
        k4a, self._k4a = self._k4a, None
        if k4a is not None:
            try:
                await self._worker.call(k4a.stop, DEFAULT_TIMEOUT_S, "closing the Azure Kinect")
            except Exception:  # noqa: BLE001 - closing never raises
                pass
        self._worker.shutdown()

    async def describe(self) -> dict[str, Any]:
        i = self.intrinsics
        return {
            "model": "Azure Kinect (pyk4a)",
            "modality": "rgbd",
            "device_index": self.cfg.device_index,
            "intrinsics": {
                "width": i.width,
                "height": i.height,
                "fx": i.fx,
                "fy": i.fy,
                "cx": i.cx,
                "cy": i.cy,
            },
        }

    async def capture(self, timeout: float = DEFAULT_TIMEOUT_S) -> DepthFrame:
        k4a = self._k4a
        if k4a is None:
            raise DeviceDisconnected(self.name, "not connected")

        def grab():
            cap = k4a.get_capture(timeout=int(timeout * 1000))
            color = np.ascontiguousarray(np.asarray(cap.color)[..., 2::-1])  # BGRA -> RGB
            depth = np.asarray(cap.transformed_depth)
            return color, depth, int(cap.color_timestamp_usec) * 1000

        color, depth, dev_ns = await self._worker.call(
            grab, timeout + 0.5, "waiting for an RGB-D capture"
        )
        if (
            color.shape[:2] != (self.intrinsics.height, self.intrinsics.width)
            or depth.shape != color.shape[:2]
        ):
            raise DeviceFault(
                self.name,
                f"capture is colour {color.shape[:2]}, depth {depth.shape}; expected "
                f"{(self.intrinsics.height, self.intrinsics.width)}",
            )
        self._seq += 1
        return DepthFrame(
            depth_mm_from_raw(depth, self.cfg.min_range_mm, self.cfg.max_range_mm),
            self.intrinsics,
            self._clock.to_host(dev_ns, now_ns()),
            self._seq,
            color=color,
        )
