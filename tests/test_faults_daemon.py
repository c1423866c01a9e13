"""Behaviour for each fault (issue 8): one capture per fault on the simulated station (virtual
time), faults injected by tests/fakes/devices.py. For every fault: the outcome is marked
(completed / incomplete with counts / failed), a failure names the device and what happened,
the recording holds the fault (event + outcome metadata), and afterwards the simulated world is
safe -- every lamp off, the stage at rest -- checked on the physics, not on the drivers."""

from __future__ import annotations

import json
from pathlib import Path

import pytest


from drivers.sim.timeloop import run  # noqa: E402
from plantfuse_station.acquisition.capture import capture_async  # noqa: E402
from plantfuse_station.config import load_station  # noqa: E402
from plantfuse_station.recordings.salvage import open_mcap  # noqa: E402
from plantfuse_station.acquisition.station import build_station  # noqa: E402
from tests.fakes.devices import wrap_station, world_is_safe  # noqa: E402

CFG = load_station(Path(__file__).parent / "configs" / "faults_pushbroom.yaml")
SNAP = load_station(Path(__file__).parent / "configs" / "faults_snapshot.yaml")


def _set(**attrs):
    def arm(devs):
        for key, value in attrs.items():
            dev, attr = key.split("__")
            setattr(devs[dev], attr, value)

    return arm


# name -> (arm, outcomes allowed, words in the reason, event that must be in the recording)
CASES = {
    "no fault": (_set(), {"completed"}, [], "done"),
    "camera drops lines": (
        _set(line_camera__drop_every=5),
        {"incomplete"},
        ["line_camera:", "lost in transport"],
        "scan_done",
    ),
    "camera stalls": (
        _set(line_camera__stall_after=12),
        {"incomplete", "failed"},
        ["line_camera"],
        "outcome",
    ),
    "camera saturates": (_set(line_camera__saturate_from=10), {"completed"}, [], "saturation"),
    "camera vanishes": (
        _set(line_camera__vanish_after=10),
        {"failed"},
        ["DeviceDisconnected", "line_camera: device vanished"],
        "fault",
    ),
    "depth timeout once": (
        lambda d: setattr(d["depth"], "no_frame", {0}),
        {"completed"},
        [],
        "device_retry",
    ),
    "depth gives no frame": (
        lambda d: setattr(d["depth"], "no_frame", set(range(50))),
        {"failed"},
        ["DeviceTimeout", "depth: no depth frame within"],
        "fault",
    ),
    "depth all invalid": (
        lambda d: setattr(d["depth"], "all_invalid", set(range(50))),
        {"failed"},
        ["depth: depth frame has no valid pixel"],
        "fault",
    ),
    "lamp fails once": (_set(lamp_east__fail_on_attempts=1), {"completed"}, [], "device_retry"),
    "lamp fails to switch on": (
        _set(lamp_east__fail_on=True),
        {"failed"},
        ["DeviceFault", "lamp_east: relay did not switch on"],
        "fault",
    ),
    "lamp relay sticks on": (
        _set(lamp_west__stuck_on_attempts=4),
        {"failed"},
        ["lamp_west: relay did not switch off"],
        "fault",
    ),
    "stage rejects move": (
        _set(stage__reject_moves=1),
        {"failed"},
        ["stage: controller rejected move"],
        "fault",
    ),
    "stage port vanishes briefly": (
        _set(stage__vanish_after_polls=8, stage__vanish_s=0.5),
        {"completed"},
        [],
        "device_retry",
    ),
    "stage port vanishes": (
        _set(stage__vanish_after_polls=8, stage__vanish_s=3.0),
        {"failed"},
        ["DeviceDisconnected", "stage: device vanished"],
        "fault",
    ),
}


def capture_with(arm, tmp_path, cfg=CFG):
    async def main():
        st = build_station(cfg)
        devs = wrap_station(st)
        arm(devs)
        res = await capture_async(cfg, "plant-1", tmp_path, process=False, station=st)
        return res, world_is_safe(st.world), st

    return run(main())


def recorded(path):
    events, meta = [], {}
    with open_mcap(path) as src:
        for rec in src.records():
            if isinstance(rec, tuple) and rec[0].topic == "/capture/events":
                events.append(json.loads(rec[1].data))
            elif type(rec).__name__ == "Metadata":
                meta[rec.name] = dict(rec.metadata)
        return events, meta, src.report


SNAPSHOT_CASES = {
    "snapshot: no fault": (_set(), {"completed"}, [], "done"),
    "snapshot: frame timeout once": (
        lambda d: setattr(d["snapshot_camera"], "no_frame", {1}),
        {"completed"},
        [],
        "device_retry",
    ),
    "snapshot: camera gives no frame": (
        lambda d: setattr(d["snapshot_camera"], "no_frame", set(range(50))),
        {"failed"},
        ["snapshot_camera: no frame within"],
        "fault",
    ),
    "snapshot: holder rejects rotation": (
        _set(rotation__reject_moves=1),
        {"failed"},
        ["rotation: controller rejected rotation"],
        "fault",
    ),
    "snapshot: rgbd all invalid": (
        lambda d: setattr(d["depth"], "all_invalid", set(range(50))),
        {"failed"},
        ["depth: depth frame has no valid pixel"],
        "fault",
    ),
    "snapshot: lamp fails to switch on": (
        _set(halogen__fail_on=True),
        {"failed"},
        ["halogen: relay did not switch on"],
        "fault",
    ),
}
ALL_CASES = {**CASES, **SNAPSHOT_CASES}


@pytest.mark.parametrize("name", list(ALL_CASES))
def test_fault_behaviour(name, tmp_path):
    arm, outcomes, words, event = ALL_CASES[name]
    res, unsafe, st = capture_with(arm, tmp_path, SNAP if name.startswith("snapshot") else CFG)
    o = res.outcome
    assert unsafe == [], f"{name}: world not safe after the capture: {unsafe}"
    assert o.outcome in outcomes, f"{name}: {o.outcome} {o.reason}"
    for w in words:
        assert w in o.reason, f"{name}: {w!r} not in {o.reason!r}"
    events, meta, report = recorded(res.mcap_path)
    assert report.complete, f"{name}: the recording was not closed cleanly: {report.describe()}"
    kinds = [e["event"] for e in events]
    assert event in kinds, f"{name}: no {event!r} event in {kinds}"
    assert meta["outcome"]["outcome"] == o.outcome and meta["outcome"]["reason"] == o.reason
    if o.outcome == "failed":
        fault = [e for e in events if e["event"] == "fault"][0]
        assert fault["device"] == o.fault_device and fault["device"] in o.reason
    if event == "device_retry":
        assert o.device_retries_recovered >= 1


def test_incomplete_outcome_has_counts(tmp_path):
    res, unsafe, _ = capture_with(_set(line_camera__drop_every=4), tmp_path)
    o = res.outcome
    assert o.outcome == "incomplete" and unsafe == []
    assert o.lines_lost > 0 and o.lines_in_scan < o.lines_expected
    assert f"{o.lines_in_scan} of {o.lines_expected} expected lines" in o.reason


def test_saturation_is_a_warning_naming_the_camera(tmp_path):
    res, _, _ = capture_with(_set(line_camera__saturate_from=0), tmp_path)
    o = res.outcome
    assert o.outcome == "completed" and o.lines_saturated == o.lines_recorded > 0
    assert any(w.startswith("line_camera:") and "saturated" in w for w in o.warnings)


def test_stuck_relay_is_switched_off_by_make_safe_retries(tmp_path):
    res, unsafe, _ = capture_with(_set(lamp_west__stuck_on_attempts=4), tmp_path)
    assert unsafe == []
    assert any(e.startswith("lamp_west: safe after") for e in res.outcome.safe_errors)


@pytest.mark.parametrize(
    "field,value,words",
    [
        ("line_pixels", 782, "'line_pixels' is 782"),
        ("station_id", "pushbroom-sim-01", "for station 'pushbroom-sim-01'"),
    ],
)
def test_calibration_for_other_optics_or_station_is_not_used(tmp_path, field, value, words):
    """The capture still runs (the raw data are worth keeping), but the calibration is not
    attached and the outcome says why; with require_calibration the capture is refused."""
    import yaml

    from plantfuse_station.config import parse_station
    from tests.test_faults_badinput import good_calibration

    cal = {**good_calibration(), field: value}
    cal_path = tmp_path / "cal.json"
    cal_path.write_text(json.dumps(cal))
    data = yaml.safe_load((Path(__file__).parent / "configs" / "faults_pushbroom.yaml").read_text())
    data["processing"] = {"calibration": str(cal_path), "stages": []}
    cfg = parse_station(data, str(tmp_path / "station.yaml"))

    async def main(c):
        return await capture_async(c, "plant-1", tmp_path, process=False, station=build_station(c))

    o = run(main(cfg)).outcome
    assert o.outcome == "completed" and words in o.calibration_problem and o.calibration == ""
    data["processing"]["require_calibration"] = True
    o = run(main(parse_station(data, str(tmp_path / "station.yaml")))).outcome
    assert o.outcome == "refused" and words in o.reason
