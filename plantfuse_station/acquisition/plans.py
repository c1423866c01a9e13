"""Capture plans: the phases of one capture, in order, per station family.

Pushbroom (000_..., section 2.1): [dark check] -> lamps on, and while they warm up the stage
runs to its start and the depth frames are taken with it at rest there -> fly scan -> lamps off,
and the stage back with the capture's own dark lines (every head's at once) taken meanwhile: a
line camera with no light on it records its dark level wherever the stage is.

Snapshot (001_..., section 2.1): the capture's own dark frames (lamps off) -> lamps on and
warm-up while the holder turns to its start -> one view per holder angle (rotate, settle,
RGB-D frames, one spectral frame) -> holder back, lamps off.

Each phase runs under the watchdog (:meth:`CaptureContext.watch`) and lives in its own module
(:mod:`plantfuse_station.acquisition.phases`); the devices know nothing of plans. What comes
before (preflight, header, positioning) and after (outcome, make-safe) is the same for both
families: :class:`plantfuse_station.acquisition.sequence.CaptureSequence`.
"""

from __future__ import annotations

from plantfuse_station.acquisition.capture_context import LAMP_OFF_SETTLE_S, CaptureContext, move_s
from plantfuse_station.acquisition.phases import dark, depth, flyscan, lamps, views
from plantfuse_station.config import PushbroomPlan, SnapshotPlan


async def pushbroom(ctx: CaptureContext, plan: PushbroomPlan) -> None:
    """Lamps on; while they warm up, the stage to its start and depth at rest; the fly scan; lamps
    off, and the stage back with every head's dark lines taken meanwhile."""
    cam, lcfg = ctx.station.line_camera, ctx.cfg.devices.line_camera
    assert cam is not None and lcfg is not None
    ctx.outcome.lines_expected = ctx.cfg.expected_lines()
    geo = flyscan.scan_geometry(ctx, plan)
    if lcfg.dark_level_dn is not None:
        await dark.check_line_dark(ctx, lcfg)
    await lamps.warm_up(
        ctx,
        to_start_planned_s(ctx, geo) + depth_planned_s(ctx, plan),
        lambda: to_start_and_depth(ctx, plan, geo),
    )
    await cam.configure(lcfg.frame_rate_hz, lcfg.integration_ms)
    async with ctx.watch("run-up", flyscan.scan_planned_s(ctx, geo)):  # "scan" once in the region
        await flyscan.fly_scan(ctx, geo.scan)
    n = plan.dark_lines
    await flyscan.return_stage(
        ctx,
        plan,
        geo,
        (lambda: dark.every_head_dark(ctx, n)) if n else None,
        max(dark.dark_lines_planned_s(h.line_camera, n) for h in ctx.cfg.devices.head_list()),
    )
    ctx.event("done")


def to_start_planned_s(ctx: CaptureContext, geo: flyscan.ScanGeometry) -> float:
    """The planned run to the depth / scan-start position (at most the stage's whole span)."""
    scfg = ctx.cfg.devices.stage
    assert scfg is not None
    return move_s(geo.far_mm - geo.low_mm, scfg.max_speed_mm_s, scfg.accel_mm_s2)


def depth_planned_s(ctx: CaptureContext, plan: PushbroomPlan) -> float:
    """The planned depth frames of every head (one head after the other)."""
    heads = max(1, len(ctx.cfg.devices.head_list()))
    return heads * plan.depth_frames / ctx.cfg.devices.depth.frame_rate_hz


async def to_start_and_depth(
    ctx: CaptureContext, plan: PushbroomPlan, geo: flyscan.ScanGeometry
) -> None:
    """What the lamps' warm-up leaves time for: the stage to the scan's start, then the depth
    frames with the stage at rest there (000_..., section 2.1: depth first, the plant still).
    The ToF sensor measures its own modulated light; the lamps are on already, their output
    still rising, which adds ambient light (shot noise) no greater than a warm lamp's. The
    phase is ``depth`` for the frames and ``warm-up`` again while the filament finishes."""
    await flyscan.approach_from_below(ctx, geo)
    async with ctx.watch("depth", depth_planned_s(ctx, plan)):
        await depth.depth_at_rest(ctx, plan.depth_frames)
    ctx.phase = "warm-up"


async def snapshot(ctx: CaptureContext, plan: SnapshotPlan) -> None:
    """Dark frames, lamps, then the views around the holder."""
    rot, scfg = ctx.station.rotation, ctx.cfg.devices.snapshot_camera
    assert rot is not None and scfg is not None
    ctx.outcome.views_expected = plan.views
    holder = views.holder_motion(ctx)
    if plan.dark_frames:
        async with ctx.watch(
            "dark",
            LAMP_OFF_SETTLE_S + plan.dark_frames * (scfg.integration_ms / 1000.0 + 0.1) + 1.0,
        ):
            await dark.snapshot_dark(ctx, scfg, plan.dark_frames)

    async def to_start() -> None:
        await rot.move_to(plan.start_angle_deg, wait=True, timeout=60.0)

    await lamps.warm_up(ctx, holder.turn_s(360.0), to_start)
    view_s = views.view_planned_s(ctx, plan, holder)
    for view in range(plan.views):
        async with ctx.watch("views", view_s):
            await views.record_view(ctx, plan, holder, view)
    async with ctx.watch("return", holder.turn_s(360.0)):
        await to_start()
        await ctx.lights(False)
    ctx.event("lights_off")
    ctx.event("done")
