"""The stored registration camera model (processing/registration/camera_model.py): parsing and
checks, its use by the registration stage for captures of few views, the drift report, and
``plantfuse calibrate registration`` on a recorded capture of the reduced simulated station."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from drivers.geometry import PinholeIntrinsics
from drivers.sim.pairs import simulate_pair
from drivers.sim.truth import station_truth
from drivers.sim.world import SimWorld
from plantfuse_station.config import load_station
from plantfuse_station.stages.pipeline import (
    CaptureInputs,
    Products,
    SnapshotView,
    StationCalibration,
    run_pipeline,
)
from plantfuse_station.stages.registration import registration_stage
from processing.registration import RegistrationParams
from processing.registration.camera_model import (
    KEY,
    CameraModel,
    CameraModelError,
    camera_model_from_calibration,
    mapping_drift_px,
)
from processing.registration.geometry import DepthGeometry
from processing.registration.metrics import end_point_error

CONFIG = Path(__file__).parent / "configs" / "registration_snapshot.yaml"


@pytest.fixture(scope="module")
def cfg():
    return load_station(CONFIG)


@pytest.fixture(scope="module")
def pairs(cfg):
    world = SimWorld.from_config(cfg)
    return [simulate_pair(world, a, seed=i) for i, a in enumerate((30.0, 150.0, 270.0))]


def true_model(cfg, shift_mm=(0.0, 0.0, 0.0)) -> CameraModel:
    """Test-only: the simulation's camera truth as a stored model (RGB-D frame -> snapshot frame)."""
    truth = station_truth(cfg)
    rel = truth.snapshot_pose.inverse().compose(truth.depth_pose)
    rvec, _ = cv2.Rodrigues(rel.rotation)
    return CameraModel(
        rvec.ravel(),
        rel.translation + np.asarray(shift_mm),
        truth.depth_intrinsics,
        truth.snapshot_intrinsics,
        {"views": 15, "source": "test truth"},
    )


def _inputs(cfg, pairs, calibration):
    return CaptureInputs(
        "cap-test",
        cfg,
        None if calibration is None else StationCalibration(calibration),
        "snapshot",
        views=[SnapshotView(p.angle_deg, p.rgbd, p.spectral) for p in pairs],
    )


# ------------------------------------------------------------------------------ parsing
def test_round_trip_and_errors_name_the_field(cfg):
    m = true_model(cfg)
    back = CameraModel.from_dict(json.loads(json.dumps(m.to_dict())))
    assert np.allclose(back.rvec, m.rvec) and np.allclose(back.tvec_mm, m.tvec_mm)
    assert back.snapshot_intrinsics == m.snapshot_intrinsics and back.info["views"] == 15
    assert camera_model_from_calibration({"rgbd_to_station": {}}) is None
    assert camera_model_from_calibration({KEY: m.to_dict()}).info["source"] == "test truth"
    good = m.to_dict()
    for bad, words in [
        ({**good, "tvec_mm": [1, 2]}, "snapshot_registration.tvec_mm: expected 3"),
        ({**good, "rvec": ["a", 0, 0]}, "snapshot_registration.rvec: not numbers"),
        ({**good, "rvec": [4.0, 0, 0]}, "not a rotation vector"),
        ({k: v for k, v in good.items() if k != "rvec"}, "snapshot_registration.rvec: missing"),
        (
            {**good, "snapshot_intrinsics": {"width": 3}},
            "snapshot_registration.snapshot_intrinsics",
        ),
        ([1, 2], "expected an object"),
    ]:
        with pytest.raises(CameraModelError, match=words.replace(".", r"\.")):
            CameraModel.from_dict(bad)


def test_check_cameras_refuses_other_intrinsics(cfg):
    m = true_model(cfg)
    m.check_cameras(m.rgbd_intrinsics, m.snapshot_intrinsics)
    s = m.snapshot_intrinsics
    with pytest.raises(CameraModelError, match="snapshot_intrinsics: calibrated for 204x108"):
        m.check_cameras(m.rgbd_intrinsics, PinholeIntrinsics(409, 216, s.fx, s.fy, s.cx, s.cy))
    with pytest.raises(CameraModelError, match=r"snapshot_intrinsics\.fx: calibrated 290"):
        m.check_cameras(
            m.rgbd_intrinsics, PinholeIntrinsics(s.width, s.height, 300.0, s.fy, s.cx, s.cy)
        )


def test_mapping_drift_is_zero_for_the_same_pose_and_grows_with_a_shift(cfg, pairs):
    p = pairs[0]
    geom = DepthGeometry(p.rgbd.depth_mm, p.rgbd.intrinsics, p.spectral.intrinsics)
    a, b = true_model(cfg), true_model(cfg, (3.0, 0.0, 0.0))
    assert mapping_drift_px(geom, a.pose, a.pose, p.plant_mask) == pytest.approx(0.0, abs=1e-9)
    drift = mapping_drift_px(geom, a.pose, b.pose, p.plant_mask)
    # 3 mm sideways at ~1 m with fx 290: ~0.9 snapshot px
    assert 0.6 < drift < 1.2, drift
    assert np.isnan(mapping_drift_px(geom, a.pose, b.pose, np.zeros_like(p.plant_mask)))


# ------------------------------------------------------------------------------ the stage
def test_single_view_capture_uses_the_stored_model(cfg, pairs, tmp_path):
    model = true_model(cfg)
    products = run_pipeline(
        _inputs(cfg, pairs[:1], {KEY: model.to_dict()}), tmp_path, ["registration"]
    )
    assert products.errors == {}, products.errors
    rep = products.metrics["registration"]
    assert rep["camera_model"]["stored"] and rep["camera_model"]["used"]
    assert rep["views"][0]["method"] == "sift-demons-depth-calibrated"
    assert "stored_model_below_views" in rep["joint"]["reason"]
    reg = products.data.registrations[0]
    e = end_point_error(reg.mapping(), pairs[0].true_mapping, pairs[0].plant_mask)
    assert e.mean() < 0.15, e.mean()  # the truth through noisy depth; the per-view fit leaves more
    # without the stored model the same view gets its own fit
    own = run_pipeline(_inputs(cfg, pairs[:1], None), tmp_path / "own", ["registration"])
    assert own.metrics["registration"]["views"][0]["method"] == "sift-demons-depth"
    assert own.metrics["registration"]["camera_model"] == {"stored": False, "used": False}


def test_many_views_fit_their_own_model_and_report_drift(cfg, pairs, tmp_path):
    params = RegistrationParams(stored_model_below_views=2, joint_min_views=2)
    near = Products(tmp_path / "a")
    registration_stage(_inputs(cfg, pairs, {KEY: true_model(cfg).to_dict()}), near, params)
    rep = near.metrics["registration"]
    assert rep["joint"]["joint"] and not rep["camera_model"]["used"]
    assert rep["camera_model"]["drift_px"] < 0.5 and "warning" not in rep["camera_model"]
    # the stored model 6 mm off (a camera knocked on its adapter): the capture's own fit says so
    moved = Products(tmp_path / "b")
    registration_stage(
        _inputs(cfg, pairs, {KEY: true_model(cfg, (6.0, 0.0, 0.0)).to_dict()}), moved, params
    )
    cm = moved.metrics["registration"]["camera_model"]
    assert cm["drift_px"] > 1.0 and "recalibrate" in cm["warning"]
    assert near.warnings == {} and "recalibrate" in moved.warnings["registration"][0]


def test_a_target_model_is_used_for_every_capture_and_still_reports_drift(cfg, pairs, tmp_path):
    """A model from ``calibrate registration --target`` is better constrained than a capture's
    own joint fit: used however many views the capture has; the joint fit only reports drift."""
    params = RegistrationParams(stored_model_below_views=2, joint_min_views=2)
    target = CameraModel(
        *true_model(cfg, (6.0, 0.0, 0.0)).pose,
        *(true_model(cfg).rgbd_intrinsics, true_model(cfg).snapshot_intrinsics),
        {"source": "target", "poses": 7},
    )
    products = Products(tmp_path / "t")
    registration_stage(_inputs(cfg, pairs, {KEY: target.to_dict()}), products, params)
    rep = products.metrics["registration"]
    assert rep["camera_model"]["used"] and not rep["joint"]["joint"]
    assert {v["method"] for v in rep["views"]} == {"sift-demons-depth-calibrated"}
    assert rep["camera_model"]["drift_px"] > 1.0 and "recalibrate" in rep["camera_model"]["warning"]


def test_stale_or_malformed_model(cfg, pairs, tmp_path):
    d = true_model(cfg).to_dict()
    stale = {**d, "snapshot_intrinsics": {**d["snapshot_intrinsics"], "width": 409, "height": 216}}
    products = run_pipeline(_inputs(cfg, pairs[:1], {KEY: stale}), tmp_path / "a", ["registration"])
    assert products.errors == {}, products.errors  # the capture's own fit instead, and why
    cm = products.metrics["registration"]["camera_model"]
    assert not cm["used"] and "calibrated for 409x216" in cm["problem"]
    assert "calibrated for 409x216" in products.warnings["registration"][0]
    assert products.metrics["registration"]["views"][0]["method"] == "sift-demons-depth"
    broken = run_pipeline(
        _inputs(cfg, pairs[:1], {KEY: {**d, "tvec_mm": "near"}}), tmp_path / "b", ["registration"]
    )
    assert "snapshot_registration.tvec_mm" in broken.errors["registration"]


# ------------------------------------------------------------------------------ the command
@pytest.fixture(scope="module")
def recorded_capture(cfg, tmp_path_factory):
    from plantfuse_station.acquisition.capture import capture_once

    out = tmp_path_factory.mktemp("regcap")
    result = capture_once(cfg, "plant-a", out, process=False)
    assert result.mcap_path is not None, result.outcome
    return result.mcap_path


def test_calibrate_registration_from_a_recorded_capture(cfg, recorded_capture, tmp_path):
    from plantfuse_station.cli import main

    out = tmp_path / "cal.json"
    out.write_text(json.dumps({"station_id": cfg.station_id, "rgbd_to_station": {"keep": "me"}}))
    args = [
        "calibrate",
        "registration",
        "--config",
        str(CONFIG),
        "--from",
        str(recorded_capture),
        "--out",
        str(out),
    ]
    assert main([*args, "--min-views", "2"]) == 0
    data = json.loads(out.read_text())
    assert data["rgbd_to_station"] == {"keep": "me"} and data["station_id"] == cfg.station_id
    model = CameraModel.from_dict(data[KEY])
    assert model.info["views"] == 3 and str(recorded_capture) in model.info["source"]
    # the fitted pose maps the plant within a fraction of a pixel of the truth
    world = SimWorld.from_config(cfg)
    p = simulate_pair(world, 45.0, seed=7)
    geom = DepthGeometry(p.rgbd.depth_mm, p.rgbd.intrinsics, p.spectral.intrinsics)
    assert mapping_drift_px(geom, model.pose, true_model(cfg).pose, p.plant_mask) < 0.5
    # too few views for the bound: rejected beside it, the current file untouched
    before = out.read_text()
    assert main([*args, "--min-views", "5"]) == 2
    assert out.read_text() == before and (tmp_path / "cal.rejected.json").exists()
    # a calibration of another station is not overwritten
    other = tmp_path / "other.json"
    other.write_text(json.dumps({"station_id": "elsewhere"}))
    assert main([*args[:-1], str(other), "--min-views", "2"]) == 1
    assert json.loads(other.read_text()) == {"station_id": "elsewhere"}


def test_preflight_names_a_malformed_stored_model(cfg, tmp_path):
    from plantfuse_station.acquisition.sequence import check_calibration

    path = tmp_path / "cal.json"

    def check(data):
        path.write_text(json.dumps(data))
        return check_calibration(
            cfg.model_copy(
                update={"processing": cfg.processing.model_copy(update={"calibration": str(path)})}
            )
        )

    good = {"station_id": cfg.station_id, KEY: true_model(cfg).to_dict()}
    ok = check(good)
    assert ok.problem == "" and ok.data[KEY]["views"] == 15
    bad = check({**good, KEY: {**good[KEY], "rvec": [0, 0]}})
    assert (
        bad.data is None and "snapshot_registration.rvec: expected 3 finite numbers" in bad.problem
    )


def test_calibration_commands_name_a_bad_capture_file(tmp_path, capsys):
    from plantfuse_station.cli import main

    garbage = tmp_path / "garbage.mcap"
    garbage.write_bytes(bytes(range(256)) * 8)
    out = tmp_path / "cal.json"
    assert (
        main(
            [
                "calibrate",
                "registration",
                "--config",
                str(CONFIG),
                "--from",
                str(garbage),
                "--out",
                str(out),
            ]
        )
        == 1
    )
    err = capsys.readouterr().err
    assert (
        "cannot read the capture" in err
        and "at byte 0: not an MCAP file" in err
        and not out.exists()
    )
    pushbroom = Path(__file__).parents[1] / "configs" / "pushbroom.sim.yaml"
    assert (
        main(
            [
                "calibrate",
                "gauge",
                "--config",
                str(pushbroom),
                "--from",
                str(tmp_path / "missing.mcap"),
                "--out",
                str(out),
            ]
        )
        == 1
    )
    assert "missing.mcap" in capsys.readouterr().err and not out.exists()
    assert main(["calibrate", "registration", "--config", str(pushbroom), "--out", str(out)]) == 1
    assert "is for snapshot stations" in capsys.readouterr().err


def test_calibration_capture_refuses_hardware_a_running_daemon_owns(tmp_path, monkeypatch, capsys):
    import socket

    from plantfuse_station.cli import main

    real = Path(__file__).parents[1] / "configs" / "pushbroom.real.example.yaml"
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(tmp_path))
    station = load_station(real)
    sock_path = tmp_path / "plantfuse" / f"{station.station_id}.sock"
    sock_path.parent.mkdir(parents=True, exist_ok=True)
    listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    listener.bind(str(sock_path))
    listener.listen(1)
    try:
        assert (
            main(["calibrate", "gauge", "--config", str(real), "--out", str(tmp_path / "cal.json")])
            == 1
        )
    finally:
        listener.close()
    err = capsys.readouterr().err
    assert "the daemon is running this station" in err and "--from" in err
