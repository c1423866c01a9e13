"""The depth sensor's range offset, measured on the gauge together with the depth pose.

A time-of-flight sensor reads every distance with a systematic error that varies slowly with the
distance (the "wiggling" of the phase measurement; a datasheet states its size, ~1 mm, not its
value). Over the gauge's depth span (the board and the cuboid's top, 50 mm) it is close to a
constant offset ``delta`` of the z-depth. A rigid fit of the depth corners (000_..., section 2.3)
cannot see it as such: it moves the pose by ``delta`` along the sensor's axis instead. It still
shows, because a point is measured along its pixel's ray -- ``p = ray * z`` -- so an offset of z
scales the whole gauge about the sensor's centre by ``(z + delta) / z``: 200 mm of board read 1 mm
too near come out 0.3 mm too small. With the sensor's intrinsics known (the factory's, or
``calibrate intrinsics --camera depth``) the gauge's known size fixes the scale, and with it
``delta``, apart from the pose:

    g = R (p * (z - delta) / z) + t

(7 parameters; with the axis-aligned model R is held). The fit is robust (soft-L1); the offset is
applied only where it exceeds twice its uncertainty, as every other calibrated quantity.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from drivers.geometry import Pose

SIGNIFICANCE = 2.0  # an offset is applied when |delta| exceeds this many standard uncertainties


def correct_range(points_depth: np.ndarray, offset_mm: float | np.ndarray) -> np.ndarray:
    """Depth-frame points (n, 3) with the range offset removed: each moved along its own ray so
    that its z-depth becomes ``z - offset_mm`` (one offset, or one per point). Points with z <= 0
    or non-finite stay as they are."""
    p = np.asarray(points_depth, float)
    if np.isscalar(offset_mm) and not offset_mm:
        return p
    z = p[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        scale = np.where(np.isfinite(z) & (z > 0), (z - offset_mm) / z, 1.0)
    return p * scale[..., None]


@dataclass
class RangeFit:
    """The depth pose and range offset fitted together."""

    pose: Pose  # depth sensor -> gauge/station frame, for range-corrected points
    offset_mm: float  # measured z-depth offset (measured = true + offset)
    offset_sd_mm: float  # its standard uncertainty (least-squares covariance)
    residuals_mm: np.ndarray  # (n, 3) dst - pose(corrected src)
    rms_mm: float

    @property
    def significant(self) -> bool:
        return bool(abs(self.offset_mm) > SIGNIFICANCE * self.offset_sd_mm)


# parameters: [rotation vector (3, relative to the start; absent when the rotation is held), t (3), delta]
def _pose(x: np.ndarray, r0: np.ndarray) -> Pose:
    rot = r0 if len(x) == 4 else Rotation.from_rotvec(x[:3]).as_matrix() @ r0
    return Pose(rot, np.asarray(x[-4:-1], float).copy())


def _residuals(x: np.ndarray, src: np.ndarray, dst: np.ndarray, r0: np.ndarray) -> np.ndarray:
    pose = _pose(x, r0)
    return (correct_range(src, x[-1]) @ pose.rotation.T + pose.translation - dst).ravel()


def _start(pose: Pose, offset_mm: float, hold_rotation: bool) -> tuple[np.ndarray, np.ndarray]:
    """Start vector and its scales (rotation in rad, mm)."""
    x = np.r_[np.asarray(pose.translation, float), offset_mm]
    scale = np.ones(4)
    if not hold_rotation:
        x, scale = np.r_[np.zeros(3), x], np.r_[np.full(3, 1e-3), scale]
    return x, scale


def fit_range_offset(
    src: np.ndarray,
    dst: np.ndarray,
    pose0: Pose,
    hold_rotation: bool = False,
    f_scale_mm: float = 1.0,
) -> RangeFit:
    """Depth pose and range offset from depth-frame corner points ``src`` and their gauge points
    ``dst`` (station frame at the depth frame's stage position), started from the rigid fit
    ``pose0``; ``hold_rotation`` keeps ``pose0``'s rotation (the axis-aligned model)."""
    src, dst = np.asarray(src, float), np.asarray(dst, float)
    r0 = np.asarray(pose0.rotation, float)
    x0, scale = _start(pose0, 0.0, hold_rotation)
    res = least_squares(
        _residuals, x0, args=(src, dst, r0), loss="soft_l1", f_scale=f_scale_mm, x_scale=scale
    )
    jac = res.jac
    s2 = float((res.fun**2).sum() / max(res.fun.size - len(x0), 1))
    try:
        cov = np.linalg.inv(jac.T @ jac) * s2
        sd = float(np.sqrt(max(cov[-1, -1], 0.0)))
    except np.linalg.LinAlgError:
        sd = float("inf")
    r = res.fun.reshape(-1, 3)
    return RangeFit(_pose(res.x, r0), float(res.x[-1]), sd, r, float(np.sqrt((r**2).sum(1).mean())))


@dataclass
class RangeSlope:
    """The local slope of the sensor's range error over the gauge's depth span, fitted with the
    pose and offset (see :func:`fit_range_slope`)."""

    slope: float  # measured z-depth error per mm of z-depth, about ``z_ref_mm``
    slope_sd: float  # its standard uncertainty (least-squares covariance)
    z_ref_mm: float  # the z-depth the slope is taken about (the corners' median)
    pose: Pose  # the depth pose fitted with offset and slope
    offset_mm: float  # the offset at ``z_ref_mm`` fitted with the slope

    @property
    def significant(self) -> bool:
        return bool(abs(self.slope) > SIGNIFICANCE * self.slope_sd)


def _residuals_slope(
    x: np.ndarray, src: np.ndarray, dst: np.ndarray, r0: np.ndarray, z_ref: float
) -> np.ndarray:
    pose = _pose(x[:-1], r0)
    z = src[:, 2]
    offset = x[-2] + x[-1] * (z - z_ref)  # per point: offset plus slope x depth from z_ref
    return (correct_range(src, offset) @ pose.rotation.T + pose.translation - dst).ravel()


def fit_range_slope(
    src: np.ndarray,
    dst: np.ndarray,
    fit: RangeFit,
    hold_rotation: bool = False,
    f_scale_mm: float = 1.0,
) -> RangeSlope:
    """The range error's slope over the gauge's depth span, fitted with the pose and offset.

    The ToF's wiggling error is a slow oscillation of the range error with distance (period ~1 m,
    amplitude ~1 mm): over the gauge's 50 mm it is an offset plus a slope of up to ~0.007 mm/mm,
    which stretches the measured gauge along the sensor's rays by up to ~0.35 mm between the board
    and the cuboid's top. The gauge's known plane spacing measures that stretch:

        g = R (p * (z - delta - beta (z - z_ref)) / z) + t

    The slope describes only the gauge's span, not the range a plant fills (the wiggle turns
    within a period), so it is not applied to the measured points: the difference it makes to the
    depth pose is a measured systematic of the offset-only fit (:mod:`calibration.uncertainty`)."""
    src, dst = np.asarray(src, float), np.asarray(dst, float)
    z_ref = float(np.median(src[:, 2]))
    r0 = np.asarray(fit.pose.rotation, float)
    x0, scale = _start(fit.pose, fit.offset_mm, hold_rotation)
    # the slope's scale: its effect over the gauge's ~50 mm of depth, per mm
    x0, scale = np.r_[x0, 0.0], np.r_[scale, 1e-3]
    res = least_squares(
        _residuals_slope,
        x0,
        args=(src, dst, r0, z_ref),
        loss="soft_l1",
        f_scale=f_scale_mm,
        x_scale=scale,
    )
    s2 = float((res.fun**2).sum() / max(res.fun.size - len(x0), 1))
    try:
        sd = float(np.sqrt(max((np.linalg.inv(res.jac.T @ res.jac) * s2)[-1, -1], 0.0)))
    except np.linalg.LinAlgError:
        sd = float("inf")
    return RangeSlope(float(res.x[-1]), sd, z_ref, _pose(res.x[:-1], r0), float(res.x[-2]))


def bootstrap_range(
    src: np.ndarray,
    dst: np.ndarray,
    fit: RangeFit,
    clusters: np.ndarray,
    n: int = 200,
    seed: int = 0,
    hold_rotation: bool = False,
) -> tuple[list[Pose], np.ndarray]:
    """Cluster bootstrap of :func:`fit_range_offset`: ``clusters`` (n,) labels neighbouring corners
    (their errors are not independent: a surface's multipath, the depth noise's spatial
    correlation), whole clusters are resampled with replacement and the parameters refitted by one
    Gauss-Newton step from the solution (the residuals are small against the lever arms, so one
    step is the refit to well below the spread). Returns the poses and the offsets."""
    src, dst = np.asarray(src, float), np.asarray(dst, float)
    rng = np.random.default_rng(seed)
    labels, inverse = np.unique(clusters, return_inverse=True)
    r0 = np.asarray(fit.pose.rotation, float)
    x0, scale = _start(fit.pose, fit.offset_mm, hold_rotation)
    r = _residuals(x0, src, dst, r0).reshape(-1, 3)
    flat_jac = np.empty((r.size, len(x0)))
    for k in range(len(x0)):  # central differences at the solution
        h = np.zeros(len(x0))
        h[k] = 1e-4 * scale[k]
        flat_jac[:, k] = (_residuals(x0 + h, src, dst, r0) - _residuals(x0 - h, src, dst, r0)) / (
            2 * h[k]
        )
    jac = flat_jac.reshape(len(src), 3, len(x0))
    poses, offsets = [], []
    for _ in range(n):
        w = np.bincount(rng.integers(0, len(labels), len(labels)), minlength=len(labels))[
            inverse
        ].astype(float)
        jw = (jac * w[:, None, None]).reshape(-1, len(x0))
        step = np.linalg.lstsq(flat_jac.T @ jw, -(jw.T @ r.ravel()), rcond=None)[0]
        x = x0 + step
        poses.append(_pose(x, r0))
        offsets.append(float(x[-1]))
    return poses, np.array(offsets)
