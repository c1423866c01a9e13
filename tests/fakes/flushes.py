"""Count what the recorder has made durable: lines handed to the MCAP writer before each
completed ``Recorder._flush`` (chunk closed, indexes written, fsync), the recorder's own
definition of "flushed" (plantfuse_station.acquisition.recorder)."""

from __future__ import annotations

import threading
from typing import Callable


class FlushCounter:
    """Patch ``Recorder`` (class-wide) so every flush records the line count it made durable.

    ``flushed[-1]`` is the number of lines guaranteed on disk; ``on_flush(n)`` is called from
    the writer thread after each flush (the SIGKILL child writes it to a pipe-safe log)."""

    def __init__(
        self, on_flush: Callable[[int], None] | None = None, topic: str | None = None
    ) -> None:
        self.on_flush = on_flush
        self.topic = topic
        self.flushed: list[int] = []
        self.handled = 0
        self._lock = threading.Lock()

    def install(self, patch: Callable[[object, str, object], None]) -> FlushCounter:
        """``patch(obj, name, value)``: e.g. ``monkeypatch.setattr`` or plain ``setattr``."""
        from plantfuse_station.acquisition import recorder
        from plantfuse_station.recordings import schemas

        topic = self.topic or schemas.TOPIC_LINE
        orig_handle, orig_flush = recorder.Recorder._handle, recorder.Recorder._flush
        counter = self

        def handle(rec, item):
            orig_handle(rec, item)
            if item[0] == "image" and item[1] == topic:
                with counter._lock:
                    counter.handled += 1

        def flush(rec):
            with counter._lock:
                n = counter.handled  # handled before this flush: in the chunk it closes
            orig_flush(rec)
            counter.flushed.append(n)
            if counter.on_flush is not None:
                counter.on_flush(n)

        patch(recorder.Recorder, "_handle", handle)
        patch(recorder.Recorder, "_flush", flush)
        return self

    @property
    def lines_flushed(self) -> int:
        return self.flushed[-1] if self.flushed else 0
