"""Processing pipeline: named stages run in order on one capture.

A stage is a function ``stage(inputs: CaptureInputs, products: Products) -> None`` registered
under a name with :func:`register_stage`. It reads the capture (``inputs``, the same whether it
comes from a live run or from replaying an MCAP file) and what earlier stages left in
``products.data``, writes its files into ``products.out_dir`` through :meth:`Products.add_file`
and its figures into ``products.metrics``. The numerical work lives in :mod:`processing` as
pure functions on arrays; stages are the thin glue. A stage that raises is logged and does not
stop the capture's other products (see :func:`run_pipeline`).
"""

from __future__ import annotations

import logging
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from drivers.base import DepthFrame, SnapshotFrame

log = logging.getLogger(__name__)


@dataclass
class LampInfo:
    name: str
    position_mm: np.ndarray  # station frame
    power_w: float


@dataclass
class SnapshotView:
    """One view of the snapshot station: holder angle, RGB-D frame (colour + registered depth,
    averaged over the configured frames) and the spectral frame."""

    angle_deg: float
    rgbd: DepthFrame
    spectral: SnapshotFrame


@dataclass
class CaptureInputs:
    """Everything the processing stages may use of one capture.

    Pushbroom: ``depth`` (averaged ToF frame, taken with the stage at ``depth_stage_position_mm``)
    and the cube ``(lines, pixels, bands)`` (may be a ``numpy.memmap``: stream it, never copy it
    whole) with per-line measured stage positions and device timestamps.
    Snapshot: ``views``.
    """

    capture_id: str
    station: Any  # plantfuse_station.config.StationConfig
    calibration: dict[str, Any] | None
    family: str
    plant_id: str = ""
    started_ns: int = 0
    lamps: list[LampInfo] = field(default_factory=list)
    # pushbroom
    depth: DepthFrame | None = None
    depth_stage_position_mm: float | None = None
    cube: np.ndarray | None = None
    wavelengths_nm: np.ndarray | None = None
    line_positions_mm: np.ndarray | None = None
    line_timestamps_ns: np.ndarray | None = None
    line_indices: np.ndarray | None = None
    # the capture's own dark reference: mean DN (pixels, bands) of the lines recorded with no light
    # on the sensor (TOPIC_DARK_LINE); None for recordings made before captures took one
    dark_frame: np.ndarray | None = None
    dark_lines: int = 0
    # snapshot
    views: list[SnapshotView] = field(default_factory=list)
    reference_model: Any = None  # path or loaded model, for the correction stage
    extra: dict[str, Any] = field(default_factory=dict)


@dataclass
class Products:
    out_dir: Path
    files: dict[str, Path] = field(default_factory=dict)
    metrics: dict[str, Any] = field(default_factory=dict)
    data: dict[str, Any] = field(default_factory=dict)  # in-memory hand-over between stages
    errors: dict[str, str] = field(default_factory=dict)
    stages_run: list[str] = field(default_factory=list)
    # things an operator should see although the stage succeeded (e.g. a camera seems to have
    # moved since calibration): {stage: [message, ...]}, shown by `plantfuse capture` and status
    warnings: dict[str, list[str]] = field(default_factory=dict)

    def warn(self, stage: str, message: str) -> None:
        self.warnings.setdefault(stage, []).append(message)

    def add_file(self, key: str, path: Path) -> Path:
        self.files[key] = Path(path)
        return Path(path)

    def path(self, name: str) -> Path:
        self.out_dir.mkdir(parents=True, exist_ok=True)
        return self.out_dir / name


StageFn = Callable[[CaptureInputs, Products], None]
_STAGES: dict[str, StageFn] = {}
_NEEDS_CALIBRATION: set[str] = set()
# modules that register stages when imported; a missing one is reported, not fatal
STAGE_MODULES = [
    "plantfuse_station.stages",
]


def register_stage(name: str, needs_calibration: bool = False) -> Callable[[StageFn], StageFn]:
    """Register ``fn`` as stage ``name``; ``needs_calibration``: it cannot run without the
    station calibration (so a capture without one warns that it will fail)."""
    def deco(fn: StageFn) -> StageFn:
        _STAGES[name] = fn
        if needs_calibration:
            _NEEDS_CALIBRATION.add(name)
        return fn

    return deco


def stages_needing_calibration(stages: list[str]) -> list[str]:
    """Those of ``stages`` that cannot run without the station calibration."""
    available_stages()
    return [s for s in stages if s in _NEEDS_CALIBRATION]


def available_stages() -> dict[str, StageFn]:
    import importlib

    for mod in STAGE_MODULES:
        importlib.import_module(mod)
    return dict(_STAGES)


def run_pipeline(inputs: CaptureInputs, out_dir: Path, stages: list[str]) -> Products:
    """Run ``stages`` in order. Unknown or failing stages are recorded in ``products.errors``;
    a stage whose input an earlier failure removed fails with a clear message of its own."""
    registry = available_stages()
    products = Products(Path(out_dir))
    for name in stages:
        fn = registry.get(name)
        if fn is None:
            products.errors[name] = f"unknown stage {name!r}; known: {sorted(registry)}"
            log.error("capture %s: %s", inputs.capture_id, products.errors[name])
            continue
        try:
            fn(inputs, products)
            products.stages_run.append(name)
        except Exception as e:  # noqa: BLE001 - a failing stage must not lose the capture
            products.errors[name] = f"{type(e).__name__}: {e}"
            log.error("capture %s: stage %s failed: %s\n%s", inputs.capture_id, name, e, traceback.format_exc())
    return products
