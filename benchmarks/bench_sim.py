"""Simulated line camera: rendering rate versus the 60 Hz the real camera produces.

The baseline is the real camera's line rate from the station config; the figure that matters is
``sim_line_rate_ratio_to_camera`` (> 1: the simulation outruns the camera it replaces; wall
time, so a loaded machine lowers it) and ``sim_line_cpu_rate_ratio_to_camera`` (the same from
the CPU time per line: what a core of its own would give). Beside
it, in the same run and on the same lines, main 4bac865's sensor path (the ideal line through
``sensor.optics`` then ``sensor.response``, the dark level summed whole every line, then
``sensor_dn``) against today's (one precomputed sparse product and a cached static dark part):
``sim_line_speedup_vs_old_sensor_path`` (wall, interleaved best-of; the ray casting and shading
before it are the same code in both, so this understates the change against main, which also
recomputed the line's ray directions and spectral basis every line).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from benchmarks.common import Figure, best_of_cpu
from drivers.sim.devices import SimLineCamera, sensor_dn
from drivers.sim.world import SimWorld
from plantfuse_station.config import load_station

CONFIG = Path(__file__).resolve().parents[1] / "configs" / "pushbroom.sim.yaml"


def _old_sensor_path(cam: SimLineCamera, t_mid: float) -> tuple[np.ndarray, float]:
    """main 4bac865's ``SimLineCamera._produce`` after rendering (its dark level formula)."""
    ideal, _ = cam.render_line(t_mid)
    s = cam.sensor
    expected = s.response(s.optics(ideal))
    factor = 2.0 ** (s.temperature_rise_k(t_mid) / s.dark_doubling_k)
    dark = (
        np.float32(cam.cfg.dark_dn)
        + s.dsnu_dn
        + s.dark_rate * np.float32(cam.integration_ms * factor)
    )
    dark = np.where(s.hot, dark + np.float32(s.hot_dn), dark).astype(np.float32)
    return sensor_dn(expected, cam._noise, dark, cam.cfg.read_noise_dn, cam.max_dn)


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

    def many_old() -> None:
        for t in times:
            _old_sensor_path(cam, float(t))

    def render_only() -> None:
        for t in times:
            cam.render_line(float(t))

    cam._produce(float(times[0]))  # build the per-camera precomputations outside the timing
    best = {"new": (np.inf, np.nan), "old": (np.inf, np.nan), "render": (np.inf, np.nan)}
    for _ in range(1 if smoke else 3):  # interleaved: both see the same load
        for key, fn in (("new", many), ("old", many_old), ("render", render_only)):
            wall, cpu = best_of_cpu(fn, repeat=1)
            if wall < best[key][0]:
                best[key] = (wall, cpu)
    seconds, cpu = best["new"][0] / n, best["new"][1] / n
    old_seconds, old_cpu = best["old"][0] / n, best["old"][1] / n
    rate = 1.0 / seconds
    camera_rate = cfg.devices.line_camera.frame_rate_hz
    mb = cfg.devices.line_camera.pixels * cfg.devices.line_camera.bands.count * 2 / 1e6
    return [
        Figure("sim_line_seconds", seconds, "s/line"),
        Figure("sim_line_cpu_seconds", cpu, "s/line"),
        Figure("sim_line_render_seconds", best["render"][0] / n, "s/line"),
        Figure("sim_line_seconds_old_sensor_path", old_seconds, "s/line"),
        Figure("sim_line_cpu_seconds_old_sensor_path", old_cpu, "s/line"),
        Figure("sim_line_speedup_vs_old_sensor_path", old_seconds / seconds, "x"),
        Figure("sim_line_rate_hz", rate, "Hz"),
        Figure("camera_line_rate_hz", camera_rate, "Hz"),
        Figure("sim_line_rate_ratio_to_camera", rate / camera_rate, "x"),
        # what a core of its own would give: a loaded machine stretches the wall time, not this
        Figure("sim_line_cpu_rate_ratio_to_camera", 1.0 / cpu / camera_rate, "x"),
        Figure("sim_line_throughput_mb_s", rate * mb, "MB/s"),
    ]
