"""Standard uncertainties of the gauge calibration's quantities.

* the line camera (focal length, principal point, across-track distortion k1, centre, rotation):
  the least-squares covariance ``inv(J^T J) s^2`` at the solution (:func:`calibration.fit.covariance_at`);
* the depth sensor's pose and range offset (:mod:`calibration.depth_range`): a bootstrap of
  their joint fit over blocks of neighbouring depth corners (neighbours share errors); where the
  offset is not significant and so not applied, the pose it would have moved by is added in
  quadrature (a systematic term measured on the same data), and so is the pose shift that the
  range error's slope over the gauge's depth span makes (:func:`calibration.depth_range.fit_range_slope`:
  fitted, not applied);
* the depth-to-camera transform, composed of the two: Monte Carlo, camera parameters drawn from
  their covariance and depth poses from the bootstrap.

Apart from the range offset, which is fitted, these are the statistical uncertainties of the
data the fit saw: a systematic error common to every corner that the model lacks (a biased depth
scale, i.e. wrong depth intrinsics) does not show in them.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from drivers.geometry import Pose

from .fit import LineCameraFit


def _camera_pose(params: np.ndarray, cam: LineCameraFit) -> Pose:
    if cam.model == "axis_aligned":
        return Pose(cam.pose.rotation, params[:3])
    return Pose(Rotation.from_rotvec(params[:3]).as_matrix(), params[3:6])


def _index(cam: LineCameraFit) -> dict[str, Any]:
    if cam.model == "axis_aligned":
        return {"centre": slice(0, 3), "rotation": None, "f": 3, "cv": 4, "k1": 5}
    return {"centre": slice(3, 6), "rotation": slice(0, 3), "f": 6, "cv": 7, "k1": 8}


def _rot_sd_deg(poses: list[Pose], ref: Pose) -> list[float]:
    rv = np.array([Rotation.from_matrix(ref.rotation.T @ p.rotation).as_rotvec() for p in poses])
    return [float(x) for x in np.degrees(rv.std(0))]


def gauge_uncertainty(
    cam: LineCameraFit, depth_pose: Pose, depth: Any, samples: int = 200, seed: int = 0
) -> dict[str, Any]:
    """Standard uncertainties (1 sigma) of the gauge calibration's quantities, in the units of the
    calibration file (px, mm, degrees; rotations as the spread of small rotation vectors).

    ``depth`` is the depth pose refitted with the range offset
    (:class:`calibration.gauge_fit.RangeOffset`): its cluster bootstrap gives the depth pose's
    spread, and where the offset was not applied (not significant) the distance between the
    applied rigid pose and the range-corrected one is added in quadrature, as a measured
    systematic term."""
    boots: list[Pose] = depth.poses
    bias = np.asarray(depth_pose.translation, float) - np.asarray(depth.fit.pose.translation, float)
    # the range error's slope over the gauge, not in the applied model: the pose shift it makes
    slope_shift = np.asarray(getattr(depth, "slope_shift_mm", np.zeros(3)), float)
    out: dict[str, Any] = {
        "method": "camera: least-squares covariance inv(J^T J) s^2; depth pose and range "
        f"offset: bootstrap of their joint fit over blocks of 2 x 2 corners "
        f"({len(boots)} resamplings), the unapplied range offset's effect and the pose shift "
        "of the range error's slope over the gauge (fitted, not applied) added; "
        "depth_to_camera: Monte Carlo of the two",
        "samples": len(boots),
    }
    idx = _index(cam)
    cov = cam.covariance
    cam_ok = cov is not None and cam.params is not None and np.isfinite(cov).all()
    if cam_ok:
        assert cov is not None and cam.params is not None
        sd = np.sqrt(np.maximum(np.diag(cov), 0.0))
        out["focal_length_px"] = float(sd[idx["f"]])
        out["principal_point_px"] = float(sd[idx["cv"]])
        if len(cam.params) > idx["k1"]:
            out["across_track_k1"] = float(sd[idx["k1"]])
        out["camera_centre_mm"] = [float(x) for x in sd[idx["centre"]]]
        if idx["rotation"] is not None:
            out["camera_rotation_deg"] = [float(x) for x in np.degrees(sd[idx["rotation"]])]
    spread = np.std([p.translation for p in boots], axis=0)
    out["depth_translation_mm"] = [float(x) for x in np.sqrt(spread**2 + bias**2 + slope_shift**2)]
    out["depth_rotation_deg"] = _rot_sd_deg(boots, depth.fit.pose)
    out["depth_range_offset_mm"] = float(depth.offset_sd_mm)
    sl = getattr(depth, "slope", None)
    if sl is not None:  # the measured systematic, with what it is
        out["depth_range_slope"] = {
            "slope_mm_per_mm": float(sl.slope),
            "sd_mm_per_mm": float(sl.slope_sd),
            "z_ref_mm": float(sl.z_ref_mm),
            "depth_pose_shift_mm": [float(x) for x in slope_shift],
            "applied": False,
        }
    if cam_ok:
        assert cov is not None and cam.params is not None
        rng = np.random.default_rng(seed + 1)
        draws = rng.multivariate_normal(cam.params, cov, size=len(boots), method="eigh")
        ref = cam.pose.inverse().compose(depth.fit.pose)
        d2c = [_camera_pose(x, cam).inverse().compose(b) for x, b in zip(draws, boots)]
        rt = cam.pose.rotation.T
        spread_cam = np.std([p.translation for p in d2c], axis=0)
        out["depth_to_camera_translation_mm"] = [
            float(x) for x in np.sqrt(spread_cam**2 + (rt @ bias) ** 2 + (rt @ slope_shift) ** 2)
        ]
        out["depth_to_camera_rotation_deg"] = _rot_sd_deg(d2c, ref)
    return out


def describe(u: dict[str, Any]) -> list[str]:
    """Printable lines of :func:`gauge_uncertainty`'s figures."""

    def v(x: Any) -> str:
        return "[" + ", ".join(f"{a:.3g}" for a in x) + "]" if isinstance(x, list) else f"{x:.3g}"

    names = {
        "focal_length_px": "focal length (px)",
        "principal_point_px": "principal point (px)",
        "across_track_k1": "distortion k1",
        "camera_centre_mm": "camera centre (mm)",
        "camera_rotation_deg": "camera rotation (deg)",
        "depth_translation_mm": "depth position (mm)",
        "depth_rotation_deg": "depth rotation (deg)",
        "depth_range_offset_mm": "depth range offset (mm)",
        "depth_to_camera_translation_mm": "depth->camera t (mm)",
        "depth_to_camera_rotation_deg": "depth->camera rotation (deg)",
    }
    lines = [f"  +- {label}: {v(u[k])}" for k, label in names.items() if k in u]
    sl = u.get("depth_range_slope")
    if isinstance(sl, dict) and "slope_mm_per_mm" in sl:
        lines.append(
            f"  depth range slope over the gauge: {sl['slope_mm_per_mm']:+.4f} +- "
            f"{sl['sd_mm_per_mm']:.4f} mm/mm (not applied; it would move the depth pose by "
            f"{v(sl['depth_pose_shift_mm'])} mm, counted in the depth position's uncertainty)"
        )
    return lines
