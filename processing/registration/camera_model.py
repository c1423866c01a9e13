"""The snapshot station's registration calibration: the snapshot camera's pose relative to the
RGB-D camera, stored once per station (an addition to 001_...).

The two cameras are rigidly mounted together, so the camera model that
:func:`.register.consolidate_views` fits to a capture of many views (one pose for all of them)
holds for every later capture until someone moves a camera on its adapter. A capture of one or a
few views cannot determine that pose well itself (for a small, distant plant the camera's
rotation trades against its translation): on the simulated station the per-view fit leaves
0.41 px mean end-point error and a joint fit over 2-5 views 0.25-0.88 px (over 8: 0.23-0.27 px),
where a pose stored from a 15-view capture of another plant gives 0.25 px
(``python -m benchmarks registration``, ``end_point_error_px_single_view_calibrated``); a model fitted to
one plant's views can still be far off along that rotation/translation valley (end-to-end sim:
40-57 mm, 1.0-1.3 px on other plants), one from a chessboard seen by both cameras is not
(``--target``, :mod:`calibration.camera_pair`). ``plantfuse calibrate registration`` writes it;
the registration stage uses it for captures with fewer views than
``RegistrationParams.stored_model_below_views`` and, for the others, reports how far the capture's own
joint model has moved from it (:func:`mapping_drift_px`).

File: the station's calibration JSON (``processing.calibration``), key ``snapshot_registration``::

    {"snapshot_registration": {"rvec": [3], "tvec_mm": [3], "rgbd_intrinsics": {...},
                               "snapshot_intrinsics": {...}, "views": 15, ...}}

``rvec``/``tvec_mm``: RGB-D (colour) camera frame -> snapshot camera frame (OpenCV convention,
``x_s = R(rvec) x_c + t``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from drivers.geometry import PinholeIntrinsics

if TYPE_CHECKING:
    from .geometry import DepthGeometry

KEY = "snapshot_registration"


class CameraModelError(ValueError):
    """A stored registration camera model is malformed or does not fit the capture's cameras."""


@dataclass(frozen=True)
class CameraModel:
    rvec: NDArray[np.float64]
    tvec_mm: NDArray[np.float64]
    rgbd_intrinsics: PinholeIntrinsics
    snapshot_intrinsics: PinholeIntrinsics
    info: dict[str, Any] = field(default_factory=dict)  # views, inliers, source, created, ...

    @property
    def pose(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        return self.rvec, self.tvec_mm

    def to_dict(self) -> dict[str, Any]:
        return {
            "rvec": [float(x) for x in self.rvec],
            "tvec_mm": [float(x) for x in self.tvec_mm],
            "rgbd_intrinsics": self.rgbd_intrinsics.to_dict(),
            "snapshot_intrinsics": self.snapshot_intrinsics.to_dict(),
            **self.info,
        }

    @classmethod
    def from_dict(cls, d: Any, where: str = KEY) -> CameraModel:
        """Parse and check; errors name the field and the value found."""
        if not isinstance(d, dict):
            raise CameraModelError(f"{where}: expected an object, got {type(d).__name__}")
        vecs = {}
        for name in ("rvec", "tvec_mm"):
            try:
                v = np.asarray(d[name], dtype=float)
            except KeyError:
                raise CameraModelError(f"{where}.{name}: missing") from None
            except (TypeError, ValueError):
                raise CameraModelError(f"{where}.{name}: not numbers (got {d[name]!r})") from None
            if v.shape != (3,) or not np.isfinite(v).all():
                raise CameraModelError(
                    f"{where}.{name}: expected 3 finite numbers (got {d[name]!r})"
                )
            vecs[name] = v
        if np.linalg.norm(vecs["rvec"]) > np.pi:
            raise CameraModelError(
                f"{where}.rvec: rotation of {np.degrees(np.linalg.norm(vecs['rvec'])):.0f} deg "
                f"is not a rotation vector (|rvec| <= pi)"
            )
        intr = {}
        for name in ("rgbd_intrinsics", "snapshot_intrinsics"):
            try:
                intr[name] = PinholeIntrinsics.from_dict(d[name])
            except KeyError as e:
                raise CameraModelError(f"{where}.{name}: missing {e}") from None
            except (TypeError, ValueError) as e:
                raise CameraModelError(f"{where}.{name}: {e}") from None
        info = {k: v for k, v in d.items() if k not in ("rvec", "tvec_mm", *intr)}
        return cls(
            vecs["rvec"],
            vecs["tvec_mm"],
            intr["rgbd_intrinsics"],
            intr["snapshot_intrinsics"],
            info,
        )

    def check_cameras(
        self, rgbd: PinholeIntrinsics, snapshot: PinholeIntrinsics, rel_tol: float = 0.01
    ) -> None:
        """Raise :class:`CameraModelError` unless the capture's cameras are the calibrated ones
        (same image sizes, focal lengths and principal points within ``rel_tol``): a model
        fitted for other intrinsics would map to the wrong pixels without any sign of it."""
        for name, stored, got in (
            ("rgbd_intrinsics", self.rgbd_intrinsics, rgbd),
            ("snapshot_intrinsics", self.snapshot_intrinsics, snapshot),
        ):
            if (stored.width, stored.height) != (got.width, got.height):
                raise CameraModelError(
                    f"{KEY}.{name}: calibrated for {stored.width}x{stored.height}, "
                    f"the capture's frames are {got.width}x{got.height}"
                )
            for attr in ("fx", "fy", "cx", "cy"):
                a, b = getattr(stored, attr), getattr(got, attr)
                if abs(a - b) > rel_tol * max(abs(b), 1.0):
                    raise CameraModelError(
                        f"{KEY}.{name}.{attr}: calibrated {a:g}, the capture's frames say {b:g}"
                    )


def camera_model_from_calibration(calibration: dict | None) -> CameraModel | None:
    """The stored model in a station calibration dict, None if it has none."""
    if not calibration or calibration.get(KEY) is None:
        return None
    return CameraModel.from_dict(calibration[KEY])


def mapping_drift_px(
    geometry: DepthGeometry,
    pose_a: tuple[NDArray, NDArray],
    pose_b: tuple[NDArray, NDArray],
    mask: NDArray[np.bool_],
) -> float:
    """Mean distance (snapshot pixels) between the mappings of two poses over ``mask``'s pixels
    with valid depth: how far a capture's own camera model is from the stored one where it
    matters, on the plant (a pose difference alone says little: rotation and translation trade
    against each other)."""
    sel = np.asarray(mask, bool) & geometry.valid
    if not sel.any():
        return float("nan")
    rows, cols = np.nonzero(sel)
    x = np.stack([cols, rows], 1).astype(float)
    pts = geometry.points(x)
    qa = geometry.project(pose_a[0], pose_a[1], pts)
    qb = geometry.project(pose_b[0], pose_b[1], pts)
    return float(np.mean(np.linalg.norm(qa - qb, axis=1)))
