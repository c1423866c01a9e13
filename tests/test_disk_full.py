"""Disk full at any moment, on a real small file system (a tmpfs this test mounts): the capture
stops safe, the MCAP stays complete and readable and says ``disk full`` with the lines it
holds, the lamps-off record and the outcome are written, no logging traceback, exit code 4."""

from __future__ import annotations

import json
import os
import subprocess
import time
from pathlib import Path

import pytest
import yaml
from mcap.reader import make_reader

from benchmarks.bench_night import fill_disk as fill
from plantfuse_station.acquisition.capture import capture_once
from plantfuse_station.acquisition.disk_reserve import DiskFull, DiskReserve, ReservedFile
from plantfuse_station.config import load_station
from plantfuse_station.exit_codes import Exit, capture_exit_code
from plantfuse_station.logs import DiskSafeFileHandler
from plantfuse_station.recordings import schemas

CONFIGS = Path(__file__).parent / "configs"


def _mount(path: Path, size_mb: int) -> None:
    path.mkdir(parents=True, exist_ok=True)
    if os.geteuid() != 0:
        pytest.skip("mounting a tmpfs needs root")
    r = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={size_mb}m", "tmpfs", str(path)],
        capture_output=True,
        text=True,
    )
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {r.stderr.strip()}")


@pytest.fixture
def small_disk(tmp_path):
    disk = tmp_path / "disk"
    _mount(disk, 48)
    try:
        yield disk
    finally:
        subprocess.run(["umount", "-l", str(disk)], capture_output=True)


def _station(tmp_path: Path):
    data = yaml.safe_load((CONFIGS / "daemon_pushbroom.yaml").read_text())
    data["storage"] = {"min_free_mb": 0, "flush_interval_s": 0.05}
    data["processing"]["stages"] = []
    path = tmp_path / "station.yaml"
    path.write_text(yaml.safe_dump(data))
    return load_station(path)


def _messages(mcap: Path) -> dict[str, list]:
    out: dict[str, list] = {}
    with open(mcap, "rb") as f:
        reader = make_reader(f)
        assert reader.get_summary() is not None  # a complete file: summary and footer written
        for _, channel, message in reader.iter_messages():
            out.setdefault(channel.topic, []).append(message)
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    out["__meta__"] = [meta]
    return out


def test_reserve_rewinds_a_partial_write_and_retries(small_disk):
    reserve = DiskReserve(small_disk, 8 << 20).hold()
    f = ReservedFile(open(small_disk / "x.bin", "xb", buffering=0), reserve)
    f.write(b"head")
    filler = fill(small_disk)
    record = bytes(4 << 20)  # larger than what is left: fails half-way, then fits in the reserve
    assert f.write(record) == len(record)
    assert reserve.full.is_set() and not reserve.path.exists()
    assert f.tell() == 4 + len(record) == os.fstat(f.fileno()).st_size
    f.close()
    filler.unlink()


def test_no_room_for_the_reserve_refuses(small_disk):
    fill(small_disk)
    with pytest.raises(DiskFull, match="no room for the recording's reserve"):
        DiskReserve(small_disk, 8 << 20).hold()


def test_log_file_survives_enospc(small_disk, capsys):
    import logging

    h = DiskSafeFileHandler(small_disk / "capture.log")
    log = logging.getLogger("test_disk_full.handler")
    log.addHandler(h)
    log.propagate = False
    try:
        filler = fill(small_disk)
        for k in range(200):
            log.error("record %d %s", k, "x" * 4000)
        assert h.dropped > 0
        filler.unlink()
        log.error("after")
    finally:
        log.removeHandler(h)
        h.close()
    text = (small_disk / "capture.log").read_text()
    assert "log records dropped: disk full" in text and "after" in text
    assert "Logging error" not in capsys.readouterr().err


def test_disk_filling_mid_scan_ends_safe_and_explained(small_disk, tmp_path, capsys):
    cfg = _station(tmp_path)
    state: dict[str, object] = {}

    def progress(phase: str, fraction: float, detail: str = "") -> None:
        if phase == "scan" and fraction > 0.5 and "filler" not in state:
            state["filler"] = fill(small_disk)
            time.sleep(0.3)  # the writer's next flush (every 0.05 s) meets the full disk meanwhile

    res = capture_once(cfg, "D-01", small_disk, process=False, progress=progress)
    o = res.outcome
    assert "filler" in state
    assert o.outcome == "failed" and o.disk_full, (o.outcome, o.reason)
    assert (
        "disk full in phase scan" in o.reason
        and "lines kept" in o.reason
        and "stopped safe" in o.reason
    ), o.reason
    assert 0 < o.lines_recorded < o.lines_expected  # stopped during the scan
    assert capture_exit_code(res.to_dict()) == Exit.ACQUISITION_FAILED
    assert res.processing_outcome == "not requested"
    assert res.mcap_path is not None
    msgs = _messages(res.mcap_path)
    assert (
        len(msgs[schemas.TOPIC_LINE]) == o.lines_recorded > 0
    )  # every line the outcome counts is there
    outcome = json.loads(msgs["__meta__"][0]["outcome"]["json"])
    assert outcome["disk_full"] is True and outcome["lines_recorded"] == o.lines_recorded
    lamps = [json.loads(m.data) for m in msgs[schemas.TOPIC_LIGHTS]]
    assert {lp["name"] for lp in lamps if lp.get("safe") and lp["on"] is False} == {
        "lamp_w",
        "lamp_e",
    }
    err = capsys.readouterr().err
    assert "Logging error" not in err and "Traceback" not in err

    # space back: the next capture runs
    Path(str(state["filler"])).unlink()
    again = capture_once(cfg, "D-02", small_disk, process=False)
    assert again.outcome.outcome == "completed" and not again.outcome.disk_full, (
        again.outcome.reason
    )
    assert not list(small_disk.glob(".plantfuse-reserve-*"))  # every reserve given back


def test_daemon_pauses_its_schedule_on_a_full_disk_and_resumes(small_disk, tmp_path, monkeypatch):
    from datetime import datetime, timezone

    from drivers.sim.timeloop import run
    from plantfuse_station.operation.observer import DaemonObserver
    from plantfuse_station.operation import daemon as daemon_module
    from plantfuse_station.operation.daemon import Daemon
    from plantfuse_station.operation.scheduler import Schedule

    monkeypatch.setattr(daemon_module, "DISK_RECHECK_S", 15.0)
    cfg = _station(tmp_path)
    schedule = Schedule.model_validate(
        {
            "timezone": "UTC",
            "max_wait_s": 60,
            "entries": [{"name": "night", "every": "10s", "plants": ["N-01"]}],
            "retry": {"attempts": 0},
        }
    )
    state: dict[str, object] = {"statuses": []}

    class Night(DaemonObserver):
        def on_progress(self, plant_id, phase, fraction, detail):
            if phase == "scan" and fraction > 0.5 and "filler" not in state:
                state["filler"] = fill(small_disk)
                time.sleep(0.3)

        def on_status(self, status):
            if status.get("paused"):
                state["paused"] = status["paused"]
                state["state"] = status["state"]
            if d.stats.skipped and "filler" in state and "freed" not in state:
                Path(str(state["filler"])).unlink()  # the operator makes room
                state["freed"] = True

    d = Daemon(
        cfg,
        schedule,
        out_dir=small_disk,
        socket=tmp_path / "d.sock",
        status=tmp_path / "st.json",
        process=False,
        max_captures=3,
        observers=[Night()],
    )
    t0 = int(datetime(2026, 6, 1, 22, 0, 0, tzinfo=timezone.utc).timestamp()) * 10**9
    assert run(d.run(), start_wall_ns=t0) == 0
    hist = [h.to_wire() for h in d.history]  # the daemon keeps messages.CaptureRecord
    assert hist[0]["outcome"] == "failed" and "disk full" in hist[0]["reason"]
    assert "disk full" in str(state["paused"]) and state["state"] == "paused"
    assert any(
        "schedule paused: disk full" in s.reason for s in d.skipped
    )  # slots skipped, said why
    assert [h["outcome"] for h in hist[1:]] == [
        "completed",
        "completed",
    ]  # resumed once room came back
    assert not d.paused
    assert not any(lamp.on for lamp in d.station.world.lamps.values())


def test_no_room_for_the_reserve_refuses_the_capture_before_anything_moves(small_disk, tmp_path):
    cfg = _station(tmp_path)
    filler = fill(small_disk)
    os.truncate(
        filler, filler.stat().st_size - (4 << 20)
    )  # room for the capture, not for its reserve
    res = capture_once(cfg, "D-03", small_disk, process=False)
    o = res.outcome
    assert o.outcome == "refused" and "the recording's reserve" in o.reason, (
        o.reason
    )  # preflight counts it
    assert res.mcap_path is None and not list(small_disk.glob("*.mcap"))
    assert capture_exit_code(res.to_dict()) == Exit.REFUSED
