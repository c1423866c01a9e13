"""Fusion: accuracy against the simulation's truth, and cost on a full-size cube.

The accuracy figures are a **ceiling** (README's table says so): the fusion is given the sim's
true calibration, so they are what the fusion reaches with perfect knowledge. What a station
measures, calibrated by its own commands, is ``python -m benchmarks endtoend`` (issue 16).

Accuracy (simulated plant, ToF-like depth noise averaged over the configured frames, exact
calibration from the sim truth, so the errors are the fusion's and the depth sensor's own):
``point_error_mean_mm`` (fused points against the noise-free surface), spectra against the
noise-free DN, ``leaf_area_error_pct`` and ``leaf_inclination_error_deg`` (worst of the leaves
the depth sensor sees whole, ``leaves_compared``: a part hidden under another leaf has no
depth), each on
the paper-geometry station (configs/pushbroom.sim.yaml: 782-px camera, 512 x 424 ToF; 24 bands
instead of 582 to keep rendering short; ``--quick``: the 160-px test station) and on a stage
whose speed ripples by +-30 % (recorded positions, and the constant-speed assumption);
``single_frame_*``: the same with one ToF frame instead of the configured average.

Cost: a synthetic 911 x 782 x 582 uint16 cube (830 MB) written to a temporary file and fused
through a memmap with the paper-geometry depth, in a subprocess:
``fusion_time_ratio_to_read`` (fusion time / reading the cube once from the same file, same
run, warm page cache for both) and ``fusion_peak_memory_ratio_to_cube`` (peak RSS increase
during fusion, from /proc VmHWM after resetting it, / cube bytes; Open3D is imported before the
baseline, since its shared libraries are code, not data the fusion holds).
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from benchmarks.common import Figure

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))  # the sim-capture helper lives with the tests


def _station(quick: bool, ripple: bool):
    from plantfuse_station.config import load_yaml, parse_station

    if quick:
        path = (
            ROOT / "tests" / "configs" / ("fusion_ripple.yaml" if ripple else "fusion_small.yaml")
        )
        return parse_station(load_yaml(path), str(path))
    path = ROOT / "configs" / "pushbroom.sim.yaml"
    data = load_yaml(path)
    data["devices"]["line_camera"]["bands"]["count"] = 24
    data["devices"]["stage"]["serial"] = False
    if ripple:
        data["devices"]["stage"].update(speed_ripple=0.3, speed_ripple_period_s=2.5)
    data["processing"].pop("calibration", None)
    return parse_station(data, str(path))


def _accuracy(quick: bool, ripple: bool) -> dict[str, float]:
    from fusion_sim import (
        build_capture,
        expected_spectra,
        true_station_points,
        true_uv,
        truly_visible,
    )
    from test_fusion_sim import fuse, match_traits, measure

    cap = build_capture(_station(quick, ripple))
    out: dict[str, float] = {}
    for mode in ("recorded", "constant_speed") if ripple else ("recorded",):
        cloud = fuse(cap, positions=mode)
        tag = "" if mode == "recorded" else "_constant_speed"
        err = np.linalg.norm(cloud.points_mm - true_station_points(cap, cloud.grid_index), axis=1)
        u_true, _, _ = true_uv(cap, cloud.grid_index)
        du = np.abs(cloud.attributes["u"] - u_true)
        truth, ok = expected_spectra(cap, cloud.grid_index)
        r, c = cloud.grid_index.T
        ok &= truly_visible(cap, cloud.grid_index) & (cap.clean_depth["leaf_id"][r, c] >= 0)
        rel = np.sqrt(
            np.mean(((cloud.spectra[ok] - truth[ok]) / np.maximum(truth[ok], 1)) ** 2, axis=1)
        )
        _, traits = measure(cap, cloud)
        pairs = match_traits(cap, traits)
        out.update(
            {
                f"point_error_mean_mm{tag}": float(err.mean()),
                f"point_error_max_mm{tag}": float(err.max()),
                f"u_error_median_lines{tag}": float(np.nanmedian(du)),
                f"spectral_rel_error_median{tag}": float(np.median(rel)),
                f"spectral_rel_error_p90{tag}": float(np.percentile(rel, 90)),
                f"leaves_found{tag}": float(len(traits)),
                f"leaves_true{tag}": float(len(cap.leaf_truth)),
                f"leaves_compared{tag}": float(len(pairs)),
                f"leaf_area_error_pct{tag}": float(
                    max(100 * abs(g.area_cm2 - t["area_cm2"]) / t["area_cm2"] for t, g in pairs)
                ),
                f"leaf_inclination_error_deg{tag}": float(
                    max(abs(g.inclination_deg - t["inclination_deg"]) for t, g in pairs)
                ),
                f"fused_points{tag}": float(len(cloud)),
            }
        )
    if not ripple:
        # one ToF frame instead of the station's average: what the depth noise alone costs
        single = build_capture(_station(quick, ripple), depth_frames=1)
        cloud = fuse(single)
        err = np.linalg.norm(
            cloud.points_mm - true_station_points(single, cloud.grid_index), axis=1
        )
        _, traits = measure(single, cloud)
        pairs = match_traits(single, traits)
        out.update(
            {
                "single_frame_point_error_mean_mm": float(err.mean()),
                "single_frame_leaf_area_error_pct": float(
                    max(100 * abs(g.area_cm2 - t["area_cm2"]) / t["area_cm2"] for t, g in pairs)
                ),
                "single_frame_leaf_inclination_error_deg": float(
                    max(abs(g.inclination_deg - t["inclination_deg"]) for t, g in pairs)
                ),
            }
        )
    return out


COST_SCRIPT = r"""
import json, sys, time
sys.path[:0] = [sys.argv[1], sys.argv[1] + "/tests"]
import numpy as np
from calibration.model import PushbroomCalibration
from processing.fusion import fuse_pushbroom, FusionOptions
path, depth_path, cal_path = sys.argv[2], sys.argv[3], sys.argv[4]
shape = (int(sys.argv[5]), 782, 582)
d = np.load(depth_path)
from drivers.geometry import PinholeIntrinsics
intr = PinholeIntrinsics.from_dict(json.loads(str(d["intr"])))
cal = PushbroomCalibration.from_dict(json.load(open(cal_path)))
positions = 20.32 + np.arange(shape[0]) * float(d["step"])

def rss():
    s = open("/proc/self/status").read()
    get = lambda k: int(s.split(k + ":")[1].split()[0]) * 1024
    return get("VmRSS"), get("VmHWM")

def read_once():
    mm = np.memmap(path, np.uint16, "r", shape=shape)
    t = time.perf_counter(); acc = 0
    for a in range(0, shape[0], 64):
        acc += int(np.asarray(mm[a:a + 64]).copy()[:, ::97, ::97].sum())
    dt = time.perf_counter() - t
    del mm
    return dt

import open3d  # noqa: F401  - the ray test's library: loading its code is not fusion memory
read_once()  # warm the page cache: both timings then see the same (cached) file
t_read = min(read_once() for _ in range(2))
mm = np.memmap(path, np.uint16, "r", shape=shape)
open("/proc/self/clear_refs", "w").write("5")  # reset VmHWM to the current RSS
base, _ = rss()
t = time.perf_counter()
cloud = fuse_pushbroom(d["depth"], intr, cal, float(d["p_d"]), mm, positions, np.linspace(400, 1000, 582))
t_fuse = time.perf_counter() - t
_, peak = rss()
print(json.dumps({"t_read": t_read, "t_fuse": t_fuse, "peak_increase": peak - base, "points": len(cloud),
                  "cube_bytes": int(np.prod(shape)) * 2, "counts": cloud.meta["counts"]}))
"""


def _cost(quick: bool, lines: int = 911) -> dict[str, float]:
    from drivers.sim.devices import SimDepthSensor
    from drivers.sim.world import SimWorld
    from sim_truth import truth_calibration

    cfg = _station(False, False)
    world = SimWorld.from_config(cfg)
    sensor = SimDepthSensor("depth", cfg.devices.depth, world)
    p_d = cfg.capture.scan_start_mm
    t = world.stage.move_abs(0.0, p_d) + 0.1
    depth = np.mean([sensor._frame(t)["depth"] for _ in range(cfg.capture.depth_frames)], axis=0)
    shape = (lines, 782, 582)
    cal = truth_calibration(cfg)
    cal.line_pixels = shape[1]
    with tempfile.TemporaryDirectory(prefix="bench_fusion_") as tmp:
        cube_path = Path(tmp) / "cube.u16"
        mm = np.memmap(cube_path, np.uint16, "w+", shape=shape)
        rng = np.random.default_rng(0)
        for a in range(0, shape[0], 32):
            mm[a : a + 32] = rng.integers(
                0, 4096, (min(32, shape[0] - a),) + shape[1:], dtype=np.uint16
            )
        mm.flush()
        del mm
        np.savez(
            Path(tmp) / "depth.npz",
            depth=depth.astype(np.float32),
            p_d=p_d,
            step=cfg.capture.scan_speed_mm_s / cfg.devices.line_camera.frame_rate_hz,
            intr=json.dumps(sensor.intrinsics.to_dict()),
        )
        cal.save(Path(tmp) / "cal.json")
        res = subprocess.run(
            [
                sys.executable,
                "-c",
                COST_SCRIPT,
                str(ROOT),
                str(cube_path),
                str(Path(tmp) / "depth.npz"),
                str(Path(tmp) / "cal.json"),
                str(shape[0]),
            ],
            capture_output=True,
            text=True,
            timeout=1200,
        )
        if res.returncode != 0:
            raise RuntimeError(f"cost subprocess failed:\n{res.stderr}")
        r = json.loads(res.stdout.strip().splitlines()[-1])
    return {
        "fusion_time_ratio_to_read": r["t_fuse"] / r["t_read"],
        "fusion_seconds_full_cube": r["t_fuse"],
        "cube_read_seconds": r["t_read"],
        "fusion_peak_memory_ratio_to_cube": r["peak_increase"] / r["cube_bytes"],
        "fusion_peak_memory_increase_mb": r["peak_increase"] / 1e6,
        "fused_points_full_cube": float(r["points"]),
    }


UNITS = {
    "mm": "mm",
    "pct": "%",
    "deg": "deg",
    "lines": "lines",
    "seconds": "s",
    "mb": "MB",
    "ratio": "x",
}


def run(quick: bool = False, smoke: bool = False) -> list[Figure]:
    """``smoke``: the quick form's 160-px test station, and a 48-line cube for the cost."""
    quick = quick or smoke
    figures: dict[str, float] = {}
    figures.update(_accuracy(quick, ripple=False))
    figures.update({f"ripple_{k}": v for k, v in _accuracy(quick, ripple=True).items()})
    figures.update(_cost(quick, 48 if smoke else 911))
    out = []
    for name, value in figures.items():
        unit = next((u for k, u in UNITS.items() if f"_{k}" in name), "")
        out.append(Figure(name, float(value), unit))
    return out
