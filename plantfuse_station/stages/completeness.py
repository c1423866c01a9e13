"""Whether a capture's recording holds all the data its plan asked for.

How "missing" is known: the capture's header (the ``capture`` metadata, written before the scan
starts) records what was planned, ``lines_expected`` (scan length / line step) or
``views_expected``; the recording holds what arrived. A pushbroom scan is judged as the
acquisition judges it (``acquisition.sequence``): by the lines whose measured stage position lies
in the planned scan span, and it is partial when more than 1 % (at least 2) of the planned lines
are missing from the span; a snapshot capture is partial when any planned view is missing. A
recorded ``incomplete`` outcome is partial too, whatever the counts (a file cut short before the
outcome was written has none: its counts decide). A capture whose header does not say what was
planned (made before the header carried it, or inputs built in memory) is judged only by its
outcome.

What follows from ``partial`` (products.json ``completeness``, every trait row ``partial``, no
plant totals, the replay's exit code) is for the callers; this module only decides.
"""

from __future__ import annotations

from typing import Literal

import numpy as np

from plantfuse_station.config import PushbroomPlan
from plantfuse_station.stages.contracts import CaptureInputs
from processing.trait_schema import Completeness

LINE_TOLERANCE_FRACTION = 0.01  # the acquisition's own rule for an incomplete scan


def lines_in_span(positions_mm: np.ndarray | None, start_mm: float, end_mm: float) -> int:
    """Lines whose measured position lies in the scan span (either direction)."""
    if positions_mm is None or len(positions_mm) == 0:
        return 0
    lo, hi = min(start_mm, end_mm), max(start_mm, end_mm)
    p = np.asarray(positions_mm, float)
    return int(np.count_nonzero(np.isfinite(p) & (p >= lo) & (p <= hi)))


def judge(
    unit: Literal["lines", "views"],
    planned: int,
    recorded: int,
    outcome: str = "",
    outcome_reason: str = "",
    truncated: str = "",
) -> Completeness:
    """The completeness of a recording that planned ``planned`` lines or views (0: not known)
    and holds ``recorded`` of them (lines: in the scan span)."""
    cut = f"; the file {truncated}" if truncated else ""
    if planned > 0:
        missing = planned - recorded
        limit = max(1.0, LINE_TOLERANCE_FRACTION * planned) if unit == "lines" else 0.0
        if missing > limit:
            what = "in the scan span" if unit == "lines" else "recorded"
            return Completeness(
                partial=True,
                unit=unit,
                planned=planned,
                recorded=recorded,
                reason=f"{recorded} of {planned} planned {unit} {what} ({missing} missing){cut}",
            )
    if outcome == "incomplete":
        return Completeness(
            partial=True,
            unit=unit,
            planned=planned or None,
            recorded=recorded,
            reason=f"the acquisition recorded itself incomplete: {outcome_reason or 'no reason'}"
            + cut,
        )
    return Completeness(partial=False, unit=unit, planned=planned or None, recorded=recorded)


def capture_completeness(inputs: CaptureInputs) -> Completeness:
    """:func:`judge` on a capture read back (see the module docstring)."""
    rec = inputs.recording
    outcome = rec.outcome or {}
    name = str(outcome.get("outcome", "")) if rec.outcome is not None else ""
    reason = str(outcome.get("reason", ""))
    if inputs.family == "pushbroom":
        plan = inputs.station.capture
        if isinstance(plan, PushbroomPlan):
            recorded = lines_in_span(inputs.line_positions_mm, plan.scan_start_mm, plan.scan_end_mm)
        else:  # no scan span to judge by: every recorded line counts
            recorded = 0 if inputs.cube is None else int(inputs.cube.shape[0])
        return judge("lines", rec.lines_planned, recorded, name, reason, rec.truncated)
    return judge("views", rec.views_planned, len(inputs.views), name, reason, rec.truncated)
