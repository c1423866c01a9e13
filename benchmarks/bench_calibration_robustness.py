"""Calibration over station variants a lab could build, through the CLI, both families.

Each variant is drawn with a fixed seed, written as a station file and calibrated by the command
an operator runs; the result file is then scored against the simulator's truth (a scorer: the
calibration never reads it). ``PLANTFUSE_ROBUSTNESS_VARIANTS`` (default 20) variants per family.

* **pushbroom**: the small test station (tests/configs/calibration_small.yaml, 8 bands, the
  realistic ToF; 400 pixels instead of 300, so the gauge stays in view) with the line camera
  turned within +-5 deg per axis, raised or lowered within +-150 mm, a lens within +-10 % of the
  nominal focal length, a line rate in 20-100 Hz (the integration the rate allows), a scan speed
  in 25-45 mm/s, the depth sensor's mounting moved by +-20 mm and turned +-2 deg, and its own hidden
  mounting error (``simulation.mounting_seed``); ``plantfuse calibrate gauge`` through the
  capture sequence, as an operator runs it (not ``--direct-sim``: the lamps' hemisphere scans go
  through the capture sequence, and a gauge calibrated on the simulator's direct path put every
  lamp 0.4 mm further off along the scan on the ideal simulator, -0.68 against -0.31 mm).
* **snapshot**: the half-size registration test station (tests/configs/registration_snapshot.yaml,
  the default mounting errors, a pinhole snapshot lens) with the tripod raised or lowered within
  +-150 mm and pitched +-5 deg, the snapshot camera moved +-15 mm and turned +-2 deg beside the
  RGB-D sensor, its lens within +-10 %; ``plantfuse calibrate registration --target``.

Both families also move their lamps (up to ``LAMP_MOVE_MM`` per axis in the station file, the
simulator's hidden lamp-position error on top) and run ``plantfuse calibrate lamps`` on the
variant's own calibration: the lamps' errors from the truth, in the gauge's station frame
(pushbroom) or the RGB-D sensor's frame (snapshot: the frame the lamps are measured in and the
depth points come from), and the share of their axes inside the reported 95 % intervals.

Figures: each family's share of variants that calibrate; the 95th percentiles of the line camera's
focal-length error (%), of the depth pose's error (mm) and of the camera pair's (the snapshot
camera's centre in the RGB-D frame, mm); and the share of the checked quantities whose error lies
inside the reported 95 % interval (1.96 standard uncertainties): focal length, principal point,
camera centre and depth position per axis (pushbroom), the snapshot camera's centre per axis
(snapshot); the lamps' ``lamp_position_error_mm_p95`` (all lamps, and per family), the share of
variants whose lamps calibrate and their interval coverage. ``--smoke``: one variant per family
with fewer depth frames, target views (5) and lamp rig positions (2); ``--variants N``: the
first N variants per family.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import yaml

from benchmarks.common import Figure
from drivers.sim.truth import station_truth
from plantfuse_station.cli import main as cli
from plantfuse_station.config import load_station, load_yaml

ROOT = Path(__file__).resolve().parents[1]
SMALL = ROOT / "tests" / "configs" / "calibration_small.yaml"
SNAPSHOT = ROOT / "tests" / "configs" / "registration_snapshot.yaml"
VARIANTS = int(os.environ.get("PLANTFUSE_ROBUSTNESS_VARIANTS", "20"))
Z95 = 1.96
LAMP_MOVE_MM = 40.0
# calibrate lamps in the benchmark: 4 rig positions (the default), few depth frames and bands
# (the shading is what is fitted; each lamp is one scan or one image per position)
LAMP_ARGS = ["--depth-frames", "3", "--bands", "4"]


@dataclass
class Score:
    ok: bool
    desc: dict
    errors: dict[str, Any] = field(default_factory=dict)
    inside: int = 0
    checked: int = 0
    reason: str = ""
    lamp_mm: list[float] = field(default_factory=list)  # each lamp's position error
    lamp_inside: int = 0
    lamp_checked: int = 0
    lamp_reason: str = ""  # why calibrate lamps failed ("" when it did not)


def pushbroom_variant(rng: np.random.Generator, k: int, smoke: bool = False) -> tuple[dict, dict]:
    data = load_yaml(SMALL)
    data["station_id"] = f"robust-pushbroom-{k:02d}"
    lc = data["devices"]["line_camera"]
    rx, ry, rz = lc["pose"]["rotation_deg"]
    turn = rng.uniform(-5.0, 5.0, 3)
    lift = float(rng.uniform(-150.0, 150.0))
    lens = float(rng.uniform(0.9, 1.1))
    rate = float(rng.uniform(20.0, 100.0))
    speed = float(rng.uniform(25.0, 45.0))
    d_move, d_turn = rng.uniform(-20.0, 20.0, 3), rng.uniform(-2.0, 2.0, 3)
    x, y, z = lc["pose"]["position_mm"]
    lc["pose"] = {
        "position_mm": [x, y, z + lift],
        "rotation_deg": [rx + turn[0], ry + turn[1], rz + turn[2]],
    }
    lc["optics"]["focal_length_px"] = lc["optics"]["focal_length_px"] * lens
    lc["frame_rate_hz"] = rate
    # 400 pixels (not the small station's 300): the 240 px gauge stays in view with the camera turned
    # 5 deg across the line (~60 mm at 750 mm) and the shortest lens
    lc["pixels"] = 400
    lc["optics"]["principal_point_px"] = lc["optics"]["principal_point_px"] + 50.0
    lc["integration_ms"] = min(float(lc["integration_ms"]), 900.0 / rate)
    dp = data["devices"]["depth"]["pose"]
    dp["position_mm"] = (np.asarray(dp["position_mm"], float) + d_move).round(2).tolist()
    dp["rotation_deg"] = (np.asarray(dp["rotation_deg"], float) + d_turn).round(3).tolist()
    # a camera pitched 5 deg images the gauge ~65 mm earlier or later along the travel: the scan covers it
    data["devices"]["stage"]["travel_mm"] = [-100.0, 400.0]
    data["capture"]["scan_start_mm"], data["capture"]["scan_end_mm"] = -60.0, 320.0
    data["capture"]["scan_speed_mm_s"] = speed
    data["simulation"]["mounting_seed"] = 1000 + k
    lamps = move_lamps(data, k)
    if smoke:
        data["capture"]["depth_frames"] = 5
    return data, {
        "turn_deg": turn.round(2).tolist(),
        "lift_mm": round(lift, 1),
        "lens": round(lens, 3),
        "rate_hz": round(rate, 1),
        "speed_mm_s": round(speed, 1),
        "depth_move_mm": d_move.round(1).tolist(),
        "depth_turn_deg": d_turn.round(2).tolist(),
        "lamp_move_mm": lamps,
    }


def snapshot_variant(rng: np.random.Generator, k: int, smoke: bool = False) -> tuple[dict, dict]:
    data = yaml.safe_load(SNAPSHOT.read_text())
    data["station_id"] = f"robust-snapshot-{k:02d}"
    data["simulation"]["ideal"] = False
    data["simulation"]["imperfections"] = {"lens": {"snapshot": False}}
    data["simulation"]["mounting_seed"] = 2000 + k
    lift, pitch = float(rng.uniform(-150.0, 150.0)), float(rng.uniform(-5.0, 5.0))
    move, turn = rng.uniform(-15.0, 15.0, 3), rng.uniform(-2.0, 2.0, 3)
    lens = float(rng.uniform(0.9, 1.1))
    dev = data["devices"]
    for name in ("snapshot_camera", "depth"):
        pose = dev[name]["pose"]
        pose["position_mm"][2] = pose["position_mm"][2] + lift
        pose["rotation_deg"][0] = pose["rotation_deg"][0] + pitch
    sp = dev["snapshot_camera"]["pose"]
    sp["position_mm"] = (np.asarray(sp["position_mm"], float) + move).round(2).tolist()
    sp["rotation_deg"] = (np.asarray(sp["rotation_deg"], float) + turn).round(3).tolist()
    intr = dev["snapshot_camera"]["intrinsics"]
    intr["fx"], intr["fy"] = round(intr["fx"] * lens, 2), round(intr["fy"] * lens, 2)
    lamps = move_lamps(data, k)
    return data, {
        "lift_mm": round(lift, 1),
        "pitch_deg": round(pitch, 2),
        "snapshot_move_mm": move.round(1).tolist(),
        "snapshot_turn_deg": turn.round(2).tolist(),
        "lens": round(lens, 3),
        "lamp_move_mm": lamps,
    }


def move_lamps(data: dict, k: int) -> list[list[float]]:
    """Each lamp of the station file moved by up to ``LAMP_MOVE_MM`` per axis (a lab places its
    lamps where it likes; the station file says where, as tape-measured, and the simulator adds its
    own hidden lamp-position error to that). Drawn from a generator of their own, so the other draws
    of variant ``k`` are those of the runs without lamps."""
    rng = np.random.default_rng(5000 + k)
    moves = []
    for light in data["devices"]["lights"]:
        d = rng.uniform(-LAMP_MOVE_MM, LAMP_MOVE_MM, 3)
        light["position_mm"] = (np.asarray(light["position_mm"], float) + d).round(1).tolist()
        moves.append(d.round(1).tolist())
    return moves


def _run_cli(argv: list[str]) -> tuple[int, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            rc = cli(argv)
        except SystemExit as e:  # argparse
            rc = int(e.code or 0)
    return rc, (out.getvalue() + err.getvalue())


def _write_station(data: dict, folder: Path) -> Path:
    station = folder / "station.yaml"
    station.write_text(
        yaml.safe_dump(json.loads(json.dumps(data, default=float)))
    )  # numpy scalars as floats
    return station


def _last_line(text: str) -> str:
    lines = [ln for ln in text.strip().splitlines() if ln.strip()]
    return lines[-1] if lines else ""


def calibrate_lamps(data: dict, calibration: Path, folder: Path, smoke: bool) -> tuple[dict, str]:
    """``plantfuse calibrate lamps`` on the variant, from its own calibration (``processing.calibration``
    = ``calibration``) and a geometry file written from its station file (the operator's first step,
    ``python -m plantfuse_station.geometry``): the fitted lamps by name ({} and the reason on failure)."""
    import copy

    from plantfuse_station.geometry import geometry_from_config, load_geometry, write_geometry

    data = copy.deepcopy(data)
    data["processing"]["calibration"] = str(calibration)
    station = folder / "station-lamps.yaml"
    station.write_text(yaml.safe_dump(json.loads(json.dumps(data, default=float))))
    cfg = load_station(station)
    gpath = folder / f"{cfg.station_id}.geometry.yaml"
    write_geometry(geometry_from_config(cfg), gpath)
    extra = ["--positions", "3,45"] if smoke else []
    rc, text = _run_cli(
        ["calibrate", "lamps", "--config", str(station), "--geometry", str(gpath)]
        + LAMP_ARGS
        + extra
    )
    if rc != 0:
        return {}, f"calibrate lamps exit {rc}: {_last_line(text)}"
    geo = load_geometry(gpath, cfg.station_id)
    return {lamp.name: lamp for lamp in geo.lamps or []}, ""


def lamp_errors(fitted: dict, truth_lamps: dict, to_frame=None) -> tuple[list[float], int, int]:
    """Each fitted lamp's distance (mm) from its true place, and how many of its axes lie inside
    the fit's reported 95 % interval (of how many). ``to_frame``: the frame the reported
    uncertainty is in, as (fitted-position map, true-position map)."""
    errs, inside, checked = [], 0, 0
    for name, lamp in fitted.items():
        pos, true = np.asarray(lamp.position_mm, float), np.asarray(truth_lamps[name], float)
        if to_frame is not None:
            pos, true = to_frame[0](pos), to_frame[1](true)
        err = pos - true
        errs.append(float(np.linalg.norm(err)))
        fit = (lamp.provenance or {}).get("fit", {})
        sd = fit.get("position_sigma_mm") or fit.get("position_sigma_depth_frame_mm")
        if sd is not None:
            inside += int((np.abs(err) <= Z95 * np.asarray(sd, float)).sum())
        checked += 3
    return errs, inside, checked


def score_pushbroom(data: dict, desc: dict, folder: Path, smoke: bool = False) -> Score:
    station = _write_station(data, folder)
    out = folder / "cal.json"
    rc, text = _run_cli(["calibrate", "gauge", "--config", str(station), "--out", str(out)])
    if rc != 0 or not out.exists():
        return Score(False, desc, reason=f"exit {rc}: {_last_line(text)}")
    from calibration.model import load_calibration

    cal = load_calibration(out)
    t = station_truth(load_station(station))
    assert t.line_camera_optics is not None and t.line_camera_pose is not None
    f_true, cv_true = t.line_camera_optics.focal_length_px, t.line_camera_optics.principal_point_px
    assert cal.camera_pose_station is not None and cal.depth_pose_station is not None
    u = cal.uncertainty
    errs = np.concatenate(
        [
            [cal.focal_length_px - f_true, cal.principal_point_px - cv_true],
            cal.camera_pose_station.translation - t.line_camera_pose.translation,
            cal.depth_pose_station.translation - t.depth_pose.translation,
        ]
    )
    sds = np.concatenate(
        [
            [u["focal_length_px"], u["principal_point_px"]],
            u["camera_centre_mm"],
            u["depth_translation_mm"],
        ]
    )
    ok = np.abs(errs) <= Z95 * sds
    # the lamps in the gauge calibration's station frame (the gauge defines it)
    fitted, why = calibrate_lamps(data, out, folder, smoke)
    lamp_mm, l_in, l_n = lamp_errors(fitted, t.lamps)
    return Score(
        True,
        desc,
        {
            "lamp_mm": np.round(lamp_mm, 2).tolist(),
            "focal_pct": abs(cal.focal_length_px / f_true - 1) * 100,
            "depth_mm": float(np.linalg.norm(errs[5:8])),
            "depth_z_mm": float(errs[7]),
            "range_offset_mm": float(cal.depth_range_offset_mm),
            "z_over_sigma": np.round(np.abs(errs) / sds, 1).tolist(),
        },
        int(ok.sum()),
        len(errs),
        lamp_mm=lamp_mm,
        lamp_inside=l_in,
        lamp_checked=l_n,
        lamp_reason=why,
    )


def score_snapshot(data: dict, desc: dict, folder: Path, views: int, smoke: bool = False) -> Score:
    station = _write_station(data, folder)
    out = folder / "cal.json"
    rc, text = _run_cli(
        [
            "calibrate",
            "registration",
            "--config",
            str(station),
            "--target",
            "--views",
            str(views),
            "--held-out",
            "1",
            "--out",
            str(out),
        ]
    )
    if rc != 0 or not out.exists():
        return Score(False, desc, reason=f"exit {rc}: {_last_line(text)}")
    model = json.loads(out.read_text())["snapshot_registration"]
    t = station_truth(load_station(station))
    assert t.snapshot_pose is not None
    rel = t.snapshot_pose.inverse().compose(t.depth_pose)  # RGB-D -> snapshot camera
    r, _ = cv2.Rodrigues(np.asarray(model["rvec"], float))
    centre = -r.T @ np.asarray(model["tvec_mm"], float)
    err = centre - (-rel.rotation.T @ rel.translation)
    # no reported uncertainty (fewer than 4 fitted poses) counts as an interval that misses
    sd = np.asarray(model.get("uncertainty", {}).get("centre_mm", [np.nan] * 3), float)
    ok = np.abs(err) <= Z95 * sd
    # the lamps relative to the RGB-D sensor: calibrate lamps measures them in its frame and places
    # them in the station frame through the geometry file's (tape-measured) RGB-D pose, which the
    # depth points pass through too; its reported uncertainty is in that frame
    fitted, why = calibrate_lamps(data, out, folder, smoke)
    tape = load_station(station).devices.depth.pose.to_pose()
    frames = (tape.inverse().apply, t.depth_pose.inverse().apply)
    lamp_mm, l_in, l_n = lamp_errors(fitted, t.lamps, frames)
    return Score(
        True,
        desc,
        {
            "pair_mm": float(np.linalg.norm(err)),
            "pair_err_mm": np.round(err, 2).tolist(),
            "z_over_sigma": np.round(np.abs(err) / sd, 1).tolist(),
            "lamp_mm": np.round(lamp_mm, 2).tolist(),
        },
        int(ok.sum()),
        len(err),
        lamp_mm=lamp_mm,
        lamp_inside=l_in,
        lamp_checked=l_n,
        lamp_reason=why,
    )


def p95(a: list[float]) -> float:
    return float(np.percentile(a, 95)) if a else float("nan")


def run(quick: bool = False, smoke: bool = False, variants: int | None = None) -> list[Figure]:
    """``smoke``: 1 variant per family, 5 depth frames, 5 target views (the form CI runs);
    ``quick``: 5 per family; ``variants``: the first that many per family (the same draws as
    the full run's first ones)."""
    n = variants if variants is not None else 1 if smoke else 5 if quick else VARIANTS
    views = 5 if smoke else 6
    scores: dict[str, list[Score]] = {"pushbroom": [], "snapshot": []}
    rngs = {"pushbroom": np.random.default_rng(24), "snapshot": np.random.default_rng(25)}
    with tempfile.TemporaryDirectory(prefix="robustness-") as tmp:
        for k in range(n):  # the families in turn: a run cut short has figures of both
            for family, draw in (("pushbroom", pushbroom_variant), ("snapshot", snapshot_variant)):
                data, desc = draw(rngs[family], k, smoke)
                folder = Path(tmp) / f"{family}-{k:02d}"
                folder.mkdir()
                try:
                    s = (
                        score_pushbroom(data, desc, folder, smoke)
                        if family == "pushbroom"
                        else score_snapshot(data, desc, folder, views, smoke)
                    )
                except Exception as e:  # a crash is a failed variant, with its reason
                    s = Score(False, desc, reason=f"{type(e).__name__}: {e}")
                scores[family].append(s)
                print(
                    f"{family} {k} {desc}: "
                    + (f"{s.errors}" if s.ok else f"FAILED: {s.reason}")
                    + (f" LAMPS FAILED: {s.lamp_reason}" if s.lamp_reason else ""),
                    flush=True,
                )
    pb, sn = scores["pushbroom"], scores["snapshot"]
    ok_pb, ok_sn = [s for s in pb if s.ok], [s for s in sn if s.ok]
    inside = sum(s.inside for s in ok_pb + ok_sn)
    checked = sum(s.checked for s in ok_pb + ok_sn)

    def share(ss: list[Score]) -> float:
        c = sum(s.checked for s in ss)
        return sum(s.inside for s in ss) / c if c else float("nan")

    return [
        Figure("variants_per_family", float(n)),
        Figure("pushbroom_success_fraction", len(ok_pb) / max(len(pb), 1)),
        Figure("snapshot_success_fraction", len(ok_sn) / max(len(sn), 1)),
        Figure("focal_length_error_pct_p95", p95([s.errors["focal_pct"] for s in ok_pb]), "%"),
        Figure("depth_pose_error_mm_p95", p95([s.errors["depth_mm"] for s in ok_pb]), "mm"),
        Figure(
            "depth_pose_z_error_mm_p95", p95([abs(s.errors["depth_z_mm"]) for s in ok_pb]), "mm"
        ),
        Figure("camera_pair_error_mm_p95", p95([s.errors["pair_mm"] for s in ok_sn]), "mm"),
        Figure(
            "lamp_position_error_mm_p95", p95([e for s in ok_pb + ok_sn for e in s.lamp_mm]), "mm"
        ),
        Figure(
            "lamp_position_error_mm_p95_pushbroom", p95([e for s in ok_pb for e in s.lamp_mm]), "mm"
        ),
        Figure(
            "lamp_position_error_mm_p95_snapshot", p95([e for s in ok_sn for e in s.lamp_mm]), "mm"
        ),
        Figure(
            "lamp_success_fraction",
            sum(not s.lamp_reason for s in ok_pb + ok_sn) / max(len(ok_pb + ok_sn), 1),
        ),
        Figure(
            "coverage_95pct_interval_lamps",
            sum(s.lamp_inside for s in ok_pb + ok_sn)
            / max(sum(s.lamp_checked for s in ok_pb + ok_sn), 1),
        ),
        Figure("coverage_95pct_interval", inside / max(checked, 1)),
        Figure("coverage_95pct_interval_pushbroom", share(ok_pb)),
        Figure("coverage_95pct_interval_snapshot", share(ok_sn)),
    ]
