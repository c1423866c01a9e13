"""Area-camera intrinsics with lens distortion from a chessboard in several poses (issue 15,
part 4): the simulated snapshot camera's lens is recovered to <= 0.3 px on held-out views, the
file round-trips, and undistortion gives images the pinhole model fits."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from calibration.intrinsics import (
    TargetSpec,
    calibrate_intrinsics,
    find_corners,
    load_area_intrinsics,
    pixel_map_difference_px,
    save_area_intrinsics,
    view_rms,
)
from calibration.model import CalibrationError
from drivers.sim.truth import station_truth
from plantfuse_station.acquisition.station import (
    build_station,
    run_on_station_clock,
    simulated_target_holder,
)
from plantfuse_station.acquisition.target_capture import capture_target_views
from plantfuse_station.config import load_station
from processing.undistort import undistort_image

ROOT = Path(__file__).resolve().parents[1]
VIEWS, HELD_OUT = 20, 4


@pytest.fixture(scope="module")
def snapshot_views():
    cfg = load_station(ROOT / "configs" / "snapshot.sim.yaml")
    station = build_station(cfg)
    holder = simulated_target_holder(station, "snapshot", VIEWS)

    async def go():
        async with station.connected():
            return await capture_target_views(station, holder, "snapshot")

    images, reported = run_on_station_clock(cfg, go())
    target = TargetSpec(tuple(cfg.calibration.target_squares), cfg.calibration.target_square_mm)
    return cfg, images, reported, target


def test_snapshot_lens_is_recovered_on_held_out_views(snapshot_views) -> None:
    cfg, images, reported, target = snapshot_views
    assert not reported.has_distortion  # the camera knows nothing of its lens
    fit = calibrate_intrinsics(images, target, reported, held_out=HELD_OUT)
    assert fit.missed == [] and len(fit.views) == VIEWS - HELD_OUT
    assert fit.held_out_rms_px is not None and fit.held_out_rms_px <= 0.3, fit.held_out_rms_px
    true = station_truth(cfg).snapshot_intrinsics  # the scorer's truth
    # reprojection alone is a weak judge: a pinhole fit of the same views reprojects to ~0.1 px too,
    # having taken the barrel distortion into a focal length ~4 % too long
    pinhole = calibrate_intrinsics(images, target, reported, held_out=HELD_OUT, distortion=False)
    assert abs(pinhole.intrinsics.fx / true.fx - 1) > 0.01
    assert pixel_map_difference_px(true, pinhole.intrinsics, up_to_rotation=True) > 1.0
    # where the fitted camera images each ray the true one sees at a pixel, over the whole image;
    # up to a turn of the camera (which registration's extrinsics absorb)
    assert pixel_map_difference_px(true, fit.intrinsics, up_to_rotation=True) <= 0.3
    assert pixel_map_difference_px(true, reported, up_to_rotation=True) > 1.0
    assert abs(fit.intrinsics.fx / true.fx - 1) < 3e-3


def test_intrinsics_file_keeps_each_camera_and_refuses_another_station(
    snapshot_views, tmp_path
) -> None:
    cfg, images, reported, target = snapshot_views
    fit = calibrate_intrinsics(images[:8], target, reported)
    path = tmp_path / f"{cfg.station_id}.intrinsics.json"
    save_area_intrinsics(path, cfg.station_id, "snapshot", fit, target)
    save_area_intrinsics(path, cfg.station_id, "depth", fit, target)
    got = load_area_intrinsics(path, cfg.station_id)
    assert set(got) == {"snapshot", "depth"} and got["snapshot"] == fit.intrinsics
    with pytest.raises(CalibrationError, match="station"):
        load_area_intrinsics(path, "another-station")
    assert load_area_intrinsics(tmp_path / "none.json") == {}
    with pytest.raises(CalibrationError, match="at least 4"):
        calibrate_intrinsics([np.zeros((216, 409), np.uint8)] * 5, target, reported)


def test_undistorted_image_is_a_pinhole_image(snapshot_views) -> None:
    """A held-out view undistorted with the fitted lens: its corners fit the pinhole camera
    (pose only) as well as the distorted image fits the full model."""
    cfg, images, reported, target = snapshot_views
    fit = calibrate_intrinsics(images, target, reported, held_out=HELD_OUT)
    k = fit.held_out_views[0]
    raw = find_corners(images[k], target)
    flat = undistort_image(images[k], fit.intrinsics)
    und = find_corners(flat, target)
    assert und is not None
    pin = fit.intrinsics.undistorted()
    assert view_rms(pin, und, target) <= 0.3
    # the raw image's corners fit the pinhole (pose only) several times worse (a board covering a
    # part of the image sees the barrel mostly as a scale, which the pose takes up)
    assert view_rms(pin, raw, target) > 3 * view_rms(pin, und, target)


def test_calibrate_intrinsics_command_writes_the_file_and_registration_undistorts(
    tmp_path, snapshot_views
) -> None:
    """``plantfuse calibrate intrinsics`` on a copy of the shipped snapshot station (6 views) writes
    the station's intrinsics file; the registration stage's undistortion then turns a distorted
    snapshot view into one with the calibrated pinhole intrinsics and the RGB-D view through the
    lens it reports."""
    import yaml

    from drivers.base import DepthFrame, SnapshotFrame
    from plantfuse_station.cli import main
    from plantfuse_station.stages.pipeline import SnapshotView
    from plantfuse_station.stages.registration import undistort_views
    from plantfuse_station.stages.stage_files import area_intrinsics

    data = yaml.safe_load((ROOT / "configs" / "snapshot.sim.yaml").read_text())
    data["processing"]["calibration"] = str(tmp_path / "cal" / "snapshot-sim-01.json")
    cfg_path = tmp_path / "station.yaml"
    cfg_path.write_text(yaml.safe_dump(data))
    assert (
        main(
            [
                "calibrate",
                "intrinsics",
                "--config",
                str(cfg_path),
                "--camera",
                "snapshot",
                "--views",
                "6",
                "--held-out",
                "1",
            ]
        )
        == 0
    )
    cfg = load_station(cfg_path)
    have = area_intrinsics(cfg)
    assert set(have) == {"snapshot"} and have["snapshot"].has_distortion

    _, images, reported, _ = snapshot_views
    rgbd_intr = station_truth(cfg).depth_intrinsics  # what the sim's RGB-D reports with its frames
    depth = np.full((rgbd_intr.height, rgbd_intr.width), 800.0, np.float32)
    color = np.zeros(depth.shape + (3,), np.uint8)
    view = SnapshotView(
        0.0,
        DepthFrame(depth, rgbd_intr, 0, color=color),
        SnapshotFrame(
            np.repeat(images[0][..., None], 3, axis=2).astype(np.uint16),
            np.array([700.0, 800.0, 900.0]),
            reported,
            0,
            25.0,
        ),
    )
    (out,), done = undistort_views([view], have)
    assert done == {"depth": "reported by the sensor", "snapshot": "intrinsics file"}
    assert out.spectral.intrinsics == have["snapshot"].undistorted()
    assert not out.rgbd.intrinsics.has_distortion and out.rgbd.depth_mm.shape == depth.shape
    assert (
        out.spectral.cube.dtype == np.uint16 and out.spectral.cube.shape == view.spectral.cube.shape
    )
