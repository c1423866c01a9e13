"""Camera and pose geometry shared by drivers, the simulation, calibration and processing.

Frames (see docs/conventions.md):

* station frame S: millimetres, X across the scan line, Y along the scan, Z up; fixed to the
  station (cameras, lamps), *not* to the moving platform;
* platform frame P: fixed to the moving platform; equals S when the stage is at position 0.
  A platform point ``p`` is at ``p - stage_position_mm * scan_direction`` in S, so objects on
  the platform move toward -Y as the stage position grows;
* camera frames follow OpenCV: x right, y down, z forward (along the optical axis).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class Pose:
    """Rigid transform from a local frame to a parent frame: ``x_parent = R @ x_local + t``.

    For a camera, ``t`` is the optical centre in the parent frame and the columns of ``R`` are
    the camera axes expressed in the parent frame.
    """

    rotation: FloatArray = field(default_factory=lambda: np.eye(3))
    translation: FloatArray = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self) -> None:
        r = np.asarray(self.rotation, dtype=float).reshape(3, 3)
        t = np.asarray(self.translation, dtype=float).reshape(3)
        if not np.allclose(r.T @ r, np.eye(3), atol=1e-6) or np.linalg.det(r) < 0:
            raise ValueError(f"rotation is not a proper rotation matrix: {r.tolist()}")
        object.__setattr__(self, "rotation", r)
        object.__setattr__(self, "translation", t)

    @classmethod
    def from_euler_deg(
        cls,
        position_mm: tuple[float, float, float] | FloatArray,
        rotation_deg: tuple[float, float, float] | FloatArray,
        order: str = "xyz",
    ) -> Pose:
        """Pose from a position and extrinsic Euler angles (degrees, rotations about the
        parent's axes applied in ``order``)."""
        return cls(
            Rotation.from_euler(order, rotation_deg, degrees=True).as_matrix(),
            np.asarray(position_mm, dtype=float),
        )

    @classmethod
    def from_rotvec(cls, rotvec: FloatArray, translation: FloatArray) -> Pose:
        return cls(Rotation.from_rotvec(rotvec).as_matrix(), np.asarray(translation, float))

    def as_rotvec(self) -> FloatArray:
        return Rotation.from_matrix(self.rotation).as_rotvec()

    def matrix(self) -> FloatArray:
        m = np.eye(4)
        m[:3, :3] = self.rotation
        m[:3, 3] = self.translation
        return m

    def inverse(self) -> Pose:
        return Pose(self.rotation.T, -self.rotation.T @ self.translation)

    def compose(self, inner: Pose) -> Pose:
        """``self ∘ inner``: first ``inner`` (local -> middle), then ``self`` (middle -> parent)."""
        return Pose(
            self.rotation @ inner.rotation, self.rotation @ inner.translation + self.translation
        )

    def apply(self, points: FloatArray) -> FloatArray:
        """Transform points of shape (..., 3) from the local to the parent frame."""
        return np.asarray(points) @ self.rotation.T + self.translation

    def to_dict(self) -> dict[str, list[float]]:
        return {"rotation": self.rotation.tolist(), "translation_mm": self.translation.tolist()}

    @classmethod
    def from_dict(cls, d: dict) -> Pose:
        return cls(np.asarray(d["rotation"], float), np.asarray(d["translation_mm"], float))


Distortion5 = tuple[float, float, float, float, float]
NO_DISTORTION: Distortion5 = (0.0, 0.0, 0.0, 0.0, 0.0)


def distort_normalized(
    x: FloatArray, y: FloatArray, d: Distortion5
) -> tuple[FloatArray, FloatArray]:
    """Brown-Conrady distortion of normalised image coordinates (OpenCV's model and coefficient
    order ``(k1, k2, p1, p2, k3)``): ``x_d = x (1 + k1 r^2 + k2 r^4 + k3 r^6) + 2 p1 x y +
    p2 (r^2 + 2 x^2)``, ``y_d = y (...) + p1 (r^2 + 2 y^2) + 2 p2 x y``."""
    k1, k2, p1, p2, k3 = d
    r2 = x * x + y * y
    rad = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    return (
        x * rad + 2 * p1 * x * y + p2 * (r2 + 2 * x * x),
        y * rad + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y,
    )


def undistort_normalized(
    xd: FloatArray, yd: FloatArray, d: Distortion5, iterations: int = 12
) -> tuple[FloatArray, FloatArray]:
    """Inverse of :func:`distort_normalized` by Newton's method on the analytic Jacobian
    (converges to ~1e-12 in a few steps for lens distortions of real cameras; OpenCV's
    fixed-point ``undistortPoints`` needs many more iterations at the corners of wide lenses)."""
    k1, k2, p1, p2, k3 = d
    xd = np.asarray(xd, float)
    yd = np.asarray(yd, float)
    if not any(d):
        return xd.copy(), yd.copy()
    x, y = xd.copy(), yd.copy()
    for _ in range(iterations):
        xx, yy, xy = x * x, y * y, x * y
        r2 = xx + yy
        rad = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        drad = k1 + r2 * (2 * k2 + 3 * k3 * r2)  # d rad / d r^2
        # residual of distort_normalized(x, y) against (xd, yd)
        ex = xd - (x * rad + 2 * p1 * xy + p2 * (r2 + 2 * xx))
        ey = yd - (y * rad + p1 * (r2 + 2 * yy) + 2 * p2 * xy)
        a = rad + 2 * xx * drad + 2 * p1 * y + 6 * p2 * x
        b = 2 * xy * drad + 2 * p1 * x + 2 * p2 * y  # the Jacobian is symmetric: c == b
        e = rad + 2 * yy * drad + 6 * p1 * y + 2 * p2 * x
        det = a * e - b * b
        det = np.where(np.abs(det) < 1e-12, 1e-12, det)
        dx = (e * ex - b * ey) / det
        dy = (a * ey - b * ex) / det
        x += dx
        y += dy
        # Newton converges quadratically: stop once no point moves (NaN inputs never do)
        if not (
            np.nanmax(np.abs(dx), initial=0.0) > 1e-15 or np.nanmax(np.abs(dy), initial=0.0) > 1e-15
        ):
            break
    return x, y


@dataclass(frozen=True)
class PinholeIntrinsics:
    """Pinhole camera intrinsics (pixels); pixel (col, row) centres are at integer coordinates.

    ``distortion`` is the lens's Brown-Conrady distortion (OpenCV order ``k1, k2, p1, p2, k3``)
    of normalised coordinates; all zero is an ideal pinhole. :meth:`project` distorts,
    :meth:`pixel_rays` and :meth:`unproject` undistort, so code that goes through them handles a
    real lens; :meth:`matrix` is K alone."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion: Distortion5 = NO_DISTORTION

    def __post_init__(self) -> None:
        d = tuple(float(x) for x in self.distortion)
        if len(d) != 5:
            raise ValueError(f"distortion needs 5 coefficients (k1, k2, p1, p2, k3), got {len(d)}")
        object.__setattr__(self, "distortion", d)

    @classmethod
    def from_fov(
        cls, width: int, height: int, hfov_deg: float, vfov_deg: float
    ) -> PinholeIntrinsics:
        fx = (width / 2) / np.tan(np.radians(hfov_deg) / 2)
        fy = (height / 2) / np.tan(np.radians(vfov_deg) / 2)
        return cls(width, height, float(fx), float(fy), (width - 1) / 2, (height - 1) / 2)

    @property
    def has_distortion(self) -> bool:
        return any(self.distortion)

    def undistorted(self) -> PinholeIntrinsics:
        """The same K without lens distortion (the camera of an undistorted image)."""
        return PinholeIntrinsics(self.width, self.height, self.fx, self.fy, self.cx, self.cy)

    def with_distortion(self, distortion: Distortion5 | FloatArray) -> PinholeIntrinsics:
        return PinholeIntrinsics(
            self.width,
            self.height,
            self.fx,
            self.fy,
            self.cx,
            self.cy,
            tuple(float(x) for x in distortion),  # type: ignore[arg-type]
        )

    def matrix(self) -> FloatArray:
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1.0]])

    def dist_coeffs(self) -> FloatArray:
        """OpenCV's distCoeffs (5,)."""
        return np.asarray(self.distortion, float)

    def scaled(self, factor: float) -> PinholeIntrinsics:
        """Intrinsics of the image resized by ``factor`` (pixel-centre convention kept; the
        distortion of normalised coordinates does not change)."""
        return PinholeIntrinsics(
            round(self.width * factor),
            round(self.height * factor),
            self.fx * factor,
            self.fy * factor,
            (self.cx + 0.5) * factor - 0.5,
            (self.cy + 0.5) * factor - 0.5,
            self.distortion,
        )

    def rays_at(self, cols: FloatArray, rows: FloatArray) -> FloatArray:
        """Unit-z ray directions (..., 3) in the camera frame through pixel coordinates
        (``cols``, ``rows``), undistorted."""
        xd = (np.asarray(cols, float) - self.cx) / self.fx
        yd = (np.asarray(rows, float) - self.cy) / self.fy
        x, y = undistort_normalized(xd, yd, self.distortion)
        return np.stack([x, y, np.ones_like(x)], axis=-1)

    def pixel_rays(self) -> FloatArray:
        """Unit-z ray directions (H, W, 3) in the camera frame for every pixel."""
        return _cached_rays(self).copy()

    def project(self, points_cam: FloatArray) -> FloatArray:
        """Project camera-frame points (..., 3) to pixel coordinates (..., 2) as (col, row),
        through the lens distortion."""
        p = np.asarray(points_cam, float)
        z = p[..., 2]
        x, y = p[..., 0] / z, p[..., 1] / z
        if self.has_distortion:
            x, y = distort_normalized(x, y, self.distortion)
        return np.stack([self.fx * x + self.cx, self.fy * y + self.cy], axis=-1)

    def unproject(self, depth_mm: FloatArray) -> FloatArray:
        """Organised point cloud (H, W, 3) in the camera frame from a z-depth image (mm, NaN invalid)."""
        return self.pixel_rays() * np.asarray(depth_mm, float)[..., None]

    def to_dict(self) -> dict:
        d: dict = {
            "width": self.width,
            "height": self.height,
            "fx": self.fx,
            "fy": self.fy,
            "cx": self.cx,
            "cy": self.cy,
        }
        if self.has_distortion:  # files of ideal cameras stay as they were
            d["distortion"] = list(self.distortion)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> PinholeIntrinsics:
        dist = d.get("distortion")
        if dist is not None and len(dist) != 5:
            raise ValueError(
                f"intrinsics 'distortion' needs 5 values (k1, k2, p1, p2, k3), got {len(dist)}"
            )
        return cls(
            int(d["width"]),
            int(d["height"]),
            float(d["fx"]),
            float(d["fy"]),
            float(d["cx"]),
            float(d["cy"]),
            tuple(float(x) for x in dist) if dist is not None else NO_DISTORTION,  # type: ignore[arg-type]
        )


@lru_cache(maxsize=16)
def _cached_rays(intr: PinholeIntrinsics) -> FloatArray:
    cols, rows = np.meshgrid(
        np.arange(intr.width, dtype=float), np.arange(intr.height, dtype=float)
    )
    rays = intr.rays_at(cols, rows)
    rays.setflags(write=False)
    return rays


@dataclass(frozen=True)
class LineCameraOptics:
    """Optics of a pushbroom line camera: perspective across the line (000_..., Eq. 1 with the
    principal point p_v of Fig. 5) through the lens's across-track radial distortion:
    ``v = f * x (1 + k1 x^2 + k2 x^4) + c_v`` with ``x = x_c / z_c`` for a point in the view plane
    ``y_c = 0`` of the camera frame (Brown-Conrady restricted to the slit's line, where r = |x|;
    k1 = k2 = 0 is the paper's pinhole)."""

    pixels: int
    focal_length_px: float
    principal_point_px: float
    k1: float = 0.0
    k2: float = 0.0

    def distort(self, x: FloatArray) -> FloatArray:
        x = np.asarray(x, float)
        x2 = x * x
        return x * (1.0 + x2 * (self.k1 + x2 * self.k2))

    def undistort(self, xd: FloatArray) -> FloatArray:
        """Inverse of :meth:`distort` (Newton's method)."""
        xd = np.asarray(xd, float)
        if self.k1 == 0 and self.k2 == 0:
            return xd.copy()
        x = xd.copy()
        for _ in range(10):
            x2 = x * x
            f = x * (1.0 + x2 * (self.k1 + x2 * self.k2)) - xd
            df = 1.0 + x2 * (3 * self.k1 + 5 * self.k2 * x2)
            x = x - f / df
        return x

    def v_of(self, x: FloatArray) -> FloatArray:
        """Pixel across the line of normalised view-plane coordinates ``x = x_c / z_c``."""
        return self.focal_length_px * self.distort(x) + self.principal_point_px

    def pixel_directions(self) -> FloatArray:
        """Ray directions (pixels, 3) in the camera frame, in the view plane, z = 1."""
        v = np.arange(self.pixels, dtype=float)
        x = self.undistort((v - self.principal_point_px) / self.focal_length_px)
        return np.stack([x, np.zeros_like(v), np.ones_like(v)], axis=-1)


def wavelengths_nm(start_nm: float, stop_nm: float, count: int) -> FloatArray:
    """Band centres evenly spaced from ``start_nm`` to ``stop_nm`` inclusive."""
    return np.linspace(start_nm, stop_nm, count)
