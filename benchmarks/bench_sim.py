"""Simulated line camera: rendering rate versus the 60 Hz the real camera produces.

The baseline is the real camera's line rate from the station config; the figure that matters is
``sim_line_rate_ratio_to_camera`` (> 1: the simulation outruns the camera it replaces).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from benchmarks.common import Figure, best_of
from drivers.sim.devices import SimLineCamera
from drivers.sim.world import SimWorld
from plantfuse_station.config import load_station

CONFIG = Path(__file__).resolve().parents[1] / "configs" / "pushbroom.sim.yaml"


def run(quick: bool = False, smoke: bool = False) -> list[Figure]:
    cfg = load_station(CONFIG)
    world = SimWorld.from_config(cfg)
    for lamp in world.lamps.values():
        lamp.on = True
    cam = SimLineCamera("line_camera", cfg.devices.line_camera, world)
    assert world.stage is not None
    plan = cfg.capture
    t_start = world.stage.move_abs(0.0, plan.scan_start_mm)
    t_end = world.stage.move_abs(t_start, plan.scan_end_mm, plan.scan_speed_mm_s, ripple=True)
    n = 4 if smoke else 30 if quick else 120
    times = np.linspace(t_start, t_end, n)  # lines spread over the whole scan

    def many() -> None:
        for t in times:
            cam._produce(float(t))

    seconds = best_of(many, repeat=1 if smoke else 2) / n
    rate = 1.0 / seconds
    camera_rate = cfg.devices.line_camera.frame_rate_hz
    mb = cfg.devices.line_camera.pixels * cfg.devices.line_camera.bands.count * 2 / 1e6
    return [
        Figure("sim_line_seconds", seconds, "s/line"),
        Figure("sim_line_rate_hz", rate, "Hz"),
        Figure("camera_line_rate_hz", camera_rate, "Hz"),
        Figure("sim_line_rate_ratio_to_camera", rate / camera_rate, "x"),
        Figure("sim_line_throughput_mb_s", rate * mb, "MB/s"),
    ]
