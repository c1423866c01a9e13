"""Reflectance correction with the hemisphere reference (001_..., "ANN modeling", Fig. 3B, and the
search-based alternative of "Model comparison").

For every point and band::

    reflectance = (DN_plant - dark) / t_plant  /  reference_rate(features)  x  rho_reference

where ``reference_rate`` is the signal (DN per ms above dark) a reference surface would give with
the point's light-field features, predicted by the ANN (:class:`AnnReference`) or taken from the
nearest reference sample in feature space (:class:`SearchReference`, weighted Euclidean distance
as in the paper's best search metric, answered by a KD-tree on the weighted, normalised features),
and ``rho_reference`` the reference material's reflectance (configured per band).

Outliers are flagged per point and band, never hidden or clipped (the paper removed negative,
near-zero and > 0.8 values by thresholding; the Discussion explains they come from specular
highlights and from reference predictions near zero): see the ``FLAG_*`` bits.
"""

from __future__ import annotations

import warnings
from contextlib import AbstractContextManager
from dataclasses import replace
from collections.abc import Collection
from typing import Literal, overload

import numpy as np
from scipy.spatial import cKDTree

from .cloud import SpectralCloud
from .correction_core import (
    FLAG_ABOVE_BOUND,
    FLAG_EDGE,
    FLAG_NAMES,
    FLAG_NEAR_ZERO,
    FLAG_NEGATIVE,
    FLAG_NO_REFERENCE,
    FLAG_NORMAL,
    FLAG_SATURATED,
    FLAG_SHADOW,
    CorrectionBounds,
    ReferencePredictor,
    reference_floor,
    reflectance_block,
)
from .correction_image import correct_image
from .normals_onesided import margin_edges, margin_ring, mixed_margin, normals_ray_one_sided
from .lightfield import (
    LightField,
    feature_names,
    light_field_features,
    normals_ray,
    normals_svd,
    orient_normals,
    shadowed,
    surface_edges,
)

__all__ = [
    "FLAG_NEGATIVE",
    "FLAG_NEAR_ZERO",
    "FLAG_ABOVE_BOUND",
    "FLAG_NO_REFERENCE",
    "FLAG_SATURATED",
    "FLAG_EDGE",
    "FLAG_SHADOW",
    "FLAG_NORMAL",
    "cloud_edges",
    "imaging_geometry",
    "CorrectionBounds",
    "ReferencePredictor",
    "AnnReference",
    "SearchReference",
    "reflectance_from_rates",
    "reflectance_block",
    "reference_floor",
    "cloud_normals",
    "cloud_features",
    "correct_cloud",
    "INTERMEDIATES",
    "flag_summary",
    "depth_origin",
]

# the intermediate arrays correct_cloud can return beside its flags
INTERMEDIATES = ("reference_rate", "plant_rate", "features")


class AnnReference:
    """The ANN reference model (:class:`calibration.reference_model.ReferenceModel`)."""

    method = "ann"

    def __init__(self, model) -> None:  # calibration.reference_model.ReferenceModel
        self.model = model
        self.names = list(model.names)

    def predict(self, features: np.ndarray) -> np.ndarray:
        return self.model.predict(features)

    def predict_into(self, features: np.ndarray, out: np.ndarray) -> None:
        """One block into ``out`` on the calling thread (``ReferenceModel.predict_into``)."""
        self.model.predict_into(features, out)

    def block_threads(self) -> AbstractContextManager[None]:
        """The model's thread setting for :meth:`predict_into` blocks (one torch thread each)."""
        return self.model.block_threads()


class SearchReference:
    """Nearest reference sample in feature space (001_..., "Model comparison"): weighted Euclidean
    distance ``sqrt(sum_j w_j (x_j - y_j)^2)`` on min-max normalised features, i.e. a Euclidean
    KD-tree on features scaled by ``sqrt(w_j)``. The weights default to the model's permutation
    importances (descending weighting, the paper's best "v1")."""

    method = "search"

    def __init__(self, model, weights: np.ndarray | None = None, workers: int = -1) -> None:
        if model.database_features is None or model.database_rate is None:
            raise ValueError(
                "the reference model carries no sample database; the search method needs one"
            )
        w = np.asarray(model.feature_weights if weights is None else weights, float)
        if w.shape != (len(model.names),) or np.any(w < 0) or not np.any(w > 0):
            raise ValueError(
                f"weights must be {len(model.names)} non-negative values, not all zero; got {w.tolist()}"
            )
        self.model = model
        self.names = list(model.names)
        self.scale = np.sqrt(w)
        self.rate = np.asarray(model.database_rate, np.float32)
        # leaves of 32 (the default 16) and plain nodes: the same exact answers, ~40 % faster in 8-D
        self.tree = cKDTree(
            np.asarray(model.database_features, float) * self.scale,
            leafsize=32,
            balanced_tree=False,
            compact_nodes=False,
        )
        self.workers = workers

    def predict(self, features: np.ndarray) -> np.ndarray:
        q = self.model.normalise(features) * self.scale
        out = np.full((len(q), self.rate.shape[1]), np.nan, np.float32)
        ok = np.all(np.isfinite(q), axis=1)
        _, idx = self.tree.query(q[ok], k=1, workers=self.workers)
        out[ok] = self.rate[idx]
        return out


def reflectance_from_rates(
    plant_rate: np.ndarray,
    reference_rate: np.ndarray,
    reference_reflectance: np.ndarray,
    bounds: CorrectionBounds = CorrectionBounds(),
    reference_max: np.ndarray | None = None,
    saturated: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Reflectance (N, B) float32 and flags (N, B) uint8 (``FLAG_*`` bits) from the plant and
    reference rates (DN/ms above dark). A point without a usable reference gets NaN."""
    pr = np.asarray(plant_rate, np.float32)
    rr = np.asarray(reference_rate, np.float32)
    if pr.shape != rr.shape:
        raise ValueError(f"plant rates {pr.shape} and reference rates {rr.shape} differ in shape")
    rho = np.asarray(reference_reflectance, np.float32)
    if rho.shape != (pr.shape[1],):
        raise ValueError(f"reference reflectance must have {pr.shape[1]} bands, got {rho.shape}")
    refl = np.empty(pr.shape, np.float32)
    flags = np.empty(pr.shape, np.uint8)
    reflectance_block(
        pr, rr, rho, reference_floor(bounds, reference_max, pr.shape[1]), bounds, refl, flags
    )
    if saturated is not None:
        flags[np.asarray(saturated, bool)] |= FLAG_SATURATED
    return refl, flags


def flag_summary(flags: np.ndarray) -> dict[str, float]:
    """Fraction of (point, band) values carrying each flag, and of points with any flag."""
    out = {name: float(np.mean((flags & bit) != 0)) for bit, name in FLAG_NAMES.items()}
    out["any_point"] = float(np.mean(np.any(flags != 0, axis=1))) if flags.size else 0.0
    return out


# ------------------------------------------------------------------------------ clouds
def imaging_geometry(cloud: SpectralCloud) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(points where they were imaged, absolute view origins, lattice points for normals), all
    (N, 3) in the station frame.

    Pushbroom clouds of :mod:`processing.fusion` are rigid at depth time and carry
    ``imaging_shift_mm``: the points were imaged at ``points + shift`` and
    ``view_origin_mm`` is the camera centre *relative to* that imaging position. Their lattice
    (for normals) is the depth-time cloud, the same surface shape. Other clouds (snapshot) give
    the camera centre in ``view_origin_mm`` and may give a separate lattice in
    ``attributes["points_lattice_mm"]``.
    """
    pts = np.asarray(cloud.points_mm, float)
    if cloud.frame == "depth" or cloud.frame.startswith("camera"):
        raise ValueError(
            "cloud is in the depth sensor's frame (the calibration has no station pose); "
            "light-field features need station-frame points to meet the lamp positions"
        )
    if cloud.view_origin_mm is None:
        raise ValueError(
            "cloud has no view_origin_mm; light-field features need where the camera was"
        )
    vo = np.broadcast_to(np.asarray(cloud.view_origin_mm, float), pts.shape)
    if cloud.imaging_shift_mm is not None:
        at_image = pts + np.asarray(cloud.imaging_shift_mm, float)
        return at_image, at_image + vo, pts
    return pts, vo, np.asarray(cloud.attributes.get("points_lattice_mm", pts), float)


def depth_origin(cloud: SpectralCloud) -> np.ndarray | None:
    """Centre (3,) of the depth camera whose image is the cloud's lattice, in the lattice's frame:
    ``cloud.depth_origin_mm``, else the translation of ``cloud.depth_pose_station`` (the fusion
    and registration stages' station-frame clouds), else None."""
    if cloud.depth_origin_mm is not None:
        o = np.asarray(cloud.depth_origin_mm, float)
        if o.shape != (3,) or not np.all(np.isfinite(o)):
            raise ValueError(
                f"cloud depth_origin_mm must be 3 finite values, got {cloud.depth_origin_mm!r}"
            )
        return o
    if cloud.depth_pose_station is not None:
        return np.asarray(cloud.depth_pose_station.translation, float).reshape(3)
    return None


@overload
def cloud_normals(
    cloud: SpectralCloud,
    window: int = 7,
    return_residual: Literal[False] = False,
    one_sided: bool = False,
) -> np.ndarray: ...


@overload
def cloud_normals(
    cloud: SpectralCloud,
    window: int = 7,
    *,
    return_residual: Literal[True],
    one_sided: bool = False,
) -> tuple[np.ndarray, np.ndarray | None]: ...


def cloud_normals(
    cloud: SpectralCloud, window: int = 7, return_residual: bool = False, one_sided: bool = False
) -> np.ndarray | tuple[np.ndarray, np.ndarray | None]:
    """Unit normals (N, 3) facing the viewer: the cloud's own, else a plane fit over the organised
    lattice (``grid_index``/``grid_shape``; see :func:`imaging_geometry`): along the depth
    camera's rays (:func:`processing.lightfield.normals_ray`, unbiased for range noise) when
    :func:`depth_origin` knows the camera, the SVD plane fit otherwise; without a lattice,
    Open3D's k-nearest-neighbour fit. With ``return_residual`` also the ray fit's RMS range
    residual per point (mm; None when the ray fit was not used). ``one_sided``: the ray fit picks
    a one-sided window where the centred one straddles another surface
    (:func:`processing.normals_onesided.normals_ray_one_sided`)."""
    n, resid, _ = _cloud_normals(cloud, window, one_sided)
    return (n, resid) if return_residual else n


def _cloud_normals(
    cloud: SpectralCloud, window: int, one_sided: bool
) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """(normals, ray-fit residual or None, own range offset or None) of :func:`cloud_normals`."""
    pts, view, lattice = imaging_geometry(cloud)
    resid = offset = None
    if cloud.normals is not None:
        n = np.asarray(cloud.normals, float)
    elif cloud.grid_index is not None and cloud.grid_shape is not None:
        h, w = cloud.grid_shape
        grid = np.full((h, w, 3), np.nan)
        r, c = np.asarray(cloud.grid_index).T
        grid[r, c] = lattice
        on = np.zeros((h, w), bool)
        on[r, c] = True
        origin = depth_origin(cloud)
        if origin is not None and one_sided:
            fit = normals_ray_one_sided(grid, origin, window, mask=on)
            n, resid, offset = fit.normals[r, c], fit.residual[r, c], fit.offset[r, c]
        elif origin is not None:
            ray = normals_ray(grid, origin, window, mask=on, return_residual=True)
            assert isinstance(ray, tuple)  # return_residual=True: (normals, residuals)
            n, resid = ray[0][r, c], ray[1][r, c]
        else:
            svd = normals_svd(grid, window, mask=on)
            assert isinstance(svd, np.ndarray)  # return_quality=False: the normals alone
            n = svd[r, c]
    else:
        import open3d as o3d

        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(lattice))
        pc.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(window * window))
        n = np.asarray(pc.normals)
    n = orient_normals(n, pts, view)
    return n, resid, offset


def cloud_edges(
    cloud: SpectralCloud,
    normals: np.ndarray,
    radius: int = 2,
    max_offset_mm: float = 3.0,
    missing_radius: int | None = None,
    offset_mm: np.ndarray | None = None,
    max_own_offset_mm: float = 2.0,
) -> np.ndarray | None:
    """Per-point edge test over the organised lattice (None without one): with
    ``missing_radius=None`` :func:`processing.lightfield.surface_edges` (any missing or off-plane
    neighbour within ``radius``), else :func:`processing.normals_onesided.margin_edges` (another
    surface within ``radius``, a missing neighbour within ``missing_radius``, the point's own
    range ``offset_mm`` off its fitted plane)."""
    if cloud.grid_index is None or cloud.grid_shape is None:
        return None
    h, w = cloud.grid_shape
    r, c = np.asarray(cloud.grid_index).T
    gp = np.full((h, w, 3), np.nan)
    gn = np.full((h, w, 3), np.nan)
    gp[r, c] = imaging_geometry(cloud)[2]
    gn[r, c] = normals
    if missing_radius is None:
        return surface_edges(gp, gn, radius, max_offset_mm)[r, c]
    go = None
    if offset_mm is not None:
        go = np.full((h, w), np.nan)
        go[r, c] = offset_mm
    return margin_edges(gp, gn, go, radius, max_offset_mm, missing_radius, max_own_offset_mm)[r, c]


def cloud_features(cloud: SpectralCloud, lamps_mm: np.ndarray, window: int = 7) -> LightField:
    pts, view, _ = imaging_geometry(cloud)
    return light_field_features(pts, cloud_normals(cloud, window), view, lamps_mm)


def correct_cloud(
    cloud: SpectralCloud,
    predictor: ReferencePredictor,
    lamps_mm: np.ndarray,
    integration_ms: float,
    dark_dn: np.ndarray,
    reference_reflectance: np.ndarray,
    max_dn: int | None = None,
    bounds: CorrectionBounds = CorrectionBounds(),
    reference_max: np.ndarray | None = None,
    window: int = 7,
    shadow_depth: tuple | None = None,
    edge_radius_px: int = 2,
    normal_residual_factor: float | None = 3.0,
    normal_residual_min_mm: float = 1.5,
    keep: Collection[str] = INTERMEDIATES,
    one_pass: bool = True,
    one_sided: bool = True,
    edge_missing_radius_px: int | None = 1,
    edge_own_offset_mm: float = 2.0,
    edge_mixed_tolerance: float | None = 0.05,
) -> tuple[SpectralCloud, dict[str, np.ndarray]]:
    """Correct a DN cloud to reflectance. Returns the reflectance cloud (flags in
    ``reflectance_flags``, the features in ``attributes["light_field"]``) and the
    intermediate arrays: ``flags`` and those of :data:`INTERMEDIATES` named in ``keep``
    (``reference_rate``, ``plant_rate``, ``features``; a caller that needs fewer saves their
    memory).

    Features -> reference rate -> reflectance run in one blockwise pass
    (:func:`processing.correction_image.correct_image`, issue 27 item 4); ``one_pass=False``
    runs them as three whole-image steps (light-field features, ``predictor.predict``,
    :func:`reflectance_from_rates`), the same numbers to float32 rounding (tests hold them
    equal; the benchmark's baseline).

    Normals come from one-sided windows at margins (``one_sided``; issue 23 item 9,
    :mod:`processing.normals_onesided`), so a leaf's margin is corrected, not flagged: points
    within ``edge_radius_px`` of *another* surface (more than 3 mm off the tangent plane) or off
    their own fitted plane by more than ``edge_own_offset_mm`` get ``FLAG_EDGE`` (needs the
    organised lattice); of the outer ``edge_missing_radius_px`` ring of the lattice (a missing
    neighbour: the spectral sample may reach over the margin) only the points whose band-mean
    reflectance departs from the unflagged inner points within 2 px by more than
    ``edge_mixed_tolerance`` (relative; None flags the whole ring). On the snapshot station's
    captures this flags 17.5 % of one plant's points where the 2-px rule flagged 39.5 %, at an
    unflagged reflectance RMSE of 0.0141 against 0.0133. ``one_sided=False`` and
    ``edge_missing_radius_px=None`` give the former test
    (:func:`processing.lightfield.surface_edges`: any missing or off-plane neighbour); with
    ``shadow_depth = (depth_mm, intrinsics, depth_pose)`` (the depth image the cloud came from and
    the depth camera's pose in the cloud's frame) points a lamp cannot reach get ``FLAG_SHADOW``.
    Where the normals come from the ray fit (:func:`cloud_normals`), points whose window fits
    its plane worse than ``normal_residual_factor`` x the cloud's median residual (about the
    depth noise) and worse than ``normal_residual_min_mm`` get ``FLAG_NORMAL``: their normal is
    not their surface's (measured in the sim, those points carry most of the large normal
    errors, > 10 degrees). The floor keeps a gently curved leaf on a coarse, low-noise lattice
    (its window deviates from a plane by a fraction of a millimetre) from being flagged."""
    if cloud.quantity != "dn":
        raise ValueError(f"correct_cloud needs a DN cloud, got quantity {cloud.quantity!r}")
    if integration_ms <= 0:
        raise ValueError(f"integration_ms must be positive, got {integration_ms}")
    unknown = sorted(set(keep) - set(INTERMEDIATES))
    if unknown:
        raise ValueError(f"keep names {unknown}; known intermediates: {list(INTERMEDIATES)}")
    pts, view, _ = imaging_geometry(cloud)
    normals, resid, own_offset = _cloud_normals(cloud, window, one_sided)
    dn = np.asarray(cloud.spectra, np.float32)
    steps = (
        pts,
        normals,
        view,
        lamps_mm,
        predictor,
        dn,
        dark_dn,
        integration_ms,
        reference_reflectance,
        bounds,
        reference_max,
        max_dn,
    )
    refl, flags, inter = _one_pass(*steps, keep) if one_pass else _three_steps(*steps)
    features = inter["features"]
    # the margin ring by the consistency of its reflectance with the leaf next to it
    by_mixing = edge_mixed_tolerance is not None and edge_missing_radius_px is not None
    edges = (
        cloud_edges(
            cloud,
            normals,
            edge_radius_px,
            3.0,
            0 if by_mixing else edge_missing_radius_px,
            own_offset,
            edge_own_offset_mm,
        )
        if edge_radius_px > 0
        else None
    )
    if edges is not None:
        flags[edges] |= FLAG_EDGE
    if by_mixing and edge_radius_px > 0 and cloud.grid_index is not None:
        assert edge_mixed_tolerance is not None and edge_missing_radius_px is not None
        flags[_mixed_ring(cloud, refl, flags, edge_missing_radius_px, edge_mixed_tolerance)] |= (
            FLAG_EDGE
        )
    if resid is not None and normal_residual_factor is not None and np.isfinite(resid).any():
        with np.errstate(invalid="ignore"):
            limit = max(normal_residual_factor * float(np.nanmedian(resid)), normal_residual_min_mm)
            flags[~(resid <= limit)] |= FLAG_NORMAL
    if shadow_depth is not None:
        lamps = np.atleast_2d(np.asarray(lamps_mm, float))
        sh = np.zeros(len(cloud), bool)
        for lamp in lamps:
            sh |= shadowed(pts, lamp, *shadow_depth)
        flags[sh] |= FLAG_SHADOW
    attrs = dict(cloud.attributes)
    attrs["light_field"] = features.astype(np.float32, copy=False)
    meta = {
        **cloud.meta,
        "correction_method": predictor.method,
        "light_field_names": feature_names(len(np.atleast_2d(lamps_mm))),
        "flags": {name: bit for bit, name in FLAG_NAMES.items()},
    }
    # the normals the features were computed with go with the cloud (and into its PLY)
    out = replace(
        cloud,
        spectra=refl,
        quantity="reflectance",
        attributes=attrs,
        meta=meta,
        normals=np.asarray(normals, np.float32),
        reflectance_flags=flags,
    )
    return out, {"flags": flags, **{k: inter[k] for k in INTERMEDIATES if k in keep}}


def _mixed_ring(
    cloud: SpectralCloud, refl: np.ndarray, flags: np.ndarray, radius: int, tolerance: float
) -> np.ndarray:
    """Per point: in the lattice's outer ``radius`` ring and reading unlike the unflagged,
    inner points within two pixels (:func:`processing.normals_onesided.mixed_margin` on the
    band-mean reflectance)."""
    assert cloud.grid_index is not None and cloud.grid_shape is not None
    h, w = cloud.grid_shape
    r, c = np.asarray(cloud.grid_index).T
    on = np.zeros((h, w), bool)
    on[r, c] = True
    ring = margin_ring(on, radius)
    value = np.full((h, w), np.nan)
    with warnings.catch_warnings():  # a point flagged in every band: NaN, not trusted
        warnings.simplefilter("ignore", RuntimeWarning)
        value[r, c] = np.nanmean(np.where(flags == 0, refl, np.nan), axis=1)
    trusted = np.zeros((h, w), bool)
    trusted[r, c] = ~np.any(flags != 0, axis=1)
    trusted &= ~ring
    return mixed_margin(value, ring, trusted, 2, tolerance)[r, c]


def _three_steps(
    pts: np.ndarray,
    normals: np.ndarray,
    view: np.ndarray,
    lamps_mm: np.ndarray,
    predictor: ReferencePredictor,
    dn: np.ndarray,
    dark_dn: np.ndarray,
    integration_ms: float,
    reference_reflectance: np.ndarray,
    bounds: CorrectionBounds,
    reference_max: np.ndarray | None,
    max_dn: int | None,
) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
    """Reflectance, flags and the intermediates as three whole-image steps."""
    lf = light_field_features(pts, normals, view, lamps_mm)
    _check_names(predictor, lf.names)
    cols = [lf.names.index(n) for n in predictor.names]
    plant_rate = (dn - np.asarray(dark_dn, np.float32)) / np.float32(integration_ms)
    ref_rate = predictor.predict(lf.features[:, cols])
    sat = None if max_dn is None else dn >= max_dn
    refl, flags = reflectance_from_rates(
        plant_rate, ref_rate, reference_reflectance, bounds, reference_max, sat
    )
    inter = {"reference_rate": ref_rate, "plant_rate": plant_rate, "features": lf.features}
    return refl, flags, inter


def _one_pass(
    pts: np.ndarray,
    normals: np.ndarray,
    view: np.ndarray,
    lamps_mm: np.ndarray,
    predictor: ReferencePredictor,
    dn: np.ndarray,
    dark_dn: np.ndarray,
    integration_ms: float,
    reference_reflectance: np.ndarray,
    bounds: CorrectionBounds,
    reference_max: np.ndarray | None,
    max_dn: int | None,
    keep: Collection[str],
) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
    """The same by :func:`processing.correction_image.correct_image`, the features always
    (the cloud carries them, float32 unless ``keep`` asks for the float64 array), the rates
    when ``keep`` names them."""
    lamps = np.atleast_2d(np.asarray(lamps_mm, float))
    _check_names(predictor, feature_names(len(lamps)))
    n, n_b = len(pts), dn.shape[1]
    features = np.empty(
        (n, len(feature_names(len(lamps)))), np.float64 if "features" in keep else np.float32
    )
    inter = {"features": features}
    for k in ("plant_rate", "reference_rate"):
        if k in keep:
            inter[k] = np.empty((n, n_b), np.float32)
    # one camera centre for every point (a snapshot view): pass it once, not N times
    vo = view[0] if len(view) and view.strides[0] == 0 else view
    im = correct_image(
        pts,
        normals,
        vo,
        lamps,
        predictor,
        dn,
        dark_dn,
        integration_ms,
        reference_reflectance,
        bounds,
        reference_max,
        max_dn,
        features_out=features,
        plant_rate_out=inter.get("plant_rate"),
        reference_rate_out=inter.get("reference_rate"),
    )
    return im.reflectance, im.flags, inter


def _check_names(predictor: ReferencePredictor, names: list[str]) -> None:
    missing = [n for n in predictor.names if n not in names]
    if missing:
        raise ValueError(
            f"the reference model was trained on features {predictor.names}, "
            f"this station gives {names} (lamp count differs; missing {missing})"
        )
