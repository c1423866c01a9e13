"""Depth frames: recorded with their intrinsics; the pushbroom's are taken with the stage at rest."""

from __future__ import annotations

from drivers.base import DepthFrame
from drivers.clock import now_ns
from drivers.errors import DeviceFault

from plantfuse_station.acquisition.capture_context import CaptureContext
from plantfuse_station.recordings import schemas

STILL_MM = 0.05  # the stage moved during the depth frames if its polls differ by more


async def depth_frames(
    ctx: CaptureContext, n: int, view: int, phase: str, base: float, span: float
) -> list[DepthFrame]:
    """``n`` depth frames (with amplitude or colour where the sensor gives them) for ``view``;
    progress from ``base`` over ``span``."""
    rec, depth = ctx.recorder, ctx.station.depth
    frames = []
    for i in range(n):
        frame = await depth.capture()
        t = now_ns()
        if i == 0:
            rec.proto(
                schemas.TOPIC_DEPTH_CAL,
                schemas.camera_calibration(frame.intrinsics, frame.timestamp_ns, "depth"),
                t,
                frame.timestamp_ns,
                view,
            )
        rec.image(
            schemas.TOPIC_DEPTH, frame.depth_mm, "32FC1", frame.timestamp_ns, t, "depth", view
        )
        if frame.amplitude is not None:
            rec.image(
                schemas.TOPIC_AMPLITUDE,
                frame.amplitude,
                "32FC1",
                frame.timestamp_ns,
                t,
                "depth",
                view,
            )
        if frame.color is not None:
            rec.image(
                schemas.TOPIC_COLOR, frame.color, "rgb8", frame.timestamp_ns, t, "depth", view
            )
        frames.append(frame)
        ctx.outcome.depth_frames += 1
        ctx.progress(phase, base + span * (i + 1) / n, f"depth {i + 1}/{n}")
    return frames


async def depth_at_rest(ctx: CaptureContext, n: int) -> float:
    """Pushbroom, depth first (000_..., section 2.1): ``n`` frames with the stage still, its
    position polled before and after (a move between fails the capture); returns the stage
    position of the frames (mm). The frames are on disk before the line stream starts."""
    stage = ctx.station.stage
    assert stage is not None
    ctx.event("depth_start", frames=n)
    x0, _ = await ctx.poll_stage()
    await depth_frames(ctx, n, 0, "depth", 0.05, 0.1)
    x1, _ = await ctx.poll_stage()
    if abs(x1 - x0) > STILL_MM:
        raise DeviceFault(
            stage.name, f"stage moved during the depth frames ({x0:.3f} -> {x1:.3f} mm)"
        )
    at = float((x0 + x1) / 2)
    ctx.outcome.depth_stage_position_mm = at
    ctx.event("depth_done", stage_position_mm=at, frames=n)
    await ctx.recorder.drain()
    return at
