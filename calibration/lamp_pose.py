"""Lamp position and spectral-camera pose fitted together to the hemispheres' images
(001_..., "Experimental setup": PTFE hemispheres of known diameter on the reference rig).

:func:`calibration.lamps.fit_lamp` takes the camera's pose as given, and the lamp it finds is as
good as that pose: a ray that lands ``delta`` mm off on a hemisphere of radius ``r`` turns the
normal by ``delta / r`` rad, which moves a lamp ``D`` mm away by ``D * delta / r`` (a 2.5 mm pose
error, 600 mm from the lamp: ~30 mm at worst). The hemispheres themselves pin the pose: their
centres are known in the depth frame (:func:`calibration.lamps.find_spheres`, ~0.3 mm), and in the
spectral image each is a bright disc on a dark board whose outline (the sphere's limb above, its
equator on the board below) is sharp to a fraction of a pixel. So the image is rendered from the
model, analysis by synthesis, and everything fitted at once:

    I(pixel) = a_g * c(pixel) * max(0, N . (L - P)) / |L - P|^3 + b_g * (1 - c(pixel))

where ``P`` and ``N`` are where the pixel's ray (camera pose ``T``: camera -> depth frame) meets the
hemisphere, ``c`` is the pixel's coverage by the hemisphere (a one-pixel ramp across the limb and
the equator, so the outline moves smoothly with ``T``), ``a_g`` the scale of rig position ``g``
(lamp power, albedo, exposure) and ``b_g`` its board level. ``T`` (6 parameters, from the
registration camera model as the start), ``L`` (3) are fitted by least squares with a soft-L1 loss
and the outliers (a shadow cast by a neighbouring hemisphere, the board's edge, the specular
lobe) cut at 4 robust sigmas; ``a_g`` and ``b_g`` are solved in closed form at every step
(variable projection).

The board's normal (the equator's plane) is the plane through the hemispheres' centres
(:func:`calibration.lamps.find_spheres`): the depth's own plane fit of the black board came out
1-1.4 deg off on the realistic sim, and that tilt of the equator outline alone biased the lamp by
~10 mm. On the realistic sim (4 rig positions, 5 depth frames) the lamp lands 0.6-0.7 mm from the
truth, against 11-12 mm with the pose held at the registration model's (``python -m benchmarks
lens``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from drivers.geometry import PinholeIntrinsics, Pose

from .lamps import Sphere
from .model import CalibrationError


@dataclass
class HemisphereView:
    """One rig position seen by the spectral camera under one lamp (depth frame)."""

    image: np.ndarray  # (H, W) linear signal above dark per ms; NaN where saturated
    spheres: list[Sphere]
    board_normal: np.ndarray  # unit normal of the rig's board, toward the depth camera
    group: int  # rig position index


@dataclass
class _Pixels:
    rays: np.ndarray  # (n, 3) unit, camera frame
    value: np.ndarray  # (n,)
    centre: np.ndarray  # (n, 3) the sphere the pixel is assigned to
    radius: np.ndarray  # (n,)
    up: np.ndarray  # (n, 3) board normal
    group: np.ndarray  # (n,) index into the groups
    sphere: np.ndarray  # (n,) index of its hemisphere over all rig positions
    all_centres: np.ndarray  # (n, k, 3) every hemisphere of the pixel's rig position
    all_radii: np.ndarray  # (n, k)


@dataclass
class JointLampFit:
    position: np.ndarray  # lamp, depth frame, mm
    camera_pose: Pose  # spectral camera -> depth frame
    pose_shift_mm: float  # how far the camera's centre moved from the start
    pose_turn_deg: float  # how far it turned
    rms_relative: float  # residual RMS / mean hemisphere signal
    pixels: int
    # the lamp's standard uncertainty (mm, depth-frame axes) from the fit's covariance: a lower
    # bound (neighbouring pixels' residuals are correlated)
    position_sigma_mm: np.ndarray | None = None


def _select(
    views: list[HemisphereView], intr: PinholeIntrinsics, pose0: Pose, margin_px: float
) -> _Pixels:
    """The pixels within ``margin_px`` of a hemisphere's outline or inside it (seen from
    ``pose0``), each assigned to the hemisphere it sees (the nearest where two overlap) or, off
    them, to the one whose outline is nearest."""
    cols, rows = np.meshgrid(
        np.arange(intr.width, dtype=float), np.arange(intr.height, dtype=float)
    )
    rays = intr.rays_at(cols, rows).reshape(-1, 3)
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    f = 0.5 * (intr.fx + intr.fy)
    parts: list[tuple[np.ndarray, ...]] = []
    first = 0  # index of the view's first hemisphere over all views
    for gi, v in enumerate(views):
        if v.image.shape != (intr.height, intr.width):
            raise CalibrationError(
                f"rig position {v.group}: image {v.image.shape} is not the camera's "
                f"{intr.height} x {intr.width}"
            )
        if not v.spheres:
            continue
        val = np.asarray(v.image, float).reshape(-1)
        ok = np.flatnonzero(np.isfinite(val))
        score = np.empty((len(ok), len(v.spheres)))
        depth = np.empty_like(score)
        for k, s in enumerate(v.spheres):
            one = _Pixels(
                rays[ok],
                val[ok],
                np.tile(s.centre, (len(ok), 1)),
                np.full(len(ok), s.radius),
                np.tile(v.board_normal, (len(ok), 1)),
                np.zeros(len(ok), int),
                np.zeros(len(ok), int),
                np.empty((0, 0, 3)),
                np.empty((0, 0)),
            )
            score[:, k], depth[:, k] = _edge_px(one, pose0, f)
        inside = score > 0.5
        k = np.where(
            inside.any(axis=1),
            np.argmin(np.where(inside, depth, np.inf), axis=1),
            np.argmax(score, axis=1),
        )
        sel = score[np.arange(len(ok)), k] > -margin_px
        idx, k = ok[sel], k[sel]
        cen = np.stack([s.centre for s in v.spheres])
        rad = np.array([s.radius for s in v.spheres])
        parts.append(
            (
                rays[idx],
                val[idx],
                cen[k],
                rad[k],
                np.tile(v.board_normal, (len(idx), 1)),
                np.full(len(idx), gi),
                first + k,
                np.tile(cen, (len(idx), 1, 1)),
                np.tile(rad, (len(idx), 1)),
            )
        )
        first += len(v.spheres)
    if not parts:
        raise CalibrationError("no hemisphere was found at any rig position")
    return _Pixels(*(np.concatenate([p[i] for p in parts]) for i in range(9)))


def _hit(px: _Pixels, pose: Pose) -> tuple[np.ndarray, ...]:
    """Per pixel: the ray (depth frame), the limb distance (rad), the hit's unit normal, the
    ray parameter of the hit."""
    d = px.rays @ pose.rotation.T
    oc = px.centre - pose.translation
    tc = np.einsum("ij,ij->i", d, oc)
    oc2 = np.einsum("ij,ij->i", oc, oc)
    m2 = np.clip(oc2 - tc * tc, 0.0, None)
    r = px.radius
    # the limb: the ray's angle from the centre against the disc's angular radius
    limb = np.arcsin(np.clip(r / np.sqrt(oc2), 0.0, 1.0)) - np.arctan2(np.sqrt(m2), tc)
    # the hit (or, past the limb, the limb point nearest the ray)
    t = tc - np.sqrt(np.clip(r * r - m2, 0.0, None))
    q = pose.translation + d * t[:, None] - px.centre
    n = q / np.linalg.norm(q, axis=1, keepdims=True)
    return d, limb, n, t


def _edge_px(
    px: _Pixels, pose: Pose, f: float, hit: tuple[np.ndarray, ...] | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """How far inside the hemisphere's outline each pixel is (pixels; negative: outside), and the
    ray parameter of its hit."""
    d, limb, n, t = _hit(px, pose) if hit is None else hit
    up_d = np.einsum("ij,ij->i", px.up, d)
    # the equator on the board: the hit's height above it, in pixels across the image
    eq = (
        px.radius
        * np.einsum("ij,ij->i", n, px.up)
        * np.sqrt(np.clip(1.0 - up_d * up_d, 0.0, None))
        / np.maximum(t, 1.0)
    )
    return np.minimum(limb, eq) * f, t


def _render(
    px: _Pixels, pose: Pose, lamp: np.ndarray, f: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per pixel: the coverage ``c``, the unit-scale shading of the hemisphere, and whether the
    board the ray meets is lit (not in the shadow of a hemisphere); see the module docstring."""
    hit = _hit(px, pose)
    d, _, n, _ = hit
    edge, _ = _edge_px(px, pose, f, hit)
    cover = np.clip(0.5 + edge, 0.0, 1.0)
    p = px.centre + n * px.radius[:, None]
    v = lamp - p
    dist = np.sqrt(np.einsum("ij,ij->i", v, v))
    shade = np.clip(np.einsum("ij,ij->i", n, v), 0.0, None) / dist**3
    # the board point behind a pixel the hemisphere does not fill, and its segment to the lamp
    # against every hemisphere of its rig position
    lit = np.ones(len(cover), bool)
    part = np.flatnonzero(cover < 1.0)
    o = pose.translation
    up, dp = px.up[part], d[part]
    s = np.einsum("ij,ij->i", up, px.centre[part] - o) / np.minimum(
        np.einsum("ij,ij->i", up, dp), -1e-9
    )
    b = o + dp * s[:, None]
    u = lamp - b
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    bc = px.all_centres[part] - b[:, None, :]
    along = np.einsum("ijk,ik->ij", bc, u)
    miss2 = np.einsum("ijk,ijk->ij", bc, bc) - along**2
    lit[part] = ~((miss2 < px.all_radii[part] ** 2) & (along > 0)).any(axis=1)
    return cover, shade, lit


def fit_lamp_and_pose(
    views: list[HemisphereView],
    intr: PinholeIntrinsics,
    pose0: Pose,
    lamp0: np.ndarray,
    margin_px: float = 4.0,
) -> JointLampFit:
    """Lamp position and spectral-camera pose (camera -> depth frame) from the hemisphere views of
    one lamp; ``pose0`` (the registration camera model) and ``lamp0`` (the surveyed lamp, depth
    frame) are the start. See the module docstring for the model."""
    px = _select(views, intr, pose0, margin_px)
    if len(px.value) < 200:
        raise CalibrationError(
            f"{len(px.value)} pixels near the hemispheres; at least 200 are needed"
        )
    f = 0.5 * (intr.fx + intr.fy)
    groups = int(px.group.max()) + 1
    y = px.value / (float(np.percentile(px.value, 90)) or 1.0)
    r0 = pose0.rotation
    lamp0 = np.asarray(lamp0, float)
    shade_unit = (
        float(np.median(np.linalg.norm(lamp0 - px.centre, axis=1))) ** 2
    )  # scales of order 1

    def pose_of(x: np.ndarray) -> Pose:
        # a small turn (milliradians, depth frame) and shift (mm) of the start pose
        return Pose(Rotation.from_rotvec(x[:3] * 1e-3).as_matrix() @ r0, pose0.translation + x[3:6])

    def full_residual(x: np.ndarray, keep: np.ndarray) -> np.ndarray:
        cover, shade, lit = _render(px, pose_of(x), x[6:9], f)
        a, b = _scales(cover, shade * shade_unit, lit, y, px.group, keep, groups)
        return a[px.group] * cover * shade * shade_unit + b[px.group] * (1.0 - cover) * lit - y

    x = np.concatenate([np.zeros(6), lamp0])
    keep = np.ones(len(y), bool)
    sigma = 0.02  # the residual scale, re-estimated after each pass
    for _ in range(4):
        x = least_squares(
            lambda z, k: full_residual(z, k)[k],
            x,
            args=(keep,),
            loss="soft_l1",
            f_scale=sigma,
            x_scale=np.array([1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 20.0, 20.0, 20.0]),
            diff_step=1e-4,
        ).x
        res = full_residual(x, keep)
        sigma = float(1.4826 * np.median(np.abs(res[keep]))) + 1e-9
        # a shadow cast by a neighbouring hemisphere, the board's edge, the specular lobe: cut at
        # 4 robust sigmas and refit
        new = np.abs(res) < 4 * sigma
        if (new == keep).all():
            break
        keep = new
    res = full_residual(x, keep)[keep]
    from .fit import covariance_at

    cov = covariance_at(
        lambda z: full_residual(z, keep)[keep],
        x,
        x_scale=np.array([1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 20.0, 20.0, 20.0]),
        diff_step=1e-4,
    )
    lamp_sd = np.sqrt(np.maximum(np.diag(cov)[6:9], 0.0)) if np.isfinite(cov).all() else None
    pose = pose_of(x)
    cover, _, _ = _render(px, pose, x[6:9], f)
    inside = keep & (cover > 0.99)
    mean_sphere = float(np.mean(y[inside])) if inside.any() else 1.0
    turn = float(np.degrees(np.linalg.norm(Rotation.from_matrix(pose.rotation @ r0.T).as_rotvec())))
    return JointLampFit(
        x[6:9].copy(),
        pose,
        float(np.linalg.norm(x[3:6])),
        turn,
        float(np.sqrt(np.mean(res**2)) / max(mean_sphere, 1e-12)),
        int(keep.sum()),
        lamp_sd,
    )


def _scales(
    cover: np.ndarray,
    shade: np.ndarray,
    lit: np.ndarray,
    y: np.ndarray,
    gi: np.ndarray,
    keep: np.ndarray,
    groups: int,
) -> tuple[np.ndarray, np.ndarray]:
    """Per group, the least-squares (a_g, b_g) of ``y ~ a c s + b (1 - c) lit`` over the kept pixels."""
    u, w = (cover * shade)[keep], ((1.0 - cover) * lit)[keep]
    g, yk = gi[keep], y[keep]
    suu = np.bincount(g, u * u, groups) + 1e-30
    sww = np.bincount(g, w * w, groups) + 1e-30
    suw = np.bincount(g, u * w, groups)
    suy = np.bincount(g, u * yk, groups)
    swy = np.bincount(g, w * yk, groups)
    det = suu * sww - suw * suw
    a = (sww * suy - suw * swy) / det
    b = (suu * swy - suw * suy) / det
    return a, b
