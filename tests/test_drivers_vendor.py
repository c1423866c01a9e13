"""Vendor SDK wrappers: lazy imports, the extra named when an SDK is missing, pure conversions,
and the Azure Kinect capture path against a fake pyk4a."""

from __future__ import annotations

import sys
import time
import types

import numpy as np
import pytest

from drivers.errors import MissingDriverExtra
from drivers.sim.timeloop import run
from drivers.vendor import (
    AzureKinectSensor,
    DeviceClockMap,
    GenicamLineCamera,
    KinectV2Sensor,
    XimeaSnapshotCamera,
    demosaic_snapshot,
    depth_mm_from_raw,
)
from plantfuse_station.config import (
    AzureKinectConfig,
    GenicamLineCameraConfig,
    KinectV2Config,
    XimeaSnapshotConfig,
)

POSE = {"position_mm": (0.0, 0.0, 700.0), "rotation_deg": (180.0, 0.0, 0.0)}


def configs():
    return {
        "genicam": (
            GenicamLineCamera,
            GenicamLineCameraConfig(
                kind="genicam",
                cti_file="/opt/producer.cti",
                pixels=64,
                bands={"start_nm": 400, "stop_nm": 1000, "count": 8},
                frame_rate_hz=60,
                integration_ms=10,
                pose=POSE,
                optics={"focal_length_px": 2710, "principal_point_px": 32},
            ),
            "harvesters.core",
        ),
        "ximea": (
            XimeaSnapshotCamera,
            XimeaSnapshotConfig(
                kind="ximea",
                intrinsics={"width": 409, "height": 216, "hfov_deg": 30, "vfov_deg": 16},
                bands={"start_nm": 600, "stop_nm": 975, "count": 25},
                integration_ms=20,
                pose=POSE,
            ),
            "ximea.xiapi",
        ),
        "kinect-v2": (
            KinectV2Sensor,
            KinectV2Config(
                kind="kinect_v2",
                intrinsics={"width": 512, "height": 424, "fx": 365, "fy": 365},
                pose=POSE,
            ),
            "pylibfreenect2",
        ),
        "kinect-azure": (
            AzureKinectSensor,
            AzureKinectConfig(
                kind="azure_kinect",
                intrinsics={"width": 1280, "height": 720, "fx": 600, "fy": 600},
                pose=POSE,
            ),
            "pyk4a",
        ),
    }


@pytest.mark.parametrize("extra", ["genicam", "ximea", "kinect-v2", "kinect-azure"])
def test_missing_sdk_names_the_extra(extra, monkeypatch):
    cls, cfg, module = configs()[extra]
    monkeypatch.setitem(sys.modules, module, None)  # importing it now raises ImportError
    top = module.split(".")[0]
    if top != module:
        monkeypatch.setitem(sys.modules, top, None)
    dev = cls("dev", cfg)  # constructing imports nothing

    with pytest.raises(MissingDriverExtra) as e:
        run(dev.connect())
    assert e.value.extra == extra and e.value.module == module
    assert f"pip install 'plantfuse-station[{extra}]'" in str(e.value)
    assert str(e.value).startswith("dev: needs the Python module")


def test_extras_are_declared_in_pyproject():
    import tomllib
    from pathlib import Path

    extras = tomllib.loads((Path(__file__).resolve().parents[1] / "pyproject.toml").read_text())[
        "project"
    ]["optional-dependencies"]
    for extra in configs():
        assert extra in extras


def test_demosaic_snapshot():
    raw = np.arange(10 * 15).reshape(10, 15)  # 2 x 3 tiles of 5 x 5
    cube = demosaic_snapshot(raw, 5)
    assert cube.shape == (2, 3, 25)
    # band k = 5 i + j is the pixel at offset (i, j) inside each tile
    for r, c, i, j in [(0, 0, 0, 0), (1, 2, 4, 4), (1, 0, 2, 3), (0, 1, 1, 0)]:
        assert cube[r, c, 5 * i + j] == raw[5 * r + i, 5 * c + j]
    assert demosaic_snapshot(np.zeros((1088, 2048)), 5, 216, 409).shape == (216, 409, 25)
    with pytest.raises(ValueError, match="at most 2x3"):
        demosaic_snapshot(raw, 5, 3, 3)


def test_depth_conversion_and_clock_map():
    d = depth_mm_from_raw(np.array([[0, 400, 700], [4600, np.nan, 1000]]), 500, 4500)
    assert (
        np.isnan(d[0, 0])
        and np.isnan(d[0, 1])
        and d[0, 2] == 700
        and np.isnan(d[1, 0])
        and np.isnan(d[1, 1])
    )
    assert d.dtype == np.float32
    m = DeviceClockMap()
    assert m.to_host(1_000, 10_500) == 10_500
    assert m.to_host(2_000, 11_900) == 11_500  # the later frame had more latency: offset kept
    assert m.to_host(3_000, 12_200) == 12_200  # less latency: the offset shrinks
    assert m.to_host(2_000, 99_999) == 11_200


def fake_pyk4a(color, depth):
    mod = types.ModuleType("pyk4a")

    class Config:
        def __init__(self, **kw):
            self.kw = kw

    class Calibration:
        def get_camera_matrix(self, which):
            assert which == "COLOR"
            return np.array([[612.0, 0, 639.5], [0, 611.0, 359.5], [0, 0, 1]])

    class Capture:
        def __init__(self, t):
            self.color, self.transformed_depth, self.color_timestamp_usec = color, depth, t

    class PyK4A:
        def __init__(self, config, device_id=0):
            self.config, self.device_id, self.t = config, device_id, 0
            self.calibration = Calibration()
            self.started = False

        def start(self):
            self.started = True

        def stop(self):
            self.started = False

        def get_capture(self, timeout=-1):
            time.sleep(0.034)  # the next frame of a 30 Hz stream
            self.t += 33_333
            return Capture(self.t)

    mod.Config, mod.PyK4A = Config, PyK4A
    mod.ColorResolution = types.SimpleNamespace(RES_720P="720p")
    mod.DepthMode = types.SimpleNamespace(NFOV_UNBINNED="nfov")
    mod.FPS = types.SimpleNamespace(FPS_30=30)
    mod.CalibrationType = types.SimpleNamespace(COLOR="COLOR")
    return mod


def test_azure_kinect_capture_against_fake_sdk(monkeypatch):
    color = np.zeros((720, 1280, 4), np.uint8)
    color[..., 0], color[..., 2] = 10, 200  # B, R
    depth = np.full((720, 1280), 800, np.uint16)
    depth[0, 0] = 0
    monkeypatch.setitem(sys.modules, "pyk4a", fake_pyk4a(color, depth))
    _, cfg, _ = configs()["kinect-azure"]

    async def main():
        dev = AzureKinectSensor("rgbd", cfg)
        await dev.connect()
        assert (dev.intrinsics.fx, dev.intrinsics.cy) == (612.0, 359.5)  # factory calibration
        f1 = await dev.capture()
        f2 = await dev.capture()
        assert f1.color.shape == (720, 1280, 3) and f1.color[5, 5].tolist() == [200, 0, 10]  # RGB
        assert np.isnan(f1.depth_mm[0, 0]) and f1.depth_mm[1, 1] == 800
        assert f2.timestamp_ns - f1.timestamp_ns == 33_333_000  # device clock spacing
        assert f2.sequence == 2
        await dev.close()

    run(main())
