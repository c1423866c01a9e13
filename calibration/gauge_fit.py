"""Calibration from one gauge capture: corners in the cube and the IR image, then the fits.

Pure function on arrays (the glue that reads a capture is in
:mod:`plantfuse_station.commands.calibrate`). The residuals it reports are those of 000_...'s
Table 3, made honest: every depth-measured gauge corner is carried through the *whole*
calibrated model (depth frame -> camera -> stage position -> u, and v) and compared with where
the corner was found in the cube, per plane; the camera fit's own residuals (gauge -> cube)
and the depth pose's (mm) are reported beside them.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from drivers.geometry import PinholeIntrinsics, Pose

from . import corners as cr
from .fit import (
    GaugeFit,
    RigidFit,
    axis_aligned,
    compose,
    fit_line_camera,
    fit_rigid,
    robust_inliers,
    scan_step,
    stage_position_of_u,
    summarise,
    u_of_stage_position,
)
from .depth_range import (
    SIGNIFICANCE,
    RangeFit,
    RangeSlope,
    bootstrap_range,
    correct_range,
    fit_range_offset,
    fit_range_slope,
)
from .gauge import PLANES, Gauge
from .model import CalibrationError

EY = np.array([0.0, 1.0, 0.0])


@dataclass
class DepthCorners:
    rc: np.ndarray
    ij: np.ndarray
    plane: np.ndarray
    xyz: np.ndarray  # depth-sensor frame, mm
    notes: list[str] = field(default_factory=list)


def cube_corners(cube: np.ndarray, line_positions_mm: np.ndarray, gauge: Gauge) -> cr.GaugeCorners:
    """Gauge corners in the pushbroom cube. The stage's recorded travel fixes the orientation:
    gauge +y is imaged at growing stage positions, one square of travel per gauge square, while a
    square along gauge x is only ``tan(yaw)`` of one (:func:`calibration.corners.identify`).

    The scan step need not equal the across-line pixel footprint (0.4x to 2.5x are handled): the
    contrast image is first stretched so the chessboard's squares are square
    (:func:`calibration.corners.row_aspect`), and the corners found there are mapped back to
    (line, pixel) of the cube."""
    img, _ = cr.contrast_image(cube)
    aspect = cr.row_aspect(img)
    square, (sr, sc) = cr.stretch(img, aspect)
    lat = cr.find_lattice(square)
    if (sr, sc) != (1.0, 1.0):
        scale = np.array([sr, sc])
        lat.rc = (lat.rc + 0.5) / scale - 0.5
        lat.g1, lat.g2 = lat.g1 / scale, lat.g2 / scale
    pos = np.asarray(line_positions_mm, float)
    travel = cr.lattice_travel(lat, stage_position_of_u(lat.rc[:, 0], pos))
    hyps = cr.identify(lat, gauge, travel_per_step=travel)
    if len(hyps) != 1:
        raise CalibrationError(ambiguity_message(hyps))
    found = np.bincount(hyps[0].plane, minlength=2)
    if found.min() == 0:
        lines, pixels = img.shape
        lo, hi = lat.rc.min(0), lat.rc.max(0)
        edge = []
        if lo[1] < 0.5 * lat.spacing_px or hi[1] > pixels - 1 - 0.5 * lat.spacing_px:
            edge.append("the corners reach the line's end")
        if lo[0] < 0.5 * lat.spacing_px or hi[0] > lines - 1 - 0.5 * lat.spacing_px:
            edge.append("the corners reach the scan's start or end")
        raise CalibrationError(
            f"only the {PLANES[int(np.argmax(found))]} plane's corners were identified ({found.max()}; "
            f"{'; '.join(hyps[0].notes) or 'none on the other plane'}); the corners found span pixels "
            f"{lo[1]:.0f}-{hi[1]:.0f} of {pixels} and lines {lo[0]:.0f}-{hi[0]:.0f} of {lines}"
            + (f" ({', '.join(edge)})" if edge else "")
            + ": the whole gauge, both boards, must be in the camera's "
            "view and the scan"
        )
    return hyps[0]


def ambiguity_message(hyps: list[cr.GaugeCorners]) -> str:
    """Why equally good identifications remain, and what would separate them."""
    parts = []
    for h in hyps[1:]:
        sym = cr.symmetry_between(hyps[0].orientation, h.orientation)
        parts.append(
            f"{sym} (score {h.score:g}; separated by {cr.SEPARATED_BY.get(sym, 'no feature of the gauge')})"
        )
    return (
        f"the gauge's orientation in the cube is ambiguous ({len(hyps)} equally good identifications, "
        f"score {hyps[0].score:g}, related by "
        + "; ".join(parts)
        + "): the corners seen do not show "
        "what separates them; make sure the whole gauge, both boards, is in the scan"
    )


def _depth_hypotheses(
    depth_mm: np.ndarray, amplitude: np.ndarray, gauge: Gauge
) -> tuple[cr.Lattice, list]:
    lat = cr.find_lattice(amplitude, depth_mm=depth_mm)
    return lat, cr.identify(lat, gauge, proper=True)


def _complete(
    lat: cr.Lattice,
    gc: cr.GaugeCorners,
    predicted: np.ndarray,
    ij: np.ndarray,
    plane: np.ndarray,
    tol: float = 0.3,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """All lattice corners within ``tol`` squares of a predicted gauge corner (nearest, one to
    one) whose polarity is the one the gauge corner must show (its square colours)."""
    tree = cKDTree(lat.rc)
    dist, idx = tree.query(predicted, k=1)
    ok = (dist < tol * lat.spacing_px) & (
        lat.polarity[idx] == cr._expected_polarity(gc.orientation, ij)
    )
    # one image corner per gauge corner and vice versa
    order = np.argsort(dist)
    used: set[int] = set()
    keep = np.zeros(len(predicted), bool)
    for k in order:
        if ok[k] and idx[k] not in used:
            used.add(int(idx[k]))
            keep[k] = True
    return lat.rc[idx[keep]], ij[keep], plane[keep]


def depth_corners(
    depth_mm: np.ndarray,
    amplitude: np.ndarray,
    intrinsics: PinholeIntrinsics,
    gauge: Gauge,
    stage_position_mm: float,
    camera_rotation: np.ndarray | None = None,
    rotation_fixed: bool = False,
) -> tuple[DepthCorners, RigidFit]:
    """Gauge corners in the ToF IR image with their 3-D points, and the depth pose.

    The gauge looks the same after a half turn; a pinhole view cannot tell the two apart. Of
    two such identifications the one whose sensor orientation is nearest the line camera's is
    taken (000_...'s premise: the sensors are mounted aligned, Fig. 5); each is completed by
    predicting every gauge corner from its pose and matching the lattice (this also finds
    corners whose component was too small or ambiguous to place on its own)."""
    if amplitude is None:
        raise CalibrationError(
            "the depth frame has no IR amplitude image; the gauge corners cannot be found"
        )
    lat, hyps = _depth_hypotheses(depth_mm, amplitude, gauge)
    radius = max(2.0, 0.45 * lat.spacing_px)
    all_ij = np.concatenate([gauge.lattice_ids(p) for p in PLANES])
    all_plane = np.concatenate(
        [np.full(len(gauge.lattice_ids(p)), k) for k, p in enumerate(PLANES)]
    )
    candidates: list[tuple[float, DepthCorners, RigidFit]] = []
    for h in hyps:
        rc, ij, plane = h.rc, h.ij, h.plane
        notes = list(h.notes)
        rig: RigidFit | None = None
        for _ in range(2):
            xyz, ok = cr.depth_points_at(depth_mm, intrinsics, rc, radius)
            if ok.sum() < 6:
                raise CalibrationError(
                    f"only {ok.sum()} gauge corners have valid depth around them"
                )
            g_station = gauge.points_mm(ij[ok], plane[ok]) - stage_position_mm * EY
            rot = None
            if rotation_fixed and rig is not None:
                rot = axis_aligned(rig.pose.rotation)
            rig = fit_rigid(xyz[ok], g_station, rotation=rot)
            # predict every gauge corner and take what the lattice offers
            pts = rig.pose.inverse().apply(
                gauge.points_mm(all_ij, all_plane) - stage_position_mm * EY
            )
            front = pts[:, 2] > 0
            pred = intrinsics.project(pts[front])[:, ::-1]
            rc, ij, plane = _complete(lat, h, pred, all_ij[front], all_plane[front])
        assert rig is not None  # the loop above runs twice and fits it each time
        if len(rc) < 0.5 * len(h.rc):
            notes.append(
                f"orientation {h.orientation.tolist()} rejected: its pose predicts only {len(rc)} corners"
            )
            continue
        xyz, ok = cr.depth_points_at(depth_mm, intrinsics, rc, radius)
        g_station = gauge.points_mm(ij[ok], plane[ok]) - stage_position_mm * EY
        rot = axis_aligned(rig.pose.rotation) if rotation_fixed else None
        rig = fit_rigid(xyz[ok], g_station, rotation=rot)
        angle = np.nan
        if camera_rotation is not None:
            angle = float(
                np.degrees(Rotation.from_matrix(camera_rotation.T @ rig.pose.rotation).magnitude())
            )
        candidates.append((angle, DepthCorners(rc[ok], ij[ok], plane[ok], xyz[ok], notes), rig))
    if not candidates:
        raise CalibrationError("the gauge could not be identified in the depth sensor's IR image")
    candidates.sort(key=lambda c: (np.nan_to_num(c[0], nan=0.0), c[2].rms_mm))
    if len(candidates) > 1:
        candidates[0][1].notes.append(
            f"half-turn ambiguity resolved by sensor alignment: {candidates[0][0]:.1f} deg from the line camera "
            f"against {candidates[1][0]:.1f} deg"
        )
    return candidates[0][1], candidates[0][2]


def calibrate_gauge(
    cube: np.ndarray,
    line_positions_mm: np.ndarray,
    depth_mm: np.ndarray,
    amplitude: np.ndarray,
    depth_intrinsics: PinholeIntrinsics,
    depth_stage_position_mm: float,
    gauge: Gauge,
    station_id: str,
    model: str = "full",
    distortion: bool = True,
) -> GaugeFit:
    """The whole gauge calibration (000_..., section 2.3 and 3.1): corners, fits, residuals;
    ``distortion`` fits the lens's across-track distortion too (:func:`fit_line_camera`)."""
    pos = np.asarray(line_positions_mm, float)
    if cube.shape[0] != len(pos):
        raise CalibrationError(
            f"the cube has {cube.shape[0]} lines but {len(pos)} recorded line positions"
        )
    if depth_mm.shape != amplitude.shape:
        raise CalibrationError(
            f"depth {depth_mm.shape} and amplitude {amplitude.shape} images differ in shape"
        )
    cc = cube_corners(cube, pos, gauge)
    g = gauge.points_mm(cc.ij, cc.plane)
    cam = fit_line_camera(cc.rc[:, 0], cc.rc[:, 1], g, pos, model=model, distortion=distortion)
    dc, rig = depth_corners(
        depth_mm,
        amplitude,
        depth_intrinsics,
        gauge,
        depth_stage_position_mm,
        camera_rotation=cam.pose.rotation,
        rotation_fixed=(model == "axis_aligned"),
    )
    src = dc.xyz[rig.inlier]
    dst = gauge.points_mm(dc.ij[rig.inlier], dc.plane[rig.inlier]) - depth_stage_position_mm * EY
    rng = range_offset(
        src,
        dst,
        rig,
        dc.ij[rig.inlier],
        dc.plane[rig.inlier],
        model == "axis_aligned",
        concave_rings(gauge, dc.ij[rig.inlier], dc.plane[rig.inlier]) == 0,
    )
    if rng.applied:
        xyz = correct_range(
            dc.xyz, rng.fit.offset_mm
        )  # the sensor's offset (the rings' own are the gauge's)
        g_all = gauge.points_mm(dc.ij, dc.plane) - depth_stage_position_mm * EY
        res = g_all - rng.fit.pose.apply(xyz)
        rig = RigidFit(
            rng.fit.pose, res, rig.inlier, float(np.sqrt((res[rig.inlier] ** 2).sum(1).mean()))
        )
    cal = compose(cam, rig, cube.shape[1], scan_step(pos), station_id, depth_intrinsics)
    cal.depth_range_offset_mm = rng.fit.offset_mm if rng.applied else 0.0
    # fusion residuals: depth-measured corners through the calibrated model into the cube
    key_c = {(int(i), int(j), int(p)): k for k, ((i, j), p) in enumerate(zip(cc.ij, cc.plane))}
    key_d = {(int(i), int(j), int(p)): k for k, ((i, j), p) in enumerate(zip(dc.ij, dc.plane))}
    p_star, v_pred, _ = cal.project(cal.depth_points(dc.xyz), depth_stage_position_mm)
    u_pred = u_of_stage_position(p_star, pos)
    rig_res = np.linalg.norm(rig.residuals_mm, axis=1)
    rows = []
    fu, fv = [], []
    for key, k in sorted(key_c.items()):
        row = {
            "plane": PLANES[key[2]],
            "i": key[0],
            "j": key[1],
            "u": float(cc.rc[k, 0]),
            "v": float(cc.rc[k, 1]),
            "camera_du": float(cam.residual_u[k]),
            "camera_dv": float(cam.residual_v[k]),
            "camera_inlier": bool(cam.inlier[k]),
            "du": None,
            "dv": None,
            "inlier": False,
        }
        d = key_d.get(key)
        if d is not None and np.isfinite(u_pred[d]):
            row.update(
                {
                    "x_mm": float(dc.xyz[d, 0]),
                    "y_mm": float(dc.xyz[d, 1]),
                    "z_mm": float(dc.xyz[d, 2]),
                    "du": float(cc.rc[k, 0] - u_pred[d]),
                    "dv": float(cc.rc[k, 1] - v_pred[d]),
                    "ddepth_mm": float(rig_res[d]),
                    "depth_inlier": bool(rig.inlier[d]),
                }
            )
            fu.append(row["du"])
            fv.append(row["dv"])
        rows.append(row)
    if len(fu) < 6:
        raise CalibrationError(
            f"only {len(fu)} gauge corners were found in both the cube and the depth image"
        )
    fused = [row for row in rows if row["du"] is not None]
    agree = robust_inliers(np.array(fu), np.array(fv))
    for row, ok in zip(fused, agree):
        row["inlier"] = bool(row["camera_inlier"] and row["depth_inlier"] and ok)
    summarise(cal, rows)
    from .uncertainty import gauge_uncertainty

    cal.uncertainty = gauge_uncertainty(cam, rig.pose, rng)
    cal.source = "gauge"
    notes = cc.notes + dc.notes + [rng.note]
    return GaugeFit(cal, cam, rig, np.array(fu), np.array(fv), notes)


@dataclass
class RangeOffset:
    """The depth pose refitted with the sensor's range offset (:mod:`calibration.depth_range`)."""

    fit: RangeFit
    offset_sd_mm: float  # the larger of the covariance's and the cluster bootstrap's
    poses: list  # bootstrap poses of the range-corrected fit
    rigid_pose: Pose  # the rigid fit's pose (the offset absorbed)
    applied: bool
    slope: RangeSlope | None = None  # the range error's slope over the gauge (not applied)

    @property
    def note(self) -> str:
        o, sd = self.fit.offset_mm, self.offset_sd_mm
        if self.applied:
            return (
                f"depth range offset {o:+.2f} +- {sd:.2f} mm measured from the gauge's size and corrected "
                f"(the rigid fit's pose moves {np.linalg.norm(self.rigid_pose.translation - self.fit.pose.translation):.2f} mm)"
            )
        return f"depth range offset {o:+.2f} +- {sd:.2f} mm: NOT significant, not applied"

    @property
    def slope_shift_mm(self) -> np.ndarray:
        """How far the depth pose moves (station frame, mm per axis) when the range error's slope
        over the gauge is fitted too: a measured systematic of the applied (offset-only) pose."""
        if self.slope is None:
            return np.zeros(3)
        return np.asarray(self.slope.pose.translation - self.fit.pose.translation, float)


CONCAVE_RINGS = 2  # lower-board corners within this many squares of the cuboid's base: not in the depth pose fit


def concave_rings(
    gauge: Gauge, ij: np.ndarray, plane: np.ndarray, rings: int = CONCAVE_RINGS
) -> np.ndarray:
    """Per corner, how many squares a lower-board corner lies from the cuboid's base (1, 2, ...,
    up to ``rings``), 0 for the rest: where the board meets the cuboid's side the ToF sensor reads
    farther (multipath), by an amount that falls off away from the edge."""
    lo, hi = gauge.hole
    i, j = np.asarray(ij, int).T
    d = np.maximum.reduce([lo - i, i - hi, lo - j, j - hi])
    return np.where((np.asarray(plane) == 0) & (d >= 1) & (d <= rings), d, 0)


def range_offset(
    src: np.ndarray,
    dst: np.ndarray,
    rig: RigidFit,
    ij: np.ndarray,
    plane: np.ndarray,
    hold_rotation: bool,
    use: np.ndarray | None = None,
    samples: int = 200,
    seed: int = 0,
) -> RangeOffset:
    """The depth pose with the sensor's range offset fitted (inlier corners ``src`` -> ``dst``);
    its uncertainty from a bootstrap over blocks of 2 x 2 neighbouring corners per plane. ``use``
    leaves corners out (those next to the cuboid's base, :func:`concave_rings`: their multipath
    depends on the side the sensor sees them from, so it tilts the pose) when enough remain."""
    if use is not None and use.sum() >= max(12, len(use) // 3):
        src, dst, ij, plane = src[use], dst[use], ij[use], plane[use]
    fit = fit_range_offset(src, dst, rig.pose, hold_rotation=hold_rotation)
    clusters = plane * 1_000_000 + (ij[:, 0] // 2) * 1000 + ij[:, 1] // 2
    poses, offsets = bootstrap_range(
        src, dst, fit, clusters, samples, seed, hold_rotation=hold_rotation
    )
    sd = max(fit.offset_sd_mm, float(offsets.std()))
    applied = bool(np.isfinite(sd) and abs(fit.offset_mm) > SIGNIFICANCE * sd)
    slope = fit_range_slope(src, dst, fit, hold_rotation=hold_rotation)
    return RangeOffset(fit, sd, poses, rig.pose, applied, slope)
