"""The RealSense driver on librealsense itself: software devices (frames injected into the real
SDK, with intrinsics, depth units and hardware-clock stamps) and recordings made in the test
(librealsense 2.59 records rosbag2 .db3) played back through the SDK."""

from __future__ import annotations

import asyncio
import sys
import threading
import time

import numpy as np
import pytest

from drivers.errors import DeviceTimeout, MissingDriverExtra
from drivers.geometry import PinholeIntrinsics
from drivers.realsense import RealSenseSensor
from drivers.sim.realsense_feed import SoftwareRealSense
from plantfuse_station.config import RealSenseConfig

COLOR = PinholeIntrinsics(160, 120, 150.0, 150.0, 79.5, 59.5)
DEPTH = PinholeIntrinsics(80, 60, 75.0, 75.0, 39.5, 29.5)


def cfg(**kw) -> RealSenseConfig:
    base = dict(
        kind="realsense",
        intrinsics={"width": 160, "height": 120, "fx": 140, "fy": 140},
        pose={"position_mm": (0, -750, 780), "rotation_deg": (-130, 0, 0)},
        depth_width=80,
        depth_height=60,
        min_range_mm=200,
        max_range_mm=3000,
        emitter=False,
    )
    base.update(kw)
    return RealSenseConfig(**base)


class Pusher:
    """Streams frames into a software device at 30 fps from a thread, like a camera."""

    def __init__(self, dev: SoftwareRealSense, depth_of_k, color_of_k) -> None:
        self.dev, self.depth_of_k, self.color_of_k = dev, depth_of_k, color_of_k
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self.run, daemon=True)

    def run(self) -> None:
        k = 0
        while not self.stop.is_set():
            self.dev.push(self.depth_of_k(k), self.color_of_k(k), 5000.0 + k * 1000 / 30)
            k += 1
            time.sleep(1 / 30)

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop.set()
        self.thread.join()


def color_img(k: int) -> np.ndarray:
    img = np.zeros((120, 160, 3), np.uint8)
    img[..., 0] = np.arange(160)[None, :]
    img[..., 1] = 7
    return img


def test_software_device_depth_aligned_to_colour_with_sdk_intrinsics():
    dev = SoftwareRealSense(
        COLOR, DEPTH, color_coeffs=(0.08, -0.02, 0.001, 0.0, 0.0), depth_units_m=0.0005
    )
    sensor = RealSenseSensor("depth", cfg(), source=dev)

    async def main():
        await sensor.connect()
        try:
            with Pusher(dev, lambda k: np.full((60, 80), 700.0, np.float32), color_img):
                frame = await sensor.capture(timeout=5.0)
            return frame, await sensor.describe(), await sensor.health()
        finally:
            await sensor.close()

    frame, desc, health = asyncio.run(main())
    assert frame.depth_mm.shape == (120, 160) and frame.color.shape == (120, 160, 3)
    assert frame.intrinsics == COLOR  # the SDK's colour intrinsics replace the nominal config
    assert desc["intrinsics"]["distortion"] == "brown_conrady"
    np.testing.assert_allclose(desc["intrinsics"]["coeffs"], [0.08, -0.02, 0.001, 0, 0], atol=1e-6)
    assert desc["depth_scale_m"] == pytest.approx(0.0005)
    assert desc["emitter_enabled"] == 0.0  # the config's emitter: false was written to the device
    assert desc["timestamp_domain"] == "hardware_clock" and desc["serial_number"] == "SIM-RS-0001"
    valid = np.isfinite(frame.depth_mm)
    assert valid.mean() > 0.9  # the SDK's alignment mapped the half-resolution depth onto colour
    np.testing.assert_allclose(frame.depth_mm[valid], 700.0, atol=0.5)
    np.testing.assert_array_equal(
        frame.color[..., 0], np.broadcast_to(np.arange(160, dtype=np.uint8), (120, 160))
    )
    assert health.ok
    assert abs(frame.timestamp_ns - time.time_ns()) < 5e9  # the hardware clock mapped to host time


def test_averaging_n_frames_valid_pixels_only():
    dev = SoftwareRealSense(COLOR, DEPTH)
    sensor = RealSenseSensor("depth", cfg(frames_averaged=4), source=dev)

    def depth(k):
        d = np.full((60, 80), 690.0 if k % 2 else 710.0, np.float32)
        if k % 2:
            d[:, :10] = np.nan  # a strip with no return in every other frame
        return d

    async def main():
        await sensor.connect()
        try:
            with Pusher(dev, depth, color_img):
                return await sensor.capture(timeout=5.0)
        finally:
            await sensor.close()

    frame = asyncio.run(main())
    assert frame.frames_averaged == 4
    mid = frame.depth_mm[40:80, 60:120]
    np.testing.assert_allclose(mid, 700.0, atol=0.6)  # 2 x 690 + 2 x 710
    left = frame.depth_mm[40:80, 2:12]
    np.testing.assert_allclose(
        left[np.isfinite(left)], 710.0, atol=0.6
    )  # only the frames that saw it


def test_recording_played_back_through_the_sdk(tmp_path):
    import pyrealsense2 as rs

    path = str(tmp_path / "plant.db3")
    dev = SoftwareRealSense(COLOR, DEPTH)
    rec = rs.recorder(path, dev.device)
    sensors = rec.query_sensors()
    for s in sensors:
        s.open(s.get_stream_profiles()[0])
        s.start(lambda f: None)
    for k in range(20):
        dev.push(np.full((60, 80), 1234.0, np.float32), color_img(k), 1000.0 + k * 1000 / 30)
        time.sleep(1 / 30)
    for s in sensors:
        s.stop()
        s.close()
    del rec, sensors

    sensor = RealSenseSensor("depth", cfg(bag_file=path))

    async def main():
        await sensor.connect()
        try:
            return await sensor.capture(timeout=5.0), await sensor.describe()
        finally:
            await sensor.close()

    frame, desc = asyncio.run(main())
    assert desc["source"] == f"recording {path}" and desc["serial_number"] == "SIM-RS-0001"
    valid = np.isfinite(frame.depth_mm)
    assert valid.mean() > 0.9
    np.testing.assert_allclose(frame.depth_mm[valid], 1234.0, atol=0.5)


def test_no_frames_is_a_typed_timeout():
    dev = SoftwareRealSense(COLOR, DEPTH)
    sensor = RealSenseSensor("depth", cfg(), source=dev)

    async def main():
        await sensor.connect()
        try:
            with pytest.raises(DeviceTimeout, match="0 of 1 depth\\+colour pairs"):
                await sensor.capture(timeout=0.5)
        finally:
            await sensor.close()

    asyncio.run(main())


def test_missing_pyrealsense2_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "pyrealsense2", None)
    with pytest.raises(MissingDriverExtra) as e:
        asyncio.run(RealSenseSensor("depth", cfg()).connect())
    assert e.value.extra == "realsense"
