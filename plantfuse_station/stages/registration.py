"""Stage "registration": the snapshot station's fusion (001_..., "Multimodal image registration").

For every view: register the snapshot cube to the RGB-D frame (preprocessing, adaptive feature
coarse registration, Demons, depth-aware camera model); then, the two cameras being rigidly
mounted together, fit one camera model to all views (``RegistrationParams.joint_views``), or,
for a capture of fewer than ``RegistrationParams.stored_model_below_views`` views, use the
station's stored camera model when the calibration has one (:meth:`StationCalibration.camera_model`,
written by ``plantfuse calibrate registration``; :mod:`processing.registration.camera_model`);
map all bands onto the plant's RGB-D points, give the clouds to the later stages in
``products.data.clouds`` (one :class:`processing.cloud.SpectralCloud` per view, in view
order) and the registrations in ``products.data.registrations``, and write one PLY per view. A view that cannot be registered is reported in
``products.metrics["registration"]`` and skipped; the stage fails only if no view registers.

Points are in the station frame when the calibration gives the RGB-D camera's pose
(:meth:`StationCalibration.rgbd_pose`) or the station geometry file its surveyed mounting,
else in the RGB-D camera frame; ``cloud.frame`` says which.

Dark: the capture's own dark frames (``inputs.dark_frame``, their mean per
pixel and band, recorded with the lamps off before the views) are taken off the spectra at each
point's snapshot pixel (undistorted as the cube is), and the clouds say so
(``dark_frame_subtracted``: the correction stage then subtracts nothing more). A recording without
dark frames (made before captures took them, or ``capture.dark_frames: 0``) gets a warning (views
assembled in memory, with no recording, do not);
``inputs.options.dark_dn`` (DN offset of the camera's dark level) is then taken off the spectra and
recorded on each cloud (``dark_subtracted_dn``), and the correction stage removes the rest of the
reference model's per-band dark level. ``products.metrics["registration"]["dark"]`` says which.

Lenses: registration works on pinhole images. Each view is first undistorted
(:mod:`processing.undistort`): the RGB-D frame through the distortion it reports (its factory
calibration) or the station's intrinsics file's ``depth`` entry, the snapshot cube through the
file's ``snapshot`` entry (``plantfuse calibrate intrinsics``; a snapshot camera does not know
its lens). The undistorted views go to the later stages as ``products.data.pinhole_views``
(correction's shadows), with the pinhole intrinsics they now have; ``products.metrics
["registration"]["undistorted"]`` says which cameras were undistorted and from where.
"""

from __future__ import annotations

import dataclasses
import logging
from typing import Any, Mapping, Sequence

import numpy as np
from pydantic import JsonValue

from drivers.geometry import PinholeIntrinsics, Pose
from plantfuse_station.config import StationConfig
from plantfuse_station.stages.pipeline import (
    CaptureInputs,
    Products,
    SnapshotView,
    StationCalibration,
    register_stage,
)
from plantfuse_station.stages.stage_files import area_intrinsics
from processing.registration import RegistrationParams, register_view
from processing.export import ply_sidecar_path, write_ply
from processing.registration.pointcloud import spectral_cloud
from processing.segmentation import ndvi
from processing.registration.camera_model import CameraModel, CameraModelError, mapping_drift_px
from processing.registration.register import (
    RegistrationError,
    ViewRegistration,
    apply_camera_model,
    consolidate_views,
)
from processing.registration.result import Registration
from processing.cloud import SpectralCloud

log = logging.getLogger(__name__)


def rgbd_pose(calibration: StationCalibration | None) -> Pose | None:
    return None if calibration is None else calibration.rgbd_pose()


def surveyed_rgbd_pose(cfg: StationConfig) -> Pose | None:
    """The RGB-D sensor's mounting from the station geometry file (the surveyed poses the
    correction stage uses too), when the calibration gives none; None without the file."""
    from plantfuse_station.geometry import geometry_path, load_geometry

    path = geometry_path(cfg)
    if not path.exists():
        return None
    geo = load_geometry(path, cfg.station_id)
    return geo.depth_pose() if geo.depth_camera is not None else None


def undistort_views(
    views: Sequence[SnapshotView], calibrated: Mapping[str, PinholeIntrinsics]
) -> tuple[list[SnapshotView], dict[str, str]]:
    """Pinhole versions of the views (see the module docstring) and what was done."""
    from processing.undistort import undistort_image

    done: dict[str, str] = {}
    out: list[SnapshotView] = []
    for view in views:
        rgbd, spec = view.rgbd, view.spectral
        ri = calibrated.get("depth") or rgbd.intrinsics
        if (ri.width, ri.height) != (rgbd.intrinsics.width, rgbd.intrinsics.height):
            raise ValueError(
                f"calibrated depth intrinsics are {ri.width} x {ri.height}, the frames "
                f"{rgbd.intrinsics.width} x {rgbd.intrinsics.height}"
            )
        if ri.has_distortion:
            rgbd = dataclasses.replace(
                rgbd,
                depth_mm=undistort_image(rgbd.depth_mm, ri, nearest=True),
                color=None if rgbd.color is None else undistort_image(rgbd.color, ri),
                amplitude=None if rgbd.amplitude is None else undistort_image(rgbd.amplitude, ri),
                intrinsics=ri.undistorted(),
            )
            done["depth"] = "intrinsics file" if "depth" in calibrated else "reported by the sensor"
        si = snapshot_lens(calibrated, spec.intrinsics)
        if si is not None:
            spec = dataclasses.replace(
                spec, cube=undistort_image(spec.cube, si), intrinsics=si.undistorted()
            )
            done["snapshot"] = (
                "intrinsics file" if "snapshot" in calibrated else "reported by the camera"
            )
        out.append(dataclasses.replace(view, rgbd=rgbd, spectral=spec))
    return out, done


def snapshot_lens(
    calibrated: Mapping[str, PinholeIntrinsics], reported: PinholeIntrinsics
) -> PinholeIntrinsics | None:
    """The snapshot lens its frames are undistorted through (the intrinsics file's ``snapshot``
    entry, else the distortion the camera reports), None when they stay as recorded."""
    si = calibrated.get("snapshot") or reported
    if (si.width, si.height) != (reported.width, reported.height):
        raise ValueError(
            f"calibrated snapshot intrinsics are {si.width} x {si.height}, the frames "
            f"{reported.width} x {reported.height}"
        )
    return si if si.has_distortion or "snapshot" in calibrated else None


def capture_dark(
    inputs: CaptureInputs, calibrated: Mapping[str, PinholeIntrinsics], products: Products
) -> np.ndarray | None:
    """The capture's own dark (rows, cols, bands) on the grid of the undistorted cubes, or None
    (with the warning) for a recording without dark frames."""
    from processing.undistort import undistort_image

    dark = inputs.dark_frame
    if dark is None:
        if inputs.recording.mcap_path:  # a recording (not views assembled in memory) without them
            products.warn(
                "registration",
                f"capture {inputs.capture_id} has no dark frames (recorded before captures "
                "took them, or capture.dark_frames: 0): the spectra keep the sensor's "
                "per-pixel dark; the correction stage subtracts the reference model's "
                "per-band dark level",
            )
        return None
    spec = inputs.views[0].spectral
    if dark.shape != spec.cube.shape:
        raise ValueError(
            f"the capture's dark frames are {dark.shape}, its snapshot cubes {spec.cube.shape}"
        )
    si = snapshot_lens(calibrated, spec.intrinsics)
    return np.asarray(
        dark if si is None else undistort_image(np.asarray(dark, np.float32), si), np.float32
    )


def register_views(
    views: Sequence[SnapshotView], params: RegistrationParams, capture_id: str = ""
) -> tuple[list[dict[str, object]], list[tuple[int, SnapshotView, ViewRegistration]]]:
    """Steps 1-3 for every view: a report entry per view (``error`` where it failed: no colour
    image, no plant, no transform) and ``(view index, view, ViewRegistration)`` for those that
    registered."""
    report: list[dict[str, object]] = []
    done: list[tuple[int, SnapshotView, ViewRegistration]] = []
    for i, view in enumerate(views):
        rgbd, spec = view.rgbd, view.spectral
        entry: dict[str, object] = {"view": i, "angle_deg": float(view.angle_deg)}
        report.append(entry)
        if rgbd.color is None:
            entry["error"] = "RGB-D frame has no colour image"
            continue
        try:
            vr = register_view(
                rgbd.color,
                rgbd.depth_mm,
                spec.cube,
                spec.wavelengths_nm,
                rgbd.intrinsics,
                spec.intrinsics,
                params,
            )
        except (RegistrationError, ValueError) as e:
            entry["error"] = str(e)
            log.warning("capture %s view %d: registration failed: %s", capture_id, i, e)
            continue
        done.append((i, view, vr))
    return report, done


@register_stage(
    "registration",
    families=("snapshot",),
    needs=("views",),
    uses=("calibration",),
    gives=("clouds", "registrations", "pinhole_views"),
)
def registration_stage(
    inputs: CaptureInputs, products: Products, params: RegistrationParams | None = None
) -> None:
    if inputs.family != "snapshot":
        raise ValueError(
            f"registration is the snapshot station's fusion; capture family is {inputs.family!r}"
        )
    if not inputs.views:
        raise ValueError("capture has no snapshot views")
    params = params or inputs.options.registration or RegistrationParams()
    calibrated = area_intrinsics(inputs.station)
    views, undistorted = undistort_views(inputs.views, calibrated)
    dark = capture_dark(inputs, calibrated, products)
    pose = rgbd_pose(inputs.calibration) or surveyed_rgbd_pose(inputs.station)
    model = _stored_camera_model(inputs)
    report, done = register_views(views, params, inputs.capture_id)
    regs, joint, stored = _views_mapping(
        [vr for _, _, vr in done], model, params, inputs.capture_id
    )
    for key in ("warning", "problem"):
        if key in stored:
            products.warn("registration", f"stored camera model: {stored[key]}")
    clouds = []
    for (i, view, vr), reg in zip(done, regs):
        cloud = _view_cloud(i, view, vr, reg, pose, inputs, products, dark)
        clouds.append(cloud)
        report[i].update(_view_report(reg, cloud))
    ok = [e for e in report if "error" not in e]
    products.metrics["registration"] = {
        **_summary(report, ok),
        "joint": joint,
        "camera_model": stored,
        "undistorted": dict(undistorted),
        "dark": (
            f"capture's own: mean of {inputs.dark_frames} dark frames, per pixel and band"
            if dark is not None
            else f"none in this capture: options.dark_dn {float(inputs.options.dark_dn):g} DN, then the "
            "reference model's per-band dark level"
        ),
    }
    if not ok:
        raise RegistrationError(f"no view registered: {[e['error'] for e in report]}")
    products.data.clouds = clouds
    products.data.registrations = regs
    products.data.pinhole_views = views


def _stored_camera_model(inputs: CaptureInputs) -> CameraModel | None:
    """The calibration's camera model of the snapshot pair (None without a calibration)."""
    try:
        return None if inputs.calibration is None else inputs.calibration.camera_model()
    except CameraModelError as e:
        raise ValueError(f"calibration: {e}") from None


def _view_report(reg: Registration, cloud: SpectralCloud) -> dict[str, Any]:
    """One registered view's entry of the stage's metrics."""
    return {
        "method": reg.method,
        "ssim": reg.ssim,
        "ssim_coarse": reg.ssim_coarse,
        "ssim_demons": reg.info.get("ssim_demons", reg.ssim),
        "seconds": reg.seconds,
        "coarse_model": reg.info.get("coarse_model"),
        "inliers": reg.info.get("inliers"),
        "points": len(cloud),
        "frame": cloud.frame,
    }


def _summary(report: list[dict[str, Any]], ok: list[dict[str, Any]]) -> dict[str, Any]:
    """Views registered and failed, mean SSIM and seconds per view over the registered ones."""

    def mean(key: str) -> float:
        return float(np.mean(np.asarray([e[key] for e in ok], float))) if ok else float("nan")

    return {
        "views": report,
        "registered": len(ok),
        "failed": len(report) - len(ok),
        "ssim_mean": mean("ssim"),
        "seconds_per_view": mean("seconds"),
    }


def _views_mapping(
    vrs: list[ViewRegistration],
    model: CameraModel | None,
    params: RegistrationParams,
    capture_id: str,
) -> tuple[list[Registration], dict[str, Any], dict[str, JsonValue]]:
    """Each view's mapping: the stored camera model for a capture of few views, else the views'
    joint camera model (001_..., "Multimodal image registration": one rig, one mapping), else each
    view's own fit. Returns (registrations, the joint fit's report, the stored model's report)."""
    joint: dict[str, Any] = {"joint": False, "reason": "disabled"}  # consolidate_views' report
    regs = [vr.registration for vr in vrs]
    stored = _stored_model_report(model)
    # a model from the target (calibrate registration --target) is better constrained than any
    # plant capture's own joint fit: used for every capture; the capture's own fit, where it has
    # enough views for one, only reports the drift
    from_target = model is not None and model.info.get("source") == "target"
    if model is not None and (len(vrs) < params.stored_model_below_views or from_target):
        try:
            regs = apply_camera_model(vrs, model)
            stored["used"] = True
            joint = {
                "joint": False,
                "reason": "the stored camera model, fitted to the target"
                if from_target
                else f"{len(vrs)} views (< stored_model_below_views {params.stored_model_below_views}): "
                "the stored camera model",
            }
        except CameraModelError as e:
            stored["problem"] = str(e)
            log.warning("capture %s: stored registration camera model not used: %s", capture_id, e)
    if (
        model is not None
        and stored["used"]
        and from_target
        and params.joint_views
        and len(vrs) >= params.stored_model_below_views
    ):
        _, own = consolidate_views(vrs, params)
        if own.get("joint"):
            _report_drift(stored, model, own, vrs, params, capture_id)
    if not stored["used"] and params.joint_views:
        if len(vrs) >= max(2, params.joint_min_views):
            regs, joint = consolidate_views(vrs, params)
            if model is not None and joint.get("joint") and "problem" not in stored:
                _report_drift(stored, model, joint, vrs, params, capture_id)
        else:
            joint = {
                "joint": False,
                "reason": f"{len(vrs)} views (< joint_min_views {params.joint_min_views}): "
                "each view's own fit",
            }
    return regs, joint, stored


def _view_cloud(
    i: int,
    view: SnapshotView,
    vr: ViewRegistration,
    reg: Registration,
    pose: Pose | None,
    inputs: CaptureInputs,
    products: Products,
    dark: np.ndarray | None = None,
) -> SpectralCloud:
    """One registered view's spectral cloud (the capture's dark, else ``options.dark_dn``, off;
    true colour from the RGB-D frame), written as ``cloud_view<i>.ply``."""
    rgbd, spec = view.rgbd, view.spectral
    assert rgbd.color is not None  # register_views skipped the views without one
    cloud = spectral_cloud(
        reg,
        spec.cube,
        spec.wavelengths_nm,
        rgbd.depth_mm,
        rgbd.intrinsics,
        vr.prepared.fixed_mask,
        pose,
        view_id=i,
        dark_dn=float(inputs.options.dark_dn) if dark is None else dark,
        meta={
            "angle_deg": float(view.angle_deg),
            "capture_id": inputs.capture_id,
            "moving_band_nm": float(spec.wavelengths_nm[vr.prepared.moving_band]),
        },
    )
    cloud.integration_ms = float(spec.exposure_ms)
    assert cloud.grid_index is not None
    rows, cols = cloud.grid_index.T
    # the spectra have the dark level taken off already (cloud.dark_subtracted_dn)
    scalars = {
        "ndvi": ndvi(cloud.spectra, cloud.wavelengths_nm, offset=0.0).astype(np.float32),
        "row": rows.astype(np.int32),
        "col": cols.astype(np.int32),
    }
    # true colour from the RGB-D frame (the snapshot bands start at 650 nm: no pseudo-RGB);
    # on the cloud, so the corrected cloud, its PLY and the products MCAP show it too
    cloud.rgb = np.ascontiguousarray(rgbd.color[rows, cols], np.uint8)
    path = write_ply(products.path(f"cloud_view{i:02d}.ply"), cloud, scalars)
    products.add_file(f"cloud_ply_view{i:02d}", path)
    products.add_file(f"cloud_ply_view{i:02d}_bands", ply_sidecar_path(path))
    return cloud


def _stored_model_report(model: CameraModel | None) -> dict[str, JsonValue]:
    if model is None:
        return {"stored": False, "used": False}
    return {
        "stored": True,
        "used": False,
        "views": model.info.get("views"),
        "source": model.info.get("source"),
        "created": model.info.get("created"),
    }


def _report_drift(
    stored: dict[str, JsonValue],
    model: CameraModel,
    joint: dict[str, Any],
    vrs: list[ViewRegistration],
    params: RegistrationParams,
    capture_id: str,
) -> None:
    """How far this capture's own joint camera model maps the plant from the stored model's
    mapping (mean over views, snapshot pixels); a warning above
    ``params.camera_model_drift_warn_px``: a camera may have moved on its adapter."""
    pose = (np.asarray(joint["moving_pose"]["rvec"]), np.asarray(joint["moving_pose"]["tvec_mm"]))
    with_depth = [(vr, vr.geometry) for vr in vrs if vr.geometry is not None]
    try:
        for _, geo in with_depth:
            model.check_cameras(geo.fixed, geo.moving)
    except CameraModelError as e:
        stored["problem"] = str(e)
        return
    drift = float(
        np.nanmean(
            [
                mapping_drift_px(geo, pose, model.pose, vr.prepared.fixed_mask)
                for vr, geo in with_depth
            ]
        )
    )
    stored["drift_px"] = drift
    if drift > params.camera_model_drift_warn_px:
        stored["warning"] = (
            f"this capture's camera model maps the plant {drift:.2f} px from the stored one "
            f"(> {params.camera_model_drift_warn_px} px): has a camera moved? "
            "recalibrate with plantfuse calibrate registration"
        )
        log.warning("capture %s: %s", capture_id, stored["warning"])
