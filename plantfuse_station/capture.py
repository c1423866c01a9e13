"""One capture end to end: the sequence on the hardware, then processing of its MCAP.

:func:`capture_once` is the synchronous entry point (``plantfuse capture``, tests, other
modules): it builds a fresh :class:`~plantfuse_station.station.Station`, runs the capture on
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

from .config import StationConfig
from .processing_queue import ProcessingQueue, ProcessingResult, products_dir_for
from .sequence import CaptureOutcome, CaptureSequence, Progress
from .station import Station, build_station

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

    @property
    def ok(self) -> bool:
        return self.outcome.ok

    def paths(self) -> list[Path]:
        out = [p for p in (self.mcap_path, self.products_mcap) if p is not None]
        return out + list(self.product_files.values())

    def to_dict(self) -> dict[str, Any]:
        return {"mcap_path": str(self.mcap_path) if self.mcap_path else None, "outcome": self.outcome.to_dict(),
                "products_dir": str(self.products_dir) if self.products_dir else None,
                "product_files": {k: str(v) for k, v in self.product_files.items()},
                "products_mcap": str(self.products_mcap) if self.products_mcap else None,
                "processing_errors": self.processing_errors, "processing_warnings": self.processing_warnings}


async def run_capture(station: Station, plant_id: str, out_dir: Path, *, process: bool = True,
                      queue: ProcessingQueue | None = None, hardware_lock: asyncio.Lock | None = None,
                      progress: Progress | None = None, wait_processing: bool = True,
                      compression: str | None = None, started: Any = None, position: str | None = None
                      ) -> tuple[CaptureResult, asyncio.Future | None]:
    """Capture on ``station`` and (``process``) queue the MCAP for processing.

    Returns the result and, when processing was queued but not awaited
    (``wait_processing=False``), the future of its :class:`ProcessingResult`.
    A cancelled capture re-raises ``CancelledError`` after the station is safe and the file
    closed; the sequence's outcome is then ``aborted`` (``started(seq)`` is called with the
    sequence first, so a caller can read it). ``position``: a named positioner position
    (``devices.positions``) to move to first.
    """
    from .retry import with_retries

    with_retries(station)  # repeat the device calls that are safe to repeat (idempotent)
    seq = CaptureSequence(station, plant_id, Path(out_dir), hardware_lock=hardware_lock, progress=progress,
                          compression=compression, position=position)
    if started is not None:
        started(seq)
    outcome = await seq.run()
    result = CaptureResult(seq.mcap_path, outcome)
    if not process or seq.mcap_path is None or outcome.outcome == "refused":
        return result, None
    own_queue = queue is None
    q = queue or ProcessingQueue(station.config.processing.workers)
    if progress is not None:
        progress("processing", 0.0, ", ".join(station.config.processing.stages))
    fut = asyncio.ensure_future(q.process(seq.mcap_path, products_dir_for(seq.mcap_path),
                                          list(station.config.processing.stages)))
    if not wait_processing and not own_queue:
        return result, fut
    try:
        proc = await fut
    finally:
        if own_queue:
            await q.aclose()
    _apply(result, proc)
    if progress is not None:
        progress("processing", 1.0, "done" if proc.ok else f"{len(proc.errors)} stage error(s)")
    return result, None


def _apply(result: CaptureResult, proc: ProcessingResult) -> None:
    result.processing = proc
    result.products_dir = proc.products_dir
    result.product_files = dict(proc.files)
    result.products_mcap = proc.products_mcap
    result.processing_errors = dict(proc.errors)
    result.processing_warnings = {k: list(v) for k, v in proc.warnings.items()}
    result.metrics = dict(proc.metrics)


def install_sigterm(task: asyncio.Task) -> None:
    """SIGTERM (and SIGINT) cancel ``task`` with the signal's name as the reason."""
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        try:
            loop.add_signal_handler(sig, task.cancel, sig.name)
        except (NotImplementedError, RuntimeError, ValueError):  # not the main thread
            pass


def remove_sigterm() -> None:
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        try:
            loop.remove_signal_handler(sig)
        except (NotImplementedError, RuntimeError, ValueError):
            pass


async def capture_async(cfg: StationConfig, plant_id: str, out_dir: Path, *, process: bool = True,
                        progress: Progress | None = None, station: Station | None = None,
                        position: str | None = None) -> CaptureResult:
    """Build (unless given), connect, capture, process, close; SIGTERM aborts safely."""
    station = station or build_station(cfg)
    holder: dict[str, CaptureSequence] = {}
    await station.connect()
    try:
        task = asyncio.ensure_future(run_capture(station, plant_id, Path(out_dir), process=process,
                                                 progress=progress, started=lambda s: holder.update(seq=s),
                                                 position=position))
        install_sigterm(task)
        try:
            result, _ = await task
            return result
        except asyncio.CancelledError as e:
            seq = holder.get("seq")
            if seq is None:
                raise
            if seq.outcome.outcome in ("running", "completed"):  # cancelled while processing
                seq.outcome.warnings.append(f"processing cancelled ({e.args[0] if e.args else 'cancelled'})")
            return CaptureResult(seq.mcap_path, seq.outcome)
        finally:
            remove_sigterm()
    finally:
        await station.make_safe()
        await station.close()


def capture_once(cfg: StationConfig, plant_id: str, out_dir: Path, *, process: bool = True,
                 virtual: bool = True, progress: bool | Progress = False, position: str | None = None
                 ) -> CaptureResult:
    """Run one capture on a fresh station and wait for its processing.

    ``virtual``: a simulated station runs on virtual time (much faster than real time);
    hardware always runs in real time. ``progress``: True shows a rich progress bar, or pass a
    callback ``(phase, fraction, detail)``.
    """
    from .station import run_on_station_clock

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    on_virtual = virtual and cfg.is_simulated
    if progress is True:
        from .progress import CaptureProgress

        with CaptureProgress(f"{cfg.station_id} / {plant_id}") as bar:
            return run_on_station_clock(cfg, capture_async(cfg, plant_id, out_dir, process=process,
                                                           progress=bar.update, position=position),
                                        virtual=on_virtual)
    cb = progress if callable(progress) else None
    return run_on_station_clock(cfg, capture_async(cfg, plant_id, out_dir, process=process, progress=cb,
                                                   position=position), virtual=on_virtual)
