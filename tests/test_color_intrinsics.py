"""The RGB-D colour camera's intrinsics from the target (issue 15, part 4): the sim's colour camera
has an exposure (``color_exposure_ms``) and an auto-exposure; the target views of ``plantfuse
calibrate intrinsics --camera color`` are taken with the auto-exposure, which keeps the white
board below full scale where the capture's fixed exposure clips it, and the lens fitted from
them reprojects held-out views to <= 0.3 px."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from calibration.intrinsics import TargetSpec, calibrate_intrinsics, pixel_map_difference_px
from drivers.errors import DeviceFault
from drivers.sim.devices import AE_TARGET, auto_exposure_step
from drivers.sim.truth import station_truth
from plantfuse_station.acquisition.station import (
    build_station,
    run_on_station_clock,
    simulated_target_holder,
)
from plantfuse_station.acquisition.target_capture import capture_target_views, settled_color_frame
from plantfuse_station.config import load_yaml, parse_station

CONFIGS = Path(__file__).resolve().parent / "configs"
BASE = CONFIGS / "registration_snapshot.yaml"  # the shipped snapshot geometry at reduced size
VIEWS, HELD_OUT = 16, 4


def small_rgbd(width: int = 480) -> dict:
    data = load_yaml(BASE)
    data["simulation"]["ideal"] = False  # lens distortion (and the other imperfections) on
    intr = data["devices"]["depth"]["intrinsics"]
    intr["width"], intr["height"] = width, width * 9 // 16
    return data


@pytest.fixture(scope="module")
def color_views():
    cfg = parse_station(small_rgbd(), str(BASE))
    station = build_station(cfg)
    holder = simulated_target_holder(station, "color", VIEWS)

    async def go():
        async with station.connected():
            return await capture_target_views(station, holder, "color")

    images, reported = run_on_station_clock(cfg, go())
    return cfg, station, images, reported


def test_color_lens_from_auto_exposed_target_views(color_views) -> None:
    cfg, station, images, reported = color_views
    target = TargetSpec(tuple(cfg.calibration.target_squares), cfg.calibration.target_square_mm)
    fit = calibrate_intrinsics(images, target, reported.undistorted(), held_out=HELD_OUT)
    assert fit.missed == [] and len(fit.views) == VIEWS - HELD_OUT
    assert fit.held_out_rms_px is not None and fit.held_out_rms_px <= 0.3, fit.held_out_rms_px
    true = station_truth(
        cfg
    ).depth_intrinsics  # the scorer's truth (the sensor reports it as its factory lens)
    pinhole = pixel_map_difference_px(true, reported.undistorted(), up_to_rotation=True)
    fitted = pixel_map_difference_px(true, fit.intrinsics, up_to_rotation=True)
    assert pinhole > 3.0 and fitted < 0.2 * pinhole, (fitted, pinhole)
    assert abs(fit.intrinsics.fx / true.fx - 1) < 0.01
    # the capture's exposure is set again afterwards
    assert station.depth.color_exposure_ms == cfg.devices.depth.color_exposure_ms
    assert not station.depth.color_auto_exposure


def test_fixed_exposure_clips_the_board_and_auto_exposure_does_not(tmp_path) -> None:
    cfg = parse_station(small_rgbd(), str(BASE))
    station = build_station(cfg)
    holder = simulated_target_holder(station, "color", 3)

    async def go():
        out = []
        async with station.connected():
            for light in station.lights:
                await light.set_on(True)
            for k in range(3):
                await holder.move_to(k)
                await station.depth.set_color_exposure(cfg.devices.depth.color_exposure_ms)
                fixed = await station.depth.capture()
                await station.depth.set_color_exposure(None)
                auto = await settled_color_frame(station)
                out.append((fixed, auto))
        return out

    frames = run_on_station_clock(cfg, go())
    for fixed, auto in frames:
        board = auto.color.max(axis=2) > 20  # the lit board
        clipped_fixed = (fixed.color[board] == 255).any(axis=1).mean()
        clipped_auto = (auto.color[board] == 255).any(axis=1).mean()
        assert fixed.color_exposure_ms == 10.0 and auto.color_exposure_ms < 10.0
        assert clipped_fixed > 0.1 and clipped_auto < 0.02, (clipped_fixed, clipped_auto)


def test_auto_exposure_step_meters_the_highlights() -> None:
    lin = np.zeros((10, 10, 3))
    lin[:5, :, 0] = (
        0.2  # per ms, red: 2.0 of full scale at 10 ms (the brightest channel is metered)
    )
    assert auto_exposure_step(lin, 10.0) == pytest.approx(AE_TARGET / 0.2)
    assert auto_exposure_step(lin * 5, 10.0) == pytest.approx(10.0 / 4)  # at most 4x a frame
    assert auto_exposure_step(np.zeros((4, 4, 3)), 1.0) == pytest.approx(4.0)  # black: opens up


def test_exposure_bounds_and_a_tof_has_no_colour(tmp_path) -> None:
    cfg = parse_station(small_rgbd(), str(BASE))
    station = build_station(cfg)

    async def go():
        async with station.connected():
            with pytest.raises(DeviceFault, match="outside"):
                await station.depth.set_color_exposure(1000.0)
            assert await station.depth.set_color_exposure(None) == 10.0  # returns what it was
            assert await station.depth.set_color_exposure(3.0) is None  # it was auto

    run_on_station_clock(cfg, go())
    from plantfuse_station.commands.calibrate_intrinsics import EXIT_ERROR, run_intrinsics

    args = argparse.Namespace(
        config=str(CONFIGS / "faults_kill.yaml"), camera="color", views=4, held_out=1, out=None
    )
    assert run_intrinsics(args) == EXIT_ERROR  # a ToF station: no colour camera


def test_calibrate_intrinsics_color_writes_the_depth_entry(tmp_path, capsys) -> None:
    """The command's path (few views: this checks the file, the fit is checked above)."""
    from plantfuse_station.commands.calibrate_intrinsics import run_intrinsics

    data = small_rgbd(480)
    path = tmp_path / "station.yaml"
    path.write_text(yaml.safe_dump(data))
    out = tmp_path / "intrinsics.json"
    code = run_intrinsics(
        argparse.Namespace(config=str(path), camera="color", views=6, held_out=1, out=str(out))
    )
    printed = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert printed["camera"] == "color" and printed["entry"] == "depth"
    written = Path(printed["file"])
    assert code in (0, 2) and written.exists()
    doc = json.loads(written.read_text())
    assert list(doc["cameras"]) == ["depth"] and doc["cameras"]["depth"]["source"] == "target"
