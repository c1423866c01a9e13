"""`plantfuse calibrate all`: the guided workflow (plan, dry run, folder, previous files kept,
report) on the small simulated pushbroom station."""

from __future__ import annotations

import json
import time
from pathlib import Path

import pytest

from plantfuse_station.cli import main
from plantfuse_station.commands import calibrate_all as ca
from plantfuse_station.config import load_station

ROOT = Path(__file__).resolve().parents[1]
SMALL = ROOT / "tests" / "configs" / "calibration_small.yaml"


def _tree(path: Path) -> set[str]:
    return {str(p.relative_to(path)) for p in path.rglob("*")} if path.exists() else set()


def test_dry_run_measures_nothing_and_writes_nothing(tmp_path, capsys, monkeypatch) -> None:
    import plantfuse_station.acquisition.station as station_module

    def no_station(*a, **k):
        raise AssertionError("a dry run built the station")

    monkeypatch.setattr(station_module, "build_station", no_station)
    repo_before = _tree(ROOT / "calibrations")
    t0 = time.perf_counter()
    assert (
        main(
            [
                "calibrate",
                "all",
                "--config",
                str(ROOT / "configs" / "pushbroom.sim.yaml"),
                "--out-dir",
                str(tmp_path / "cal"),
                "--dry-run",
            ]
        )
        == 0
    )
    assert time.perf_counter() - t0 < 5
    out = capsys.readouterr().out
    for step in ("geometry", "white", "spectral", "gauge", "lamps", "reference"):
        assert f"] {step}:" in out
    assert "place: the reference gauge" in out and "nothing measured" in out
    assert not (tmp_path / "cal").exists() and _tree(ROOT / "calibrations") == repo_before
    assert (
        main(
            [
                "calibrate",
                "all",
                "--config",
                str(ROOT / "configs" / "snapshot.sim.yaml"),
                "--out-dir",
                str(tmp_path / "cal"),
                "--dry-run",
                "--json",
            ]
        )
        == 0
    )
    plan = json.loads(capsys.readouterr().out)
    assert [s["step"] for s in plan["steps"]] == [
        "geometry",
        "intrinsics",
        "registration",
        "lamps",
        "reference",
    ]
    # the lamps' own dry run measures nothing either
    assert (
        main(
            [
                "calibrate",
                "lamps",
                "--config",
                str(ROOT / "configs" / "pushbroom.sim.yaml"),
                "--dry-run",
            ]
        )
        == 0
    )
    out = capsys.readouterr().out
    assert (
        "nothing measured" in out and "8 scans" in out and "would write the lamp positions" in out
    )


def test_the_default_folder_is_not_the_repository(tmp_path, monkeypatch) -> None:
    monkeypatch.setenv("XDG_DATA_HOME", str(tmp_path))
    cfg = load_station(
        ROOT / "configs" / "pushbroom.sim.yaml"
    )  # its calibration folder is the repository's
    assert ca.default_out_dir(cfg) == tmp_path / "plantfuse" / "calibrations" / cfg.station_id
    # a station whose calibration lives elsewhere keeps its own folder
    text = (ROOT / "configs" / "pushbroom.sim.yaml").read_text()
    own = tmp_path / "lab" / "configs" / "station.yaml"
    own.parent.mkdir(parents=True)
    own.write_text(
        text.replace(
            "calibration: ../calibrations/pushbroom-sim-01.json",
            f"calibration: {tmp_path / 'lab' / 'cal' / 'pushbroom-sim-01.json'}",
        )
    )
    assert ca.default_out_dir(load_station(own)) == (tmp_path / "lab" / "cal").resolve()


def test_unknown_step_and_missing_geometry_are_named(tmp_path, capsys) -> None:
    assert (
        main(
            [
                "calibrate",
                "all",
                "--config",
                str(SMALL),
                "--steps",
                "gauge,registration",
                "--out-dir",
                str(tmp_path),
            ]
        )
        == 2
    )
    assert "unknown step(s) ['registration']" in capsys.readouterr().err
    # a calibration that needs the geometry file says which command makes it
    assert main(["calibrate", "reference", "--config", str(SMALL)]) == 2
    err = capsys.readouterr().err
    assert "no such geometry file" in err and "python -m plantfuse_station.geometry" in err


def test_white_twice_keeps_the_previous_and_reports_the_change(tmp_path, capsys) -> None:
    out = tmp_path / "cal"
    argv = [
        "calibrate",
        "all",
        "--config",
        str(SMALL),
        "--out-dir",
        str(out),
        "--steps",
        "geometry,white",
    ]
    assert main(argv) == 0
    first = capsys.readouterr().out
    assert (
        "[2/2] white" in first
        and "the simulator places it" in first
        and "calibration report" in first
    )
    sid = "calibration-small"
    assert (out / f"{sid}.white.npz").exists() and (out / f"{sid}.geometry.yaml").exists()
    assert (out / "report.png").stat().st_size > 10_000
    station = load_station(out / f"{sid}.station.yaml")  # the copy points at the folder
    assert station.resolve(station.processing.calibration) == out / f"{sid}.json"
    assert main(argv + ["--json"]) == 0
    report = json.loads(capsys.readouterr().out)  # --json: the report and nothing else
    white = next(s for s in report["steps"] if s["name"] == "white")
    assert white["status"] == "ok" and white["kept"] and Path(white["kept"][0]).exists()
    assert "previous" in white["kept"][0] and white["previous"]["prnu_rms"] > 0


@pytest.mark.slow
def test_calibrate_all_end_to_end_on_the_small_station(tmp_path, capsys) -> None:
    """geometry, white and gauge (the small station's 8 bands show no spectral line: its spectral
    step fails with that reason and the steps that do not need it go on)."""
    out = tmp_path / "cal"
    rc = main(
        [
            "calibrate",
            "all",
            "--config",
            str(SMALL),
            "--out-dir",
            str(out),
            "--json",
            "--steps",
            "geometry,white,spectral,gauge",
        ]
    )
    report = json.loads(capsys.readouterr().out)
    steps = {s["name"]: s for s in report["steps"]}
    assert (
        rc == 1
        and steps["spectral"]["status"] == "failed"
        and "emission lines" in steps["spectral"]["error"]
    )
    assert steps["gauge"]["status"] == "ok"
    g = steps["gauge"]["figures"]
    assert g["rms_u_px"] < 0.3 and 0 < g["sigma_focal_length_px"] < 5
    assert len(g["sigma_depth_to_camera_mm"]) == 3
    cal = json.loads((out / "calibration-small.json").read_text())
    assert cal["uncertainty"]["focal_length_px"] == g["sigma_focal_length_px"]
