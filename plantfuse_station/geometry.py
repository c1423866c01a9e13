"""The station geometry file: what was *measured* about a station that light-field correction
needs and a calibration does not give.

YAML, validated by pydantic, kept beside the station calibration as
``<calibration folder>/<station_id>.geometry.yaml``::

    station_id: snapshot-sim-01
    spectral_camera:            # the spectral camera's mounting (optical centre, OpenCV axes)
      pose: {position_mm: [55, -750, 640], rotation_deg: [-130, 0.8, -1.5]}
      intrinsics: {width: 409, height: 216, fx: 580, fy: 580, cx: 206.3, cy: 106.9}
    depth_camera:               # the depth sensor's mounting (its intrinsics come with its frames)
      pose: {position_mm: [0, -750, 640], rotation_deg: [-130, 0, 0]}
    holder_axis: {position_mm: [0, 0, 0], direction: [0, 0, 1]}   # snapshot: rotating holder
    lamps:                      # optional; default: the station file's lights
      - {name: halogen, position_mm: [350, -550, 700]}
    reference_material:         # the hemispheres' reflectance (certificate or spectrometer)
      name: sintered PTFE
      reflectance: 0.97         # a constant, or
      spectrum: [[650, 0.969], [700, 0.97], ...]   # (wavelength nm, reflectance) pairs

All poses are in the station frame (docs/conventions.md). They are surveyed (tape, laser distance
meter) or calibrated, never a simulation's hidden truth: ``python -m plantfuse_station.geometry
CONFIG`` writes the station file's nominal mounting with the survey's stated error (``survey:``,
default a tape measure: 5 mm, 1 deg, lamps 10 mm); a simulated station's actual mounting departs
from it by about that much (``simulation.mounting_error``). The
pushbroom station takes its camera and depth poses from its calibration instead and needs only
``lamps`` and ``reference_material`` here.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from pydantic import Field, ValidationError, model_validator

from drivers.geometry import Pose
from drivers.reference_materials import sintered_ptfe
from drivers.settings import IntrinsicsConfig, PoseConfig, Strict, Vec3

from plantfuse_station.config import (
    NO_VALUE,
    ConfigError,
    StationConfig,
    load_station,
    load_yaml,
    problems_of,
)

__all__ = [
    "StationGeometry",
    "load_geometry",
    "geometry_path",
    "reference_model_path",
    "geometry_from_config",
]


class MountedCamera(Strict):
    pose: PoseConfig
    intrinsics: IntrinsicsConfig | None = None


class HolderAxis(Strict):
    position_mm: Vec3 = (0.0, 0.0, 0.0)
    direction: Vec3 = (0.0, 0.0, 1.0)


class LampPosition(Strict):
    name: str = Field(min_length=1)
    position_mm: Vec3
    # where a calibrated position comes from (calibration.provenance.make_provenance, plus the
    # fit's figures); None for a surveyed one
    provenance: dict[str, Any] | None = None


class ReferenceMaterial(Strict):
    name: str = "reference"
    reflectance: float | None = Field(default=None, gt=0, le=1.5)
    spectrum: list[tuple[float, float]] | None = None

    @model_validator(mode="after")
    def _one(self) -> ReferenceMaterial:
        if (self.reflectance is None) == (self.spectrum is None):
            raise ValueError(
                "give exactly one of reflectance (a constant) or spectrum ([[nm, reflectance], ...])"
            )
        if self.spectrum is not None:
            wl = [w for w, _ in self.spectrum]
            if len(wl) < 2 or any(b <= a for a, b in zip(wl, wl[1:])):
                raise ValueError("spectrum wavelengths must be at least two, strictly increasing")
            bad = [r for _, r in self.spectrum if not 0 < r <= 1.5]
            if bad:
                raise ValueError(f"spectrum reflectance must be in (0, 1.5], got {bad[0]}")
        return self

    def at(self, wavelengths_nm: np.ndarray) -> np.ndarray:
        """Reflectance at the given band centres (linear interpolation; refuses extrapolation
        beyond 5 nm)."""
        wl = np.asarray(wavelengths_nm, float)
        if self.reflectance is not None:
            return np.full(wl.shape, float(self.reflectance))
        s = np.asarray(self.spectrum, float)
        if wl.min() < s[0, 0] - 5 or wl.max() > s[-1, 0] + 5:
            raise ValueError(
                f"reference_material.spectrum covers {s[0, 0]:.0f}-{s[-1, 0]:.0f} nm, "
                f"bands span {wl.min():.0f}-{wl.max():.0f} nm"
            )
        return np.interp(wl, s[:, 0], s[:, 1])


class Survey(Strict):
    """Where the poses of a geometry file come from and how good they are (1 sigma, per axis)."""

    source: str = Field(
        min_length=1, description="e.g. 'tape-measured nominal mounting', 'calibration'"
    )
    position_error_mm: float = Field(gt=0)
    rotation_error_deg: float = Field(gt=0)
    lamp_position_error_mm: float = Field(gt=0)
    date: str | None = None


class StationGeometry(Strict):
    station_id: str = Field(min_length=1)
    survey: Survey | None = None
    spectral_camera: MountedCamera | None = None
    depth_camera: MountedCamera | None = None
    holder_axis: HolderAxis | None = None
    lamps: list[LampPosition] | None = None
    reference_material: ReferenceMaterial

    def lamp_positions(self, cfg: StationConfig | None = None) -> tuple[list[str], np.ndarray]:
        """Lamp names and station-frame positions (L, 3): this file's, else the station file's."""
        if self.lamps:
            return [lamp.name for lamp in self.lamps], np.array(
                [lamp.position_mm for lamp in self.lamps], float
            )
        if cfg is None:
            raise ValueError("the geometry file lists no lamps and no station file was given")
        lights = cfg.devices.lights
        return [light.name for light in lights], np.array(
            [light.position_mm for light in lights], float
        )

    def spectral_pose(self) -> Pose:
        if self.spectral_camera is None:
            raise ValueError(f"geometry for {self.station_id!r} has no spectral_camera")
        return self.spectral_camera.pose.to_pose()

    def depth_pose(self) -> Pose:
        if self.depth_camera is None:
            raise ValueError(f"geometry for {self.station_id!r} has no depth_camera")
        return self.depth_camera.pose.to_pose()


def geometry_path(cfg: StationConfig) -> Path:
    """``<calibration folder>/<station_id>.geometry.yaml`` (calibration folder: that of
    ``processing.calibration``, else ``calibrations/`` beside the station file's folder)."""
    return calibration_dir(cfg) / f"{cfg.station_id}.geometry.yaml"


def _head_infix(cfg: StationConfig, head: str | None) -> str:
    """'' for the primary head (or ``head`` None: a one-head station's files keep their names),
    else ``.<head>``; an unknown head is an error naming the station's heads."""
    if head is None:
        return ""
    names = cfg.head_names()
    if head not in names:
        raise ValueError(f"station {cfg.station_id!r} has no head {head!r} (heads: {names})")
    return "" if head == names[0] else f".{head}"


def spectral_calibration_path(cfg: StationConfig, head: str | None = None) -> Path:
    """``<calibration folder>/<station_id>.spectral.json`` (``plantfuse calibrate spectral``); a
    several-head station's other heads: ``<station_id>.<head>.spectral.json``."""
    return calibration_dir(cfg) / f"{cfg.station_id}{_head_infix(cfg, head)}.spectral.json"


def white_reference_path(cfg: StationConfig, head: str | None = None) -> Path:
    """``<calibration folder>/<station_id>.white.npz`` (``plantfuse calibrate white``); a
    several-head station's other heads: ``<station_id>.<head>.white.npz``."""
    return calibration_dir(cfg) / f"{cfg.station_id}{_head_infix(cfg, head)}.white.npz"


def intrinsics_path(cfg: StationConfig) -> Path:
    """``<calibration folder>/<station_id>.intrinsics.json`` (``plantfuse calibrate intrinsics``)."""
    return calibration_dir(cfg) / f"{cfg.station_id}.intrinsics.json"


def reference_model_path(cfg: StationConfig, head: str | None = None) -> Path:
    """``processing.reference_model``, else ``<calibration folder>/<station_id>.reference.json``;
    a several-head station's other heads: ``<station_id>.<head>.reference.json`` (the light field
    a reference model learns is its own camera's: another head's does not apply)."""
    infix = _head_infix(cfg, head)
    if infix:
        return calibration_dir(cfg) / f"{cfg.station_id}{infix}.reference.json"
    p = cfg.resolve(cfg.processing.reference_model)
    return p if p is not None else calibration_dir(cfg) / f"{cfg.station_id}.reference.json"


def source_checkout() -> Path:
    """The folder this software runs from (its repository, when installed editable)."""
    return Path(__file__).resolve().parents[1]


def user_calibration_dir(cfg: StationConfig) -> Path:
    """``$XDG_DATA_HOME/plantfuse/calibrations/<station_id>`` (``~/.local/share/...``)."""
    import os

    base = Path(os.environ.get("XDG_DATA_HOME") or Path.home() / ".local" / "share")
    return base / "plantfuse" / "calibrations" / cfg.station_id


def default_output(cfg: StationConfig, path: Path) -> tuple[Path, str]:
    """Where a calibration command writes by default: ``path`` (the station's calibration folder),
    unless that is inside this software's checkout (the shipped calibrations), then the same name
    in :func:`user_calibration_dir`. Returns the path and a note for the operator ('' if unchanged)."""
    if not path.resolve().is_relative_to(source_checkout()):
        return path, ""
    new = user_calibration_dir(cfg) / path.name
    return new, (
        f"note: the station's calibration folder {path.parent} is this software's checkout; writing "
        f"{new} instead (pass --out to choose; point processing.calibration's folder there to use it)"
    )


def keep_previous(path: Path) -> Path | None:
    """Copy an existing ``path`` into ``<its folder>/previous/<UTC time>/`` before it is replaced."""
    import shutil
    from datetime import datetime, timezone

    if not path.exists():
        return None
    dest = (
        path.parent / "previous" / datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%SZ") / path.name
    )
    dest.parent.mkdir(parents=True, exist_ok=True)
    shutil.copy2(path, dest)
    return dest


def calibration_dir(cfg: StationConfig) -> Path:
    """The folder a station's calibration files live in: beside its calibration file, else the
    station file's ``calibrations/`` folder."""
    cal = cfg.resolve(cfg.processing.calibration)
    if cal is not None:
        return cal.parent
    base = Path(cfg.source_path).parent if cfg.source_path else Path.cwd()
    return base.parent / "calibrations"


def load_geometry(path: str | Path, station_id: str | None = None) -> StationGeometry:
    """Load and validate a geometry file; refuses one of another station. A missing file names
    the command that makes it."""
    if not Path(path).exists():
        raise ConfigError(
            str(path),
            [
                (
                    "(file)",
                    "no such geometry file; make it from the station file's mounting "
                    "with `python -m plantfuse_station.geometry STATION --out "
                    f"{path}` (or run every calibration: `plantfuse calibrate all --config "
                    "STATION`)",
                    NO_VALUE,
                )
            ],
        )
    data = load_yaml(path)
    if not isinstance(data, dict):
        raise ConfigError(str(path), [("(top level)", "expected a mapping of settings", data)])
    try:
        geo = StationGeometry.model_validate(data)
    except ValidationError as e:
        raise ConfigError(str(path), problems_of(e)) from None
    if station_id is not None and geo.station_id != station_id:
        raise ConfigError(
            str(path),
            [
                (
                    "station_id",
                    f"geometry is for another station, not {station_id!r}",
                    geo.station_id,
                )
            ],
        )
    return geo


TAPE_SURVEY = Survey(
    source="tape-measured nominal mounting (station file)",
    position_error_mm=5.0,
    rotation_error_deg=1.0,
    lamp_position_error_mm=10.0,
)


def geometry_from_config(
    cfg: StationConfig,
    reference_spectrum: list[tuple[float, float]] | None = None,
    reflectance: float | None = None,
    survey: Survey = TAPE_SURVEY,
) -> StationGeometry:
    """The geometry of a station as its station file mounts it: the nominal, tape-measured values,
    with the survey's stated error (for a simulated station too: its actual mounting is hidden).
    A simulated station's reference material is sintered PTFE at its certificate's curve."""
    d = cfg.devices
    spec = d.snapshot_camera
    if reference_spectrum is None and reflectance is None:
        if not cfg.is_simulated:
            raise ValueError("give the reference material's reflectance for a real station")
        wl = np.arange(400.0, 1001.0, 10.0)
        reference_spectrum = [(float(w), round(float(r), 5)) for w, r in zip(wl, sintered_ptfe(wl))]
    axis = None
    if d.rotation is not None:
        x, y, z = d.rotation.axis_position_mm
        axis = HolderAxis(position_mm=(float(x), float(y), float(z)))
    return StationGeometry(
        station_id=cfg.station_id,
        survey=survey,
        spectral_camera=MountedCamera(pose=spec.pose, intrinsics=spec.intrinsics)
        if spec is not None
        else None,
        depth_camera=MountedCamera(pose=d.depth.pose),
        holder_axis=axis,
        lamps=[LampPosition(name=light.name, position_mm=light.position_mm) for light in d.lights],
        reference_material=ReferenceMaterial(
            name="sintered PTFE", reflectance=reflectance, spectrum=reference_spectrum
        ),
    )


def write_geometry(geo: StationGeometry, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    data = geo.model_dump(mode="json", exclude_none=True)
    head = (
        "# Station geometry (plantfuse_station/geometry.py): measured mounting of cameras and lamps in\n"
        "# the station frame (mm, degrees) and the reference material's reflectance.\n"
    )
    path.write_text(
        head + yaml.safe_dump(data, sort_keys=False, default_flow_style=None, width=110)
    )
    return path


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m plantfuse_station.geometry",
        description="write a station geometry file from a station file's mounting",
    )
    p.add_argument("config")
    p.add_argument("--out", help="default: <calibration folder>/<station_id>.geometry.yaml")
    p.add_argument(
        "--reflectance", type=float, help="reference material reflectance (real stations)"
    )
    a = p.parse_args(argv)
    cfg = load_station(a.config)
    geo = geometry_from_config(cfg, reflectance=a.reflectance)
    out = write_geometry(geo, a.out or geometry_path(cfg))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
