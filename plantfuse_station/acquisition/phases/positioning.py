"""Positioning: the positioner to the capture's named position, before lamps and depth."""

from __future__ import annotations

from drivers.errors import DeviceFault

from plantfuse_station.acquisition.capture_context import (
    POSITION_TOLERANCE_MM,
    CaptureContext,
    move_s,
    move_timeout,
)


async def go_to_position(ctx: CaptureContext, position: str) -> float:
    """Move the positioner to ``position`` (the plant must be in place for depth and spectra),
    check where it stopped (``POSITION_TOLERANCE_MM``) and return that measured position (mm)."""
    positioner, pcfg = ctx.station.positioner, ctx.cfg.devices.positioner
    assert positioner is not None and pcfg is not None
    target = ctx.cfg.devices.positions[position]
    ctx.progress("positioning", 0.01, f"to {position} ({target:.1f} mm)")
    ctx.event("positioning", position=position, target_mm=target)
    lo, hi = pcfg.travel_mm
    async with ctx.watch("positioning", move_s(hi - lo, pcfg.max_speed_mm_s, pcfg.accel_mm_s2)):
        await positioner.move_to(
            target, wait=True, timeout=move_timeout(hi - lo, pcfg.max_speed_mm_s)
        )
        measured, _ = await positioner.position(timeout=pcfg.timeout_s)
    if abs(measured - target) > POSITION_TOLERANCE_MM:
        raise DeviceFault(
            positioner.name,
            f"stopped at {measured:.3f} mm, not at position {position!r} ({target:.3f} mm)",
        )
    ctx.outcome.position, ctx.outcome.position_mm = position, float(measured)
    ctx.event("positioned", position=position, target_mm=target, measured_mm=float(measured))
    return float(measured)
