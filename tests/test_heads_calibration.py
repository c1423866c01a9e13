"""Per-head and cross-head gauge calibration of a several-head station: each head fitted from the
one gauge scan every head sees, all in the one station frame; the head-to-head consistency of the
gauge corners two heads measured; the calibration file with a section per head."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from calibration.gauge_heads import HeadsCalibration, head_calibration, head_consistency
from calibration.model import CalibrationError
from drivers.geometry import Pose
from drivers.sim.truth import station_truth
from plantfuse_station.config import load_station
from sim_truth import truth_calibration

CONFIGS = Path(__file__).resolve().parent / "configs"
SMALL = CONFIGS / "heads_calibration_small.yaml"
EY = np.array([0.0, 1.0, 0.0])


def _with_corners(cal, depth_pose: Pose, corners: np.ndarray, stage_mm: float):
    """``cal`` with residual rows for gauge corners (platform frame) as its depth sensor at
    ``depth_pose`` measures them with the stage at ``stage_mm``."""
    xyz = depth_pose.inverse().apply(corners - stage_mm * EY)
    cal.residuals = [
        {"plane": "lower", "i": k, "j": 0, "x_mm": x, "y_mm": y, "z_mm": z, "depth_inlier": True}
        for k, (x, y, z) in enumerate(xyz.tolist())
    ]
    return cal


def _truth_heads(stage_mm: float = 12.0):
    cfg = load_station(SMALL)
    truth = station_truth(cfg)
    rng = np.random.default_rng(1)
    corners = np.column_stack(
        [rng.uniform(60, 240, 40), rng.uniform(20, 220, 40), rng.choice([3.0, 18.0], 40)]
    )
    cals = {
        n: _with_corners(
            truth_calibration(cfg.for_head(n)), truth.heads[n].depth_pose, corners, stage_mm
        )
        for n in cfg.head_names()
    }
    return cfg, cals


def test_consistency_is_zero_for_exact_heads_and_measures_an_offset() -> None:
    _, cals = _truth_heads()
    c = head_consistency(cals, {"top": 12.0, "side": 12.0})
    assert list(c) == ["top/side"]
    assert c["top/side"]["n"] == 40
    assert c["top/side"]["max_mm"] < 1e-6
    # a side depth pose 0.8 mm off along x: every shared corner 0.8 mm apart
    side = cals["side"]
    side.depth_pose_station = Pose(
        side.depth_pose_station.rotation, side.depth_pose_station.translation + [0.8, 0.0, 0.0]
    )
    c = head_consistency(cals, {"top": 12.0, "side": 12.0})
    assert c["top/side"]["median_mm"] == pytest.approx(0.8, abs=1e-6)
    # the stage position of each head's depth frames is taken into account
    c = head_consistency(cals, {"top": 12.0, "side": 13.0})
    assert c["top/side"]["median_mm"] > 1.0


def test_no_common_corner_says_so() -> None:
    _, cals = _truth_heads()
    cals["side"].residuals = [dict(r, i=r["i"] + 100) for r in cals["side"].residuals]
    c = head_consistency(cals, {"top": 12.0, "side": 12.0})
    assert c["top/side"]["n"] == 0 and np.isnan(c["top/side"]["median_mm"])


def test_file_has_a_section_per_head_and_reads_as_one_head(tmp_path) -> None:
    _, cals = _truth_heads()
    heads = HeadsCalibration(cals, head_consistency(cals, {"top": 12.0, "side": 12.0}))
    doc = json.loads(json.dumps(heads.to_dict()))
    assert doc["head"] == "top" and list(doc["heads"]) == ["side"]
    assert doc["head_consistency"]["top/side"]["n"] == 40
    # the top level is the primary head's calibration, as a one-head file
    from calibration.model import PushbroomCalibration

    top = PushbroomCalibration.from_dict(doc)
    assert top.focal_length_px == cals["top"].focal_length_px
    side = head_calibration(doc, "side")
    assert np.allclose(side.camera_pose_station.matrix(), cals["side"].camera_pose_station.matrix())
    assert head_calibration(doc, None).focal_length_px == top.focal_length_px
    again = HeadsCalibration.from_dict(doc)
    assert list(again.heads) == ["top", "side"]
    with pytest.raises(CalibrationError, match="no calibration for head 'front'"):
        head_calibration(doc, "front")
    doc["heads"]["side"] = []
    with pytest.raises(CalibrationError, match="heads.side"):
        head_calibration(doc, "side")


@pytest.mark.slow
@pytest.mark.timeout(1200)
def test_each_head_fitted_from_one_gauge_scan_against_the_truth() -> None:
    """The scorer: every head's fitted poses against the simulator's truth, and the head-to-head
    consistency on the gauge corners both depth sensors measured (~3 min on a loaded machine)."""
    from plantfuse_station.acquisition.station import simulated_gauge_capture_heads
    from plantfuse_station.commands.calibrate_heads import fit_heads

    cfg = load_station(SMALL)
    heads, _ = fit_heads(cfg, simulated_gauge_capture_heads(cfg))
    truth = station_truth(cfg)
    assert list(heads.heads) == ["top", "side"]
    for name, cal in heads.heads.items():
        th = truth.heads[name]
        assert max(cal.rms_u_px, cal.rms_v_px) < 0.2, name
        # the depth sensor's pose in the station frame: what fusion carries points through
        assert np.linalg.norm(cal.depth_pose_station.translation - th.depth_pose.translation) < 3.0
        drot = cal.depth_pose_station.inverse().compose(th.depth_pose).as_rotvec()
        assert np.degrees(np.linalg.norm(drot)) < 0.5, name
        crot = cal.camera_pose_station.inverse().compose(th.line_camera_pose).as_rotvec()
        assert np.degrees(np.linalg.norm(crot)) < 1.5, name
        f_true = th.line_camera_optics.focal_length_px
        assert abs(cal.focal_length_px - f_true) / f_true < 0.03, name
    c = heads.consistency["top/side"]
    assert c["n"] > 50
    assert c["median_mm"] < 1.0 and c["max_mm"] < 3.0


def test_shipped_two_head_calibration_against_the_truth() -> None:
    """The scorer of calibrations/pushbroom-two-heads-sim-01.json (made by `plantfuse calibrate
    gauge --direct-sim` at full size): each head's poses against the simulator's truth, in the one
    station frame, and its recorded head-to-head consistency."""
    root = Path(__file__).resolve().parents[1]
    cfg = load_station(root / "configs" / "pushbroom-two-heads.sim.yaml")
    path = cfg.resolve(cfg.processing.calibration)
    doc = json.loads(Path(path).read_text())
    heads = HeadsCalibration.from_dict(doc, str(path))
    assert list(heads.heads) == ["top", "side"]
    truth = station_truth(cfg)
    for name, cal in heads.heads.items():
        th = truth.heads[name]
        assert cal.station_id == cfg.station_id
        assert max(cal.rms_u_px, cal.rms_v_px) < 0.1, name
        assert np.linalg.norm(cal.depth_pose_station.translation - th.depth_pose.translation) < 1.5
        assert (
            np.linalg.norm(cal.camera_pose_station.translation - th.line_camera_pose.translation)
            < 2.5
        ), name
        crot = cal.camera_pose_station.inverse().compose(th.line_camera_pose).as_rotvec()
        assert np.degrees(np.linalg.norm(crot)) < 0.2, name
        f_true = th.line_camera_optics.focal_length_px
        assert abs(cal.focal_length_px / f_true - 1) < 0.005, name
    c = heads.consistency["top/side"]
    assert c["n"] > 200 and c["median_mm"] < 0.7 and c["max_mm"] < 4.0
