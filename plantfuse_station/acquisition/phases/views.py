"""Snapshot views (001_..., section 2.1): for each holder angle, rotate, settle, RGB-D frames,
one spectral frame; the holder's measured angle recorded as its transform."""

from __future__ import annotations

import asyncio
from dataclasses import dataclass

import numpy as np

from drivers.base import SnapshotFrame
from drivers.clock import now_ns

from plantfuse_station.acquisition.capture_context import CaptureContext, move_s
from plantfuse_station.acquisition.phases.depth import depth_frames
from plantfuse_station.config import SnapshotPlan
from plantfuse_station.recordings import schemas

DEFAULT_TURN_SPEED_DEG_S = 10.0  # a holder whose configuration gives no speed: assume a slow one
DEFAULT_TURN_ACCEL_DEG_S2 = 20.0


@dataclass(frozen=True)
class HolderMotion:
    """The holder's rotation axis (station frame, mm) and its speed, for the views' timing."""

    axis_mm: tuple[float, float, float]
    speed_deg_s: float
    accel_deg_s2: float

    def turn_s(self, degrees: float) -> float:
        return move_s(degrees, self.speed_deg_s, self.accel_deg_s2)


def holder_motion(ctx: CaptureContext) -> HolderMotion:
    rcfg = ctx.cfg.devices.rotation
    assert rcfg is not None
    ax, ay, az = rcfg.axis_position_mm
    return HolderMotion(
        (float(ax), float(ay), float(az)),
        getattr(rcfg, "max_speed_deg_s", DEFAULT_TURN_SPEED_DEG_S),
        getattr(rcfg, "accel_deg_s2", DEFAULT_TURN_ACCEL_DEG_S2),
    )


def view_planned_s(ctx: CaptureContext, plan: SnapshotPlan, holder: HolderMotion) -> float:
    """One view's planned duration: the turn, the settling, the depth frames, the exposure."""
    scfg = ctx.cfg.devices.snapshot_camera
    assert scfg is not None
    return (
        holder.turn_s(360.0 / plan.views)
        + plan.settle_s
        + plan.depth_frames / ctx.cfg.devices.depth.frame_rate_hz
        + scfg.integration_ms / 1000.0
        + 1.0
    )


def _record_frame(
    ctx: CaptureContext, frame: SnapshotFrame, view: int, measured: float, angle: float
) -> None:
    rec, t = ctx.recorder, now_ns()
    if view == 0:
        rec.proto(
            schemas.TOPIC_SNAPSHOT_CAL,
            schemas.camera_calibration(frame.intrinsics, frame.timestamp_ns, "snapshot_camera"),
            t,
            frame.timestamp_ns,
            view,
        )
    rec.snapshot(schemas.TOPIC_SNAPSHOT, frame.cube, frame.timestamp_ns, t, sequence=view)
    rec.json(
        schemas.TOPIC_SNAPSHOT_META,
        {
            "view": view,
            "angle_deg": measured,
            "commanded_deg": angle,
            "bands": int(frame.cube.shape[2]),
            "rows": int(frame.cube.shape[0]),
            "cols": int(frame.cube.shape[1]),
            "wavelengths_nm": np.asarray(frame.wavelengths_nm),
            "exposure_ms": frame.exposure_ms,
            "timestamp_ns": frame.timestamp_ns,
            "sequence": frame.sequence,
        },
        t,
        frame.timestamp_ns,
        view,
    )


async def record_view(
    ctx: CaptureContext, plan: SnapshotPlan, holder: HolderMotion, view: int
) -> float:
    """View ``view``: rotate, settle, the holder's measured angle, depth frames, one spectral
    frame; returns the measured angle (degrees)."""
    rot, snap, scfg = (
        ctx.station.rotation,
        ctx.station.snapshot_camera,
        ctx.cfg.devices.snapshot_camera,
    )
    assert rot is not None and snap is not None and scfg is not None
    base, span = 0.05 + 0.9 * view / plan.views, 0.9 / plan.views
    angle = plan.start_angle_deg + 360.0 * view / plan.views
    ctx.progress("views", base, f"view {view + 1}/{plan.views}: rotating to {angle:.1f} deg")
    await rot.move_to(angle, wait=True, timeout=60.0)
    await asyncio.sleep(plan.settle_s)
    measured, _ = await rot.position()
    t = now_ns()
    ctx.recorder.proto(
        schemas.TOPIC_HOLDER, schemas.holder_transform(measured, t, holder.axis_mm), t, t, view
    )
    ctx.event("view_start", view=view, angle_deg=measured, commanded_deg=angle)
    await depth_frames(ctx, plan.depth_frames, view, "views", base, span * 0.5)
    frame = await snap.capture(scfg.integration_ms)
    _record_frame(ctx, frame, view, measured, angle)
    ctx.outcome.views_recorded += 1
    ctx.progress("views", base + span, f"view {view + 1}/{plan.views} done")
    return float(measured)
