"""A gauge capture on the simulated station without the daemon: stage, line camera and ToF
sensor of :mod:`drivers.sim` driven directly on the simulation's own time.

Physically the same sequence as a capture (depth first with the stage still at the scan start,
then the scan at the configured speed with the camera free-running, every line stamped with the
stage position at mid-exposure), but synchronous and without recording, so calibration tests and
benchmarks run in seconds. The daemon's :func:`plantfuse_station.acquisition.capture.capture_once` is the
path a real station takes; this one exists for simulated stations and tests.

It reads only what a capture would record (lines, measured positions, depth frames); the
simulated devices use their configured truth to render, as they must.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from drivers.base import DepthFrame

from .devices import SimDepthSensor, SimLineCamera, sensor_dn
from .settings import SimulatedStation
from .world import SimWorld


@dataclass
class GaugeScan:
    """What a gauge capture records: the averaged depth frame taken before the scan (and the
    stage position then), the cube and every line's measured position, time and index."""

    depth: DepthFrame
    depth_stage_position_mm: float
    cube: np.ndarray  # (lines, pixels, bands) DN
    wavelengths_nm: np.ndarray
    line_positions_mm: np.ndarray
    line_timestamps_ns: np.ndarray
    line_indices: np.ndarray


def _heads_of(cfg: SimulatedStation) -> list[tuple[str | None, object]]:
    """(head name, head config) of each pushbroom head; (None, the station) for a one-head file."""
    heads = getattr(cfg.devices, "heads", None)
    if not heads:
        return [(None, cfg.devices)]
    return [(h.name, h) for h in heads]


def simulate_gauge_capture(
    cfg: SimulatedStation,
    depth_frames: int | None = None,
    cube_out: np.ndarray | None = None,
    seed: int | None = None,
) -> GaugeScan:
    """Scan the scene of ``cfg`` (normally ``simulation.scene: gauge``) and take the averaged
    depth frame before it. ``cube_out`` may be a preallocated (e.g. memmap) array of at least
    the scan's lines; the returned cube is a view of it. On a several-head station this is the
    primary head's part of :func:`simulate_gauge_capture_heads`."""
    heads = _heads_of(cfg)
    scans = _simulate(cfg, heads[:1], depth_frames, cube_out, seed)
    return next(iter(scans.values()))


def simulate_gauge_capture_heads(
    cfg: SimulatedStation, depth_frames: int | None = None, seed: int | None = None
) -> dict[str, GaugeScan]:
    """One gauge capture that every head sees: each head's depth frames with the stage still at
    the scan start, then one scan during which every head's line camera runs (each line with its
    own mid-exposure time and measured position). Keyed by head name (``top`` for a one-head
    station)."""
    scans = _simulate(cfg, _heads_of(cfg), depth_frames, None, seed)
    return {("top" if k is None else k): v for k, v in scans.items()}


def _simulate(
    cfg: SimulatedStation,
    heads: list[tuple[str | None, object]],
    depth_frames: int | None,
    cube_out: np.ndarray | None,
    seed: int | None,
) -> dict[str | None, GaugeScan]:
    if cfg.family != "pushbroom" or cfg.devices.line_camera is None or cfg.devices.stage is None:
        raise ValueError(f"station {cfg.station_id!r} is not a pushbroom station")
    if not cfg.is_simulated:
        raise ValueError(f"station {cfg.station_id!r} is not simulated; capture it with the daemon")
    world = SimWorld.from_config(cfg)
    if seed is not None:
        world.rng = np.random.default_rng(seed)
    for lamp in world.lamps.values():
        lamp.on = True
    assert world.stage is not None
    devs = [
        (
            name,
            SimLineCamera("line_camera", h.line_camera, world, head=name),  # type: ignore[attr-defined]
            SimDepthSensor("depth", h.depth, world, head=name),  # type: ignore[attr-defined]
        )
        for name, h in heads
    ]
    plan = cfg.capture
    stage_noise = float(getattr(cfg.devices.stage, "position_noise_mm", 0.0))

    # depth first, the stage still at the scan start: every head's sensor in turn
    t = world.stage.move_abs(0.0, plan.scan_start_mm)
    n_depth = depth_frames or cfg.calibration.depth_frames
    dframes: dict[str | None, tuple[DepthFrame, float]] = {}
    for name, _, depth in devs:
        frames = []
        for _ in range(n_depth):
            t += 1.0 / depth.cfg.frame_rate_hz
            frames.append(depth._frame(t))
        stack = np.stack([f["depth"] for f in frames])
        valid = np.isfinite(stack).sum(0)
        total = np.where(np.isfinite(stack), stack, 0.0).sum(0)
        # a pixel counts where at least half the frames saw it (the daemon's averaging rule)
        dmean = np.where(
            valid >= max(1, n_depth // 2), total / np.maximum(valid, 1), np.nan
        ).astype(np.float32)
        amp = np.mean([f["amplitude"] for f in frames], 0).astype(np.float32)
        dframes[name] = (
            DepthFrame(
                dmean, depth.intrinsics, int(t * 1e9), amplitude=amp, frames_averaged=n_depth
            ),
            float(world.stage.position(t)),
        )

    # the scan: every camera free-running while the stage moves at scan speed
    t0 = t + 0.1
    arrival = world.stage.move_abs(t0, plan.scan_end_mm, plan.scan_speed_mm_s, ripple=True)
    out: dict[str | None, GaugeScan] = {}
    for name, cam, _ in devs:
        period = 1.0 / cam.frame_rate_hz
        half = cam.integration_ms / 2000.0
        t_mid = t0 + np.arange(int((arrival - t0) / period) + 1) * period + half
        t_mid = t_mid[t_mid < arrival]
        n = len(t_mid)
        lc = cam.cfg
        if cube_out is None:
            cube = np.empty((n, lc.pixels, lc.bands.count), np.uint16)
        else:
            if cube_out.shape[0] < n or cube_out.shape[1:] != (lc.pixels, lc.bands.count):
                raise ValueError(
                    f"cube_out has shape {cube_out.shape}; the scan needs ({n}, {lc.pixels}, {lc.bands.count})"
                )
            cube = cube_out[:n]
        positions = np.empty(n)
        for k, tm in enumerate(t_mid):
            expected, pos = cam.render_line(float(tm))
            expected = cam.sensor.record(expected)  # the spectrograph's imperfections
            cube[k], _ = sensor_dn(
                expected, cam._noise, cam.dark_level(float(tm)), cam.cfg.read_noise_dn, cam.max_dn
            )
            positions[k] = pos
        if stage_noise:
            positions = positions + world.rng.normal(0.0, stage_noise, n)
        dframe, depth_pos = dframes[name]
        out[name] = GaugeScan(
            depth=dframe,
            depth_stage_position_mm=depth_pos,
            cube=cube,
            wavelengths_nm=cam.wavelengths_nm,
            line_positions_mm=positions,
            line_timestamps_ns=np.round(t_mid * 1e9).astype(np.int64),
            line_indices=np.arange(n),
        )
    return out
