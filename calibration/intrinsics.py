"""Area-camera intrinsics with lens distortion from a chessboard seen in several poses
(Zhang's method as OpenCV's ``calibrateCamera`` implements it).

* corners: ``findChessboardCornersSB`` (the sector-based detector, sub-pixel by itself; the
  classic detector with ``cornerSubPix`` as fallback), in OpenCV's row-major order of the inner
  corners; the target is asymmetric (unequal square counts), so the order is unambiguous up to the
  180-degree turn, which is a valid pose of the same planar grid;
* model: pinhole K with Brown-Conrady distortion ``(k1, k2, p1, p2, k3)``
  (:class:`drivers.geometry.PinholeIntrinsics`), started from the camera's nominal K;
* checks: the fit's RMS over the views used, and the **held-out** RMS: each view left out of a
  fit has only its pose solved (``solvePnP``) with the fitted intrinsics, and its reprojection
  RMS is what the calibration predicts for an image it has not seen.

The result is stored per camera in ``<station_id>.intrinsics.json`` in the calibration folder,
with its provenance; registration and fusion take a camera's intrinsics from there when the
file has it (:func:`load_area_intrinsics`).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from drivers.geometry import PinholeIntrinsics

from .model import CalibrationError


@dataclass(frozen=True)
class TargetSpec:
    """A chessboard of ``squares`` (across, down) of ``square_mm``."""

    squares: tuple[int, int]
    square_mm: float

    @property
    def pattern(self) -> tuple[int, int]:
        """Inner corners (across, down), OpenCV's patternSize."""
        return self.squares[0] - 1, self.squares[1] - 1

    def object_points(self) -> np.ndarray:
        """Inner corners (n, 3) in the board frame (mm), OpenCV's order (row-major)."""
        nx, ny = self.pattern
        j, i = np.mgrid[1 : ny + 1, 1 : nx + 1]
        return np.column_stack(
            [i.ravel() * self.square_mm, j.ravel() * self.square_mm, np.zeros(nx * ny)]
        ).astype(np.float32)


def find_corners(image8: np.ndarray, target: TargetSpec) -> np.ndarray | None:
    """Sub-pixel inner corners (n, 2) as (col, row) of the chessboard in an 8-bit grey image, or
    None when the whole board is not found."""
    img = np.ascontiguousarray(image8, np.uint8)
    ok, c = cv2.findChessboardCornersSB(
        img, target.pattern, flags=cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY
    )
    if not ok:
        ok, c = cv2.findChessboardCorners(
            img, target.pattern, flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
        )
        if not ok:
            return None
        crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 100, 1e-4)
        c = cv2.cornerSubPix(img, c, (5, 5), (-1, -1), crit)
    return np.asarray(c, float).reshape(-1, 2)


@dataclass
class IntrinsicsFit:
    intrinsics: PinholeIntrinsics
    rms_px: float  # over the views fitted
    per_view_rms_px: list[float]
    views: list[int]  # indices (of the images given) that were fitted
    missed: list[int] = field(default_factory=list)  # images where the board was not found
    held_out_rms_px: float | None = None
    held_out_views: list[int] = field(default_factory=list)
    # standard uncertainties (px; distortion unitless) from OpenCV's covariance of the fit
    uncertainty: dict[str, Any] = field(default_factory=dict)


def calibrate_views(
    corners: list[np.ndarray],
    target: TargetSpec,
    size: tuple[int, int],
    nominal: PinholeIntrinsics | None = None,
    distortion: bool = True,
    uncertainty: dict[str, Any] | None = None,
) -> tuple[PinholeIntrinsics, float, list[float]]:
    """``calibrateCamera`` on per-view corners (each (n, 2)); ``size`` is (width, height).
    Returns the intrinsics with distortion (all zero without ``distortion``: a pinhole fit), the
    RMS and the per-view RMS (px). ``uncertainty``, if given, is filled with the standard
    deviations of fx, fy, cx, cy and the distortion (``calibrateCameraExtended``: the
    Levenberg-Marquardt covariance scaled by the reprojection variance)."""
    if len(corners) < 4:
        raise CalibrationError(
            f"{len(corners)} views of the target; at least 4 are needed (10-20 is usual)"
        )
    obj = target.object_points()
    w, h = size
    flags = (
        0
        if distortion
        else (cv2.CALIB_FIX_K1 | cv2.CALIB_FIX_K2 | cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST)
    )
    k0 = None
    if nominal is not None:
        k0 = nominal.matrix()
        flags |= cv2.CALIB_USE_INTRINSIC_GUESS
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 200, 1e-12)
    rms, k, d, rvecs, tvecs, sd_intr, _, _ = cv2.calibrateCameraExtended(
        [obj] * len(corners),
        [c.astype(np.float32) for c in corners],
        (w, h),
        k0,
        None,  # type: ignore[call-overload]
        flags=flags,
        criteria=crit,
    )
    if uncertainty is not None:
        sd = np.ravel(sd_intr).astype(float)
        uncertainty.update(
            {
                "fx_px": float(sd[0]),
                "fy_px": float(sd[1]),
                "cx_px": float(sd[2]),
                "cy_px": float(sd[3]),
                "distortion": [float(x) for x in sd[4:9]],
                "method": "OpenCV calibrateCameraExtended standard deviations",
            }
        )
    intr = PinholeIntrinsics(
        w,
        h,
        float(k[0, 0]),
        float(k[1, 1]),
        float(k[0, 2]),
        float(k[1, 2]),
        tuple(float(x) for x in np.ravel(d)[:5]),  # type: ignore[arg-type]
    )
    per = []
    for c, rv, tv in zip(corners, rvecs, tvecs):
        proj, _ = cv2.projectPoints(obj, rv, tv, k, d)
        per.append(float(np.sqrt(((proj[:, 0] - c) ** 2).sum(1).mean())))
    return intr, float(rms), per


def view_rms(intr: PinholeIntrinsics, corners: np.ndarray, target: TargetSpec) -> float:
    """Reprojection RMS (px) of one view with ``intr`` fixed: only the board pose is solved."""
    obj = target.object_points()
    ok, rv, tv = cv2.solvePnP(
        obj,
        corners.astype(np.float32),
        intr.matrix(),
        intr.dist_coeffs(),
        flags=cv2.SOLVEPNP_ITERATIVE,
    )
    if not ok:
        return float("inf")
    rv, tv = cv2.solvePnPRefineLM(
        obj, corners.astype(np.float32), intr.matrix(), intr.dist_coeffs(), rv, tv
    )
    proj, _ = cv2.projectPoints(obj, rv, tv, intr.matrix(), intr.dist_coeffs())
    return float(np.sqrt(((proj[:, 0] - corners) ** 2).sum(1).mean()))


def split_held_out(found: list, held_out: int) -> tuple[list, list]:
    """(fitted, held out): the last ``held_out`` of the views found are kept out of the fit."""
    return (
        (found[: len(found) - held_out], found[len(found) - held_out :])
        if held_out
        else (found, [])
    )


def calibrate_intrinsics(
    images: list[np.ndarray],
    target: TargetSpec,
    nominal: PinholeIntrinsics | None = None,
    held_out: int = 0,
    distortion: bool = True,
) -> IntrinsicsFit:
    """Corners in every image, intrinsics from all but the last ``held_out`` views that show the
    board, and the held-out RMS of those (``distortion=False``: a pinhole fit, for comparison)."""
    if not images:
        raise CalibrationError("no target images")
    h, w = images[0].shape[:2]
    found: list[tuple[int, np.ndarray]] = []
    missed = []
    for k, img in enumerate(images):
        c = find_corners(img, target)
        if c is None:
            missed.append(k)
        else:
            found.append((k, c))
    if len(found) - held_out < 4:
        raise CalibrationError(
            f"the target was found in {len(found)} of {len(images)} images ({held_out} held out); "
            f"at least 4 fitted views are needed: hold the whole board in view "
            f"({target.pattern[0]} x {target.pattern[1]} inner corners)"
        )
    fit_set, test_set = split_held_out(found, held_out)
    sd: dict[str, Any] = {}
    intr, rms, per = calibrate_views(
        [c for _, c in fit_set], target, (w, h), nominal, distortion, sd
    )
    out = IntrinsicsFit(intr, rms, per, [k for k, _ in fit_set], missed, uncertainty=sd)
    if test_set:
        errs = np.array([view_rms(intr, c, target) for _, c in test_set])
        out.held_out_rms_px = float(np.sqrt(np.mean(errs**2)))
        out.held_out_views = [k for k, _ in test_set]
    return out


def pixel_map_difference_px(
    a: PinholeIntrinsics, b: PinholeIntrinsics, step: int = 8, up_to_rotation: bool = False
) -> float:
    """RMS (px) over a pixel grid of where camera ``b`` images the rays camera ``a`` sees at
    those pixels: how far apart two calibrations (K and distortion) put the same ray. With
    ``up_to_rotation`` the best rotation of the rays is taken out first: a principal-point shift
    of a narrow lens is, to first order, a turn of the camera, which its extrinsic calibration
    (registration, the gauge fit) absorbs, so it costs nothing downstream."""
    cols, rows = np.meshgrid(
        np.arange(0, a.width, step, dtype=float), np.arange(0, a.height, step, dtype=float)
    )
    rays = a.rays_at(cols, rows).reshape(-1, 3)
    target = np.column_stack([cols.ravel(), rows.ravel()])

    def diff(rv: np.ndarray) -> np.ndarray:
        r, _ = cv2.Rodrigues(rv)
        return (b.project(rays @ r.T) - target).ravel()

    rv = np.zeros(3)
    if up_to_rotation:
        from scipy.optimize import least_squares

        rv = least_squares(diff, rv, method="lm").x
    d = diff(rv).reshape(-1, 2)
    return float(np.sqrt((d**2).sum(1).mean()))


# ------------------------------------------------------------------------------ file
def save_area_intrinsics(
    path: str | Path,
    station_id: str,
    camera: str,
    fit: IntrinsicsFit,
    target: TargetSpec,
    software_version: str = "",
) -> Path:
    """Store ``camera``'s fit in the station's intrinsics file (other cameras' entries are kept)."""
    path = Path(path)
    doc: dict[str, Any] = {"kind": "area_intrinsics", "station_id": station_id, "cameras": {}}
    if path.exists():
        doc = _read(path, station_id)
    doc["cameras"][camera] = {
        "intrinsics": {**fit.intrinsics.to_dict(), "distortion": list(fit.intrinsics.distortion)},
        "rms_px": fit.rms_px,
        "held_out_rms_px": fit.held_out_rms_px,
        "uncertainty": fit.uncertainty,
        "views": len(fit.views),
        "held_out_views": len(fit.held_out_views),
        "missed_views": fit.missed,
        "target": {"squares": list(target.squares), "square_mm": target.square_mm},
        "source": "target",
        "created_utc": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "software_version": software_version,
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(doc, indent=1))
    tmp.replace(path)
    return path


def _read(path: Path, station_id: str | None) -> dict[str, Any]:
    try:
        doc = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise CalibrationError(f"{path}: not a readable intrinsics file: {e}") from None
    if (
        not isinstance(doc, dict)
        or doc.get("kind") != "area_intrinsics"
        or not isinstance(doc.get("cameras"), dict)
    ):
        raise CalibrationError(
            f"{path}: field 'kind' must be 'area_intrinsics' with a 'cameras' mapping"
        )
    if station_id is not None and doc.get("station_id") != station_id:
        raise CalibrationError(
            f"{path}: intrinsics of station {doc.get('station_id')!r}, not {station_id!r}"
        )
    return doc


def load_area_intrinsics(
    path: str | Path, station_id: str | None = None
) -> dict[str, PinholeIntrinsics]:
    """Camera name (``snapshot``, ``depth``) -> calibrated intrinsics; {} when the file does not exist."""
    path = Path(path)
    if not path.exists():
        return {}
    doc = _read(path, station_id)
    out = {}
    for name, entry in doc["cameras"].items():
        try:
            out[name] = PinholeIntrinsics.from_dict(entry["intrinsics"])
        except (KeyError, TypeError, ValueError) as e:
            raise CalibrationError(f"{path}: cameras.{name}.intrinsics is malformed: {e}") from None
    return out
