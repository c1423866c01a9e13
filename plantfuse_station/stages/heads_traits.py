"""The ``traits`` stage's part for a several-head pushbroom station (000_..., section 3.4).

Every head's cloud (``products.data.head_clouds``; the primary head's is ``products.data.clouds[0]``,
the corrected one when the correction ran) is segmented on its own depth grid, its leaves get
physical ids across heads, and each leaf is measured on the union of its heads' surfaces
(:mod:`processing.heads_traits`): a leaf, or the part of one, hidden from the top head is measured
from the side head, and the surface both saw is counted once. ``traits.*`` hold the plant's
physical leaves (``view`` -1: all heads, station frame at the primary head's depth frame), with
per leaf the heads that saw it, each head's own measurement and the area each head added
(``leaf_heads`` in ``traits.json``, ``products.metrics["leaf_heads"]``). Each head's own table
stays as a diagnostic, ``diagnostics/traits_head_<name>.*`` (that head alone, its own leaf ids).
Each head's cloud gets the attributes ``plant``, ``leaf_id`` (physical), ``head_leaf_id`` (the
head's own) and ``leaf_area_counted`` (the point's footprint is in its leaf's union area).
"""

from __future__ import annotations

from typing import Any, Callable

import numpy as np

from plantfuse_station.stages.pipeline import CaptureInputs, Products
from processing.cloud import SpectralCloud
from processing.heads_traits import (
    HeadLeaves,
    HeadsLeaf,
    HeadsPlant,
    leaves_over_heads,
)
from processing.plant_traits import plant_summary
from processing.trait_products import write_leaf_traits
from processing.trait_schema import Completeness
from processing.traits import LeafTraits
from plantfuse_station.stages.depth_image import head_depth_image

__all__ = ["head_stage_positions", "measure_heads"]


def head_stage_positions(inputs: CaptureInputs) -> dict[str, float]:
    """Each head's stage position (mm) at its depth frame, the primary head first."""
    names = inputs.station.head_names()
    out = {names[0]: inputs.depth_stage_position_mm}
    out.update({n: h.depth_stage_position_mm for n, h in inputs.heads.items()})
    missing = [n for n in names if out.get(n) is None]
    if missing:
        raise ValueError(
            f"capture {inputs.capture_id}: no depth stage position for head(s) {missing}"
        )
    return {n: float(out[n] or 0.0) for n in names}


def measure_heads(
    inputs: CaptureInputs,
    products: Products,
    primary: SpectralCloud,
    measure_view: Callable[[CaptureInputs, SpectralCloud, np.ndarray | None], Any],
    completeness: Completeness,
) -> list[LeafTraits]:
    """Every head segmented (``measure_view``: the one-head stage's segmentation of a cloud with
    the head's own depth frame, giving ``.plant``, ``.labels``, ``.offset``, ``.traits``,
    ``.mixed``; the depth pixels a head's spectral camera missed on its leaves are measured
    with them, as on a one-head station), the leaves identified across heads
    and measured on their union; writes the plant's tables, the per-head diagnostics and the
    metrics; returns the plant's leaves."""
    head_clouds = products.data.head_clouds or {}
    names = inputs.station.head_names()
    stage = head_stage_positions(inputs)
    clouds = {n: (primary if k == 0 else head_clouds[n]) for k, n in enumerate(names)}
    own = {n: (inputs if k == 0 else inputs.heads[n]) for k, n in enumerate(names)}
    depth = {n: head_depth_image(own[n], clouds[n]) for n in names}
    views = {n: measure_view(inputs, clouds[n], depth[n]) for n in names}
    products.path("diagnostics").mkdir(exist_ok=True)
    for n in names:  # each head alone, its own leaf ids: a diagnostic
        _write_table(inputs, products, f"diagnostics/traits_head_{n}", views[n].traits, clouds[n])
    heads = [
        HeadLeaves(n, clouds[n], views[n].labels, stage[n], depth[n], views[n].mixed) for n in names
    ]
    plant = leaves_over_heads(
        heads,
        [views[n].offset for n in names],
        [views[n].plant for n in names],
        min_new_leaf_mm2=float(inputs.options.min_leaf_area_mm2),
    )
    leaves = _renumber(plant, clouds, float(inputs.options.min_leaf_area_mm2))
    _write_table(
        inputs,
        products,
        "traits",
        [m.traits for m in leaves],
        primary,
        leaf_heads=[_leaf_heads(m) for m in leaves],
        heads=names,
        points=int(sum(len(c) for c in clouds.values())),
        plant_points=int(sum(int(np.sum(v.plant)) for v in views.values())),
    )
    summary: dict[str, Any] = {
        **plant_summary([m.traits for m in leaves], primary.wavelengths_nm),
        "heads": names,
        "head_leaf_counts": {n: len(views[n].traits) for n in names},
        "plant_area_by_head_alone_cm2": {
            n: round(float(sum(t.area_measured_cm2 for t in views[n].traits)), 3) for n in names
        },
        "plant_area_shared_cm2": round(float(sum(m.shared_cm2 for m in leaves)), 3),
    }
    if completeness.partial:
        summary["plant_area_cm2"] = None
    products.metrics["plant"] = summary
    products.metrics["leaf_heads"] = [_leaf_heads(m) for m in leaves]
    return [m.traits for m in leaves]


def _renumber(
    plant: HeadsPlant, clouds: dict[str, SpectralCloud], min_leaf_area_mm2: float
) -> list[HeadsLeaf]:
    """Drop the physical leaves whose union estimate is below ``min_leaf_area_mm2`` (slivers the
    vote left), number the others 0... and set every head cloud's leaf attributes."""
    keep = [m for m in plant.leaves if m.traits.area_cm2 * 100.0 >= min_leaf_area_mm2]
    new_id = np.full(plant.identity.count + 1, -1, np.int64)
    for k, m in enumerate(keep):
        new_id[m.traits.leaf_id] = k
        m.traits.leaf_id = k
    for n, cloud in clouds.items():
        cloud.attributes["head_leaf_id"] = cloud.attributes.get("leaf_id", plant.labels[n])
        cloud.attributes["leaf_id"] = new_id[plant.labels[n]]  # -1 stays -1 (the last entry)
        cloud.attributes["leaf_area_counted"] = plant.counted[n] & (new_id[plant.labels[n]] >= 0)
    return keep


def _leaf_heads(m: HeadsLeaf) -> dict[str, Any]:
    """Which heads saw a leaf, what each measured alone and what each added to its area."""
    return {
        "leaf_id": m.traits.leaf_id,
        "heads": m.heads,
        "area_by_head_cm2": m.measured_by_head_cm2,
        "area_added_by_head_cm2": m.added_by_head_cm2,
        "area_shared_cm2": m.shared_cm2,
    }


def _write_table(
    inputs: CaptureInputs,
    products: Products,
    stem: str,
    leaves: list[LeafTraits],
    cloud: SpectralCloud,
    leaf_heads: list[dict[str, Any]] | None = None,
    heads: list[str] | None = None,
    points: int | None = None,
    plant_points: int | None = None,
) -> None:
    from plantfuse_station.stages.completeness import capture_completeness

    _, files = write_leaf_traits(
        products.out_dir,
        stem,
        leaves,
        cloud.wavelengths_nm,
        capture_id=inputs.capture_id,
        plant_id=inputs.plant_id,
        started_ns=inputs.started_ns,
        view=-1 if leaf_heads is not None else 0,  # -1: all heads
        quantity=cloud.quantity,
        completeness=capture_completeness(inputs),
        frame="station",
        plant_points=int(np.sum(cloud.attributes.get("plant", np.zeros(0))))
        if plant_points is None
        else plant_points,
        points=len(cloud) if points is None else points,
        **({} if leaf_heads is None else {"heads": heads, "leaf_heads": leaf_heads}),
    )
    key = stem.removeprefix("diagnostics/")
    for kind in ("csv", "json", "plant_csv"):
        products.add_file(f"{key}_{kind}", files[kind])
    products.add_file("traits_schema", files["schema"])
