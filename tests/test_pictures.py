"""Every picture a capture writes can be read without the code: titled with the capture, the plant
and the view; axes named with units right for the station family; colour bars labelled; bands
named; robust colour ranges; before/after labelled; layouts that hold for 15 views. Checked on the
matplotlib figure objects (their text), for the pictures of both station families."""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import numpy as np
import pytest

import processing.figures as figures
from drivers.base import DepthFrame, SnapshotFrame
from fusion_sim import cached_capture
from processing.cloud import SpectralCloud
from processing.figures import Caption
from plantfuse_station.config import load_station
from plantfuse_station.stages.pipeline import (
    CaptureInputs,
    SnapshotView,
    available_stages,
    run_pipeline,
)
from plantfuse_station.stages.preview import preview

CONFIGS = Path(__file__).parent / "configs"
SN_ID = "snapshot-sim-01_snap-demo_20261222T010615Z-sim"  # as long as a real one: titles must wrap, not be cut


@pytest.fixture()
def rendered(monkeypatch):
    """Every figure written through processing.figures, with its path."""
    seen: list[tuple[Path, object]] = []
    save = figures._save

    def keep(fig, path):
        seen.append((Path(path), fig))
        return save(fig, path)

    monkeypatch.setattr(figures, "_save", keep)
    return seen


def _is_colorbar(ax) -> bool:
    return getattr(ax, "_colorbar", None) is not None


def _check_common(fig, path: Path, capture_id: str, plant: str, where: str) -> None:
    head = fig.get_suptitle()
    assert capture_id in head and f"plant {plant}" in head and where in head, (path.name, head)
    for ax in fig.axes:
        if not ax.get_visible() or not ax.axison:
            continue
        if _is_colorbar(ax):
            label = ax.get_ylabel() or ax.get_xlabel()
            assert label, (path.name, "colour bar without a label")
            continue
        assert ax.get_title(), (path.name, "panel without a title")
    labelled = [
        ax for ax in fig.axes if not _is_colorbar(ax) and ax.get_xlabel() and ax.get_ylabel()
    ]
    assert labelled, (path.name, "no panel names its axes")
    assert path.is_file() and path.stat().st_size > 5000


def _renderer(fig):
    return fig._get_renderer()  # laid out when it was saved


def _no_overlapping_titles(fig) -> None:
    """Titles apart from each other and inside the picture (none cut at its edges)."""
    r = _renderer(fig)
    boxes = [
        ax.title.get_window_extent(r) for ax in fig.axes if ax.get_title() and not _is_colorbar(ax)
    ]
    boxes.append(fig._suptitle.get_window_extent(r))
    page = fig.bbox
    for b in boxes:
        assert b.x0 >= page.x0 - 1 and b.x1 <= page.x1 + 1 and b.y1 <= page.y1 + 1, (b, page)
    for i, a in enumerate(boxes):
        for b in boxes[i + 1 :]:
            assert not a.overlaps(b), (a, b)


def test_pushbroom_pictures_are_titled_labelled_and_in_stage_travel_axes(rendered, tmp_path):
    cap = cached_capture("fusion_small.yaml")
    inputs = dataclasses.replace(cap.inputs, capture_id="pb-cap-1", plant_id="pb-plant")
    products = run_pipeline(inputs, tmp_path / "out", ["preview", "fusion", "traits"])
    assert products.errors == {}
    names = {p.name: fig for p, fig in rendered}
    assert {
        "preview_rgb.png",
        "preview_depth.png",
        "quicklook.png",
        "depth.png",
        "plant.png",
        "leaf_spectra.png",
    } <= set(names)
    for path, fig in rendered:
        _check_common(fig, path, "pb-cap-1", "pb-plant", "one scan")
    prev = names["preview_rgb.png"]
    assert re.match(r"true colour: R 6\d\d nm, G 5\d\d nm, B 4\d\d nm", prev.axes[0].get_title())
    assert "along the stage travel" in prev.axes[0].get_ylabel()
    plant = names["plant.png"]
    assert plant.axes[0].get_ylabel() == "y (mm), along the stage travel"
    bars = [ax.get_ylabel() for ax in plant.axes if _is_colorbar(ax)]
    assert "height above the platform (mm)" in bars and "NDVI (R800, R670)" in bars
    assert any(
        type(a).__name__ == "AnchoredSizeBar" for a in plant.axes[0].artists
    )  # scale bar in mm
    depth = names["depth.png"]
    assert [ax.get_ylabel() for ax in depth.axes if _is_colorbar(ax)] == [
        "distance from the depth sensor (mm)"
    ]
    for fig in names.values():
        _no_overlapping_titles(fig)


def test_a_stray_point_does_not_stretch_the_height_scale(rendered, tmp_path):
    rng = np.random.default_rng(3)
    n = 3000
    pts = np.c_[rng.uniform(0, 120, n), rng.uniform(0, 80, n), rng.uniform(5, 40, n)]
    pts[0, 2] = 260.0  # one stray point far above the plant
    wl = np.linspace(400, 1000, 31)
    cloud = SpectralCloud(
        pts,
        rng.uniform(0.1, 0.5, (n, len(wl))).astype(np.float32),
        wl,
        quantity="reflectance",
        frame="station",
    )
    figures.plant_figure(tmp_path / "p.png", cloud, np.full(n, 0.7), caption=Caption("c", "p"))
    ((_, fig),) = rendered
    height = next(ax for ax in fig.axes if ax.images and "height" in ax.get_title())
    lo, hi = height.images[0].get_clim()
    assert 4 < lo < 7 and 38 < hi < 41  # the 1st-99th percentile of 5-40 mm, not 5-260 mm


def _snapshot_views(cfg, n: int = 15) -> list[SnapshotView]:
    rng = np.random.default_rng(0)
    cam = cfg.devices.snapshot_camera
    wl = cam.bands.wavelengths()
    si = cam.intrinsics.to_intrinsics()
    di = cfg.devices.depth.intrinsics.to_intrinsics()
    views = []
    for k in range(n):
        cube = rng.integers(100, 3000, (si.height, si.width, len(wl))).astype(np.uint16)
        depth = rng.uniform(550, 700, (di.height, di.width)).astype(np.float32)
        depth[:3] = np.nan
        views.append(
            SnapshotView(24.0 * k, DepthFrame(depth, di, 0), SnapshotFrame(cube, wl, si, 0, 5.0))
        )
    return views


def test_snapshot_pictures_hold_for_15_views_and_name_false_colour(rendered, tmp_path):
    cfg = load_station(CONFIGS / "daemon_snapshot.yaml")
    views = _snapshot_views(cfg)
    inputs = CaptureInputs(SN_ID, cfg, None, "snapshot", plant_id="sn-plant", views=views)
    from plantfuse_station.stages.pipeline import Products

    products = Products(tmp_path / "out")
    preview(inputs, products)
    assert set(products.files) == {"preview_rgb", "preview_depth"}  # one sheet each, not 30 files
    wl = views[0].spectral.wavelengths_nm
    rng = np.random.default_rng(1)
    before = [rng.uniform(0, 50, (200, len(wl))) for _ in views]
    after = [np.clip(rng.normal(0.4, 0.1, (150, len(wl))), 0, 1) for _ in views]
    cap = Caption(SN_ID, "sn-plant", None, 15, "snapshot")
    figures.correction_figure(
        tmp_path / "out" / "correction_quicklook.png", wl, before, after, caption=cap
    )
    pts = np.c_[rng.uniform(-60, 60, 2000), rng.uniform(-60, 60, 2000), rng.uniform(0, 120, 2000)]
    cloud = SpectralCloud(
        pts,
        rng.uniform(0.1, 0.5, (2000, len(wl))).astype(np.float32),
        wl,
        quantity="reflectance",
        frame="holder",
    )
    figures.plant_figure(tmp_path / "out" / "plant.png", cloud, np.full(2000, 0.6), caption=cap)
    station_cloud = dataclasses.replace(cloud, frame="station")
    figures.plant_figure(
        tmp_path / "out" / "plant_view3.png",
        station_cloud,
        np.full(2000, 0.6),
        caption=cap.for_view(3),
    )
    labels = np.repeat(np.arange(8), 250)
    figures.leaf_spectra_figure(tmp_path / "out" / "leaf_spectra.png", cloud, labels, caption=cap)
    names = {p.name: fig for p, fig in rendered}
    for path, fig in rendered:
        _check_common(
            fig, path, SN_ID, "sn-plant", "view 3 of 15" if "view3" in path.name else "all 15 views"
        )
        for ax in fig.axes:  # a rotary station has no stage travel
            assert "stage travel" not in ax.get_xlabel() + ax.get_ylabel(), path.name
        _no_overlapping_titles(fig)
    sheet = names["preview_rgb.png"]
    assert "false colour" in sheet.get_suptitle() and "R 950 nm" in sheet.get_suptitle()
    assert [ax.get_title() for ax in sheet.axes if ax.images] == [
        f"view {k} ({24 * k}°)" for k in range(15)
    ]
    dsheet = names["preview_depth.png"]
    assert [ax.get_ylabel() for ax in dsheet.axes if _is_colorbar(ax)] == [
        "distance from the RGB-D camera (mm)"
    ]
    assert (
        len({tuple(ax.images[0].get_clim()) for ax in dsheet.axes if ax.images}) == 1
    )  # one range for all
    corr = names["correction_quicklook.png"]
    panels = [ax for ax in corr.axes if not _is_colorbar(ax)]
    assert panels[0].get_title().startswith("BEFORE the correction") and panels[
        1
    ].get_title().startswith("AFTER")
    assert all(
        ax.get_legend() is None for ax in panels
    )  # 15 views: a colour scale, not a legend over the curves
    assert any(_is_colorbar(ax) and ax.get_ylabel().startswith("view") for ax in corr.axes)
    assert names["plant.png"].axes[0].get_ylabel() == "y (mm), holder frame"
    assert names["plant_view3.png"].axes[0].get_ylabel() == "y (mm), station frame"
    leaf = names["leaf_spectra.png"]
    r = _renderer(leaf)
    ax = leaf.axes[0]
    assert (
        not ax.get_legend().get_window_extent(r).overlaps(ax.get_window_extent(r))
    )  # beside, not on the curves


def test_the_preview_stage_is_registered_with_its_inputs():
    assert "preview" in available_stages()


def test_a_one_scan_correction_figure_labels_before_and_after(rendered, tmp_path):
    wl = np.linspace(400, 1000, 40)
    rng = np.random.default_rng(2)
    figures.correction_figure(
        tmp_path / "c.png",
        wl,
        [rng.uniform(0, 100, (50, 40))],
        [rng.uniform(0.1, 0.6, (40, 40))],
        caption=Caption("pb-1", "p9"),
    )
    ((path, fig),) = rendered
    _check_common(fig, path, "pb-1", "p9", "one scan")
    before, after = (ax for ax in fig.axes if not _is_colorbar(ax))
    assert before.get_title().startswith("BEFORE the correction: signal rate")
    assert after.get_title().startswith("AFTER the correction: reflectance")
    assert (
        before.get_ylabel() == "signal rate (DN/ms above dark)"
        and after.get_ylabel() == "reflectance (1)"
    )
    assert before.get_legend() is None and after.get_legend() is None  # one series: no legend
    _no_overlapping_titles(fig)


def test_traits_pictures_name_their_view():
    from plantfuse_station.stages.traits import _caption

    cfg = load_station(CONFIGS / "daemon_snapshot.yaml")
    inputs = CaptureInputs("c", cfg, None, "snapshot", plant_id="p", views=_snapshot_views(cfg, 15))
    assert _caption(inputs, 4, 15).line() == "capture c · plant p · view 4 of 15"
    assert _caption(inputs, 0, 1).line() == "capture c · plant p · all 15 views"
    pb = CaptureInputs(
        "c", load_station(CONFIGS / "daemon_pushbroom.yaml"), None, "pushbroom", plant_id="p"
    )
    assert _caption(pb, 0, 1).line() == "capture c · plant p · one scan"
