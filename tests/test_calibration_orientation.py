"""Gauge identification at any camera orientation a bracket allows: the stage's recorded travel,
not a sign test on a lattice step, tells gauge y from gauge x (a camera yawed 0.9 deg used to be
refused as ambiguous), at the slow and fast ends of the line rates."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import calibration_truth as truth
from calibration import corners as cr
from calibration.gauge import Gauge
from calibration.gauge_fit import ambiguity_message
from calibration.model import CalibrationError
from plantfuse_station.acquisition.station import simulated_gauge_capture as simulate_gauge_capture
from plantfuse_station.commands.calibrate import calibrate_inputs
from test_calibration_sim import small_cfg

NOMINAL_DEG = (179.6, 0.35, -0.5)  # the small station's line camera rotation


@pytest.mark.parametrize(
    "yaw_deg,frame_rate_hz",
    [
        (0.9, 30.0),
        (-0.9, 90.0),  # ~17 s each on a quiet machine
        pytest.param(2.0, 90.0, marks=pytest.mark.slow),
        pytest.param(-2.0, 30.0, marks=pytest.mark.slow),
    ],
)
def test_a_yawed_camera_calibrates_at_slow_and_fast_line_rates(yaw_deg, frame_rate_hz) -> None:
    rx, ry, rz = NOMINAL_DEG
    cfg = small_cfg(
        **{
            "devices.line_camera.pose.rotation_deg": [rx, ry, rz + yaw_deg],
            "devices.line_camera.frame_rate_hz": frame_rate_hz,
            "devices.line_camera.integration_ms": min(12.0, 900.0 / frame_rate_hz),
        }
    )
    cal = calibrate_inputs(simulate_gauge_capture(cfg), cfg).calibration
    pose, f, _ = truth.true_camera(cfg)
    assert abs(cal.focal_length_px / f - 1) < 3e-3
    err_deg = np.degrees(
        Rotation.from_matrix(cal.camera_pose_station.rotation.T @ pose.rotation).magnitude()
    )
    assert err_deg < 0.1, err_deg
    assert cal.rms_u_px < 0.3 and cal.rms_v_px < 0.3


def _synthetic_lattice(
    yaw_deg: float, line_step_mm: float = 0.5, px_per_mm: float = 3.0, rows_forward: bool = True
) -> tuple[cr.Lattice, np.ndarray, Gauge]:
    """The gauge's corners as a pushbroom camera yawed by ``yaw_deg`` sees them: the row is the
    stage position at imaging (``y + tan(yaw) x``) over the line step, the column ``x`` in pixels;
    the lattice indexed as :func:`calibration.corners.link` would (g1 the row-like step)."""
    g = Gauge()
    t = np.tan(np.radians(yaw_deg))
    rows, cols, ab, comp, pol = [], [], [], [], []
    for k, plane in enumerate(("lower", "upper")):
        ij = g.lattice_ids(plane)
        xy = g.points_mm(ij, plane)[:, :2]
        p = (
            xy[:, 1] + t * xy[:, 0] + (0.0 if k == 0 else 4.0)
        )  # the upper plane is imaged a little off
        rows.append((p if rows_forward else 400.0 - p) / line_step_mm)
        cols.append(xy[:, 0] * px_per_mm)
        ab.append(np.column_stack([ij[:, 1] if rows_forward else -ij[:, 1], ij[:, 0]]))
        comp.append(np.full(len(ij), k))
        # polarity +1 where the g1 + g2 diagonal is bright: gauge (+1, +1) when i + j is even
        pol.append(np.where((ij.sum(1) % 2 == 0) == rows_forward, 1, -1))
    rc = np.column_stack([np.concatenate(rows), np.concatenate(cols)])
    g1 = np.array([10.0 / line_step_mm, 0.0]) * (1 if rows_forward else -1)
    g2 = np.array([10.0 * t / line_step_mm, 10.0 * px_per_mm])
    lat = cr.Lattice(
        rc,
        np.concatenate(ab),
        np.concatenate(comp),
        np.concatenate(pol),
        g1 * (1 if rows_forward else -1),
        g2,
        10.0 * px_per_mm,
    )
    positions = np.concatenate(rows) * line_step_mm
    return lat, (positions if rows_forward else 400.0 - positions), g


@pytest.mark.parametrize("yaw_deg", [-0.9, 2.0, 20.0])
def test_travel_per_square_leaves_one_identification(yaw_deg) -> None:
    lat, positions, g = _synthetic_lattice(yaw_deg)
    travel = cr.lattice_travel(lat, positions)
    # one lattice step along the travel is one square; across it, tan(yaw) of one
    np.testing.assert_allclose(travel, [10.0, 10.0 * np.tan(np.radians(yaw_deg))], atol=1e-9)
    hyps = cr.identify(lat, g, travel_per_step=travel)
    assert len(hyps) == 1
    assert len(hyps[0]) == 240 + 81
    # the identification puts every corner on its own gauge corner
    true_ij = np.concatenate([g.lattice_ids("lower"), g.lattice_ids("upper")])
    assert (hyps[0].ij == true_ij).all()


def test_without_the_travel_the_mirror_is_as_good_and_the_message_says_what_separates() -> None:
    lat, positions, g = _synthetic_lattice(0.9)
    hyps = cr.identify(lat, g)
    syms = {cr.symmetry_between(hyps[0].orientation, h.orientation) for h in hyps[1:]}
    assert len(hyps) == 4 and "a half turn about the gauge's centre" in syms
    assert "a mirror about the gauge's x = y diagonal" in syms
    msg = ambiguity_message(hyps)
    assert "4 equally good identifications" in msg and "the stage travel per gauge square" in msg
    assert "the stage direction" in msg


def test_a_wrong_square_size_is_named() -> None:
    lat, positions, _ = _synthetic_lattice(0.9)
    wrong = Gauge(square_mm=12.5)
    with pytest.raises(CalibrationError, match=r"10.00 mm and 0.16 mm of travel.*12.5 mm square"):
        cr.identify(lat, wrong, travel_per_step=cr.lattice_travel(lat, positions))
