"""Realism ablation (issue 15): what each simulated imperfection does to the figures, uncorrected
and corrected, in one run.

For the pushbroom station (configs/pushbroom.sim.yaml geometry, 16 bands for the gauge scans):

* the gauge calibration with each imperfection group alone and all together: focal-length error
  (%), depth-to-camera translation error (mm) against the truth, and the fusion-relevant
  projection error (px RMS, u and v pooled) of a plant-sized volume of points *as the depth sensor
  measures them* (with its distance-dependent error);
* the spectrograph's smile and keystone on a leaf/soil-under-halogen line image (582 bands):
  relative RMSE of sampled spectra against the ideal ones, uncorrected and corrected with the
  spectral calibration measured by ``plantfuse calibrate spectral``'s procedure;
* ToF frame averaging: the noise reduction of 20 averaged frames against sqrt(20), with and
  without temporally correlated noise.

* end to end, per imperfection alone and all together, uncorrected (processing as before issue
  15) and corrected (:mod:`benchmarks.realism_pipeline`): fused point error, leaf area error and
  white-referenced reflectance RMSE of a small pushbroom station's plant, including the lamps'
  (warm-up, flicker, ageing) and the stage's (backlash, encoder) imperfections; the table is
  printed and its figures are ``truth_realism_<imperfection>_<score>_<uncorrected|corrected>``.

* the snapshot station (configs/snapshot.sim.yaml, full size; :mod:`benchmarks.realism_snapshot`),
  per imperfection group alone (lens distortion of the snapshot and RGB-D cameras, RGB-D
  disparity noise and edge holes, mounting errors, lamps) and all together: the registration
  end-point error (px) of 4 views, uncorrected (nominal pinholes, surveyed mounting) and corrected
  (``calibrate intrinsics``' and ``calibrate registration``'s procedures); for the groups
  ideal, lens, lamps and all also the plant reflectance RMSE after the light-field correction and
  by a flat white (:mod:`benchmarks.realism_lightfield`; its reference model is trained *small*:
  5 rig positions of 70, at most 40 epochs, one per row and mode), figures
  ``truth_realism_snapshot_<group>_<score>_<uncorrected|corrected>``.

Figures computed against the simulator's truth are ceilings of what a real station could know,
labelled ``truth_``.

``smoke``: the gauge and snapshot rows for "all" only, the pipeline rows "ideal" and "all".
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from benchmarks.common import Figure
from drivers.sim.configure import with_simulation
from drivers.sim.truth import station_truth
from drivers.sim.settings import DepthImperfections, Imperfections, LineCameraImperfections
from plantfuse_station.config import load_station

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "configs" / "pushbroom.sim.yaml"

LINE_OFF = dict(
    smile_nm=0.0,
    keystone_px=0.0,
    prnu=0.0,
    dsnu_dn=0.0,
    dark_current_dn_per_ms=0.0,
    hot_pixel_fraction=0.0,
    dead_pixel_fraction=0.0,
)
DEPTH_OFF = dict(
    temporal_correlation=0.0,
    amplitude_noise=False,
    wiggle_mm=0.0,
    multipath_gain=0.0,
    flying_pixel_probability=0.0,
    disparity_subpixel=0.0,
    edge_hole_probability=0.0,
)
GROUPS = {
    "ideal": None,
    "mounting_errors": (LINE_OFF, DEPTH_OFF),
    "line_smile_keystone": ({**LINE_OFF, "smile_nm": 1.5, "keystone_px": 0.5}, DEPTH_OFF),
    "line_gain_dark_bad_pixels": ({"smile_nm": 0.0, "keystone_px": 0.0}, DEPTH_OFF),
    "tof_distance_error": (LINE_OFF, {**DEPTH_OFF, "wiggle_mm": 1.0}),
    "tof_multipath": (LINE_OFF, {**DEPTH_OFF, "multipath_gain": 0.2}),
    "tof_noise_correlated_amplitude_flying": (
        LINE_OFF,
        {
            **DEPTH_OFF,
            "temporal_correlation": 0.5,
            "amplitude_noise": True,
            "flying_pixel_probability": 0.5,
        },
    ),
    "all": ({}, {}),
}


def _station(base, group):
    if group is None:
        return with_simulation(base, ideal=True)
    line, depth = group
    return with_simulation(
        base,
        imperfections=Imperfections(
            line_camera=LineCameraImperfections(**line), depth=DepthImperfections(**depth)
        ),
    )


def _gauge_figures(name: str, cfg) -> list[Figure]:
    from plantfuse_station.commands.calibrate import calibrate_inputs, gauge_station
    from plantfuse_station.acquisition.station import (
        simulated_gauge_capture as simulate_gauge_capture,
    )

    g = gauge_station(cfg)
    lc = g.devices.line_camera
    g = g.model_copy(
        update={
            "devices": g.devices.model_copy(
                update={
                    "line_camera": lc.model_copy(
                        update={"bands": lc.bands.model_copy(update={"count": 16})}
                    )
                }
            )
        }
    )
    cal = calibrate_inputs(simulate_gauge_capture(g), g).calibration
    truth = station_truth(g)
    f = truth.line_camera_optics.focal_length_px
    d2c = truth.depth_to_line_camera
    # the plant volume as the depth sensor measures it
    x, y, z = np.meshgrid(
        np.linspace(60, 250, 9), np.linspace(20, 220, 9), np.linspace(0, 150, 6), indexing="ij"
    )
    p = g.capture.scan_start_mm
    pts = truth.depth_pose.inverse().apply(np.column_stack([x.ravel(), y.ravel() - p, z.ravel()]))
    sim = g.simulation
    w = sim.imperfections.depth
    wiggle = 0.0 if sim.ideal else w.wiggle_mm * np.sin(2 * np.pi * pts[:, 2] / w.wiggle_period_mm)
    measured = pts * ((pts[:, 2] + wiggle) / pts[:, 2])[:, None]
    from benchmarks.bench_calibration import _true_calibration

    ps, vs = cal.project(measured, p)[:2]
    pt, vt = _true_calibration(g).project(pts, p)[:2]
    d = np.concatenate([(ps - pt) / cal.scan_step_mm, vs - vt])
    return [
        Figure(f"truth_gauge_focal_error_{name}", 100 * abs(cal.focal_length_px / f - 1), "%"),
        Figure(
            f"truth_gauge_depth_to_camera_error_{name}",
            float(np.linalg.norm(cal.depth_to_camera.translation - d2c.translation)),
            "mm",
        ),
        Figure(f"truth_fusion_projection_rms_{name}", float(np.sqrt(np.mean(d**2))), "px"),
    ]


def _spectral_figures(base) -> list[Figure]:
    from calibration.spectral import (
        SpectralCalibration,
        bad_pixel_map,
        measure_keystone,
        measure_smile,
    )
    from drivers.sim.imperfections import LineSensorModel, source_image
    from drivers.sim.spectra import blackbody_shape, leaf_reflectance, silicon_response
    from processing.spectral import sample_corrected

    lc = base.devices.line_camera
    wl = lc.bands.wavelengths()
    pixels, bands = lc.pixels, len(wl)
    settings = LineCameraImperfections(**{**LINE_OFF, "smile_nm": 1.5, "keystone_px": 0.5})
    sensor = LineSensorModel.draw(
        settings, pixels, bands, np.random.default_rng(0), band_step_nm=float(wl[1] - wl[0])
    )
    # calibration frames through the same spectrograph, then a leaf scene: leaf stripes across the line
    dark = np.zeros((pixels, bands), np.float32)
    lamp = sensor.optics(source_image("hg_ar", pixels, wl, 2000.0))
    comb = sensor.optics(source_image("comb", pixels, wl, 2000.0))
    flat = sensor.optics(source_image("flat", pixels, wl, 2000.0))
    cal = SpectralCalibration(
        base.station_id,
        pixels,
        bands,
        measure_smile(lamp, dark, wl)[0],
        measure_keystone(comb, dark)[0],
        bad_pixel_map(dark, flat),
    )
    spec = blackbody_shape(wl, 3000.0) * silicon_response(wl)
    v = np.arange(pixels)
    # leaves and soil across the line, mixing smoothly (optics blur edges over a few pixels); a sharp
    # edge is re-interpolated by any sub-pixel correction, which this figure is not about
    leaf = (0.5 + 0.5 * np.sin(v / 15.0))[:, None]
    ideal = (
        2000 * spec / spec.max() * (leaf * leaf_reflectance(wl)[None, :] + (1 - leaf) * 0.2)
    ).astype(np.float32)
    recorded = sensor.optics(ideal)

    def sample(u, vv):
        return recorded[np.clip(np.rint(vv).astype(int), 0, pixels - 1)]

    pts = np.arange(10, pixels - 10, dtype=float)
    u = np.zeros(len(pts))
    want = ideal[pts.astype(int)]
    raw = sample(u, pts)
    fixed = sample_corrected(sample, u, pts, pixels, bands, cal.smile, cal.keystone)

    def rel_rmse(a):
        return float(100 * np.sqrt(np.mean((a - want) ** 2)) / np.mean(want))

    return [
        Figure("truth_spectral_rel_rmse_smile_keystone_uncorrected", rel_rmse(raw), "%"),
        Figure("truth_spectral_rel_rmse_smile_keystone_corrected", rel_rmse(fixed), "%"),
    ]


def _tof_figures(base) -> list[Figure]:
    from plantfuse_station.acquisition.station import build_station

    out = []
    for rho in (0.0, 0.5):
        cfg = with_simulation(
            base,
            imperfections=Imperfections(
                depth=DepthImperfections(**{**DEPTH_OFF, "temporal_correlation": rho})
            ),
        )
        d = build_station(cfg).depth
        z = d._clean(0.0)["depth_mm"]
        frames = np.stack([d._frame(0.0)["depth"] for _ in range(20)])
        ok = np.isfinite(frames).all(0) & np.isfinite(z)
        gain = np.std((frames[0] - z)[ok]) / np.std((frames.mean(0) - z)[ok])
        out.append(
            Figure(
                f"tof_20_frame_averaging_gain_rho_{rho:g}_ratio_to_sqrt20",
                float(gain / np.sqrt(20)),
            )
        )
    return out


SMOKE_OMITS = ("truth_realism_snapshot_ideal_registration_epe_px_corrected",)


def run(quick: bool = False, smoke: bool = False) -> list[Figure]:
    base = load_station(CONFIG)
    figures: list[Figure] = []
    names = ["all"] if smoke else ["ideal", "mounting_errors", "all"] if quick else list(GROUPS)
    for name in names:
        figures += _gauge_figures(name, _station(base, GROUPS[name]))
    figures += _spectral_figures(base)
    figures += _tof_figures(base)
    from benchmarks.realism_pipeline import run as pipeline_rows

    rows, table = pipeline_rows(quick, smoke)
    figures += rows
    from benchmarks.realism_snapshot import run as snapshot_rows

    snap, snap_table = snapshot_rows(quick, smoke)
    figures += snap
    _print_table(table)
    _print_snapshot_table(snap_table)
    return figures


def _print_table(table: dict) -> None:
    scores = ("point_error_mm", "leaf_area_error_pct", "reflectance_rmse_pct")
    print(
        f"  {'imperfection':40s} "
        + " ".join(f"{s + ' u / c':>28s}" for s in scores)
        + "  correction"
    )
    for name, e in table.items():
        cells = " ".join(
            f"{e['uncorrected'][s]:>13.3f} / {e['corrected'][s]:<12.3f}" for s in scores
        )
        print(f"  {name:40s} {cells}  {e['correction']}", flush=True)


def _print_snapshot_table(table: dict) -> None:
    scores = (
        "registration_epe_px",
        "reflectance_rmse_lightfield_pct",
        "reflectance_rmse_flat_white_pct",
    )
    print(
        f"  {'snapshot imperfection':40s} "
        + " ".join(f"{s + ' u / c':>34s}" for s in scores)
        + "  correction"
    )
    nan = float("nan")
    for name, e in table.items():
        cells = " ".join(
            f"{e['uncorrected'].get(s, nan):>16.3f} / {e['corrected'].get(s, nan):<15.3f}"
            for s in scores
        )
        print(f"  {name:40s} {cells}  {e['correction']}", flush=True)
