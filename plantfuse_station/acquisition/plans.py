"""Capture plans: the phases of one capture, in order, per station family.

Pushbroom (000_..., section 2.1): [dark check] -> lamps on and warm-up while the stage runs to
its start -> depth frames with the stage at rest -> fly scan -> stage back, lamps off -> the
capture's own dark lines.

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
    """Lamps, depth first while the plant is still, then the spectral fly scan."""
    stage, cam = ctx.station.stage, ctx.station.line_camera
    scfg, lcfg = ctx.cfg.devices.stage, ctx.cfg.devices.line_camera
    assert stage is not None and cam is not None and scfg is not None and lcfg is not None
    ctx.outcome.lines_expected = ctx.cfg.expected_lines()
    geo = flyscan.scan_geometry(ctx, plan)
    if lcfg.dark_level_dn is not None:
        await dark.check_line_dark(ctx, lcfg)
    await lamps.warm_up(
        ctx,
        move_s(geo.far_mm - geo.low_mm, scfg.max_speed_mm_s, scfg.accel_mm_s2),
        lambda: flyscan.approach_from_below(ctx, geo),
    )
    await cam.configure(lcfg.frame_rate_hz, lcfg.integration_ms)
    async with ctx.watch("depth", plan.depth_frames / ctx.cfg.devices.depth.frame_rate_hz):
        await depth.depth_at_rest(ctx, plan.depth_frames)
    async with ctx.watch("run-up", flyscan.scan_planned_s(ctx, geo)):  # "scan" once in the region
        await flyscan.fly_scan(ctx, geo.scan)
    await flyscan.return_stage(ctx, plan, geo)
    if plan.dark_lines:
        async with ctx.watch(
            "dark", LAMP_OFF_SETTLE_S + 3 * plan.dark_lines / lcfg.frame_rate_hz + 1.0
        ):
            await dark.line_dark_reference(ctx, lcfg, plan.dark_lines)
        heads = {h.name: h for h in ctx.cfg.devices.head_list()}
        for head in ctx.station.other_heads:  # each other head's own dark, in turn
            hcfg = heads[head.name].line_camera
            async with ctx.watch(
                "dark", LAMP_OFF_SETTLE_S + 3 * plan.dark_lines / hcfg.frame_rate_hz + 1.0
            ):
                await dark.line_dark_reference(ctx, hcfg, plan.dark_lines, head)
    ctx.event("done")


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
