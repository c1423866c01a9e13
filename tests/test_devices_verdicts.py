"""``devices check`` judges what it measures: rate, lost lines, timestamp source, temperature; figures
rounded with units; FAIL exits non-zero."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from drivers.sim.timeloop import run
from plantfuse_station.acquisition.device_check import DeviceCheck
from plantfuse_station.acquisition.device_verdicts import (
    format_value,
    format_values,
    judge_line_rate,
    judge_temperatures,
    judge_timestamp_source,
)
from plantfuse_station.acquisition.station import build_station
from plantfuse_station.cli import main
from plantfuse_station.config import load_station
from tests.fakes.devices import wrap_station

CONFIGS = Path(__file__).parent / "configs"


def test_the_rate_and_lost_lines_of_the_issue_fail_with_both_reasons() -> None:
    v = judge_line_rate(44.2, 60.0, lost=10, lines=30)
    assert v.status == "fail"
    assert any("44.2 lines/s is 74% of the configured 60 (below 98%)" in r for r in v.failures)
    assert any("10 line(s) lost of 40" in r for r in v.failures)
    assert judge_line_rate(59.5, 60.0, 0, 30).status == "ok"  # 99 %: within
    assert judge_line_rate(58.0, 60.0, 0, 30).status == "fail"  # 96.7 %
    assert judge_line_rate(60.0, 60.0, 1, 30).status == "fail"


def test_timestamp_sources_a_capture_cannot_trust_warn() -> None:
    assert judge_timestamp_source("device").status == "ok"
    assert judge_timestamp_source("hardware_clock").status == "ok"
    v = judge_timestamp_source("host_arrival_minus_exposure")
    assert v.status == "warn" and "no device clock" in v.warnings[0]
    assert judge_timestamp_source("system_time").status == "warn"
    assert judge_timestamp_source("sundial").status == "warn"
    assert judge_timestamp_source(None).status == "ok"  # nothing claimed, nothing judged


def test_temperatures_outside_the_datasheet_range_fail() -> None:
    values = {"asic_temperature_c": 71.25, "projector_temperature_c": 40.0, "link": "open"}
    v = judge_temperatures(values, (0.0, 60.0))
    assert v.status == "fail" and v.failures == [
        "asic temperature 71.2 °C outside the datasheet range 0..60 °C"
    ]
    assert (
        judge_temperatures(values, None).status == "ok"
    )  # no range in the station file: shown, not judged
    assert judge_temperatures({"temperature_c": None}, (0.0, 50.0)).status == "ok"


def test_figures_are_rounded_with_units_and_missing_ones_said_in_words() -> None:
    text = format_values(
        {
            "round_trip_s": 0.0054244509999534785,
            "temperature_c": None,
            "protocol_errors": 0,
            "warnings": ["WR"],
            "asic_temperature_c": 41.23456,
        }
    )
    assert (
        text
        == "round trip 5.4 ms, temperature not reported, protocol errors 0, warnings WR, asic temperature 41.2 °C"
    )
    assert "None" not in text and "0.00542" not in text
    assert format_value("settle_s", 2.5) == "2.50 s" and format_value("ratio", 0.123456) == "0.1235"


@pytest.fixture
def sim_cfg():
    return load_station(CONFIGS / "daemon_pushbroom.yaml")


def _check(cfg, arm=None):
    station = build_station(cfg)
    if arm is not None:
        arm(wrap_station(station))

    async def main_():
        try:
            return await DeviceCheck(station, timeout_s=5.0).run()
        finally:
            await station.close()

    return {(r.device, r.check): r for r in run(main_())}


def test_a_healthy_simulated_station_is_all_ok(sim_cfg) -> None:
    by = _check(sim_cfg)
    assert all(r.status == "ok" for r in by.values()), [r for r in by.values() if r.status != "ok"]
    assert "lost 0" in by[("line_camera", "grab lines")].detail


def test_a_camera_that_loses_lines_fails_the_check(sim_cfg) -> None:
    def arm(fakes):
        fakes[
            "line_camera"
        ].drop_every = 4  # every 4th line lost in transport, counted by the camera
        fakes["line_camera"].count_drops = True

    by = _check(sim_cfg, arm)
    row = by[("line_camera", "grab lines")]
    assert row.status == "fail" and not row.ok
    assert re.search(r"FAIL: \d+ line\(s\) lost of \d+", row.detail), row.detail
    assert re.search(r"FAIL: [\d.]+ lines/s is 7\d% of the configured 60", row.detail), row.detail
    assert by[("station", "left safe (lamps off, stage stopped)")].ok


def test_a_sensor_hotter_than_its_datasheet_fails_its_health_row(sim_cfg) -> None:
    from drivers.base import DeviceHealth

    cfg = sim_cfg.model_copy(
        update={
            "devices": sim_cfg.devices.model_copy(
                update={
                    "depth": sim_cfg.devices.depth.model_copy(
                        update={"temperature_range_c": (0.0, 45.0)}
                    )
                }
            )
        }
    )

    def arm(fakes):
        async def hot():
            return DeviceHealth(
                True, "", {"temperature_c": 63.46, "round_trip_s": 0.0054244509999534785}
            )

        fakes["depth"].inner.health = hot

    row = _check(cfg, arm)[("depth", "health")]
    assert row.status == "fail"
    assert row.detail == (
        "temperature 63.5 °C, round trip 5.4 ms; "
        "FAIL: temperature 63.5 °C outside the datasheet range 0..45 °C"
    )
    assert judge_temperatures({"temperature_c": 20.0}, (50.0, 10.0)).failures == [
        "temperature_range_c [50.0, 10.0] is empty: give [low, high] from the datasheet"
    ]


def test_the_cli_exits_zero_when_all_pass_and_refused_on_fail(tmp_path, capsys) -> None:
    assert (
        main(["devices", "check", "--config", str(CONFIGS / "daemon_pushbroom.yaml"), "--json"])
        == 0
    )
    rows = json.loads(capsys.readouterr().out)
    assert {r["status"] for r in rows} == {"ok"}
    assert all("None" not in r["detail"] for r in rows)
    # a lamp that does not exist on the bus: the check fails, the exit code says refused (3)
    bad = tmp_path / "station.yaml"
    text = (
        (CONFIGS / "daemon_pushbroom.yaml")
        .read_text()
        .replace("kind: sim_tof", "kind: realsense\n    serial_number: 'NO-SUCH-0000'")
    )
    bad.write_text(text)
    rc = main(["devices", "check", "--config", str(bad)])
    out = capsys.readouterr().out
    assert rc == 3, out
    assert "FAIL" in out and re.search(r"\d+ of \d+ checks ok, \d+ WARN, [1-9]\d* FAIL", out)
