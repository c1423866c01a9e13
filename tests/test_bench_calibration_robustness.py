"""The calibration robustness benchmark's lamp variants and lamp scorer, and the runner's
``--variants`` (the pure parts; the benchmark's smoke form runs with PLANTFUSE_BENCH_SMOKE=all)."""

from __future__ import annotations

import numpy as np
import pytest

from benchmarks import __main__ as runner
from benchmarks.bench_calibration_robustness import (
    LAMP_MOVE_MM,
    lamp_errors,
    pushbroom_variant,
    snapshot_variant,
)
from plantfuse_station.geometry import LampPosition


def test_lamp_moves_leave_the_other_draws_alone() -> None:
    """The lamps move within the stated range, drawn apart from the rest: the k-th variant's pose,
    lens, rate and speed are those the runs before the lamp variants drew."""
    a, desc = pushbroom_variant(np.random.default_rng(24), 0)
    moves = np.asarray(desc["lamp_move_mm"])
    assert moves.shape == (2, 3) and np.all(np.abs(moves) <= LAMP_MOVE_MM)
    assert np.any(np.abs(moves) > 1.0)
    assert desc["turn_deg"] == [-1.7, -0.95, 0.75] and desc["rate_hz"] == 65.6  # the earlier draws
    west = a["devices"]["lights"][0]["position_mm"]
    assert np.allclose(np.asarray(west) - [-60.0, -6.0, 520.0], moves[0], atol=0.06)
    s, sdesc = snapshot_variant(np.random.default_rng(25), 0)
    assert sdesc["lift_mm"] == -101.8 and len(sdesc["lamp_move_mm"]) == 1


def _lamp(name: str, pos, sd) -> LampPosition:
    return LampPosition(
        name=name, position_mm=tuple(pos), provenance={"fit": {"position_sigma_mm": sd}}
    )


def test_lamp_errors_and_interval_coverage() -> None:
    """Distance per lamp; an axis counts as covered when inside 1.96 reported sigmas; a lamp with
    no reported sigma counts its axes as missed."""
    fitted = {
        "a": _lamp("a", [3.0, 0.0, 0.0], [1.0, 1.0, 1.0]),  # x 3 sigma off: 2 of 3 inside
        "b": _lamp("b", [0.0, 4.0, 0.0], None),
    }
    truth = {"a": np.zeros(3), "b": np.zeros(3)}
    errs, inside, checked = lamp_errors(fitted, truth)
    assert errs == pytest.approx([3.0, 4.0]) and (inside, checked) == (2, 6)
    # in another frame (a shift of both maps): the same distances
    shift = (lambda p: p + 10.0, lambda p: p + 10.0)
    assert lamp_errors(fitted, truth, shift)[0] == pytest.approx([3.0, 4.0])


def test_runner_variants_only_where_taken(capsys) -> None:
    with pytest.raises(SystemExit):
        runner.main(["lens", "--variants", "2"])
    assert "takes no --variants" in capsys.readouterr().err
