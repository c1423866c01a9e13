"""Summary of a capture file: channels, message counts, time span, lines, lamps, safe state, outcome.

Reads the file in one sequential pass (it works on a recording cut short by a crash, and says
so), decoding only the small messages; lines and images are counted, not decoded. A products file
(``products.mcap``, written beside a capture by the processing) is recognised by its ``products``
metadata and summarised as such: the stages run, their errors, the files and clouds it holds.

Nothing is printed as ``None``: a figure the file does not hold (the outcome of a recording cut
short, the lines lost before the scan finished) is said in words.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from plantfuse_station.config import PushbroomPlan
from plantfuse_station.recordings import schemas
from plantfuse_station.recordings.replay import (
    CaptureFileError,
    CaptureLog,
    scan_capture,
    station_of,
)
from plantfuse_station.stages.completeness import judge, lines_in_span

CLOUD_TOPIC_PREFIX = "/products/cloud/"


class _Collect:
    """The small messages of one pass: line positions, events, lamp records, cloud sizes."""

    def __init__(self) -> None:
        self.positions = 0
        self.min_mm: float | None = None
        self.max_mm: float | None = None
        self.all_mm: list[float] = []
        self.events: list[dict[str, Any]] = []
        self.lamps: dict[str, list[dict[str, Any]]] = {}
        self.cloud_points: dict[str, int] = {}

    def __call__(self, topic: str, m: Any, _lg: CaptureLog) -> None:
        if topic == schemas.TOPIC_LINE_META:
            x = float(json.loads(m.data)["stage_position_mm"])
            self.positions += 1
            self.all_mm.append(x)
            self.min_mm = x if self.min_mm is None else min(self.min_mm, x)
            self.max_mm = x if self.max_mm is None else max(self.max_mm, x)
        elif topic == schemas.TOPIC_EVENTS:
            self.events.append(json.loads(m.data))
        elif topic == schemas.TOPIC_LIGHTS:
            rec = json.loads(m.data)
            self.lamps.setdefault(str(rec.get("name", "?")), []).append(rec)
        elif topic.startswith(CLOUD_TOPIC_PREFIX):
            from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud

            msg = PointCloud.FromString(m.data)
            self.cloud_points[topic] = len(msg.data) // msg.point_stride if msg.point_stride else 0


def is_products_file(lg: CaptureLog) -> bool:
    """A products MCAP (processing output), not a capture: ``products`` metadata, no ``capture``."""
    return "products" in lg.metadata and "capture" not in lg.metadata


def inspect_capture(path: str | Path) -> dict[str, Any]:
    """What a capture (or products) file holds, as a JSON-able dict (``format_inspection`` prints it)."""
    seen = _Collect()
    lg = scan_capture(path, seen)
    if is_products_file(lg):
        return _products(path, lg, seen)
    cap = lg.metadata.get("capture", {})
    outcome = lg.meta_json("outcome")
    channels = [
        {
            "id": cid,
            "topic": topic,
            "encoding": lg.encodings.get(cid, ""),
            "messages": lg.counts.get(topic, 0),
        }
        for cid, topic in sorted(lg.topics.items())
    ]
    out: dict[str, Any] = {
        "kind": "capture",
        "file": str(path),
        "size_bytes": Path(path).stat().st_size,
        "complete": lg.complete,
        "truncated": lg.truncated,
        "capture_id": cap.get("capture_id", ""),
        "station_id": cap.get("station_id", ""),
        "plant_id": cap.get("plant_id", ""),
        "family": cap.get("family", ""),
        "channels": channels,
        "time_span": _span(lg),
        **_outcome(lg, outcome),
        "metadata": sorted(lg.metadata),
        "attachments": sorted(lg.attachments),
        "calibration": lg.metadata.get("calibration", {}).get("status", "unknown"),
        "events": [e.get("event") for e in seen.events],
        "lamps": _lamps(seen),
        "safe": _safe(outcome, seen),
    }
    if cap.get("family") == "pushbroom":
        out["lines"] = _lines(lg, cap, outcome, seen)
        if heads := _other_heads(lg, outcome):
            out["lines"]["heads"] = heads
    elif cap.get("family") == "snapshot":
        out["views"] = {
            "expected": int(cap.get("views_expected", 0) or 0),
            "recorded": lg.counts.get(schemas.TOPIC_SNAPSHOT, 0),
            "dark": lg.counts.get(schemas.TOPIC_SNAPSHOT_DARK, 0),
        }
    out["completeness"] = _completeness(lg, out, seen.all_mm)
    return out


def _completeness(lg: CaptureLog, d: dict[str, Any], positions_mm: list[float]) -> dict[str, Any]:
    """Whether the products of this recording will be ``partial`` (the same judgement as
    processing's, :mod:`plantfuse_station.stages.completeness`)."""
    outcome = lg.meta_json("outcome") or {}
    name, reason = str(outcome.get("outcome", "")), str(outcome.get("reason", ""))
    if "lines" in d:
        try:
            plan = station_of(lg).capture
        except CaptureFileError:
            plan = None
        if isinstance(plan, PushbroomPlan):
            recorded = lines_in_span(np.asarray(positions_mm), plan.scan_start_mm, plan.scan_end_mm)
        else:
            recorded = d["lines"]["recorded"]  # no readable plan: every recorded line counts
        d["lines"]["in_scan"] = recorded
        return judge(
            "lines", d["lines"]["expected"], recorded, name, reason, lg.truncated
        ).model_dump()
    if "views" in d:
        return judge(
            "views", d["views"]["expected"], d["views"]["recorded"], name, reason, lg.truncated
        ).model_dump()
    return {"partial": False, "unit": "", "planned": None, "recorded": None, "reason": ""}


def _span(lg: CaptureLog) -> dict[str, Any] | None:
    if lg.first_log_ns is None or lg.last_log_ns is None:
        return None
    return {
        "start_ns": lg.first_log_ns,
        "end_ns": lg.last_log_ns,
        "duration_s": (lg.last_log_ns - lg.first_log_ns) / 1e9,
    }


def _outcome(lg: CaptureLog, outcome: dict[str, Any] | None) -> dict[str, str]:
    """The recorded outcome, or what the file says instead of one."""
    if outcome is not None:
        return {
            "outcome": str(outcome.get("outcome", "")),
            "reason": str(outcome.get("reason") or ""),
            "outcome_recorded": "yes",
        }
    if lg.truncated or not lg.complete:
        return {
            "outcome": "partial",
            "outcome_recorded": "no",
            "reason": "the recording was cut short before its outcome was written"
            + (f" ({lg.truncated})" if lg.truncated else ""),
        }
    return {
        "outcome": "unknown",
        "outcome_recorded": "no",
        "reason": "the file was closed without an outcome record",
    }


def _lines(
    lg: CaptureLog, cap: dict[str, str], outcome: dict[str, Any] | None, seen: _Collect
) -> dict[str, Any]:
    """Line counts; lost and late from the outcome, else from the scan's end event, else said unknown."""
    done = next((e for e in reversed(seen.events) if e.get("event") == "scan_done"), None)
    source = outcome if outcome is not None and outcome.get("lines_lost") is not None else done
    ln: dict[str, Any] = {
        "expected": int(cap.get("lines_expected", 0) or 0),
        "recorded": lg.counts.get(schemas.TOPIC_LINE, 0),
        "with_position": seen.positions,
        "dark": lg.counts.get(schemas.TOPIC_DARK_LINE, 0),
    }
    if source is not None:
        ln["lost"] = int(source.get("lines_lost") or 0)
        ln["late"] = int(source.get("lines_late") or 0)
    else:
        ln["lost_late"] = "not recorded (the file ends before the scan finished)"
    if seen.min_mm is not None and seen.max_mm is not None:
        ln["position_range_mm"] = [seen.min_mm, seen.max_mm]
    return ln


def _other_heads(lg: CaptureLog, outcome: dict[str, Any] | None) -> dict[str, dict[str, Any]]:
    """A several-head station's other heads: per head (by name), its recorded lines (on its own
    ``/heads/<name>/...`` line topic) and, where the outcome has them, its lost and late lines."""
    by_outcome = (outcome or {}).get("heads") or {}
    names = sorted(
        t[len(schemas.HEADS_PREFIX) : -len(schemas.TOPIC_LINE)]
        for t in lg.topics.values()
        if t.startswith(schemas.HEADS_PREFIX) and t.endswith(schemas.TOPIC_LINE)
    )
    out: dict[str, dict[str, Any]] = {}
    for name in names:
        row: dict[str, Any] = {
            "recorded": lg.counts.get(schemas.head_topic(schemas.TOPIC_LINE, name), 0)
        }
        if isinstance(by_outcome.get(name), dict):
            row["lost"] = int(by_outcome[name].get("lines_lost") or 0)
            row["late"] = int(by_outcome[name].get("lines_late") or 0)
        out[name] = row
    return out


def _lamps(seen: _Collect) -> dict[str, dict[str, Any]]:
    """Per lamp: its last recorded state, how often it was switched, whether it was confirmed off
    when the station was made safe."""
    out = {}
    for name, recs in seen.lamps.items():
        out[name] = {
            "last": "on" if recs[-1].get("on") else "off",
            "switched": sum(1 for r in recs if not r.get("safe")),
            "off_when_made_safe": any(r.get("safe") and not r.get("on") for r in recs),
        }
    return out


def _safe(outcome: dict[str, Any] | None, seen: _Collect) -> dict[str, Any]:
    """Whether the file shows the station left safe (lamps off, axes stopped) at its end."""
    lamps_on = [n for n, recs in seen.lamps.items() if recs[-1].get("on")]
    if outcome is None:
        detail = "no end-of-capture record (cut short)" + (
            f"; last recorded on: {', '.join(lamps_on)}: check the lamps"
            if lamps_on
            else "; every lamp last recorded off"
            if seen.lamps
            else ""
        )
        return {"left_safe": "unknown", "detail": detail}
    problems = list(outcome.get("safe_errors") or []) + [
        f"lamp {n} last recorded on" for n in lamps_on
    ]
    if problems:
        return {"left_safe": "no", "detail": "; ".join(str(p) for p in problems)}
    confirmed = [n for n, recs in seen.lamps.items() if any(r.get("safe") for r in recs)]
    return {
        "left_safe": "yes",
        "detail": "axes stopped, lamps off"
        + (f" (confirmed: {', '.join(confirmed)})" if confirmed else ""),
    }


def _products(path: str | Path, lg: CaptureLog, seen: _Collect) -> dict[str, Any]:
    meta = lg.metadata["products"]

    def listed(key: str) -> Any:
        try:
            return json.loads(meta.get(key, "") or "null")
        except ValueError:
            return meta.get(key)

    return {
        "kind": "products",
        "file": str(path),
        "size_bytes": Path(path).stat().st_size,
        "complete": lg.complete,
        "truncated": lg.truncated,
        "capture_id": meta.get("capture_id", ""),
        "software_version": meta.get("software_version", ""),
        "stages_run": listed("stages_run") or [],
        "errors": listed("errors") or {},
        "warnings": listed("warnings") or {},
        "attachments": sorted(lg.attachments),
        "clouds": dict(sorted(seen.cloud_points.items())),
        "images": sorted(
            t
            for t in lg.counts
            if t.startswith("/products/") and not t.startswith(CLOUD_TOPIC_PREFIX)
        ),
        "time_span": _span(lg),
    }


def format_inspection(d: dict[str, Any]) -> str:
    """The summary as the lines ``plantfuse inspect`` prints."""
    if d.get("kind") == "products":
        return _format_products(d)
    rows = [
        f"{d['file']} ({d['size_bytes'] / 1e6:.1f} MB){'  [' + d['truncated'] + ']' if d['truncated'] else ''}",
        f"  capture   {d['capture_id']}  station {d['station_id']}  plant {d['plant_id']}  ({d['family']})",
        f"  outcome   {d['outcome']}" + (f": {d['reason']}" if d.get("reason") else ""),
    ]
    if d["time_span"]:
        rows.append(f"  span      {d['time_span']['duration_s']:.3f} s")
    if "lines" in d:
        ln = d["lines"]
        losses = (
            f"lost {ln['lost']}, late {ln['late']}"
            if "lost" in ln
            else f"lost and late {ln['lost_late']}"
        )
        rows.append(
            f"  lines     expected {ln['expected']}, recorded {ln['recorded']} "
            f"({ln['with_position']} with measured position), {losses}; "
            f"{ln.get('dark', 0)} dark lines"
            + (
                ""
                if ln.get("dark")
                else " (processing falls back to the reference model's dark level)"
            )
        )
        for name, h in ln.get("heads", {}).items():
            rows.append(
                f"  head {name}  recorded {h['recorded']} lines"
                + (f", lost {h['lost']}, late {h['late']}" if "lost" in h else "")
            )
    if "views" in d:
        vw = d["views"]
        rows.append(
            f"  views     expected {vw['expected']}, recorded {vw['recorded']}; {vw.get('dark', 0)} dark frames"
            + (
                ""
                if vw.get("dark")
                else " (processing falls back to the reference model's dark level)"
            )
        )
    done = d.get("completeness") or {}
    if done.get("partial"):
        rows.append(
            f"  partial   {done['reason']}: its products will be marked partial, with no plant totals"
        )
    lamps = d.get("lamps") or {}
    rows.append(
        "  lamps     "
        + (
            "; ".join(
                f"{n} {v['last']} (switched {v['switched']}x"
                + (", off when made safe)" if v["off_when_made_safe"] else ")")
                for n, v in lamps.items()
            )
            or "no lamp record"
        )
    )
    safe = d.get("safe") or {"left_safe": "unknown", "detail": ""}
    rows.append(f"  safe      {safe['left_safe']}: {safe['detail']}")
    rows.append(
        f"  calibration {d['calibration']};  attachments {', '.join(d['attachments']) or 'none'}"
    )
    rows += _format_channels(d["channels"])
    return "\n".join(rows)


def _format_channels(channels: list[dict[str, Any]]) -> list[str]:
    rows = ["  channels"]
    width = max((len(c["topic"]) for c in channels), default=10)
    for c in channels:
        rows.append(f"    {c['topic']:<{width}}  {c['messages']:>7}  {c['encoding']}")
    return rows


def _format_products(d: dict[str, Any]) -> str:
    errors = d["errors"] or {}
    rows = [
        f"{d['file']} ({d['size_bytes'] / 1e6:.1f} MB){'  [' + d['truncated'] + ']' if d['truncated'] else ''}",
        f"  products  of capture {d['capture_id'] or '(not named)'} (software {d['software_version'] or 'unknown'})",
        f"  stages    {', '.join(d['stages_run']) or 'none run'}",
        "  errors    " + ("; ".join(f"{k}: {v}" for k, v in errors.items()) if errors else "none"),
    ]
    if d["warnings"]:
        rows.append("  warnings  " + "; ".join(f"{k}: {v}" for k, v in d["warnings"].items()))
    rows.append(
        "  clouds    " + ("; ".join(f"{t} {n} points" for t, n in d["clouds"].items()) or "none")
    )
    rows.append("  images    " + (", ".join(d["images"]) or "none"))
    rows.append(f"  files     {', '.join(d['attachments']) or 'none'}")
    return "\n".join(rows)
