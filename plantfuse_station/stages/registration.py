"""Stage "registration": the snapshot station's fusion (001_..., "Multimodal image registration").

For every view: register the snapshot cube to the RGB-D frame (preprocessing, adaptive feature
coarse registration, Demons, depth-aware camera model); then, the two cameras being rigidly
mounted together, fit one camera model to all views (``RegistrationParams.joint_views``), or,
for a capture of fewer than ``RegistrationParams.stored_model_below_views`` views, use the
station's stored camera model when the calibration has one (``calibration["snapshot_registration"]``,
written by ``plantfuse calibrate registration``; :mod:`processing.registration.camera_model`);
map all bands onto the plant's RGB-D points, hand the clouds to the later stages in
``products.data["clouds"]`` (one :class:`processing.cloud.SpectralCloud` per view, in view
order) and write one PLY per view. A view that cannot be registered is reported in
``products.metrics["registration"]`` and skipped; the stage fails only if no view registers.

Points are in the station frame when the calibration gives the RGB-D camera's pose
(``calibration["rgbd_to_station"]`` or ``["depth_to_station"]``, a :meth:`Pose.to_dict`), else
in the RGB-D camera frame; ``cloud.meta["frame"]`` says which. ``inputs.extra["dark_dn"]`` (DN
offset) only affects the NDVI written to the PLY; the spectra are the camera's DN.

Lenses: registration works on pinhole images. Each view is first undistorted
(:mod:`processing.undistort`): the RGB-D frame through the distortion it reports (its factory
calibration) or the station's intrinsics file's ``depth`` entry, the snapshot cube through the
file's ``snapshot`` entry (``plantfuse calibrate intrinsics``; a snapshot camera does not know
its lens). The undistorted views replace ``inputs.views`` for the later stages (correction's
shadows, multiview), with the pinhole intrinsics they now have; ``products.metrics
["registration"]["undistorted"]`` says which cameras were undistorted and from where.
"""

from __future__ import annotations

import dataclasses
import logging

import numpy as np

from drivers.geometry import Pose
from plantfuse_station.stages.pipeline import CaptureInputs, Products, register_stage
from plantfuse_station.stages.stage_files import area_intrinsics
from processing.registration import RegistrationParams, register_view
from processing.export import ply_sidecar_path, write_ply
from processing.registration.pointcloud import spectral_cloud
from processing.segmentation import ndvi
from processing.registration.camera_model import CameraModelError, camera_model_from_calibration, mapping_drift_px
from processing.registration.register import RegistrationError, apply_camera_model, consolidate_views

log = logging.getLogger(__name__)
POSE_KEYS = ("rgbd_to_station", "depth_to_station")


def rgbd_pose(calibration: dict | None) -> Pose | None:
    for key in POSE_KEYS:
        if calibration and calibration.get(key) is not None:
            try:
                return Pose.from_dict(calibration[key])
            except (KeyError, ValueError, TypeError) as e:
                raise ValueError(f"calibration[{key!r}] is not a pose: {e}") from None
    return None


def surveyed_rgbd_pose(cfg) -> Pose | None:
    """The RGB-D sensor's mounting from the station geometry file (the surveyed poses the
    correction stage uses too), when the calibration gives none; None without the file."""
    from plantfuse_station.geometry import geometry_path, load_geometry

    path = geometry_path(cfg)
    if not path.exists():
        return None
    geo = load_geometry(path, cfg.station_id)
    return geo.depth_pose() if geo.depth_camera is not None else None


def undistort_views(views, calibrated: dict) -> tuple[list, dict]:
    """Pinhole versions of the views (see the module docstring) and what was done."""
    from processing.undistort import undistort_image

    done: dict = {}
    out = []
    for view in views:
        rgbd, spec = view.rgbd, view.spectral
        ri = calibrated.get("depth") or rgbd.intrinsics
        if (ri.width, ri.height) != (rgbd.intrinsics.width, rgbd.intrinsics.height):
            raise ValueError(f"calibrated depth intrinsics are {ri.width} x {ri.height}, the frames "
                             f"{rgbd.intrinsics.width} x {rgbd.intrinsics.height}")
        if ri.has_distortion:
            rgbd = dataclasses.replace(
                rgbd, depth_mm=undistort_image(rgbd.depth_mm, ri, nearest=True),
                color=None if rgbd.color is None else undistort_image(rgbd.color, ri),
                amplitude=None if rgbd.amplitude is None else undistort_image(rgbd.amplitude, ri),
                intrinsics=ri.undistorted())
            done["depth"] = "intrinsics file" if "depth" in calibrated else "reported by the sensor"
        si = calibrated.get("snapshot") or spec.intrinsics
        if (si.width, si.height) != (spec.intrinsics.width, spec.intrinsics.height):
            raise ValueError(f"calibrated snapshot intrinsics are {si.width} x {si.height}, the frames "
                             f"{spec.intrinsics.width} x {spec.intrinsics.height}")
        if si.has_distortion or "snapshot" in calibrated:
            spec = dataclasses.replace(spec, cube=undistort_image(spec.cube, si), intrinsics=si.undistorted())
            done["snapshot"] = "intrinsics file" if "snapshot" in calibrated else "reported by the camera"
        out.append(dataclasses.replace(view, rgbd=rgbd, spectral=spec))
    return out, done


def register_views(views, params: RegistrationParams, capture_id: str = "") -> tuple[list[dict], list]:
    """Steps 1-3 for every view: a report entry per view (``error`` where it failed: no colour
    image, no plant, no transform) and ``(view index, view, ViewRegistration)`` for those that
    registered."""
    report, done = [], []
    for i, view in enumerate(views):
        rgbd, spec = view.rgbd, view.spectral
        entry = {"view": i, "angle_deg": float(view.angle_deg)}
        report.append(entry)
        if rgbd.color is None:
            entry["error"] = "RGB-D frame has no colour image"
            continue
        try:
            vr = register_view(rgbd.color, rgbd.depth_mm, spec.cube, spec.wavelengths_nm, rgbd.intrinsics,
                               spec.intrinsics, params)
        except (RegistrationError, ValueError) as e:
            entry["error"] = str(e)
            log.warning("capture %s view %d: registration failed: %s", capture_id, i, e)
            continue
        done.append((i, view, vr))
    return report, done


@register_stage("registration")
def registration_stage(inputs: CaptureInputs, products: Products, params: RegistrationParams | None = None) -> None:
    if inputs.family != "snapshot":
        raise ValueError(f"registration is the snapshot station's fusion; capture family is {inputs.family!r}")
    if not inputs.views:
        raise ValueError("capture has no snapshot views")
    params = params or RegistrationParams()
    inputs.views, undistorted = undistort_views(inputs.views, area_intrinsics(inputs.station))
    pose = rgbd_pose(inputs.calibration) or surveyed_rgbd_pose(inputs.station)
    try:
        model = camera_model_from_calibration(inputs.calibration)
    except CameraModelError as e:
        raise ValueError(f"calibration: {e}") from None
    report, done = register_views(inputs.views, params, inputs.capture_id)
    joint: dict = {"joint": False, "reason": "disabled"}
    regs = [vr.registration for _, _, vr in done]
    vrs = [vr for _, _, vr in done]
    stored = _stored_model_report(model)
    if model is not None and len(done) < params.stored_model_below_views:
        try:
            regs = apply_camera_model(vrs, model)
            stored["used"] = True
            joint = {"joint": False, "reason": f"{len(done)} views (< stored_model_below_views "
                                              f"{params.stored_model_below_views}): the stored camera model"}
        except CameraModelError as e:
            stored["problem"] = str(e)
            log.warning("capture %s: stored registration camera model not used: %s", inputs.capture_id, e)
    if not stored["used"] and params.joint_views:
        if len(done) >= max(2, params.joint_min_views):
            regs, joint = consolidate_views(vrs, params)
            if model is not None and joint.get("joint") and "problem" not in stored:
                _report_drift(stored, model, joint, vrs, params, inputs.capture_id)
        else:
            joint = {"joint": False, "reason": f"{len(done)} views (< joint_min_views {params.joint_min_views}): "
                                              "each view's own fit"}
    for key in ("warning", "problem"):
        if key in stored:
            products.warn("registration", f"stored camera model: {stored[key]}")
    clouds = []
    for (i, view, vr), reg in zip(done, regs):
        rgbd, spec = view.rgbd, view.spectral
        cloud = spectral_cloud(reg, spec.cube, spec.wavelengths_nm, rgbd.depth_mm, rgbd.intrinsics,
                               vr.prepared.fixed_mask, pose, view_id=i,
                               meta={"angle_deg": float(view.angle_deg), "capture_id": inputs.capture_id,
                                     "moving_band_nm": float(spec.wavelengths_nm[vr.prepared.moving_band])})
        rows, cols = cloud.grid_index.T
        dark = float(inputs.extra.get("dark_dn", 0.0))
        scalars = {"ndvi": ndvi(cloud.spectra, cloud.wavelengths_nm, offset=dark).astype(np.float32),
                   "row": rows.astype(np.int32), "col": cols.astype(np.int32)}
        # true colour from the RGB-D frame (the snapshot bands start at 650 nm: no pseudo-RGB);
        # on the cloud, so the corrected cloud, its PLY and the products MCAP show it too
        cloud.rgb = np.ascontiguousarray(rgbd.color[rows, cols], np.uint8)
        path = write_ply(products.path(f"cloud_view{i:02d}.ply"), cloud, scalars)
        products.add_file(f"cloud_ply_view{i:02d}", path)
        products.add_file(f"cloud_ply_view{i:02d}_bands", ply_sidecar_path(path))
        clouds.append(cloud)
        report[i].update({"method": reg.method, "ssim": reg.ssim, "ssim_coarse": reg.ssim_coarse,
                          "ssim_demons": reg.info.get("ssim_demons", reg.ssim), "seconds": reg.seconds,
                          "coarse_model": reg.info.get("coarse_model"), "inliers": reg.info.get("inliers"),
                          "points": len(cloud), "frame": cloud.meta["frame"]})
    ok = [e for e in report if "error" not in e]
    products.metrics["registration"] = {
        "views": report, "registered": len(ok), "failed": len(report) - len(ok),
        "ssim_mean": float(np.mean([e["ssim"] for e in ok])) if ok else float("nan"),
        "seconds_per_view": float(np.mean([e["seconds"] for e in ok])) if ok else float("nan"),
        "joint": joint, "camera_model": stored, "undistorted": undistorted}
    if not ok:
        raise RegistrationError(f"no view registered: {[e['error'] for e in report]}")
    products.data["clouds"] = clouds
    products.data["registrations"] = regs


def _stored_model_report(model) -> dict:
    if model is None:
        return {"stored": False, "used": False}
    return {"stored": True, "used": False, "views": model.info.get("views"), "source": model.info.get("source"),
            "created": model.info.get("created")}


def _report_drift(stored: dict, model, joint: dict, vrs, params: RegistrationParams, capture_id: str) -> None:
    """How far this capture's own joint camera model maps the plant from the stored model's
    mapping (mean over views, snapshot pixels); a warning above
    ``params.camera_model_drift_warn_px``: a camera may have moved on its adapter."""
    pose = (np.asarray(joint["moving_pose"]["rvec"]), np.asarray(joint["moving_pose"]["tvec_mm"]))
    vrs = [vr for vr in vrs if vr.geometry is not None]
    try:
        for vr in vrs:
            model.check_cameras(vr.geometry.fixed, vr.geometry.moving)
    except CameraModelError as e:
        stored["problem"] = str(e)
        return
    drift = float(np.nanmean([mapping_drift_px(vr.geometry, pose, model.pose, vr.prepared.fixed_mask)
                              for vr in vrs]))
    stored["drift_px"] = drift
    if drift > params.camera_model_drift_warn_px:
        stored["warning"] = (f"this capture's camera model maps the plant {drift:.2f} px from the stored one "
                             f"(> {params.camera_model_drift_warn_px} px): has a camera moved? "
                             "recalibrate with plantfuse calibrate registration")
        log.warning("capture %s: %s", capture_id, stored["warning"])
