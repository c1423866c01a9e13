"""Calibration against the simulated station: corners, fit, commands (small configs, no daemon)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import calibration_truth as truth
from calibration.gauge import Gauge
from calibration.gauge_fit import cube_corners, depth_corners
from calibration.model import load_calibration
from plantfuse_station.commands.calibrate import calibrate_inputs, register
from plantfuse_station.config import load_yaml, parse_station
from plantfuse_station.acquisition.station import simulated_gauge_capture as simulate_gauge_capture

HERE = Path(__file__).resolve().parent
SMALL = HERE / "configs" / "calibration_small.yaml"


def small_cfg(**changes):
    data = load_yaml(SMALL)
    for path, value in changes.items():
        node = data
        keys = path.split(".")
        for k in keys[:-1]:
            node = node[k]
        node[keys[-1]] = value
    return parse_station(data, str(SMALL))


def angle_deg(a, b) -> float:
    return float(np.degrees(Rotation.from_matrix(a.T @ b).magnitude()))


# a noise-free depth sensor: no noise and none of issue 15's depth errors (the line camera keeps its)
CLEAN_DEPTH = {
    "devices.depth.noise_mm_at_700": 0.0,
    "simulation.imperfections": {
        "depth": {
            "temporal_correlation": 0.0,
            "amplitude_noise": False,
            "wiggle_mm": 0.0,
            "multipath_gain": 0.0,
            "flying_pixel_probability": 0.0,
            "disparity_subpixel": 0.0,
            "edge_hole_probability": 0.0,
        }
    },
}


@pytest.fixture(scope="module")
def clean_capture():
    cfg = small_cfg(**CLEAN_DEPTH)
    return cfg, simulate_gauge_capture(cfg)


@pytest.fixture(scope="module")
def clean_fit(clean_capture):
    cfg, ci = clean_capture
    return calibrate_inputs(ci, cfg)


def test_cube_corners_are_found_identified_and_subpixel(clean_capture):
    cfg, ci = clean_capture
    g = Gauge.from_settings(cfg.calibration)
    cc = cube_corners(ci.cube, ci.line_positions_mm, g)
    true_uv = truth.cube_uv(cfg, g.points_mm(cc.ij, cc.plane), ci.line_positions_mm)
    err = cc.rc - true_uv
    assert (cc.plane == 1).sum() == 81 and (cc.plane == 0).sum() >= 230
    assert np.abs(err).max() < 1.0  # every corner carries its own gauge id
    for p in (0, 1):
        rms = np.sqrt(np.median(err[cc.plane == p] ** 2, axis=0))
        assert rms[1] < 0.05 and rms[0] < 0.25, (p, rms)


def test_depth_corners_and_pose(clean_capture):
    cfg, ci = clean_capture
    g = Gauge.from_settings(cfg.calibration)
    d = ci.depth
    dc, rig = depth_corners(
        d.depth_mm,
        d.amplitude,
        d.intrinsics,
        g,
        ci.depth_stage_position_mm,
        camera_rotation=truth.true_camera(cfg)[0].rotation,
    )
    assert (dc.plane == 0).sum() > 150 and (dc.plane == 1).sum() > 60
    err = dc.rc - truth.depth_rc(cfg, g.points_mm(dc.ij, dc.plane), ci.depth_stage_position_mm)
    assert np.abs(err).max() < 1.0 and np.sqrt(np.median(err**2)) < 0.1
    true_pose = truth.true_depth_pose(cfg)
    assert np.linalg.norm(rig.pose.translation - true_pose.translation) < 0.3
    assert angle_deg(rig.pose.rotation, true_pose.rotation) < 0.05


def test_gauge_calibration_recovers_the_station(clean_capture, clean_fit):
    cfg, ci = clean_capture
    cal = clean_fit.calibration
    _, f, cv = truth.true_camera(cfg)
    d2c = truth.true_depth_to_camera(cfg)
    # the small config has 300 px (f = 1040): its tolerances are looser than the full station's
    # (benchmarks/bench_calibration.py measures those)
    assert abs(cal.focal_length_px / f - 1) < 3e-3
    assert abs(cal.principal_point_px - cv) < 3.0
    assert np.linalg.norm(cal.depth_to_camera.translation - d2c.translation) < 2.5
    assert angle_deg(cal.depth_to_camera.rotation, d2c.rotation) < 0.2
    assert cal.rms_u_px < 0.3 and cal.rms_v_px < 0.3
    assert set(cal.per_plane) == {"lower", "upper"}
    assert cal.scan_step_mm == pytest.approx(cfg.capture.scan_speed_mm_s / 60.0, rel=1e-3)
    # the whole model: depth-measured corners land on the cube corners
    assert cal.per_plane["upper"]["fusion_rms_v_px"] < 0.5


def test_gauge_calibration_reports_its_uncertainty(clean_capture, clean_fit):
    """Every fitted quantity carries a standard uncertainty, in the file too; the focal length,
    principal point and (with an ideal depth sensor) the depth pose are within 3 of them."""
    from calibration.model import PushbroomCalibration

    cfg, _ = clean_capture
    cal = clean_fit.calibration
    u = cal.uncertainty
    for key in (
        "focal_length_px",
        "principal_point_px",
        "across_track_k1",
        "camera_centre_mm",
        "camera_rotation_deg",
        "depth_translation_mm",
        "depth_rotation_deg",
        "depth_to_camera_translation_mm",
        "depth_to_camera_rotation_deg",
    ):
        assert np.all(np.asarray(u[key]) > 0), key
    _, f, cv = truth.true_camera(cfg)
    assert abs(cal.focal_length_px - f) < 3 * u["focal_length_px"]
    assert abs(cal.principal_point_px - cv) < 3 * u["principal_point_px"]
    dp = truth.true_depth_pose(cfg)
    assert np.all(
        np.abs(cal.depth_pose_station.translation - dp.translation)
        < 3 * np.asarray(u["depth_translation_mm"])
    )
    back = PushbroomCalibration.from_dict(cal.to_dict())
    assert back.uncertainty == u


def test_calibration_follows_the_station():
    """A lower camera with a shorter lens: the fit must find it (no constant in the code path)."""
    cfg = small_cfg(
        **{
            "devices.line_camera.pose.position_mm": [150.0, -3.0, 690.0],
            "devices.line_camera.optics.focal_length_px": 930.0,
            "devices.depth.noise_mm_at_700": 0.0,
        }
    )
    ci = simulate_gauge_capture(cfg)
    cal = calibrate_inputs(ci, cfg).calibration
    pose, f, _ = truth.true_camera(cfg)  # the nominal values plus the sim's mounting errors
    assert abs(cal.focal_length_px / f - 1) < 3e-3
    np.testing.assert_allclose(cal.camera_pose_station.translation, pose.translation, atol=2.5)
    d2c = truth.true_depth_to_camera(cfg)
    # 2.5 mm before the lens distortion (issue 15): at this short lens the across-track k1 the fit
    # now takes (-0.135, recovered to 1e-4) trades with f and the camera's height; measured 3.0 mm
    # along z, 2.5 mm with the lens off and k1 still fitted, 1.3 mm for a pinhole fit of a pinhole lens
    assert np.linalg.norm(cal.depth_to_camera.translation - d2c.translation) < 3.5


def _cli(argv):
    import argparse

    parser = argparse.ArgumentParser()
    sub = parser.add_subparsers(dest="command", required=True)
    register(sub)
    args = parser.parse_args(argv)
    return args.func(args)


def test_gauge_command_saves_or_rejects(tmp_path, capsys, monkeypatch, clean_capture):
    import plantfuse_station.commands.calibrate as cmd

    _, ci = clean_capture
    monkeypatch.setattr(cmd, "acquire", lambda *a, **k: ci)  # the capture itself is tested above
    fits: dict = {}
    fit_once = cmd.calibrate_inputs
    monkeypatch.setattr(
        cmd,
        "calibrate_inputs",
        lambda i, c, m="full": fits.get(m) or fits.setdefault(m, fit_once(i, c, m)),
    )
    cfg_file = tmp_path / "station.yaml"
    text = SMALL.read_text().replace("noise_mm_at_700: 1.5", "noise_mm_at_700: 0.0")
    cfg_file.write_text(text)
    out = tmp_path / "cal.json"
    assert _cli(["calibrate", "gauge", "--config", str(cfg_file), "--out", str(out)]) == 0
    d = json.loads(out.read_text())
    for key in (
        "focal_length_px",
        "principal_point_px",
        "scan_step_mm",
        "depth_to_camera",
        "rms_u_px",
        "rms_v_px",
        "residuals",
        "station_id",
        "created_utc",
        "per_plane",
    ):
        assert key in d
    assert d["station_id"] == "calibration-small" and len(d["residuals"]) > 250
    assert {"plane", "i", "j", "u", "v", "du", "dv", "camera_du", "camera_dv", "inlier"} <= set(
        d["residuals"][0]
    )
    assert load_calibration(out, "calibration-small").focal_length_px == d["focal_length_px"]
    # a bound the fit cannot meet: not saved as current, written beside, non-zero exit
    out2 = tmp_path / "strict.json"
    code = _cli(
        ["calibrate", "gauge", "--config", str(cfg_file), "--out", str(out2), "--max-rms", "0.01"]
    )
    assert code == 2 and not out2.exists() and (tmp_path / "strict.rejected.json").exists()
    assert "exceeds the bound" in capsys.readouterr().err
    # an existing current calibration is left alone by a rejected one
    out.write_text('{"sentinel": true}')
    code = _cli(
        ["calibrate", "gauge", "--config", str(cfg_file), "--out", str(out), "--max-rms", "0.01"]
    )
    assert code == 2 and json.loads(out.read_text()) == {"sentinel": True}


def test_gauge_misplaced_on_the_platform(clean_capture):
    """A gauge 4 mm off its nominal place moves the fitted camera and depth poses alike; the
    depth-to-camera transform (what fusion uses) does not depend on it."""
    cfg = small_cfg(
        **{"devices.depth.noise_mm_at_700": 0.0, "simulation.scene_origin_mm": [4.0, -3.0, 0.0]}
    )
    ci = simulate_gauge_capture(cfg)
    cal = calibrate_inputs(ci, cfg).calibration
    d2c = truth.true_depth_to_camera(cfg)
    assert np.linalg.norm(cal.depth_to_camera.translation - d2c.translation) < 2.5
    shift = cal.camera_pose_station.translation - truth.true_camera(cfg)[0].translation
    np.testing.assert_allclose(shift[:2], [-4.0, 3.0], atol=1.0)


def test_axis_aligned_model_is_the_constrained_option(clean_capture, clean_fit):
    cfg, ci = clean_capture
    full = clean_fit.calibration
    aa = calibrate_inputs(ci, cfg, model="axis_aligned").calibration
    assert aa.model == "axis_aligned"
    r = aa.camera_pose_station.rotation
    assert set(np.round(np.abs(r).ravel(), 9)) <= {0.0, 1.0}
    # the sim's sensors are tilted by up to 1.2 deg: the constrained model must fit worse
    assert aa.rms_u_px > 2 * full.rms_u_px


def test_no_gauge_in_view_is_a_clear_error():
    from calibration.model import CalibrationError

    cfg = small_cfg(**{"simulation.scene": "empty"})
    ci = simulate_gauge_capture(cfg)
    with pytest.raises(CalibrationError, match="chessboard"):
        calibrate_inputs(ci, cfg)
    with pytest.raises(CalibrationError, match="lines but"):
        from calibration.gauge_fit import calibrate_gauge

        calibrate_gauge(
            ci.cube,
            ci.line_positions_mm[:-3],
            ci.depth.depth_mm,
            ci.depth.amplitude,
            ci.depth.intrinsics,
            0.0,
            Gauge(),
            "x",
        )


def test_points_command(tmp_path, capsys):
    cfg = small_cfg()
    tc = __import__("sim_truth").truth_calibration(cfg)
    tc.across_track_distortion = (0.0, 0.0)  # the hand-points command fits 000_...'s pinhole model
    g = Gauge.from_settings(cfg.calibration)
    pts = np.vstack([g.corners("lower")[::20], g.corners("upper")[::9]])
    xyz = tc.depth_pose_station.inverse().apply(pts)
    p_star, v, _ = tc.project(xyz, 0.0)
    u = p_star / tc.scan_step_mm
    csv = tmp_path / "points.csv"
    csv.write_text(
        "u,v,x,y,z\n" + "".join(f"{a},{b},{x},{y},{z}\n" for a, b, (x, y, z) in zip(u, v, xyz))
    )
    out = tmp_path / "p.json"
    assert (
        _cli(
            [
                "calibrate",
                "points",
                str(csv),
                "--out",
                str(out),
                "--station-id",
                "calibration-small",
            ]
        )
        == 0
    )
    cal = load_calibration(out, "calibration-small")
    assert cal.focal_length_px == pytest.approx(tc.focal_length_px, rel=1e-5)
    bad = tmp_path / "bad.csv"
    bad.write_text("u,v,x,y,z\n1,2,3,4,5\n1,2,x,4,5\n")
    assert _cli(["calibrate", "points", str(bad), "--out", str(tmp_path / "b.json")]) == 1
    assert "line 3, column 'x'" in capsys.readouterr().err


def test_uneven_stage_motion_is_absorbed_by_the_recorded_positions():
    cfg = small_cfg(
        **{
            "devices.depth.noise_mm_at_700": 0.0,
            "devices.stage.speed_ripple": 0.08,
            "devices.stage.speed_ripple_period_s": 1.0,
        }
    )
    ci = simulate_gauge_capture(cfg)
    steps = np.diff(ci.line_positions_mm)
    assert steps.max() / steps.min() > 1.1  # the motion really is uneven
    cal = calibrate_inputs(ci, cfg).calibration
    _, f, _ = truth.true_camera(cfg)
    assert abs(cal.focal_length_px / f - 1) < 3e-3 and cal.rms_u_px < 0.3
    d2c = truth.true_depth_to_camera(cfg)
    assert np.linalg.norm(cal.depth_to_camera.translation - d2c.translation) < 2.5


def test_other_modules_can_add_calibrate_subcommands():
    import argparse

    from plantfuse_station.commands.calibrate import calibrate_group

    for first in ("ours", "theirs"):
        parser = argparse.ArgumentParser()
        sub = parser.add_subparsers(dest="command", required=True)
        if first == "theirs":
            calibrate_group(sub).add_parser("reference").set_defaults(func=lambda a: 7)
            register(sub)
        else:
            register(sub)
            calibrate_group(sub).add_parser("reference").set_defaults(func=lambda a: 7)
        args = parser.parse_args(["calibrate", "reference"])
        assert args.func(args) == 7
        assert (
            parser.parse_args(["calibrate", "points", "x.csv", "--out", "y.json"]).calibrate_command
            == "points"
        )


def test_the_tof_range_offset_is_measured_and_removed_from_the_depth_pose():
    """The realistic ToF reads the gauge ~0.9 mm too near (its distance error at 0.65 m); a rigid
    fit put that into the depth pose's z (1.04 mm off). The joint fit measures the offset from the
    gauge's size and the pose comes within 0.4 mm along z, the truth inside 3 reported sigmas."""
    cfg = small_cfg()
    cal = calibrate_inputs(simulate_gauge_capture(cfg), cfg).calibration
    u = cal.uncertainty
    assert cal.depth_range_offset_mm < -0.4 and u["depth_range_offset_mm"] > 0
    err = cal.depth_pose_station.translation - truth.true_depth_pose(cfg).translation
    assert abs(err[2]) < 0.4, err
    assert np.all(np.abs(err) < 3 * np.asarray(u["depth_translation_mm"])), (
        err,
        u["depth_translation_mm"],
    )
    assert "depth_range_offset_mm" in cal.to_dict()
