"""The files a station's configured processing stages need, and which of them are missing.

``plantfuse config check`` reports each (naming the stage), so that a missing calibration or
reference model is found before a capture, not as a failed stage after it.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from drivers.geometry import PinholeIntrinsics
from plantfuse_station.config import StationConfig


@dataclass
class CalibrationCheck:
    path: Path | None
    data: dict[str, Any] | None
    problem: str = ""


def check_calibration(cfg: StationConfig) -> CalibrationCheck:
    """Load the station's calibration (``processing.calibration``) if it can be used.

    Pushbroom files go through :func:`calibration.model.load_calibration` (schema and station
    id checked). Other families: a JSON object whose ``station_id``, if present, must match;
    a snapshot station's registration camera model, if present, must parse.
    """
    path = cfg.resolve(cfg.processing.calibration)
    if path is None:
        return CalibrationCheck(None, None, "no calibration configured (processing.calibration)")
    if not path.exists():
        return CalibrationCheck(path, None, f"calibration file {path} does not exist")
    try:
        if cfg.family == "pushbroom":
            from calibration.model import load_calibration, station_optics

            load_calibration(path, cfg.station_id, **station_optics(cfg))
        data = json.loads(path.read_text())
        if not isinstance(data, dict):
            raise ValueError(f"{path}: expected a JSON object")
        if data.get("station_id", cfg.station_id) != cfg.station_id:
            raise ValueError(
                f"{path}: calibration is for station {data.get('station_id')!r}, "
                f"not {cfg.station_id!r}"
            )
        if cfg.family == "snapshot":
            from processing.registration.camera_model import camera_model_from_calibration

            try:
                camera_model_from_calibration(data)
            except ValueError as e:
                raise ValueError(f"{path}: {e}") from None
    except (ValueError, OSError) as e:
        return CalibrationCheck(path, None, str(e))
    return CalibrationCheck(path, data)


@dataclass(frozen=True)
class StageFileProblem:
    stage: str
    what: str  # calibration | reference model | geometry file
    path: Path | None
    problem: str
    required: bool = True  # False: the stage has a fallback (said in ``problem``)

    def line(self) -> str:
        head = "stage" if self.required else "note: stage"
        return f"{head} {self.stage} needs the {self.what}: {self.problem}"


def area_intrinsics(cfg: StationConfig) -> dict[str, PinholeIntrinsics]:
    """The station's calibrated area-camera intrinsics (``<station_id>.intrinsics.json``, written by
    ``plantfuse calibrate intrinsics``): camera name -> PinholeIntrinsics; {} without the file."""
    from calibration.intrinsics import load_area_intrinsics
    from plantfuse_station.geometry import intrinsics_path

    return load_area_intrinsics(intrinsics_path(cfg), cfg.station_id)


def stage_file_problems(cfg: StationConfig) -> list[StageFileProblem]:
    from plantfuse_station.geometry import geometry_path, reference_model_path
    from plantfuse_station.stages.pipeline import stages_needing_calibration

    stages = list(cfg.processing.stages)
    out: list[StageFileProblem] = []
    needing = stages_needing_calibration(stages)
    if needing:
        cal = check_calibration(cfg)
        if cal.problem:
            for stage in needing:
                out.append(StageFileProblem(stage, "calibration", cal.path, cal.problem))
    if "registration" in stages and cfg.devices.snapshot_camera is not None:
        from plantfuse_station.geometry import intrinsics_path

        ip = intrinsics_path(cfg)
        try:
            have = area_intrinsics(cfg)
            problem = "" if "snapshot" in have else f"{ip} has no snapshot camera"
        except ValueError as e:
            problem = str(e)
        if not ip.exists():
            problem = f"{ip} does not exist"
        if problem:
            out.append(
                StageFileProblem(
                    "registration",
                    "snapshot camera intrinsics",
                    ip,
                    f"{problem}; the snapshot images are registered without undistortion "
                    "(`plantfuse calibrate intrinsics --camera snapshot`)",
                    required=False,
                )
            )
    if "correction" in stages:
        ref = reference_model_path(cfg)
        if not ref.exists():
            where = (
                "processing.reference_model"
                if cfg.processing.reference_model
                else "the default path"
            )
            out.append(
                StageFileProblem(
                    "correction",
                    "reference model",
                    ref,
                    f"{ref} does not exist ({where}; "
                    "train one with `plantfuse calibrate reference`)",
                )
            )
        geo = geometry_path(cfg)
        if not geo.exists():
            out.append(
                StageFileProblem(
                    "correction",
                    "geometry file",
                    geo,
                    f"{geo} does not exist; the lamp positions will come from the capture's "
                    "recorded lamps",
                    required=False,
                )
            )
    return out
