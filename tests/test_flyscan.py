"""The fly-scan shape (drivers/flyscan.py) and the capture's scan built from it (issue 19, item 6).

A reverse scan and a line camera triggered by the stage's position plug into the same capture
sequence through the config alone; a reverse scan fuses to the forward scan's cloud, and the
stage's rotation and linear axes share one motion interface.
"""

from __future__ import annotations

import asyncio
import copy
import json
from pathlib import Path

import numpy as np
import pytest

from drivers.base import LinearStage, LineScanCamera, MotionStage, RotationStage
from drivers.errors import DeviceFault
from drivers.flyscan import FlyStatus, LineCameraFlyer, ScanPlan, StageFlyer
from drivers.sim.devices import SimLinearStage, SimRotationStage
from drivers.sim.timeloop import run as run_virtual
from drivers.sim.world import SimWorld
from plantfuse_station.recordings import schemas
from plantfuse_station.acquisition.capture import capture_once
from plantfuse_station.config import load_yaml, parse_station
from plantfuse_station.recordings.replay import iter_messages, load_capture
from processing.fusion import fuse_pushbroom
from sim_truth import truth_calibration

CONFIG = Path(__file__).resolve().parent / "configs" / "reprocess_pushbroom_tiny.yaml"


def station(direction: str = "forward", trigger: str = "internal", ripple: float = 0.0):
    """The tiny pushbroom station over a 200 mm scan (the plant's whole length)."""
    d = copy.deepcopy(load_yaml(CONFIG))
    d["capture"].update(
        scan_start_mm=40.0, scan_end_mm=240.0, scan_speed_mm_s=42.0, direction=direction
    )
    d["devices"]["line_camera"]["line_trigger"] = trigger
    if ripple:
        d["devices"]["stage"].update(speed_ripple=ripple, speed_ripple_period_s=2.0)
    return parse_station(d, str(CONFIG))


def capture(
    tmp_path: Path, direction: str = "forward", trigger: str = "internal", ripple: float = 0.0
):
    cfg = station(direction, trigger, ripple)
    r = capture_once(cfg, "fly", tmp_path / f"{direction}-{trigger}-{ripple}", process=False)
    assert r.outcome.outcome == "completed", r.outcome.reason
    inputs = load_capture(r.mcap_path)
    cal = truth_calibration(cfg)
    cloud = fuse_pushbroom(
        inputs.depth.depth_mm,
        inputs.depth.intrinsics,
        cal,
        inputs.depth_stage_position_mm,
        np.asarray(inputs.cube),
        inputs.line_positions_mm,
        inputs.wavelengths_nm,
    )
    return r, inputs, cloud, cal


def scan_event(mcap_path) -> dict:
    for _, m in iter_messages(mcap_path, {schemas.TOPIC_EVENTS}):
        ev = json.loads(m.data)
        if ev["event"] == "scan_start":
            return ev
    raise AssertionError("no scan_start event")


def common_spectra(a, b) -> tuple[np.ndarray, np.ndarray]:
    """The two clouds' spectra on the depth pixels both fused."""
    index = {tuple(g): i for i, g in enumerate(a.grid_index)}
    pairs = [(index[tuple(g)], j) for j, g in enumerate(b.grid_index) if tuple(g) in index]
    assert len(pairs) > 100
    ia, ib = np.array(pairs).T
    return a.spectra[ia], b.spectra[ib]


@pytest.fixture(scope="module")
def forward(tmp_path_factory):
    return capture(tmp_path_factory.mktemp("fly"))


def test_a_reverse_scan_fuses_to_the_forward_cloud(forward, tmp_path) -> None:
    fr, fwd_inputs, fwd_cloud, _ = forward
    rr, inputs, cloud, cal = capture(tmp_path, "reverse")
    o = rr.outcome
    assert o.lines_in_scan >= o.lines_expected - 1 and o.lines_lost == 0
    pos = inputs.line_positions_mm
    assert np.all(np.diff(pos) < 0), "a reverse scan's lines run from the end to the start"
    assert pos[0] > 240.0 and pos[-1] < 40.0
    ev = scan_event(rr.mcap_path)
    assert ev["direction"] == "reverse" and ev["run_from_mm"] > ev["run_to_mm"]
    assert scan_event(fr.mcap_path)["direction"] == "forward"
    # the same depth frame position, and the same spectra on the same depth pixels
    assert inputs.depth_stage_position_mm == pytest.approx(
        fwd_inputs.depth_stage_position_mm, abs=0.05
    )
    a, b = common_spectra(fwd_cloud, cloud)
    assert np.corrcoef(a.mean(1), b.mean(1))[0, 1] > 0.99
    assert np.median(np.abs(a - b) / np.maximum(a, 1.0)) < 0.04
    # ... which the test can tell from a cube put together the wrong way round
    flipped = fuse_pushbroom(
        inputs.depth.depth_mm,
        inputs.depth.intrinsics,
        cal,
        inputs.depth_stage_position_mm,
        np.asarray(inputs.cube)[::-1],
        pos,
        inputs.wavelengths_nm,
    )
    a, c = common_spectra(fwd_cloud, flipped)
    assert np.corrcoef(a.mean(1), c.mean(1))[0, 1] < 0.9


def steps_at_cruise(positions: np.ndarray) -> np.ndarray:
    inside = (positions > 45.0) & (positions < 235.0)
    return np.abs(np.diff(positions[inside]))


@pytest.mark.parametrize("direction", ["forward", "reverse"])
def test_a_line_camera_triggered_by_the_stage_position(forward, tmp_path, direction) -> None:
    """The stage's speed ripples by +-15 %: a free-running camera's lines spread with it, a
    camera triggered by the stage's position takes one line per pitch of travel."""
    _, _, fwd_cloud, _ = forward
    r, inputs, cloud, _ = capture(tmp_path, direction, "stage_position", ripple=0.15)
    o = r.outcome
    assert o.lines_in_scan >= o.lines_expected - 1 and o.lines_lost == 0 and not o.warnings
    assert scan_event(r.mcap_path)["trigger"] == "stage_position"
    cfg = station(direction, "stage_position")
    pitch = cfg.capture.scan_speed_mm_s / cfg.devices.line_camera.frame_rate_hz
    step = steps_at_cruise(inputs.line_positions_mm)
    assert np.median(step) == pytest.approx(pitch, rel=0.01)
    assert np.max(np.abs(step - pitch)) < 0.05 * pitch
    a, b = common_spectra(fwd_cloud, cloud)
    assert np.corrcoef(a.mean(1), b.mean(1))[0, 1] > 0.99
    if direction == "forward":  # the same ripple, free-running
        _, free, _, _ = capture(tmp_path, direction, "internal", ripple=0.15)
        spread = steps_at_cruise(free.line_positions_mm)
        assert np.max(np.abs(spread - pitch)) > 0.1 * pitch


def test_a_camera_without_a_trigger_input_refuses_a_triggered_scan() -> None:
    class FreeRunOnly(LineScanCamera):
        pixels, max_dn = 8, 4095
        wavelengths_nm = np.array([500.0])
        configured: tuple[float, float] | None = None

        async def connect(self, timeout=10.0): ...
        async def close(self): ...
        async def describe(self):
            return {}

        async def configure(self, frame_rate_hz, integration_ms):
            self.configured = (frame_rate_hz, integration_ms)

        async def start(self): ...
        async def stop(self): ...
        def lines(self, timeout=1.0):
            raise NotImplementedError

        @property
        def dropped_lines(self):
            return 0

    plan = ScanPlan(10.0, 20.0, 5.0, 0.0, 30.0, 20.0, 10.0, trigger="stage_position")

    async def main():
        cam = FreeRunOnly("cam")
        with pytest.raises(DeviceFault, match="no stage_position trigger input"):
            await LineCameraFlyer(cam).prepare(plan)
        await LineCameraFlyer(cam).prepare(ScanPlan(10.0, 20.0, 5.0, 0.0, 30.0, 20.0, 10.0))
        assert cam.configured == (20.0, 10.0)

    asyncio.run(main())


def test_scan_plan_reads_both_directions() -> None:
    fwd = ScanPlan(10.0, 20.0, 5.0, 8.0, 22.0, 20.0, 10.0)
    rev = ScanPlan(10.0, 20.0, 5.0, 22.0, 8.0, 20.0, 10.0, direction="reverse")
    assert (fwd.first_mm, fwd.last_mm, rev.first_mm, rev.last_mm) == (10.0, 20.0, 20.0, 10.0)
    assert fwd.before_region(9.0) and not fwd.before_region(11.0) and fwd.past_region(20.0)
    assert rev.before_region(21.0) and not rev.before_region(19.0) and rev.past_region(10.0)
    assert not rev.past_region(11.0)
    assert fwd.fraction(15.0) == pytest.approx(0.5) and rev.fraction(15.0) == pytest.approx(0.5)
    assert rev.fraction(22.0) == 0.0 and rev.fraction(5.0) == 1.0
    assert fwd.line_pitch_mm == pytest.approx(0.25) and fwd.run_s == pytest.approx(14.0 / 5.0)


def test_fly_status_is_awaitable_watchable_and_cancellable() -> None:
    async def main():
        seen: list[float] = []

        async def work():
            await asyncio.sleep(0.01)
            return 42

        st = FlyStatus(work(), "work")
        st.watch(lambda fraction, **_: seen.append(fraction))
        st.update(fraction=0.5)
        assert not st.done and seen == [0.5]
        assert await st == 42 and st.done and st.success and st.exception() is None

        async def fail():
            raise DeviceFault("dev", "broke")

        bad = FlyStatus(fail(), "bad")
        with pytest.raises(DeviceFault):
            await bad
        assert bad.done and not bad.success and isinstance(bad.exception(), DeviceFault)

        slow = FlyStatus(asyncio.sleep(10), "slow")
        slow.cancel()
        with pytest.raises(asyncio.CancelledError):
            await slow
        assert slow.done and not slow.success
        assert await FlyStatus.finished() is None

    asyncio.run(main())


def test_the_stage_flyer_reports_positions_and_pulses_every_pitch_in_either_direction() -> None:
    cfg = station()
    world = SimWorld.from_config(cfg)

    async def fly(
        direction: str,
    ) -> tuple[list[tuple[int, float]], list[tuple[int, float]], FlyStatus]:
        stage = SimLinearStage("stage", world)
        await stage.connect()
        run_from, run_to = (30.0, 60.0) if direction == "forward" else (60.0, 30.0)
        plan = ScanPlan(
            35.0,
            55.0,
            20.0,
            run_from,
            run_to,
            40.0,
            10.0,
            direction=direction,  # type: ignore[arg-type]
            trigger="stage_position",
            poll_hz=20.0,
        )
        polled: list[tuple[int, float]] = []
        pulses: list[tuple[int, float]] = []
        flyer = StageFlyer(stage, on_position=lambda x, t: polled.append((t, x)))
        flyer.add_pulse_sink(lambda t, x: pulses.append((t, x)))
        await flyer.prepare(plan)
        await flyer.kickoff()
        done = flyer.complete()
        fractions: list[float] = []
        done.watch(lambda fraction, **_: fractions.append(fraction))
        await done
        await flyer.stop()
        assert fractions == sorted(fractions) and fractions[-1] > 0.8
        assert plan.past_region(polled[-1][1]) and flyer.end_passed_ns is not None
        return polled, pulses, done

    async def main():
        for direction, sign in (("forward", 1.0), ("reverse", -1.0)):
            polled, pulses, done = await fly(direction)
            assert done.success
            xs = np.array([x for _, x in pulses])
            ts = np.array([t for t, _ in pulses])
            assert np.allclose(np.diff(xs), sign * 0.5)  # pitch = 20 mm/s / 40 Hz
            assert np.all(np.diff(ts) > 0)
            # each pulse is stamped when the polled positions cross it
            pt = np.array([t for t, _ in polled], float)
            px = np.array([x for _, x in polled])
            order = np.argsort(px)
            crossing = np.interp(xs, px[order], pt[order])
            steady = (xs > 35.0) & (xs < 55.0)
            assert np.max(np.abs(crossing[steady] - ts[steady])) < 1e6  # 1 ms

    run_virtual(main())


def test_rotation_and_linear_stages_share_one_motion_interface() -> None:
    cfg = parse_station(
        load_yaml(Path(__file__).resolve().parent / "configs" / "daemon_snapshot.yaml"),
        str(Path(__file__).resolve().parent / "configs" / "daemon_snapshot.yaml"),
    )
    world = SimWorld.from_config(cfg)
    for cls in (LinearStage, RotationStage):
        assert issubclass(cls, MotionStage)
        for name in ("home", "move_to", "position", "is_moving", "stop", "wait_idle"):
            assert callable(getattr(cls, name))

    async def main():
        rot = SimRotationStage("holder", world)
        await rot.connect()
        await rot.move_to(90.0, wait=False)
        assert await rot.is_moving()
        await rot.wait_idle(timeout=30.0)
        value, t_ns = await rot.position()
        assert value == pytest.approx(90.0) and isinstance(t_ns, int) and t_ns > 0
        assert await rot.angle() == pytest.approx(90.0)
        await rot.rotate_to(45.0)
        assert not await rot.is_moving() and (await rot.position())[0] == pytest.approx(45.0)
        await rot.home()
        assert (await rot.position())[0] == pytest.approx(0.0)

    run_virtual(main())
