"""The snapshot camera's pose relative to the RGB-D colour camera from a chessboard seen by both
(stereo extrinsic calibration, Zhang's planar target as OpenCV's ``stereoCalibrate`` uses it;
an addition to 001_..., which registers every image pair on its own and has no camera model).

Why a target: a camera model fitted to registrations of one plant's views (the plant as the
target, ``calibrate registration`` without ``--target``) is poorly constrained for a small,
distant plant: the snapshot camera's rotation trades against its translation along the
baseline's normal. On the end-to-end sim a 9-view fit put the camera ~40 mm from its true place
(rotation ~2 deg off), 1.0-1.3 px mean end-point error on other plants; the true pose through the
same scorer gives 0.01-0.05 px (notes/snapreg.md). A flat board with ~50 corners, tilted into many
poses and seen sharply by both cameras, fixes all six degrees of freedom -- if it is held at
several distances: a turn ``a`` of the pair and a move ``a d`` across the view shift a board at
distance ``d`` alike, so with every pose at ~1.1 m (the board filling a third of the snapshot's
view) a 0.1 deg turn hid a ~2 mm move (half-size test station, 6 poses of which 5 fitted: 2.1-2.9
mm off along the baseline and across it; from 0.55 to 1.45 times that distance, the poses
``drivers.sim.target.PAIR_DISTANCES`` holds: 0.14-0.29 mm).

Model: both images are made pinhole first (each camera's corners undistorted with its own
distortion: the RGB-D colour lens as the sensor reports it or as ``calibrate intrinsics
--camera depth`` measured it, the snapshot lens as ``calibrate intrinsics --camera snapshot``
measured it; no distortion if neither knows one), as the registration stage undistorts the
views, so the pose maps the stage's pinhole colour pixels to its pinhole snapshot pixels. Per
pose, ``solvePnP`` in each camera gives the board's pose; the pair's pose ``x_s = R x_c + t`` is
then fitted to all poses at once by ``stereoCalibrate`` with the intrinsics fixed.

Corner order: a chessboard with unequal square counts is found in row-major order up to a turn of
180 degrees, and the two cameras may find it turned differently. Of the two orders of the snapshot
corners, the one whose relative rotation is nearer the tape-measured mounting (station file) is
taken; the turned order is ~180 degrees away from it.

Check: the last ``held_out`` poses are not fitted. For each, the board's pose from the colour
camera alone is carried through the fitted pose into the snapshot image; the RMS distance to the
snapshot's detected corners (the *transfer* error) is what the registration will see: a colour
pixel with its depth, mapped into the snapshot image.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from drivers.geometry import PinholeIntrinsics

from .intrinsics import TargetSpec, find_corners, split_held_out
from .model import CalibrationError


@dataclass
class PairFit:
    rvec: NDArray[
        np.float64
    ]  # colour camera frame -> snapshot camera frame (OpenCV: x_s = R x_c + t)
    tvec_mm: NDArray[np.float64]
    rms_px: float  # stereoCalibrate's RMS over both cameras' corners of the fitted poses
    transfer_rms_px: float  # colour board pose -> snapshot corners, over the fitted poses
    poses: list[int]  # indices of the image pairs fitted
    missed: list[int] = field(default_factory=list)  # pairs where either camera missed the board
    held_out_transfer_rms_px: float | None = None
    held_out_poses: list[int] = field(default_factory=list)
    flipped: list[int] = field(
        default_factory=list
    )  # pairs whose snapshot corners were turned 180 deg
    # standard uncertainties: bootstrap over the fitted poses (intrinsics held: their error is not in it)
    uncertainty: dict[str, Any] = field(default_factory=dict)

    @property
    def centre_mm(self) -> NDArray[np.float64]:
        """The snapshot camera's optical centre in the colour camera's frame."""
        r, _ = cv2.Rodrigues(self.rvec)
        return -r.T @ self.tvec_mm


def pinhole_corners(corners: NDArray, intr: PinholeIntrinsics) -> NDArray[np.float64]:
    """Corners (n, 2) of an image taken through ``intr``'s lens, where the pinhole camera
    ``intr.undistorted()`` sees them (the pixels of the undistorted image)."""
    c = np.asarray(corners, np.float64).reshape(-1, 1, 2)
    if not intr.has_distortion:
        return c.reshape(-1, 2)
    k = intr.matrix()
    return np.asarray(cv2.undistortPoints(c, k, intr.dist_coeffs(), P=k), np.float64).reshape(-1, 2)


def _board_pose(obj: NDArray, img: NDArray, k: NDArray) -> tuple[NDArray, NDArray]:
    ok, rv, tv = cv2.solvePnP(obj, img, k, None, flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok:
        raise CalibrationError("solvePnP failed on a target view")
    rv, tv = cv2.solvePnPRefineLM(obj, img, k, None, rv, tv)
    return rv.ravel(), tv.ravel()


def _relative(
    board_c: tuple[NDArray, NDArray], board_s: tuple[NDArray, NDArray]
) -> tuple[NDArray, NDArray]:
    """Colour -> snapshot pose from the board's pose in each camera."""
    rc, _ = cv2.Rodrigues(board_c[0])
    rs, _ = cv2.Rodrigues(board_s[0])
    r = rs @ rc.T
    return r, board_s[1] - r @ board_c[1]


def _angle_deg(a: NDArray, b: NDArray) -> float:
    c = (np.trace(a @ b.T) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def transfer_rms_px(
    obj: NDArray,
    colour_px: NDArray,
    snapshot_px: NDArray,
    k_colour: NDArray,
    k_snapshot: NDArray,
    rvec: NDArray,
    tvec: NDArray,
) -> float:
    """RMS (px) of the snapshot corners predicted from the colour view alone: the board's pose
    from the colour corners, carried into the snapshot camera through (rvec, tvec)."""
    rv, tv = _board_pose(obj, colour_px, k_colour)
    rb, _ = cv2.Rodrigues(rv)
    r, _ = cv2.Rodrigues(np.asarray(rvec, float))
    pts = (obj @ rb.T + tv) @ r.T + np.asarray(tvec, float)
    q = pts[:, :2] / pts[:, 2:3] * [k_snapshot[0, 0], k_snapshot[1, 1]] + [
        k_snapshot[0, 2],
        k_snapshot[1, 2],
    ]
    return float(np.sqrt(((q - snapshot_px) ** 2).sum(1).mean()))


def _bootstrap(
    stereo, fit_set: list, rvec: NDArray, centre: NDArray, n: int = 50, seed: int = 0
) -> dict[str, Any]:
    """Spread of the pose over ``n`` resamplings (with replacement) of the fitted board poses."""
    if len(fit_set) < 4:
        return {}
    rng = np.random.default_rng(seed)
    centres, turns = [], []
    r0 = cv2.Rodrigues(rvec)[0]
    for _ in range(n):
        pick = [fit_set[k] for k in rng.integers(0, len(fit_set), len(fit_set))]
        _, rv, tv = stereo(pick)
        r = cv2.Rodrigues(rv)[0]
        centres.append(-r.T @ tv)
        turns.append(np.degrees(cv2.Rodrigues(r @ r0.T)[0].ravel()))
    return {
        "centre_mm": [float(x) for x in np.std(centres, axis=0)],
        "rotation_deg": [float(x) for x in np.std(turns, axis=0)],
        "method": f"bootstrap over the {len(fit_set)} fitted board poses ({n} resamplings); intrinsics held",
    }


def fit_camera_pair(
    colour_images: list[NDArray],
    snapshot_images: list[NDArray],
    target: TargetSpec,
    colour: PinholeIntrinsics,
    snapshot: PinholeIntrinsics,
    nominal_rotation: NDArray,
    held_out: int = 0,
) -> PairFit:
    """The colour -> snapshot pose from image pairs of the target (8-bit grey, one pair per board
    pose; see the module docstring). ``colour``/``snapshot``: each camera's intrinsics with its
    lens distortion; ``nominal_rotation`` (3 x 3): the tape-measured colour -> snapshot rotation,
    only to choose the corner order."""
    if len(colour_images) != len(snapshot_images):
        raise CalibrationError(
            f"{len(colour_images)} colour images but {len(snapshot_images)} snapshot images"
        )
    obj = target.object_points().astype(np.float64)
    kc, ks = colour.matrix(), snapshot.matrix()
    found: list[tuple[int, NDArray, NDArray]] = []
    missed: list[int] = []
    flipped: list[int] = []
    for k, (ci, si) in enumerate(zip(colour_images, snapshot_images)):
        cc, cs = find_corners(ci, target), find_corners(si, target)
        if cc is None or cs is None:
            missed.append(k)
            continue
        pc, ps = pinhole_corners(cc, colour), pinhole_corners(cs, snapshot)
        bc = _board_pose(obj, pc, kc)
        r_straight, _ = _relative(bc, _board_pose(obj, ps, ks))
        r_turned, _ = _relative(bc, _board_pose(obj, ps[::-1], ks))
        if _angle_deg(r_turned, nominal_rotation) < _angle_deg(r_straight, nominal_rotation):
            ps = ps[::-1].copy()
            flipped.append(k)
        found.append((k, pc, ps))
    if len(found) - held_out < 3:
        raise CalibrationError(
            f"the target was found by both cameras in {len(found)} of {len(colour_images)} poses "
            f"({held_out} held out); at least 3 fitted poses are needed: hold the whole board "
            f"in the snapshot camera's view ({target.pattern[0]} x {target.pattern[1]} inner corners)"
        )
    fit_set, test_set = split_held_out(found, held_out)
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 200, 1e-12)
    zero = np.zeros(5)

    def stereo(poses: list) -> tuple[float, NDArray, NDArray]:
        rms, *_, r, t, _, _ = cv2.stereoCalibrate(
            [obj.astype(np.float32)] * len(poses),
            [c.astype(np.float32).reshape(-1, 1, 2) for _, c, _ in poses],
            [s.astype(np.float32).reshape(-1, 1, 2) for _, _, s in poses],
            kc,
            zero,
            ks,
            zero,
            (colour.width, colour.height),
            flags=cv2.CALIB_FIX_INTRINSIC,
            criteria=crit,
        )
        return (
            float(rms),
            np.asarray(cv2.Rodrigues(r)[0], np.float64).ravel(),
            np.asarray(t, float).ravel(),
        )

    rms, rvec, tvec = stereo(fit_set)
    transfer = [transfer_rms_px(obj, c, s, kc, ks, rvec, tvec) for _, c, s in fit_set]
    out = PairFit(
        rvec,
        tvec,
        float(rms),
        float(np.sqrt(np.mean(np.square(transfer)))),
        [k for k, _, _ in fit_set],
        missed,
        flipped=flipped,
    )
    out.uncertainty = _bootstrap(stereo, fit_set, rvec, out.centre_mm)
    if test_set:
        errs = [transfer_rms_px(obj, c, s, kc, ks, rvec, tvec) for _, c, s in test_set]
        out.held_out_transfer_rms_px = float(np.sqrt(np.mean(np.square(errs))))
        out.held_out_poses = [k for k, _, _ in test_set]
    return out
