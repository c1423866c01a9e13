"""Which input of ``python -m benchmarks correction`` sets its reflectance figure: the same
benchmark (:mod:`benchmarks.bench_correction`, its ``--quick`` sizes: every 5th rig position,
60 epochs, 5 views; no timings) run with one input of the station swapped at a time.

Variants (``python -m benchmarks.correction_inputs VARIANT [VARIANT ...]``):

* ``shipped``: the geometry file in ``calibrations/`` as it is (its surveyed snapshot pose,
  nominal snapshot intrinsics, its lamps), as the benchmark runs;
* ``stored_model``: the snapshot camera mapped by the station's stored camera model
  (``processing.calibration``'s registration model, the snapshot camera in the RGB-D frame) and
  its calibrated lens (``.intrinsics.json``), as ``plantfuse calibrate reference`` and the
  pipeline's correction stage do; lamps and depth pose from the geometry file;
* ``folder=DIR``: as ``stored_model`` with everything (geometry file with its lamps, camera
  model, lens) from the calibration folder ``DIR`` of ``plantfuse calibrate all`` (its
  ``<station_id>.station.yaml``);
* ``true_cameras`` (**ceiling**): the simulator's true snapshot pose, intrinsics and lens and the
  true depth pose; lamps from the geometry file;
* ``true_cameras_lamps`` (**ceiling**): as ``true_cameras`` and the true lamp positions.

The reference set of each variant is captured again (its own cache file in a temporary folder).
Figures go to ``benchmarks/results/correction_inputs.json`` (one entry per variant, with its run
record). The ceiling variants read the simulator's truth (drivers/sim/truth.py): a scorer's
diagnostic, never what a station knows.
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks import bench_correction as bc

VARIANTS = ("shipped", "stored_model", "true_cameras", "true_cameras_lamps")
RESULTS = bc.ROOT / "benchmarks" / "results" / "correction_inputs.json"


class _Intrinsics:
    def __init__(self, intr) -> None:
        self._intr = intr

    def to_intrinsics(self):
        return self._intr


class _Camera:
    def __init__(self, pose, intr) -> None:
        self.pose = pose
        self.intrinsics = _Intrinsics(intr)


class SwappedGeometry:
    """A station geometry with some of its inputs replaced (everything else delegated)."""

    def __init__(self, geo, spectral_pose=None, depth_pose=None, spectral_intr=None, lamps=None):
        self._geo = geo
        self._spectral_pose = spectral_pose or geo.spectral_pose()
        self._depth_pose = depth_pose or geo.depth_pose()
        intr = spectral_intr or geo.spectral_camera.intrinsics.to_intrinsics()
        self.spectral_camera = _Camera(geo.spectral_camera.pose, intr)
        self._lamps = lamps

    def __getattr__(self, name: str) -> Any:
        return getattr(self._geo, name)

    def spectral_pose(self):
        return self._spectral_pose

    def depth_pose(self):
        return self._depth_pose

    def lamp_positions(self, cfg=None):
        names, pos = self._geo.lamp_positions(cfg)
        if self._lamps is None:
            return names, pos
        return names, np.array([self._lamps[n] for n in names], float)


def swapped(variant: str, cfg, geo) -> SwappedGeometry:
    if variant == "shipped":
        return SwappedGeometry(geo)
    if variant == "stored_model" or variant.startswith("folder="):
        from plantfuse_station.commands.calibrate_reference import _snapshot_camera_from_data

        if variant.startswith("folder="):
            from plantfuse_station.geometry import geometry_path, load_geometry

            cfg = bc.load_station(Path(variant[7:]) / f"{cfg.station_id}.station.yaml")
            geo = load_geometry(geometry_path(cfg), cfg.station_id)
        spectral_in_depth, lens = _snapshot_camera_from_data(cfg)
        if spectral_in_depth is None:
            raise ValueError("the station's calibration has no camera model")
        return SwappedGeometry(
            geo, spectral_pose=geo.depth_pose().compose(spectral_in_depth), spectral_intr=lens
        )
    from drivers.sim.truth import station_truth

    t = station_truth(cfg)
    lamps = t.lamps if variant == "true_cameras_lamps" else None
    if variant not in ("true_cameras", "true_cameras_lamps"):
        raise ValueError(f"unknown variant {variant!r} (known: {VARIANTS})")
    return SwappedGeometry(geo, t.snapshot_pose, t.depth_pose, t.snapshot_intrinsics, lamps)


def run_variant(variant: str, work: Path) -> dict[str, float]:
    real_load = bc.load_geometry

    def load(path, station_id):
        cfg = bc.load_station(bc.CONFIG)
        return swapped(variant, cfg, real_load(path, station_id))

    bc.load_geometry = load  # type: ignore[assignment]
    tag = variant.replace("/", "_").replace("=", "_")
    bc.reference_cache = lambda cfg, positions: work / f"reference_{tag}.npz"  # type: ignore[assignment]
    try:
        return {
            f.name: float(f.value) for f in bc.run(quick=True, speed=False, stored_camera=False)
        }
    finally:
        bc.load_geometry = real_load  # type: ignore[assignment]


def main(argv: list[str]) -> int:
    from benchmarks.__main__ import run_record, source_state

    variants = argv or list(VARIANTS)
    source = source_state()
    with tempfile.TemporaryDirectory(prefix="correction-inputs-") as tmp:
        for v in variants:
            t0, load0 = time.perf_counter(), os.getloadavg()[0]
            figs = run_variant(v, Path(tmp))
            rec = run_record(
                f"correction_inputs {v}", True, load0, time.perf_counter() - t0, source
            )
            out = json.loads(RESULTS.read_text()) if RESULTS.exists() else {}
            out[v] = {"figures": figs, "run": rec}
            RESULTS.write_text(json.dumps(out, indent=1, sort_keys=True))
            keys = (
                "reflectance_rmse_uncorrected",
                "reflectance_rmse_ann",
                "reflectance_rmse_reduction_pct",
                "reflectance_rmse_all_leaf_reduction_pct",
                "leaf_points_flagged_pct",
                "multiview_distance_reduction_pct",
                "reference_r2",
            )
            print(v, {k: round(figs[k], 4) for k in keys}, f"{time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
