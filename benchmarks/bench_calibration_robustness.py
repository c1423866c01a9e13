"""Calibration over station variants a lab could build, through the CLI, both families.

Each variant is drawn with a fixed seed, written as a station file and calibrated by the command
an operator runs; the result file is then scored against the simulator's truth (a scorer: the
calibration never reads it). ``PLANTFUSE_ROBUSTNESS_VARIANTS`` (default 20) variants per family.

* **pushbroom**: the small test station (tests/configs/calibration_small.yaml, 8 bands, the
  realistic ToF; 400 pixels instead of 300, so the gauge stays in view) with the line camera
  turned within +-5 deg per axis, raised or lowered within +-150 mm, a lens within +-10 % of the
  nominal focal length, a line rate in 20-100 Hz (the integration the rate allows), a scan speed
  in 25-45 mm/s, the depth sensor's mounting moved by +-20 mm and turned +-2 deg, and its own hidden
  mounting error (``simulation.mounting_seed``); ``plantfuse calibrate gauge --direct-sim``.
* **snapshot**: the half-size registration test station (tests/configs/registration_snapshot.yaml,
  the default mounting errors, a pinhole snapshot lens) with the tripod raised or lowered within
  +-150 mm and pitched +-5 deg, the snapshot camera moved +-15 mm and turned +-2 deg beside the
  RGB-D sensor, its lens within +-10 %; ``plantfuse calibrate registration --target``.

Figures: each family's share of variants that calibrate; the 95th percentiles of the line camera's
focal-length error (%), of the depth pose's error (mm) and of the camera pair's (the snapshot
camera's centre in the RGB-D frame, mm); and the share of the checked quantities whose error lies
inside the reported 95 % interval (1.96 standard uncertainties): focal length, principal point,
camera centre and depth position per axis (pushbroom), the snapshot camera's centre per axis
(snapshot). ``--smoke``: one variant per family with fewer depth frames and target views (5).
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


@dataclass
class Score:
    ok: bool
    desc: dict
    errors: dict[str, Any] = field(default_factory=dict)
    inside: int = 0
    checked: int = 0
    reason: str = ""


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
    return data, {
        "lift_mm": round(lift, 1),
        "pitch_deg": round(pitch, 2),
        "snapshot_move_mm": move.round(1).tolist(),
        "snapshot_turn_deg": turn.round(2).tolist(),
        "lens": round(lens, 3),
    }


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


def score_pushbroom(data: dict, desc: dict, folder: Path) -> Score:
    station = _write_station(data, folder)
    out = folder / "cal.json"
    rc, text = _run_cli(
        ["calibrate", "gauge", "--config", str(station), "--out", str(out), "--direct-sim"]
    )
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
    return Score(
        True,
        desc,
        {
            "focal_pct": abs(cal.focal_length_px / f_true - 1) * 100,
            "depth_mm": float(np.linalg.norm(errs[5:8])),
            "depth_z_mm": float(errs[7]),
            "range_offset_mm": float(cal.depth_range_offset_mm),
            "z_over_sigma": np.round(np.abs(errs) / sds, 1).tolist(),
        },
        int(ok.sum()),
        len(errs),
    )


def score_snapshot(data: dict, desc: dict, folder: Path, views: int) -> Score:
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
    return Score(
        True,
        desc,
        {
            "pair_mm": float(np.linalg.norm(err)),
            "z_over_sigma": np.round(np.abs(err) / sd, 1).tolist(),
        },
        int(ok.sum()),
        len(err),
    )


def p95(a: list[float]) -> float:
    return float(np.percentile(a, 95)) if a else float("nan")


def run(quick: bool = False, smoke: bool = False) -> list[Figure]:
    """``smoke``: 1 variant per family, 5 depth frames, 5 target views (the form CI runs);
    ``quick``: 5 per family."""
    n = 1 if smoke else 5 if quick else VARIANTS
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
                        score_pushbroom(data, desc, folder)
                        if family == "pushbroom"
                        else score_snapshot(data, desc, folder, views)
                    )
                except Exception as e:  # a crash is a failed variant, with its reason
                    s = Score(False, desc, reason=f"{type(e).__name__}: {e}")
                scores[family].append(s)
                print(
                    f"{family} {k} {desc}: " + (f"{s.errors}" if s.ok else f"FAILED: {s.reason}"),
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
        Figure("coverage_95pct_interval", inside / max(checked, 1)),
        Figure("coverage_95pct_interval_pushbroom", share(ok_pb)),
        Figure("coverage_95pct_interval_snapshot", share(ok_sn)),
    ]
