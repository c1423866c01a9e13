"""Bounded soak (issue 8, "done means"): the daemon runs >= 50 scheduled captures on virtual
time with a random fault from tests/fakes/soak.py:FAULTS armed before most of them. It must go
on through every one, lose no line the recorder had flushed, and leave no lamp burning and no
stage moving after any fault. Small config (tests/configs/faults_pushbroom.yaml): ~15 s."""

from __future__ import annotations

from pathlib import Path

from tests.fakes.soak import FAULTS, run_soak

CFG = Path(__file__).parent / "configs" / "faults_pushbroom.yaml"


def test_soak_50_scheduled_captures_with_random_faults(tmp_path):
    stats = run_soak(CFG, tmp_path, captures=50, seed=8)
    print("\n" + stats.summary())
    assert len(stats.captures) == 50 and stats.daemon["captures"] == 50
    injected = {c.fault for c in stats.captures} - {"none"}
    assert injected == set(FAULTS), f"not drawn: {sorted(set(FAULTS) - injected)}"
    assert stats.completed > 0 and stats.faulted > 0 and stats.recovered > 0
    assert stats.lines_lost == 0, [c for c in stats.captures if c.lines_lost]
    assert stats.lamps_left_on == 0 and stats.stage_left_moving == 0
    # every capture without a fault completed; every failure names the device (or the disk)
    assert all(c.outcome == "completed" for c in stats.captures if c.fault == "none")
    devices = {"stage", "line_camera", "depth", "lamp_west", "lamp_east"}
    for c in stats.captures:
        if c.outcome == "failed":
            named = c.fault_device in devices and f"{c.fault_device}:" in c.reason
            assert named or "No space left on device" in c.reason, c


def test_soak_with_the_stage_on_the_serial_line(tmp_path):
    """The same with the real Zaber driver over a pty and byte-level serial faults in the deck
    (garbled, dropped, delayed replies; the adapter vanishing mid-scan and coming back)."""
    from tests.fakes.soak import SERIAL_FAULTS

    stats = run_soak(
        CFG.with_name("faults_serial.yaml"), tmp_path, captures=20, seed=3, serial=True
    )
    print("\n" + stats.summary())
    assert len(stats.captures) == 20
    assert set(SERIAL_FAULTS) <= {c.fault for c in stats.captures}
    assert stats.lines_lost == 0 and stats.lamps_left_on == 0 and stats.stage_left_moving == 0
    assert all(
        c.outcome == "completed"
        for c in stats.captures
        if c.fault in ("none", "serial reply garbled")
    )
