"""The outcome: judge the data against the plan, make the station safe, record the lamps off,
the retries and the outcome, close the file -- also when cancelled again meanwhile."""

from __future__ import annotations

import asyncio
import json
from dataclasses import asdict

from drivers.aio import wait_for
from drivers.clock import now_ns

from plantfuse_station.acquisition.capture_context import CaptureContext, log
from plantfuse_station.recordings import schemas

INCOMPLETE_FRACTION = 0.01  # a scan with more of its expected lines missing than this is incomplete


def judge(ctx: CaptureContext) -> tuple[str, str]:
    """``completed``, or ``incomplete`` with the counts when the data do not cover the plan:
    a pushbroom scan with more than 1 % (at least 2) of its expected lines missing from the
    scan span (a camera that stalled, lines lost in transport), a snapshot run short of views."""
    o = ctx.outcome
    if ctx.cfg.family == "pushbroom":
        missing = o.lines_expected - o.lines_in_scan
        if missing > max(1, INCOMPLETE_FRACTION * o.lines_expected):
            cam = (
                ctx.station.line_camera.name
                if ctx.station.line_camera is not None
                else "line_camera"
            )
            return "incomplete", (
                f"{cam}: {o.lines_in_scan} of {o.lines_expected} expected lines cover the scan "
                f"({missing} missing; {o.lines_lost} lost in transport, "
                f"{o.lines_recorded} recorded in all)"
            )
        for name, h in list(o.heads.items())[1:]:  # a several-head station's other heads
            missing = h["lines_expected"] - h["lines_in_scan"]
            if missing > max(1, INCOMPLETE_FRACTION * h["lines_expected"]):
                return "incomplete", (
                    f"head {name}: {h['lines_in_scan']} of {h['lines_expected']} expected lines "
                    f"cover the scan ({missing} missing; {h['lines_lost']} lost in transport, "
                    f"{h['lines_recorded']} recorded in all)"
                )
    elif o.views_recorded < o.views_expected:
        return "incomplete", f"{o.views_recorded} of {o.views_expected} views recorded"
    return "completed", ""


def record_retries(ctx: CaptureContext) -> None:
    """Every device call the retry layer repeated during this capture, as events."""
    retry_log = getattr(ctx.station, "retry_log", None)
    if not retry_log:
        return
    loop = asyncio.get_running_loop()
    o = ctx.outcome
    t0 = loop.time() - (now_ns() - o.started_ns) / 1e9
    mine = [ev for ev in retry_log if ev.time_s >= t0]
    o.device_retries = sum(1 for ev in mine if ev.recovered is None)
    o.device_retries_recovered = sum(1 for ev in mine if ev.recovered is True)
    for ev in mine:
        t_ns = now_ns() - int((loop.time() - ev.time_s) * 1e9)
        ctx.event_quiet(
            "device_retry",
            device=ev.device,
            call=ev.call,
            attempt=ev.attempt,
            error=ev.error,
            recovered=ev.recovered,
            at_ns=t_ns,
        )


async def _stop_camera(ctx: CaptureContext) -> list[str]:
    """Every line camera stopped (every head's, on a several-head station)."""
    cams = [ctx.station.line_camera] + [
        h.line_camera for h in getattr(ctx.station, "other_heads", [])
    ]
    errors = []
    for cam in cams:
        if cam is None:
            continue
        try:
            await wait_for(cam.stop(), 5.0)
        except Exception as e:  # noqa: BLE001
            errors.append(f"{cam.name}: stop failed: {e!r}")
    return errors


async def make_safe(ctx: CaptureContext) -> list[str]:
    """Camera stopped, and (not waiting for it, nor it for them) lamps off and axes stopped;
    then every axis at rest, not decelerating. Returns the problems."""
    cam_errors, safe_errors = await asyncio.gather(_stop_camera(ctx), ctx.station.make_safe())
    errors = list(cam_errors) + list(safe_errors)
    for axis in (
        ctx.station.stage,
        ctx.station.rotation,
    ):  # the scanning stage, the snapshot holder
        if axis is None:
            continue
        try:
            await axis.wait_idle(timeout=10.0, poll_s=0.01)
        except BaseException as e:  # noqa: BLE001
            errors.append(f"{axis.name}: not idle after stop: {e!r}")
    return errors


async def account_disk_full(ctx: CaptureContext) -> None:
    """When the disk filled during the recording (:mod:`~plantfuse_station.acquisition.disk_reserve`):
    the outcome counts what the file holds (bulk data queued when it filled was not written) and
    says ``disk full``. A recording whose every frame and line was written keeps its outcome."""
    rec, o = ctx.rec, ctx.outcome
    disk = rec.disk if rec is not None else None
    if rec is None or disk is None or not disk.full.is_set():
        return
    await rec.drain()  # the writer has seen everything queued: the dropped counts are final
    o.disk_full = True
    lines, views = disk.dropped[schemas.TOPIC_LINE], disk.dropped[schemas.TOPIC_SNAPSHOT]
    o.lines_recorded = max(0, o.lines_recorded - lines)
    o.lines_in_scan = max(0, o.lines_in_scan - lines)  # the last lines of the scan
    o.views_recorded = max(0, o.views_recorded - views)
    dropped = sum(disk.dropped.values())
    if o.outcome == "completed" and not dropped:
        o.warnings.append(
            f"disk full at the end of the recording: {rec.path.parent} has no room left"
        )
        return
    kept = (
        f"{o.views_recorded} of {o.views_expected} views kept"
        if ctx.cfg.family == "snapshot"
        else f"{o.lines_recorded} lines kept"
    )
    o.outcome = "failed"
    o.reason = (
        f"disk full in phase {o.phase or ctx.phase}: {rec.path.parent} has no room left; the capture "
        f"stopped safe, {kept}"
        + (f" ({dropped} queued frames/lines were not written)" if dropped else "")
    )


def _record_end(ctx: CaptureContext) -> str:
    """The lamps-off (safe) records, the outcome event and metadata; '' or the recording error."""
    o, rec = ctx.outcome, ctx.rec
    if rec is None:
        return ""
    try:  # a failed recorder must not stop the outcome from being returned
        for light in ctx.station.lights:
            if rec.is_open:
                rec.json(
                    schemas.TOPIC_LIGHTS, {"name": light.name, "on": False, "safe": True}, now_ns()
                )
        o.ended_ns = now_ns()
        o.recorder = asdict(rec.stats)
        ctx.event("outcome", outcome=o.outcome, reason=o.reason)
        rec.metadata(
            "outcome", {"json": json.dumps(o.to_dict()), "outcome": o.outcome, "reason": o.reason}
        )
    except Exception as e:  # noqa: BLE001
        return str(e)
    return ""


async def finish(ctx: CaptureContext) -> None:
    """Safe hardware, outcome recorded, file closed."""
    o = ctx.outcome
    o.safe_errors += await make_safe(ctx)
    record_retries(ctx)
    if o.safe_errors:
        ctx.event_quiet("safe_state", problems=o.safe_errors)
    await account_disk_full(ctx)
    recording_error = _record_end(ctx)
    o.ended_ns = now_ns()
    if ctx.rec is not None:
        o.recorder = asdict(ctx.rec.stats)
        try:
            await ctx.rec.aclose()
        except Exception as e:  # noqa: BLE001
            recording_error = recording_error or str(e)
        if recording_error:
            o.outcome = "failed"
            o.reason = (o.reason + "; " if o.reason else "") + f"recording: {recording_error}"
    ctx.progress("done", 1.0, o.outcome)
    log.info("capture %s %s%s", o.capture_id, o.outcome, f": {o.reason}" if o.reason else "")
