"""The proposed coarse-to-fine registration (001_..., "Multimodal image registration", steps
1-3) on one image pair, and on one snapshot-station view.

Pipeline of :func:`register_view` (the stage's default, method ``"sift-demons-depth"``):

1. preprocessing (:mod:`.preprocessing`): masks, G channel vs. the band nearest 740.7 nm,
   histogram matching;
2. adaptive-threshold SIFT coarse registration (:mod:`.coarse`) over the paper's similarity,
   affine and projective models plus, when depth is available, the depth-aware camera model
   (:mod:`.geometry`);
3. Demons in blocks until the SSIM gain is <= e2 (:mod:`.fine`);
4. (addition, needs depth) :func:`depth_consolidate`: the camera model fitted to the Demons
   field (optionally refined by ECC) replaces the free-form field (why: see its docstring);
5. (addition, the stage's default for a capture of several views) :func:`consolidate_views`:
   one camera model for all views (the cameras are rigidly mounted), fitted to every view's
   result and refined by ECC over the pixels both cameras see (:func:`_refine_joint_ecc`).
   On the simulated station (``python -m benchmarks registration``, 15 views) this takes the
   end-point error from 0.51 px (joint fit alone) to 0.27 px; one view alone cannot separate
   the camera's rotation from its translation for a small, distant plant (per-view ECC on the
   same pixels made it worse, 0.59 -> 0.63 px), several views at different holder angles can.

``RegistrationParams(depth_model=False, depth_refine=False)`` is the paper's method as
published (method ``"sift-demons"``); the baselines are in :mod:`.baselines`.

Fields of view and resolutions: the RGB camera (e.g. 1280 x 720, 90 deg) sees much more than the
snapshot camera (409 x 216, ~39 deg), but at about the same angular resolution. Registration
works in the fixed (colour) image's geometry, because the point cloud lives there (depth is
registered to colour), resampled by ``scale = fx_moving / fx_fixed`` (from the frames' own
intrinsics, never from poses; clipped to <= 1 so the colour image is only ever reduced) so a
working pixel is about one moving pixel and the feature scales and Demons' step and smoothing
mean the same in both images; and cropped, for Demons, to the plant's bounding box (plus a
margin) inside the moving camera's footprint, so the non-rigid step never spends time on the
part of the colour image the snapshot camera does not see. The final mapping is evaluated on the
full colour grid (:meth:`Registration.mapping`).
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import NDArray

from drivers.geometry import PinholeIntrinsics

from .coarse import CoarseParams, coarse_register
from .fine import FineParams, demons_refine
from .geometry import DepthGeometry
from .metrics import masked_ssim
from .preprocessing import PAPER_MOVING_NM, MaskParams, Prepared, match_to, prepare_pair
from .result import Registration, WorkGrid
from .threads import blas_single_thread


class RegistrationError(RuntimeError):
    """Registration could not produce a transform (too few features, empty masks)."""


@dataclass(frozen=True)
class RegistrationParams:
    coarse: CoarseParams = CoarseParams()
    fine: FineParams = FineParams()
    masks: MaskParams = MaskParams()
    moving_nm: float = PAPER_MOVING_NM
    roi_margin_px: int = 16
    demons: bool = True  # False: the coarse transform only
    # Demons on a common region: both images cut by the *fixed* plant mask dilated by this many
    # pixels, so leaf edges come from image content, not from two different segmentations
    # (HSV vs NDVI) whose boundaries disagree by a fraction of a pixel; < 0: the segmented images
    fine_region_px: int = 3
    depth_model: bool = (
        True  # let the depth-aware camera model compete in step 2 (needs depth + intrinsics)
    )
    depth_refine: bool = True  # after step 3, consolidate into the camera model (depth_consolidate)
    depth_ransac_px: float = 1.0
    # when the Demons field only feeds the camera-model fit (depth_refine with depth), Demons
    # stops at this pyramid level (FineParams.finest_level; 1: half resolution). On 15 simulated
    # views the full-resolution blocks never raised the SSIM above the upsampled half-resolution
    # field's, so the kept field, the fit and the joint model were the same; they cost ~0.08 s
    # CPU per pair. None: params.fine as given
    depth_demons_finest_level: int | None = 1
    # ECC refinement of the fitted camera model, one pass per smoothing scale; off by default:
    # the G/740 nm correlation peaks up to ~1 px away from the true pose on the simulated
    # station (it helped on an earlier version of the sim scene, hurt on the current one)
    ecc_smoothing_px: tuple[float, ...] = ()
    ecc_iterations: int = 20
    # the stage: one camera model for all views of a capture (consolidate_views), for captures
    # of at least joint_min_views registered views; fewer keep their per-view fits (on the
    # simulated station, 12 random subsets each: joint over 2 views 0.57 px mean against 0.43
    # per view, over 3 0.40 against 0.40, over 4 0.32 against 0.43 and never worse)
    joint_views: bool = True
    joint_min_views: int = 4
    # ... refined by ECC over every view's co-visible plant pixels (geometry.covisible_region),
    # one pass per smoothing scale; () keeps the fit to the Demons fields
    joint_ecc_smoothing_px: tuple[float, ...] = (1.0, 0.5)
    joint_ecc_iterations: int = 30
    covisible_jump_mm: float = 15.0
    covisible_occlusion_tol_mm: float = 10.0
    # with a stored camera model (camera_model.py): captures of fewer registered views use it
    # (joint fits over 2-5 views: 0.25-0.88 px on the simulated station, over 8: 0.23-0.27 px,
    # the stored model 0.25 px); the others fit their own and report its distance from the
    # stored one, warning above camera_model_drift_warn_px. A model fitted to the chessboard target
    # (calibrate registration --target) is used for every capture (the stage, _views_mapping)
    stored_model_below_views: int = 8
    camera_model_drift_warn_px: float = 1.0


def working_scale(
    fixed: PinholeIntrinsics | None, moving: PinholeIntrinsics | None
) -> tuple[float, float]:
    """Resampling of the fixed image that gives it the moving camera's pixel pitch (<= 1)."""
    if fixed is None or moving is None:
        return (1.0, 1.0)
    return (min(1.0, moving.fx / fixed.fx), min(1.0, moving.fy / fixed.fy))


def _resize(img: NDArray, shape: tuple[int, int], interp: int) -> NDArray:
    return cv2.resize(img, (shape[1], shape[0]), interpolation=interp)


def _scaled_shape(shape: tuple[int, ...], scale: tuple[float, float]) -> tuple[int, int]:
    h, w = shape[:2]
    return (max(int(round(h * scale[1])), 8), max(int(round(w * scale[0])), 8))


def scaled_fixed(
    fixed: NDArray, fixed_mask: NDArray[np.bool_], scale: tuple[float, float]
) -> tuple[NDArray[np.float32], NDArray[np.bool_], tuple[float, float]]:
    """The fixed image and mask on the working scale; returns the exact scale achieved."""
    if scale == (1.0, 1.0):
        return fixed.astype(np.float32), fixed_mask, scale
    h, w = fixed.shape
    shape = _scaled_shape(fixed.shape, scale)
    f = _resize(fixed.astype(np.float32), shape, cv2.INTER_AREA)
    m = _resize(fixed_mask.astype(np.float32), shape, cv2.INTER_AREA) >= 0.5
    return f, m, (shape[1] / w, shape[0] / h)


def scaled_image(fixed: NDArray, scale: tuple[float, float]) -> NDArray[np.float32]:
    """The image alone as :func:`scaled_fixed` resamples it (no mask to resample)."""
    if scale == (1.0, 1.0):
        return np.asarray(fixed, np.float32)
    return _resize(np.asarray(fixed, np.float32), _scaled_shape(fixed.shape, scale), cv2.INTER_AREA)


def _roi(
    fixed_mask: NDArray[np.bool_],
    warped_mask: NDArray[np.bool_],
    footprint: NDArray[np.bool_],
    margin: int,
) -> tuple[int, int, int, int]:
    m = (fixed_mask | warped_mask) & footprint
    if not m.any():
        raise RegistrationError(
            "the coarse transform puts no plant pixel inside the snapshot camera's footprint"
        )
    rows, cols = np.nonzero(m)
    h, w = fixed_mask.shape
    r0, c0 = max(rows.min() - margin, 0), max(cols.min() - margin, 0)
    r1, c1 = min(rows.max() + margin + 1, h), min(cols.max() + margin + 1, w)
    return int(r0), int(r1), int(c0), int(c1)


@blas_single_thread
def register_pair(
    fixed: NDArray,
    moving: NDArray,
    fixed_mask: NDArray[np.bool_] | None = None,
    moving_mask: NDArray[np.bool_] | None = None,
    scale: tuple[float, float] = (1.0, 1.0),
    params: RegistrationParams = RegistrationParams(),
    method: str = "sift-demons",
    geometry: DepthGeometry | None = None,
    fixed_full: NDArray | None = None,
    moving_full: NDArray | None = None,
) -> Registration:
    """Register ``moving`` to ``fixed`` (both [0, 1], segmented and brightness-balanced, step 1):
    adaptive feature coarse registration (step 2) then Demons (step 3). ``geometry`` (depth
    registered to ``fixed`` and both intrinsics) adds the depth-aware camera model to step 2.
    ``fixed_full``/``moving_full``: the images before segmentation, for Demons' common region."""
    t0 = time.perf_counter()
    fixed = np.asarray(fixed, np.float32)
    moving = np.asarray(moving, np.float32)
    if fixed.ndim != 2 or moving.ndim != 2:
        raise ValueError(
            f"fixed and moving must be 2-D images, got {fixed.shape} and {moving.shape}"
        )
    fmask = np.ones(fixed.shape, bool) if fixed_mask is None else np.asarray(fixed_mask, bool)
    mmask = np.ones(moving.shape, bool) if moving_mask is None else np.asarray(moving_mask, bool)
    fw, fwm, scale = scaled_fixed(fixed, fmask, scale)
    coarse = coarse_register(
        fw,
        moving,
        fwm,
        mmask,
        params.coarse,
        geometry if params.depth_model else None,
        WorkGrid(scale, (0, 0), fw.shape),
    )
    if coarse.transform is None:
        raise RegistrationError(
            f"coarse registration found no transform ({coarse.evaluations} candidates fitted)"
        )
    t_coarse = time.perf_counter() - t0
    hm, wm = moving.shape
    # a camera pose comes only from the depth-aware model, i.e. with a geometry
    coarse_map = (
        geometry.full_map(*coarse.pose)
        if coarse.pose is not None and geometry is not None
        else None
    )
    whole = Registration(
        method,
        coarse.transform,
        WorkGrid(scale, (0, 0), fw.shape),
        fixed.shape,
        moving.shape,
        coarse_map=coarse_map,
    )
    q = np.nan_to_num(whole.working_mapping(), nan=-10.0)
    footprint = (
        cv2.remap(
            np.ones((hm, wm), np.float32), q[..., 0], q[..., 1], cv2.INTER_NEAREST, borderValue=0
        )
        > 0.5
    )
    warped_mask = (
        cv2.remap(mmask.astype(np.float32), q[..., 0], q[..., 1], cv2.INTER_NEAREST, borderValue=0)
        > 0.5
    )
    r0, r1, c0, c1 = _roi(fwm, warped_mask, footprint, params.roi_margin_px)
    shift = np.array([[1, 0, c0], [0, 1, r0], [0, 0, 1.0]])
    t_roi = coarse.transform @ shift
    grid = WorkGrid(scale, (c0, r0), (r1 - r0, c1 - c0))
    # the fixed pixels the moving camera sees (2 px inside its frame edge): histogram matching,
    # SSIM and Demons use only these, or the unseen part of the fixed image biases all three
    seen = cv2.erode(footprint.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)[
        r0:r1, c0:c1
    ]
    f_roi, fm_roi = fw[r0:r1, c0:c1], fwm[r0:r1, c0:c1] & seen
    qr = q[r0:r1, c0:c1]
    m_roi = cv2.remap(moving, qr[..., 0], qr[..., 1], cv2.INTER_CUBIC, borderValue=0)
    wm_roi = warped_mask[r0:r1, c0:c1]
    # step 3 repeats the brightness balancing on the coarse-registered moving image
    m_roi = match_to(m_roi, f_roi, wm_roi, fm_roi)
    ssim_coarse = masked_ssim(f_roi, m_roi, fm_roi)
    if params.fine_region_px >= 0 and fixed_full is not None and moving_full is not None:
        k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * params.fine_region_px + 1,) * 2)
        region = cv2.dilate(fm_roi.astype(np.uint8), k).astype(bool) & seen
        ffull = scaled_image(fixed_full, scale)
        f_roi = np.where(region, ffull[r0:r1, c0:c1], 0.0).astype(np.float32)
        mf = cv2.remap(
            np.asarray(moving_full, np.float32),
            qr[..., 0],
            qr[..., 1],
            cv2.INTER_CUBIC,
            borderValue=0,
        )
        m_roi = match_to(mf, f_roi, region, region)
    info = {
        "coarse_model": coarse.model,
        "coarse_c": coarse.c,
        "coarse_d": coarse.d,
        "matches": coarse.matches,
        "inliers": coarse.inliers,
        "coarse_rounds": coarse.rounds,
        "coarse_evaluations": coarse.evaluations,
        "coarse_history": coarse.history,
        "seconds_coarse": t_coarse,
    }
    if coarse.pose is not None:
        info["moving_pose"] = {"rvec": coarse.pose[0].tolist(), "tvec_mm": coarse.pose[1].tolist()}
    disp = None
    ssim = ssim_coarse
    if params.demons:
        fp = params.fine
        if geometry is not None and params.depth_refine and params.depth_demons_finest_level:
            level = min(params.depth_demons_finest_level, max(fp.levels - 1, 0))
            fp = dataclasses.replace(fp, finest_level=max(fp.finest_level, level))
        fine = demons_refine(f_roi, m_roi, fm_roi, fp)
        disp = fine.displacement
        ssim = fine.ssim
        info.update({"demons_blocks": fine.blocks, "demons_history": fine.history})
    reg = Registration(
        method,
        t_roi,
        grid,
        fixed.shape,
        moving.shape,
        disp,
        ssim,
        ssim_coarse,
        time.perf_counter() - t0,
        info,
        coarse_map,
    )
    if geometry is not None and params.depth_refine:
        reg = depth_consolidate(reg, geometry, fixed, moving, fmask, mmask, params, (fw, fwm))
    reg.seconds = time.perf_counter() - t0
    return reg


def depth_consolidate(
    reg: Registration,
    geometry: DepthGeometry,
    fixed: NDArray,
    moving: NDArray,
    fixed_mask: NDArray[np.bool_],
    moving_mask: NDArray[np.bool_],
    params: RegistrationParams,
    scaled: tuple[NDArray, NDArray[np.bool_]] | None = None,
) -> Registration:
    """Replace the registration by the depth-aware camera model closest to it (PnP + RANSAC + LM
    on thousands of Demons correspondences inside the plant mask), optionally refined by ECC on
    the segmented images (``params.ecc_smoothing_px``; see :mod:`.geometry`).

    Why: Demons maximises intensity agreement, and between a colour G channel and a 740 nm band
    the two agree best at a mapping that is *not* the true one (view-dependent highlights,
    occlusion edges that differ between the viewpoints): on the simulated station
    (``python -m benchmarks registration``) its field stays 0.68 px from the true mapping while
    scoring an SSIM (0.945) close to the truth's (0.962). The
    camera model cannot bend to fit those differences, but it does follow the parallax exactly,
    so fitted to the dense Demons field (thousands of correspondences) it averages the
    intensity-driven errors out. If the fit fails the input registration is returned unchanged.
    ``scaled``: the fixed image and mask already on ``reg``'s working scale (saves resampling)."""
    from .geometry import fit_camera_dense, refine_camera_ecc

    pose, inliers = fit_camera_dense(
        geometry, reg.map_points, fixed_mask, ransac_px=params.depth_ransac_px
    )
    if pose is None:
        reg.info["depth_refine"] = "camera fit failed"
        return reg
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (3, 3))
    region = cv2.dilate(fixed_mask.astype(np.uint8), k).astype(bool)
    rho = float("nan")
    its = []
    for sigma in params.ecc_smoothing_px:
        pose, rho, it = refine_camera_ecc(
            geometry, fixed, moving, region, pose, smooth_px=sigma, iterations=params.ecc_iterations
        )
        its.append(it)
    return camera_registration(
        reg,
        geometry,
        pose,
        reg.method + "-depth",
        fixed,
        moving,
        fixed_mask,
        moving_mask,
        info={"dense_inliers": inliers, "ecc": rho, "ecc_iterations": its},
        scaled=scaled,
    )


def camera_registration(
    reg: Registration,
    geometry: DepthGeometry,
    pose: tuple[NDArray, NDArray],
    method: str,
    fixed: NDArray,
    moving: NDArray,
    fixed_mask: NDArray[np.bool_],
    moving_mask: NDArray[np.bool_],
    extra_seconds: float = 0.0,
    info: dict | None = None,
    scaled: tuple[NDArray, NDArray[np.bool_]] | None = None,
) -> Registration:
    """``reg`` with its mapping replaced by the camera model ``pose`` through ``geometry``,
    named ``method`` and scored like every other result (:func:`registered_ssim`); the SSIM
    ``reg`` reached (Demons') is kept as ``info["ssim_demons"]``."""
    out = Registration(
        method,
        reg.transform,
        reg.grid,
        reg.fixed_shape,
        reg.moving_shape,
        None,
        float("nan"),
        reg.ssim_coarse,
        reg.seconds + extra_seconds,
        dict(reg.info),
        geometry.full_map(*pose),
    )
    out.ssim = registered_ssim(out, fixed, moving, fixed_mask, moving_mask, scaled=scaled)
    out.info.update(
        {
            "ssim_demons": reg.info.get("ssim_demons", reg.ssim),
            **(info or {}),
            "moving_pose": {
                "rvec": np.asarray(pose[0]).tolist(),
                "tvec_mm": np.asarray(pose[1]).tolist(),
            },
        }
    )
    return out


def registered_ssim(
    reg: Registration,
    fixed: NDArray,
    moving: NDArray,
    fixed_mask: NDArray[np.bool_],
    moving_mask: NDArray[np.bool_],
    masks: str = "fixed",
    scaled: tuple[NDArray, NDArray[np.bool_]] | None = None,
) -> float:
    """SSIM of any registration result on its working grid inside the fixed plant mask, with the
    moving image brightness-balanced after warping (the common score of the comparison table).

    ``masks="fixed"`` (default): both images restricted to the *fixed* plant mask, as Demons'
    own SSIM (step 3, ``fine_region_px``). ``"own"``: the warped moving image keeps its own
    (NDVI) segmentation (the benchmark's ``ssim_mean_own_masks``). Why ``"fixed"``: with
    ``"own"`` every SSIM window on the plant's edge also sees moving-image plant pixels
    *outside* the fixed mask: background that the snapshot camera sees covered by a leaf
    (parallax), which any geometrically correct mapping must show there, and the two
    segmentations' disagreement. On the simulated station the true mapping scores 0.79 under
    ``"own"`` and 0.96 under ``"fixed"`` (``python -m benchmarks registration``).

    ``scaled``: ``fixed`` and ``fixed_mask`` already resampled to ``reg.grid.scale``
    (:func:`scaled_fixed`), e.g. by :func:`register_pair`: the same score without resampling
    the full colour frame again."""
    if masks not in ("fixed", "own"):
        raise ValueError(f"masks is {masks!r}; expected 'fixed' or 'own'")
    if scaled is None:
        fw, fwm, _ = scaled_fixed(np.asarray(fixed, np.float32), fixed_mask, reg.grid.scale)
    else:
        fw, fwm = scaled
    (c0, r0), (h, w) = reg.grid.origin, reg.grid.shape
    f, fm = fw[r0 : r0 + h, c0 : c0 + w], fwm[r0 : r0 + h, c0 : c0 + w]
    if f.shape != (h, w):
        raise ValueError("registration grid does not fit the fixed image")
    q = reg.working_mapping()
    m = cv2.remap(
        np.asarray(moving, np.float32), q[..., 0], q[..., 1], cv2.INTER_LINEAR, borderValue=0
    )
    if masks == "fixed":
        return masked_ssim(f, match_to(m, f, fm, fm), fm)
    mm = (
        cv2.remap(
            moving_mask.astype(np.float32), q[..., 0], q[..., 1], cv2.INTER_NEAREST, borderValue=0
        )
        > 0.5
    )
    return masked_ssim(f, match_to(m, f, mm, fm), fm)


@dataclass
class ViewRegistration:
    registration: Registration
    prepared: Prepared
    geometry: DepthGeometry | None = None
    extra: dict = field(default_factory=dict)


@blas_single_thread
def consolidate_views(
    views: list[ViewRegistration], params: RegistrationParams = RegistrationParams()
) -> tuple[list[Registration], dict]:
    """One camera model for all views of a capture (:func:`.geometry.fit_camera_joint`), fitted
    to every view's registration inside its plant mask; returns the views' new registrations
    (method ``...-joint``, same order) and a summary. Views without depth are passed through."""
    from .geometry import fit_camera_joint

    t0 = time.perf_counter()
    use = [v for v in views if v.geometry is not None]
    if len(use) < 2:
        return [v.registration for v in views], {
            "joint": False,
            "reason": "fewer than 2 views with depth",
        }
    pose, inliers = fit_camera_joint(
        [g for v in use if (g := v.geometry) is not None],
        [v.registration.map_points for v in use],
        [v.prepared.fixed_mask for v in use],
        params.depth_ransac_px,
    )
    if pose is None:
        return [v.registration for v in views], {
            "joint": False,
            "reason": "joint camera fit failed",
        }
    ecc: dict = {}
    if params.joint_ecc_smoothing_px:
        pose, ecc = _refine_joint_ecc(use, pose, params)
    seconds = (time.perf_counter() - t0) / len(use)
    out = [
        v.registration
        if v.geometry is None
        else _with_camera_pose(v, pose, "joint", seconds, {"joint_inliers": inliers})
        for v in views
    ]
    return out, {
        "joint": True,
        "inliers": inliers,
        "views": len(use),
        "seconds_per_view": seconds,
        **ecc,
        "moving_pose": {
            "rvec": np.asarray(pose[0]).tolist(),
            "tvec_mm": np.asarray(pose[1]).tolist(),
        },
    }


@blas_single_thread
def apply_camera_model(views: list[ViewRegistration], model) -> list[Registration]:
    """Every view's registration replaced by the stored camera model's mapping
    (:class:`.camera_model.CameraModel`, method ``...-depth-calibrated``); views without depth
    keep their own. Raises :class:`.camera_model.CameraModelError` if the model was calibrated
    for other cameras."""
    out = []
    for v in views:
        if v.geometry is None:
            out.append(v.registration)
            continue
        model.check_cameras(v.geometry.fixed, v.geometry.moving)
        out.append(_with_camera_pose(v, model.pose, "calibrated"))
    return out


def _with_camera_pose(
    v: ViewRegistration,
    pose: tuple[NDArray, NDArray],
    kind: str,
    extra_seconds: float = 0.0,
    info: dict | None = None,
) -> Registration:
    """:func:`camera_registration` of one view (method ``...-depth-<kind>``)."""
    reg, pr = v.registration, v.prepared
    if v.geometry is None:
        raise RegistrationError(f"{reg.method}: a camera model needs the view's depth geometry")
    return camera_registration(
        reg,
        v.geometry,
        pose,
        reg.method.removesuffix("-depth") + f"-depth-{kind}",
        pr.fixed,
        pr.moving,
        pr.fixed_mask,
        pr.moving_mask,
        extra_seconds,
        info,
    )


def _refine_joint_ecc(
    views: list[ViewRegistration], pose: tuple[NDArray, NDArray], params: RegistrationParams
) -> tuple[tuple[NDArray, NDArray], dict]:
    """ECC refinement of the joint camera model (:func:`.geometry.refine_camera_ecc_views`) on the
    unsegmented G and 740 nm images, over each view's co-visible plant pixels under the fitted
    pose (:func:`.geometry.covisible_region`).

    Why: the Demons fields the joint model is fitted to are pulled along the camera baseline at
    occlusion edges, where the two viewpoints see different surfaces; on the simulated station
    the fitted model is then ~0.5 px off everywhere (it carries the bias), while the intensity
    correlation over the co-visible pixels peaks within 0.1 px of the true mapping. ECC near an
    already good pose converges in a few steps; the smoothing scales widen its capture range."""
    from .geometry import EccView, covisible_region, refine_camera_ecc_views

    ecc_views = []
    for v in views:
        if v.geometry is None:
            raise RegistrationError("ECC refinement needs every view's depth geometry")
        region = covisible_region(
            v.geometry,
            pose,
            v.prepared.fixed_mask,
            jump_mm=params.covisible_jump_mm,
            occlusion_tol_mm=params.covisible_occlusion_tol_mm,
        )
        pr = v.prepared
        fixed = pr.fixed if pr.fixed_full is None else pr.fixed_full
        moving = pr.moving if pr.moving_full is None else pr.moving_full
        ecc_views.append(EccView(v.geometry, fixed, moving, region))
    rho, its = float("nan"), []
    for sigma in params.joint_ecc_smoothing_px:
        pose, rho, it = refine_camera_ecc_views(ecc_views, pose, params.joint_ecc_iterations, sigma)
        its.append(it)
    return pose, {
        "ecc": rho,
        "ecc_iterations": its,
        "covisible_px": [int(e.region.sum()) for e in ecc_views],
    }


@blas_single_thread
def register_view(
    color: NDArray[np.uint8],
    depth_mm: NDArray | None,
    cube: NDArray,
    wavelengths_nm: NDArray,
    fixed_intrinsics: PinholeIntrinsics | None = None,
    moving_intrinsics: PinholeIntrinsics | None = None,
    params: RegistrationParams = RegistrationParams(),
    method=None,
) -> ViewRegistration:
    """Steps 1-3 for one snapshot-station view: colour + registered depth (fixed) and a snapshot
    cube (moving). ``method(fixed, moving, fmask, mmask, scale)`` replaces the proposed method
    (the baselines); default :func:`register_pair`."""
    t0 = time.perf_counter()
    prep = prepare_pair(color, depth_mm, cube, wavelengths_nm, params.moving_nm, params.masks)
    scale = working_scale(fixed_intrinsics, moving_intrinsics)
    geom = None
    if method is None:
        if (
            depth_mm is not None
            and fixed_intrinsics is not None
            and moving_intrinsics is not None
            and (params.depth_model or params.depth_refine)
        ):
            geom = DepthGeometry(
                np.asarray(depth_mm, np.float32), fixed_intrinsics, moving_intrinsics
            )
        reg = register_pair(
            prep.fixed,
            prep.moving,
            prep.fixed_mask,
            prep.moving_mask,
            scale,
            params,
            geometry=geom,
            fixed_full=prep.fixed_full,
            moving_full=prep.moving_full,
        )
    else:
        reg = method(prep.fixed, prep.moving, prep.fixed_mask, prep.moving_mask, scale)
    reg.seconds = time.perf_counter() - t0
    return ViewRegistration(reg, prep, geom)
