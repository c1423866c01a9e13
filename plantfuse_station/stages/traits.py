"""The ``traits`` stage: plant segmentation, leaves and their traits from the fused clouds.

Needs ``products.data.clouds`` (after the correction stage, when it ran, the corrected clouds
with ``quantity == "reflectance"``); gives ``products.data.traits``. Writes ``traits.csv`` and
``traits.json`` (``traits_view<k>.*`` when there are several clouds) and puts the leaf count,
areas and inclinations in ``products.metrics``. Options (``inputs.options``): ``ndvi_threshold``
(default 0.5), ``box_mm`` (000_...'s box threshold, ((xmin, xmax), (ymin, ymax), (zmin, zmax))
in the cloud's frame), ``use_ndvi`` (default True), ``dark_dn`` (DN offset removed before NDVI,
less what the cloud's source took off already, ``SpectralCloud.dark_subtracted_dn``),
``min_leaf_area_mm2``.
"""

from __future__ import annotations

import numpy as np

from plantfuse_station.stages.pipeline import CaptureInputs, Products, register_stage
from processing.cloud import SpectralCloud
from processing.export import write_traits
from processing.figures import leaf_spectra_figure, plant_figure
from processing.segmentation import label_leaves, ndvi, plant_mask
from processing.tables import traits_table, write_traits_csv
from processing.traits import LeafTraits, leaf_traits

from plantfuse_station.stages.fusion import StageInputError


@register_stage("traits", needs=("clouds",), gives=("traits",))
def traits_stage(inputs: CaptureInputs, products: Products) -> None:
    clouds = products.data.clouds
    if not clouds:
        raise StageInputError(f"capture {inputs.capture_id}: no point cloud to measure: the fusion (or "
                              f"registration) stage must run before traits and succeed")
    opt = inputs.options
    results: list[list[LeafTraits]] = []
    for k, cloud in enumerate(clouds):
        offset = (float(opt.dark_dn) - float(cloud.dark_subtracted_dn)
                  if cloud.quantity == "dn" and not cloud.dark_frame_subtracted else 0.0)
        box = None if opt.box_mm is None else np.asarray(opt.box_mm, float)
        plant = plant_mask(cloud, float(opt.ndvi_threshold), box, bool(opt.use_ndvi), offset)
        labels = label_leaves(cloud, plant, min_leaf_area_mm2=float(opt.min_leaf_area_mm2))
        traits = leaf_traits(cloud, labels, ndvi_offset=offset, plant=plant)
        cloud.attributes["plant"] = plant | (labels >= 0)  # a leaf's rim is plant, whatever its spectrum
        cloud.attributes["leaf_id"] = labels
        stem = "traits" if len(clouds) == 1 else f"traits_view{k}"
        meta = {"capture_id": inputs.capture_id, "plant_id": inputs.plant_id, "view": k, "quantity": cloud.quantity,
                "frame": cloud.frame or None, "plant_points": int(plant.sum()), "points": len(cloud)}
        csv_path, json_path = write_traits(products.path(f"{stem}.csv"), products.path(f"{stem}.json"), traits,
                                           cloud.wavelengths_nm, meta)
        # the CSV a scientist opens: ids, UTC time, units in the names, rounded (docs/data_dictionary.md)
        rows = traits_table(traits, cloud.wavelengths_nm, capture_id=inputs.capture_id, plant_id=inputs.plant_id,
                            started_ns=inputs.started_ns, view=k, quantity=cloud.quantity)
        write_traits_csv(csv_path, rows, cloud.wavelengths_nm, cloud.quantity)
        _figures(inputs, products, cloud, labels, offset, "" if len(clouds) == 1 else f"_view{k}")
        products.add_file(f"{stem}_csv", csv_path)
        products.add_file(f"{stem}_json", json_path)
        results.append(traits)
    products.data.traits = results
    leaves = [t for view in results for t in view]
    products.metrics.update({
        "leaf_count": len(leaves),
        "leaf_area_cm2": [round(t.area_cm2, 3) for t in leaves],
        "leaf_area_measured_cm2": [round(t.area_measured_cm2, 3) for t in leaves],
        "leaf_visible_fraction": [round(t.visible_fraction, 4) for t in leaves],
        "leaf_quality": [t.quality for t in leaves],
        "leaf_inclination_deg": [round(t.inclination_deg, 3) for t in leaves],
        # the plant total uses each leaf's estimate; how much of it the outline model added:
        "plant_area_cm2": float(np.sum([t.area_cm2 for t in leaves])) if leaves else 0.0,
        "plant_area_measured_cm2": float(np.sum([t.area_measured_cm2 for t in leaves])) if leaves else 0.0,
        "plant_area_estimated_cm2": float(np.sum([t.area_cm2 - t.area_measured_cm2 for t in leaves])) if leaves else 0.0})


def _figures(inputs: CaptureInputs, products: Products, cloud: SpectralCloud, labels: np.ndarray, offset: float, suffix: str) -> None:
    """``plant.png`` (top views in mm) and ``leaf_spectra.png``; a figure that fails is a warning,
    never a lost traits table."""
    vi = ndvi(cloud.spectra, cloud.wavelengths_nm, offset=offset) if len(cloud) else np.zeros(0)
    title = f"{inputs.capture_id} · plant {inputs.plant_id}"
    try:
        products.add_file(f"plant_figure{suffix}", plant_figure(products.path(f"plant{suffix}.png"), cloud, vi,
                                                                offset=offset, title=title))
        products.add_file(f"leaf_spectra{suffix}", leaf_spectra_figure(products.path(f"leaf_spectra{suffix}.png"),
                                                                       cloud, labels, title=title))
    except Exception as e:  # noqa: BLE001
        products.warn("traits", f"figure not written: {type(e).__name__}: {e}")
