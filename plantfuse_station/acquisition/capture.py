"""One capture end to end: the sequence on the hardware, then processing of its MCAP.

:func:`capture_once` is the synchronous entry point (``plantfuse capture``, tests, other
modules): it builds a fresh :class:`~plantfuse_station.acquisition.station.Station`, runs the capture on
virtual time for a simulated station (``virtual=False``: paced like the real station), and waits
for the processing of the capture in a worker process. :func:`run_capture` is the coroutine the
daemon uses with its own station, hardware lock and processing queue.
"""

from __future__ import annotations

import asyncio
import logging
import signal
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from plantfuse_station.config import StationConfig
from plantfuse_station.exit_codes import STOP_SIGNALS
from plantfuse_station.recordings.processing_queue import (
    ProcessingQueue,
    ProcessingResult,
    products_dir_for,
)
from plantfuse_station.acquisition.sequence import (
    CaptureOutcome,
    CaptureSequence,
    Progress,
    complete_despite_cancel,
)
from plantfuse_station.acquisition.station import Station, StationConnectError, build_station

log = logging.getLogger(__name__)


@dataclass
class CaptureResult:
    mcap_path: Path | None
    outcome: CaptureOutcome
    products_dir: Path | None = None
    product_files: dict[str, Path] = field(default_factory=dict)
    products_mcap: Path | None = None
    processing_errors: dict[str, str] = field(default_factory=dict)
    processing_warnings: dict[str, list[str]] = field(default_factory=dict)
    metrics: dict[str, Any] = field(default_factory=dict)
    processing: ProcessingResult | None = None
    processing_aborted: str = ""  # the signal that stopped processing, if one did
    processing_requested: bool = False

    @property
    def ok(self) -> bool:
        return self.outcome.ok

    def paths(self) -> list[Path]:
        out = [p for p in (self.mcap_path, self.products_mcap) if p is not None]
        return out + list(self.product_files.values())

    def to_dict(self) -> dict[str, Any]:
        return {
            "mcap_path": str(self.mcap_path) if self.mcap_path else None,
            "outcome": self.outcome.to_dict(),
            "products_dir": str(self.products_dir) if self.products_dir else None,
            "product_files": {k: str(v) for k, v in self.product_files.items()},
            "products_mcap": str(self.products_mcap) if self.products_mcap else None,
            "processing_errors": self.processing_errors,
            "processing_warnings": self.processing_warnings,
            "processing_outcome": self.processing_outcome,
            "processing_aborted": self.processing_aborted,
        }

    @property
    def processing_outcome(self) -> str:
        """``not requested`` | ``not run`` | ``aborted`` | ``failed`` | ``completed``: apart from the
        acquisition's outcome (a completed acquisition may have failed stages)."""
        if self.processing_aborted:
            return "aborted"
        if not self.processing_requested:
            return (
                "not requested" if self.outcome.outcome not in ("refused", "aborted") else "not run"
            )
        if self.processing is None:
            return "not run"
        return "failed" if self.processing_errors else "completed"


async def run_capture(
    station: Station,
    plant_id: str,
    out_dir: Path,
    *,
    process: bool = True,
    queue: ProcessingQueue | None = None,
    hardware_lock: asyncio.Lock | None = None,
    progress: Progress | None = None,
    wait_processing: bool = True,
    compression: str | None = None,
    started: Any = None,
    position: str | None = None,
) -> tuple[CaptureResult, asyncio.Future | None]:
    """Capture on ``station`` and (``process``) queue the MCAP for processing.

    Returns the result and, when processing was queued but not awaited
    (``wait_processing=False``), the future of its :class:`ProcessingResult`.
    A cancelled capture re-raises ``CancelledError`` after the station is safe and the file
    closed; the sequence's outcome is then ``aborted`` (``started(seq)`` is called with the
    sequence first, so a caller can read it). ``position``: a named positioner position
    (``devices.positions``) to move to first.
    """
    from plantfuse_station.acquisition.retry import with_retries

    with_retries(station)  # repeat the device calls that are safe to repeat (idempotent)
    seq = CaptureSequence(
        station,
        plant_id,
        Path(out_dir),
        hardware_lock=hardware_lock,
        progress=progress,
        compression=compression,
        position=position,
        process=process,
    )
    if started is not None:
        started(seq)
    outcome = await seq.run()
    result = CaptureResult(seq.mcap_path, outcome)
    if not process or seq.mcap_path is None or outcome.outcome == "refused" or outcome.disk_full:
        return result, None
    result.processing_requested = True
    own_queue = queue is None
    q = queue or ProcessingQueue(station.config.processing.workers)
    fut = _queue_processing(station, seq.mcap_path, q, progress)
    if not wait_processing and not own_queue:
        return result, fut
    proc = await _wait_processing(fut, q, own_queue)
    apply_processing_result(result, proc)
    if progress is not None:
        progress("processing", 1.0, "done" if proc.ok else f"{len(proc.errors)} stage error(s)")
    return result, None


def _queue_processing(
    station: Station, mcap_path: Path, queue: ProcessingQueue, progress: Progress | None
) -> asyncio.Future:
    """Hand a recorded capture to the processing queue; the future of its :class:`ProcessingResult`."""
    stages = list(station.config.processing.stages)
    if progress is not None:
        progress("processing", 0.0, ", ".join(stages))
    return asyncio.ensure_future(queue.process(mcap_path, products_dir_for(mcap_path), stages))


async def _wait_processing(
    fut: asyncio.Future, queue: ProcessingQueue, own_queue: bool
) -> ProcessingResult:
    """Wait for a capture's processing; a queue of our own is closed after it, and ended at once
    when the wait is cancelled (a stop signal: rather than wait for the workers)."""
    try:
        return await fut
    except asyncio.CancelledError:
        if own_queue:
            queue.terminate()
        raise
    finally:
        if own_queue:
            await queue.aclose()


def apply_processing_result(result: CaptureResult, proc: ProcessingResult) -> None:
    """Copy a finished processing job's products, errors and warnings onto the capture's result."""
    result.processing = proc
    result.products_dir = proc.products_dir
    result.product_files = dict(proc.files)
    result.products_mcap = proc.products_mcap
    result.processing_errors = dict(proc.errors)
    result.processing_warnings = {k: list(v) for k, v in proc.warnings.items()}
    result.metrics = dict(proc.metrics)


class SignalStop:
    """Turn SIGINT, SIGTERM and SIGHUP into a cancellation of ``task`` named after the signal.

    Every signal cancels again: a capture's make-safe path is shielded
    (:func:`plantfuse_station.acquisition.sequence.complete_despite_cancel`), so a second Ctrl-C never cuts
    it short, while it does stop a wait on processing. ``signals`` lists what arrived."""

    def __init__(self) -> None:
        self.signals: list[str] = []
        self._task: asyncio.Task | None = None
        self._installed: list[signal.Signals] = []

    def install(self, task: asyncio.Task) -> SignalStop:
        self._task = task
        loop = asyncio.get_running_loop()
        for sig in STOP_SIGNALS:
            try:
                loop.add_signal_handler(sig, self._on_signal, sig)
                self._installed.append(sig)
            except (NotImplementedError, RuntimeError, ValueError):  # not the main thread
                pass
        return self

    def _on_signal(self, sig: signal.Signals) -> None:
        self.signals.append(sig.name)
        if len(self.signals) == 1:
            log.info("%s: stopping safely (again to skip waiting for processing)", sig.name)
        if self._task is not None and not self._task.done():
            self._task.cancel(sig.name)

    def remove(self) -> None:
        loop = asyncio.get_running_loop()
        for sig in self._installed:
            try:
                loop.remove_signal_handler(sig)
            except (NotImplementedError, RuntimeError, ValueError):
                pass
        self._installed.clear()


def install_sigterm(task: asyncio.Task) -> SignalStop:
    """SIGINT, SIGTERM and SIGHUP cancel ``task`` with the signal's name as the reason."""
    return SignalStop().install(task)


async def capture_async(
    cfg: StationConfig,
    plant_id: str,
    out_dir: Path,
    *,
    process: bool = True,
    progress: Progress | None = None,
    station: Station | None = None,
    position: str | None = None,
) -> CaptureResult:
    """Build (unless given), connect, capture, process, close. A stop signal at any phase
    (connecting included) aborts safely: the station is made safe, the file closed with the
    outcome ``aborted``, the signal and the phase; during processing it stops the workers."""
    station = station or build_station(cfg)
    holder: dict[str, CaptureSequence] = {}

    async def connect_and_capture() -> CaptureResult:
        await station.connect()
        result, _ = await run_capture(
            station,
            plant_id,
            Path(out_dir),
            process=process,
            progress=progress,
            started=lambda s: holder.update(seq=s),
            position=position,
        )
        return result

    task = asyncio.ensure_future(connect_and_capture())
    stop = install_sigterm(task)
    try:
        try:
            return await task
        except StationConnectError as e:
            return _refused_at_connect(cfg, plant_id, e)
        except asyncio.CancelledError as e:
            why = (
                str(e.args[0])
                if e.args and e.args[0]
                else (stop.signals[0] if stop.signals else "cancelled")
            )
            return _stopped_result(cfg, plant_id, holder.get("seq"), why)
    finally:
        try:
            await complete_despite_cancel(_close_station(station))
        finally:
            stop.remove()


def _refused_at_connect(cfg: StationConfig, plant_id: str, e: StationConnectError) -> CaptureResult:
    """Devices missing at connect: nothing moved, the capture is refused with every device named."""
    o = CaptureOutcome(
        "",
        plant_id,
        cfg.family,
        outcome="refused",
        phase="connect",
        reason=f"{len(e.problems)} device(s) not available",
        devices_unavailable=e.problems,
    )
    log.error("capture refused: devices not available: %s", e, extra={"console": False})
    return CaptureResult(None, o)


def _stopped_result(
    cfg: StationConfig, plant_id: str, seq: CaptureSequence | None, why: str
) -> CaptureResult:
    """The result of a capture stopped by ``why`` (a signal's name or a cancel reason): while
    connecting (nothing recorded), during processing (the acquisition's outcome kept, the
    processing aborted), or during the acquisition (its outcome says so)."""
    if seq is None:
        o = CaptureOutcome(
            "",
            plant_id,
            cfg.family,
            outcome="aborted",
            reason=why,
            phase="connect",
            signal=why if why.startswith("SIG") else "",
        )
        return CaptureResult(None, o)
    if seq.outcome.outcome in ("running", "completed", "incomplete"):
        seq.outcome.warnings.append(f"processing aborted ({why})")
        return CaptureResult(seq.mcap_path, seq.outcome, processing_aborted=why)
    return CaptureResult(seq.mcap_path, seq.outcome)


async def _close_station(station: Station) -> None:
    await station.make_safe()
    await station.close()


def capture_once(
    cfg: StationConfig,
    plant_id: str,
    out_dir: Path,
    *,
    process: bool = True,
    virtual: bool = True,
    progress: bool | Progress = False,
    position: str | None = None,
) -> CaptureResult:
    """Run one capture on a fresh station and wait for its processing.

    ``virtual``: a simulated station runs on virtual time (much faster than real time);
    hardware always runs in real time. ``progress``: True shows a rich progress bar, or pass a
    callback ``(phase, fraction, detail)``.
    """
    from plantfuse_station.acquisition.station_lock import station_lock

    with station_lock(cfg.station_id):  # StationBusy before a progress bar or a folder appears
        return _capture_owned(
            cfg,
            plant_id,
            Path(out_dir),
            process=process,
            virtual=virtual,
            progress=progress,
            position=position,
        )


def _capture_owned(
    cfg: StationConfig,
    plant_id: str,
    out_dir: Path,
    *,
    process: bool,
    virtual: bool,
    progress: bool | Progress,
    position: str | None,
) -> CaptureResult:
    from plantfuse_station.acquisition.station import run_on_station_clock

    out_dir.mkdir(parents=True, exist_ok=True)
    on_virtual = virtual and cfg.is_simulated
    # until capture_async's own handlers are in place, nothing is connected: a stop signal
    # ends the process at once (plantfuse_station.operation.signals.install_early, if the CLI set it)
    if progress is True:
        from plantfuse_station.progress import CaptureProgress

        with CaptureProgress(f"{cfg.station_id} / {plant_id}") as bar:
            return run_on_station_clock(
                cfg,
                capture_async(
                    cfg, plant_id, out_dir, process=process, progress=bar.update, position=position
                ),
                virtual=on_virtual,
            )
    cb = progress if callable(progress) else None
    return run_on_station_clock(
        cfg,
        capture_async(cfg, plant_id, out_dir, process=process, progress=cb, position=position),
        virtual=on_virtual,
    )
