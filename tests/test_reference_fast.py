"""The faster snapshot reference capture (issue 27 item 6) gives the samples of the old one.

Two changes cut the per-position cost: the RGB-D colour image, which the references do not use,
is left out of the depth frames (:meth:`drivers.base.DepthSensor.set_color_enabled`; the
simulator then skips its colour render), and the per-pixel steps of the sample extraction run
on the box around the references (:func:`calibration.reference_data.reference_box`). The "old"
path is rebuilt here by undoing both (colour kept on, the box the whole image) on a small rig
with the sensor imperfections on, and the two training sets must agree."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml

import calibration.reference_data as reference_data
from calibration.reference_data import reference_box
from drivers.sim.devices import SimDepthSensor
from drivers.sim.imperfections import DepthNoiseModel
from drivers.sim.timeloop import run
from plantfuse_station.acquisition.reference_capture import capture_snapshot_references
from plantfuse_station.acquisition.station import build_station, simulated_reference_rig
from plantfuse_station.config import load_station
from plantfuse_station.geometry import geometry_from_config

CONFIG = Path(__file__).parent / "configs" / "correction_snapshot.yaml"


@pytest.fixture(scope="module")
def station_file(tmp_path_factory) -> Path:
    """The small correction test station with its imperfections on (depth noise, disparity
    quantisation, edge holes, dropouts) and 2 depth frames per position."""
    tmp = tmp_path_factory.mktemp("reffast")
    data = yaml.safe_load(CONFIG.read_text())
    data["simulation"]["ideal"] = False
    data["capture"]["depth_frames"] = 2
    data["devices"]["depth"]["dropout_fraction"] = 0.01
    data["processing"]["calibration"] = str(tmp / "cal" / "reffast.json")
    path = tmp / "station.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def _capture(station_file: Path, positions: list[int]):
    cfg = load_station(station_file)
    station = build_station(cfg)
    geo = geometry_from_config(cfg)
    rig = simulated_reference_rig(station)

    async def go():
        async with station.connected():
            return await capture_snapshot_references(station, geo, rig, positions)

    ds, report = run(go(), virtual=True)
    return ds, report, station


def test_fast_capture_gives_the_old_samples(station_file, monkeypatch):
    positions = [0, 9]
    fast, fast_report, station = _capture(station_file, positions)
    assert station.depth.color_enabled, "the capture must give the colour back as it found it"

    async def keep_colour(self, enabled: bool) -> bool:
        return True  # the old path: colour rendered into every frame

    monkeypatch.setattr(SimDepthSensor, "set_color_enabled", keep_colour)
    monkeypatch.setattr(
        reference_data, "reference_box", lambda mask, margin: (slice(None), slice(None))
    )
    old, old_report, _ = _capture(station_file, positions)

    assert len(fast) > 300
    assert [p["samples"] for p in fast_report.positions] == [
        p["samples"] for p in old_report.positions
    ]
    assert fast_report.positions == old_report.positions
    np.testing.assert_array_equal(fast.groups, old.groups)
    np.testing.assert_allclose(fast.features, old.features, rtol=0, atol=1e-9)
    np.testing.assert_allclose(fast.rate, old.rate, rtol=0, atol=1e-9)


def test_colour_off_leaves_the_depth_frames_as_they_were(station_file):
    """The same seed gives the same depth with colour on or off (colour draws no noise), no
    colour image while off, and colour again when switched back on."""

    def frames(colour: bool):
        cfg = load_station(station_file)
        station = build_station(cfg)
        world = station.world
        assert world is not None
        world.set_reference_rig_position(4)

        async def go():
            async with station.connected():
                for light in station.lights:
                    await light.set_on(True)
                await station.depth.set_color_enabled(colour)
                got = [await station.depth.capture() for _ in range(3)]
                was = await station.depth.set_color_enabled(True)
                got.append(await station.depth.capture())
                return got, was

        return run(go(), virtual=True)

    on, was_on = frames(True)
    off, was_off = frames(False)
    assert was_on is True and was_off is False
    for a, b in zip(on, off):
        np.testing.assert_array_equal(a.depth_mm, b.depth_mm)
    assert all(f.color is not None for f in on)
    assert all(f.color is None for f in off[:3])
    assert off[3].color is not None
    np.testing.assert_array_equal(off[3].color, on[3].color)


def test_reference_box():
    mask = np.zeros((50, 80), bool)
    mask[10:20, 30:35] = True
    mask[25, 40] = True
    rows, cols = reference_box(mask, 4)
    assert (rows.start, rows.stop, cols.start, cols.stop) == (6, 30, 26, 45)
    rows, cols = reference_box(mask, 40)  # clipped to the image
    assert (rows.start, rows.stop, cols.start, cols.stop) == (0, 50, 0, 80)
    assert reference_box(np.zeros((5, 5), bool), 3) == (slice(None), slice(None))
    with pytest.raises(ValueError, match="margin"):
        reference_box(mask, -1)


def test_in_place_quantise_matches_the_formula():
    """:meth:`DepthNoiseModel.quantise` (in place) against the disparity formula it replaced,
    with NaN, zero and negative depths."""
    from drivers.sim.settings import DepthImperfections

    s = DepthImperfections()
    assert s.disparity_subpixel > 0
    model = DepthNoiseModel(s, "rgbd", 600.0, np.random.default_rng(0), 1.0, False)
    rng = np.random.default_rng(1)
    z = rng.uniform(200.0, 3000.0, (60, 70))
    z[0, :5] = [np.nan, 0.0, -5.0, np.inf, 1e-9]
    fb = model.fx * s.baseline_mm
    with np.errstate(divide="ignore", invalid="ignore"):
        d = fb / np.where(np.isfinite(z) & (z > 0), z, np.nan)
        q = np.round(d / s.disparity_subpixel) * s.disparity_subpixel
        want = np.where(np.isfinite(q) & (q > 0), fb / np.where(q > 0, q, 1.0), np.nan)
    z_in = z.copy()
    got = model.quantise(z)
    np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(z, z_in)  # the input is not changed


def test_depth_average_matches_the_formula():
    """:func:`depth_average` (zeroing in place) against the masked mean it replaced."""
    import asyncio
    from types import SimpleNamespace

    from drivers.base import DepthFrame
    from drivers.geometry import PinholeIntrinsics
    from plantfuse_station.acquisition.reference_capture import depth_average

    intr = PinholeIntrinsics(8, 6, 10.0, 10.0, 4.0, 3.0)
    rng = np.random.default_rng(2)
    stack = rng.uniform(300.0, 900.0, (5, 6, 8)).astype(np.float32)
    stack[rng.random(stack.shape) < 0.3] = np.nan
    frames = iter(stack)

    class Depth:
        async def capture(self):
            return DepthFrame(next(frames), intr, 0)

    mean, got_intr = asyncio.run(depth_average(SimpleNamespace(depth=Depth()), 5))  # type: ignore[arg-type]
    ok = np.isfinite(stack)
    cnt = ok.sum(0)
    want = np.where(
        cnt > 2, np.where(ok, stack.astype(float), 0.0).sum(0) / np.maximum(cnt, 1), np.nan
    )
    np.testing.assert_array_equal(mean, want.astype(np.float32))
    assert got_intr is intr
