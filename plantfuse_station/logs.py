"""Logging an operator can use: the console (WARNING, -v INFO, -vv DEBUG), an optional log file
(``--log-file``, INFO and up, text or one JSON object a line with the station, capture id and
phase when a record carries them), and a per-capture ``capture.log`` (:func:`capture_log`)."""

from __future__ import annotations

import contextlib
import errno
import json
import logging
import sys
import time
from pathlib import Path
from typing import Iterator

TEXT_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"


class JsonFormatter(logging.Formatter):
    """One JSON object a line: time, level, logger, message, station / capture_id / phase when
    the record has them (``extra=``), the traceback as ``exc``."""

    def format(self, record: logging.LogRecord) -> str:
        out = {
            "time": time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(record.created))
            + f".{int(record.msecs):03d}Z",
            "level": record.levelname,
            "logger": record.name,
            "message": record.getMessage(),
        }
        for key in ("station", "capture_id", "phase"):
            value = getattr(record, key, None)
            if value:
                out[key] = value
        if record.exc_info:
            out["exc"] = self.formatException(record.exc_info)
        return json.dumps(out)


class DiskSafeFileHandler(logging.FileHandler):
    """A log file that survives its disk filling up: a record that cannot be written (ENOSPC,
    EDQUOT) is dropped and counted (``dropped``), without the "--- Logging error ---" traceback
    of :meth:`logging.Handler.handleError`; once the disk has room again the next record says
    how many were dropped. Other errors are handled as logging does."""

    def __init__(self, filename: str | Path, mode: str = "a") -> None:
        super().__init__(filename, mode)
        self.dropped = 0

    def emit(self, record: logging.LogRecord) -> None:
        if self.dropped:
            note = logging.makeLogRecord(
                {
                    "name": "plantfuse_station.logs",
                    "levelno": logging.WARNING,
                    "levelname": "WARNING",
                    "msg": "%d log records dropped: disk full",
                    "args": (self.dropped,),
                }
            )
            self.dropped = 0
            super().emit(note)
        super().emit(record)

    def handleError(self, record: logging.LogRecord) -> None:
        e = sys.exc_info()[1]
        if isinstance(e, OSError) and e.errno in (errno.ENOSPC, errno.EDQUOT):
            self.dropped += 1
            self._discard_buffer()
            return
        super().handleError(record)

    def _discard_buffer(self) -> None:
        """What the failed write left buffered goes, so a later flush or close does not fail too."""
        stream = self.stream
        self.stream = None
        if stream is not None:
            try:
                stream.close()
            except OSError:
                pass

    def flush(self) -> None:
        try:
            super().flush()
        except OSError as e:
            if e.errno not in (errno.ENOSPC, errno.EDQUOT):
                raise
            self.dropped += 1  # the record being emitted
            self._discard_buffer()

    def close(self) -> None:
        try:
            super().close()
        except OSError as e:
            if e.errno not in (errno.ENOSPC, errno.EDQUOT):
                raise


def setup_logging(verbose: int, log_file: str | None = None, log_format: str = "text") -> None:
    root = logging.getLogger()
    console_level = logging.WARNING - 10 * min(int(verbose or 0), 2)
    console = _Console()
    console.setLevel(console_level)
    # tracebacks only with -v; the one line says what went wrong (the log file has them)
    console.setFormatter(logging.Formatter(TEXT_FORMAT) if verbose else _OneLine(TEXT_FORMAT))
    console.addFilter(
        lambda record: getattr(record, "console", True)
    )  # extra={"console": False}: log file only
    for h in [
        h for h in root.handlers if getattr(h, "_plantfuse", False)
    ]:  # ours from an earlier call
        root.removeHandler(h)
        h.close()
    console._plantfuse = True  # type: ignore[attr-defined]
    root.addHandler(console)
    level = console_level
    if log_file:
        handler = DiskSafeFileHandler(log_file)
        handler.setLevel(logging.INFO if console_level > logging.DEBUG else logging.DEBUG)
        handler.setFormatter(
            JsonFormatter() if log_format == "json" else logging.Formatter(TEXT_FORMAT)
        )
        handler._plantfuse = True  # type: ignore[attr-defined]
        root.addHandler(handler)
        level = min(level, handler.level)
    root.setLevel(min(level, logging.INFO))  # INFO reaches the capture logs (capture_log)


class _Console(logging.StreamHandler):
    """stderr as it is when a record comes (not when the handler was made: tests swap it)."""

    def __init__(self) -> None:
        super().__init__(sys.stderr)

    @property
    def stream(self):
        return sys.stderr

    @stream.setter
    def stream(self, _value) -> None:
        pass


class _OneLine(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        saved = record.exc_info, record.exc_text
        record.exc_info, record.exc_text = None, None
        try:
            return super().format(record)
        finally:
            record.exc_info, record.exc_text = saved


@contextlib.contextmanager
def capture_log(path: Path) -> Iterator[logging.Handler | None]:
    """Append INFO and up (tracebacks included) to ``path`` while the block runs."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        handler: logging.Handler | None = DiskSafeFileHandler(path)
    except OSError:
        handler = None
    if handler is None:
        yield None
        return
    handler.setLevel(logging.INFO)
    handler.setFormatter(logging.Formatter(TEXT_FORMAT))
    root = logging.getLogger()
    old = root.level
    if root.level > logging.INFO or root.level == logging.NOTSET:
        root.setLevel(logging.INFO)
    root.addHandler(handler)
    try:
        yield handler
    finally:
        root.removeHandler(handler)
        handler.close()
        root.setLevel(old)
