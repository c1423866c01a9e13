"""``plantfuse calibrate registration --target``: the snapshot camera's pose relative to the RGB-D
colour camera from a chessboard seen by both (calibration/camera_pair.py). On the end-to-end sim
a model fitted to one plant's views was ~40 mm and ~2 deg off the truth (notes/snapreg.md); the
target gets within a few mm and a tenth of a degree even on the half-size test station."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from calibration.camera_pair import fit_camera_pair, transfer_rms_px
from calibration.intrinsics import TargetSpec
from calibration.model import CalibrationError
from drivers.geometry import PinholeIntrinsics, Pose
from drivers.sim.target import target_poses_camera
from drivers.sim.truth import station_truth
from plantfuse_station.cli import main
from plantfuse_station.config import load_station

ROOT = Path(__file__).resolve().parents[1]
TARGET = TargetSpec((9, 7), 30.0)
COLOUR = PinholeIntrinsics(1280, 720, 640.0, 636.3, 639.5, 359.5, (0.09, -0.06, 3e-4, -2e-4, 0.0))
SNAPSHOT = PinholeIntrinsics(409, 216, 580.0, 580.0, 206.3, 106.9)


def _pair_corners(rel: Pose, count: int, noise_px: float, turned: set[int], seed: int = 0):
    """Corners of the target in both cameras (no rendering): board poses as the sim holds them
    in front of the snapshot camera; the snapshot's corners of the poses in ``turned`` listed in
    the 180-degree-turned order a detector may return."""
    rng = np.random.default_rng(seed)
    obj = TARGET.object_points().astype(float)
    out = []
    for k, board in enumerate(
        target_poses_camera(SNAPSHOT, TARGET.squares, TARGET.square_mm, count, seed)
    ):
        x_s = board.apply(obj)  # snapshot camera frame
        x_c = rel.inverse().apply(x_s)  # colour camera frame
        cs = SNAPSHOT.project(x_s) + rng.normal(0, noise_px, (len(obj), 2))
        cc = COLOUR.project(x_c) + rng.normal(0, noise_px, (len(obj), 2))
        out.append((cc, cs[::-1].copy() if k in turned else cs))
    return out


def test_pair_fit_recovers_the_pose_whatever_order_each_camera_finds_the_corners(monkeypatch):
    rel = Pose.from_rotvec(np.array([0.009, -0.0035, -0.042]), np.array([-54.6, 1.1, 4.4]))
    corners = _pair_corners(rel, 10, 0.05, turned={1, 4})
    # the images are stand-ins: the corner finder is replaced by the corners above
    images = [np.zeros((1, 1), np.uint8) for _ in range(20)]
    lookup = {id(img): c for img, c in zip(images, [c for pair in corners for c in pair])}
    monkeypatch.setattr("calibration.camera_pair.find_corners", lambda img, target: lookup[id(img)])
    nominal = np.eye(3)  # the tape-measured mounting: the cameras about parallel
    fit = fit_camera_pair(images[0::2], images[1::2], TARGET, COLOUR, SNAPSHOT, nominal, held_out=3)
    assert fit.flipped == [1, 4] and fit.missed == [] and len(fit.poses) == 7
    r, _ = cv2.Rodrigues(fit.rvec)
    assert np.degrees(np.linalg.norm(cv2.Rodrigues(r @ rel.rotation.T)[0])) < 0.01
    assert np.abs(fit.tvec_mm - rel.translation).max() < 0.3, fit.tvec_mm
    assert fit.held_out_transfer_rms_px is not None and fit.held_out_transfer_rms_px < 0.15
    # the transfer check sees a wrong pose: 3 mm sideways is ~1.5 px at the board's ~1.1 m
    obj = TARGET.object_points().astype(float)
    from calibration.camera_pair import pinhole_corners

    cc, cs = pinhole_corners(corners[0][0], COLOUR), corners[0][1]
    assert (
        transfer_rms_px(
            obj, cc, cs, COLOUR.matrix(), SNAPSHOT.matrix(), fit.rvec, fit.tvec_mm + [3, 0, 0]
        )
        > 1.0
    )


def test_pair_fit_needs_the_board_in_both_cameras(monkeypatch):
    monkeypatch.setattr("calibration.camera_pair.find_corners", lambda img, target: None)
    imgs = [np.zeros((1, 1), np.uint8)] * 4
    with pytest.raises(CalibrationError, match="found by both cameras in 0 of 4"):
        fit_camera_pair(imgs, imgs, TARGET, COLOUR, SNAPSHOT, np.eye(3))


@pytest.fixture(scope="module")
def station(tmp_path_factory):
    """The half-size registration test station with the default mounting errors (the snapshot
    camera a few mm and ~0.5 deg off its tape-measured place) and a pinhole snapshot lens (its
    lens is ``calibrate intrinsics``' part)."""
    d = yaml.safe_load((ROOT / "tests" / "configs" / "registration_snapshot.yaml").read_text())
    d["simulation"]["ideal"] = False
    d["simulation"]["imperfections"] = {"lens": {"snapshot": False}}
    folder = tmp_path_factory.mktemp("target")
    path = folder / "station.yaml"
    path.write_text(yaml.safe_dump(d))
    return path


def test_calibrate_registration_from_the_target_is_near_the_truth(station, capsys):
    out = station.parent / "cal.json"
    assert (
        main(
            [
                "calibrate",
                "registration",
                "--config",
                str(station),
                "--target",
                "--views",
                "6",
                "--held-out",
                "1",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    assert "held out" in capsys.readouterr().out
    model = json.loads(out.read_text())["snapshot_registration"]
    assert model["source"] == "target" and model["poses"] >= 3
    truth = station_truth(load_station(station))
    rel = truth.snapshot_pose.inverse().compose(truth.depth_pose)
    r, _ = cv2.Rodrigues(np.asarray(model["rvec"]))
    centre = -r.T @ np.asarray(model["tvec_mm"])
    assert np.linalg.norm(centre - (-rel.rotation.T @ rel.translation)) < 1.0, centre
    assert np.degrees(np.linalg.norm(cv2.Rodrigues(r @ rel.rotation.T)[0])) < 0.15
    # what registration sees: a plant point ~1 m away mapped within a fraction of a snapshot pixel
    pts = np.array([[x, y, 1000.0] for x in (-100, 0, 100) for y in (-80, 0, 80)])
    k = truth.snapshot_intrinsics.matrix()
    est, _ = cv2.projectPoints(
        pts, np.asarray(model["rvec"]), np.asarray(model["tvec_mm"]), k, None
    )
    true = truth.snapshot_intrinsics.project(rel.apply(pts))
    assert np.linalg.norm(est.reshape(-1, 2) - true, axis=1).max() < 0.3
    assert model["held_out_transfer_rms_px"] < 0.3
    # the pose's standard uncertainty (bootstrap over the 5 fitted poses) is in the file
    u = model["uncertainty"]
    assert (
        len(u["centre_mm"]) == 3
        and all(0 < x < 3.0 for x in u["centre_mm"])
        and len(u["rotation_deg"]) == 3
    )
    print(
        "camera pair error",
        (centre - (-rel.rotation.T @ rel.translation)).tolist(),
        "sigma",
        u["centre_mm"],
    )


def test_target_refuses_a_recording(station, tmp_path, capsys):
    assert (
        main(
            [
                "calibrate",
                "registration",
                "--config",
                str(station),
                "--target",
                "--from",
                "x.mcap",
                "--out",
                str(tmp_path / "c.json"),
            ]
        )
        == 1
    )
    assert "does not take --from" in capsys.readouterr().err


@pytest.mark.slow  # a target capture through the CLI (~1 min on a loaded machine)
def test_a_variant_that_missed_the_pair_goal_meets_it_with_the_board_near_and_far(tmp_path, capsys):
    """The robustness benchmark's snapshot variant 8 (tripod 133 mm up, the snapshot camera moved
    15 mm and turned 1 deg, a 5 % shorter lens): with every board pose at ~1.1 m its camera pair
    was 2.6 mm off (a 0.1 deg turn trading against a move along the baseline); with the poses
    from 0.55 to 1.45 times that distance the 5 fitted poses put it within the 0.5 mm goal."""
    from benchmarks.bench_calibration_robustness import snapshot_variant

    rng = np.random.default_rng(25)  # the benchmark's draws, in its order
    for k in range(9):
        data, _ = snapshot_variant(rng, k)
    path = tmp_path / "station.yaml"
    path.write_text(yaml.safe_dump(json.loads(json.dumps(data, default=float))))
    out = tmp_path / "cal.json"
    argv = ["calibrate", "registration", "--config", str(path), "--target", "--views", "6"]
    assert main(argv + ["--held-out", "1", "--out", str(out)]) == 0, capsys.readouterr().err
    model = json.loads(out.read_text())["snapshot_registration"]
    truth = station_truth(load_station(path))
    rel = truth.snapshot_pose.inverse().compose(truth.depth_pose)
    r, _ = cv2.Rodrigues(np.asarray(model["rvec"]))
    err = -r.T @ np.asarray(model["tvec_mm"]) - (-rel.rotation.T @ rel.translation)
    assert np.linalg.norm(err) < 0.5, err
    assert np.degrees(np.linalg.norm(cv2.Rodrigues(r @ rel.rotation.T)[0])) < 0.03
