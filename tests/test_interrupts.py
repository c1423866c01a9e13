"""Issue 14, item 1: interrupts are always safe.

* the root cause of finding 1 (a Ctrl-C that left the station scanning): on Python 3.11
  ``asyncio.wait_for`` loses a cancellation when the awaited ``queue.get()`` has already
  completed, which a backlogged line reader meets almost every time; ``drivers.aio.wait_for``
  never does;
* a line reader that ignores its cancellation no longer keeps the station running;
* the runaway guard and the phase watchdog;
* real signals to a real ``plantfuse capture`` process group (SIGINT, SIGTERM, SIGHUP by
  closing its terminal): exit code 128 + N, the MCAP closed with outcome ``aborted``, the
  signal and the phase, every lamp off, no traceback.
"""

from __future__ import annotations

import asyncio
import fcntl
import json
import os
import select
import signal
import subprocess
import sys
import termios
import time
from pathlib import Path

import pytest

from drivers.aio import wait_for
from drivers.sim.timeloop import run
from plantfuse_station.acquisition.capture import capture_async
from plantfuse_station.config import load_station
from plantfuse_station.acquisition.station import build_station

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = Path(__file__).parent / "configs"


async def _swallowed(get) -> int:
    """Readers over a full queue cancelled after k = 0..39 loop turns that did not end."""
    swallowed = 0
    for k in range(40):
        q: asyncio.Queue[int] = asyncio.Queue()
        for i in range(1000):
            q.put_nowait(i)

        async def reader(queue: asyncio.Queue[int]) -> None:
            while True:
                await get(queue)

        t = asyncio.ensure_future(reader(q))
        for _ in range(k):
            await asyncio.sleep(0)
        t.cancel()
        for _ in range(20):
            await asyncio.sleep(0)
        swallowed += not t.done()
        while not t.done():
            t.cancel()
            for _ in range(3):
                await asyncio.sleep(0)
        await asyncio.gather(t, return_exceptions=True)
    return swallowed


def test_wait_for_never_loses_a_cancellation():
    async def ours(q):
        return await wait_for(q.get(), 1.0)

    async def stock(q):
        return await asyncio.wait_for(q.get(), 1.0)

    async def main():
        return await _swallowed(ours), await _swallowed(stock)

    mine, theirs = asyncio.run(main())
    assert mine == 0
    if sys.version_info < (3, 12):  # the CPython bug (gh-86296) behind finding 1
        assert theirs > 20


def test_wait_for_times_out():
    async def main():
        with pytest.raises(TimeoutError):
            await wait_for(asyncio.sleep(10), 0.05)
        return await wait_for(asyncio.sleep(0, "x"), 1.0)

    assert asyncio.run(main()) == "x"


def _lamps_off(station) -> bool:
    return not any(lamp.on for lamp in station.world.lamps.values())


def _small():
    return load_station(CONFIGS / "faults_kill.yaml")


def test_a_reader_that_ignores_cancel_does_not_keep_the_station_scanning(tmp_path):
    """The shape of finding 1 whatever the cause: the line reader swallows its cancellation."""
    cfg = _small()
    station = build_station(cfg)
    cam = station.line_camera
    real_lines = cam.lines

    async def stubborn(timeout: float = 1.0):
        it = real_lines(timeout)
        while True:
            try:
                yield await it.__anext__()
            except asyncio.CancelledError:
                continue  # as asyncio.wait_for did on 3.11

    cam.lines = stubborn  # type: ignore[method-assign]

    async def main():
        loop = asyncio.get_running_loop()
        task = asyncio.ensure_future(
            capture_async(cfg, "stubborn", tmp_path, process=False, station=station)
        )
        while cam._task is None:  # the scan started
            await asyncio.sleep(0.05)
        await asyncio.sleep(1.0)
        t0 = loop.time()
        task.cancel("SIGINT")
        res = await asyncio.wait_for(task, 30.0)
        return res, loop.time() - t0

    res, took = run(main())
    o = res.outcome
    assert o.outcome == "aborted" and o.signal == "SIGINT" and o.phase in ("run-up", "scan")
    assert took < 2.0
    assert _lamps_off(station) and cam._task is None  # the camera stopped streaming
    assert o.lines_recorded <= o.lines_max


@pytest.mark.parametrize("moment_s", [0.0, 0.3, 1.0, 2.2, 2.45, 2.6, 3.3, 4.2, 5.0, 6.0])
def test_cancel_at_any_moment_ends_safe_with_the_phase(tmp_path, moment_s):
    cfg = _small()
    station = build_station(cfg)

    async def main():
        task = asyncio.ensure_future(
            capture_async(cfg, "any", tmp_path, process=False, station=station)
        )
        await asyncio.sleep(moment_s)
        task.cancel("SIGTERM")
        return await asyncio.wait_for(task, 30.0)

    res = run(main())
    o = res.outcome
    assert _lamps_off(station)
    if o.outcome == "aborted":
        assert o.signal == "SIGTERM" and o.phase
        if res.mcap_path is not None:
            from plantfuse_station.recordings.inspect import inspect_capture

            assert inspect_capture(res.mcap_path)["outcome"] == "aborted"
    else:
        assert o.outcome == "completed"  # the cancel came after the acquisition


def _holder_still(station) -> bool:
    return not station.world.rotation.busy(asyncio.get_event_loop().time())


@pytest.mark.parametrize("frames_done", [0, 1, 4, 7])
def test_cancel_during_the_snapshot_dark_frames_ends_safe(tmp_path, frames_done):
    """The snapshot capture's dark phase (lamps off, before the views), cancelled after
    ``frames_done`` of its 8 frames: aborted in phase dark, lamps off, holder still, the file closed
    with the frames it had."""
    from plantfuse_station.recordings import schemas
    from plantfuse_station.recordings.inspect import inspect_capture
    from plantfuse_station.recordings.replay import iter_messages

    cfg = load_station(CONFIGS / "faults_snapshot.yaml")
    assert cfg.capture.dark_frames == 8
    station = build_station(cfg)
    cam = station.snapshot_camera
    real_capture = cam.capture
    reached = asyncio.Event()
    calls = 0

    async def counted(integration_ms, timeout=5.0):
        nonlocal calls
        if calls == frames_done:
            reached.set()
        calls += 1
        return await real_capture(integration_ms, timeout)

    cam.capture = counted  # type: ignore[method-assign]

    async def main():
        task = asyncio.ensure_future(
            capture_async(cfg, "dark", tmp_path, process=False, station=station)
        )
        await reached.wait()
        await asyncio.sleep(0.01)  # inside the frame's exposure
        task.cancel("SIGINT")
        res = await asyncio.wait_for(task, 30.0)
        return res, _holder_still(station)

    res, still = run(main())
    o = res.outcome
    assert o.outcome == "aborted" and o.signal == "SIGINT" and o.phase == "dark", (
        o.outcome,
        o.phase,
    )
    assert _lamps_off(station) and still
    assert o.views_recorded == 0 and o.dark_frames == frames_done
    assert inspect_capture(res.mcap_path)["outcome"] == "aborted"
    assert len(list(iter_messages(res.mcap_path, {schemas.TOPIC_SNAPSHOT_DARK}))) == frames_done


@pytest.mark.parametrize("moment_s", [0.0, 0.1, 0.35, 0.45, 0.6, 1.5, 3.0])
def test_cancel_a_snapshot_capture_at_any_moment_ends_safe(tmp_path, moment_s):
    cfg = load_station(CONFIGS / "faults_snapshot.yaml")
    station = build_station(cfg)

    async def main():
        task = asyncio.ensure_future(
            capture_async(cfg, "any", tmp_path, process=False, station=station)
        )
        await asyncio.sleep(moment_s)
        task.cancel("SIGTERM")
        res = await asyncio.wait_for(task, 30.0)
        return res, _holder_still(station)

    res, still = run(main())
    o = res.outcome
    assert _lamps_off(station) and still
    if o.outcome == "aborted":
        assert o.signal == "SIGTERM" and o.phase
    else:
        assert o.outcome == "completed"


def test_runaway_guard_stops_a_stream_beyond_the_plan(tmp_path):
    cfg = _small()
    station = build_station(cfg)
    cam = station.line_camera
    real_configure = cam.configure

    async def fast(
        frame_rate_hz, integration_ms
    ):  # a camera that runs at 4x the rate it was set to
        await real_configure(frame_rate_hz, integration_ms)
        cam.frame_rate_hz = 4 * frame_rate_hz
        cam.integration_ms = integration_ms / 4

    cam.configure = fast  # type: ignore[method-assign]
    res = run(capture_async(cfg, "runaway", tmp_path, process=False, station=station))
    o = res.outcome
    assert o.outcome == "failed" and "runaway scan" in o.reason and o.phase in ("run-up", "scan")
    assert o.lines_recorded == o.lines_max
    assert _lamps_off(station)


def test_watchdog_aborts_a_phase_that_overruns(tmp_path):
    cfg = _small()
    station = build_station(cfg)

    async def stuck(timeout: float = 5.0):
        await asyncio.sleep(3600)

    station.depth.capture = stuck  # type: ignore[method-assign]

    async def main():
        loop = asyncio.get_running_loop()
        t0 = loop.time()
        res = await capture_async(cfg, "stuck", tmp_path, process=False, station=station)
        return res, loop.time() - t0

    res, took = run(main())
    o = res.outcome
    assert (
        o.outcome == "aborted"
        and o.phase == "depth"
        and o.reason.startswith("watchdog: phase depth")
    )
    assert took < 0.5 + 2 / 30 * 3 + 30 + 5
    assert _lamps_off(station)


# ------------------------------------------------------------------ real signals, real process
def _mcap_outcome(out: Path) -> tuple[dict, dict[str, bool]]:
    from mcap.reader import make_reader

    files = sorted(out.glob("*.mcap"))
    assert files, f"no MCAP in {out}"
    outcome: dict = {}
    lamps: dict[str, bool] = {}
    with open(files[0], "rb") as f:
        reader = make_reader(f)
        for meta in reader.iter_metadata():
            if meta.name == "outcome":
                outcome = json.loads(meta.metadata["json"])
        for _, _, msg in reader.iter_messages(topics=["/lights"]):
            d = json.loads(msg.data)
            lamps[d["name"]] = d["on"]
    return outcome, lamps


@pytest.mark.parametrize("sig", ["SIGINT", "SIGTERM", "SIGHUP"])
def test_signal_to_the_process_group_mid_scan(tmp_path, sig):
    """As a terminal does it: the child has the pty as its controlling terminal (live progress
    display on); SIGINT / SIGTERM go to its process group, SIGHUP comes from closing the pty."""
    out = tmp_path / "out"
    cmd = [
        sys.executable,
        "-m",
        "plantfuse_station.cli",
        "capture",
        "--config",
        str(CONFIGS / "faults_kill.yaml"),
        "--plant",
        "sig",
        "--out",
        str(out),
        "--realtime",
        "--no-process",
    ]
    master, slave = os.openpty()
    env = {**os.environ, "PYTHONPATH": str(ROOT), "TERM": "xterm", "COLUMNS": "100"}
    child = subprocess.Popen(
        cmd,
        stdin=slave,
        stdout=slave,
        stderr=slave,
        env=env,
        cwd=ROOT,
        start_new_session=True,
        preexec_fn=lambda: fcntl.ioctl(slave, termios.TIOCSCTTY, 0),
    )
    os.close(slave)
    text = b""
    t0 = time.monotonic()
    try:
        while (
            b"scan " not in text and time.monotonic() - t0 < 60
        ):  # the progress bar reached the scan
            r, _, _ = select.select([master], [], [], 0.2)
            if r:
                text += os.read(master, 65536)
        assert b"scan " in text, text[-2000:]
        time.sleep(0.3)
        t_sig = time.monotonic()
        if sig == "SIGHUP":
            os.close(master)
            master = -1
        else:
            os.killpg(child.pid, getattr(signal, sig))
        while child.poll() is None and time.monotonic() - t_sig < 20:
            if master >= 0:
                r, _, _ = select.select([master], [], [], 0.05)
                if r:
                    try:
                        text += os.read(master, 65536)
                    except OSError:
                        break
            else:
                time.sleep(0.05)
        code = child.wait(timeout=20)
        took = time.monotonic() - t_sig
        if master >= 0:
            while select.select([master], [], [], 0.1)[0]:
                try:
                    chunk = os.read(master, 65536)
                except OSError:
                    break
                if not chunk:
                    break
                text += chunk
    finally:
        if child.poll() is None:
            os.killpg(child.pid, signal.SIGKILL)
        if master >= 0:
            os.close(master)
    assert code == 128 + int(getattr(signal, sig)), text[-2000:]
    assert took < 5.0  # 2 s on a quiet machine; the suite runs beside other work
    outcome, lamps = _mcap_outcome(out)
    assert (
        outcome["outcome"] == "aborted"
        and outcome["signal"] == sig
        and outcome["phase"] in ("run-up", "scan")
    )
    assert lamps and not any(lamps.values())
    assert b"Traceback" not in text
    if sig != "SIGHUP":
        assert f"acquisition aborted in phase {outcome['phase']} ({sig})".encode() in text


def test_cancel_with_a_backlogged_line_reader_in_real_time(tmp_path, monkeypatch):
    """Finding 1 end to end: real time, a line reader slower than the camera (lines queue up,
    as under a busy live display), cancelled mid-scan. On main (aefcc3c) this capture went on
    scanning with the lamps on (3 of 3 runs: the wait_for race); here it ends safe at once."""
    import plantfuse_station.acquisition.recorder as recorder

    cfg = _small()
    station = build_station(cfg)
    image = recorder.Recorder.image

    def slow_image(self, *a, **k):
        time.sleep(0.03)  # 30 ms a line against the camera's 16.7 ms
        return image(self, *a, **k)

    monkeypatch.setattr(recorder.Recorder, "image", slow_image)

    async def main():
        task = asyncio.ensure_future(
            capture_async(cfg, "backlog", tmp_path, process=False, station=station)
        )
        while station.line_camera._task is None:
            await asyncio.sleep(0.02)
        await asyncio.sleep(1.0)
        t0 = time.monotonic()
        task.cancel("SIGINT")
        done, _ = await asyncio.wait({task}, timeout=10.0)
        took = time.monotonic() - t0
        lamps = _lamps_off(station)
        streaming = station.line_camera._task is not None
        if not done:
            task.cancel()
            await asyncio.gather(task, return_exceptions=True)
        return done, took, lamps, streaming, (task.result() if done else None)

    done, took, lamps_off, streaming, res = run(main(), virtual=False)
    assert done, "the capture went on after its cancel (lamps on, camera streaming)"
    assert took < 2.0 and lamps_off and not streaming
    assert (
        res.outcome.outcome == "aborted"
        and res.outcome.signal == "SIGINT"
        and res.outcome.phase in ("run-up", "scan")
    )
