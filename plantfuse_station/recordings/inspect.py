"""Summary of a capture file: channels, message counts, time span, lines, outcome.

Reads the file in one sequential pass (it works on a recording cut short by a crash, and says
so), decoding only the small messages; lines and images are counted, not decoded.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from plantfuse_station.config import PushbroomPlan
from plantfuse_station.recordings import schemas
from plantfuse_station.recordings.replay import CaptureFileError, CaptureLog, scan_capture, station_of
from plantfuse_station.stages.completeness import judge, lines_in_span


def inspect_capture(path: str | Path) -> dict[str, Any]:
    lines_meta: dict[str, Any] = {"positions": 0, "min_mm": None, "max_mm": None, "all_mm": []}
    events: list[dict[str, Any]] = []

    def on_message(topic: str, m, _lg) -> None:
        if topic == schemas.TOPIC_LINE_META:
            x = json.loads(m.data)["stage_position_mm"]
            lines_meta["positions"] += 1
            lines_meta["all_mm"].append(float(x))
            lines_meta["min_mm"] = x if lines_meta["min_mm"] is None else min(lines_meta["min_mm"], x)
            lines_meta["max_mm"] = x if lines_meta["max_mm"] is None else max(lines_meta["max_mm"], x)
        elif topic == schemas.TOPIC_EVENTS:
            events.append(json.loads(m.data))

    lg = scan_capture(path, on_message)
    cap = lg.metadata.get("capture", {})
    outcome = lg.meta_json("outcome")
    span = None
    if lg.first_log_ns is not None and lg.last_log_ns is not None:
        span = {"start_ns": lg.first_log_ns, "end_ns": lg.last_log_ns,
                "duration_s": (lg.last_log_ns - lg.first_log_ns) / 1e9}
    channels = []
    for cid, topic in sorted(lg.topics.items()):
        channels.append({"id": cid, "topic": topic, "encoding": lg.encodings.get(cid, ""),
                         "messages": lg.counts.get(topic, 0)})
    out: dict[str, Any] = {
        "file": str(path), "size_bytes": Path(path).stat().st_size, "complete": lg.complete,
        "truncated": lg.truncated, "capture_id": cap.get("capture_id", ""), "station_id": cap.get("station_id", ""),
        "plant_id": cap.get("plant_id", ""), "family": cap.get("family", ""), "channels": channels,
        "time_span": span,
        "outcome": (outcome or {}).get("outcome", "incomplete (no outcome recorded)"),
        "reason": (outcome or {}).get("reason", lg.truncated),
        "metadata": sorted(lg.metadata), "attachments": sorted(lg.attachments),
        "calibration": lg.metadata.get("calibration", {}).get("status", "unknown"),
        "events": [e.get("event") for e in events],
    }
    if cap.get("family") == "pushbroom":
        out["lines"] = {"expected": int(cap.get("lines_expected", 0) or 0),
                        "recorded": lg.counts.get(schemas.TOPIC_LINE, 0),
                        "with_position": lines_meta["positions"],
                        "lost": (outcome or {}).get("lines_lost"), "late": (outcome or {}).get("lines_late"),
                        "position_range_mm": [lines_meta["min_mm"], lines_meta["max_mm"]],
                        "dark": lg.counts.get(schemas.TOPIC_DARK_LINE, 0)}
    elif cap.get("family") == "snapshot":
        out["views"] = {"expected": int(cap.get("views_expected", 0) or 0),
                        "recorded": lg.counts.get(schemas.TOPIC_SNAPSHOT, 0),
                        "dark": lg.counts.get(schemas.TOPIC_SNAPSHOT_DARK, 0)}
    out["completeness"] = _completeness(lg, out, lines_meta["all_mm"])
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
        return judge("lines", d["lines"]["expected"], recorded, name, reason, lg.truncated).model_dump()
    if "views" in d:
        return judge("views", d["views"]["expected"], d["views"]["recorded"], name, reason, lg.truncated).model_dump()
    return {"partial": False, "unit": "", "planned": None, "recorded": None, "reason": ""}


def format_inspection(d: dict[str, Any]) -> str:
    rows = [f"{d['file']} ({d['size_bytes'] / 1e6:.1f} MB){'  [' + d['truncated'] + ']' if d['truncated'] else ''}",
            f"  capture   {d['capture_id']}  station {d['station_id']}  plant {d['plant_id']}  ({d['family']})",
            f"  outcome   {d['outcome']}" + (f": {d['reason']}" if d.get("reason") else "")]
    if d["time_span"]:
        rows.append(f"  span      {d['time_span']['duration_s']:.3f} s")
    if "lines" in d:
        ln = d["lines"]
        rows.append(f"  lines     expected {ln['expected']}, recorded {ln['recorded']} "
                    f"({ln['with_position']} with measured position), lost {ln['lost']}, late {ln['late']}; "
                    f"{ln.get('dark', 0)} dark lines" + ("" if ln.get("dark") else " (processing falls back to the "
                                                           "reference model's dark level)"))
    if "views" in d:
        vw = d["views"]
        rows.append(f"  views     expected {vw['expected']}, recorded {vw['recorded']}; {vw.get('dark', 0)} dark frames"
                    + ("" if vw.get("dark") else " (processing falls back to the reference model's dark level)"))
    done = d.get("completeness") or {}
    if done.get("partial"):
        rows.append(f"  partial   {done['reason']}: its products will be marked partial, with no plant totals")
    rows.append(f"  calibration {d['calibration']};  attachments {', '.join(d['attachments'])}")
    rows.append("  channels")
    width = max((len(c["topic"]) for c in d["channels"]), default=10)
    for c in d["channels"]:
        rows.append(f"    {c['topic']:<{width}}  {c['messages']:>7}  {c['encoding']}")
    return "\n".join(rows)
