"""Every registered benchmark runs in its smoke form (``python -m benchmarks NAME --smoke``), so a
benchmark broken by a change to the station fails CI instead of failing on its next full run.

A smoke run shrinks sizes, counts and durations to seconds; it asserts that the benchmark ends,
writes its figures where it was told (never over ``benchmarks/results``), that every figure is a
finite number, and that it still produces the keys README's figures table reads from it (less
those its module names in ``SMOKE_OMITS``: figures only a full-size run measures). It does not
check the figures' values: those are the full runs' business.
"""

from __future__ import annotations

import importlib
import inspect
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

from benchmarks.__main__ import discover, main
from benchmarks.figures import RESULTS, ROOT, ROWS

# smoke runs measured at over ~30 s of CPU (process and children), or not yet measured: CI still
# runs them, `-m "not slow"` leaves them out. Measured (CPU s, load 8-17): sim + serial + lens
# ~60 together, emulated 9, daemon 13, faults 20, registration_baseline 35, interrupts 40,
# fusion 22, correction_pushbroom 26, calibration 48, registration 66 (4 methods; 2 since), web 74,
# correction 154, reference_models > 140, reprocess 65 (its reference calibration 18 of them)
SLOW = {
    "endtoend",
    "correction",
    "realism",
    "registration",
    "registration_baseline",
    "lens",
    "calibration",
    "interrupts",
    "web",
    "reference_models",
    "traits_heads",  # two two-head captures and their processing: ~40 s of CPU
}
# broken in the full form as well; strict, so the test fails once the benchmark is fixed and this is stale
BROKEN: dict[str, str] = {}


def _results_state() -> dict[str, tuple[int, int]]:
    return {
        str(p.relative_to(RESULTS)): (p.stat().st_mtime_ns, p.stat().st_size)
        for p in RESULTS.rglob("*")
        if p.is_file()
    }


# smoke forms too heavy for CI's budget on this 2-core machine (minutes of CPU each, or minutes of
# wall clock by design: the night and throughput run a schedule on the wall clock): run them with
# PLANTFUSE_BENCH_SMOKE=all; every benchmark's smoke form is still checked to exist, in CI too
HEAVY = SLOW | {
    "traits",
    "night",
    "leaf_geometry",
    "plant_area",
    "calibration_robustness",
    "throughput",
}
# run by CI (the full suite) but left out of `-m "not slow"`: reprocess's smoke form calibrates
# its own reference model (~65 s of CPU)
QUICK_OMITS = {"reprocess"}
RUN_HEAVY = os.environ.get("PLANTFUSE_BENCH_SMOKE", "") == "all"


@pytest.mark.parametrize("name", discover())
def test_every_benchmark_has_a_smoke_form(name: str) -> None:
    mod = importlib.import_module(f"benchmarks.bench_{name}")
    assert "smoke" in inspect.signature(mod.run).parameters, (
        f"benchmarks/bench_{name}.py: run() has no smoke form (a `smoke: bool = False` parameter "
        "that shrinks the run to seconds)"
    )


def _params() -> list:
    out = []
    for n in discover():
        marks = [pytest.mark.slow] if n in SLOW | QUICK_OMITS else []
        if n in HEAVY and not RUN_HEAVY:
            marks.append(
                pytest.mark.skip(
                    reason=f"the {n} smoke form is over CI's budget here; "
                    "PLANTFUSE_BENCH_SMOKE=all runs it"
                )
            )
        if n in BROKEN:
            marks.append(pytest.mark.xfail(strict=True, reason=BROKEN[n]))
        out.append(pytest.param(n, marks=marks))
    return out


@pytest.mark.parametrize("name", _params())
def test_benchmark_smoke_form_runs(name: str, tmp_path: Path) -> None:
    mod = importlib.import_module(f"benchmarks.bench_{name}")
    assert "smoke" in inspect.signature(mod.run).parameters, (
        f"benchmarks/bench_{name}.py: run() has no smoke form (a `smoke: bool = False` parameter "
        "that shrinks the run to seconds)"
    )
    before = _results_state()
    # a process of its own, as a user runs it: a benchmark's environment and imports stay its own
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.run(
        [sys.executable, "-m", "benchmarks", name, "--smoke", "--out", str(tmp_path)],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=1800,
    )
    assert proc.returncode == 0, (
        f"python -m benchmarks {name} --smoke failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    )
    assert _results_state() == before, "a smoke run wrote into benchmarks/results"
    figures = json.loads((tmp_path / f"{name}.json").read_text())
    record = json.loads((tmp_path / f"{name}.run.json").read_text())
    assert record["benchmark"] == name and record["smoke"] is True
    assert figures, f"{name}: no figures"
    bad = {
        k: v for k, v in figures.items() if not isinstance(v, (int, float)) or not math.isfinite(v)
    }
    assert not bad, f"{name}: figures that are not finite numbers: {bad}"
    omitted = set(getattr(mod, "SMOKE_OMITS", ()))
    wanted = {k for row in ROWS if row.bench == name for k in row.keys} - omitted
    missing = sorted(wanted - figures.keys())
    assert not missing, (
        f"{name}: README's figures table reads keys the run did not produce: {missing}"
    )


def test_smoke_refuses_to_write_over_the_results() -> None:
    with pytest.raises(SystemExit):
        main(["sim", "--smoke", "--out", str(RESULTS)])


def test_a_benchmark_without_a_smoke_form_is_refused(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    mod = importlib.import_module("benchmarks.bench_sim")
    monkeypatch.setattr(mod, "run", lambda quick=False: [])
    with pytest.raises(SystemExit):
        main(["sim", "--smoke", "--out", str(tmp_path)])
