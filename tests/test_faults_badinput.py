"""Bad input gets a clear error naming the field, value or byte (issue 8): calibration files
that are corrupt, from another station or for other optics; config files that are not text,
not YAML, not a mapping or inconsistent. Table-driven; field-level config errors are covered
by tests/test_config.py."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from calibration.model import (
    CalibrationError,
    PushbroomCalibration,
    load_calibration,
    station_optics,
)
from drivers.geometry import Pose
from plantfuse_station.config import ConfigError, load_station, parse_station

CFG_PATH = Path(__file__).parent / "configs" / "faults_pushbroom.yaml"
CFG = load_station(CFG_PATH)


def good_calibration() -> dict:
    """A calibration of the faults test station (values near its sim truth)."""
    lc = CFG.devices.line_camera
    cal = PushbroomCalibration(
        station_id=CFG.station_id,
        focal_length_px=lc.optics.focal_length_px * 1.01,
        principal_point_px=lc.optics.principal_point_px + 0.3,
        scan_step_mm=CFG.capture.scan_speed_mm_s / lc.frame_rate_hz,
        depth_to_camera=Pose.from_euler_deg((110.0, 35.0, 80.0), (1.5, -1.0, 1.2)),
        platform_motion_camera=np.array([0.0, -1.0, 0.0]),
        line_pixels=lc.pixels,
        depth_intrinsics=CFG.devices.depth.intrinsics.to_intrinsics(),
    )
    return cal.to_dict()


def _set(d: dict, path: str, value) -> dict:
    d = copy.deepcopy(d)
    keys = path.split(".")
    node = d
    for k in keys[:-1]:
        node = node[k]
    if value is _DELETE:
        del node[keys[-1]]
    else:
        node[keys[-1]] = value
    return d


_DELETE = object()

# name -> (file bytes or a mutation of the good calibration, words the error must contain)
CAL_CASES = {
    "empty file": (b"", ["not valid JSON", "line 1, column 1"]),
    "truncated JSON": (
        lambda: json.dumps(good_calibration())[:150].encode(),
        ["not valid JSON", "byte"],
    ),
    "binary garbage": (bytes(range(256)) * 4, ["not a text file", "byte 128"]),
    "JSON list": (b"[1, 2, 3]", ["expected a JSON object"]),
    "missing focal length": (("focal_length_px", _DELETE), ["missing field 'focal_length_px'"]),
    "focal length is text": (("focal_length_px", "2710"), ["'focal_length_px'", "wrong type"]),
    "negative focal length": (("focal_length_px", -5.0), ["'focal_length_px'", "positive"]),
    "NaN scan step": (("scan_step_mm", float("nan")), ["'scan_step_mm'", "positive"]),
    "motion without y": (("platform_motion_camera", [0.0, 0.0, 1.0]), ["'platform_motion_camera'"]),
    "pose not a rotation": (
        ("depth_to_camera.rotation", [[2, 0, 0], [0, 1, 0], [0, 0, 1]]),
        ["'depth_to_camera' is malformed", "rotation"],
    ),
    "pose lacks translation": (
        ("depth_to_camera.translation_mm", _DELETE),
        ["'depth_to_camera' lacks 'translation_mm'"],
    ),
    "intrinsics lack fx": (("depth_intrinsics.fx", _DELETE), ["'depth_intrinsics' lacks 'fx'"]),
    "snapshot calibration": (("kind", "snapshot"), ["field 'kind'", "'snapshot'"]),
    "other station": (
        ("station_id", "pushbroom-sim-01"),
        ["for station 'pushbroom-sim-01'", "not 'faults-pushbroom'"],
    ),
    "other line camera": (
        ("line_pixels", 782),
        ["'line_pixels' is 782", "has 32", "devices.line_camera.pixels"],
    ),
    "other lens": (("focal_length_px", 2710.0), ["'focal_length_px' is 2710.0", "other optics"]),
    "principal point off the line": (
        ("principal_point_px", 400.0),
        ["'principal_point_px'", "32-pixel line"],
    ),
    "other depth resolution": (
        ("depth_intrinsics.width", 512),
        ["'depth_intrinsics.width' is 512", "has 64", "devices.depth.intrinsics.width"],
    ),
    "other depth lens": (("depth_intrinsics.fx", 91.2), ["'depth_intrinsics.fx' is 91.2"]),
}


@pytest.mark.parametrize("name", list(CAL_CASES))
def test_bad_calibration_is_refused_with_a_clear_error(name, tmp_path):
    spec, words = CAL_CASES[name]
    if isinstance(spec, bytes):
        data = spec
    elif callable(spec):
        data = spec()
    else:
        data = json.dumps(_set(good_calibration(), *spec)).encode()
    path = tmp_path / "cal.json"
    path.write_bytes(data)
    with pytest.raises(CalibrationError) as ei:
        load_calibration(path, CFG.station_id, **station_optics(CFG))
    msg = str(ei.value)
    assert str(path) in msg
    for w in words:
        assert w in msg, f"{name}: {w!r} not in {msg!r}"


def test_good_calibration_loads_and_optics_checks_are_optional(tmp_path):
    path = tmp_path / "cal.json"
    path.write_text(json.dumps(good_calibration()))
    cal = load_calibration(path, CFG.station_id, **station_optics(CFG))
    assert cal.line_pixels == 32
    bad = tmp_path / "other.json"
    bad.write_text(json.dumps(_set(good_calibration(), "line_pixels", 782)))
    assert load_calibration(bad).line_pixels == 782  # without the station's optics: no check


def test_missing_calibration_file(tmp_path):
    with pytest.raises(CalibrationError, match="cannot read calibration: No such file"):
        load_calibration(tmp_path / "nope.json")


# ------------------------------------------------------------------------------ config files
FILE_CASES = {
    "binary": (bytes(range(128, 256)) * 3, ["byte 0", "not a text file"]),
    "empty": (b"", ["(top level)", "expected a mapping"]),
    "list": (b"- a\n- b\n", ["(top level)", "expected a mapping"]),
    "bad yaml": (b"station_id: x\ndevices: {stage: [1, 2\n", ["line 3", "not valid YAML"]),
    "tabs": (b"station_id: x\n\tdevices: 1\n", ["line 2", "not valid YAML"]),
}


@pytest.mark.parametrize("name", list(FILE_CASES))
def test_unreadable_config_file(name, tmp_path):
    data, words = FILE_CASES[name]
    p = tmp_path / "station.yaml"
    p.write_bytes(data)
    with pytest.raises(ConfigError) as ei:
        load_station(p)
    for w in words:
        assert w in str(ei.value), f"{name}: {w!r} not in {ei.value}"


def _cfg_dict() -> dict:
    return yaml.safe_load(CFG_PATH.read_text())


INCONSISTENT = {
    "scan past travel": (
        "capture.scan_end_mm",
        400.0,
        "capture.scan_end_mm (400.0) is outside the stage travel",
    ),
    "scan faster than stage": (
        "capture.scan_speed_mm_s",
        80.0,
        "exceeds devices.stage.max_speed_mm_s",
    ),
    "integration longer than frame": (
        "devices.line_camera.integration_ms",
        20.0,
        "longer than the frame period",
    ),
    "depth range inverted": ("devices.depth.max_range_mm", 100.0, "must exceed min_range_mm"),
    "flush too rare": ("storage.flush_interval_s", 5.0, "storage.flush_interval_s"),
    "duplicate lamps": (
        "devices.lights",
        [
            {"kind": "sim", "name": "a", "position_mm": [0, 0, 500]},
            {"kind": "sim", "name": "a", "position_mm": [1, 0, 500]},
        ],
        "light names must be unique",
    ),
    "no lamps": ("devices.lights", [], "devices.lights"),
    "pushbroom without camera": (
        "devices.line_camera",
        _DELETE,
        "a pushbroom station needs devices ['line_camera']",
    ),
}


@pytest.mark.parametrize("name", list(INCONSISTENT))
def test_inconsistent_config_names_the_field(name):
    path, value, words = INCONSISTENT[name]
    with pytest.raises(ConfigError) as ei:
        parse_station(_set(_cfg_dict(), path, value), "station.yaml")
    assert words in str(ei.value) and "station.yaml" in str(ei.value)
