"""Processing pipeline: named stages run in order on one capture.

A stage is a function ``stage(inputs: CaptureInputs, products: Products) -> None`` registered
under a name with :func:`register_stage`, which declares what it needs and what it gives
(DESIGN.md, "Stages exchange typed data"):

- ``needs``: fields of :class:`CaptureInputs` (``depth``, ``cube``, ``calibration``, ``views``, ...)
  or of :class:`StageData` (``clouds``, ...) that must be present (not None, not empty);
- ``uses``: fields it reads when they are there (optional inputs, for the plan and the docs);
- ``gives``: the :class:`StageData` fields it fills;
- ``families``: the station families it is for (empty: both).

:func:`run_pipeline` checks a stage's declaration before running it: a capture of the wrong
family, or a missing need (named, with the stages that give it and why they did not), is the
stage's error without calling it; a stage that returns without giving what it declared is an
error too. :func:`plan_problems` checks the order of a stage list before any capture (a need
that no earlier stage gives). The stage reads the capture (``inputs``) and what earlier stages
left in ``products.data``, writes its files into ``products.out_dir`` through
:meth:`Products.add_file` and its figures into ``products.metrics``. The numerical work lives
in :mod:`processing` as pure functions on arrays; stages are the thin glue. A stage that
raises is logged and does not stop the capture's other products.
"""

from __future__ import annotations

import dataclasses
import importlib
import logging
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from plantfuse_station.stages.contracts import (
    CaptureInputs,
    Family,
    LampInfo,
    Products,
    RecordingInfo,
    SnapshotView,
    StageData,
    StageOptions,
    StationCalibration,
)

__all__ = [
    "CaptureInputs",
    "LampInfo",
    "Products",
    "RecordingInfo",
    "SnapshotView",
    "StageData",
    "StageOptions",
    "StationCalibration",
    "StageSpec",
    "StageContractError",
    "register_stage",
    "available_stages",
    "stage_specs",
    "stages_needing_calibration",
    "plan_problems",
    "missing_needs",
    "run_pipeline",
]

log = logging.getLogger(__name__)

INPUT_FIELDS = frozenset(f.name for f in dataclasses.fields(CaptureInputs))
DATA_FIELDS = frozenset(f.name for f in dataclasses.fields(StageData))
# what a missing input is, in an operator's words
_WHAT = {
    "calibration": "the station calibration (processing.calibration in the station file; "
    "`plantfuse calibrate ...` makes one)",
    "depth": "a depth frame",
    "depth_stage_position_mm": "the stage position at the depth frame (the depth_done event)",
    "cube": "hyperspectral lines",
    "wavelengths_nm": "the band wavelengths",
    "line_positions_mm": "per-line stage positions",
    "views": "snapshot views",
    "clouds": "point clouds",
    "registrations": "view registrations",
    "pinhole_views": "the undistorted snapshot views",
    "multiview": "the merged multiview model",
    "traits": "leaf traits",
    "model": "the plant model (mesh)",
}

StageFn = Callable[[CaptureInputs, Products], None]


class StageContractError(TypeError):
    """A stage's declaration names a field that neither CaptureInputs nor StageData has."""


@dataclass(frozen=True)
class StageSpec:
    """A registered stage and its declaration."""

    name: str
    fn: StageFn
    needs: tuple[str, ...] = ()
    uses: tuple[str, ...] = ()
    gives: tuple[str, ...] = ()
    families: tuple[Family, ...] = ()

    @property
    def needs_calibration(self) -> bool:
        return "calibration" in self.needs


_STAGES: dict[str, StageSpec] = {}
# modules that register stages when imported; a missing one is reported, not fatal
STAGE_MODULES = [
    "plantfuse_station.stages",
]


def register_stage(
    name: str,
    *,
    needs: Sequence[str] = (),
    uses: Sequence[str] = (),
    gives: Sequence[str] = (),
    families: Sequence[Family] = (),
) -> Callable[[StageFn], StageFn]:
    """Register ``fn`` as stage ``name`` with its declaration (see the module's docstring).
    A name that is not a field of :class:`CaptureInputs` or :class:`StageData` (``gives``: of
    :class:`StageData`) raises :class:`StageContractError` here, at import, not mid-capture."""
    for kind, names, allowed in (
        ("needs", needs, INPUT_FIELDS | DATA_FIELDS),
        ("uses", uses, INPUT_FIELDS | DATA_FIELDS),
        ("gives", gives, DATA_FIELDS),
    ):
        bad = [n for n in names if n not in allowed]
        if bad:
            raise StageContractError(
                f"stage {name!r} {kind} {bad}: not a field of "
                f"{'StageData' if kind == 'gives' else 'CaptureInputs or StageData'} "
                f"(known: {sorted(allowed)})"
            )
    bad_family = [f for f in families if f not in ("pushbroom", "snapshot")]
    if bad_family:
        raise StageContractError(
            f"stage {name!r} families {bad_family}: not 'pushbroom' or 'snapshot'"
        )

    def deco(fn: StageFn) -> StageFn:
        _STAGES[name] = StageSpec(
            name, fn, tuple(needs), tuple(uses), tuple(gives), tuple(families)
        )
        return fn

    return deco


def stage_specs() -> dict[str, StageSpec]:
    """The registered stages (importing :data:`STAGE_MODULES` first)."""
    for mod in STAGE_MODULES:
        importlib.import_module(mod)
    return dict(_STAGES)


def available_stages() -> dict[str, StageFn]:
    return {name: spec.fn for name, spec in stage_specs().items()}


def stages_needing_calibration(stages: list[str]) -> list[str]:
    """Those of ``stages`` that cannot run without the station calibration."""
    specs = stage_specs()
    return [s for s in stages if s in specs and specs[s].needs_calibration]


def _givers(field_name: str, specs: dict[str, StageSpec], asking: str) -> list[str]:
    """The stages other than ``asking`` that give ``field_name``."""
    return sorted(n for n, s in specs.items() if field_name in s.gives and n != asking)


def plan_problems(stages: Sequence[str], family: Family | None = None) -> list[str]:
    """What is wrong with running ``stages`` in this order (for a station of ``family``),
    before any capture: unknown stages, stages for the other family, and needs of
    :class:`StageData` that no earlier stage in the list gives. One line per problem, naming
    the stage."""
    specs = stage_specs()
    out: list[str] = []
    given: set[str] = set()
    for name in stages:
        spec = specs.get(name)
        if spec is None:
            out.append(f"unknown stage {name!r}; known: {sorted(specs)}")
            continue
        if family is not None and spec.families and family not in spec.families:
            out.append(
                f"stage {name!r} is for the {' or '.join(spec.families)} station, not {family!r}"
            )
            continue
        for need in spec.needs:
            if need in DATA_FIELDS and need not in given:
                givers = _givers(need, specs, name)
                out.append(
                    f"stage {name!r} needs {need!r} ({_WHAT.get(need, need)}), which no stage before it "
                    f"gives (given by: {', '.join(givers) or 'no registered stage'})"
                )
        given.update(spec.gives)
    return out


def _absent(value: object) -> bool:
    if value is None:
        return True
    if isinstance(value, np.ndarray):
        return value.size == 0
    if isinstance(value, (list, tuple)):
        return len(value) == 0
    return False


def missing_needs(spec: StageSpec, inputs: CaptureInputs, products: Products) -> str | None:
    """Why ``spec`` cannot run on this capture (its family, or the needs that are missing,
    each named with where it comes from), None when it can."""
    if spec.families and inputs.family not in spec.families:
        return (
            f"stage {spec.name!r} is for the {' or '.join(spec.families)} station; capture "
            f"{inputs.capture_id} is from a {inputs.family} station"
        )
    missing = []
    for need in spec.needs:
        if need in DATA_FIELDS:
            if _absent(getattr(products.data, need)):
                givers = _givers(need, stage_specs(), spec.name)
                ran = [g for g in givers if g in products.stages_run]
                failed = [g for g in givers if g in products.errors]
                why = (
                    f"{', '.join(failed)} failed"
                    if failed
                    else f"{', '.join(ran)} gave none"
                    if ran
                    else f"given by {' or '.join(givers) or 'no registered stage'}, which must run before it"
                )
                missing.append(f"{need!r} ({_WHAT.get(need, need)}; {why})")
        elif _absent(getattr(inputs, need)):
            extra = ""
            if need == "calibration" and inputs.recording.calibration_problem:
                extra = f": {inputs.recording.calibration_problem}"
            where = "no calibration" if need == "calibration" else "not in this capture"
            missing.append(f"{need!r} ({_WHAT.get(need, need)}; {where}{extra})")
    if missing:
        return f"stage {spec.name!r} needs " + "; ".join(missing)
    return None


def run_pipeline(inputs: CaptureInputs, out_dir: Path, stages: list[str]) -> Products:
    """Run ``stages`` in order. Unknown stages, stages whose needs are missing (checked before
    each runs, :func:`missing_needs`) and failing stages are recorded in ``products.errors``;
    the others run."""
    specs = stage_specs()
    products = Products(Path(out_dir))
    for problem in plan_problems(stages, inputs.family):
        log.warning("capture %s: stage plan: %s", inputs.capture_id, problem)
    for name in stages:
        spec = specs.get(name)
        if spec is None:
            products.errors[name] = f"unknown stage {name!r}; known: {sorted(specs)}"
            log.error("capture %s: %s", inputs.capture_id, products.errors[name])
            continue
        why = missing_needs(spec, inputs, products)
        if why is not None:
            products.errors[name] = why
            log.error("capture %s: %s", inputs.capture_id, why)
            continue
        try:
            spec.fn(inputs, products)
        except Exception as e:  # noqa: BLE001 - a failing stage must not lose the capture
            products.errors[name] = f"{type(e).__name__}: {e}"
            log.error(
                "capture %s: stage %s failed: %s\n%s",
                inputs.capture_id,
                name,
                e,
                traceback.format_exc(),
            )
            continue
        not_given = [g for g in spec.gives if _absent(getattr(products.data, g))]
        if not_given:
            products.errors[name] = f"stage {name!r} declares it gives {not_given} but left none"
            log.error("capture %s: %s", inputs.capture_id, products.errors[name])
            continue
        products.stages_run.append(name)
    return products
