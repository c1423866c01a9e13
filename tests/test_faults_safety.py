"""The fault-injecting device wrappers do what they claim, and the station's make-safe gets
the simulated world safe (lamps off, stage at rest) through stuck relays and vanished ports.
Everything runs on virtual time."""

from __future__ import annotations

import asyncio
from pathlib import Path

import pytest

from drivers.errors import DeviceDisconnected, DeviceFault, DeviceTimeout
from drivers.sim.timeloop import run
from plantfuse_station.config import load_station
from plantfuse_station.acquisition.retry import with_retries
from plantfuse_station.acquisition.safety import make_safe_all
from plantfuse_station.acquisition.station import build_station
from tests.fakes.devices import wrap_station, world_is_safe

CFG = Path(__file__).parent / "configs" / "faults_pushbroom.yaml"


def station():
    """The faults station as the capture path runs it: retry proxies in front of fault wrappers
    in front of the sim devices."""
    st = build_station(load_station(CFG))
    devs = wrap_station(st)
    with_retries(st)
    return st, devs


async def _lit_and_moving(st):
    await st.connect()
    for light in st.lights:
        await light.set_on(True)
    await st.stage.move_to(290.0, speed_mm_s=14.0, wait=False)
    await asyncio.sleep(0.5)
    assert world_is_safe(st.world)  # not safe yet: lamps on, stage moving


# ------------------------------------------------------------------------------ wrappers
def test_line_camera_drops_saturates_and_stalls():
    async def main():
        st, dev = station()
        cam = dev["line_camera"]
        await st.connect()
        await cam.configure(60.0, 12.0)
        cam.drop = {3, 4}
        cam.saturate_from = 6
        cam.stall_after = 9
        got = []
        await cam.start()
        with pytest.raises(DeviceTimeout, match="line_camera: no line within 0.50 s"):
            async for line in cam.lines(timeout=0.5):
                got.append(line)
        await cam.stop()
        idx = [g.index for g in got]
        assert idx[:3] == [0, 1, 2] and 3 not in idx and 4 not in idx and len(got) == 7
        assert all(
            g.saturated_fraction == 1.0 and (g.data == cam.max_dn).all()
            for g in got
            if g.index >= 6
        )
        assert got[0].saturated_fraction < 1.0

    run(main())


def test_depth_no_frame_and_all_invalid():
    async def main():
        st, dev = station()
        d = dev["depth"]
        await st.connect()
        d.no_frame = {0}
        d.all_invalid = {1}
        t0 = asyncio.get_running_loop().time()
        with pytest.raises(DeviceTimeout, match="depth: no depth frame within 2.0 s"):
            await d.capture(timeout=2.0)
        assert asyncio.get_running_loop().time() - t0 == pytest.approx(2.0)
        assert (await d.capture()).valid_fraction == 0.0
        assert (await d.capture()).valid_fraction > 0.1

    run(main())


def test_lamp_that_fails_to_switch():
    async def main():
        st, dev = station()
        await st.connect()
        west = dev["lamp_west"]
        west.fail_on = True
        with pytest.raises(DeviceFault, match="lamp_west: relay did not switch on"):
            await west.set_on(True)
        assert not st.world.lamps["lamp_west"].on
        west.fail_on, west.silent_fail_on = False, True
        await west.set_on(True)
        assert not await west.is_on()  # only a read-back shows it

    run(main())


def test_stage_vanishes_and_comes_back():
    async def main():
        st, dev = station()
        stage = dev["stage"]
        await st.connect()
        stage.vanish_after_polls = 1
        stage.vanish_s = 1.0
        await stage.position()
        with pytest.raises(DeviceDisconnected, match="stage: device vanished"):
            await stage.position()
        await asyncio.sleep(1.0)
        await stage.position()

    run(main())


# ------------------------------------------------------------------------------ make safe
def test_make_safe_clean_station():
    async def main():
        st, _ = station()
        await _lit_and_moving(st)
        msgs = await st.make_safe()
        assert msgs == [] and world_is_safe(st.world) == []

    run(main())


def test_stuck_relay_is_retried_until_off():
    async def main():
        st, dev = station()
        await _lit_and_moving(st)
        dev["lamp_east"].stuck_on_attempts = 3
        t0 = asyncio.get_running_loop().time()
        res = await make_safe_all(st.devices())
        assert world_is_safe(st.world) == []
        assert res.attempts["lamp_east"] == 4 and res.unsafe == []
        # back-off 0.2 + 0.4 + 0.8 s before the 4th attempt
        assert asyncio.get_running_loop().time() - t0 == pytest.approx(1.4, abs=0.1)
        assert any("lamp_east: safe after 4 attempt(s)" in m for m in res.messages())

    run(main())


def test_stage_port_vanished_at_abort_is_reconnected_and_stopped():
    """The serial link drops just as the abort comes: the controller keeps moving; make-safe
    reconnects when the port is back and stops it (it would otherwise run to its limit)."""

    async def main():
        st, dev = station()
        await _lit_and_moving(st)
        dev["stage"].vanish(2.0)
        res = await make_safe_all(st.devices())
        assert world_is_safe(st.world) == [] and res.unsafe == []
        assert res.attempts["stage"] > 1
        assert (
            st.world.stage.position(asyncio.get_running_loop().time()) < 200.0
        )  # stopped, not at the limit

    run(main())


def test_dead_relay_is_reported_and_does_not_hold_up_the_stage():
    async def main():
        st, dev = station()
        await _lit_and_moving(st)
        dev["lamp_west"].stuck_on_attempts = 10_000
        t0 = asyncio.get_running_loop().time()
        res = await make_safe_all(st.devices())
        assert res.unsafe == ["lamp_west"]
        assert world_is_safe(st.world) == ["lamp lamp_west is on"]
        assert any(m.startswith("lamp_west: NOT SAFE after 6 attempt(s)") for m in res.messages())
        # the stage was stopped at once, not after the lamp's back-off
        stop_t = [t for t, e in st.world.events if e == "stage stop"][0]
        assert stop_t - t0 < 0.1

    run(main())


# ------------------------------------------------------------------------------ retries
def test_depth_timeout_is_retried_and_logged():
    async def main():
        st, dev = station()
        await st.connect()
        dev["depth"].no_frame = {0}
        t0 = asyncio.get_running_loop().time()
        frame = await st.depth.capture(timeout=1.0)
        assert frame.valid_fraction > 0.1
        # one 1 s timeout + 0.25 s back-off + the frame period
        assert asyncio.get_running_loop().time() - t0 == pytest.approx(1.25 + 1 / 30, abs=0.01)
        calls = [(e.device, e.call, e.attempt, e.recovered) for e in st.retry_log]
        assert calls == [("depth", "capture", 1, None), ("depth", "capture", 2, True)]
        assert "no depth frame within 1.0 s" in st.retry_log[0].error

    run(main())


def test_depth_without_valid_pixels_fails_after_retries():
    async def main():
        st, dev = station()
        await st.connect()
        dev["depth"].all_invalid = {0, 1, 2}
        with pytest.raises(DeviceFault, match="depth: depth frame has no valid pixel"):
            await st.depth.capture()
        assert [e.recovered for e in st.retry_log] == [None, None, None, False]
        assert dev["depth"].calls == 3

    run(main())


def test_lamp_retried_until_relay_closes():
    async def main():
        st, dev = station()
        await st.connect()
        dev["lamp_west"].fail_on_attempts = 2
        await st.lights[0].set_on(True)
        assert st.world.lamps["lamp_west"].on
        assert [e.attempt for e in st.retry_log] == [1, 2, 3]

    run(main())


def test_stage_read_reconnects_after_the_port_comes_back():
    async def main():
        st, dev = station()
        await st.connect()
        dev["stage"].vanish(0.5)
        x, _ = await st.stage.position()
        assert x == pytest.approx(0.0)
        assert [(e.call, e.recovered) for e in st.retry_log if e.call == "position"][-1] == (
            "position",
            True,
        )

    run(main())


def test_moves_are_not_repeated():
    async def main():
        st, dev = station()
        await st.connect()
        dev["stage"].reject_moves = 1
        with pytest.raises(DeviceFault, match="stage: controller rejected move"):
            await st.stage.move_to(50.0)
        assert st.retry_log == []

    run(main())


def test_hanging_relay_board_is_timed_out_and_reported():
    """A lamp whose every call hangs: make-safe gives up on it after its bounded attempts (each
    timed out), reports it, and the rest of the station is safe long before."""

    async def main():
        st, dev = station()
        await _lit_and_moving(st)
        dev["lamp_east"].hang = True
        loop = asyncio.get_running_loop()
        t0 = loop.time()
        res = await make_safe_all(st.devices())
        elapsed = loop.time() - t0
        assert (
            res.unsafe == ["lamp_east"]
            and "did not return within 5 s" in res.errors["lamp_east"][0]
        )
        assert world_is_safe(st.world) == ["lamp lamp_east is on"]
        assert elapsed < 6 * 5.0 + 6.2 + 1.0  # six 5 s attempts and the back-off, then it returns
        assert [t for t, e in st.world.events if e == "stage stop"][0] - t0 < 0.1

    run(main())
