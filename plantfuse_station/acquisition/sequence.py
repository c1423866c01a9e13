"""One capture of one plant: preflight, header, positioning, the family's plan, the outcome.

The phases live in :mod:`plantfuse_station.acquisition.phases` and are composed per station
family in :mod:`plantfuse_station.acquisition.plans`; this module runs what every capture shares
around the plan:

1. preflight (:mod:`.preflight`): a capture refused here writes no file;
2. the recording opened, its header written, the plant presented (simulator), the positioner
   moved to the capture's position;
3. the plan (pushbroom or snapshot);
4. the outcome (:mod:`.phases.finish`): on any error, cancellation or SIGTERM the line camera is
   stopped, every device made safe (``Station.make_safe``: stage stopped, lamps off), the
   recording closed cleanly with the outcome ``failed``/``aborted`` and the reason -- also
   when cancelled again meanwhile (:func:`complete_despite_cancel`).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from pathlib import Path

from drivers.clock import now_ns, time_is_simulated

from plantfuse_station.acquisition import plans
from plantfuse_station.acquisition.capture_context import (
    CaptureContext,
    LampsNotDark,
    PreflightError,
    Progress,
    RunawayScan,
    WatchdogAbort,
    complete_despite_cancel,
)
from plantfuse_station.acquisition.disk_reserve import DiskFull
from plantfuse_station.acquisition.outcome import CaptureOutcome
from plantfuse_station.acquisition.phases.finish import finish, judge
from plantfuse_station.acquisition.phases.header import write_header
from plantfuse_station.acquisition.phases.positioning import go_to_position
from plantfuse_station.acquisition.preflight import (
    CalibrationCheck,
    calibration_age_warnings,
    check_calibration,
    check_disk,
    estimate_capture_bytes,
    estimate_processing_bytes,
    preflight,
)
from plantfuse_station.acquisition.recorder import Recorder, capture_file_name, unique_path
from plantfuse_station.acquisition.station import Station
from plantfuse_station.config import PushbroomPlan, StationConfig
from plantfuse_station.plant_ids import check_plant_id

__all__ = [
    "CaptureOutcome",
    "CaptureSequence",
    "CalibrationCheck",
    "LampsNotDark",
    "PreflightError",
    "Progress",
    "RunawayScan",
    "WatchdogAbort",
    "calibration_age_warnings",
    "check_calibration",
    "check_disk",
    "complete_despite_cancel",
    "estimate_capture_bytes",
    "estimate_processing_bytes",
]

log = logging.getLogger(__name__)


class CaptureSequence:
    """One capture of one plant on ``station``; ``await run()`` returns the outcome.

    ``hardware_lock`` makes the sequence the only owner of the hardware while it runs (the
    daemon shares one lock between scheduled and manual captures). ``process=False``: the
    capture will not be processed, so preflight reserves disk for the acquisition only.
    """

    def __init__(
        self,
        station: Station,
        plant_id: str,
        out_dir: Path,
        *,
        hardware_lock: asyncio.Lock | None = None,
        progress: Progress | None = None,
        compression: str | None = None,
        fsync: bool = True,
        position: str | None = None,
        process: bool = True,
    ) -> None:
        check_plant_id(plant_id)  # never rewritten into a file name: refused
        self.station = station
        self.cfg: StationConfig = station.config
        self.out_dir = Path(out_dir)
        self.lock = hardware_lock or asyncio.Lock()
        self.compression = compression or self.cfg.storage.compression
        self.fsync = fsync
        self.process = process
        self.mcap_path: Path | None = None
        self.ctx = CaptureContext(
            station,
            plant_id,
            self.out_dir,
            CaptureOutcome("", plant_id, self.cfg.family),
            position=position or None,
            progress_cb=progress,
        )

    @property
    def outcome(self) -> CaptureOutcome:
        return self.ctx.outcome

    @property
    def phase(self) -> str:
        return self.ctx.phase

    async def run(self) -> CaptureOutcome:
        async with self.lock:
            return await self._run_locked()

    async def _run_locked(self) -> CaptureOutcome:
        ctx, o = self.ctx, self.ctx.outcome
        o.started_ns = now_ns()
        o.capture_id = Path(
            capture_file_name(
                self.cfg.station_id, ctx.plant_id, o.started_ns, simulated=time_is_simulated()
            )
        ).stem
        ctx.phase = "preflight"
        ctx.progress("preflight", 0.0)
        try:
            calibration = await preflight(ctx, process=self.process)
        except PreflightError as e:
            o.outcome, o.reason, o.ended_ns = "refused", str(e), now_ns()
            log.error("capture %s refused: %s", o.capture_id, e)
            return o
        except asyncio.CancelledError as e:  # nothing recorded yet, no device moved: no file
            self._aborted(e)
            o.ended_ns = now_ns()
            raise
        try:
            with self._open_recording():
                try:
                    await self._acquire(calibration)
                finally:
                    # the hardware is made safe and the file closed even if cancelled again meanwhile
                    await complete_despite_cancel(finish(ctx))
        except DiskFull as e:  # no room even for the recording's reserve: nothing moved
            o.outcome, o.reason, o.ended_ns, o.disk_full = "refused", str(e), now_ns(), True
            self.mcap_path = None  # not created
            log.error("capture %s refused: %s", o.capture_id, e)
        return o

    @contextlib.contextmanager
    def _open_recording(self):
        """The MCAP (a unique name in ``out_dir``) and the capture's own log beside its products."""
        from plantfuse_station.logs import capture_log

        o = self.ctx.outcome
        self.mcap_path = unique_path(self.out_dir / f"{o.capture_id}.mcap")
        o.capture_id = self.mcap_path.stem
        with capture_log(self.mcap_path.with_suffix("") / "capture.log"):
            st = self.cfg.storage
            self.ctx.rec = Recorder(
                self.mcap_path,
                compression=self.compression,
                flush_interval_s=st.flush_interval_s,
                queue_messages=st.queue_messages,
                fsync=self.fsync,
                disk_reserve=True,
            ).open()
            self.ctx.rec.tap = getattr(
                self.station, "record_tap", None
            )  # live observers (operation.observer)
            yield

    async def _acquire(self, calibration: CalibrationCheck) -> None:
        """Header, plan, judgement; every failure is turned into the outcome here (cancellation
        is re-raised after)."""
        ctx, o = self.ctx, self.ctx.outcome
        try:
            await write_header(ctx, calibration)
            ctx.event(
                "started",
                plant_id=ctx.plant_id,
                family=self.cfg.family,
                position=ctx.position or "",
            )
            if (
                self.station.world is not None
            ):  # a simulated station: the plant is placed in front of it
                self.station.world.present_plant(ctx.plant_id)
            if ctx.position is not None:
                await go_to_position(ctx, ctx.position)
            if isinstance(self.cfg.capture, PushbroomPlan):
                await plans.pushbroom(ctx, self.cfg.capture)
            else:
                await plans.snapshot(ctx, self.cfg.capture)
            o.outcome, o.reason = judge(ctx)
        except asyncio.CancelledError as e:
            self._aborted(e)
            raise
        except WatchdogAbort as e:
            o.outcome, o.reason, o.phase = "aborted", str(e), e.phase
            log.error("capture %s: %s", o.capture_id, e)
            ctx.event_quiet("watchdog", phase=e.phase, message=str(e))
        except DiskFull as e:  # the reserve keeps the file whole; finish() says what it holds
            o.outcome, o.reason, o.phase = "failed", str(e), ctx.phase
            log.error("capture %s: %s (phase %s)", o.capture_id, e, ctx.phase)
        except Exception as e:  # noqa: BLE001 - every failure ends in a safe station and a closed file
            o.outcome, o.reason, o.phase = "failed", f"{type(e).__name__}: {e}", ctx.phase
            o.fault_device = getattr(e, "device", "")
            log.error(
                "capture %s failed in phase %s: %s", o.capture_id, ctx.phase, e, exc_info=True
            )
            ctx.event_quiet(
                "fault",
                device=o.fault_device,
                error=type(e).__name__,
                message=str(e),
                phase=ctx.phase,
            )

    def _aborted(self, e: asyncio.CancelledError) -> None:
        o = self.ctx.outcome
        why = str(e.args[0]) if e.args and e.args[0] else "cancelled"
        o.outcome, o.reason, o.phase = "aborted", why, self.ctx.phase
        if why.startswith("SIG"):
            o.signal = why.split()[0]
        log.info("capture %s aborted (%s) in phase %s", o.capture_id, why, self.ctx.phase)
