"""Dark: the lamps-off checks (the relay read-back is the board's coil state, not the light) and
each capture's own dark reference (OpenHSI / Specim practice: a dark frame with every capture)."""

from __future__ import annotations

import asyncio
from dataclasses import dataclass, field

import numpy as np

from drivers.clock import now_ns

from plantfuse_station.acquisition.capture_context import (
    DARK_LINES,
    LAMP_OFF_SETTLE_S,
    SATURATED_LINE_FRACTION,
    SNAPSHOT_DARK_FULL_SCALE,
    SNAPSHOT_DARK_PERCENTILE,
    CaptureContext,
    LampsNotDark,
    log,
)
from plantfuse_station.acquisition.station import StationHead
from plantfuse_station.config import LineCameraCommon as LineCameraConfig
from plantfuse_station.config import SnapshotCommon as SnapshotCameraConfig
from plantfuse_station.recordings import schemas


def _lamp_names(ctx: CaptureContext) -> str:
    return ", ".join(light.name for light in ctx.station.lights)


async def check_line_dark(ctx: CaptureContext, lcfg: LineCameraConfig) -> float:
    """With the lamps switched off, the line camera must see its dark level, or the capture
    fails on the lamps (:class:`LampsNotDark`). Returns the median line mean (DN)."""
    cam = ctx.station.line_camera
    assert cam is not None and lcfg.dark_level_dn is not None
    await ctx.lights(False)
    await cam.configure(lcfg.frame_rate_hz, lcfg.integration_ms)
    await cam.start()
    means: list[float] = []
    try:
        async for line in cam.lines(timeout=max(1.0, 20.0 / lcfg.frame_rate_hz)):
            means.append(float(line.data.mean()))
            if len(means) >= DARK_LINES:
                break
    finally:
        await cam.stop()
    level = float(np.median(means))
    limit = lcfg.dark_level_dn + lcfg.dark_tolerance_dn
    ctx.event(
        "dark_check",
        mean_dn=level,
        dark_level_dn=lcfg.dark_level_dn,
        limit_dn=limit,
        lines=len(means),
    )
    if level > limit:
        raise LampsNotDark(
            _lamp_names(ctx),
            f"lamps read back off but {cam.name} sees light: dark lines at "
            f"{level:.1f} DN, dark level {lcfg.dark_level_dn:g} + "
            f"{lcfg.dark_tolerance_dn:g} DN (a welded relay contact, a lamp on "
            f"another circuit, room light)",
        )
    return level


@dataclass
class DarkLines:
    """What the dark reference recorded: lines kept, lines at full scale, their means (DN)."""

    recorded: int = 0
    saturated: int = 0
    means: list[float] = field(default_factory=list)


async def _read_dark_lines(
    ctx: CaptureContext,
    lcfg: LineCameraConfig,
    n: int,
    tally: DarkLines,
    head: StationHead | None = None,
) -> None:
    """``n`` lines with no light, recorded on ``TOPIC_DARK_LINE`` (of ``head``: its own topic),
    counted in ``tally``."""
    cam = head.line_camera if head is not None else ctx.station.line_camera
    rec = ctx.recorder
    th = head.topic_head if head is not None else None
    topic = schemas.head_topic(schemas.TOPIC_DARK_LINE, th)
    frame_id = schemas.head_frame_id("line_camera", th)
    assert cam is not None
    await cam.set_trigger("internal")
    await cam.configure(lcfg.frame_rate_hz, lcfg.integration_ms)
    if lcfg.shutter:
        await cam.set_shutter(True)
    await asyncio.sleep(LAMP_OFF_SETTLE_S)
    await cam.start()
    try:
        async for line in cam.lines(timeout=max(1.0, 20.0 / lcfg.frame_rate_hz)):
            if line.saturated_fraction > SATURATED_LINE_FRACTION:
                tally.saturated += 1
            else:
                rec.image(
                    topic,
                    line.data,
                    "mono16",
                    line.timestamp_ns,
                    now_ns(),
                    frame_id,
                    tally.recorded,
                )
                tally.means.append(float(line.data.mean()))
                tally.recorded += 1
            if tally.recorded + tally.saturated >= n:
                break
    finally:
        await cam.stop()
        if lcfg.shutter:
            await cam.set_shutter(False)


async def line_dark_reference(
    ctx: CaptureContext, lcfg: LineCameraConfig, n: int, head: StationHead | None = None
) -> int:
    """The pushbroom capture's own dark: ``n`` lines at the scan's rate and integration with no
    light on the sensor -- the shutter closed where the camera has one (``line_camera.shutter``),
    else the lamps off (they are, after the scan) -- on ``TOPIC_DARK_LINE``. The dark level
    depends on the integration time and the sensor temperature, so it is taken at the scan's
    settings, seconds after it. Lines at full scale are left out and said; a camera error here
    costs the dark reference, not the scan already recorded: processing then falls back to the
    reference model's dark level, with a warning. Returns the lines recorded. ``head``: one of
    a several-head station's other heads (its camera, its own dark topic)."""
    cam = head.line_camera if head is not None else ctx.station.line_camera
    o = ctx.outcome
    assert cam is not None
    how = "shutter closed" if lcfg.shutter else "lamps off"
    ctx.progress("dark", 0.97, f"{n} dark lines, {how}")
    tally = DarkLines()
    try:
        await _read_dark_lines(ctx, lcfg, n, tally, head)
    except asyncio.CancelledError:
        raise
    except Exception as e:  # noqa: BLE001 - the scan is recorded; only its dark reference is lost
        o.warnings.append(
            f"{cam.name}: dark lines failed after {tally.recorded} of {n} ({e}); processing falls "
            f"back to the reference model's dark level"
        )
        log.warning("capture %s: dark lines failed: %s", o.capture_id, e)
    recorded, saturated, level = tally.recorded, tally.saturated, tally.means
    if saturated:
        o.warnings.append(
            f"{cam.name}: {saturated} of {recorded + saturated} dark lines ({how}) at full scale "
            f"were left out: is light reaching the sensor?"
        )
    ctx.event(
        "dark_lines",
        lines=recorded,
        saturated=saturated,
        how=how,
        mean_dn=float(np.median(level)) if level else None,
        integration_ms=lcfg.integration_ms,
        **({} if head is None else {"device": cam.name}),
    )
    return recorded


def dark_lines_planned_s(lcfg: LineCameraConfig, n: int) -> float:
    """The planned duration of ``n`` dark lines of one camera: the lamps' settle, three line
    periods a line (start, delivery, the reader), and a second for the camera's start and stop."""
    return LAMP_OFF_SETTLE_S + 3 * n / lcfg.frame_rate_hz + 1.0


async def every_head_dark(ctx: CaptureContext, n: int) -> list[int]:
    """Every head's own dark reference (:func:`line_dark_reference`) at the same time, the
    primary head's first in the result: each camera has its own sensor, topic and tally, and
    none needs another's lines, so a two-head station pays for one dark, not two in turn.
    Cancelled (an interrupt, the watchdog), every head's reading is cancelled with it and each
    camera stopped in its own ``finally``."""
    lcfg = ctx.cfg.devices.line_camera
    assert lcfg is not None
    heads = {h.name: h for h in ctx.cfg.devices.head_list()}
    reads = [line_dark_reference(ctx, lcfg, n)]
    reads += [
        line_dark_reference(ctx, heads[head.name].line_camera, n, head)
        for head in getattr(ctx.station, "other_heads", [])
    ]
    return list(await asyncio.gather(*reads))


def _snapshot_dark_limit(scfg: SnapshotCameraConfig) -> tuple[float, str]:
    """The dark frames' limit (DN) and how it was set."""
    if scfg.dark_level_dn is not None:
        return (
            scfg.dark_level_dn + scfg.dark_tolerance_dn,
            f"dark level {scfg.dark_level_dn:g} + {scfg.dark_tolerance_dn:g} DN",
        )
    max_dn = (1 << scfg.bit_depth) - 1
    return SNAPSHOT_DARK_FULL_SCALE * max_dn, f"{SNAPSHOT_DARK_FULL_SCALE:.0%} of full scale"


async def snapshot_dark(ctx: CaptureContext, scfg: SnapshotCameraConfig, n: int) -> int:
    """The snapshot capture's own dark (the "baseline" of 001_..., "Experimental setup"): ``n``
    frames at the views' integration with every lamp off (a mosaic snapshot camera has no
    shutter), on ``TOPIC_SNAPSHOT_DARK`` before any lamp is switched on. The dark level is per
    pixel and band and drifts with the sensor's temperature, which a per-band level measured
    once (the reference model's) cannot follow.

    When the frames' mean, at its ``SNAPSHOT_DARK_PERCENTILE``-th percentile (a lit plant fills
    a small part of the image), exceeds ``dark_level_dn + dark_tolerance_dn`` (without a
    configured dark level: ``SNAPSHOT_DARK_FULL_SCALE`` of full scale), the capture fails with
    :class:`LampsNotDark` and no lamp is switched on. Returns the frames recorded."""
    cam, o = ctx.station.snapshot_camera, ctx.outcome
    assert cam is not None
    pattern = ctx.not_the_scene.get(cam.name, "")
    if pattern:  # a camera emulation's test image: no light to measure, nothing to subtract
        o.warnings.append(f"{cam.name}: no dark frames taken ({pattern})")
        ctx.event("dark_frames", frames=0, how="skipped: the camera does not image the scene")
        return 0
    ctx.progress("dark", 0.01, f"{n} dark frames, lamps off")
    await ctx.lights(False)
    await asyncio.sleep(LAMP_OFF_SETTLE_S)  # a lamp of the previous capture still glowing
    acc: np.ndarray | None = None
    for k in range(n):
        frame = await cam.capture(scfg.integration_ms)
        ctx.recorder.snapshot(
            schemas.TOPIC_SNAPSHOT_DARK, frame.cube, frame.timestamp_ns, now_ns(), sequence=k
        )
        acc = frame.cube.astype(np.float64) if acc is None else acc + frame.cube
        o.dark_frames += 1
    assert acc is not None
    mean = acc / n
    level = float(np.percentile(mean, SNAPSHOT_DARK_PERCENTILE))
    limit, basis = _snapshot_dark_limit(scfg)
    ctx.event(
        "dark_frames",
        frames=n,
        how="lamps off",
        integration_ms=scfg.integration_ms,
        median_dn=float(np.median(mean)),
        p99_dn=level,
        limit_dn=limit,
    )
    if level > limit:
        raise LampsNotDark(
            _lamp_names(ctx),
            f"lamps read back off but {cam.name} sees light: dark frames at "
            f"{level:.1f} DN (99th percentile), limit {limit:.1f} DN ({basis}; a "
            f"welded relay contact, a lamp on another circuit, room light)",
        )
    return n
