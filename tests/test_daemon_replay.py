"""Replay: the pipeline re-run from the MCAP alone gives the live run's products."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from plantfuse_station.acquisition.capture import capture_once
from plantfuse_station.cli import main as cli_main
from plantfuse_station.config import load_station
from plantfuse_station.stages.pipeline import register_stage
from plantfuse_station.recordings.replay import CaptureFileError, load_capture
from processing.preview import colorize_depth, nearest_bands, pseudo_rgb

CONFIGS = Path(__file__).parent / "configs"


def test_replay_equals_live_run(tmp_path, capsys):
    cfg = load_station(CONFIGS / "daemon_pushbroom.yaml")
    live = capture_once(cfg, "rp-1", tmp_path / "live", process=True)
    assert live.outcome.outcome == "completed" and live.processing_errors == {}
    assert cli_main(["replay", str(live.mcap_path), "--out", str(tmp_path / "replay")]) == 0
    out = capsys.readouterr().out
    assert "preview_rgb" in out
    manifest_live = json.loads((live.products_dir / "products.json").read_text())
    manifest_replay = json.loads((tmp_path / "replay" / "products.json").read_text())
    assert (
        manifest_live["files"].keys() == manifest_replay["files"].keys() and manifest_live["files"]
    )
    for key, path in manifest_live["files"].items():  # paths relative to the products folder
        a, b = live.products_dir / path, tmp_path / "replay" / manifest_replay["files"][key]
        assert not Path(path).is_absolute() and a.is_file(), key
        assert a.read_bytes() == b.read_bytes(), key
        np.testing.assert_array_equal(
            cv2.imread(str(a), cv2.IMREAD_UNCHANGED), cv2.imread(str(b), cv2.IMREAD_UNCHANGED)
        )
    assert manifest_live["metrics"] == manifest_replay["metrics"]
    assert manifest_live["stages_run"] == manifest_replay["stages_run"] == ["preview"]
    # inspect through the CLI too
    assert cli_main(["inspect", str(live.mcap_path), "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["outcome"] == "completed" and d["lines"]["recorded"] == live.outcome.lines_recorded


def test_calibration_override_is_validated(tmp_path):
    cfg = load_station(CONFIGS / "daemon_pushbroom.yaml")
    res = capture_once(cfg, "cal", tmp_path, process=False)
    bad = tmp_path / "cal.json"
    bad.write_text(
        json.dumps(
            {
                "kind": "pushbroom",
                "station_id": "other-station",
                "focal_length_px": 200.0,
                "principal_point_px": 31.5,
                "scan_step_mm": 0.16,
                "line_pixels": 64,
                "platform_motion_camera": [0, -1, 0],
                "depth_to_camera": {"rotation": np.eye(3).tolist(), "translation_mm": [0, 0, 0]},
            }
        )
    )
    with pytest.raises(ValueError, match="calibration is for station 'other-station'"):
        load_capture(res.mcap_path, calibration_override=bad)
    good = tmp_path / "good.json"
    good.write_text(bad.read_text().replace("other-station", "daemon-pb"))
    inputs = load_capture(res.mcap_path, calibration_override=good)
    assert (
        inputs.calibration.station_id == "daemon-pb"
        and inputs.recording.calibration_source == str(good)
    )


def test_failing_stage_is_logged_and_capture_kept(tmp_path):
    calls = []

    @register_stage("daemon_test_boom")
    def boom(inputs, products):
        calls.append(inputs.capture_id)
        raise RuntimeError("kaboom")

    from plantfuse_station.recordings.processing_queue import process_capture

    cfg = load_station(CONFIGS / "daemon_pushbroom.yaml")
    res = capture_once(cfg, "boom", tmp_path, process=False)
    summary = process_capture(
        str(res.mcap_path), str(tmp_path / "p"), ["daemon_test_boom", "preview", "nope"]
    )
    assert summary["errors"]["daemon_test_boom"].startswith("RuntimeError: kaboom")
    assert "unknown stage 'nope'" in summary["errors"]["nope"]
    assert "preview_rgb" in summary["files"] and res.mcap_path.exists()
    assert (tmp_path / "p" / "products.mcap").exists()
    log_text = (
        tmp_path / "p" / "capture.log"
    ).read_text()  # the traceback goes to the capture's log
    assert "Traceback" in log_text and "RuntimeError: kaboom" in log_text


def test_load_capture_rejects_garbage(tmp_path):
    p = tmp_path / "g.mcap"
    p.write_bytes(b"\x89MCAP0\r\n" + b"\x00" * 3)
    with pytest.raises(CaptureFileError):
        load_capture(p, cache_dir=tmp_path / "cache")
    assert not list((tmp_path / "cache").iterdir())  # no scratch file left behind


def test_preview_functions():
    wl = np.array([440.0, 470.0, 545.0, 630.0, 700.0])
    assert nearest_bands(wl) == [3, 2, 1]  # 640 -> 630, 550 -> 545, 460 -> 470
    cube = np.zeros((300, 7, 5), np.uint16)
    cube[:, :, 3] = np.arange(300)[:, None]
    rgb = pseudo_rgb(cube, wl, chunk_lines=16)
    assert rgb.shape == (300, 7, 3) and rgb.dtype == np.uint8
    assert (
        rgb[0, 0, 0] == 0
        and rgb[-1, 0, 0] == 255
        and np.all(np.diff(rgb[:, 0, 0].astype(int)) >= 0)
    )
    assert not rgb[:, :, 1].any()  # flat channel -> 0
    depth = np.full((4, 5), 700.0)
    depth[0, 0] = np.nan
    depth[1] = 800.0
    c = colorize_depth(depth)
    assert c.shape == (4, 5, 3) and not c[0, 0].any() and (c[1, 1] != c[2, 2]).any()
    with pytest.raises(ValueError, match="5 wavelengths for a cube of 3 bands"):
        pseudo_rgb(np.zeros((2, 2, 3), np.uint16), wl)
