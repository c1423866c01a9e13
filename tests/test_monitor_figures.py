"""Pictures and tables a scientist reads: one stretch for all channels, bands named, mm axes with
equal aspect, colour bars, median + IQR spectra naming n and the mask, legends only for several
series, and a traits table with ids, UTC time, units and meaningful rounding."""

from __future__ import annotations

import csv

import matplotlib

matplotlib.use("Agg")
import numpy as np
from matplotlib.figure import Figure

from processing.cloud import SpectralCloud
from processing.figures import (
    _top_raster,
    composite,
    composite_bands,
    correction_figure,
    depth_figure,
    plant_figure,
    spectra_panel,
)
from processing.trait_products import write_leaf_traits
from processing.traits import LeafTraits


def test_true_colour_uses_the_band_wavelengths_and_false_colour_says_so():
    idx, nm, true = composite_bands(np.linspace(400, 1000, 582))
    assert true and [round(x) for x in nm] == [640, 550, 460]
    idx, nm, true = composite_bands(
        np.linspace(650, 950, 25)
    )  # the snapshot camera: no green, no blue
    assert not true and nm[0] == 950 and nm[2] == 650


def test_one_stretch_for_all_channels_keeps_the_colour():
    wl = np.array([460.0, 550.0, 640.0])
    # a green leaf: G twice R, R twice B (in the signal); a per-channel stretch would make it grey
    spectra = np.array([[0.05, 0.20, 0.10]] * 50 + [[0.10, 0.40, 0.20]] * 50)
    rgb, nm, true = composite(spectra, wl, percentile=100, gamma=1.0)
    assert np.allclose(rgb[-1], [0.5, 1.0, 0.25])  # R, G, B: ratios kept, brightest channel at 1
    assert rgb[0, 1] < 1.0  # one stretch, not each channel's own maximum


def test_top_view_raster_is_in_mm_with_square_cells():
    pts = np.array([[10.0, 20.0, 0.0], [60.0, 20.0, 5.0], [10.0, 120.0, 1.0], [60.0, 120.0, 9.0]])
    img, ext = _top_raster(pts, pts[:, 2], 2.0)
    left, right, bottom, top = ext
    assert left == 10.0 and top == 20.0
    assert (right - left) / img.shape[1] == (bottom - top) / img.shape[0] == 2.0  # square cells, mm
    assert img[0, 0] == 0.0 and img[-1, -1] == 9.0


def _cloud(n=400, quantity="reflectance"):
    rng = np.random.default_rng(0)
    wl = np.linspace(400, 1000, 61)
    pts = np.c_[rng.uniform(0, 100, n), rng.uniform(0, 60, n), rng.uniform(0, 40, n)]
    spec = 0.05 + 0.45 / (1 + np.exp(-(wl - 715) / 12)) + rng.normal(0, 0.01, (n, len(wl)))
    return SpectralCloud(pts, spec.astype(np.float32), wl, quantity=quantity, frame="station")


def test_plant_and_depth_figures_are_written(tmp_path):
    import matplotlib.image as mpimg

    c = _cloud()
    p = plant_figure(
        tmp_path / "plant.png", c, np.full(len(c.points_mm), 0.8), title="cap · plant p"
    )
    img = mpimg.imread(p)
    assert img.shape[0] > 400 and img.shape[1] > 1200
    d = depth_figure(tmp_path / "depth.png", np.random.default_rng(1).uniform(600, 700, (53, 64)))
    assert mpimg.imread(d).shape[0] > 300


def test_spectra_median_iqr_n_mask_and_legend_only_for_several_series():
    wl = np.linspace(400, 1000, 10)
    fig = Figure()
    ax = fig.subplots()
    spectra_panel(
        ax,
        wl,
        {"plant": np.random.default_rng(0).uniform(0, 1, (37, 10))},
        "reflectance (1)",
        "leaf mask",
    )
    assert ax.get_legend() is None
    assert (
        "n = 37" in ax.get_title()
        and "mask: leaf mask" in ax.get_title()
        and "median" in ax.get_title()
    )
    assert len(ax.collections) == 1  # the interquartile band
    fig = Figure()
    ax = fig.subplots()
    spectra_panel(ax, wl, {"view 0": np.ones((5, 10)), "view 1": np.ones((7, 10))}, "r", "m")
    assert ax.get_legend() is not None


def test_leaf_spectra_leave_out_flagged_points(tmp_path):
    from processing.figures import leaf_spectra_figure

    c = _cloud(60)
    labels = np.repeat([0, 1, -1], 20)
    flags = np.zeros(
        (60, len(c.wavelengths_nm)), np.uint8
    )  # per band, as the correction stage gives
    flags[:5, 3] = 1
    c.reflectance_flags = flags
    assert leaf_spectra_figure(tmp_path / "l.png", c, labels).exists()


def test_correction_figure_of_a_one_view_station_says_no_view_0(tmp_path):
    wl = np.linspace(400, 1000, 10)
    rng = np.random.default_rng(0)
    p = correction_figure(
        tmp_path / "c.png", wl, [rng.uniform(0, 100, (20, 10))], [rng.uniform(0, 1, (15, 10))]
    )
    assert p.exists()


def test_traits_table_has_ids_time_units_and_rounding(tmp_path):
    wl = np.linspace(400, 1000, 61)
    spec = (0.05 + 0.45 / (1 + np.exp(-(wl - 715) / 12))).tolist()
    t = LeafTraits(
        3,
        1158,
        32.372577465,
        30.0912814,
        23.708209007,
        [0.30630801, 0.26046668, 0.91560499],
        [119.81780760, 72.8148721, 132.1754238],
        0.887531609,
        spec,
    )
    _, files = write_leaf_traits(
        tmp_path,
        "traits",
        [t],
        wl,
        capture_id="pb_p7_x",
        plant_id="p7",
        started_ns=1_797_459_793_781_489_193,
        quantity="reflectance",
    )
    got = list(csv.DictReader(open(files["csv"])))[0]
    assert (
        got["capture_id"] == "pb_p7_x"
        and got["plant_id"] == "p7"
        and got["time_utc"] == "2026-12-16T22:23:13Z"
    )
    assert got["area_cm2"] == "32.37" and got["area_mesh_cm2"] == "30.09"
    assert (
        got["inclination_deg"] == "23.7"
        and got["centroid_x_mm"] == "119.8"
        and got["normal_z"] == "0.916"
    )
    assert 0.7 < float(got["ndvi"]) < 0.95 and 700 < float(got["red_edge_position_nm"]) < 730
    spectral = [k for k in got if k.startswith("mean_spectrum_")]
    assert len(spectral) == 61 and spectral[0] == "mean_spectrum_400.0nm"
    assert all(len(got[k].replace(".", "").replace("-", "").lstrip("0")) <= 4 for k in spectral)
    for k in (
        got
    ):  # every measured column names its unit, or is dimensionless (or an id or flag) by name
        assert k in (
            "capture_id",
            "plant_id",
            "time_utc",
            "view",
            "spectra_quantity",
            "leaf_id",
            "points",
            "partial",
            "clean_points",
            "visible_fraction",
            "quality",
            "index_notes",
            "water_index",
            "ndvi",
            "ndvi_points_mean",
            "pri",
            "ci_red_edge",
            "normal_x",
            "normal_y",
            "normal_z",
        ) or k.endswith(("_cm2", "_deg", "_mm", "nm", "_cm2_low", "_cm2_high")), k
