"""The pushbroom fly scan (:mod:`drivers.flyscan`, docs/flyscan.md) and the stage moves around it.

The stage starts a run-up ``v^2 / (2 a)`` (plus 50 ms at speed) before the scan start and is
stopped a run-out after it, so the whole scan span is at cruise speed and every recorded line
was taken with the stage moving (strictly monotonic positions). Every line is stamped with its
device timestamp and with the stage position *measured* at mid-exposure: the stage is polled at
``capture.position_poll_hz`` during the scan and the positions are interpolated linearly in
time to each line's mid-exposure (extrapolated from the last two polls at the ends). Fusion
uses these, not the nominal constant speed (000_..., section 2.3). Lines lost (camera
frame-counter gaps, and the camera's own dropped-line count) and lines delivered late are
counted and recorded in the outcome.
"""

from __future__ import annotations

import asyncio
from dataclasses import dataclass
from typing import Any, Awaitable, Callable

import numpy as np

from drivers.base import LineFrame
from drivers.clock import now_ns
from drivers.errors import DeviceFault
from drivers.flyscan import FlyStatus, LineCameraFlyer, ScanPlan, StageFlyer, interp_positions

from plantfuse_station.acquisition.capture_context import (
    BACKLASH_APPROACH_MM,
    LATE_LINE_S,
    RUNAWAY_MARGIN,
    SATURATED_LINE_FRACTION,
    CaptureContext,
    RunawayScan,
    alongside,
    log,
    move_s,
    move_timeout,
)
from plantfuse_station.acquisition.outcome import CaptureOutcome, HeadLines
from plantfuse_station.acquisition.station import StationHead
from plantfuse_station.config import PushbroomPlan
from plantfuse_station.recordings import schemas

RUN_UP_AT_SPEED_S = 0.05  # the run-up adds this long at cruise speed to the acceleration distance


@dataclass(frozen=True)
class ScanGeometry:
    """Where the stage rests (``rest_mm``: depth frames, return), how far it runs (``far_mm``),
    and the fly scan between them."""

    rest_mm: float
    far_mm: float
    low_mm: float  # the stage's travel limit below
    scan: ScanPlan


def scan_geometry(ctx: CaptureContext, plan: PushbroomPlan) -> ScanGeometry:
    """The run-up / run-out bounds of ``plan`` within the stage's travel and its fly scan."""
    stage, scfg, lcfg = ctx.station.stage, ctx.cfg.devices.stage, ctx.cfg.devices.line_camera
    assert stage is not None and scfg is not None and lcfg is not None
    lo, hi = stage.travel_mm
    run = (
        plan.scan_speed_mm_s**2 / (2 * scfg.accel_mm_s2) + plan.scan_speed_mm_s * RUN_UP_AT_SPEED_S
    )
    rest, far = max(lo, plan.scan_start_mm - run), min(hi, plan.scan_end_mm + run)
    run_from, run_to = (rest, far) if plan.direction == "forward" else (far, rest)
    scan = ScanPlan(
        plan.scan_start_mm,
        plan.scan_end_mm,
        plan.scan_speed_mm_s,
        run_from,
        run_to,
        lcfg.frame_rate_hz,
        lcfg.integration_ms,
        direction=plan.direction,
        trigger=lcfg.line_trigger,
        poll_hz=plan.position_poll_hz,
    )
    return ScanGeometry(rest, far, lo, scan)


def scan_planned_s(ctx: CaptureContext, geo: ScanGeometry) -> float:
    """The scan phase's planned duration: the run, the camera's buffer, and (reverse) the travel
    move to the far end first."""
    scfg, lcfg = ctx.cfg.devices.stage, ctx.cfg.devices.line_camera
    assert scfg is not None and lcfg is not None
    return (
        geo.scan.run_s
        + lcfg.buffer_lines / lcfg.frame_rate_hz
        + 1.0
        + move_s(abs(geo.scan.run_from_mm - geo.rest_mm), scfg.max_speed_mm_s, scfg.accel_mm_s2)
    )


async def approach_from_below(ctx: CaptureContext, geo: ScanGeometry) -> None:
    """To the depth / scan-start position, arriving in the + direction: a leadscrew's backlash
    then has its play taken up the way a forward scan takes it up, whatever the stage did
    before (the previous capture's return arrives from above), so the depth frame and the lines
    see the carriage offset from the motor position the same way."""
    stage, scfg = ctx.station.stage, ctx.cfg.devices.stage
    assert stage is not None and scfg is not None
    pre, lo = geo.rest_mm, geo.low_mm
    timeout = move_timeout(abs(geo.far_mm - lo), scfg.max_speed_mm_s)
    here, _ = await stage.position(timeout=ctx.stage_timeout())
    if here > pre - BACKLASH_APPROACH_MM / 2 and pre - BACKLASH_APPROACH_MM >= lo:
        await stage.move_to(pre - BACKLASH_APPROACH_MM, wait=True, timeout=timeout)
    await stage.move_to(pre, wait=True, timeout=timeout)


async def return_stage(
    ctx: CaptureContext,
    plan: PushbroomPlan,
    geo: ScanGeometry,
    meanwhile: Callable[[], Awaitable[Any]] | None = None,
    meanwhile_planned_s: float = 0.0,
) -> None:
    """Lamps off, then the stage back to its rest position (at ``return_speed_mm_s``) with
    ``meanwhile()`` (the capture's dark lines, taken with the lamps off) running beside the
    move; the phase ends when both have, with the stage at rest. The scan is recorded when this
    starts, so nothing needs the lamps any more: switching them off first keeps them off for
    the whole return, also should the return fail or be interrupted (``finish`` then stops the
    stage, switches every lamp off again and waits for the stage to be at rest)."""
    stage, scfg = ctx.station.stage, ctx.cfg.devices.stage
    assert stage is not None and scfg is not None
    back_speed = plan.return_speed_mm_s or scfg.max_speed_mm_s
    span = geo.far_mm - geo.rest_mm
    planned = max(move_s(span, back_speed, scfg.accel_mm_s2), meanwhile_planned_s)
    async with ctx.watch("return", planned):
        ctx.event("return_start")
        ctx.progress("return", 0.95, "stage back, lamps off")
        await ctx.lights(False)
        ctx.event("lights_off")
        move = stage.move_to(
            geo.rest_mm, speed_mm_s=back_speed, wait=True, timeout=move_timeout(span, back_speed)
        )
        if meanwhile is None:
            await move
        else:
            await alongside(move, meanwhile())


class ScanRecord:
    """What a capture records of its fly scan: every line with its measured position (the
    polled stage positions interpolated to mid-exposure), and the line accounting (lost, late,
    saturated, runaway, undelivered) in the outcome."""

    def __init__(
        self, ctx: CaptureContext, scan: ScanPlan, head: StationHead | None = None
    ) -> None:
        """``head``: one of a several-head station's other heads, whose lines go to its own
        topics and are counted in its own :class:`HeadLines` (default: the primary head, counted
        in the outcome)."""
        lcfg = ctx.cfg.devices.line_camera
        self.topic_head = head.topic_head if head is not None else None
        if self.topic_head is not None:
            assert head is not None
            lcfg = {h.name: h for h in ctx.cfg.devices.head_list()}[head.name].line_camera
        assert lcfg is not None
        self.ctx, self.scan, self.rec = ctx, scan, ctx.recorder
        self.o: CaptureOutcome | HeadLines = (
            ctx.outcome
            if self.topic_head is None
            else HeadLines(ctx.outcome.capture_id, self.topic_head, ctx.outcome.lines_expected)
        )
        self.frame_id = schemas.head_frame_id("line_camera", self.topic_head)
        self.topic_line = schemas.head_topic(schemas.TOPIC_LINE, self.topic_head)
        self.topic_meta = schemas.head_topic(schemas.TOPIC_LINE_META, self.topic_head)
        self.frame_period = 1.0 / lcfg.frame_rate_hz
        self.lag_s = lcfg.buffer_lines * self.frame_period + 1.0
        cam = head.line_camera if head is not None else ctx.station.line_camera
        self.cam_name = cam.name if cam is not None else "line camera"
        # the runaway guard: the lines of the whole run (run-up to run-out) and the delivery
        # lag, plus a margin; a stream that goes on beyond is a camera that did not stop
        self.lines_max = int(
            np.ceil((scan.run_s + self.lag_s) * lcfg.frame_rate_hz * (1.0 + RUNAWAY_MARGIN))
        )
        self.pending: list[
            tuple[LineFrame, int]
        ] = []  # lines whose mid-exposure is after the last poll
        self.last_index: int | None = None
        self.last_mid_ns = -1
        self.end_ns: int | None = None  # when a measured position was first past the region
        self.caught_up = asyncio.Event()  # the line stream has reached that moment

    async def read(self, cam_fly: LineCameraFlyer) -> None:
        async for line in cam_fly.collect():
            self.line(line)

    def line(self, line: LineFrame) -> None:
        o = self.o
        t_rx = now_ns()
        self.rec.image(
            self.topic_line,
            line.data,
            "mono16",
            line.timestamp_ns,
            t_rx,
            self.frame_id,
            line.index,
        )
        if self.last_index is not None and line.index > self.last_index + 1:
            o.index_gap_lines += line.index - self.last_index - 1
        self.last_index = line.index
        o.lines_recorded += 1
        if o.lines_recorded >= o.lines_max:
            raise RunawayScan(
                self.cam_name,
                f"runaway scan: {o.lines_recorded} lines recorded, the run "
                f"plans at most {o.lines_max}",
            )
        if line.saturated_fraction > SATURATED_LINE_FRACTION:
            o.lines_saturated += 1
        if (t_rx - line.timestamp_ns) / 1e9 - line.exposure_ms / 1000.0 > LATE_LINE_S:
            o.lines_late += 1
        mid = line.timestamp_ns + int(line.exposure_ms * 5e5)
        self.pending.append((line, mid))
        self.last_mid_ns = mid
        if self.end_ns is not None and mid >= self.end_ns:
            self.caught_up.set()
        self.stamp(False)

    def stamp(self, final: bool) -> None:
        """Position and record the pending lines the polls bracket (all of them if ``final``)."""
        poll_t, poll_x = self.ctx.poll_t, self.ctx.poll_x
        if not self.pending or not poll_t:
            return
        ready = [p for p in self.pending if final or p[1] <= poll_t[-1]]
        if not ready:
            return
        t_mid = np.array([p[1] for p in ready], np.int64)
        xs = interp_positions(t_mid, np.asarray(poll_t, np.int64), np.asarray(poll_x))
        for (line, tm), x in zip(ready, xs):
            line.stage_position_mm = float(x)
            if self.scan.in_region(float(x)):
                self.o.lines_in_scan += 1
            self.rec.json(
                self.topic_meta,
                {
                    "index": line.index,
                    "timestamp_ns": line.timestamp_ns,
                    "mid_exposure_ns": tm,
                    "stage_position_mm": float(x),
                    "exposure_ms": line.exposure_ms,
                    "saturated_fraction": line.saturated_fraction,
                },
                now_ns(),
                line.timestamp_ns,
                line.index,
            )
        del self.pending[: len(ready)]

    async def until_past_region(
        self, end: FlyStatus, reading: asyncio.Task[None], stage_fly: StageFlyer
    ) -> None:
        """Until the stage's ``complete`` is done; a device error of either side is raised."""
        finished, _ = await asyncio.wait({end.future, reading}, return_when=asyncio.FIRST_COMPLETED)
        for t in finished:
            t.result()
        if reading in finished:
            raise DeviceFault(self.cam_name, "line stream ended during the scan")
        self.end_ns = stage_fly.end_passed_ns
        if self.end_ns is not None and self.last_mid_ns >= self.end_ns:
            self.caught_up.set()

    async def catch_up(self, reading: asyncio.Task[None]) -> None:
        """Lines are delivered with some latency (device and driver buffers): the camera is
        completed only once the stream has reached the moment the stage passed the region."""
        o = self.o
        caught = asyncio.get_running_loop().create_task(self.caught_up.wait())
        await asyncio.wait(
            {caught, reading}, timeout=self.lag_s, return_when=asyncio.FIRST_COMPLETED
        )
        caught.cancel()
        if reading.done():
            reading.result()  # a device error while catching up
            raise DeviceFault(self.cam_name, "line stream ended during the scan")
        if not self.caught_up.is_set():
            end = self.end_ns or 0
            missing = (
                int((end - self.last_mid_ns) / 1e9 / self.frame_period)
                if self.last_mid_ns > 0
                else 0
            )
            o.undelivered_lines = max(missing, 0)
            o.warnings.append(
                f"line stream still behind the scan end {self.lag_s:.1f} s after it; "
                f"~{o.undelivered_lines} lines exposed before the scan end were never delivered"
            )

    async def close(self, stage_fly: StageFlyer, reading: asyncio.Task[None] | None) -> None:
        """End polling and reading, bounded: a task that ignored its cancellation must not keep
        the hardware running (the camera is stopped and the station made safe after this,
        whatever they do); then position the lines still pending."""
        tasks = {t for t in (stage_fly.polling, reading) if t is not None}
        for t in tasks:
            t.cancel()
        if tasks:
            _, stuck = await asyncio.wait(tasks, timeout=0.5)
            for t in stuck:
                log.error(
                    "capture %s: task %s did not end when cancelled",
                    self.o.capture_id,
                    t.get_name(),
                )
        self.stamp(True)

    async def close_reading(self, reading: asyncio.Task[None] | None) -> None:
        """An other head's part of :meth:`close`: its reading ended (bounded), its pending lines
        positioned (the stage's polling is the primary head's to end)."""
        if reading is not None:
            reading.cancel()
            _, stuck = await asyncio.wait({reading}, timeout=0.5)
            for t in stuck:
                log.error(
                    "capture %s: task %s did not end when cancelled",
                    self.o.capture_id,
                    t.get_name(),
                )
        self.stamp(True)

    def account(self, device_dropped: int, polls: int) -> None:
        o = self.o
        o.device_dropped_lines = device_dropped
        o.lines_lost = max(o.index_gap_lines, o.device_dropped_lines) + o.undelivered_lines
        who = {} if self.topic_head is None else {"device": self.cam_name}
        self.ctx.event(
            "scan_done",
            lines_recorded=o.lines_recorded,
            lines_lost=o.lines_lost,
            lines_late=o.lines_late,
            index_gap_lines=o.index_gap_lines,
            device_dropped_lines=o.device_dropped_lines,
            polls=polls,
            **who,
        )
        if o.lines_lost:
            o.warnings.append(f"{o.lines_lost} lines lost during the scan")
        if o.lines_saturated:
            o.warnings.append(
                f"{self.cam_name}: {o.lines_saturated} of {o.lines_recorded} lines saturated "
                f"(more than {SATURATED_LINE_FRACTION:.0%} of samples at full scale)"
            )
            self.ctx.event("saturation", device=self.cam_name, lines=o.lines_saturated)


def _scan_progress(ctx: CaptureContext):
    def progress(current: float, fraction: float, phase: str, **_: Any) -> None:
        ctx.phase = phase
        ctx.progress(
            "scan", 0.15 + 0.8 * fraction, f"{current:.1f} mm, {ctx.outcome.lines_recorded} lines"
        )

    return progress


async def fly_scan(ctx: CaptureContext, scan: ScanPlan) -> None:
    """The scan as a fly scan: prepare the stage and the line camera(s), kick them off, record
    poses and lines until the stage is past the region, let the line streams catch up with that
    moment, complete the cameras, stop the stage. The phase is ``run-up`` until the stage enters
    the region, then ``scan``. A several-head station runs every head's line camera on the one
    scan (:class:`OtherHeads`), each line stamped with its own device time and the measured
    stage position then."""
    stage, cam, scfg = ctx.station.stage, ctx.station.line_camera, ctx.cfg.devices.stage
    assert stage is not None and cam is not None and scfg is not None
    record = ScanRecord(ctx, scan)
    stage_fly = StageFlyer(
        stage,
        on_position=ctx.record_pose,
        position_timeout_s=ctx.stage_timeout(),
        travel_speed_mm_s=scfg.max_speed_mm_s,
    )
    cam_fly = LineCameraFlyer(cam)
    others = OtherHeads(ctx, scan)
    ctx.outcome.lines_max = record.lines_max
    ctx.event(
        "scan_start",
        start_mm=scan.start_mm,
        end_mm=scan.end_mm,
        speed_mm_s=scan.speed_mm_s,
        run_from_mm=scan.run_from_mm,
        run_to_mm=scan.run_to_mm,
        direction=scan.direction,
        trigger=scan.trigger,
    )
    ctx.poll_t.clear()
    ctx.poll_x.clear()
    await stage_fly.prepare(scan)
    await cam_fly.prepare(scan, pulses=stage_fly)
    await others.prepare(scan, stage_fly)
    reading: asyncio.Task[None] | None = None
    try:
        await stage_fly.kickoff()
        await cam_fly.kickoff()
        await others.kickoff()
        end = stage_fly.complete()
        end.watch(_scan_progress(ctx))
        reading = asyncio.get_running_loop().create_task(record.read(cam_fly), name="line-reader")
        others.start_reading()
        await others.until_past_region(record, end, reading, stage_fly)
        await record.catch_up(reading)
        await others.catch_up()
        await cam_fly.complete()
        await others.complete()
        await stage_fly.end_polling()
        await stage_fly.poll()  # brackets the last lines (the stage is in its run-out)
        await asyncio.sleep(3 * record.frame_period)  # what the camera delivered before it stopped
    finally:
        await others.close()
        await record.close(stage_fly, reading)
        others.record_counts()  # what every head recorded, should the scan end here
    await stage.stop()
    record.account(cam_fly.dropped_lines, len(ctx.poll_t))
    others.account()


class OtherHeads:
    """The line cameras of a several-head station's other heads in the primary head's fly scan:
    each with its own :class:`ScanRecord` (own topics, own line accounting in
    ``outcome.heads``), prepared, kicked off, read, completed and closed beside the primary
    head's camera. Empty (every step a no-op) on a one-head station."""

    def __init__(self, ctx: CaptureContext, scan: ScanPlan) -> None:
        self.ctx = ctx
        self.heads = [
            (ScanRecord(ctx, scan, h), LineCameraFlyer(h.line_camera))
            for h in getattr(ctx.station, "other_heads", [])
        ]
        self.readings: list[asyncio.Task[None]] = []
        for r, _ in self.heads:
            r.o.lines_max = r.lines_max

    async def prepare(self, scan: ScanPlan, stage_fly: StageFlyer) -> None:
        for _, fly in self.heads:
            await fly.prepare(scan, pulses=stage_fly)

    async def kickoff(self) -> None:
        for _, fly in self.heads:
            await fly.kickoff()

    def start_reading(self) -> None:
        loop = asyncio.get_running_loop()
        self.readings = [
            loop.create_task(r.read(fly), name=f"line-reader-{r.topic_head}")
            for r, fly in self.heads
        ]

    async def until_past_region(
        self, record: ScanRecord, end: FlyStatus, reading: asyncio.Task[None], stage_fly: StageFlyer
    ) -> None:
        """Until the stage is past the region; a line stream of any head that ends first (a
        device error, a stream that stopped) fails the scan."""
        if not self.heads:
            await record.until_past_region(end, reading, stage_fly)
            return
        streams = {reading, *self.readings}
        finished, _ = await asyncio.wait(
            {end.future, *streams}, return_when=asyncio.FIRST_COMPLETED
        )
        for t in finished:
            t.result()
        for r, rd in [(record, reading), *zip((r for r, _ in self.heads), self.readings)]:
            if rd in finished:
                raise DeviceFault(r.cam_name, "line stream ended during the scan")
            r.end_ns = stage_fly.end_passed_ns
            if r.end_ns is not None and r.last_mid_ns >= r.end_ns:
                r.caught_up.set()

    async def catch_up(self) -> None:
        for (r, _), rd in zip(self.heads, self.readings):
            await r.catch_up(rd)

    async def complete(self) -> None:
        for _, fly in self.heads:
            await fly.complete()

    async def close(self) -> None:
        readings: list[asyncio.Task[None] | None] = [*self.readings]
        readings += [None] * (len(self.heads) - len(readings))
        for (r, _), rd in zip(self.heads, readings):
            await r.close_reading(rd)

    def record_counts(self) -> None:
        """Each head's line counts as they stand into ``outcome.heads`` (the primary head's
        first): an aborted or failed scan keeps what every head recorded; :meth:`account`
        completes them after a whole scan."""
        o = self.ctx.outcome
        if not self.heads:
            return
        keys = HeadLines("", "").summary().keys()
        o.heads = {self.ctx.station.heads()[0].name: {k: getattr(o, k) for k in keys}}
        for r, _ in self.heads:
            assert isinstance(r.o, HeadLines)
            o.heads[r.o.head] = r.o.summary()

    def account(self) -> None:
        """Each head's line accounting into ``outcome.heads`` and its warnings into the
        outcome's, named by camera."""
        for r, fly in self.heads:
            r.account(fly.dropped_lines, len(self.ctx.poll_t))
            self.ctx.outcome.warnings += [f"{r.cam_name}: {w}" for w in r.o.warnings]
        self.record_counts()
