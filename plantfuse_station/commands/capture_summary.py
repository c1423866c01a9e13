"""What ``plantfuse capture`` prints: a short summary by default, every product with
``--list-products``.

The summary says the outcome, the counts (lines or views recorded, products, warnings), where
the MCAP and the products are, the main data files and the three pictures worth opening first;
problems (failed stages, safety, lost lines) are always printed in full.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

from plantfuse_station.messages import CaptureResultInfo, OutcomeInfo

#: pictures to open first, best first (a key's stem; per-view variants rank with their kind)
PICTURE_RANK = (
    "plant",
    "leaf_spectra",
    "correction_quicklook",
    "quicklook",
    "depth",
    "preview_rgb",
    "preview_depth",
)
#: the data files a person opens next, by product key (per-view variants are not listed here)
DATA_KEYS = (
    ("multiview_ply", "point cloud (all views)"),
    ("cloud_ply", "point cloud"),
    ("plant_model_ply", "plant model (mesh; plant_model.glb for viewers)"),
    ("traits_csv", "traits"),
    ("cube_hdr", "cube (ENVI)"),
)
SUMMARY_PICTURES = 3


def _kind(stem: str) -> tuple[int, str, int]:
    """(rank of the picture's kind, the kind, 1 for a per-view variant): ``preview_view03_rgb`` is
    a ``preview_rgb``, ``plant_view2`` a ``plant``; unknown kinds rank last, each its own."""
    base = re.sub(r"_view\d+", "", stem)
    rank = PICTURE_RANK.index(base) if base in PICTURE_RANK else len(PICTURE_RANK)
    return rank, base, int(base != stem)


def pictures_worth_opening(product_files: dict[str, Any], n: int = SUMMARY_PICTURES) -> list[Path]:
    """At most ``n`` PNGs, one per kind: the plant figure, the leaf spectra, the correction or
    fusion quick look, ... (a whole-plant picture before a single view's)."""
    pngs = sorted(
        (Path(p) for p in product_files.values() if str(p).lower().endswith(".png")),
        key=lambda p: (_kind(p.stem), p.name),
    )
    out: list[Path] = []
    kinds: set[str] = set()
    for p in pngs:
        kind = _kind(p.stem)[1]
        if kind in kinds:
            continue
        kinds.add(kind)
        out.append(p)
        if len(out) == n:
            break
    return out


def _line_counts(recorded: int, expected: int, lost: int, late: int) -> str:
    return f"{recorded} recorded ({expected} expected), {lost} lost, {late} late"


def _counts(o: OutcomeInfo) -> str:
    if o.family == "pushbroom" and len(o.heads) > 1:  # every head's lines, the primary first
        return "lines: " + "; ".join(
            f"head {name} "
            + _line_counts(
                c.get("lines_recorded", 0),
                c.get("lines_expected", 0),
                c.get("lines_lost", 0),
                c.get("lines_late", 0),
            )
            for name, c in o.heads.items()
        )
    if o.family == "pushbroom":
        return "lines: " + _line_counts(
            o.lines_recorded, o.lines_expected, o.lines_lost, o.lines_late
        )
    if o.views_expected:
        return f"views: {o.views_recorded} of {o.views_expected} recorded"
    return ""


def _rel(path: Any, base: Path | None) -> str:
    p = Path(path)
    if base is not None:
        try:
            return str(p.relative_to(base))
        except ValueError:
            pass
    return str(p)


def _acquisition_lines(o: OutcomeInfo) -> list[str]:
    """The outcome (with the phase it stopped in), the counts, devices, warnings, safety."""
    where = f" in phase {o.phase}" if o.phase and o.outcome in ("aborted", "failed") else ""
    counts = _counts(o) if o.outcome != "refused" else ""
    head = f"capture {o.capture_id or '-'}: acquisition {o.outcome}{where}" + (
        f" ({o.reason})" if o.reason else ""
    )
    if counts and o.outcome in ("aborted", "failed", "incomplete") and o.views_expected:
        head += (
            f"; {counts.removeprefix('views: ')}"  # an aborted snapshot capture says what it kept
        )
    rows = [head]
    if counts:
        rows.append(f"  {counts}")
    rows.extend(f"  device {name}: {why}" for name, why in sorted(o.devices_unavailable.items()))
    rows.extend(f"  warning: {w}" for w in o.warnings)
    rows.extend(f"  SAFETY: {problem}" for problem in o.safe_errors)
    return rows


def _processing_line(res: CaptureResultInfo) -> list[str]:
    processing = res.processing_outcome
    if not processing or processing == "not requested":
        return []
    failed = sorted(res.processing_errors)
    nwarn = sum(len(v) for v in res.processing_warnings.values())
    return [
        f"  processing: {processing}"
        + (f" ({', '.join(failed)} failed)" if failed else "")
        + (f" ({res.processing_aborted})" if res.processing_aborted else "")
        + f"; {len(res.product_files)} product files"
        + (f", {nwarn} stage warning(s)" if nwarn else "")
    ]


def _product_lines(res: CaptureResultInfo, base: Path | None, list_products: bool) -> list[str]:
    """Every product (``--list-products``), or the main data files and the pictures to open."""
    files = res.product_files
    if list_products:
        rows = [f"    {key}: {path}" for key, path in sorted(files.items())]
        if res.products_mcap:
            rows.append(f"    products MCAP: {res.products_mcap}")
        return rows
    if not files:
        return []
    rows = [f"    {what}: {_rel(files[key], base)}" for key, what in DATA_KEYS if key in files]
    pictures = pictures_worth_opening(files)
    if pictures:
        rows.append("  open first:")
        rows.extend(f"    {_rel(p, base)}" for p in pictures)
    rows.append(f"  (all {len(files)} product files: --list-products)")
    return rows


def _stage_problem_lines(res: CaptureResultInfo, base: Path | None) -> list[str]:
    rows = [
        f"  stage {stage} failed: {_one_line(err)}"
        for stage, err in sorted(res.processing_errors.items())
    ]
    for stage, msgs in sorted(res.processing_warnings.items()):
        rows.extend(f"  stage {stage} warning: {msg}" for msg in msgs)
    if base is not None and res.processing_errors:
        rows.append(f"  (stage tracebacks: {base / 'capture.log'})")
    return rows


def format_capture_result(
    result: CaptureResultInfo | dict[str, Any], list_products: bool = False
) -> list[str]:
    """The lines ``plantfuse capture`` prints for a result (a
    :class:`~plantfuse_station.messages.CaptureResultInfo`, or its JSON object:
    :meth:`CaptureResult.to_dict`, a daemon's capture reply)."""
    res = (
        result
        if isinstance(result, CaptureResultInfo)
        else CaptureResultInfo.model_validate(result)
    )
    rows = [*_acquisition_lines(res.outcome), *_processing_line(res)]
    if res.mcap_path:
        rows.append(f"  MCAP:      {res.mcap_path}")
    base = Path(res.products_dir) if res.products_dir else None
    if base is not None:
        rows.append(f"  products:  {base}")
    rows.extend(_product_lines(res, base, list_products))
    rows.extend(_stage_problem_lines(res, base))
    return rows


def _one_line(text: str) -> str:
    line = str(text).strip().splitlines()[0] if str(text).strip() else ""
    return line if len(line) <= 300 else line[:297] + "..."
