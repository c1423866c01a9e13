"""Depth frames: recorded with their intrinsics; the pushbroom's are taken with the stage at rest."""

from __future__ import annotations

from drivers.base import DepthFrame
from drivers.clock import now_ns
from drivers.errors import DeviceFault

from plantfuse_station.acquisition.capture_context import CaptureContext
from plantfuse_station.acquisition.station import StationHead
from plantfuse_station.recordings import schemas

STILL_MM = 0.05  # the stage moved during the depth frames if its polls differ by more


async def depth_frames(
    ctx: CaptureContext,
    n: int,
    view: int,
    phase: str,
    base: float,
    span: float,
    head: StationHead | None = None,
) -> list[DepthFrame]:
    """``n`` depth frames (with amplitude or colour where the sensor gives them) for ``view``;
    progress from ``base`` over ``span``. ``head``: a pushbroom head's sensor, recorded on that
    head's topics (default: the station's depth sensor, on the one-head topics)."""
    depth = head.depth if head is not None else ctx.station.depth
    th = head.topic_head if head is not None else None
    frames = []
    for i in range(n):
        frame = await depth.capture()
        _record_frame(ctx, frame, view, th, i == 0)
        frames.append(frame)
        ctx.outcome.depth_frames += 1
        ctx.progress(phase, base + span * (i + 1) / n, f"depth {i + 1}/{n}")
    return frames


def _record_frame(
    ctx: CaptureContext, frame: DepthFrame, view: int, th: str | None, first: bool
) -> None:
    """One depth frame on the topics of head ``th`` (None: the one-head topics); the first of a
    view with the sensor's calibration."""
    rec, t = ctx.recorder, now_ns()
    frame_id = schemas.head_frame_id("depth", th)
    if first:
        rec.proto(
            schemas.head_topic(schemas.TOPIC_DEPTH_CAL, th),
            schemas.camera_calibration(frame.intrinsics, frame.timestamp_ns, frame_id),
            t,
            frame.timestamp_ns,
            view,
        )
    images = [
        (schemas.TOPIC_DEPTH, frame.depth_mm, "32FC1"),
        (schemas.TOPIC_AMPLITUDE, frame.amplitude, "32FC1"),
        (schemas.TOPIC_COLOR, frame.color, "rgb8"),
    ]
    for topic, image, encoding in images:
        if image is not None:
            rec.image(
                schemas.head_topic(topic, th),
                image,
                encoding,
                frame.timestamp_ns,
                t,
                frame_id,
                view,
            )


async def depth_at_rest(ctx: CaptureContext, n: int) -> float:
    """Pushbroom, depth first (000_..., section 2.1): ``n`` frames of every head's depth sensor
    (one head after the other) with the stage still, its position polled before and after (a
    move between fails the capture); returns the stage position of the frames (mm). The frames
    are on disk before the line stream starts."""
    stage = ctx.station.stage
    assert stage is not None
    heads: list[StationHead | None] = [*ctx.station.heads()] or [None]
    ctx.event("depth_start", frames=n * len(heads))
    x0, _ = await ctx.poll_stage()
    span = 0.1 / len(heads)
    for k, head in enumerate(heads):
        await depth_frames(ctx, n, 0, "depth", 0.05 + k * span, span, head)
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
