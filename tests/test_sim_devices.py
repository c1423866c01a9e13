"""Simulated devices on virtual time: line timing and counters, overruns, depth noise, lamps."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

from conftest import TEST_CONFIGS
from drivers.errors import DeviceTimeout
from drivers.sim.spectra import silicon_response
from drivers.sim.timeloop import run
from drivers.sim.world import SNAPSHOT_K
from plantfuse_station.config import load_station
from plantfuse_station.acquisition.station import build_station


@pytest.fixture
def small():
    return load_station(TEST_CONFIGS / "foundation_pushbroom_small.yaml")


def test_line_camera_streams_at_its_frame_rate_while_the_stage_moves(small) -> None:
    st = build_station(small)

    async def main():
        await st.connect()
        for light in st.lights:
            await light.set_on(True)
        await st.stage.move_to(small.capture.scan_start_mm)
        await st.line_camera.start()
        await st.stage.move_to(small.capture.scan_end_mm, small.capture.scan_speed_mm_s, wait=False)
        frames = []
        async for line in st.line_camera.lines():
            frames.append(line)
            if not await st.stage.is_moving():
                break
        await st.line_camera.stop()
        await st.make_safe()
        await st.close()
        return frames

    frames = run(main())
    stamps = np.array([f.timestamp_ns for f in frames])
    assert np.allclose(np.diff(stamps), 1e9 / 60, atol=1e3)
    assert [f.index for f in frames] == list(range(len(frames)))
    assert frames[0].data.shape == (96, 8) and frames[0].data.dtype == np.uint16
    # 30 mm at 14.04 mm/s plus the ramps: about 2.2 s of lines
    assert 125 <= len(frames) <= 140
    assert max(f.data.max() for f in frames) > 500  # the plant is lit
    assert st.world.lamps["lamp"].on is False


def test_a_slow_reader_overruns_the_buffer_and_the_loss_is_counted(small) -> None:
    cfg = small.model_copy(
        update={
            "devices": small.devices.model_copy(
                update={
                    "line_camera": small.devices.line_camera.model_copy(update={"buffer_lines": 4})
                }
            )
        }
    )
    st = build_station(cfg)

    async def main():
        await st.connect()
        await st.line_camera.start()
        await asyncio.sleep(1.0)  # nobody reads for 60 frame periods
        got = []
        async for line in st.line_camera.lines(timeout=0.5):
            got.append(line.index)
            if len(got) == 10:
                break
        await st.close()
        return got, st.line_camera.dropped_lines

    got, dropped = run(main())
    assert dropped >= 55
    assert got[0] >= 55 and got == sorted(got)


def test_line_timeout_when_not_started(small) -> None:
    st = build_station(small)

    async def main():
        await st.connect()
        await st.line_camera.start()
        await st.line_camera.stop()
        with pytest.raises(DeviceTimeout, match="line_camera: no line within"):
            async for _ in st.line_camera.lines(timeout=0.2):
                pass
        await st.close()

    run(main())


def test_tof_depth_noise_is_about_1_5_mm_at_0_7_m(small) -> None:
    from drivers.sim.configure import with_simulation

    # the base noise model alone; issue 15's depth errors are tested in test_depth_imperfections.py
    st = build_station(with_simulation(small, ideal=True))

    async def main():
        await st.connect()
        frames = [await st.depth.capture() for _ in range(12)]
        await st.close()
        return frames

    frames = run(main())
    stack = np.stack([f.depth_mm for f in frames])
    valid = np.all(np.isfinite(stack), axis=0)
    z = stack[:, valid].mean(axis=0)
    sd = stack[:, valid].std(axis=0, ddof=1)
    platform = (z > 660) & (z < 690)  # the platform plane at ~0.67 m
    expected = 1.5 * (z[platform] / 700.0) ** 2
    assert np.median(sd[platform]) == pytest.approx(np.median(expected), rel=0.15)
    assert frames[0].amplitude is not None and frames[0].intrinsics.width == 128
    assert 0.5 < frames[0].valid_fraction < 1.0


def test_snapshot_retakes_of_a_still_scene_reuse_its_shading_without_changing_a_value() -> None:
    """Auto-exposure retakes the same still scene at other integrations: the camera keeps the
    scene's shading coefficients between them and only applies the lamps' output anew; the
    expected image equals the one rendered from scratch, and a turned holder renders anew."""
    st = build_station(load_station(TEST_CONFIGS / "daemon_snapshot.yaml"))
    cam, world = st.snapshot_camera, st.world
    for lamp in world.lamps.values():
        lamp.on = True
    resp = SNAPSHOT_K * cam.cfg.gain_dn_per_unit * silicon_response(cam.wavelengths_nm)

    def scratch(t: float, ms: float) -> np.ndarray:
        return (
            world.pinhole_radiance(
                cam.pose,
                cam.true_intrinsics,
                t,
                cam.wavelengths_nm,
                ss=cam.supersample,
                exposure_ms=ms,
            )
            * resp
            * ms
        )

    first = cam.expected(1.0, 5.0)
    kept = cam._shading_cache[2]
    for t, ms in ((1.5, 2.5), (2.0, 7.5)):  # the holder stands still
        np.testing.assert_array_equal(cam.expected(t, ms), scratch(t, ms))
        assert cam._shading_cache[2] is kept
    np.testing.assert_array_equal(first, scratch(1.0, 5.0))
    world.set_scene(world.scene)  # a new raycaster: rendered anew
    cam.expected(1.0, 5.0)
    assert cam._shading_cache[2] is not kept
