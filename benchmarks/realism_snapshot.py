"""The realism ablation's snapshot rows (issue 15): registration end-point error per imperfection
group of the snapshot station (configs/snapshot.sim.yaml, full size), uncorrected and corrected.

Each group turns on its imperfections alone (``all``: every one of them), everything else off
(mounting errors too, except in ``mounting_errors`` and ``all``). The station images its plant
from :data:`VIEWS` holder angles (the RGB-D frame averaged over ``depth_frames`` frames, one
snapshot cube, driven straight on the simulated devices); each RGB-D plant pixel is then mapped
into the snapshot image two ways:

* ``uncorrected`` (processing as before issue 15): the nominal pinhole intrinsics of both cameras
  (the station file's, lens ignored) and the surveyed mounting (:func:`geometry_from_config`: the
  station file's nominal poses);
* ``corrected``: the RGB-D pixel undistorted with the intrinsics the sensor reports (its factory
  calibration), the snapshot camera's intrinsics from ``plantfuse calibrate intrinsics``'s
  procedure (16 target views, :func:`calibration.intrinsics.calibrate_intrinsics`) and the
  registration camera model from ``plantfuse calibrate registration``'s procedure
  (:func:`~plantfuse_station.commands.calibrate_registration.fit_camera_model` on the capture's
  views, undistorted as the registration stage does). The fit sees only :data:`VIEWS` views (the
  command saves a fit of 8 or more) and is scored on the same views: in-sample.

Score (``truth_``, a ceiling of what a real station could know): the mean distance (snapshot px)
between where a mode puts an RGB-D plant pixel and where the true surface that pixel sees lies in
the true snapshot image (:func:`benchmarks.endtoend_score._end_point_errors`, the end-to-end
benchmark's scorer; plant pixels chosen as it does, :func:`~benchmarks.endtoend_score._pixel_truth`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "configs" / "snapshot.sim.yaml"
VIEWS = (0.0, 90.0, 180.0, 270.0)
MAX_PIXELS = 4000  # plant pixels scored per view (a fixed random subset)

DEPTH_OFF = dict(
    temporal_correlation=0.0,
    amplitude_noise=False,
    wiggle_mm=0.0,
    multipath_gain=0.0,
    flying_pixel_probability=0.0,
    disparity_subpixel=0.0,
    edge_hole_probability=0.0,
)
LAMPS_OFF = dict(warmup_fraction=0.0, drift_fraction=0.0, flicker_depth=0.0, ageing_per_100h=0.0)
NO_MOUNTING = {
    "position_mm": 0.0,
    "rotation_deg": 0.0,
    "focal_fraction": 0.0,
    "principal_point_px": 0.0,
    "lamp_position_mm": 0.0,
}


@dataclass(frozen=True)
class SnapRow:
    name: str
    lens: bool = False  # the snapshot camera's and the RGB-D colour lens's distortion
    depth: dict[str, Any] = field(default_factory=dict)  # on top of DEPTH_OFF
    mounting: bool = False  # the sim's default mounting errors (else none)
    lamps: dict[str, Any] = field(default_factory=dict)  # on top of LAMPS_OFF
    correction: str = "-"


DEFAULT_LAMPS = dict(
    warmup_fraction=0.25,
    warmup_tau_s=0.4,
    drift_fraction=0.02,
    drift_tau_s=150.0,
    flicker_depth=0.03,
    mains_hz=50.0,
    ageing_per_100h=0.005,
)
CORRECTED = "calibrated intrinsics + registration camera model"
SNAP_ROWS = [
    SnapRow("ideal"),
    SnapRow("lens_snapshot_rgbd", lens=True, correction=CORRECTED),
    SnapRow(
        "rgbd_disparity_noise_edge_holes",
        depth=dict(disparity_subpixel=1 / 16, edge_hole_probability=0.6),
        correction=CORRECTED,
    ),
    SnapRow("mounting_errors", mounting=True, correction=CORRECTED),
    SnapRow("lamps", lamps=DEFAULT_LAMPS, correction=CORRECTED),
    SnapRow(
        "all",
        lens=True,
        depth=dict(disparity_subpixel=1 / 16, edge_hole_probability=0.6),
        mounting=True,
        lamps=DEFAULT_LAMPS,
        correction=CORRECTED,
    ),
]


def snapshot_station(row: SnapRow):
    """configs/snapshot.sim.yaml with ``row``'s imperfections only (``ideal``: ``simulation.ideal``)."""
    from plantfuse_station.config import load_yaml, parse_station

    d = load_yaml(CONFIG)
    sim = d["simulation"]
    if row.name == "ideal":
        sim["ideal"] = True
        sim.pop("imperfections", None)
    else:
        sim["imperfections"] = {
            "depth": {**DEPTH_OFF, **row.depth},
            "lamps": {**LAMPS_OFF, **row.lamps},
            "lens": {"depth": row.lens, "snapshot": row.lens, "line_camera": False},
        }
        if not row.mounting:
            sim["mounting_error"] = NO_MOUNTING
    return parse_station(d, str(CONFIG))


@dataclass
class Capture:
    world: Any  # SimWorld, the plant presented
    views: list  # SnapshotView per angle, as the devices report them


def capture(cfg, angles=VIEWS) -> Capture:
    """The plant from ``angles``: the RGB-D frames averaged as the capture sequence does
    (valid pixels of at least half the frames), one snapshot cube per view, lamps on."""
    from drivers.base import DepthFrame, SnapshotFrame
    from drivers.sim.devices import SimDepthSensor, SimSnapshotCamera
    from drivers.sim.world import SimWorld
    from plantfuse_station.stages.pipeline import SnapshotView

    world = SimWorld.from_config(cfg)
    depth = SimDepthSensor("depth", cfg.devices.depth, world)
    cam = SimSnapshotCamera("snapshot_camera", cfg.devices.snapshot_camera, world)
    n = cfg.capture.depth_frames
    t = 0.0
    for lamp in world.lamps.values():
        lamp.switch(True, t)
    t += 5.0  # the station's warm-up wait
    views = []
    for angle in angles:
        assert world.rotation is not None
        t = world.rotation.move_abs(t, float(angle)) + 0.2
        frames = [depth._frame(t + k / 30.0) for k in range(n)]
        z = np.stack([f["depth"] for f in frames])
        ok = np.isfinite(z)
        count = ok.sum(0)
        avg = np.where(
            count >= max(1, n // 2), np.where(ok, z, 0).sum(0) / np.maximum(count, 1), np.nan
        )
        t += n / 30.0
        integration = float(cfg.devices.snapshot_camera.integration_ms)
        cube = cam._shoot(t + integration / 2000.0, integration)
        t += integration / 1000.0 + 0.1
        views.append(
            SnapshotView(
                float(angle),
                DepthFrame(avg.astype(np.float32), depth.intrinsics, 0, color=frames[0]["color"]),
                SnapshotFrame(cube, cam.wavelengths_nm, cam.intrinsics, 0, integration),
            )
        )
    return Capture(world, views)


def calibrated_snapshot_intrinsics(cfg):
    """The snapshot camera's intrinsics as ``plantfuse calibrate intrinsics`` measures them."""
    from calibration.intrinsics import TargetSpec, calibrate_intrinsics
    from plantfuse_station.acquisition.station import (
        build_station,
        run_on_station_clock,
        simulated_target_holder,
    )
    from plantfuse_station.acquisition.target_capture import capture_target_views

    station = build_station(cfg)
    holder = simulated_target_holder(station, "snapshot", cfg.calibration.target_views)

    async def go():
        async with station.connected():
            return await capture_target_views(station, holder, "snapshot")

    images, reported = run_on_station_clock(cfg, go())
    target = TargetSpec(tuple(cfg.calibration.target_squares), cfg.calibration.target_square_mm)  # type: ignore[arg-type]
    return calibrate_intrinsics(images, target, reported.undistorted()).intrinsics


def corrected_model(cfg, views):
    """(snapshot intrinsics, camera model) of the corrected processing."""
    from plantfuse_station.commands.calibrate_registration import fit_camera_model
    from plantfuse_station.stages.registration import undistort_views

    intr = calibrated_snapshot_intrinsics(cfg)
    pinhole, _ = undistort_views(views, {"snapshot": intr})
    model, report = fit_camera_model(pinhole)
    if model is None:
        raise RuntimeError(f"{cfg.station_id}: registration camera model: {report['reason']}")
    return intr, model


def map_uncorrected(cfg, rows: np.ndarray, cols: np.ndarray, depth_mm: np.ndarray) -> np.ndarray:
    """(N, 2) snapshot (col, row) of RGB-D pixels through the nominal pinholes and the surveyed mounting."""
    from plantfuse_station.geometry import geometry_from_config

    geo = geometry_from_config(cfg)
    intr_d = cfg.devices.depth.intrinsics.to_intrinsics().undistorted()
    intr_s = cfg.devices.snapshot_camera.intrinsics.to_intrinsics().undistorted()
    x = intr_d.rays_at(cols.astype(float), rows.astype(float)) * depth_mm[:, None]
    p = geo.spectral_pose().inverse().apply(geo.depth_pose().apply(x))
    return intr_s.project(p)


def map_corrected(
    rgbd_intrinsics,
    snapshot_intrinsics,
    model,
    rows: np.ndarray,
    cols: np.ndarray,
    depth_mm: np.ndarray,
) -> np.ndarray:
    """(N, 2) raw snapshot (col, row) of raw RGB-D pixels: undistorted with the sensor's reported
    intrinsics, through the camera model's pose, distorted with the calibrated snapshot lens."""
    from drivers.geometry import Pose

    x = rgbd_intrinsics.rays_at(cols.astype(float), rows.astype(float)) * depth_mm[:, None]
    k = model.snapshot_intrinsics
    cam = k.with_distortion(snapshot_intrinsics.distortion)
    return cam.project(Pose.from_rotvec(model.rvec, model.tvec_mm).apply(x))


def plant_pixels(
    world, view, angle_deg: float, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """(rows, cols) of up to :data:`MAX_PIXELS` RGB-D pixels on a leaf, measured depth within 3 mm of
    the true hit's (the end-to-end scorer's choice of plant pixels)."""
    from benchmarks.endtoend_score import _holder, _pixel_truth

    z = view.rgbd.depth_mm
    rows, cols = np.nonzero(np.isfinite(z))
    rot, off = _holder(world, angle_deg)
    leaf, z_true = _pixel_truth(world, rot, off, rows, cols)
    keep = (leaf >= 0) & (np.abs(z[rows, cols] - z_true) < 3.0)
    rows, cols = rows[keep], cols[keep]
    if len(rows) > MAX_PIXELS:
        pick = np.sort(rng.choice(len(rows), MAX_PIXELS, replace=False))
        rows, cols = rows[pick], cols[pick]
    return rows, cols


def score_row(cfg, cap: Capture, snapshot_intrinsics, model) -> dict[str, float]:
    """``truth_`` mean end-point errors (px) of both modes over the capture's views."""
    from benchmarks.endtoend_score import _end_point_errors, _holder

    rng = np.random.default_rng(0)
    errs: dict[str, list[float]] = {"uncorrected": [], "corrected": []}
    for view in cap.views:
        rows, cols = plant_pixels(cap.world, view, view.angle_deg, rng)
        z = view.rgbd.depth_mm[rows, cols].astype(float)
        rot, off = _holder(cap.world, view.angle_deg)
        for mode, uv in (
            ("uncorrected", map_uncorrected(cfg, rows, cols, z)),
            (
                "corrected",
                map_corrected(view.rgbd.intrinsics, snapshot_intrinsics, model, rows, cols, z),
            ),
        ):
            errs[mode] += _end_point_errors(cap.world, rot, off, rows, cols, uv)
    return {mode: epe_summary(e) for mode, e in errs.items()}


def epe_summary(errors: list[float]) -> float:
    """Mean end-point error (px); NaN when nothing was scored."""
    e = np.asarray(errors, float)
    e = e[np.isfinite(e)]
    return float(e.mean()) if e.size else float("nan")


def row_figures(name: str, entry: dict[str, Any]) -> list:
    """``truth_realism_snapshot_<name>_<score>_<mode>`` of one table entry ({mode: {score: value}})."""
    from benchmarks.common import Figure

    out = []
    for mode in ("uncorrected", "corrected"):
        for score, value in entry.get(mode, {}).items():
            unit = "px" if score.endswith("_px") else "%"
            out.append(Figure(f"truth_realism_snapshot_{name}_{score}_{mode}", float(value), unit))
    return out


def run(quick: bool = False, smoke: bool = False) -> tuple[list, dict[str, Any]]:
    """(figures, table): :func:`row_figures` of every row; the registration EPE for every group,
    the light-field rows (:mod:`benchmarks.realism_lightfield`) for its groups (``smoke``: the
    "all" row only)."""
    import json
    import time

    from benchmarks import realism_lightfield

    names = ("all",) if smoke else ("ideal", "all") if quick else None
    rows = [r for r in SNAP_ROWS if r.name in names] if names else SNAP_ROWS
    figures: list = []
    table: dict[str, Any] = {}
    for row in rows:
        t0 = time.perf_counter()
        cfg = snapshot_station(row)
        cap = capture(cfg)
        intr, model = corrected_model(cfg, cap.views)
        epe = score_row(cfg, cap, intr, model)
        entry: dict[str, Any] = {
            "correction": row.correction,
            **{m: {"registration_epe_px": v} for m, v in epe.items()},
        }
        if row.name in realism_lightfield.LIGHTFIELD_ROWS:
            for mode, scores in realism_lightfield.score_row(cfg, cap, intr, model).items():
                entry[mode].update(scores)
        table[row.name] = entry
        figures += row_figures(row.name, entry)
        print(
            f"  snapshot {row.name}: {json.dumps(entry)} ({time.perf_counter() - t0:.0f} s)",
            flush=True,
        )
    return figures, table
