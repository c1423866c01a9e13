"""The pylon drivers against pylon's own camera emulation (PYLON_CAMEMU): the real SDK, node
map and stream grabber; real time (the SDK's threads do not run on the simulation's clock)."""

from __future__ import annotations

import asyncio
import os
import sys
import time

import numpy as np
import pytest

os.environ["PYLON_CAMEMU"] = str(max(3, int(os.environ.get("PYLON_CAMEMU", "0") or 0)))

from drivers.errors import DeviceDisconnected, DeviceTimeout, MissingDriverExtra  # noqa: E402
from drivers.pylon import PylonLineCamera, PylonSnapshotCamera, load_wavelengths  # noqa: E402
from plantfuse_station.config import PylonLineCameraConfig, PylonSnapshotConfig  # noqa: E402

POSE = {"position_mm": (0.0, 0.0, 700.0), "rotation_deg": (180.0, 0.0, 0.0)}


def line_cfg(**kw) -> PylonLineCameraConfig:
    base = dict(
        kind="pylon",
        emulation=True,
        serial_number="0815-0000",
        pixels=782,
        bands={"start_nm": 400, "stop_nm": 1000, "count": 582},
        frame_rate_hz=60.0,
        integration_ms=12.0,
        bit_depth=12,
        pixel_format="Mono12",
        test_image="Testimage1",
        pose=POSE,
        optics={"focal_length_px": 2710, "principal_point_px": 388},
    )
    base.update(kw)
    return PylonLineCameraConfig(**base)


def test_test_pattern_decoded_in_every_mono_format():
    """Testimage1 is (row + col) mod 256 scaled to the format's depth: Mono8/12/16 decode to
    the same pattern at 8, 12 and 16 bits, and a line frame is (pixels, bands): transposed."""

    async def grab(fmt: str, bits: int):
        cam = PylonLineCamera(
            "cam",
            line_cfg(
                pixels=64,
                bands={"start_nm": 400, "stop_nm": 1000, "count": 48},
                pixel_format=fmt,
                bit_depth=bits,
            ),
        )
        await cam.connect()
        try:
            await cam.start()
            async for line in cam.lines(timeout=2.0):
                return line
        finally:
            await cam.close()

    rows, cols = np.mgrid[0:48, 0:64]
    pattern = (rows + cols) % 256
    for fmt, bits in [("Mono8", 8), ("Mono12", 12), ("Mono16", 16)]:
        line = asyncio.run(grab(fmt, bits))
        assert line.data.dtype == np.uint16 and line.data.shape == (64, 48)
        np.testing.assert_array_equal(line.data, (pattern << (bits - 8)).T, err_msg=fmt)


def test_free_run_at_the_configured_rate_with_no_loss():
    """30 Hz, not the emulator's default 100: a rate that was not written shows. (The emulation
    slows down when the host is loaded; the benchmark measures the 60 Hz ratio.)"""

    async def main():
        cam = PylonLineCamera("line_camera", line_cfg(frame_rate_hz=30.0, integration_ms=5.0))
        await cam.connect()
        try:
            await cam.start()
            got, t0 = [], None
            async for line in cam.lines(timeout=2.0):
                t0 = t0 or time.monotonic()
                got.append(line)
                if time.monotonic() - t0 > 2.0:
                    break
            await cam.stop()
            return got, time.monotonic() - t0, cam.dropped_lines, await cam.describe()
        finally:
            await cam.close()

    lines, elapsed, dropped, desc = asyncio.run(main())
    rate = (len(lines) - 1) / elapsed
    assert 0.75 * 30.0 < rate < 1.05 * 30.0, f"{rate:.1f} fps"
    assert dropped == 0
    idx = [ln.index for ln in lines]
    assert idx == list(range(idx[0], idx[0] + len(idx)))
    assert all(ln.data.shape == (782, 582) for ln in lines[:3])
    # the emulator's TimeStamp is 0: stamped at arrival minus the exposure, and said so
    assert desc["timestamp_source"] == "host_arrival_minus_exposure"
    assert desc["serial_number"] == "0815-0000" and desc["pixel_format"] == "Mono12"
    gaps = np.diff([ln.timestamp_ns for ln in lines]) / 1e9
    assert 0.9 / 30 < np.median(gaps) < 1.3 / 30


def test_software_trigger_keeps_the_rate_and_stamps_the_trigger():
    """Triggers on an absolute schedule at 20 Hz: every slot is a line or a counted miss, and a
    line is stamped at its trigger."""

    async def main():
        cam = PylonLineCamera(
            "line_camera", line_cfg(trigger="software", frame_rate_hz=20.0, integration_ms=5.0)
        )
        await cam.connect()
        try:
            await cam.start()
            got = []
            t0 = time.monotonic()
            async for line in cam.lines(timeout=2.0):
                got.append(line)
                if time.monotonic() - t0 > 2.5:
                    break
            await cam.stop()
            return got, cam.grabber.missed_triggers, cam.dropped_lines, await cam.describe()
        finally:
            await cam.close()

    lines, missed, dropped, desc = asyncio.run(main())
    assert desc["timestamp_source"] == "host_software_trigger"
    assert dropped == missed and missed < len(lines)
    span = (lines[-1].timestamp_ns - lines[0].timestamp_ns) / 1e9
    slots = round(span * 20.0)
    assert (
        len(lines) - 1 <= slots <= len(lines) - 1 + missed + 1
    )  # no line appears off the schedule
    gaps = np.diff([ln.timestamp_ns for ln in lines]) / 1e9
    assert np.min(gaps) > 0  # a trigger fired late in its slot is stamped late, still in order
    assert np.median(gaps) == pytest.approx(1 / 20, abs=0.01)


def test_failed_buffers_and_overruns_are_counted():
    """Incomplete frames (the emulator's ForceFailedBuffer) come from the SDK statistics; a
    host that does not read fast enough overruns the bounded buffer; both show as index gaps."""

    async def main():
        cam = PylonLineCamera(
            "line_camera",
            line_cfg(
                pixels=128, bands={"start_nm": 400, "stop_nm": 1000, "count": 64}, buffer_lines=4
            ),
        )
        await cam.connect()
        try:
            await cam.start()
            raw = cam.grabber.cam
            raw.ForceFailedBufferCount.Value = 3
            raw.ForceFailedBuffer.Execute()
            idx = []
            async for line in cam.lines(timeout=2.0):
                idx.append(line.index)
                if len(idx) == 12:
                    break
            failed = cam.grabber.incomplete
            await asyncio.sleep(0.5)  # not reading: ~30 frames into a buffer of 4
            async for line in cam.lines(timeout=2.0):
                idx.append(line.index)
                if len(idx) == 20:
                    break
            overruns = cam.grabber.overruns  # those before the 20th line was taken
            await cam.stop()
            return idx, failed, overruns, cam.grabber.sdk_failed, cam.dropped_lines
        finally:
            await cam.close()

    idx, failed, overruns, sdk_failed, dropped = asyncio.run(main())
    assert failed == 3 and sdk_failed == 3
    assert overruns >= 5  # ~30 frames at 60 Hz into a buffer of 4 (fewer when the host is loaded)
    gap = idx[0] + sum(b - a - 1 for a, b in zip(idx, idx[1:]))  # block ids count from 0 at start
    assert gap == sdk_failed + overruns  # every gap in the block ids is a counted loss
    assert dropped >= gap


def test_no_trigger_is_a_typed_timeout():
    async def main():
        cam = PylonLineCamera(
            "line_camera",
            line_cfg(
                trigger="line", pixels=64, bands={"start_nm": 400, "stop_nm": 1000, "count": 8}
            ),
        )
        await cam.connect()
        try:
            await cam.start()
            t0 = time.monotonic()
            with pytest.raises(DeviceTimeout, match="no frame within 0.30 s.*Line1"):
                async for _ in cam.lines(timeout=0.3):
                    pass
            return time.monotonic() - t0
        finally:
            await cam.close()

    assert asyncio.run(main()) < 1.5


def test_closing_mid_grab_is_safe():
    async def main():
        cam = PylonLineCamera("line_camera", line_cfg())
        await cam.connect()
        await cam.start()
        got = []

        async def reader():
            async for line in cam.lines(timeout=2.0):
                got.append(line.index)

        task = asyncio.create_task(reader())
        await asyncio.sleep(0.3)
        await asyncio.wait_for(cam.close(), 10.0)
        with pytest.raises(DeviceDisconnected):
            await asyncio.wait_for(task, 5.0)
        assert cam.grabber.cam is None and cam.grabber._thread is None
        await cam.close()  # twice is fine
        return got

    assert len(asyncio.run(main())) >= 5


def test_health_and_reconnect():
    async def main():
        cam = PylonLineCamera(
            "b",
            line_cfg(
                serial_number="0815-0002",
                pixels=64,
                bands={"start_nm": 400, "stop_nm": 1000, "count": 8},
            ),
        )
        await cam.connect()
        try:
            desc = await cam.describe()
            healthy = await cam.health()
            cam.grabber.cam.Close()  # the link goes away under the driver
            broken = await cam.health()
            await cam.connect()  # the preflight's reconnect
            again = await cam.health()
            idx = []
            for _ in range(2):  # two acquisitions: indices go on increasing
                await cam.start()
                async for line in cam.lines(timeout=2.0):
                    idx.append(line.index)
                    break
                await cam.stop()
            assert idx[1] > idx[0]
            return desc, healthy, broken, again
        finally:
            await cam.close()

    desc, healthy, broken, again = asyncio.run(main())
    assert desc["serial_number"] == "0815-0002"
    assert healthy.ok and healthy.values["link"] == "open" and "temperature_c" in healthy.values
    assert not broken.ok and "not open" in broken.detail
    assert again.ok


def test_user_id_lookup_reads_each_camera():
    """pylon's emulation enumerates no user ids (and forgets one written when the device
    closes), so the lookup falls back to opening each candidate; a miss names what was found
    and leaves the cameras free for the next open."""
    cam = PylonLineCamera("cam", line_cfg(serial_number=None, user_id="pushbroom-east"))
    with pytest.raises(
        DeviceDisconnected, match="no emulated pylon camera with user id 'pushbroom-east'"
    ):
        asyncio.run(cam.connect())
    again = PylonLineCamera(
        "cam",
        line_cfg(
            serial_number="0815-0001",
            pixels=64,
            bands={"start_nm": 400, "stop_nm": 1000, "count": 8},
        ),
    )
    asyncio.run(again.connect())
    asyncio.run(again.close())


def test_unknown_serial_names_what_was_found():
    cam = PylonLineCamera("cam", line_cfg(serial_number="1234"))
    with pytest.raises(
        DeviceDisconnected,
        match=r"no emulated pylon camera with serial number 1234 "
        r"\(found: .*0815-0000",
    ):
        asyncio.run(cam.connect())
    real = PylonLineCamera("cam", line_cfg(emulation=False, serial_number="0815-0000"))
    with pytest.raises(DeviceDisconnected, match="no pylon camera with serial number 0815-0000"):
        asyncio.run(real.connect())  # an emulated camera is never taken for the real one


def test_snapshot_camera_software_trigger_and_mosaic():
    cfg = PylonSnapshotConfig(
        kind="pylon",
        emulation=True,
        serial_number="0815-0001",
        trigger="software",
        intrinsics={"width": 40, "height": 30, "fx": 100, "fy": 100},
        bands={"start_nm": 650, "stop_nm": 950, "count": 25},
        integration_ms=5.0,
        bit_depth=16,
        pixel_format="Mono16",
        test_image="Testimage1",
        pose=POSE,
        mosaic=5,
    )

    async def main():
        cam = PylonSnapshotCamera("snapshot_camera", cfg)
        await cam.connect()
        try:
            return [await cam.capture(5.0) for _ in range(2)]
        finally:
            await cam.close()

    frames = asyncio.run(main())
    cube = frames[1].cube
    assert cube.shape == (30, 40, 25) and frames[1].sequence == 2
    rows, cols = np.mgrid[0:150, 0:200]
    raw = ((rows + cols) % 256) << 8
    assert cube[3, 7, 5 * 2 + 4] == raw[5 * 3 + 2, 5 * 7 + 4]


def test_wavelength_file(tmp_path):
    (tmp_path / "wl.txt").write_text("# nm\n400.5\n401.6\n402.8\n")
    np.testing.assert_allclose(load_wavelengths(tmp_path / "wl.txt", 3), [400.5, 401.6, 402.8])
    (tmp_path / "wl.json").write_text('{"wavelengths_nm": [500, 499]}')
    with pytest.raises(ValueError, match="must increase; band 2"):
        load_wavelengths(tmp_path / "wl.json", 2)
    with pytest.raises(ValueError, match="3 wavelengths for a camera of 4 bands"):
        load_wavelengths(tmp_path / "wl.txt", 4)


def test_missing_pypylon_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "pypylon.pylon", None)
    cam = PylonLineCamera("cam", line_cfg())
    with pytest.raises(MissingDriverExtra) as e:
        asyncio.run(cam.connect())
    assert e.value.extra == "pylon"


def test_config_checks_format_and_identity():
    with pytest.raises(ValueError, match="bit_depth \\(12\\) does not match pixel_format Mono16"):
        line_cfg(pixel_format="Mono16", bit_depth=12)
    with pytest.raises(ValueError, match="serial_number or user_id, not both"):
        line_cfg(user_id="x")
