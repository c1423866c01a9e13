"""Test helper: a pushbroom capture built straight from the simulation (no daemon), with its truth.

The depth frame is the average of ``capture.depth_frames`` ToF frames taken with the stage at the
scan start; the cube is rendered line by line while the simulated stage (``world.stage``, which
may carry a speed ripple) moves from the scan start to the scan end, each line at its own
mid-exposure time, and its recorded position is the stage position then (plus optional
measurement noise). The noise-free expected DN of every line (``SimLineCamera.render_line``) is
kept as the truth for the spectra. Product code never reads any of this truth.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from drivers.base import DepthFrame
from drivers.sim.devices import SimDepthSensor, SimLineCamera, sensor_dn
from drivers.sim.world import SimWorld
from plantfuse_station.config import load_station
from plantfuse_station.stages.pipeline import CaptureInputs, StationCalibration
from sim_truth import truth_calibration

CONFIGS = Path(__file__).resolve().parent / "configs"


@dataclass
class SimCapture:
    inputs: CaptureInputs
    world: SimWorld
    clean_depth: (
        dict  # world.depth_render(...) at the depth stage position (noise-free, truth masks)
    )
    expected_dn: np.ndarray  # (lines, pixels, bands) noise-free DN above dark
    dark_dn: float
    true_positions_mm: np.ndarray
    leaf_truth: list[dict]
    visible_fraction: dict[int, float] | None = None  # filled by leaf_visible_fraction


def build_capture(
    config,
    position_noise_mm: float = 0.0,
    depth_frames: int | None = None,
    seed: int = 1,
    plant_id: str | None = None,
) -> SimCapture:
    """``config``: a StationConfig, or a path (relative ones are in tests/configs). ``plant_id``:
    that generated plant in front of the station (``simulation.plants`` is set to ``per_id``)."""
    if isinstance(config, (str, Path)):
        path = Path(config)
        cfg = load_station(path if path.is_absolute() else CONFIGS / path)
    else:
        cfg = config
    if plant_id is not None:
        cfg = cfg.model_copy(
            update={"simulation": cfg.simulation.model_copy(update={"plants": "per_id"})}
        )
    world = SimWorld.from_config(cfg)
    if plant_id is not None:
        world.present_plant(plant_id)
    for lamp in world.lamps.values():
        lamp.on = True
    rng = np.random.default_rng(seed)
    plan = cfg.capture
    stage = world.stage
    assert stage is not None

    # depth first, with the plant still at the scan start
    t = stage.move_abs(0.0, plan.scan_start_mm) + 0.2
    sensor = SimDepthSensor("depth", cfg.devices.depth, world)
    n = depth_frames or plan.depth_frames
    frames = np.stack([sensor._frame(t + k / 30.0)["depth"] for k in range(n)])
    valid = np.isfinite(frames)
    total = np.where(valid, frames, 0.0).sum(0)
    count = valid.sum(0)
    depth = np.where(count >= max(1, n // 2), total / np.maximum(count, 1), np.nan).astype(
        np.float32
    )
    depth_position = stage.position(t)
    clean = world.depth_render(sensor.pose, sensor.intrinsics, t)

    # the scan: lines at their mid-exposure times while the stage moves
    cam = SimLineCamera("line_camera", cfg.devices.line_camera, world)
    t0 = t + 1.0
    arrival = stage.move_abs(t0, plan.scan_end_mm, plan.scan_speed_mm_s, ripple=True)
    period = 1.0 / cam.frame_rate_hz
    t_mid = t0 + np.arange(0, int((arrival - t0) / period)) * period + cam.integration_ms / 2000.0
    t_mid = t_mid[t_mid < arrival]
    expected, noisy, positions = [], [], []
    for tm in t_mid:
        e, p = cam.render_line(float(tm))
        expected.append(e.astype(np.float32))
        noisy.append(
            sensor_dn(e, cam._noise, cam.cfg.dark_dn, cam.cfg.read_noise_dn, cam.max_dn)[0]
        )
        positions.append(p)
    positions = np.asarray(positions)
    recorded = positions + (
        rng.normal(0.0, position_noise_mm, len(positions)) if position_noise_mm else 0.0
    )
    frame = DepthFrame(depth, sensor.intrinsics, int(t * 1e9), 1, frames_averaged=n)
    inputs = CaptureInputs(
        capture_id=f"sim-{cfg.station_id}",
        station=cfg,
        calibration=StationCalibration(truth_calibration(cfg).to_dict()),
        family="pushbroom",
        plant_id=plant_id or "sim-plant",
        depth=frame,
        depth_stage_position_mm=depth_position,
        cube=np.stack(noisy),
        wavelengths_nm=cam.wavelengths_nm,
        line_positions_mm=recorded,
        line_timestamps_ns=(t_mid * 1e9).astype(np.int64),
        line_indices=np.arange(len(t_mid)),
    )
    return SimCapture(
        inputs,
        world,
        clean,
        np.stack(expected),
        float(cam.cfg.dark_dn),
        positions,
        world.scene.leaf_truth(),
    )


@lru_cache(maxsize=4)
def cached_capture(config: str, position_noise_mm: float = 0.0) -> SimCapture:
    """One capture per config for the whole test session (rendering is the slow part)."""
    return build_capture(config, position_noise_mm)


# ------------------------------------------------------------------------------ truth per fused point
def true_depth_points(cap: SimCapture, grid_index: np.ndarray) -> np.ndarray:
    """The noise-free surface point (depth frame) behind each fused point's depth pixel."""
    r, c = grid_index.T
    z = cap.clean_depth["depth_mm"][r, c]
    return cap.inputs.depth.intrinsics.pixel_rays()[r, c] * z[:, None]


def true_uv(cap: SimCapture, grid_index: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(u, v, p*) at which the camera really imaged each pixel's true surface point."""
    cal = truth_calibration(cap.inputs.station)
    p_star, v, _ = cal.project(
        true_depth_points(cap, grid_index), cap.inputs.depth_stage_position_mm
    )
    return cal.u_from_positions(p_star, cap.true_positions_mm), v, p_star


def true_station_points(cap: SimCapture, grid_index: np.ndarray) -> np.ndarray:
    """True surface points in the station frame with the stage at the depth position."""
    r, c = grid_index.T
    return cap.clean_depth["point_platform"][r, c] - np.array(
        [0.0, cap.inputs.depth_stage_position_mm, 0.0]
    )


def truly_visible(cap: SimCapture, grid_index: np.ndarray) -> np.ndarray:
    """Whether the line camera really saw each pixel's true surface point (ray from the point to
    the camera centre at its imaging time, cast in the sim's own scene)."""
    _, _, p_star = true_uv(cap, grid_index)
    r, c = grid_index.T
    q = cap.clean_depth["point_platform"][r, c]
    centre = cap.world.truth.line_camera_pose.translation
    cam_platform = centre[None, :] + p_star[:, None] * np.array([0.0, 1.0, 0.0])
    d = cam_platform - q
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return ~cap.world.raycaster.occluded(q, d * 10.0, cam_platform)  # start 0.5 mm off the surface


def expected_spectra(cap: SimCapture, grid_index: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Noise-free DN (dark included) at each pixel's true (u, v), and where that is inside the scan."""
    from processing.fusion import sample_cube

    u, v, _ = true_uv(cap, grid_index)
    lines, pixels, _ = cap.expected_dn.shape
    ok = (
        np.isfinite(u) & np.isfinite(v) & (v >= 0) & (v <= pixels - 1) & (u >= 0) & (u <= lines - 1)
    )
    out = np.full((len(u), cap.expected_dn.shape[2]), np.nan, np.float32)
    out[ok] = sample_cube(cap.expected_dn, u[ok], v[ok]) + cap.dark_dn
    return out, ok


def leaf_visible_fraction(cap: SimCapture) -> dict[int, float]:
    """Per leaf: depth pixels on it in the full scene / with the leaf alone in the scene (the
    part of the leaf that other leaves or the stem hide from the depth sensor cannot be measured)."""
    from drivers.sim.scene import Scene

    if cap.visible_fraction is not None:
        return cap.visible_fraction
    world, full = cap.world, cap.world.scene
    truth = world.truth
    t = cap.inputs.depth.timestamp_ns / 1e9
    seen = cap.clean_depth["leaf_id"]
    out = {}
    try:
        for leaf in full.leaves():
            alone = Scene()
            alone.add(leaf)
            world.set_scene(alone)
            ids = world.depth_render(truth.depth_pose, truth.depth_intrinsics, t)["leaf_id"]
            out[leaf.leaf_id] = float(
                (seen == leaf.leaf_id).sum() / max(1, (ids == leaf.leaf_id).sum())
            )
    finally:
        world.set_scene(full)
    cap.visible_fraction = out
    return out
