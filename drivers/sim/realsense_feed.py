"""A RealSense software device (librealsense's ``rs.software_device``) and a feeder that streams
the simulated world into it, so the real :class:`drivers.realsense.RealSenseSensor` runs the
SDK's own frame handling, alignment and intrinsics on simulated data.

:class:`SoftwareRealSense` is the device: a depth sensor (z16, depth units, an emitter option)
and a colour sensor (rgb8) with their intrinsics (Brown-Conrady coefficients as given) and the
depth-to-colour extrinsics; :meth:`SoftwareRealSense.push` injects one frame pair stamped in the
device's hardware clock. :class:`SimRealSenseFeed` pushes the world as the depth sensor's pose
sees it at ``frame_rate_hz`` on its own thread (real time: the emulated stations).
"""

from __future__ import annotations

import threading
import time
from typing import Any

import numpy as np

from ..geometry import PinholeIntrinsics


def _rs_intrinsics(rs, intr: PinholeIntrinsics, coeffs=(0.0, 0.0, 0.0, 0.0, 0.0)):
    i = rs.intrinsics()
    i.width, i.height = intr.width, intr.height
    i.fx, i.fy, i.ppx, i.ppy = intr.fx, intr.fy, intr.cx, intr.cy
    i.model = rs.distortion.brown_conrady
    i.coeffs = [float(c) for c in coeffs]
    return i


class SoftwareRealSense:
    """A two-sensor RealSense software device: depth ``depth_intr`` and colour ``color_intr``."""

    def __init__(
        self,
        color_intr: PinholeIntrinsics,
        depth_intr: PinholeIntrinsics,
        fps: float = 30.0,
        depth_units_m: float = 0.001,
        serial: str = "SIM-RS-0001",
        color_coeffs=(0.0,) * 5,
        depth_to_color_m: tuple[float, float, float] = (0.0, 0.0, 0.0),
    ) -> None:
        import pyrealsense2 as rs

        self.rs = rs
        self.color_intr, self.depth_intr = color_intr, depth_intr
        self.fps = fps
        self.depth_units_m = depth_units_m
        dev = rs.software_device()
        if not dev.supports(rs.camera_info.name):
            dev.register_info(rs.camera_info.name, "RealSense software device")
        dev.register_info(rs.camera_info.serial_number, serial)
        dev.register_info(rs.camera_info.firmware_version, "software")
        self.depth_sensor = dev.add_sensor("Stereo Module")
        self.color_sensor = dev.add_sensor("RGB Camera")
        ds = rs.video_stream()
        ds.type, ds.index, ds.uid, ds.fmt, ds.bpp = rs.stream.depth, 0, 0, rs.format.z16, 2
        ds.width, ds.height, ds.fps = depth_intr.width, depth_intr.height, int(round(fps))
        ds.intrinsics = _rs_intrinsics(rs, depth_intr)
        self.depth_profile = self.depth_sensor.add_video_stream(ds)
        cs = rs.video_stream()
        cs.type, cs.index, cs.uid, cs.fmt, cs.bpp = rs.stream.color, 0, 1, rs.format.rgb8, 3
        cs.width, cs.height, cs.fps = color_intr.width, color_intr.height, int(round(fps))
        cs.intrinsics = _rs_intrinsics(rs, color_intr, color_coeffs)
        self.color_profile = self.color_sensor.add_video_stream(cs)
        self.depth_sensor.add_read_only_option(rs.option.depth_units, depth_units_m)
        self.depth_sensor.add_option(rs.option.emitter_enabled, rs.option_range(0, 1, 1, 1), True)
        ext = rs.extrinsics()
        ext.rotation = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
        ext.translation = [float(v) for v in depth_to_color_m]
        self.depth_profile.register_extrinsics_to(self.color_profile, ext)
        self.device = dev
        self._n = 0

    def push(self, depth_mm: np.ndarray, color: np.ndarray, t_ms: float) -> None:
        """One depth (mm, NaN = no return) and colour frame, both stamped ``t_ms`` (hardware clock)."""
        rs = self.rs
        raw = np.nan_to_num(depth_mm / (self.depth_units_m * 1000.0), nan=0.0)
        z16 = np.ascontiguousarray(np.clip(np.round(raw), 0, 65535).astype(np.uint16))
        rgb = np.ascontiguousarray(color, np.uint8)
        for sensor, profile, data, bpp in (
            (self.depth_sensor, self.depth_profile, z16, 2),
            (self.color_sensor, self.color_profile, rgb, 3),
        ):
            f = rs.software_video_frame()
            f.pixels, f.bpp, f.stride = data, bpp, data.shape[1] * bpp
            f.timestamp, f.domain, f.frame_number = (
                float(t_ms),
                rs.timestamp_domain.hardware_clock,
                self._n,
            )
            f.profile = profile.as_video_stream_profile()
            if bpp == 2:
                f.depth_units = self.depth_units_m
            sensor.on_video_frame(f)
        self._n += 1

    # DeviceSource
    def open(self) -> Any:
        return self.device

    def close(self) -> None:
        pass


class SimRealSenseFeed(SoftwareRealSense):
    """Streams the simulated world into the software device at ``frame_rate_hz`` (real time):
    the depth sensor's pose renders depth (its depth intrinsics, co-located with the colour
    camera) and colour; the render is cached while the plant carrier stands still, noise is
    drawn per frame as the sim RGB-D sensor does."""

    def __init__(self, cfg, world) -> None:  # cfg: RealSenseConfig
        color = cfg.intrinsics.to_intrinsics()
        scale = cfg.depth_width / color.width
        depth = PinholeIntrinsics(
            cfg.depth_width,
            cfg.depth_height,
            color.fx * scale,
            color.fy * scale,
            (color.cx + 0.5) * scale - 0.5,
            (color.cy + 0.5) * cfg.depth_height / color.height - 0.5,
        )
        super().__init__(color, depth, cfg.frame_rate_hz)
        self.cfg, self.world = cfg, world
        self.pose = cfg.pose.to_pose()
        self.rng = np.random.default_rng(world.rng.integers(1 << 31))
        self._cache: tuple[tuple, dict] | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def _clean(self, t: float) -> dict:
        carrier = self.world.carrier_pose(t)
        key = (
            tuple(np.round(carrier.matrix().ravel(), 6)),
            tuple(lamp.on for lamp in self.world.lamps.values()),
        )
        if self._cache is None or self._cache[0] != key:
            out = {
                "depth_mm": self.world.depth_render(self.pose, self.depth_intr, t)["depth_mm"],
                "color": self.world.rgb_render(
                    self.pose, self.color_intr, t, exposure_ms=10.0, ss=1
                ),
            }
            self._cache = (key, out)
        return self._cache[1]

    def _run(self) -> None:
        period = 1.0 / self.fps
        t0 = time.monotonic()
        k = 0
        while not self._stop.is_set():
            t = time.monotonic()
            clean = self._clean(t)
            z = clean["depth_mm"]
            sigma = 1.0 * (np.nan_to_num(z, nan=700.0) / 700.0) ** 2
            noisy = z + sigma * self.rng.standard_normal(z.shape).astype(np.float32)
            self.push(noisy, clean["color"], (t - t0) * 1000.0 + 1.0e6)
            k += 1
            self._stop.wait(max(0.0, t0 + k * period - time.monotonic()))

    def open(self) -> Any:
        if self._thread is None:
            self._stop.clear()
            self._thread = threading.Thread(
                target=self._run, name="sim-realsense-feed", daemon=True
            )
            self._thread.start()
        return self.device

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5.0)
            self._thread = None
