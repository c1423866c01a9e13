"""Crash-safe recording (issue 8): the disk filling up while recording and SIGKILL mid-scan
lose nothing that was flushed; the station ends safe; ``recover`` makes the file whole."""

from __future__ import annotations

from pathlib import Path

import pytest


from drivers.sim.timeloop import run  # noqa: E402
from plantfuse_station.acquisition import recorder as recorder_mod  # noqa: E402
from plantfuse_station.acquisition.capture import capture_async  # noqa: E402
from plantfuse_station.config import load_station  # noqa: E402
from plantfuse_station.recordings.salvage import open_mcap, scan
from plantfuse_station.recordings.recover import recover
from plantfuse_station.acquisition.station import build_station
from tests.fakes.devices import wrap_station, world_is_safe
from tests.fakes.disk import disk_fills_after
from tests.fakes.flushes import FlushCounter
from tests.fakes.kill import kill_mid_scan

CONFIGS = Path(__file__).parent / "configs"
LINE = "/line_camera/line"


def line_sequences(path) -> list[int]:
    with open_mcap(path) as src:
        return [m.sequence for _s, _c, m in src.iter_messages(topics={LINE})]


def test_disk_full_while_recording(monkeypatch, tmp_path):
    """ENOSPC part-way through the scan: the capture fails naming the cause, the station is
    safe, and every line flushed before the disk filled is readable. Paced in real time (about
    2 s), because the recorder flushes on a real-time interval; the disk fills 3 kB after the
    flush that made the 10th line durable, i.e. in the middle of the scan."""
    cfg = load_station(CONFIGS / "faults_pushbroom.yaml")
    holder: dict[str, list] = {"disks": []}

    def fill_up(n_lines: int) -> None:
        if n_lines >= 10:
            for d in holder["disks"]:
                d.capacity = min(d.capacity, d.written + 3000)

    flushes = FlushCounter(on_flush=fill_up).install(monkeypatch.setattr)

    async def main():
        st = build_station(cfg)
        wrap_station(st)
        res = await capture_async(cfg, "p1", tmp_path, process=False, station=st)
        return res, world_is_safe(st.world)

    with disk_fills_after(monkeypatch, recorder_mod, 1 << 40) as disks:
        holder["disks"] = disks  # filled in when the recorder opens its file
        res, unsafe = run(main(), virtual=False)
    assert disks and disks[0].failures >= 1
    o = res.outcome
    assert o.outcome == "failed" and "No space left on device" in o.reason, o.reason
    assert unsafe == []
    rep = scan(res.mcap_path)
    assert not rep.complete
    readable = line_sequences(res.mcap_path)
    assert flushes.lines_flushed >= 10
    assert len(readable) >= flushes.lines_flushed  # 0 lines lost of those flushed
    assert o.lines_expected > len(readable)  # the disk really filled mid-scan
    fixed = recover(res.mcap_path)
    assert fixed.messages_written == rep.total_messages and scan(fixed.output).clean


@pytest.mark.parametrize("delay_s", [0.013])
def test_sigkill_mid_scan_loses_nothing_flushed(tmp_path, delay_s):
    """A real-time capture in a child process, SIGKILLed mid-scan (mid-chunk): lines readable /
    lines flushed before the kill = 1.0, and recover writes a complete file with all of them."""
    res = kill_mid_scan(
        CONFIGS / "faults_kill.yaml", tmp_path, kill_after_lines=15, delay_s=delay_s
    )
    assert res.returncode == -9
    assert res.flushed_lines >= 15 and res.ratio == 1.0
    assert res.readable_sequences == sorted(set(res.readable_sequences))  # in order, none twice
    assert not res.report.complete
    fixed = recover(res.mcap)
    assert line_sequences(fixed.output) == res.readable_sequences
    assert scan(fixed.output).clean
