"""Issue 25 item 3: every head's spectra in reflectance (flat-white per head, the light-field
correction where a head has a reference model of its own), never DN beside reflectance."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml

from processing.cloud import SpectralCloud
from processing.flat_white import FlatWhiteError, flat_white_reflectance, panel_spectra

TINY = Path(__file__).resolve().parent / "configs" / "heads_tiny.yaml"
WL = np.array([600.0, 700.0, 800.0])


def _cloud(spectra: np.ndarray, v: np.ndarray, dark: bool = True) -> SpectralCloud:
    c = SpectralCloud(
        points_mm=np.zeros((len(v), 3)),
        spectra=np.asarray(spectra, np.float32),
        wavelengths_nm=WL,
        attributes={"v": np.asarray(v, np.float32)},
    )
    c.dark_frame_subtracted = dark
    return c


def test_flat_white_is_the_signal_over_the_panels_at_the_same_pixel() -> None:
    # a panel per ms that varies along the line and over the bands; the last band too weak
    pixels = 10
    panel = np.outer(1.0 + 0.1 * np.arange(pixels), [2.0, 3.0, 0.01])
    v = np.array([0.0, 4.0, 4.5, 9.0])
    true_r = np.array([[0.1, 0.5, 0.5], [0.2, 0.6, 0.3], [0.3, 0.7, 0.3], [0.4, 0.8, 0.2]])
    t_ms, rho = 12.0, 0.99
    at = panel_spectra(panel, v)
    np.testing.assert_allclose(at[2], 0.5 * (panel[4] + panel[5]), rtol=1e-6)
    signal = true_r * at * t_ms / rho
    r = flat_white_reflectance(_cloud(signal, v), panel, t_ms, rho)
    assert r.quantity == "reflectance"
    np.testing.assert_allclose(r.spectra[:, :2], true_r[:, :2], rtol=1e-5)
    assert np.all(np.isnan(r.spectra[:, 2]))  # 0.12 DN per 12 ms: below the floor
    assert np.all(r.attributes["flat_white"] == 1)
    # a bad pixel takes its neighbours' panel signal, as fusion takes their spectra
    bad = np.zeros(panel.shape, bool)
    bad[4, :] = True
    np.testing.assert_allclose(
        panel_spectra(panel, np.array([4.0]), bad_mask=bad)[0], 0.5 * (panel[3] + panel[5])
    )


def test_flat_white_refuses_what_it_cannot_turn_into_reflectance() -> None:
    panel = np.ones((4, 3))
    good = _cloud(np.ones((2, 3)), np.array([0.0, 1.0]))
    with pytest.raises(FlatWhiteError, match="dark level"):
        flat_white_reflectance(_cloud(np.ones((2, 3)), np.array([0.0, 1.0]), False), panel, 12, 1)
    with pytest.raises(FlatWhiteError, match="3 bands"):
        flat_white_reflectance(good, np.ones((4, 2)), 12.0, 0.99)
    with pytest.raises(FlatWhiteError, match="integration_ms"):
        flat_white_reflectance(good, panel, 0.0, 0.99)
    with pytest.raises(FlatWhiteError, match="panel_reflectance"):
        flat_white_reflectance(good, panel, 12.0, 1.5)
    no_v = _cloud(np.ones((2, 3)), np.array([0.0, 1.0]))
    no_v.attributes.pop("v")
    with pytest.raises(FlatWhiteError, match="'v'"):
        flat_white_reflectance(no_v, panel, 12.0, 0.99)


def test_merge_and_model_refuse_dn_beside_reflectance() -> None:
    from processing.heads_merge import merge_heads
    from processing.plant_model import PlantModelError, model_from_clouds

    a = _cloud(np.ones((2, 3)), np.array([0.0, 1.0]))
    b = flat_white_reflectance(_cloud(np.ones((2, 3)), np.array([0.0, 1.0])), np.ones((4, 3)), 1, 1)
    n = np.tile([0.0, 0.0, 1.0], (2, 1))
    with pytest.raises(ValueError, match="not one quantity"):
        merge_heads([a, b], ["top", "side"], [n, n], [0.0, 0.0])
    with pytest.raises(PlantModelError, match="not one quantity"):
        model_from_clouds([a, b])


@pytest.fixture(scope="module")
def calibrated_heads(tmp_path_factory):
    """The tiny two-head station in its own folder, every head's white reference recorded by
    ``plantfuse calibrate white`` (each head in turn) into its calibration folder, and one
    capture of a plant."""
    from plantfuse_station.acquisition.capture import capture_once
    from plantfuse_station.cli import main
    from plantfuse_station.config import load_station, parse_station

    tmp = tmp_path_factory.mktemp("heads_reflectance")
    (tmp / "configs").mkdir()
    d = yaml.safe_load(TINY.read_text())
    d["capture"].update(scan_start_mm=60.0, scan_end_mm=180.0, scan_speed_mm_s=42.0)
    station = tmp / "configs" / "station.yaml"
    station.write_text(yaml.safe_dump(d, sort_keys=False))
    assert main(["calibrate", "white", "--config", str(station), "--lines", "8"]) == 0
    cal = tmp / "calibrations"
    assert (cal / "heads-tiny.white.npz").exists() and (cal / "heads-tiny.side.white.npz").exists()
    cfg = parse_station(load_station(station).model_dump(), str(station))
    r = capture_once(cfg, "p1", tmp / "captures", process=False)
    assert r.outcome.outcome == "completed", r.outcome.reason
    return cfg, r.mcap_path, cal


def _process(cfg, mcap: Path, out: Path):
    from calibration.gauge_heads import HeadsCalibration
    from plantfuse_station.recordings.replay import load_capture
    from plantfuse_station.stages.contracts import Products, StationCalibration
    from plantfuse_station.stages.fusion import fusion_stage
    from plantfuse_station.stages.traits import traits_stage
    from sim_truth import truth_calibration

    inputs = load_capture(mcap)
    inputs.station = cfg  # the station file in its folder: its calibration folder is ours
    for h in inputs.heads.values():
        h.station = cfg.for_head(h.station.head_names()[0])
    cals = {n: truth_calibration(cfg.for_head(n)) for n in cfg.head_names()}
    inputs.calibration = StationCalibration(HeadsCalibration(cals).to_dict(), "test")
    inputs.options.export_cube = False
    inputs.options.min_leaf_area_mm2 = 100.0
    products = Products(out)
    out.mkdir()
    fusion_stage(inputs, products)
    traits_stage(inputs, products)
    return inputs, products


def test_every_heads_model_vertices_are_reflectance(calibrated_heads, tmp_path) -> None:
    from plantfuse_station.stages.model import model_stage

    cfg, mcap, _ = calibrated_heads
    inputs, products = _process(cfg, mcap, tmp_path / "products")
    side = products.data.head_clouds["side"]
    assert side.quantity == "reflectance" and np.all(side.attributes["flat_white"] == 1)
    assert products.data.head_clouds_dn["side"].quantity == "dn"
    assert products.metrics["fusion_heads_reflectance"] == {
        "top": "flat-white",
        "side": "flat-white",
    }
    assert products.data.merged_cloud is not None
    assert products.data.merged_cloud.quantity == "reflectance"
    model_stage(inputs, products)
    model = products.data.model
    assert model.quantity == "reflectance"
    side_only = model.head == 1
    assert side_only.any()
    # no DN-scale value anywhere: reflectance in [0, 1.5], not hundreds of DN (surface the one
    # lamp of this station does not light reads ~0, and its read noise takes a sample a little
    # below 0, as on any reflectance camera)
    for part in (model.spectra[side_only], model.spectra[~side_only]):
        finite = part[np.isfinite(part)]
        assert finite.size and finite.min() >= -0.02 and finite.max() <= 1.5
    assert np.all(model.extra["flat_white"][side_only] == 1)
    from plyfile import PlyData

    ply = PlyData.read(str(products.files["plant_model_ply"]))
    names = ply["vertex"].data.dtype.names
    assert "scalar_flat_white" in names


def test_a_head_without_white_reference_is_a_clear_error_not_silent_dn(
    calibrated_heads, tmp_path
) -> None:
    from plantfuse_station.stages.fusion import StageInputError
    from plantfuse_station.stages.model import model_stage

    cfg, mcap, cal = calibrated_heads
    hidden = tmp_path / "side.white.npz"
    shutil.move(cal / "heads-tiny.side.white.npz", hidden)
    try:
        inputs, products = _process(cfg, mcap, tmp_path / "products")
    finally:
        shutil.move(hidden, cal / "heads-tiny.side.white.npz")
    assert products.data.head_clouds["side"].quantity == "dn"
    assert products.data.merged_cloud is None  # not merged: one quantity or none
    assert any("--head side" in w for w in products.warnings["fusion"])
    with pytest.raises(StageInputError, match=r"head\(s\) \['side'\].*calibrate white"):
        model_stage(inputs, products)


def test_a_white_reference_of_another_head_is_refused(calibrated_heads, tmp_path) -> None:
    from calibration.model import CalibrationError
    from calibration.white import load_white_reference

    _, _, cal = calibrated_heads
    with pytest.raises(CalibrationError, match="head 'side', not 'top'"):
        load_white_reference(cal / "heads-tiny.side.white.npz", "heads-tiny", head="top")


@pytest.mark.parametrize("verb", ["white", "spectral"])
def test_calibrate_names_the_heads_when_asked_for_one_it_lacks(verb, capsys) -> None:
    from plantfuse_station.cli import main

    assert main(["calibrate", verb, "--config", str(TINY), "--head", "bottom"]) == 2
    assert "has heads ['top', 'side']" in capsys.readouterr().err


def test_per_head_calibration_paths() -> None:
    from plantfuse_station.config import load_station
    from plantfuse_station.geometry import reference_model_path, white_reference_path

    cfg = load_station(TINY)
    assert white_reference_path(cfg).name == "heads-tiny.white.npz"
    assert white_reference_path(cfg, "top").name == "heads-tiny.white.npz"
    assert white_reference_path(cfg, "side").name == "heads-tiny.side.white.npz"
    assert reference_model_path(cfg, "side").name == "heads-tiny.side.reference.json"
    with pytest.raises(ValueError, match="no head 'bottom'"):
        white_reference_path(cfg, "bottom")
    from plantfuse_station.commands._heads import head_output_path, heads_to_calibrate
    from plantfuse_station.geometry import spectral_calibration_path

    # --out on several heads: the primary head's file, the others beside it with their names
    def out(path: str, head: str, several: bool, default=white_reference_path) -> Path:
        return head_output_path(path, cfg, head, several, default)

    assert out("/c/x.npz", "top", True) == Path("/c/x.npz")
    assert out("/c/x.npz", "side", True) == Path("/c/heads-tiny.side.white.npz")
    assert out("/c/x.npz", "side", False) == Path("/c/x.npz")  # --head side
    assert out("/c/x.json", "side", True, spectral_calibration_path) == Path(
        "/c/heads-tiny.side.spectral.json"
    )
    assert head_output_path(None, cfg, "side", True, white_reference_path) == white_reference_path(
        cfg, "side"
    )
    assert heads_to_calibrate(cfg, None) == (["top", "side"], "")
    assert heads_to_calibrate(cfg, "side") == (["side"], "")
    heads, problem = heads_to_calibrate(cfg, "bottom")
    assert heads == [] and "--head bottom" in problem and "top" in problem


def test_preflight_warns_about_an_old_white_reference_of_any_head(tmp_path) -> None:
    from calibration.provenance import make_provenance
    from calibration.white import WhiteReference
    from plantfuse_station.acquisition.preflight import calibration_age_warnings
    from plantfuse_station.config import load_yaml, parse_station

    data = load_yaml(TINY)
    data["processing"]["calibration"] = str(tmp_path / "cal" / "none.json")
    cfg = parse_station(data, str(TINY))
    old = make_provenance("test", "{}", "0", created_utc="2020-01-01T00:00:00+00:00")
    WhiteReference(
        cfg.station_id, np.ones((48, 6)), np.ones((48, 6)), np.zeros((0, 2), int), 12.0, 0.99, old
    ).save(tmp_path / "cal" / "heads-tiny.side.white.npz")
    w = calibration_age_warnings(cfg)
    assert len(w) == 1 and "heads-tiny.side.white.npz" in w[0]
