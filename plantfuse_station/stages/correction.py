"""The ``correction`` stage: light-field reflectance correction of the fused / registered DN clouds
(001_..., Fig. 3B), for both stations.

Needs ``products.data.clouds`` (:class:`processing.cloud.SpectralCloud`, DN); reads the station's
reference model (``inputs.reference_model``, a path or a loaded model; default
:func:`plantfuse_station.geometry.reference_model_path`) and lamp positions (the geometry file,
else the capture's lamps), replaces the clouds with reflectance clouds (per point and band flags
in ``SpectralCloud.reflectance_flags``; the DN clouds stay in ``products.data.clouds_dn``),
writes one PLY per view and a quick-look PNG of the plant's mean spectrum before and after.
``inputs.options.correction_method`` = ``"ann"`` (default) or ``"search"``;
``inputs.options.reference_shape`` = ``"separable"`` takes the reference rate's spectral shape from
the model's reference samples and only its size from the model
(:class:`processing.reference_shape.SeparableReference`);
``inputs.options.edge_radius_px`` (default 2) sets how close to another surface a point is
flagged as an edge. For the snapshot station the views' depth images give the cast-shadow test.
A several-head station's other heads: :mod:`plantfuse_station.stages.correction_heads`.
"""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from pydantic import JsonValue

from drivers.geometry import PinholeIntrinsics, Pose
from processing.segmentation import plant_mask
from processing.cloud import SpectralCloud
from processing.correction import (
    AnnReference,
    CorrectionBounds,
    SearchReference,
    correct_cloud,
    depth_origin,
    flag_summary,
)
from processing.export import ply_sidecar_path, write_ply
from processing.reference_shape import SeparableReference, reference_shape

from plantfuse_station.config import LineCameraConfig, SnapshotConfig
from plantfuse_station.geometry import geometry_path, load_geometry, reference_model_path
from plantfuse_station.stages.pipeline import CaptureInputs, Products, register_stage

if TYPE_CHECKING:  # torch loads only when a correction runs (~2 s of every daemon's start)
    from calibration.reference_model import ReferenceModel

log = logging.getLogger(__name__)


def _quicklook(
    path: Path,
    wl: np.ndarray,
    before: list[np.ndarray],
    after: list[np.ndarray],
    inputs: CaptureInputs,
) -> Path:
    from processing.figures import Caption, correction_figure

    caption = Caption(inputs.capture_id, inputs.plant_id, None, len(before), inputs.family)
    return correction_figure(path, wl, before, after, caption=caption)


def _model(inputs: CaptureInputs) -> ReferenceModel:
    from calibration.reference_model import ReferenceModel, load_reference_model

    m = inputs.reference_model
    if isinstance(m, ReferenceModel):
        return m
    path = Path(m) if m is not None else reference_model_path(inputs.station)
    return load_reference_model(path, inputs.station.station_id)


def _camera(inputs: CaptureInputs) -> LineCameraConfig | SnapshotConfig:
    d = inputs.station.devices
    cam = d.line_camera if inputs.family == "pushbroom" else d.snapshot_camera
    if cam is None:
        raise ValueError(
            f"station {inputs.station.station_id!r} has no "
            f"{'line_camera' if inputs.family == 'pushbroom' else 'snapshot_camera'} in its devices"
        )
    return cam


def _integration_ms(inputs: CaptureInputs, cloud: SpectralCloud) -> float:
    if cloud.integration_ms is not None:
        return float(cloud.integration_ms)
    if inputs.views and 0 <= cloud.view_id < len(inputs.views):
        return float(inputs.views[cloud.view_id].spectral.exposure_ms)
    return float(_camera(inputs).integration_ms)


@dataclasses.dataclass
class _Setup:
    """What every view's correction shares."""

    model: ReferenceModel
    predictor: AnnReference | SearchReference | SeparableReference
    lamps: np.ndarray  # (L, 3) lamp positions, mm
    reference_reflectance: np.ndarray  # the model's reference panel, per band
    max_dn: int
    gpath: Path  # the station's geometry file (may not exist)


@register_stage(
    "correction",
    needs=("clouds",),
    uses=("reference_model", "lamps", "views", "pinhole_views"),
    gives=("clouds", "clouds_dn"),
)
def correction_stage(inputs: CaptureInputs, products: Products) -> None:
    clouds = products.data.clouds
    if not clouds:
        raise ValueError(
            "no point cloud to correct: the fusion (or registration) stage must run before "
            "correction and succeed"
        )
    setup = _setup(inputs)
    out: list[SpectralCloud] = []
    before: list[np.ndarray] = []
    after: list[np.ndarray] = []
    flags_all: list[np.ndarray] = []
    for c in clouds:
        rc, flags, plant_before, plant_after = _correct_view(inputs, products, setup, c)
        flags_all.append(flags)
        before.append(plant_before)
        after.append(plant_after)
        out.append(rc)
    products.data.clouds_dn = clouds
    products.data.clouds = out
    heads: dict[str, str] = {}
    if inputs.heads and products.data.head_clouds is not None:  # several heads: each one's own
        from plantfuse_station.stages.correction_heads import correct_other_heads

        heads = correct_other_heads(inputs, products, out[0], setup.lamps)
    model = setup.model
    png = _quicklook(
        products.path("correction_quicklook.png"),
        np.asarray(model.wavelengths_nm),
        before,
        after,
        inputs,
    )
    products.add_file("correction_quicklook", png)
    summary: dict[str, JsonValue] = (
        dict(flag_summary(np.concatenate(flags_all))) if flags_all else {}
    )
    products.metrics["correction"] = {
        "method": inputs.options.correction_method,
        "reference_model": model.meta.get("source", ""),
        "reference_r2": model.r2,
        "views": len(out),
        "flags": summary,
        **({"heads": dict(heads)} if heads else {}),
    }


def _setup(inputs: CaptureInputs) -> _Setup:
    """The reference model, its predictor, the lamp positions (the geometry file, else the
    capture's lamps) and the camera's full scale; clear errors when one is missing."""
    cfg = inputs.station
    model = _model(inputs)
    gpath = geometry_path(cfg)
    if gpath.exists():
        _, lamps = load_geometry(gpath, cfg.station_id).lamp_positions(cfg)
    elif inputs.lamps:
        lamps = np.array([lamp.position_mm for lamp in inputs.lamps], float)
    else:
        raise ValueError(f"no lamp positions: neither {gpath} nor the capture's lamps give them")
    if model.dark_dn is None or model.reference_reflectance is None:
        raise ValueError("the reference model lacks dark_dn or reference_reflectance; retrain it")
    predictor: AnnReference | SearchReference | SeparableReference = (
        AnnReference(model) if inputs.options.correction_method == "ann" else SearchReference(model)
    )
    if inputs.options.reference_shape == "separable":
        if model.database_rate is None:
            raise ValueError(
                "options.reference_shape 'separable' needs the reference model's sample database "
                "(retrain it with plantfuse calibrate reference)"
            )
        predictor = SeparableReference(predictor, reference_shape(model.database_rate))
    max_dn = (1 << _camera(inputs).bit_depth) - 1
    return _Setup(model, predictor, lamps, model.reference_reflectance, max_dn, gpath)


def _correct_view(
    inputs: CaptureInputs, products: Products, setup: _Setup, c: SpectralCloud
) -> tuple[SpectralCloud, np.ndarray, np.ndarray, np.ndarray]:
    """One view's reflectance cloud, its per-band flags and the plant's spectra before (DN rate)
    and after (unflagged reflectance); writes the view's reflectance PLY."""
    model, opt = setup.model, inputs.options
    if len(c.wavelengths_nm) != len(model.wavelengths_nm) or not np.allclose(
        c.wavelengths_nm, model.wavelengths_nm, atol=0.5
    ):
        raise ValueError(
            f"view {c.view_id}: cloud bands do not match the reference model's "
            f"({len(c.wavelengths_nm)} vs {len(model.wavelengths_nm)})"
        )
    c = _with_spectral_origin(inputs, c, setup.gpath)
    dark = _dark_dn(model, c)
    t_ms = _integration_ms(inputs, c)
    shadow = _shadow_depth(inputs, products, c, setup.gpath)
    c = _with_depth_origin(inputs, c, setup.gpath)
    rc, info = correct_cloud(
        c,
        setup.predictor,
        setup.lamps,
        t_ms,
        dark,
        setup.reference_reflectance,
        setup.max_dn,
        CorrectionBounds(),
        model.y_max,
        shadow_depth=shadow,
        edge_radius_px=int(opt.edge_radius_px),
        window=int(opt.normal_window),
        normal_residual_factor=opt.normal_residual_factor,
        keep=("plant_rate",),  # the features stay on the cloud; the reference rate is not used
    )
    flags = info["flags"]
    if c.plant_mask is not None:
        plant = np.asarray(c.plant_mask, bool)
    else:  # a fused pushbroom cloud covers the whole scan: the plant is what NDVI says
        plant = plant_mask(c, float(opt.ndvi_threshold), offset=float(np.mean(dark)))
    good = plant & ~np.any(flags != 0, 1)
    # flags as one int per point: the OR of the per-band bits (the per-band array stays in memory)
    # colours: the cloud's own (snapshot: RGB-D), else pseudo-RGB of the reflectance with
    # flagged (NaN) points grey (processing.export.cloud_rgb), the same in the products MCAP
    ply = write_ply(
        products.path(f"reflectance_view{c.view_id:02d}.ply"),
        rc,
        {"reflectance_flags": np.bitwise_or.reduce(flags, axis=1).astype(np.int32)},
    )
    products.add_file(f"reflectance_ply_view{c.view_id}", ply)
    products.add_file(f"reflectance_ply_view{c.view_id}_bands", ply_sidecar_path(ply))
    return rc, flags, info["plant_rate"][plant], rc.spectra[good]


def _with_spectral_origin(inputs: CaptureInputs, c: SpectralCloud, gpath: Path) -> SpectralCloud:
    """A snapshot cloud whose view origin is a stand-in gets the surveyed spectral camera's
    centre: the registration stage records the RGB-D centre (the snapshot camera's is poorly
    determined by its fit); the reference model was trained with the surveyed one."""
    stand_in = c.view_origin_mm is None or c.view_origin_stand_in
    if stand_in and inputs.family == "snapshot" and gpath.exists():
        geo = load_geometry(gpath, inputs.station.station_id)
        if geo.spectral_camera is not None:
            return dataclasses.replace(
                c,
                view_origin_mm=geo.spectral_pose().translation.copy(),
                view_origin_stand_in=False,
            )
    return c


def _with_depth_origin(inputs: CaptureInputs, c: SpectralCloud, gpath: Path) -> SpectralCloud:
    """A snapshot cloud without a depth origin gets the surveyed RGB-D centre: the normals' ray
    fit needs it; registered clouds are in the station frame by the surveyed mounting (or a fit
    close to it)."""
    if inputs.family == "snapshot" and gpath.exists() and depth_origin(c) is None:
        return dataclasses.replace(
            c,
            depth_origin_mm=np.asarray(
                load_geometry(gpath, inputs.station.station_id).depth_pose().translation, float
            ).copy(),
        )
    return c


def _dark_dn(model: ReferenceModel, c: SpectralCloud) -> np.ndarray:
    """The dark level still in the cloud's spectra, per band."""
    if c.dark_frame_subtracted:
        # fusion subtracted the capture's own dark frame, per pixel and band
        return np.zeros(len(c.wavelengths_nm))
    # a capture without dark lines (or a registered snapshot cloud): the reference model's
    # dark level, less what the registration stage may have taken off the spectra already
    return np.asarray(model.dark_dn, float) - float(c.dark_subtracted_dn)


def _shadow_depth(
    inputs: CaptureInputs, products: Products, c: SpectralCloud, gpath: Path
) -> tuple[np.ndarray, PinholeIntrinsics, Pose] | None:
    """The snapshot view's depth image, its intrinsics and the depth camera's pose, for the
    cast-shadow test; None for the pushbroom station or without a geometry file."""
    views = products.data.pinhole_views or inputs.views  # the grid the cloud indexes: undistorted
    if inputs.family == "snapshot" and gpath.exists() and 0 <= c.view_id < len(views):
        frame = views[c.view_id].rgbd
        return (
            frame.depth_mm,
            frame.intrinsics,
            load_geometry(gpath, inputs.station.station_id).depth_pose(),
        )
    return None
