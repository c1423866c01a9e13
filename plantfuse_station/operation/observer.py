"""The small interface between the daemon and whatever watches it.

The daemon calls these methods on its event loop; an implementation must return at once (store
a reference, append to a bounded deque, hand over to its own thread). An exception raised by an
observer is logged and swallowed: watching never breaks a capture.
"""

from __future__ import annotations

import logging
from typing import Any

log = logging.getLogger(__name__)


class ObserverError(RuntimeError):
    """An observer could not start (its port is taken, ...): the daemon does not start either."""


class DaemonObserver:
    """No-op base: override what you need."""

    #: an observer that wants every recorder message (line images, poses, lamps, events) says so
    wants_records: bool = False

    async def start(self, daemon: Any) -> None:
        """Called on the daemon's loop once the station is connected (may raise to refuse the start);
        ``daemon`` is the running :class:`~plantfuse_station.operation.daemon.Daemon` (an
        implementation annotates it so: the interface stays free of the daemon it serves)."""

    async def stop(self) -> None:
        """Called on the daemon's loop when it stops; release threads and sockets."""

    def on_status(self, status: dict[str, Any]) -> None:
        """The daemon wrote its status: the JSON object of a
        :class:`~plantfuse_station.messages.DaemonStatus` (fresh, not modified afterwards; read
        it with ``DaemonStatus.model_validate``)."""

    def on_progress(self, plant_id: str, phase: str, fraction: float, detail: str) -> None:
        """The running capture's ``(phase, fraction, detail)``; called at the stage-poll rate."""

    def on_capture_done(self, record: dict[str, Any]) -> None:
        """A capture ended (any outcome); ``record`` is the daemon's history entry, the JSON
        object of a :class:`~plantfuse_station.messages.CaptureRecord`."""

    def on_processing_done(self, record: dict[str, Any]) -> None:
        """The processing of a capture ended; ``record`` (a
        :class:`~plantfuse_station.messages.CaptureRecord`'s JSON object) has ``processing`` and
        ``products_dir``."""

    def on_record(self, item: tuple) -> None:
        """A message the recorder queued: ``(kind, topic, ...)`` as :class:`Recorder` takes it.
        Arrays are the recorder's own (never modify them)."""

    def on_products(self, products_dir: str, files: dict[str, str]) -> None:
        """Products of a capture were written (point cloud etc.)."""


def notify(observers: list[DaemonObserver], method: str, *args: Any) -> None:
    for o in observers:
        try:
            getattr(o, method)(*args)
        except Exception:  # noqa: BLE001 - a broken observer must not break the daemon
            log.exception("observer %s.%s failed", type(o).__name__, method)


class RecordTap:
    """Callable given to the recorder: hands each queued message to the observers that want it."""

    def __init__(self, observers: list[DaemonObserver]) -> None:
        self.observers = [o for o in observers if o.wants_records]

    def __bool__(self) -> bool:
        return bool(self.observers)

    def __call__(self, item: tuple) -> None:
        notify(self.observers, "on_record", item)
