"""Intel RealSense RGB-D cameras through librealsense (pyrealsense2, extra ``realsense``).

The driver works on an ``rs.device`` whatever stands behind it: a camera found by serial
number, a recording played back (``bag_file``: librealsense 2.59 records rosbag2 ``.db3``,
older versions ``.bag``), or a software device fed from elsewhere (the simulated world, tests).
Its depth and colour sensors stream into one frame queue each; a capture takes fresh frames,
pairs each colour frame with the depth frame nearest in time, aligns depth to colour with the
SDK's own ``rs.align`` (librealsense's intrinsics, extrinsics and distortion model), scales it
with the device's depth units and averages ``frames_averaged`` of them (valid pixels only).

Timestamps: a frame in the device's hardware clock domain is mapped to host time by
:class:`drivers.vendor.DeviceClockMap`; system/global time domains are already host ms.
"""

from __future__ import annotations

import time
from typing import Any, Protocol

import numpy as np

from .base import DEFAULT_TIMEOUT_S, DepthFrame, DepthSensor, DeviceHealth
from .blocking import BlockingWorker, require_module
from .clock import now_ns
from .errors import DeviceDisconnected, DeviceError, DeviceFault, DeviceTimeout
from .geometry import PinholeIntrinsics
from .vendor import DeviceClockMap, depth_mm_from_raw

QUEUE_FRAMES = 4


class DeviceSource(Protocol):
    """Something that hands the driver an ``rs.device`` (a software device fed by a simulator)."""

    def open(self) -> Any: ...

    def close(self) -> None: ...


def _stream_profile(rs, sensor, stream, fmt, width: int, height: int, fps: float):
    best = None
    for p in sensor.get_stream_profiles():
        if p.stream_type() != stream or p.format() != fmt or not p.is_video_stream_profile():
            continue
        v = p.as_video_stream_profile()
        if (v.width(), v.height()) != (width, height):
            continue
        if best is None or abs(p.fps() - fps) < abs(best.fps() - fps):
            best = p
    return best


def intrinsics_of(profile) -> tuple[PinholeIntrinsics, dict[str, Any]]:
    """Pinhole part and the full SDK model (distortion name and coefficients) of a profile."""
    i = profile.as_video_stream_profile().get_intrinsics()
    model = str(i.model).split(".")[-1]
    return (
        PinholeIntrinsics(
            int(i.width), int(i.height), float(i.fx), float(i.fy), float(i.ppx), float(i.ppy)
        ),
        {
            "width": int(i.width),
            "height": int(i.height),
            "fx": float(i.fx),
            "fy": float(i.fy),
            "cx": float(i.ppx),
            "cy": float(i.ppy),
            "distortion": model,
            "coeffs": [float(c) for c in i.coeffs],
        },
    )


def _identity(rs: Any, dev: Any) -> dict[str, str]:
    """What the device says it is: name, serial number, firmware, product line, USB type."""
    info = {}
    for key in ("name", "serial_number", "firmware_version", "product_line", "usb_type_descriptor"):
        field = getattr(rs.camera_info, key, None)
        if field is not None and dev.supports(field):
            info[key] = dev.get_info(field)
    return info


class RealSenseSensor(DepthSensor):
    """RGB-D: colour ``intrinsics.width`` x ``height`` (rgb8) and z16 depth aligned to it."""

    modality = "rgbd"

    def __init__(
        self, name: str, cfg, source: DeviceSource | None = None
    ) -> None:  # cfg: RealSenseConfig
        super().__init__(name)
        self.cfg = cfg
        self.intrinsics = cfg.intrinsics.to_intrinsics()
        self.source = source
        self._worker = BlockingWorker(name)
        self._rs: Any = None
        self._dev: Any = None
        self._sensors: list[Any] = []
        self._qd: Any = None
        self._qc: Any = None
        self._align: Any = None
        self._pair: dict[str, Any] = {}
        self._compose: Any = None
        self._composed: Any = None
        self.depth_scale_m = 0.001
        self.color_model: dict[str, Any] = {}
        self.depth_model: dict[str, Any] = {}
        self.identity: dict[str, Any] = {}
        self.emitter: float | None = None
        self._clock = DeviceClockMap()
        self._seq = 0
        self.timestamp_domain = ""

    # ------------------------------------------------------------------ connect
    def _device(self, rs) -> Any:
        if self.source is not None:
            return self.source.open()
        ctx = rs.context()
        if self.cfg.bag_file:
            dev = ctx.load_device(self.cfg.bag_file)
            return dev
        devices = list(ctx.query_devices())
        for d in devices:
            if (
                self.cfg.serial_number is None
                or d.get_info(rs.camera_info.serial_number) == self.cfg.serial_number
            ):
                return d
        seen = ", ".join(
            f"{d.get_info(rs.camera_info.name)} sn {d.get_info(rs.camera_info.serial_number)}"
            for d in devices
        )
        want = (
            f"serial number {self.cfg.serial_number}"
            if self.cfg.serial_number
            else "any serial number"
        )
        raise DeviceDisconnected(
            self.name, f"no RealSense device with {want} (found: {seen or 'none'})"
        )

    def _open_blocking(self) -> None:
        rs = self._rs
        dev = self._device(rs)
        depth_sensor, dprof, color_sensor, cprof = self._find_streams(rs, dev)
        self._set_depth_options(rs, depth_sensor)
        self.color_model = intrinsics_of(cprof)[1]
        self.depth_model = intrinsics_of(dprof)[1]
        self.intrinsics = intrinsics_of(cprof)[
            0
        ]  # the device's calibration replaces the nominal config
        self.identity = _identity(rs, dev)
        self._start_streams(rs, depth_sensor, dprof, color_sensor, cprof)
        self._align = rs.align(rs.stream.color)

        pair = self._pair

        def compose(_frame, src) -> None:
            src.frame_ready(src.allocate_composite_frame([pair["depth"], pair["color"]]))

        self._compose = rs.processing_block(compose)
        self._composed = rs.frame_queue(2, True)
        self._compose.start(self._composed)
        self._dev = dev

    def _find_streams(self, rs: Any, dev: Any) -> tuple[Any, Any, Any, Any]:
        """(depth sensor, its z16 profile, colour sensor, its rgb8 profile) at the configured sizes and
        rate; DeviceFault naming the stream the device does not offer."""
        depth_sensor = color_sensor = None
        dprof = cprof = None
        c = self.cfg
        for s in dev.query_sensors():
            p = _stream_profile(
                rs,
                s,
                rs.stream.depth,
                rs.format.z16,
                c.depth_width,
                c.depth_height,
                c.frame_rate_hz,
            )
            if p is not None and depth_sensor is None:
                depth_sensor, dprof = s, p
            p = _stream_profile(
                rs,
                s,
                rs.stream.color,
                rs.format.rgb8,
                self.intrinsics.width,
                self.intrinsics.height,
                c.frame_rate_hz,
            )
            if p is not None and color_sensor is None:
                color_sensor, cprof = s, p
        if dprof is None or cprof is None:
            missing = []
            if dprof is None:
                missing.append(f"z16 depth {c.depth_width}x{c.depth_height}")
            if cprof is None:
                missing.append(f"rgb8 colour {self.intrinsics.width}x{self.intrinsics.height}")
            raise DeviceFault(self.name, f"the device offers no {' and no '.join(missing)} stream")
        assert (
            depth_sensor is not None and color_sensor is not None
        )  # each was found with its profile
        return depth_sensor, dprof, color_sensor, cprof

    def _set_depth_options(self, rs: Any, depth_sensor: Any) -> None:
        """Read the depth units and set (where writable) and read back the IR emitter."""
        if depth_sensor.supports(rs.option.depth_units):
            self.depth_scale_m = float(depth_sensor.get_option(rs.option.depth_units))
        if depth_sensor.supports(rs.option.emitter_enabled):
            if not depth_sensor.is_option_read_only(rs.option.emitter_enabled):
                depth_sensor.set_option(rs.option.emitter_enabled, 1.0 if self.cfg.emitter else 0.0)
            self.emitter = float(depth_sensor.get_option(rs.option.emitter_enabled))

    def _start_streams(
        self, rs: Any, depth_sensor: Any, dprof: Any, color_sensor: Any, cprof: Any
    ) -> None:
        """Open and start both streams into their frame queues (one sensor with two streams on
        some models and in recordings)."""
        qd, qc = rs.frame_queue(QUEUE_FRAMES, True), rs.frame_queue(QUEUE_FRAMES, True)
        if depth_sensor == color_sensor:
            depth_sensor.open([dprof, cprof])
            depth_sensor.start(
                lambda f: (qd if f.profile.stream_type() == rs.stream.depth else qc).enqueue(f)
            )
            self._sensors = [depth_sensor]
        else:
            depth_sensor.open(dprof)
            color_sensor.open(cprof)
            depth_sensor.start(qd)
            color_sensor.start(qc)
            self._sensors = [depth_sensor, color_sensor]
        self._qd, self._qc = qd, qc

    async def connect(self, timeout: float = DEFAULT_TIMEOUT_S) -> None:
        self._rs = require_module(self.name, "pyrealsense2", "realsense")
        if self._dev is not None:
            await self._close_device()
        await self._worker.call(
            self._open_blocking, timeout, "opening the RealSense device", self._map_error
        )

    def _map_error(self, e: Exception, what: str) -> Exception:
        text = str(e).splitlines()[0] if str(e) else type(e).__name__
        if "timeout" in text.lower() or "didn't arrive" in text:
            return DeviceTimeout(self.name, f"{what}: {text}")
        if "disconnect" in text.lower() or "no device" in text.lower():
            return DeviceDisconnected(self.name, f"{what}: {text}")
        return DeviceFault(self.name, f"{what}: {type(e).__name__}: {text}")

    async def _close_device(self) -> None:
        sensors, self._sensors, self._dev = self._sensors, [], None

        def shut() -> None:
            for s in sensors:
                for call in (s.stop, s.close):
                    try:
                        call()
                    except Exception:  # noqa: BLE001 - already stopped
                        pass
            if self.source is not None:
                self.source.close()

        try:
            await self._worker.call(shut, DEFAULT_TIMEOUT_S, "closing the RealSense device")
        except Exception:  # noqa: BLE001 - closing never raises
            pass

    async def close(self) -> None:
        await self._close_device()
        self._worker.shutdown()

    async def describe(self) -> dict[str, Any]:
        return {
            "model": f"RealSense ({self.identity.get('name', '?')})",
            "modality": "rgbd",
            **self.identity,
            "source": (
                "software device"
                if self.source is not None
                else f"recording {self.cfg.bag_file}"
                if self.cfg.bag_file
                else "device"
            ),
            "intrinsics": self.color_model or self.intrinsics.to_dict(),
            "depth_intrinsics": self.depth_model,
            "depth_scale_m": self.depth_scale_m,
            "emitter_enabled": self.emitter,
            "frames_averaged": self.cfg.frames_averaged,
            "timestamp_domain": self.timestamp_domain,
        }

    async def health(self) -> DeviceHealth:
        if self._dev is None:
            return DeviceHealth(False, "not connected")
        rs = self._rs

        def read() -> DeviceHealth:
            values: dict[str, Any] = {}
            for s in self._sensors:
                if s.supports(rs.option.asic_temperature):
                    values["asic_temperature_c"] = float(s.get_option(rs.option.asic_temperature))
                if s.supports(rs.option.projector_temperature):
                    values["projector_temperature_c"] = float(
                        s.get_option(rs.option.projector_temperature)
                    )
            connected = getattr(self._dev, "is_connected", None)
            if callable(connected) and not connected():
                return DeviceHealth(False, "device disconnected", values)
            return DeviceHealth(True, "", values)

        try:
            return await self._worker.call(
                read, DEFAULT_TIMEOUT_S, "reading health", self._map_error
            )
        except DeviceError as e:
            return DeviceHealth(False, e.detail)

    # ------------------------------------------------------------------ capture
    def _host_ns(self, frame, arrival_ns: int) -> int:
        rs = self._rs
        domain = frame.get_frame_timestamp_domain()
        self.timestamp_domain = str(domain).split(".")[-1]
        stamp_ns = int(round(frame.get_timestamp() * 1e6))
        if domain == rs.timestamp_domain.hardware_clock:
            return self._clock.to_host(stamp_ns, arrival_ns)
        return stamp_ns  # system_time / global_time: host ms since the epoch

    def _pairs_blocking(
        self, n: int, timeout: float, wall0: int, mono0: float
    ) -> list[tuple[Any, int]]:
        """``n`` aligned (frameset, host stamp) pairs of frames that arrived after the call."""
        qd, qc = self._qd, self._qc
        for q in (qd, qc):  # drop what was queued before this capture
            while True:
                ok, _ = q.try_wait_for_frame(0)
                if not ok:
                    break
        deadline = time.monotonic() + timeout
        out: list[tuple[Any, int]] = []
        depth_buf: list[Any] = []
        period_ms = 1000.0 / self.cfg.frame_rate_hz
        while len(out) < n:
            left_ms = int((deadline - time.monotonic()) * 1000)
            if left_ms <= 0:
                raise DeviceTimeout(
                    self.name, f"{len(out)} of {n} depth+colour pairs within {timeout:.1f} s"
                )
            ok, color = qc.try_wait_for_frame(min(left_ms, 1000))
            if not ok:
                continue
            while True:  # every depth frame that has arrived so far
                ok, d = qd.try_wait_for_frame(
                    0 if depth_buf else min(max(left_ms, 1), int(2 * period_ms) + 50)
                )
                if not ok:
                    break
                depth_buf.append(d)
                depth_buf = depth_buf[-QUEUE_FRAMES:]
            if not depth_buf:
                continue
            tc = color.get_timestamp()
            best = min(depth_buf, key=lambda f: abs(f.get_timestamp() - tc))
            if abs(best.get_timestamp() - tc) > period_ms / 2:
                continue
            self._pair["depth"], self._pair["color"] = best, color
            self._compose.invoke(color)
            fs = self._composed.wait_for_frame(1000).as_frameset()
            arrival = wall0 + int((time.monotonic() - mono0) * 1e9)
            out.append((self._align.process(fs), self._host_ns(color, arrival)))
        return out

    async def capture(self, timeout: float = DEFAULT_TIMEOUT_S) -> DepthFrame:
        if self._dev is None:
            raise DeviceDisconnected(self.name, "not connected")
        n = self.cfg.frames_averaged
        wall0, mono0 = now_ns(), time.monotonic()

        def grab() -> tuple[np.ndarray, np.ndarray, int]:
            pairs = self._pairs_blocking(n, timeout, wall0, mono0)
            depths = []
            for fs, _ in pairs:
                d = fs.get_depth_frame()
                units = d.get_units() or self.depth_scale_m
                depths.append(
                    depth_mm_from_raw(
                        np.asanyarray(d.get_data()).astype(np.float32) * (units * 1000.0),
                        self.cfg.min_range_mm,
                        self.cfg.max_range_mm,
                    )
                )
            stack = np.stack(depths)
            valid = np.isfinite(stack)
            count = valid.sum(0)
            with np.errstate(invalid="ignore"):
                depth = np.where(
                    count > 0, np.nansum(stack, 0) / np.maximum(count, 1), np.nan
                ).astype(np.float32)
            color = np.array(
                np.asanyarray(pairs[-1][0].get_color_frame().get_data()), np.uint8, copy=True
            )
            return depth, color, pairs[n // 2][1]

        depth, color, stamp = await self._worker.call(
            grab, timeout + 2.0, "capturing RGB-D frames", self._map_error
        )
        if (
            depth.shape != (self.intrinsics.height, self.intrinsics.width)
            or color.shape[:2] != depth.shape
        ):
            raise DeviceFault(
                self.name,
                f"aligned depth {depth.shape}, colour {color.shape}; expected "
                f"{(self.intrinsics.height, self.intrinsics.width)}",
            )
        self._seq += 1
        return DepthFrame(depth, self.intrinsics, stamp, self._seq, color=color, frames_averaged=n)
