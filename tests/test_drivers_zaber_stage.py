"""The real Zaber driver against the simulated controller, byte for byte through a pseudo-terminal,
on virtual time."""

from __future__ import annotations

import asyncio
import contextlib
import gc
import os
import time
import warnings

import numpy as np
import pytest

from drivers.clock import loop_time_of_ns
from drivers.errors import DeviceDisconnected, DeviceFault, DeviceTimeout, ProtocolError
from drivers.sim.mechanics import AxisMechanics
from drivers.sim.timeloop import run
from drivers.sim.zaber_controller import SimZaberController, announce_writes
from drivers.zaber.stage import ZaberLinearStage, ZaberRotationStage

MM_PER_USTEP = 0.000047625


@contextlib.asynccontextmanager
async def rig(
    position0: float = 50.0,
    noise: float = 0.0,
    travel=(0.0, 300.0),
    max_speed: float = 50.0,
    **stage_kw,
):
    mech = AxisMechanics(travel[0], travel[1], 50.0, 200.0, position0=position0)
    ctl = SimZaberController(mech, MM_PER_USTEP, position_noise=noise, rng=np.random.default_rng(1))
    port = ctl.start()
    stage = ZaberLinearStage(
        "stage",
        port,
        mm_per_microstep=MM_PER_USTEP,
        travel_mm=travel,
        max_speed_mm_s=max_speed,
        accel_mm_s2=200.0,
        timeout_s=1.0,
        **stage_kw,
    )
    announce_writes(stage)  # same-loop peer: hold the clock for bytes in flight
    await stage.connect()
    try:
        yield mech, ctl, stage
    finally:
        await stage.close()
        ctl.close()


def now() -> float:
    return asyncio.get_running_loop().time()


def test_connect_describe_and_home():
    async def main():
        async with rig(position0=50.0, max_speed=40.0) as (mech, ctl, stage):
            d = await stage.describe()
            assert d["firmware"] == "7.38" and d["limit_max_ustep"] == int(300.0 / MM_PER_USTEP)
            assert stage.info["warnings"] == ["WR"]  # not homed yet
            # the station's speed limit was written to the controller (accel was already equal)
            assert ctl.maxspeed == pytest.approx(40.0, rel=1e-5)
            sets = [line for _, line in ctl.received if b" set " in line]
            assert len(sets) == 1 and b"set maxspeed 1376084" in sets[0]
            t0 = now()
            await stage.home()
            elapsed = now() - t0
            # 50 mm trapezoid at 40 mm/s, 200 mm/s^2: 2 x 0.2 s ramps + 42 mm / 40 mm/s cruise
            assert elapsed == pytest.approx(1.45, abs=0.03)
            pos, _ = await stage.position()
            assert pos == 0.0
            assert await stage.axis.warnings() == []
            assert not await stage.is_moving()

    run(main())


def test_move_abs_lands_on_the_microstep():
    async def main():
        async with rig() as (mech, ctl, stage):
            await stage.move_to(123.456)
            pos, stamp = await stage.position()
            assert abs(pos - 123.456) <= MM_PER_USTEP / 2
            assert mech.position(now()) == pytest.approx(pos, abs=1e-9)
            # the travel end falls between microsteps: the driver goes to the last valid one
            await stage.move_to(300.0, speed_mm_s=25.0)
            assert (await stage.position())[0] == pytest.approx(300.0, abs=MM_PER_USTEP)
            sent = [line for _, line in ctl.received if b"move abs" in line]
            assert not any(
                b"set maxspeed" in line for _, line in ctl.received
            )  # already equal: not rewritten
            # per-move speed: 25 mm/s = 524934 microsteps/s = 860052 Zaber speed units
            assert b" move abs 6299212 860052 " in sent[-1]

    run(main())


def test_constant_speed_move_with_position_polls():
    async def main():
        async with rig(position0=20.0) as (mech, ctl, stage):
            speed = 14.04
            await stage.move_at(speed)
            samples = []
            for _ in range(40):  # 20 Hz for 2 s
                await asyncio.sleep(0.05)
                samples.append(await stage.position())
                assert await stage.is_moving()
            pos = np.array([p for p, _ in samples])
            t = np.array([loop_time_of_ns(s) for _, s in samples])
            truth = np.array([mech.position(x) for x in t])
            # the stamp is when the controller read its position: the command's wire time
            # into the round trip (not its middle, which is late by half the difference of the
            # reply's and the command's wire times, 0.56 ms at 115200 baud: 8 um here)
            err = pos - truth
            assert abs(np.median(err)) < speed * 0.1e-3
            assert np.abs(err).max() < speed * 0.3e-3
            cruise = t > t[0] + 0.2
            fit = np.polyfit(t[cruise], pos[cruise], 1)
            assert fit[0] == pytest.approx(speed, rel=1e-3)
            rtt = stage.axis.last_round_trip_s
            assert 2e-3 < rtt < 8e-3  # bytes on the line at 115200 baud, both directions
            await stage.stop()
            await stage.wait_idle()

    run(main())


def test_stop_mid_move_decelerates_and_flags_interruption():
    async def main():
        async with rig(position0=10.0) as (mech, ctl, stage):
            await stage.move_to(250.0, wait=False)
            await asyncio.sleep(1.0)
            assert await stage.is_moving()
            p0, _ = await stage.position()
            await stage.stop()
            await stage.wait_idle(timeout=2.0)
            p1, _ = await stage.position()
            await asyncio.sleep(0.5)
            p2, _ = await stage.position()
            assert p1 == p2 and 20.0 < p1 < 250.0
            # it ramped down at the configured deceleration: 50^2 / (2 * 200) = 6.25 mm, plus
            # the ~5 ms between the position query and the stop reaching the controller
            assert p1 - p0 == pytest.approx(6.25 + 50 * 0.005, abs=0.2)
            assert "NI" in await stage.axis.warnings()
            await stage.axis.warnings(clear=True)
            assert "NI" not in await stage.axis.warnings()

    run(main())


def test_estop_halts_without_a_ramp():
    async def main():
        async with rig(position0=10.0) as (mech, ctl, stage):
            await stage.move_to(250.0, wait=False)
            await asyncio.sleep(0.5)
            await stage.estop()
            assert not await stage.is_moving()
            p1, _ = await stage.position()
            await asyncio.sleep(0.2)
            assert (await stage.position())[0] == p1
            assert "NI" in await stage.axis.warnings()

    run(main())


def test_rejected_moves_raise_device_fault_naming_reason():
    async def main():
        async with rig(position0=290.0) as (mech, ctl, stage):
            n = len(ctl.received)
            with pytest.raises(DeviceFault, match=r"outside the configured travel"):
                await stage.move_to(301.0)
            assert len(ctl.received) == n  # refused before any byte was sent
            # the controller itself rejects a relative move past limit.max
            with pytest.raises(
                DeviceFault, match=r"stage: device 1 axis 1 rejected 'move rel .*BADDATA"
            ):
                await stage.move_relative(20.0)
            with pytest.raises(DeviceFault, match=r"BADDATA"):
                await stage.axis.ok("move abs 99999999")
            with pytest.raises(DeviceFault, match=r"BADCOMMAND"):
                await stage.axis.ok("levitate")
            assert (await stage.position())[0] == pytest.approx(290.0, abs=MM_PER_USTEP)

    run(main())


def test_wrong_axis_is_rejected_by_the_controller():
    async def main():
        mech = AxisMechanics(0, 300, 50, 200)
        ctl = SimZaberController(mech, MM_PER_USTEP)
        stage = ZaberLinearStage("stage", ctl.start(), axis=2, timeout_s=0.5)
        announce_writes(stage)  # same-loop peer: hold the clock for bytes in flight
        with pytest.raises(DeviceFault, match="BADAXIS"):
            await stage.connect()
        ctl.close()

    run(main())


def test_garbage_bytes_are_survived_by_safe_queries():
    async def main():
        async with rig() as (mech, ctl, stage):
            ctl.inject(b"\x00\xff\x13noise\r\n")
            pos, _ = await stage.position()  # a query is retried after a garbled reply
            assert pos == pytest.approx(50.0, abs=MM_PER_USTEP)
            assert stage.axis.protocol_errors == 1
            # a garbled reply with a bad checksum is caught too
            ctl.inject(b"@01 1 00 OK IDLE -- 0:00\r\n")
            assert await stage.is_moving() is False
            assert stage.axis.protocol_errors == 2
            # so is a reply from another device on the chain
            ctl.inject(b"@02 1 OK IDLE -- 0\r\n")
            assert (await stage.position())[0] == pytest.approx(50.0, abs=MM_PER_USTEP)
            assert stage.axis.protocol_errors == 3

    run(main())


def test_garbage_fails_a_command_that_is_not_safe_to_repeat():
    async def main():
        async with rig() as (mech, ctl, stage):
            ctl.inject(b"\xde\xad\xbe\xef\n")
            with pytest.raises(ProtocolError, match="unknown message type") as e:
                await stage.move_relative(1.0, wait=False)
            assert e.value.raw == b"\xde\xad\xbe\xef"
            # the line resynchronises: the late reply to the failed command is dropped
            await stage.wait_idle()
            assert (await stage.position())[0] == pytest.approx(51.0, abs=MM_PER_USTEP)

    run(main())


def test_reply_timeout_then_recovery():
    async def main():
        async with rig() as (mech, ctl, stage):
            ctl.silent = True
            t0, r0 = now(), time.monotonic()
            with pytest.raises(
                DeviceTimeout,
                match=r"stage: no reply to 'get pos' from device 1 axis 1 within 0.300 s",
            ):
                await stage.position(timeout=0.3)
            assert now() - t0 == pytest.approx(0.3, abs=0.01)
            assert time.monotonic() - r0 < 0.25  # virtual time: the wait costs no real time
            ctl.silent = False
            assert (await stage.position())[0] == pytest.approx(50.0, abs=MM_PER_USTEP)

    run(main())


def test_unaddressed_device_times_out():
    async def main():
        mech = AxisMechanics(0, 300, 50, 200)
        ctl = SimZaberController(mech, MM_PER_USTEP, device=2)
        stage = ZaberLinearStage("stage", ctl.start(), device=1, timeout_s=0.2)
        announce_writes(stage)  # same-loop peer: hold the clock for bytes in flight
        with pytest.raises(DeviceTimeout):
            await stage.connect()
        assert not stage.transport.is_open
        ctl.close()

    run(main())


def test_port_closed_mid_move_raises_disconnected():
    async def main():
        async with rig(position0=10.0) as (mech, ctl, stage):
            asyncio.get_running_loop().call_later(0.5, ctl.hang_up)
            with pytest.raises(DeviceDisconnected, match="stage"):
                await stage.move_to(250.0)
            with pytest.raises(DeviceDisconnected):
                await stage.position()
            await stage.stop()  # make_safe on a vanished port does not raise

    run(main())


def test_fault_flag_during_move_is_reported():
    async def main():
        async with rig(position0=10.0) as (mech, ctl, stage):
            asyncio.get_running_loop().call_later(0.4, ctl.latch_fault, "FS")
            with pytest.raises(DeviceFault, match=r"fault FS \(stalled and stopped\)"):
                await stage.move_to(200.0)
            assert not (await stage.health()).ok
            await stage.stop()  # stopping works on a faulted axis
            await stage.axis.warnings(clear=True)
            assert (await stage.health()).ok

    run(main())


def test_alerts_do_not_disturb_replies():
    async def main():
        async with rig() as (mech, ctl, stage):
            await stage.axis.ok("set comm.alert 1")
            await stage.move_to(60.0)
            await asyncio.sleep(0.01)
            await stage.position()
            assert any(a.status.value == "IDLE" for a in stage.axis.alerts)

    run(main())


def test_reconnect_keeps_position():
    async def main():
        async with rig() as (mech, ctl, stage):
            await stage.move_to(70.0)
            await stage.reconnect()
            assert (await stage.position())[0] == pytest.approx(70.0, abs=MM_PER_USTEP)

    run(main())


def test_position_noise_comes_from_the_controller():
    async def main():
        async with rig(noise=0.01) as (mech, ctl, stage):
            pos = np.array([(await stage.position())[0] for _ in range(200)])
            assert pos.std() == pytest.approx(0.01, rel=0.25)
            assert pos.mean() == pytest.approx(50.0, abs=0.003)

    run(main())


def test_rotation_stage():
    async def main():
        mech = AxisMechanics(-1e9, 1e9, 60.0, 120.0)
        ctl = SimZaberController(mech, 0.000234375)
        rot = ZaberRotationStage(
            "rotation", ctl.start(), deg_per_microstep=0.000234375, timeout_s=0.5
        )
        announce_writes(rot)  # same-loop peer: hold the clock for bytes in flight
        await rot.connect()
        await rot.rotate_to(90.0)
        assert await rot.angle() == pytest.approx(90.0, abs=0.000234375)
        assert mech.position(now()) == pytest.approx(90.0, abs=0.000234375)
        # the motion interface it shares with the linear stage (issue 19)
        await rot.move_to(180.0, speed=30.0, wait=False)
        assert await rot.is_moving()
        await rot.wait_idle(timeout=30.0)
        deg, stamp = await rot.position()
        assert deg == pytest.approx(180.0, abs=0.000234375) and isinstance(stamp, int) and stamp > 0
        await rot.home()
        assert (await rot.position())[0] == pytest.approx(0.0, abs=0.000234375)
        await rot.close()
        ctl.close()

    run(main())


def test_lifecycle_leaks_no_fds_and_warns_nothing():
    async def cycle():
        for _ in range(5):
            async with rig() as (mech, ctl, stage):
                await stage.position()

    before = len(os.listdir("/proc/self/fd"))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        run(cycle())
        gc.collect()
    assert len(os.listdir("/proc/self/fd")) == before
    assert [str(w.message) for w in caught] == []


def test_recovery_after_the_port_vanished():
    from drivers.sim.zaber_controller import SimSerialZaberStage

    async def main():
        mech = AxisMechanics(0.0, 300.0, 50.0, 200.0, position0=10.0)
        ctl = SimZaberController(mech, MM_PER_USTEP)
        stage = SimSerialZaberStage("stage", ctl, travel_mm=(0.0, 300.0), timeout_s=0.5)
        await stage.connect()
        first_port = stage.port
        await stage.move_to(40.0)
        ctl.hang_up()  # cable pulled
        with pytest.raises(DeviceDisconnected):
            await stage.position()
        await stage.reconnect()  # re-plugged: a new pty, same controller and mechanics
        assert (await stage.position())[0] == pytest.approx(40.0, abs=MM_PER_USTEP)
        assert stage.port == ctl.port and first_port is not None
        await stage.close()
        ctl.close()

    run(main())


def test_position_latch_time_from_wire_times():
    from drivers.zaber.stage import position_latch_s

    byte = 10.0 / 115200
    # 19-byte command, 31-byte reply, 1 ms off the wire (driver, USB) shared both ways
    rtt = 50 * byte + 1e-3
    assert position_latch_s(rtt, 19, 31, 115200) == pytest.approx(19 * byte + 0.5e-3)
    # exactly the wire times: read as the command's last byte arrived
    assert position_latch_s(50 * byte, 19, 31, 115200) == pytest.approx(19 * byte)
    # a link faster than its nominal baud rate (a bare pty, USB-native): the middle
    assert position_latch_s(1e-4, 19, 31, 115200) == pytest.approx(0.5e-4)
