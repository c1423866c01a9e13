"""The lamps' and the stage's imperfections in the sim (issue 15, part 2) and what corrects them:
lamp warm-up (the capture waits out the filament), mains flicker (an integration of whole flicker
periods), ageing (the white reference reports it), stage backlash (approach from below, reverse
scans shifted by the measured play) and encoder quantisation."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from drivers.sim.imperfections import LampBehaviour
from drivers.sim.mechanics import AxisMechanics
from drivers.sim.timeloop import run
from drivers.sim.world import SimWorld
from plantfuse_station.acquisition.capture import capture_async
from plantfuse_station.acquisition.station import build_station
from plantfuse_station.config import load_yaml, parse_station
from plantfuse_station.recordings import schemas
from plantfuse_station.recordings.replay import iter_messages, load_capture

TINY = Path(__file__).resolve().parent / "configs" / "reprocess_pushbroom_tiny.yaml"
LAMPS = {
    "warmup_fraction": 0.25,
    "warmup_tau_s": 0.4,
    "drift_fraction": 0.02,
    "drift_tau_s": 150.0,
    "flicker_depth": 0.03,
    "mains_hz": 50.0,
    "ageing_per_100h": 0.005,
}


def tiny(
    tmp_path: Path,
    lamps: dict | None = None,
    stage: dict | None = None,
    light: dict | None = None,
    capture: dict | None = None,
    ideal: bool = False,
):
    data = load_yaml(TINY)
    data["storage"]["output_dir"] = str(tmp_path)
    data["simulation"]["ideal"] = ideal
    data["simulation"]["imperfections"] = {"lamps": lamps or {}, "stage": stage or {}}
    data["devices"]["lights"][0].update(light or {})
    data["capture"].update(capture or {})
    data["processing"]["calibration"] = str(tmp_path / "cal" / "none.json")
    return parse_station(data, str(TINY))


# ------------------------------------------------------------------------------ lamps
def test_lamp_warm_up_drift_flicker_and_ageing_in_the_model() -> None:
    lamp = LampBehaviour(**LAMPS)
    assert lamp.warmup(0.1) < 0.8  # the filament
    assert 0.975 < lamp.warmup(5.0) < 0.985  # the filament is done; the housing still drifts
    assert lamp.warmup(900.0) > 0.9999
    assert lamp.flicker(0.0, 0.010) == pytest.approx(1.0, abs=1e-12)  # a whole period: none
    assert lamp.flicker(-0.001, 0.001) == pytest.approx(
        1.0 + 0.03 * np.sin(0.2 * np.pi) / (0.2 * np.pi)
    )
    assert lamp.ageing(1000.0) == pytest.approx(0.95)
    assert LampBehaviour.from_settings(None).output(0, 0.002, 0.0) == 1.0


def _panel(cfg):
    from drivers.sim.configure import with_scene
    from drivers.sim.devices import SimLineCamera

    world = SimWorld.from_config(with_scene(cfg, "white_panel"))
    world.stage.move_abs(0.0, 115.0)
    cam = SimLineCamera("line_camera", cfg.devices.line_camera, world)
    return world, cam


def test_the_sim_shows_warm_up_and_the_capture_waits_out_the_filament(tmp_path) -> None:
    cfg = tiny(tmp_path, lamps={**LAMPS, "flicker_depth": 0.0}, light={"warmup_s": 2.0})
    world, cam = _panel(cfg)
    lamp = next(iter(world.lamps.values()))
    lamp.switch(True, 10.0)
    level = [float(cam.expected_dn(10.0 + dt).mean()) for dt in (0.05, 2.0, 600.0)]
    assert level[0] < 0.8 * level[2] and 0.97 * level[2] < level[1] < 0.99 * level[2]
    # a capture: the lamps are switched on and the sequence waits warmup_s before the depth frames
    station = build_station(cfg)
    times: list[float] = []
    orig = station.line_camera._produce

    def produce(t_mid):
        if any(lp.on for lp in station.world.lamps.values()):
            times.append(t_mid)
        return orig(t_mid)

    station.line_camera._produce = produce
    res = run(capture_async(cfg, "p", tmp_path, process=False, station=station))
    assert res.outcome.outcome == "completed", res.outcome.reason
    lamp = next(iter(station.world.lamps.values()))
    on_since = max(t for t, what in station.world.events if what.endswith(" on"))
    outputs = [lamp.behaviour.warmup(t - on_since) for t in times]
    # every line after the filament's warm-up: the slow drift (2 % over minutes) remains
    assert min(outputs) > 0.975 and max(outputs) < 0.99


def test_flicker_is_seen_by_short_integrations_and_not_by_whole_periods(tmp_path) -> None:
    cfg = tiny(
        tmp_path, lamps={"flicker_depth": 0.03, "mains_hz": 50.0}, light={"flicker_hz": 100.0}
    )
    world, cam = _panel(cfg)
    for lamp in world.lamps.values():
        lamp.on = True  # warmed up long ago

    def ripple(integration_ms: float) -> float:
        cam.integration_ms = integration_ms
        means = np.array([cam.expected_dn(1.0 + k / 60.0).mean() for k in range(60)])
        return float(np.std(means) / np.mean(means))

    short, shipped, whole = ripple(2.0), ripple(12.0), ripple(10.0)
    assert short > 0.015  # ~ 3 % x 0.94 / sqrt(2)
    assert 0.002 < shipped < 0.005  # 12 ms: 16 % of it
    assert whole < 1e-4
    warnings = cfg.flicker_warnings()  # config check says so, with the integration that sees none
    assert (
        len(warnings) == 1 and "12 ms" not in warnings[0] and "10 ms (whole periods)" in warnings[0]
    )
    data = json.loads(cfg.model_dump_json())
    data["devices"]["line_camera"]["integration_ms"] = 10.0
    assert parse_station(data, str(TINY)).flicker_warnings() == []


def test_lamp_ageing_is_reported_by_the_next_white_reference(tmp_path, capsys) -> None:
    from plantfuse_station.cli import main

    data = load_yaml(TINY)
    data["storage"]["output_dir"] = str(tmp_path)
    data["processing"]["calibration"] = "cal/none.json"
    data["simulation"]["imperfections"] = {"lamps": {"ageing_per_100h": 0.005, "hours": 0.0}}
    path = tmp_path / "station.yaml"
    path.write_text(json.dumps(data))
    assert main(["calibrate", "white", "--config", str(path)]) == 0
    data["simulation"]["imperfections"]["lamps"]["hours"] = 1000.0  # months later
    path.write_text(json.dumps(data))
    capsys.readouterr()
    assert main(["calibrate", "white", "--config", str(path)]) == 0
    out = capsys.readouterr().out
    assert "lamp output -5.0 % against the previous white reference" in out


# ------------------------------------------------------------------------------ stage
def test_backlash_and_encoder_in_the_axis() -> None:
    ax = AxisMechanics(0.0, 300.0, 50.0, 200.0, backlash=0.1, encoder=0.01)
    t = ax.move_abs(0.0, 100.0)
    assert ax.carriage(t) == pytest.approx(99.95)  # + motion since power-on: engaged
    t_rev = t + 1.0
    t2 = ax.move_abs(t_rev, 50.0)
    # after the reversal the carriage stands while the motor turns through the play
    early = t_rev + 0.01
    assert ax.position(early) < 100.0 and ax.carriage(early) == pytest.approx(99.95)
    assert ax.carriage(t2) == pytest.approx(50.05)
    ax2 = AxisMechanics(0.0, 300.0, 50.0, 200.0, encoder=0.01)
    ax2.move_abs(0.0, 12.3456)
    assert ax2.reported(10.0) == pytest.approx(12.35) and ax2.position(10.0) == pytest.approx(
        12.3456
    )


def _carriage_offsets(cfg, tmp_path: Path, captures: int = 1):
    """(recorded - true line positions, motor - carriage at each depth frame) per capture."""
    station = build_station(cfg)
    world = station.world
    lines: list[tuple[float, float]] = []
    depth_offsets: list[list[float]] = []
    cam_produce, depth_frame = station.line_camera._produce, station.depth._frame

    def produce(t_mid):
        if any(lp.on for lp in world.lamps.values()):
            lines.append((t_mid, world.stage_position(t_mid)))
        return cam_produce(t_mid)

    def frame(t):
        depth_offsets[-1].append(world.stage.position(t) - world.stage_position(t))
        return depth_frame(t)

    station.line_camera._produce, station.depth._frame = produce, frame
    out = []

    async def go():
        for k in range(captures):
            lines.clear()
            depth_offsets.append([])
            res = await capture_async(cfg, f"p{k}", tmp_path, process=False, station=station)
            assert res.outcome.outcome == "completed", res.outcome.reason
            inputs = load_capture(res.mcap_path)
            truth = np.array([x for _, x in lines])
            out.append((inputs, inputs.line_positions_mm - truth, np.array(depth_offsets[-1])))
        return out

    return run(go())


def test_backlash_is_taken_up_the_same_way_for_depth_and_forward_scans(tmp_path) -> None:
    cfg = tiny(tmp_path, stage={"backlash_mm": 0.1})
    caps = _carriage_offsets(cfg, tmp_path, captures=2)
    for _, line_err, depth_off in caps:
        # the second capture starts where the first one's return (a - move) left the stage: the
        # sequence approaches the scan start from below, so the play is taken up + both times
        assert np.allclose(depth_off, 0.05, atol=1e-6)
        assert np.median(line_err) == pytest.approx(0.05, abs=0.005)


def test_reverse_scan_sees_the_play_the_other_way_and_fusion_shifts_it(tmp_path) -> None:
    from plantfuse_station.stages.fusion import backlash_corrected

    cfg = tiny(tmp_path, stage={"backlash_mm": 0.1}, capture={"direction": "reverse"})
    ((inputs, line_err, depth_off),) = _carriage_offsets(cfg, tmp_path)
    assert np.allclose(depth_off, 0.05, atol=1e-6)
    assert np.median(line_err) == pytest.approx(-0.05, abs=0.005)  # the lines: play taken up -
    # the operator's measured backlash in the station file: fusion shifts the reverse positions
    data = json.loads(inputs.station.model_dump_json())
    data["devices"]["stage"]["backlash_mm"] = 0.1
    inputs.station = parse_station(data, str(TINY))
    pos, note = backlash_corrected(inputs)
    truth = inputs.line_positions_mm - line_err
    assert (
        np.median(pos - truth) == pytest.approx(0.05, abs=0.005) and "reverse" in note
    )  # as the depth frame


def test_encoder_quantises_the_reported_positions(tmp_path) -> None:
    q = 0.05
    cfg = tiny(tmp_path, stage={"encoder_mm": q})
    ((inputs, line_err, _),) = _carriage_offsets(cfg, tmp_path)
    poses = [
        schemas.stage_position_of(schemas.FrameTransform.FromString(m.data))
        for _, m in iter_messages(inputs.recording.mcap_path, {schemas.TOPIC_STAGE})
    ]
    assert np.allclose(np.asarray(poses) / q, np.round(np.asarray(poses) / q), atol=1e-6)
    # the lines' positions, interpolated between quantised polls, err by up to about a count (the
    # median: the first lines of the run-up err by the acceleration between polls in both)
    err = np.median(np.abs(line_err))
    assert 0.003 < err < q
    ideal = tiny(tmp_path)
    ((_, ideal_err, _),) = _carriage_offsets(ideal, tmp_path)
    assert np.median(np.abs(ideal_err)) < 0.1 * err


def test_ideal_turns_the_lamps_and_the_stage_off(tmp_path) -> None:
    cfg = tiny(tmp_path, lamps=LAMPS, stage={"backlash_mm": 0.1, "encoder_mm": 0.05}, ideal=True)
    world = SimWorld.from_config(cfg)
    lamp = next(iter(world.lamps.values()))
    lamp.switch(True, 0.0)
    assert lamp.output(0.01, 0.012) == 1.0
    assert world.stage.backlash == 0.0 and world.stage.encoder == 0.0
    real = SimWorld.from_config(
        tiny(tmp_path, lamps=LAMPS, stage={"backlash_mm": 0.1, "encoder_mm": 0.05})
    )
    lamp = next(iter(real.lamps.values()))
    lamp.switch(True, 0.0)
    assert (
        lamp.output(0.01, 0.012) < 0.8 and real.stage.backlash == 0.1 and real.stage.encoder == 0.05
    )
