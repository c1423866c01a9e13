"""The exit codes of ``plantfuse`` (documented in README.md, "Exit codes").

A capture has two outcomes, reported apart: the acquisition's (what the hardware recorded) and
the processing's (what the stages made of it). The exit code says the worse, acquisition first:
a capture whose acquisition failed is not rescued by its stages, and a completed acquisition
whose stages failed is not ``0``.
"""

from __future__ import annotations

import signal
from enum import IntEnum
from typing import Any

# the signals that stop a command safely (each exits 128 + N): Ctrl-C, kill / systemd, a closed terminal
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


class Exit(IntEnum):
    OK = 0  # done: acquisition completed and every configured stage succeeded (or --no-process)
    ERROR = 1  # an unexpected error (a bug): the traceback is in the log / with -v
    USAGE = 2  # a mistake in the command line, the station file or a file it names
    REFUSED = 3  # the capture was refused before anything moved: device missing, disk, calibration
    ACQUISITION_FAILED = 4  # a device failed during the capture, or the watchdog stopped a phase
    INCOMPLETE = 5  # recorded, but short of the plan (lines or views missing)
    PROCESSING_FAILED = 6  # acquisition completed, one or more processing stages failed
    DAEMON = 7  # the station's daemon refused the request (other config, unknown position) or is not running
    ABORTED = 8  # the capture was cancelled (plantfuse cancel) and the station made safe
    STATION_BUSY = (
        9  # another process (daemon, capture, calibration) owns the station; no device was touched
    )
    PARTIAL = 10  # replay/reprocess: products made from a recording with lines or views missing (marked partial)
    SIGNAL_BASE = 128  # aborted by a signal N: 128 + N (130 Ctrl-C, 143 SIGTERM, 129 SIGHUP)


def signal_exit(name: str) -> int:
    try:
        return Exit.SIGNAL_BASE + int(getattr(signal, name))
    except (AttributeError, TypeError):
        return Exit.ABORTED


def capture_exit_code(result: dict[str, Any]) -> int:
    """The exit code of a capture result (``CaptureResult.to_dict()``)."""
    o = result["outcome"]
    outcome = o["outcome"]
    if outcome == "refused":
        return Exit.REFUSED
    if outcome == "aborted":
        if o.get("signal"):
            return signal_exit(o["signal"])
        return (
            Exit.ACQUISITION_FAILED
            if str(o.get("reason", "")).startswith("watchdog")
            else Exit.ABORTED
        )
    if outcome == "failed":
        return Exit.ACQUISITION_FAILED
    if result.get("processing_aborted"):
        return signal_exit(result["processing_aborted"])
    if outcome == "incomplete":
        return Exit.INCOMPLETE
    if result.get("processing_errors"):
        return Exit.PROCESSING_FAILED
    return Exit.OK


TABLE = [(int(e), e.name) for e in Exit]
