"""Truth apart from knowledge (issue 15, part 1; docs/conventions.md).

A station file's ``devices`` say what an operator knows (nominal values); a simulated station's
``simulation`` section holds its hidden truth. Only ``drivers/sim``, ``tests`` and ``benchmarks``
may read that section or the truth derived from it; calibration, processing, the stages and the
daemon get what a real station has.
"""

from __future__ import annotations

import ast
from pathlib import Path

import numpy as np
import pytest

from drivers.sim.configure import with_simulation
from drivers.sim.truth import station_truth
from plantfuse_station.config import load_station
from plantfuse_station.geometry import geometry_from_config, load_geometry

ROOT = Path(__file__).resolve().parents[1]
PRODUCT = ("plantfuse_station", "calibration", "processing", "drivers")
# attributes through which the hidden truth is reached
TRUTH_ATTRIBUTES = {
    "simulation",
    "sim_config",
    "truth",
    "true_intrinsics",
    "mounting_error",
    "mounting_seed",
}


# `plantfuse sim truth` (drivers/sim/truth_file.py through its command module) is the simulator's
# tool for outside scorers: the one module above drivers/sim that may ask for the truth
TRUTH_TOOLS = {"plantfuse_station/commands/sim.py"}


def _product_files() -> list[Path]:
    out = []
    for top in PRODUCT:
        for p in sorted((ROOT / top).rglob("*.py")):
            if (ROOT / "drivers" / "sim") in p.parents or p.relative_to(
                ROOT
            ).as_posix() in TRUTH_TOOLS:
                continue
            out.append(p)
    return out


def truth_reads(source: str) -> list[tuple[int, str]]:
    """(line, what) for every read of the simulation section or the sim's truth in ``source``."""
    found = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Attribute) and node.attr in TRUTH_ATTRIBUTES:
            found.append((node.lineno, f".{node.attr}"))
        elif isinstance(node, ast.Constant) and node.value == "simulation":
            found.append((node.lineno, "'simulation' key"))
        elif isinstance(node, (ast.Import, ast.ImportFrom)):
            names = [node.module or ""] if isinstance(node, ast.ImportFrom) else []
            names += [a.name for a in node.names]
            if isinstance(node, ast.ImportFrom) and node.module == "drivers.sim":
                names += [f"drivers.sim.{a.name}" for a in node.names]
            for name in names:
                if name.startswith("drivers.sim.truth"):
                    found.append((node.lineno, f"import {name}"))
    return found


def test_the_checker_finds_the_ways_in() -> None:
    src = (
        "x = cfg.simulation.seed\ny = data['simulation']\nz = world.truth.depth_pose\n"
        "from drivers.sim.truth import station_truth\nfrom drivers.sim import truth\nok = cfg.devices\n"
    )
    lines = [line for line, _ in truth_reads(src)]
    assert set(lines) == {1, 2, 3, 4, 5}


def test_no_product_code_reads_the_simulation_truth() -> None:
    offenders = []
    for p in _product_files():
        for line, what in truth_reads(p.read_text()):
            offenders.append(f"{p.relative_to(ROOT)}:{line}: {what}")
    assert not offenders, "product code reads the simulation's truth:\n" + "\n".join(offenders)


def test_the_truth_command_is_the_only_way_in_and_nothing_reads_its_files() -> None:
    """The sim truth command reaches the truth only through drivers.sim.truth_file (its reads
    are that import and nothing else), nothing else imports the command or the module, and no
    product code names the truth file's format or file name (so none reads a truth folder)."""
    tool = ROOT / "plantfuse_station" / "commands" / "sim.py"
    reads = truth_reads(tool.read_text())
    assert reads and {what for _, what in reads} == {"import drivers.sim.truth_file"}, reads
    for p in _product_files():
        src = p.read_text()
        assert (
            "truth_file" not in src and "plantfuse.sim_truth" not in src and "truth.json" not in src
        ), p
        if p.name != "cli.py":
            assert "commands.sim" not in src and "commands import sim" not in src, p


def test_the_truth_defaults_to_nominal_plus_realistic_errors() -> None:
    for name in ("pushbroom.sim.yaml", "snapshot.sim.yaml"):
        cfg = load_station(ROOT / "configs" / name)
        truth = station_truth(cfg)
        d = cfg.devices
        dp = np.linalg.norm(truth.depth_pose.translation - np.asarray(d.depth.pose.position_mm))
        assert 0.3 < dp < 15.0, dp  # a tape-measured mounting: off by a few mm, not exact
        rot = d.depth.pose.to_pose().rotation.T @ truth.depth_pose.rotation
        angle = np.degrees(np.arccos(np.clip((np.trace(rot) - 1) / 2, -1, 1)))
        assert 0.05 < angle < 3.0, angle
        for light in d.lights:
            off = np.linalg.norm(truth.lamps[light.name] - np.asarray(light.position_mm))
            assert 0.5 < off < 30.0
        if d.line_camera is not None:
            rel = (
                truth.line_camera_optics.focal_length_px / d.line_camera.optics.focal_length_px - 1
            )
            assert 0 < abs(rel) <= 0.02 + 1e-12
        if d.snapshot_camera is not None:  # its intrinsics error is off until it can be calibrated
            assert (
                truth.snapshot_intrinsics.undistorted()
                == d.snapshot_camera.intrinsics.to_intrinsics()
            )
            moved = with_simulation(
                cfg,
                mounting_error=cfg.simulation.mounting_error.model_copy(
                    update={"area_focal_fraction": 0.015}
                ),
            )
            rel = station_truth(moved).snapshot_intrinsics.fx / d.snapshot_camera.intrinsics.fx - 1
            assert 0 < abs(rel) <= 0.03 + 1e-12
        # stable for the station, whatever plant it images
        again = station_truth(with_simulation(cfg, seed=cfg.simulation.seed + 1))
        assert np.allclose(again.depth_pose.matrix(), truth.depth_pose.matrix())


def test_ideal_truth_is_the_nominal_station_and_explicit_truth_wins() -> None:
    cfg = load_station(ROOT / "configs" / "pushbroom.sim.yaml")
    ideal = station_truth(with_simulation(cfg, ideal=True))
    lc = cfg.devices.line_camera
    assert np.allclose(ideal.line_camera_pose.matrix(), lc.pose.to_pose().matrix())
    assert ideal.line_camera_optics.focal_length_px == lc.optics.focal_length_px
    from drivers.sim.settings import SimulationTruth

    told = SimulationTruth.model_validate(
        {
            "line_camera": {"optics": {"focal_length_px": 2600.0, "principal_point_px": 390.0}},
            "lights": {"halogen_west": [-50.0, 0.0, 500.0]},
        }
    )
    t = station_truth(with_simulation(cfg, truth=told))
    assert t.line_camera_optics.focal_length_px == 2600.0
    assert np.allclose(t.lamps["halogen_west"], [-50.0, 0.0, 500.0])


def test_the_sim_renders_with_the_truth_and_drivers_report_the_nominal(pushbroom_cfg) -> None:
    from plantfuse_station.acquisition.station import build_station

    station = build_station(pushbroom_cfg)
    truth = station_truth(pushbroom_cfg)
    assert np.allclose(station.line_camera.truth.pose.matrix(), truth.line_camera_pose.matrix())
    assert np.allclose(station.world.lamps["halogen_west"].position_mm, truth.lamps["halogen_west"])
    from drivers.sim.timeloop import run

    described = run(station.lights[0].describe())
    assert described["position_mm"] == list(pushbroom_cfg.devices.lights[0].position_mm)


@pytest.mark.parametrize("name", ["pushbroom.sim.yaml", "snapshot.sim.yaml"])
def test_shipped_geometry_is_a_survey_not_the_truth(name) -> None:
    """The shipped geometry files hold the nominal (surveyed) mounting with its stated error,
    which the truth departs from by about that error."""
    cfg = load_station(ROOT / "configs" / name)
    geo = load_geometry(ROOT / "calibrations" / f"{cfg.station_id}.geometry.yaml", cfg.station_id)
    assert geo.survey is not None and geo.survey.position_error_mm > 0
    nominal = geometry_from_config(cfg)
    assert np.allclose(geo.depth_pose().matrix(), nominal.depth_pose().matrix())
    truth = station_truth(cfg)
    off = np.linalg.norm(geo.depth_pose().translation - truth.depth_pose.translation)
    assert 0 < off < 3 * np.sqrt(3) * geo.survey.position_error_mm


def test_in_the_endtoend_benchmark_only_the_scorer_reads_the_truth() -> None:
    """Issue 16: calibration and capture run as a user runs them; the station files are written
    (the simulation section set, never read back) by endtoend_station; endtoend_score reads the
    truth, and nothing else in the benchmark does (every endtoend module, present or future)."""
    bench = ROOT / "benchmarks"
    modules = sorted({*bench.glob("endtoend*.py"), *bench.glob("bench_endtoend*.py")})
    assert {p.name for p in modules} >= {
        "bench_endtoend.py",
        "endtoend_station.py",
        "endtoend_score.py",
    }
    for p in modules:
        if p.name in ("endtoend_score.py", "endtoend_station.py"):
            continue
        assert truth_reads(p.read_text()) == [], p.name
    # the runner hands the scorer only what is on disk: paths, the plant id and the station's own
    # white-board capture; it never builds a SimWorld or reads a scene's objects
    runner = (bench / "bench_endtoend.py").read_text()
    for node in ast.walk(ast.parse(runner)):
        if isinstance(node, ast.Attribute):
            assert node.attr not in {
                "objects",
                "leaves",
                "leaf_truth",
                "from_config",
                "present_plant",
            }, node.attr
    station_reads = truth_reads((bench / "endtoend_station.py").read_text())
    assert {what for _, what in station_reads} <= {"'simulation' key"}, station_reads
    src = (bench / "endtoend_station.py").read_text()
    for node in ast.walk(ast.parse(src)):  # the simulation section is written, not read
        if isinstance(node, ast.Attribute):
            assert node.attr not in TRUTH_ATTRIBUTES, node.attr
    assert truth_reads((bench / "endtoend_score.py").read_text()), (
        "the scorer is the truth's reader"
    )


class _Poison:
    """Stands for the simulation section: any use of it fails the test."""

    def __getattr__(self, name):
        raise AssertionError(f"processing read the simulation section (.{name})")

    def __bool__(self):
        raise AssertionError("processing tested the simulation section")

    def __eq__(self, other):
        raise AssertionError("processing compared the simulation section")

    __hash__ = None  # type: ignore[assignment]


def test_processing_runs_with_the_truth_poisoned(monkeypatch) -> None:
    """The dynamic side of the static check: a recorded sim capture is processed with its station
    file's ``simulation`` section replaced by an object that fails on any use and the sim's truth
    functions raising; the pipeline gives the same products as with them."""
    import dataclasses

    import drivers.sim.truth as truth_mod
    from drivers.sim.world import SimWorld
    from fusion_sim import cached_capture
    from plantfuse_station.stages.pipeline import run_pipeline

    cap = cached_capture("fusion_small.yaml")
    clean = run_pipeline(cap.inputs, Path(__import__("tempfile").mkdtemp()), ["fusion", "traits"])
    assert clean.errors == {}

    def refuse(*a, **k):
        raise AssertionError("processing asked the simulator for its truth")

    monkeypatch.setattr(truth_mod, "station_truth", refuse)
    import drivers.sim.truth_file as truth_file

    for name in ("read_truth", "write_truth", "station_record", "plant_scene_of"):
        monkeypatch.setattr(truth_file, name, refuse)
    monkeypatch.setattr(SimWorld, "from_config", classmethod(lambda cls, *a, **k: refuse()))
    station = cap.inputs.station.model_copy(update={"simulation": _Poison()})
    poisoned = dataclasses.replace(cap.inputs, station=station)
    out = run_pipeline(poisoned, Path(__import__("tempfile").mkdtemp()), ["fusion", "traits"])
    assert out.errors == {}, out.errors
    assert out.metrics["leaf_count"] == clean.metrics["leaf_count"]
    np.testing.assert_allclose(out.metrics["leaf_area_cm2"], clean.metrics["leaf_area_cm2"])
    (a,), (b,) = clean.data.clouds or [], out.data.clouds or []
    np.testing.assert_array_equal(a.points_mm, b.points_mm)
