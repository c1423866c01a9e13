"""Station config validation: every shipped file is valid; each kind of error names its field."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from plantfuse_station.config import ConfigError, load_station, parse_station

ROOT = Path(__file__).resolve().parents[1]


def base() -> dict:
    return yaml.safe_load((ROOT / "configs" / "pushbroom.sim.yaml").read_text())


@pytest.mark.parametrize("path", sorted((ROOT / "configs").glob("*.yaml")), ids=lambda p: p.name)
def test_shipped_configs_are_valid(path: Path) -> None:
    data = yaml.safe_load(path.read_text())
    if "devices" in data:
        assert load_station(path).station_id
    else:  # a schedule file
        from plantfuse_station.operation.scheduler import load_schedule

        assert load_schedule(path).entries


def problems(data: dict) -> list[tuple[str, str, object]]:
    with pytest.raises(ConfigError) as exc:
        parse_station(data, "test.yaml")
    return exc.value.problems


def test_missing_field_names_its_path() -> None:
    d = base()
    del d["devices"]["line_camera"]["pixels"]
    ((loc, msg, _),) = problems(d)
    assert loc == "devices.line_camera.sim.pixels"
    assert "required" in msg.lower()


def test_wrong_type_names_path_and_value() -> None:
    d = base()
    d["devices"]["line_camera"]["frame_rate_hz"] = "fast"
    ((loc, msg, value),) = problems(d)
    assert loc == "devices.line_camera.sim.frame_rate_hz"
    assert value == "fast"


def test_scan_end_before_start() -> None:
    d = base()
    d["capture"]["scan_end_mm"] = 10.0
    ((loc, msg, _),) = problems(d)
    assert loc == "capture.pushbroom"
    assert "scan_end_mm (10.0) must be greater than scan_start_mm (20.32)" in msg


def test_unknown_device_kind_lists_the_known_ones() -> None:
    d = base()
    d["devices"]["depth"]["kind"] = "lidar9000"
    ((loc, msg, value),) = problems(d)
    assert loc == "devices.depth"
    assert "'sim_tof'" in msg and "'kinect_v2'" in msg
    assert value == "lidar9000" or "lidar9000" in msg


def test_negative_speed() -> None:
    d = base()
    d["capture"]["scan_speed_mm_s"] = -3
    ((loc, msg, value),) = problems(d)
    assert loc == "capture.pushbroom.scan_speed_mm_s"
    assert "greater than 0" in msg and value == -3


def test_every_error_is_reported_at_once() -> None:
    d = base()
    d["devices"]["line_camera"]["frame_rate_hz"] = -1
    d["devices"]["stage"]["accel_mm_s2"] = 0
    d["station_id"] = "bad id with spaces"
    locs = {loc for loc, _, _ in problems(d)}
    assert {
        "devices.line_camera.sim.frame_rate_hz",
        "devices.stage.sim.accel_mm_s2",
        "station_id",
    } <= locs


def test_cross_field_checks() -> None:
    d = base()
    d["capture"]["scan_end_mm"] = 400.0  # beyond the stage travel of 300 mm
    ((_, msg, _),) = problems(d)
    assert "outside the stage travel" in msg
    d = base()
    d["devices"]["line_camera"]["integration_ms"] = 20.0  # longer than 1/60 s
    ((_, msg, _),) = problems(d)
    assert "longer than the frame period" in msg


def test_unknown_key_is_refused() -> None:
    d = base()
    d["devices"]["stage"]["sped"] = 3
    ((loc, msg, _),) = problems(d)
    assert loc == "devices.stage.sim.sped" and "not permitted" in msg


def test_yaml_syntax_error_gives_line(tmp_path: Path) -> None:
    p = tmp_path / "broken.yaml"
    p.write_text("station_id: x\ndevices: [\n")
    with pytest.raises(ConfigError) as exc:
        load_station(p)
    assert "line" in exc.value.problems[0][0]


def test_expected_lines_from_plan(pushbroom_cfg) -> None:
    # 213.36 mm at 14.04 mm/s and 60 Hz: 0.234 mm per line
    assert pushbroom_cfg.expected_lines() == 911


def test_config_check_command(tmp_path: Path) -> None:
    d = base()
    d["capture"]["scan_speed_mm_s"] = -1
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump(d))
    good = ROOT / "configs" / "pushbroom.sim.yaml"
    run = subprocess.run(
        [
            sys.executable,
            "-c",
            "import sys; from plantfuse_station.commands.config_check import "
            "run_check; import argparse; sys.exit(run_check(argparse.Namespace(files=sys.argv[1:])))",
            str(good),
            str(bad),
        ],
        capture_output=True,
        text=True,
        cwd=ROOT,
    )
    assert run.returncode == 1
    assert "ok (pushbroom station 'pushbroom-sim-01', simulated)" in run.stdout
    assert (
        "capture.pushbroom.scan_speed_mm_s: Input should be greater than 0 (got -1)" in run.stderr
    )


def test_config_check_refuses_a_stage_list_that_cannot_run(tmp_path: Path, capsys) -> None:
    import argparse

    from plantfuse_station.commands.config_check import run_check

    d = yaml.safe_load((ROOT / "configs" / "pushbroom.sim.yaml").read_text())
    d["processing"]["stages"] = ["traits", "fusion", "multiview"]
    d["processing"]["calibration"] = str(ROOT / "calibrations" / "pushbroom-sim-01.json")
    bad = tmp_path / "order.yaml"
    bad.write_text(yaml.safe_dump(d))
    assert run_check(argparse.Namespace(files=[str(bad)])) == 1
    err = capsys.readouterr().err
    assert "processing.stages ['traits', 'fusion', 'multiview'] cannot run as listed" in err
    assert "stage 'traits' needs 'clouds' (point clouds), which no stage before it gives" in err
    assert "stage 'multiview' is for the snapshot station, not 'pushbroom'" in err


def test_config_check_validates_schedules_too(tmp_path: Path) -> None:
    bad = tmp_path / "schedule.yaml"
    bad.write_text("entries:\n  - {name: x, every: -5s, plants: [A]}\n")
    good = ROOT / "configs" / "schedule.example.yaml"
    run = subprocess.run(
        [sys.executable, "-m", "plantfuse_station.cli", "config", "check", str(good), str(bad)],
        capture_output=True,
        text=True,
        cwd=ROOT,
    )
    assert run.returncode == 1
    assert "schedule.example.yaml: ok (schedule, 2 entries)" in run.stdout
    assert "entries.0.every: not a duration: '-5s'" in run.stderr


def test_config_check_reports_each_missing_stage_file(tmp_path: Path) -> None:
    """Issue 14 item 2: a missing processing.calibration (and reference model) is not `ok`."""
    import yaml

    data = yaml.safe_load((ROOT / "configs" / "pushbroom.sim.yaml").read_text())
    data["processing"]["calibration"] = str(tmp_path / "nowhere.json")
    data["processing"]["reference_model"] = str(tmp_path / "no-model.json")
    path = tmp_path / "station.yaml"
    path.write_text(yaml.safe_dump(data))
    run = subprocess.run(
        [sys.executable, "-m", "plantfuse_station.cli", "config", "check", str(path)],
        capture_output=True,
        text=True,
        cwd=ROOT,
    )
    assert run.returncode == 1
    assert (
        f"stage fusion needs the calibration: calibration file {tmp_path / 'nowhere.json'} does not exist"
        in run.stderr
    )
    assert (
        f"stage correction needs the reference model: {tmp_path / 'no-model.json'} does not exist"
        in run.stderr
    )
    assert "ok (" not in run.stdout and "Traceback" not in run.stderr + run.stdout
