"""The traits benchmark (benchmarks/bench_traits.py): its statistics, that only its scorer reads
the truth, and its smoke form end to end (captures through the daemon's sequence, products scored)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from benchmarks.traits_score import PlantScore, agreement, family_figures, pooled_figures

ROOT = Path(__file__).resolve().parents[1]


def test_agreement_is_bland_altman_and_r2_about_identity():
    true = np.array([10.0, 20.0, 30.0, 40.0])
    a = agreement(true + np.array([1.0, 1.0, 1.0, 1.0]), true)
    assert (
        a["bias"] == pytest.approx(1.0)
        and a["sd"] == pytest.approx(0.0)
        and a["rmse"] == pytest.approx(1.0)
    )
    assert a["loa_low"] == a["loa_high"] == pytest.approx(1.0)
    assert a["r2"] == pytest.approx(1 - 4 / 500)  # a perfect correlation with a bias is not R2 1
    d = np.array([1.0, -1.0, 2.0, -2.0])
    b = agreement(true + d, true)
    assert b["bias"] == pytest.approx(0.0) and b["loa_high"] == pytest.approx(
        1.96 * np.std(d, ddof=1)
    )
    assert agreement(np.array([np.nan]), np.array([1.0]))["n"] == 0


def _leaf(area, true, vis=1.0, incl=10.0, incl_true=9.0):
    return {
        "leaf_id": 0,
        "area_true_cm2": true,
        "inclination_true_deg": incl_true,
        "visible_fraction": vis,
        "area_cm2": area,
        "inclination_deg": None if area is None else incl,
    }


def test_family_figures_count_missed_leaves():
    plants = [
        PlantScore(
            "pushbroom",
            "a",
            [_leaf(10.0, 10.0), _leaf(None, 5.0, vis=0.9), _leaf(4.0, 5.0, vis=0.5)],
            20.0,
            14.0,
            3,
            2,
        ),
        PlantScore("pushbroom", "b", [_leaf(21.0, 20.0)], 20.0, 21.0, 1, 1),
    ]
    f = family_figures("pushbroom", plants)
    assert f["pushbroom_leaves_found_fraction"] == pytest.approx(
        2 / 3
    )  # of the leaves >= 80 % visible
    assert f["pushbroom_leaf_area_visible_error_pct"] == pytest.approx(
        2.5
    )  # (0 + 5) / 2, whole-visible
    assert f["pushbroom_leaf_area_error_pct"] == pytest.approx((0 + 100 + 20 + 5) / 4)
    assert f["pushbroom_leaf_count_correct_fraction"] == 0.5
    assert f["pushbroom_plant_area_error_pct_p95"] == pytest.approx(np.percentile([30.0, 5.0], 95))
    assert f["pushbroom_leaf_inclination_error_deg"] == pytest.approx(1.0)
    assert pooled_figures({"pushbroom": plants})["leaf_inclination_error_deg"] == pytest.approx(1.0)


def test_only_the_scorer_reads_the_truth():
    from tests.test_truth_apart import truth_reads

    bench = ROOT / "benchmarks"
    assert truth_reads((bench / "bench_traits.py").read_text()) == []
    assert truth_reads((bench / "traits_score.py").read_text()), "the scorer is the truth's reader"


def test_registered_with_the_runner():
    from benchmarks.__main__ import discover

    assert "traits" in discover()


@pytest.mark.slow
@pytest.mark.timeout(900)  # ~2 min on a quiet machine; it passed 300 s at load 8-9
def test_smoke_form_end_to_end(tmp_path):
    """The smoke form on both families: 2 generated plants each captured through the daemon's
    capture sequence, processed by a processing worker and scored against the truth; every
    issue key present and finite, the PNGs written. (About a minute of CPU.)"""
    from benchmarks.bench_traits import run

    figs = {f.name: f.value for f in run(smoke=True, results_dir=tmp_path)}
    for key in (
        "pushbroom_leaf_area_visible_error_pct",
        "pushbroom_plant_area_error_pct_p95",
        "pushbroom_leaves_found_fraction",
        "snapshot_plant_area_error_pct_p95",
        "snapshot_leaf_count_correct_fraction",
        "leaf_area_r2",
        "leaf_inclination_error_deg",
    ) + tuple(
        f"{fam}_leaf_area_{k}_cm2"
        for fam in ("pushbroom", "snapshot")
        for k in ("bias", "loa_low", "loa_high")
    ):
        assert key in figs and np.isfinite(figs[key]), key
    for fam in ("pushbroom", "snapshot"):
        assert figs[f"{fam}_plants"] == 2 and figs[f"{fam}_leaves_true"] >= 2, fam
        assert figs[f"{fam}_leaves_matched"] >= 1, fam  # products were scored, not only read
    assert 0 <= figs["pushbroom_leaves_found_fraction"] <= 1
    assert (tmp_path / "traits_bland_altman.png").stat().st_size > 1000
    assert (tmp_path / "traits_measured_vs_true.png").stat().st_size > 1000
    leaves = json.loads((tmp_path / "traits.leaves.json").read_text())
    assert len(leaves["pushbroom"]) == len(leaves["snapshot"]) == 2
