"""The realism ablation's end-to-end rows (issue 15): for each imperfection alone (and all of them),
a small pushbroom station (configs/pushbroom.sim.yaml's geometry, a 160-px line camera of 401 1-nm bands (500-900 nm: smile needs the line lamp's lines resolved), a
0.75-scale ToF) scans its plant twice -- as processing did before issue 15 (``uncorrected``) and
with the issue's corrections (``corrected``) -- and the products are scored against the sim's truth.

The capture is driven straight on the simulated devices (the same renders the daemon's capture
records, without the daemon, to keep 26 captures within minutes). What each row's two runs differ
in is what the row's correction changes:

* processing: the capture's own dark lines (else a per-band dark measured once, the reference
  model's form), the white reference's flat field, the spectral calibration (smile, keystone, bad
  pixels);
* acquisition: the lamps' warm-up wait (0 s uncorrected, 450 s -- three time constants of the
  slow drift -- corrected; the other rows wait the station's 5 s), an
  integration of whole flicker periods (12 -> 10 ms), the approach to the scan start from below
  (the previous capture's return arrived from above);
* lamp ageing (1000 h since the reference): the signal rescaled by the white reference's lamp
  output change -- what ``calibrate white`` reports; processing does not apply it by itself.

Scores (labelled ``truth_``: computed with the sim's truth, and with the *true* pushbroom
calibration, so geometry calibration errors are not in them -- that is the gauge part of the table):

* ``point_error_mm``: median distance of the fused plant points to the true surface point behind
  their depth pixel;
* ``leaf_area_error_pct``: the traits stage's plant leaf area against the true leaf area (the same
  occlusion in every row: compare rows, not the number itself);
* ``reflectance_rmse_pct``: white-referenced reflectance of the fused plant spectra (signal per ms
  over an ideal white panel's at the same pixel) against the same of the noise-free ideal image
  (no sensor, steady lamps) at the same cube coordinates, RMSE in reflectance percentage points.
  The light-field-corrected reflectance and the registration EPE are the snapshot station's rows
  (:mod:`benchmarks.realism_snapshot`, :mod:`benchmarks.realism_lightfield`).
"""

from __future__ import annotations

import dataclasses
import json
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.common import Figure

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
    warmup_k=0.0,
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
LAMPS_ON = dict(
    warmup_fraction=0.25,
    warmup_tau_s=0.4,
    drift_fraction=0.02,
    drift_tau_s=150.0,
    flicker_depth=0.03,
    mains_hz=50.0,
    ageing_per_100h=0.005,
)
STAGE_ON = dict(backlash_mm=0.03, encoder_mm=0.005)


@dataclass(frozen=True)
class Row:
    name: str
    line: dict[str, Any] = field(default_factory=dict)  # on top of LINE_OFF
    depth: dict[str, Any] = field(default_factory=dict)  # on top of DEPTH_OFF
    lamps: dict[str, Any] = field(default_factory=dict)
    stage: dict[str, Any] = field(default_factory=dict)
    correction: str = "none in processing"


ROWS = [
    Row("ideal", correction="-"),
    Row(
        "smile_keystone",
        line=dict(smile_nm=1.5, keystone_px=0.5),
        correction="spectral calibration",
    ),
    Row(
        "gain_prnu_dead",
        line=dict(prnu=0.01, dead_pixel_fraction=2e-3),
        correction="white reference flat field",
    ),
    Row(
        "dark_dsnu_current_hot",
        line=dict(dsnu_dn=1.5, dark_current_dn_per_ms=0.2, hot_pixel_fraction=2e-3, warmup_k=4.0),
        correction="the capture's dark lines",
    ),
    Row(
        "lamp_warmup",
        lamps=dict(warmup_fraction=0.25, drift_fraction=0.02),
        correction="warm-up wait 450 s (3 drift time constants; uncorrected: none)",
    ),
    Row(
        "lamp_flicker",
        lamps=dict(flicker_depth=0.03),
        correction="integration of whole flicker periods",
    ),
    Row(
        "lamp_ageing_1000h",
        lamps=dict(ageing_per_100h=0.005, hours=1000.0),
        correction="rescale by the white reference's lamp output change",
    ),
    Row(
        "stage_backlash",
        stage=dict(backlash_mm=0.03),
        correction="approach the scan start from below",
    ),
    Row("stage_encoder", stage=dict(encoder_mm=0.005)),
    Row("tof_distance_error", depth=dict(wiggle_mm=1.0)),
    Row("tof_multipath", depth=dict(multipath_gain=0.2)),
    Row(
        "tof_noise_correlated_amplitude_flying",
        depth=dict(temporal_correlation=0.5, amplitude_noise=True, flying_pixel_probability=0.5),
    ),
    Row(
        "all",
        line=dict(
            smile_nm=1.5,
            keystone_px=0.5,
            prnu=0.01,
            dsnu_dn=1.5,
            dark_current_dn_per_ms=0.2,
            hot_pixel_fraction=2e-5,
            dead_pixel_fraction=2e-5,
            warmup_k=4.0,
        ),
        depth=dict(
            temporal_correlation=0.5,
            amplitude_noise=True,
            wiggle_mm=1.0,
            multipath_gain=0.2,
            flying_pixel_probability=0.5,
        ),
        lamps=dict(LAMPS_ON, hours=1000.0),
        stage=STAGE_ON,
        correction="all of the above",
    ),
]


def small_station(row: Row | None):
    """configs/pushbroom.sim.yaml reduced (the tests' fusion_small scaling) with ``row``'s imperfections
    (None: ``simulation.ideal``)."""
    from plantfuse_station.config import load_yaml, parse_station

    d = load_yaml(CONFIG)
    lc = d["devices"]["line_camera"]
    scale = 160 / lc["pixels"]
    lc.update(
        pixels=160,
        bands={"start_nm": 500.0, "stop_nm": 900.0, "count": 401},
        frame_rate_hz=40.0,
        optics={
            "focal_length_px": lc["optics"]["focal_length_px"] * scale,
            "principal_point_px": (lc["optics"]["principal_point_px"] + 0.5) * scale - 0.5,
        },
    )
    d["devices"]["depth"]["intrinsics"] = {
        "width": 384,
        "height": 318,
        "fx": 273.9,
        "fy": 273.75,
        "cx": 192.6,
        "cy": 157.0,
    }
    d["capture"].update(scan_speed_mm_s=42.0, depth_frames=10)
    sim = d["simulation"]
    sim["mounting_error"] = {
        "position_mm": 0.0,
        "rotation_deg": 0.0,
        "focal_fraction": 0.0,
        "principal_point_px": 0.0,
        "lamp_position_mm": 0.0,
    }
    if row is None:
        sim["ideal"] = True
        sim.pop("imperfections", None)
    else:
        sim["imperfections"] = {
            "line_camera": {**LINE_OFF, **row.line},
            "depth": {**DEPTH_OFF, **row.depth},
            "lamps": row.lamps,
            "stage": row.stage,
        }
    return parse_station(d, str(CONFIG))


def true_calibration(cfg):
    from calibration.model import PushbroomCalibration
    from drivers.sim.truth import station_truth

    lc = cfg.devices.line_camera
    truth = station_truth(cfg)
    cam, depth, optics = truth.line_camera_pose, truth.depth_pose, truth.line_camera_optics
    return PushbroomCalibration(
        cfg.station_id,
        optics.focal_length_px,
        optics.principal_point_px,
        cfg.capture.scan_speed_mm_s / lc.frame_rate_hz,
        cam.inverse().compose(depth),
        cam.rotation.T @ np.array([0.0, -1.0, 0.0]),
        lc.pixels,
        camera_pose_station=cam,
        depth_pose_station=depth,
        depth_intrinsics=truth.depth_intrinsics,
        model="truth",
        source="sim truth",
    )


def _white_frames(cfg, hours: float | None = None) -> tuple[np.ndarray, np.ndarray, float]:
    """(white, dark, integration_ms) of the sim's PTFE panel through ``cfg``'s camera, 64 lines each,
    lamps warmed up; ``hours``: the lamps' hours instead of the configured ones."""
    from drivers.sim.configure import with_scene
    from drivers.sim.devices import SimLineCamera
    from drivers.sim.world import SimWorld

    world = SimWorld.from_config(with_scene(cfg, "white_panel"))
    if hours is not None:
        for lamp in world.lamps.values():
            lamp.behaviour = type(lamp.behaviour)(**{**lamp.behaviour.__dict__, "hours": hours})
    world.stage.move_abs(0.0, 120.0)
    cam = SimLineCamera("line_camera", cfg.devices.line_camera, world)
    for lamp in world.lamps.values():
        lamp.on = True
    white = np.mean([cam._produce(5.0 + k / 40.0)[0] for k in range(64)], 0)
    for lamp in world.lamps.values():
        lamp.on = False
    dark = np.mean([cam._produce(8.0 + k / 40.0)[0] for k in range(64)], 0)
    return white, dark, cam.integration_ms


def _ideal_white_rate(cfg) -> np.ndarray:
    """(pixels, bands) noise-free signal per ms of the panel through an ideal sensor, steady lamps."""
    from drivers.sim.configure import with_scene, with_simulation
    from drivers.sim.devices import SimLineCamera
    from drivers.sim.world import SimWorld

    ideal = with_simulation(with_scene(cfg, "white_panel"), ideal=True)
    world = SimWorld.from_config(ideal)
    world.stage.move_abs(0.0, 120.0)
    cam = SimLineCamera("line_camera", ideal.devices.line_camera, world)
    for lamp in world.lamps.values():
        lamp.on = True
    return cam.render_line(5.0)[0] / cam.integration_ms


def _spectral_calibration(cfg, cam):
    """The spectral calibration of ``cam``'s spectrograph from its calibration sources (noise-free
    frames through its optics; ``plantfuse calibrate spectral`` records them)."""
    from drivers.sim.imperfections import source_image
    from plantfuse_station.commands.calibrate_spectral import measure

    wl = cam.wavelengths_nm
    s = cam.sensor
    dark = s.dark_dn(cam.cfg.dark_dn, cam.integration_ms, 0.0)
    frames = {
        n: s.response(s.optics(source_image(n, cam.pixels, wl, 0.5 * cam.max_dn))) + dark
        for n in ("hg_ar", "comb", "flat")
    }
    return measure({**frames, "dark": dark}, cfg.station_id, wl, "bench_realism")


@dataclass
class Scan:
    inputs: Any  # CaptureInputs
    clean: dict  # the depth sensor's noise-free render at the depth time (truth masks)
    truth_cube: (
        np.ndarray
    )  # (lines, pixels, bands) ideal image, no sensor, steady lamps (DN at the integration)
    integration_ms: float
    cam: Any
    world: Any


def scan(cfg, corrected: bool, row: Row) -> Scan:
    """One capture of the station's plant (see module docstring), as the daemon's sequence takes it."""
    from drivers.base import DepthFrame
    from drivers.sim.devices import SimDepthSensor, SimLineCamera, sensor_dn
    from drivers.sim.world import SimWorld
    from plantfuse_station.stages.contracts import StationCalibration
    from plantfuse_station.stages.pipeline import CaptureInputs

    world = SimWorld.from_config(cfg)
    stage = world.stage
    plan = cfg.capture
    cam = SimLineCamera("line_camera", cfg.devices.line_camera, world)
    if row.name in ("lamp_flicker", "all") and corrected:
        cam.integration_ms = 10.0  # whole periods of the 100 Hz flicker
    depth_sensor = SimDepthSensor("depth", cfg.devices.depth, world)
    run = (
        plan.scan_speed_mm_s**2 / (2 * cfg.devices.stage.accel_mm_s2) + plan.scan_speed_mm_s * 0.05
    )
    pre = plan.scan_start_mm - run
    # the previous capture's return left the stage at the scan start, arriving from above
    t = stage.move_abs(0.0, pre + 5.0)
    t = stage.move_abs(t, pre)
    if corrected:  # the sequence's approach from below (acquisition/sequence.py)
        t = stage.move_abs(t, pre - 1.0)
        t = stage.move_abs(t, pre)
    for lamp in world.lamps.values():
        lamp.switch(True, t)
    # the station's warm-up wait (5 s) waits out the filament; the correction for the slow drift is
    # to wait three of its time constants (or keep the lamps on between captures)
    warmup = 5.0
    if row.name in ("lamp_warmup", "all"):
        warmup = 3 * float(row.lamps.get("drift_tau_s", 150.0)) if corrected else 0.0
    t += warmup
    frames = np.stack(
        [depth_sensor._frame(t + k / 30.0)["depth"] for k in range(plan.depth_frames)]
    )
    valid = np.isfinite(frames)
    count = valid.sum(0)
    depth = np.where(
        count >= max(1, plan.depth_frames // 2),
        np.where(valid, frames, 0).sum(0) / np.maximum(count, 1),
        np.nan,
    ).astype(np.float32)
    clean = world.depth_render(depth_sensor.pose, depth_sensor.intrinsics, t)
    depth_position = stage.reported(t)
    t0 = t + plan.depth_frames / 30.0 + 0.1
    arrival = stage.move_abs(t0, plan.scan_end_mm + run, plan.scan_speed_mm_s)
    period = 1.0 / cam.frame_rate_hz
    t_mid = t0 + np.arange(int((arrival - t0) / period)) * period + cam.integration_ms / 2000.0
    lamp0 = next(iter(world.lamps.values()))
    half = cam.integration_ms / 2000.0
    lines, truth, positions = [], [], []
    for tm in t_mid:
        x = stage.carriage(tm)
        if not plan.scan_start_mm - 2 <= x <= plan.scan_end_mm + 2:
            continue
        ideal, _ = cam.render_line(float(tm))
        truth.append(ideal / max(lamp0.output(tm - half, tm + half), 1e-9))
        noisy = cam.sensor.response(cam.sensor.optics(ideal))
        lines.append(
            sensor_dn(noisy, cam._noise, cam.dark_level(tm), cam.cfg.read_noise_dn, cam.max_dn)[0]
        )
        positions.append(stage.reported(tm))
    t_end = t_mid[-1] + 1.0
    for lamp in world.lamps.values():
        lamp.switch(False, t_end)
    dark = np.mean([cam._produce(t_end + 0.3 + k * period)[0] for k in range(32)], 0).astype(
        np.float32
    )
    inputs = CaptureInputs(
        capture_id=f"realism-{row.name}",
        station=cfg,
        calibration=StationCalibration(true_calibration(cfg).to_dict(), "sim truth"),
        family="pushbroom",
        plant_id="realism",
        depth=DepthFrame(
            depth, depth_sensor.intrinsics, int(t * 1e9), 1, frames_averaged=plan.depth_frames
        ),
        depth_stage_position_mm=depth_position,
        cube=np.stack(lines),
        wavelengths_nm=cam.wavelengths_nm,
        line_positions_mm=np.asarray(positions),
        line_indices=np.arange(len(lines)),
    )
    if corrected:
        inputs.dark_frame, inputs.dark_lines = dark, 32
    return Scan(inputs, clean, np.stack(truth).astype(np.float32), cam.integration_ms, cam, world)


def process_and_score(
    cfg, row: Row, corrected: bool, work: Path, white_rate_ideal: np.ndarray
) -> dict[str, float]:
    from calibration.white import measure_white
    from plantfuse_station.stages.pipeline import run_pipeline
    from processing.fusion import sample_cube

    s = scan(cfg, corrected, row)
    inputs = s.inputs
    extra: dict[str, Any] = {
        "export_cube": False,
        "spectral_calibration": work / "none.json",
        "white_reference": work / "none.npz",
    }
    rescale = 1.0
    if corrected:
        from calibration.provenance import make_provenance
        from calibration.white import WhiteReference

        spectral = _spectral_calibration(cfg, s.cam)
        extra["spectral_calibration"] = Path(spectral.save(work / f"{row.name}.spectral.json"))
        white, wdark, t_w = _white_frames(cfg)
        rate, gain, dead, _ = measure_white(white, wdark, t_w)
        ref = WhiteReference(
            cfg.station_id, rate, gain, dead, t_w, 0.99, make_provenance("bench", "{}", "bench")
        )
        extra["white_reference"] = Path(ref.save(work / f"{row.name}.white.npz"))
        if row.lamps.get("hours"):
            then, then_dark, _ = _white_frames(cfg, hours=0.0)
            rescale = float(np.median((white - wdark) / np.maximum(then - then_dark, 1e-6)))
    inputs.options = dataclasses.replace(inputs.options, **extra)
    products = run_pipeline(
        inputs, work / f"{row.name}-{'c' if corrected else 'u'}", ["fusion", "traits"]
    )
    if products.errors:
        raise RuntimeError(f"{row.name}: {products.errors}")
    clouds = products.data.clouds
    assert clouds, f"{row.name}: fusion gave no cloud"
    cloud = clouds[0]
    r, c = cloud.grid_index.T
    plant = s.clean["plant_mask"][r, c]
    true_pts = s.clean["point_platform"][r, c] - np.array(
        [0.0, s.world.stage.carriage(inputs.depth.timestamp_ns / 1e9), 0.0]
    )
    err = np.linalg.norm(cloud.points_mm - true_pts, axis=1)[plant]
    # white-referenced reflectance of the fused spectra and of the ideal image at the same (u, v)
    signal = np.asarray(cloud.spectra, float)
    if not cloud.dark_frame_subtracted:  # the old processing: a per-band dark measured once
        signal = signal - np.median(
            s.cam.sensor.dark_dn(s.cam.cfg.dark_dn, s.integration_ms, 0.0), axis=0
        )
    u, v = cloud.attributes["u"].astype(float), cloud.attributes["v"].astype(float)
    vi = np.clip(np.rint(v).astype(int), 0, white_rate_ideal.shape[0] - 1)
    est = signal / s.integration_ms / rescale / white_rate_ideal[vi]
    want = sample_cube(s.truth_cube, u, v).astype(float) / s.integration_ms / white_rate_ideal[vi]
    rmse = float(100 * np.sqrt(np.nanmean((est[plant] - want[plant]) ** 2)))
    true_area = sum(leaf["area_cm2"] for leaf in s.world.scene.leaf_truth())
    area = float(products.metrics.get("plant_area_cm2", 0.0))
    return {
        "point_error_mm": float(np.median(err)),
        "leaf_area_error_pct": 100 * abs(area / true_area - 1),
        "reflectance_rmse_pct": rmse,
    }


def run(quick: bool = False, smoke: bool = False) -> tuple[list[Figure], dict[str, Any]]:
    """(figures, table): ``truth_realism_<row>_<score>_<uncorrected|corrected>`` and the table rows
    (``smoke``: "ideal" and "all" only)."""
    names = ("ideal", "all") if smoke else ("ideal", "gain_prnu_dead", "all") if quick else None
    rows = [r for r in ROWS if r.name in names] if names else ROWS
    white_rate = _ideal_white_rate(small_station(None))
    figures: list[Figure] = []
    table: dict[str, Any] = {}
    with tempfile.TemporaryDirectory(prefix="realism-") as tmp:
        for row in rows:
            cfg = small_station(None if row.name == "ideal" else row)
            entry: dict[str, Any] = {"correction": row.correction}
            for corrected in (False, True):
                tag = "corrected" if corrected else "uncorrected"
                scores = process_and_score(cfg, row, corrected, Path(tmp), white_rate)
                entry[tag] = scores
                for k, val in scores.items():
                    unit = "mm" if k.endswith("_mm") else "%"
                    figures.append(Figure(f"truth_realism_{row.name}_{k}_{tag}", val, unit))
            table[row.name] = entry
            print(f"  {row.name}: {json.dumps(entry)}", flush=True)
    return figures, table
