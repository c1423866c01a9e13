"""Station files for the end-to-end benchmark: what the operator writes, in a fresh folder.

For each family the shipped sim station (``configs/<family>.sim.yaml``) is copied into a work
folder with a fresh, empty calibration folder (``processing.calibration`` points there; the
tape-measured geometry file, part of what an operator knows, is copied beside it) and two
settings of the simulated world, which only the simulator reads: ``simulation.plants: per_id``
(every plant id is its own generated plant with its own noise) and ``simulation.ideal`` for the
``_ideal`` run. A second file with ``simulation.scene: gauge`` stands for the operator putting
the reference gauge on the platform. This module writes the simulation section; it never reads
the truth (tests/test_truth_apart.py checks it).
"""

from __future__ import annotations

import shutil
from dataclasses import dataclass
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class Sizes:
    """What the benchmark reduces to fit its time budget (figures that do not depend on them)."""

    plants: int = 5  # the "at least five" per station
    pushbroom_bands: int = 60  # 10 nm over 400-1000 (582 in the paper): enough for the red edge
    # 4 of the holder's 15 views: the multiview figure is a mean over view pairs, and < 8 views make
    # the captures register through the stored camera model (calibrate registration), as a station does
    snapshot_views: int = 4
    registration_views: int = (
        9  # a plant-fitted `calibrate registration` (>= its 8 views, one spare; not run)
    )
    intrinsics_views: int = (
        16  # `calibrate intrinsics --camera snapshot` (calibration.target_views)
    )
    registration_target_poses: int = 10  # `calibrate registration --target` (7 fitted, 3 held out)
    # rig positions for `calibrate reference`: the pushbroom's every 14th of 70 (5; each position is
    # a scan of ~15 s), the snapshot's every 2nd (35; one frame each). The snapshot correction
    # depends on it: the same five plants' captures corrected with 5 positions / 40 epochs gave
    # 71.0 % RMSE reduction (unflagged) and with 35 / 80 gave 79.1 % (issue 16 note)
    reference_stride: int = 14
    reference_epochs: int = 40
    snapshot_reference_stride: int = 2
    snapshot_reference_epochs: int = 80

    def reference(self, family: str) -> tuple[int, int]:
        """(stride, epochs) of ``calibrate reference`` for ``family``."""
        if family == "snapshot":
            return self.snapshot_reference_stride, self.snapshot_reference_epochs
        return self.reference_stride, self.reference_epochs


@dataclass(frozen=True)
class StationFiles:
    family: str
    ideal: bool
    folder: Path
    station: Path  # the plants
    gauge: Path  # the same station with the gauge in front of it
    registration: Path  # snapshot: the station file for the registration calibration's capture
    calibration: Path  # processing.calibration (does not exist until calibrated)

    @property
    def tag(self) -> str:
        return self.family + ("_ideal" if self.ideal else "")


def _load(family: str) -> dict:
    return yaml.safe_load((ROOT / "configs" / f"{family}.sim.yaml").read_text())


def write_station(family: str, ideal: bool, work: Path, sizes: Sizes) -> StationFiles:
    folder = Path(work) / (family + ("_ideal" if ideal else ""))
    cal_dir = folder / "calibration"
    cal_dir.mkdir(parents=True, exist_ok=True)
    data = _load(family)
    station_id = data["station_id"]
    shutil.copy(
        ROOT / "calibrations" / f"{station_id}.geometry.yaml",
        cal_dir / f"{station_id}.geometry.yaml",
    )
    data["processing"]["calibration"] = f"calibration/{station_id}.json"
    data["processing"].pop("reference_model", None)
    data["storage"]["output_dir"] = "captures"
    if family == "pushbroom":
        data["devices"]["line_camera"]["bands"]["count"] = sizes.pushbroom_bands
    else:
        data["capture"]["views"] = sizes.snapshot_views
    sim = data.setdefault("simulation", {})
    sim["plants"] = "per_id"
    sim["ideal"] = bool(ideal)
    station = folder / "station.yaml"
    station.write_text(yaml.safe_dump(data, sort_keys=False))
    gauge = dict(data, simulation={**sim, "scene": "gauge"})
    gauge_path = folder / "station.gauge.yaml"
    gauge_path.write_text(yaml.safe_dump(gauge, sort_keys=False))
    registration = folder / "station.registration.yaml"
    if family == "snapshot":  # calibrate registration fits over more views than a capture needs
        reg = dict(data, capture={**data["capture"], "views": sizes.registration_views})
        registration.write_text(yaml.safe_dump(reg, sort_keys=False))
    return StationFiles(
        family, ideal, folder, station, gauge_path, registration, cal_dir / f"{station_id}.json"
    )


def write_heads_station(
    work: Path,
    bands: int,
    depth_frames: int | None = None,
    line_rate_hz: float | None = None,
    stages: list[str] | None = None,
) -> StationFiles:
    """The shipped two-head station (``configs/pushbroom-two-heads.sim.yaml``: top + side) in a
    fresh folder, every head's line camera at ``bands`` bands (and ``line_rate_hz``), its
    shipped calibration copied in (a gauge calibration of every head, ``plantfuse calibrate
    gauge`` on that station) and ``simulation.plants: per_id``."""
    folder = Path(work) / "two_heads"
    cal_dir = folder / "calibration"
    cal_dir.mkdir(parents=True, exist_ok=True)
    data = yaml.safe_load((ROOT / "configs" / "pushbroom-two-heads.sim.yaml").read_text())
    station_id = data["station_id"]
    for suffix in (".json", ".geometry.yaml"):
        src = ROOT / "calibrations" / f"{station_id}{suffix}"
        if src.exists():
            shutil.copy(src, cal_dir / src.name)
    data["processing"]["calibration"] = f"calibration/{station_id}.json"
    data["processing"].pop("reference_model", None)
    if stages is not None:
        data["processing"]["stages"] = list(stages)
    data["storage"]["output_dir"] = "captures"
    for head in data["devices"]["heads"]:
        head["line_camera"]["bands"]["count"] = bands
        if line_rate_hz is not None:
            head["line_camera"]["frame_rate_hz"] = line_rate_hz
    if depth_frames is not None:
        data["capture"]["depth_frames"] = depth_frames
    sim = data.setdefault("simulation", {})
    sim["plants"] = "per_id"
    station = folder / "station.yaml"
    station.write_text(yaml.safe_dump(data, sort_keys=False))
    return StationFiles(
        "two_heads", False, folder, station, station, station, cal_dir / f"{station_id}.json"
    )
