"""The ``traits`` stage: plant segmentation, leaves and their traits from the fused clouds.

Needs ``products.data.clouds`` (after the correction stage, when it ran, the corrected clouds
with ``quantity == "reflectance"``); gives ``products.data.traits``. Writes the trait products of
:mod:`processing.trait_products` (``traits.json``, ``traits.csv``, ``traits_plant.csv``,
``traits.schema.json``; ``traits_view<k>.*`` when there are several clouds) and puts the leaf
count, areas and inclinations in ``products.metrics``; from a partial recording
(:mod:`plantfuse_station.stages.completeness`) every row is marked ``partial`` and there is no
plant total (``plant_area_cm2`` is None). Options (``inputs.options``): ``ndvi_threshold``

Several heads of one pushbroom station (``inputs.heads``, ``products.data.head_clouds``) are one
plant: every head is segmented as one cloud is, and the leaves are measured on the union of their
heads' surfaces (:mod:`plantfuse_station.stages.heads_traits`); ``traits.*`` hold the plant's
leaves, ``diagnostics/traits_head_<name>.*`` each head alone.

Several views of one plant (the snapshot station's holder turns it) are one plant: each view is
segmented on its own depth grid, its leaves get their physical leaf ids across views and the
views' measurements are merged into one record per leaf (:mod:`plantfuse_station.stages.plant_views`),
its area the union of the views' surfaces (:mod:`processing.plant_traits`);
``traits.*`` then hold the physical leaves (``view`` -1: all views, centroids in the holder frame;
``meta.leaf_views``: per leaf the views, each one's own area, what each added, the shared area)
and ``products.metrics["plant"]`` the plant's figures. Each view's own table stays as a diagnostic,
``diagnostics/traits_view<k>.*``, with that view's segmentation. Options (``inputs.options``): ``ndvi_threshold``
(default 0.5), ``box_mm`` (000_...'s box threshold, ((xmin, xmax), (ymin, ymax), (zmin, zmax))
in the cloud's frame), ``use_ndvi`` (default True), ``dark_dn`` (DN offset removed before NDVI,
less what the cloud's source took off already, ``SpectralCloud.dark_subtracted_dn``),
``min_leaf_area_mm2``, ``claim_mixed_rims`` (default True): on the pushbroom station (a ToF
depth sensor) the unlabelled mixed returns at each leaf's outline join their leaf
(:func:`processing.segmentation.claim_mixed_rims`) and are measured at its surface; the RGB-D
sensor's stepped depth is not tested for them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from plantfuse_station.stages.pipeline import CaptureInputs, Products, register_stage
from processing.cloud import SpectralCloud
from processing.figures import Caption, leaf_spectra_figure, plant_figure
from processing.segmentation import claim_mixed_rims, label_leaves, ndvi, plant_mask
from processing.trait_products import write_leaf_traits
from processing.trait_schema import Completeness
from processing.plant_traits import MergedLeaf, plant_summary
from processing.traits import LeafTraits, leaf_traits

from plantfuse_station.stages.completeness import capture_completeness
from plantfuse_station.stages.depth_image import head_depth_image
from plantfuse_station.stages.fusion import StageInputError
from plantfuse_station.stages.plant_views import plant_of_views


@dataclass
class _ViewTraits:
    """One cloud's segmentation and leaf traits."""

    cloud: SpectralCloud
    offset: float  # DN offset removed before NDVI
    plant: np.ndarray  # the plant mask (spectral/box), before the leaves' rims join it
    labels: np.ndarray  # leaf label of each point, -1 none
    traits: list[LeafTraits]
    mixed: np.ndarray | None = None  # leaf points whose depth is a mixed return (ToF rims)


@register_stage("traits", needs=("clouds",), gives=("traits",))
def traits_stage(inputs: CaptureInputs, products: Products) -> None:
    clouds = products.data.clouds
    if not clouds:
        raise StageInputError(
            f"capture {inputs.capture_id}: no point cloud to measure: the fusion (or "
            f"registration) stage must run before traits and succeed"
        )
    completeness = capture_completeness(inputs)
    if inputs.heads and products.data.head_clouds:  # several heads: one plant of all heads
        from plantfuse_station.stages.heads_traits import measure_heads

        leaves = measure_heads(inputs, products, clouds[0], _measure_view, completeness)
        primary = clouds[0]
        _figures(
            inputs,
            products,
            primary,
            np.where(primary.attributes["plant"], primary.attributes["leaf_id"], -1),
            _ndvi_offset(inputs, primary),
            "",
            _caption(inputs, 0, 1),
        )
        products.data.traits = [leaves]
        products.metrics.update(_trait_metrics(leaves, completeness))
        if completeness.partial:
            products.metrics["partial"] = completeness.reason
            products.warn("traits", f"partial data, no plant totals: {completeness.reason}")
        return
    merge = inputs.family == "snapshot" and len(clouds) > 1
    views: list[_ViewTraits] = []
    for k, cloud in enumerate(clouds):
        view = _measure_view(inputs, cloud)
        _write_view(inputs, products, view, k, len(clouds), merge, completeness)
        views.append(view)
    results = [v.traits for v in views]
    if merge:
        offsets = [v.offset for v in views]
        plants = [v.plant for v in views]
        results = [_merged_plant(inputs, products, clouds, offsets, plants, completeness)]
    products.data.traits = results
    products.metrics.update(_trait_metrics([t for view in results for t in view], completeness))
    if completeness.partial:
        products.metrics["partial"] = completeness.reason
        products.warn("traits", f"partial data, no plant totals: {completeness.reason}")


def _measure_view(
    inputs: CaptureInputs, cloud: SpectralCloud, depth_mm: np.ndarray | None = None
) -> _ViewTraits:
    """One cloud's plant mask, leaves and leaf traits; sets its ``plant`` and ``leaf_id``
    attributes. ``depth_mm``: the depth frame a head's cloud was fused from (a several-head
    station's; a one-head pushbroom cloud's is the capture's own, :func:`_depth_image`)."""
    opt = inputs.options
    offset = _ndvi_offset(inputs, cloud)
    box = None if opt.box_mm is None else np.asarray(opt.box_mm, float)
    plant = plant_mask(cloud, float(opt.ndvi_threshold), box, bool(opt.use_ndvi), offset)
    labels = label_leaves(cloud, plant, min_leaf_area_mm2=float(opt.min_leaf_area_mm2))
    mixed = None
    if opt.claim_mixed_rims and inputs.family == "pushbroom":  # the ToF's outline returns
        labels, mixed = claim_mixed_rims(cloud, labels)
    traits = leaf_traits(
        cloud,
        labels,
        ndvi_offset=offset,
        plant=plant,
        mixed=mixed,
        depth_mm=_depth_image(inputs, cloud) if depth_mm is None else depth_mm,
    )
    cloud.attributes["plant"] = plant | (
        labels >= 0
    )  # a leaf's rim is plant, whatever its spectrum
    cloud.attributes["leaf_id"] = labels
    return _ViewTraits(cloud, offset, plant, labels, traits, mixed)


def _ndvi_offset(inputs: CaptureInputs, cloud: SpectralCloud) -> float:
    """The DN offset removed before NDVI: the dark level less what the cloud's source took off."""
    if cloud.quantity == "dn" and not cloud.dark_frame_subtracted:
        return float(inputs.options.dark_dn) - float(cloud.dark_subtracted_dn)
    return 0.0


def _depth_image(inputs: CaptureInputs, cloud: SpectralCloud) -> np.ndarray | None:
    """The depth frame a one-head pushbroom cloud was fused from (its lattice), for the leaves'
    outline classes (:func:`processing.traits.leaf_traits` ``depth_mm``); None otherwise."""
    if inputs.heads:  # a several-head station: each head's own (stages/heads_traits.py)
        return None
    return head_depth_image(inputs, cloud)


def _write_view(
    inputs: CaptureInputs,
    products: Products,
    view: _ViewTraits,
    k: int,
    n_clouds: int,
    merge: bool,
    completeness: Completeness,
) -> None:
    """View ``k``'s trait tables and figures (diagnostics when the views are merged into one
    plant)."""
    cloud = view.cloud
    stem = "traits" if n_clouds == 1 else f"traits_view{k}"
    if merge:  # the plant's table is the merged one; each view's is a diagnostic
        products.path("diagnostics").mkdir(exist_ok=True)
        stem = f"diagnostics/{stem}"
    # the tables a scientist opens (docs/data_dictionary.md, generated from processing/trait_schema.py)
    _, files = write_leaf_traits(
        products.out_dir,
        stem,
        view.traits,
        cloud.wavelengths_nm,
        capture_id=inputs.capture_id,
        plant_id=inputs.plant_id,
        started_ns=inputs.started_ns,
        view=k,
        quantity=cloud.quantity,
        completeness=completeness,
        frame=cloud.frame or None,
        plant_points=int(view.plant.sum()),
        points=len(cloud),
    )
    # the figure's leaf spectra from the same points as the traits' (the leaf on the plant mask)
    _figures(
        inputs,
        products,
        cloud,
        np.where(view.plant, view.labels, -1),
        view.offset,
        "" if n_clouds == 1 else f"_view{k}",
        _caption(inputs, k, n_clouds),
    )
    key = stem.removeprefix("diagnostics/")
    products.add_file(f"{key}_csv", files["csv"])
    products.add_file(f"{key}_json", files["json"])
    products.add_file(f"{key}_plant_csv", files["plant_csv"])
    products.add_file("traits_schema", files["schema"])


def _trait_metrics(leaves: list[LeafTraits], completeness: Completeness) -> dict[str, Any]:
    """The leaves' figures for ``products.metrics``; no plant total from a partial scan (the
    leaves seen are not the plant), a whole one sums each leaf's estimate and says how much of
    it the outline model added."""

    def total(values: list[float]) -> float | None:
        if completeness.partial:
            return None
        return float(np.sum(values)) if leaves else 0.0

    return {
        "leaf_count": len(leaves),
        "leaf_area_cm2": [round(t.area_cm2, 3) for t in leaves],
        "leaf_area_measured_cm2": [round(t.area_measured_cm2, 3) for t in leaves],
        "leaf_visible_fraction": [round(t.visible_fraction, 4) for t in leaves],
        "leaf_quality": [t.quality for t in leaves],
        "leaf_inclination_deg": [round(t.inclination_deg, 3) for t in leaves],
        "plant_area_cm2": total([t.area_cm2 for t in leaves]),
        "plant_area_measured_cm2": total([t.area_measured_cm2 for t in leaves]),
        "plant_area_estimated_cm2": total([t.area_cm2 - t.area_measured_cm2 for t in leaves]),
    }


def _merged_plant(
    inputs: CaptureInputs,
    products: Products,
    clouds: list[SpectralCloud],
    offsets: list[float],
    plants: list[np.ndarray],
    completeness: Completeness,
) -> list[LeafTraits]:
    """The views as one plant: ``traits.csv``/``traits.json`` of its physical leaves and
    ``products.metrics["plant"]``."""
    plant = plant_of_views(
        inputs,
        products,
        clouds,
        [c.attributes["leaf_id"] for c in clouds],
        offsets,
        float(inputs.options.min_leaf_area_mm2),
        plants,
    )
    leaves = [m.traits for m in plant.leaves]
    wl = clouds[0].wavelengths_nm
    _, files = write_leaf_traits(
        products.out_dir,
        "traits",
        leaves,
        wl,
        capture_id=inputs.capture_id,
        plant_id=inputs.plant_id,
        started_ns=inputs.started_ns,
        view=-1,
        quantity=clouds[0].quantity,
        completeness=completeness,
        frame="holder",
        views=len(clouds),
        plant_points=int(sum(int(np.sum(c.attributes["plant"])) for c in clouds)),
        points=int(sum(len(c) for c in clouds)),
        leaf_views=[_leaf_views(m, clouds) for m in plant.leaves],
    )
    products.add_file("traits_csv", files["csv"])
    products.add_file("traits_json", files["json"])
    products.add_file("traits_plant_csv", files["plant_csv"])
    products.add_file("traits_schema", files["schema"])
    summary: dict[str, Any] = {
        **plant_summary(leaves, wl),
        "views": len(clouds),
        "view_leaf_counts": [
            int(len(np.unique(lab[lab >= 0])))
            for lab in (c.attributes["view_leaf_id"] for c in clouds)
        ],
    }
    if completeness.partial:  # no plant total from a partial capture
        summary["plant_area_cm2"] = None
    products.metrics["plant"] = summary
    return leaves


def _leaf_views(m: MergedLeaf, clouds: list[SpectralCloud]) -> dict[str, Any]:
    """Which views saw a merged leaf, what each measured alone, what each added to the union
    (the base view, ``area_view``, its whole measurement) and the surface a later view saw
    again (``area_shared_cm2``)."""
    return {
        "leaf_id": m.traits.leaf_id,
        "views": [clouds[k].view_id for k in m.views],
        "area_by_view_cm2": [round(a, 3) for a in m.area_by_view_cm2],
        "area_view": clouds[m.area_view].view_id,
        "area_union": m.union,
        "area_added_by_view_cm2": [round(a, 3) for a in m.added_by_view_cm2],
        "area_shared_cm2": round(m.shared_cm2, 3),
    }


def _caption(inputs: CaptureInputs, k: int, clouds: int) -> Caption:
    """Which capture, plant and view a traits picture shows (one cloud of a snapshot capture: the
    merged views)."""
    views = max(len(inputs.views), clouds)
    return Caption(
        inputs.capture_id, inputs.plant_id, None if clouds == 1 else k, views, inputs.family
    )


def _figures(
    inputs: CaptureInputs,
    products: Products,
    cloud: SpectralCloud,
    labels: np.ndarray,
    offset: float,
    suffix: str,
    caption: Caption,
) -> None:
    """``plant.png`` (top views in mm) and ``leaf_spectra.png``; a figure that fails is a warning,
    never a lost traits table."""
    vi = ndvi(cloud.spectra, cloud.wavelengths_nm, offset=offset) if len(cloud) else np.zeros(0)
    title = "plant seen from above: colour, height, NDVI"
    try:
        products.add_file(
            f"plant_figure{suffix}",
            plant_figure(
                products.path(f"plant{suffix}.png"),
                cloud,
                vi,
                offset=offset,
                title=title,
                caption=caption,
            ),
        )
        products.add_file(
            f"leaf_spectra{suffix}",
            leaf_spectra_figure(
                products.path(f"leaf_spectra{suffix}.png"), cloud, labels, caption=caption
            ),
        )
    except Exception as e:  # noqa: BLE001
        products.warn("traits", f"figure not written: {type(e).__name__}: {e}")
