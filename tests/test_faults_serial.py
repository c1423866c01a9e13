"""Byte-level serial faults between the real Zaber driver and the simulated controller
(tests/fakes/serial.py sits between the two pseudo-terminals): garbled, dropped and delayed
bytes, a controller fault reply, the adapter vanishing mid-move and coming back. Virtual time."""

from __future__ import annotations

import asyncio

import pytest


from drivers.errors import DeviceDisconnected, DeviceFault, DeviceTimeout, ProtocolError  # noqa: E402
from drivers.sim.mechanics import AxisMechanics  # noqa: E402
from drivers.sim.timeloop import run  # noqa: E402
from drivers.sim.zaber_controller import SimZaberController, announce_writes  # noqa: E402
from drivers.zaber.stage import ZaberLinearStage  # noqa: E402
from plantfuse_station.acquisition.retry import RetryingLinearStage, RetryPolicy  # noqa: E402
from plantfuse_station.acquisition.safety import make_safe_all  # noqa: E402
from tests.fakes.serial import SerialTap  # noqa: E402

UPM = 0.000047625


async def rig(tmp_path):
    mech = AxisMechanics(0.0, 300.0, 50.0, 200.0, position0=0.0)
    ctl = SimZaberController(mech, UPM)
    tap = SerialTap(ctl.start(), str(tmp_path))
    stage = ZaberLinearStage("stage", tap.start(), timeout_s=0.5)
    announce_writes(stage)  # same-loop peer: hold the clock for bytes in flight
    await stage.connect()
    return mech, ctl, tap, stage


async def teardown(ctl, tap, stage):
    await stage.close()
    tap.close()
    ctl.close()


def test_garbled_reply_is_retried_by_the_driver(tmp_path):
    async def main():
        mech, ctl, tap, stage = await rig(tmp_path)
        tap.garble(1, to="host")
        x, _ = await stage.position()
        assert (
            x == pytest.approx(0.0) and stage.axis.protocol_errors == 1 and tap.garbled["host"] == 1
        )
        await teardown(ctl, tap, stage)

    run(main())


def test_persistent_garbage_is_a_protocol_error_naming_the_stage(tmp_path):
    async def main():
        mech, ctl, tap, stage = await rig(tmp_path)
        tap.garble(10_000, to="host")
        with pytest.raises(ProtocolError, match="^stage: "):
            await stage.position()
        tap.clear()
        await teardown(ctl, tap, stage)

    run(main())


def test_dropped_reply_times_out_then_the_line_recovers(tmp_path):
    async def main():
        mech, ctl, tap, stage = await rig(tmp_path)
        tap.drop(10_000, to="host")
        with pytest.raises(DeviceTimeout, match="^stage: .*no reply"):
            await stage.position(timeout=0.5)
        tap.clear()
        x, _ = await stage.position()
        assert x == pytest.approx(0.0)
        await teardown(ctl, tap, stage)

    run(main())


def test_reply_delayed_past_the_timeout_is_discarded_when_it_comes(tmp_path):
    async def main():
        mech, ctl, tap, stage = await rig(tmp_path)
        tap.delay(0.8, to="host")
        t0 = asyncio.get_running_loop().time()
        with pytest.raises(DeviceTimeout, match="^stage: "):
            await stage.position(timeout=0.5)
        assert asyncio.get_running_loop().time() - t0 == pytest.approx(0.5, abs=0.05)
        tap.clear()
        await asyncio.sleep(0.5)  # the late reply arrives now; it must not answer the next query
        await stage.move_to(10.0, wait=True, timeout=5.0)
        x, _ = await stage.position()
        assert x == pytest.approx(10.0, abs=1e-3)
        await teardown(ctl, tap, stage)

    run(main())


def test_dropped_command_bytes_time_out(tmp_path):
    async def main():
        mech, ctl, tap, stage = await rig(tmp_path)
        tap.drop(4, to="device")  # the controller sees a torn command
        with pytest.raises(DeviceTimeout, match="^stage: "):
            await stage.position(timeout=0.5)
        x, _ = await stage.position()
        assert x == pytest.approx(0.0)
        await teardown(ctl, tap, stage)

    run(main())


def test_controller_fault_reply_is_a_device_fault(tmp_path):
    async def main():
        mech, ctl, tap, stage = await rig(tmp_path)
        await stage.move_to(100.0, wait=False)
        await asyncio.sleep(0.3)
        ctl.latch_fault("FS")  # stalled: the controller halts the axis and flags it
        with pytest.raises(DeviceFault, match="^stage: .*fault"):
            await stage.is_moving()
        await teardown(ctl, tap, stage)

    run(main())


def test_port_vanishes_mid_move_and_comes_back(tmp_path):
    """The USB adapter drops out while the stage moves: reads fail with DeviceDisconnected;
    the retry layer reconnects once it is back; make-safe stops the stage, checked on the
    mechanics (a real controller keeps running its move with no host)."""

    async def main():
        mech, ctl, tap, stage = await rig(tmp_path)
        retrying = RetryingLinearStage(stage, RetryPolicy(attempts=4), [])
        await stage.move_to(250.0, speed_mm_s=20.0, wait=False)
        await asyncio.sleep(0.5)
        tap.vanish()
        with pytest.raises(DeviceDisconnected, match="^stage: "):
            await stage.position()
        asyncio.get_running_loop().call_later(0.6, tap.come_back)
        x, _ = await retrying.position()
        assert 10.0 < x < 250.0
        assert [e.recovered for e in retrying.log][-1] is True
        tap.vanish()
        asyncio.get_running_loop().call_later(1.0, tap.come_back)
        res = await make_safe_all([retrying])
        t = asyncio.get_running_loop().time()
        assert res.unsafe == [] and res.attempts["stage"] > 1
        assert not mech.busy(t) and mech.position(t) < 250.0
        await teardown(ctl, tap, stage)

    run(main())


# ------------------------------------------------------------------------------ whole captures
def _serial_capture(tmp_path, arm):
    """One capture on the serial-stage station with the tap in the line; ``arm(tap, ctl)`` is
    called once the scan is under way (the stage cruising)."""
    from pathlib import Path

    from plantfuse_station.acquisition.capture import capture_async
    from plantfuse_station.config import load_station
    from plantfuse_station.acquisition.station import build_station
    from tests.fakes.devices import world_is_safe
    from tests.fakes.serial import tap_serial_stage

    cfg = load_station(Path(__file__).parent / "configs" / "faults_serial.yaml")

    async def main():
        st = build_station(cfg)
        tap = await tap_serial_stage(st)
        loop = asyncio.get_running_loop()

        async def watch():
            while (
                abs(st.world.stage.velocity(loop.time())) < 10.0
                or st.world.stage.position(loop.time()) < 112
            ):
                await asyncio.sleep(0.01)
            arm(tap)

        w = loop.create_task(watch())
        res = await capture_async(cfg, "plant-1", tmp_path, process=False, station=st)
        w.cancel()
        return res, world_is_safe(st.world), st

    return run(main())


def test_capture_rides_through_a_garbled_reply(tmp_path):
    res, unsafe, st = _serial_capture(tmp_path, lambda tap: tap.garble(1, to="host"))
    assert unsafe == [] and res.outcome.outcome == "completed", res.outcome.reason


def test_capture_fails_safe_when_the_port_vanishes_mid_scan(tmp_path):
    """The adapter drops out mid-scan for 2 s: the capture fails naming the stage; make-safe
    reconnects when it is back and stops the stage (checked on the simulated mechanics)."""

    def arm(tap):
        tap.vanish()
        asyncio.get_running_loop().call_later(2.0, tap.come_back)

    res, unsafe, st = _serial_capture(tmp_path, arm)
    o = res.outcome
    assert unsafe == []
    assert o.outcome == "failed" and "stage" in o.reason and o.fault_device == "stage", o.reason
