"""MCAP recorder: one file per capture, written by a thread fed through a bounded queue.

The event loop only enqueues references to the arrays it already has (no copies, no
serialisation); the writer thread builds the protobuf messages (:mod:`.schemas`), feeds the
``mcap`` Writer and, every ``flush_interval_s`` of real time, closes the chunk in progress
(``Writer.flush()`` finalises the open chunk and writes its message indexes) and fsyncs the
file. A crashed process therefore loses at most the last interval: every chunk before it is
complete on disk, and :func:`plantfuse_station.recordings.replay.iter_records` reads such a file (no
summary, no footer) back up to its last whole record.

When the queue is full the caller blocks until the writer has room: recorded data is never
dropped. The time lost shows up in ``stats.stalls``/``stall_s`` (and, on a real camera, as
lines the camera's own buffer had to drop, which the capture sequence counts).
"""

from __future__ import annotations

import logging
import os
import queue
import re
import threading
import time
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
from mcap.writer import CompressionType, Writer
from mcap_protobuf.schema import register_schema

from plantfuse_station.recordings import schemas

log = logging.getLogger(__name__)

COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
PROFILE = "plantfuse"
_STOP = object()


class RecorderError(RuntimeError):
    """The recording failed (disk full, writer thread died); the message says why."""


def capture_file_name(station_id: str, plant_id: str, started_ns: int, simulated: bool = False) -> str:
    """``<station>_<plant>_<UTC yyyymmddThhmmssZ>.mcap``; the plant id is made file-name safe.

    ``simulated``: the stamp is on the simulator's virtual clock (it starts at the wall clock but
    runs faster), and the name says so: ``...Z-sim.mcap``."""
    when = datetime.fromtimestamp(started_ns / 1e9, tz=timezone.utc).strftime("%Y%m%dT%H%M%S")
    plant = re.sub(r"[^A-Za-z0-9_.-]+", "-", plant_id).strip("-") or "plant"
    return f"{station_id}_{plant}_{when}Z{'-sim' if simulated else ''}.mcap"


def unique_path(path: Path) -> Path:
    if not path.exists():
        return path
    for k in range(1, 10_000):
        p = path.with_name(f"{path.stem}-{k}{path.suffix}")
        if not p.exists():
            return p
    raise RecorderError(f"{path}: too many captures with the same name")


@dataclass
class RecorderStats:
    messages: int = 0
    bytes: int = 0
    flushes: int = 0
    stalls: int = 0
    stall_s: float = 0.0
    max_queue: int = 0
    write_s: float = 0.0  # time the writer thread spent serialising and writing


class Recorder:
    """Write one capture's MCAP file off the event loop.

    Use ``open()``, the ``image``/``proto``/``json``/``metadata``/``attachment`` calls (cheap
    and non-blocking unless the queue is full), then ``close()`` (or ``aclose()`` on a loop).
    """

    def __init__(self, path: str | Path, *, compression: str = "zstd", chunk_size: int = 4 << 20,
                 flush_interval_s: float = 0.5, queue_messages: int = 512, fsync: bool = True) -> None:
        if compression not in COMPRESSION:
            raise ValueError(f"compression {compression!r} not one of {sorted(COMPRESSION)}")
        self.path = Path(path)
        self.compression = compression
        self.chunk_size = chunk_size
        self.flush_interval_s = flush_interval_s
        self.fsync = fsync
        self.stats = RecorderStats()
        self._queue: queue.Queue[Any] = queue.Queue(maxsize=queue_messages)
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None
        self._closed = False
        self._channels: dict[str, int] = {}
        self._schemas: dict[str, int] = {}
        self._file: BinaryIO | None = None
        self._writer: Writer | None = None
        self.tap: Any = None  # called with each queued item on the producer side (must not block)

    # ------------------------------------------------------------------ lifecycle
    def open(self) -> Recorder:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "xb")
        self._writer = Writer(self._file, chunk_size=self.chunk_size, compression=COMPRESSION[self.compression])
        from plantfuse_station import __version__

        self._writer.start(profile=PROFILE, library=f"plantfuse-station {__version__}")
        self._thread = threading.Thread(target=self._run, name=f"recorder-{self.path.stem}", daemon=True)
        self._thread.start()
        return self

    @property
    def is_open(self) -> bool:
        return self._thread is not None and not self._closed

    def close(self) -> None:
        """Write everything queued, the summary and the footer; raises RecorderError if the
        writer failed (the file is then still readable up to its last flushed chunk)."""
        if self._closed:
            return
        self._closed = True
        if self._thread is not None:
            self._queue.put(_STOP)
            self._thread.join()
        if self._error is not None:
            raise RecorderError(f"{self.path}: recording failed: {self._error!r}") from self._error

    async def aclose(self) -> None:
        """``close`` without blocking the loop (and holding virtual time while it runs)."""
        import asyncio
        import concurrent.futures

        from drivers.clock import hold

        if self._closed:
            return
        with concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="recorder-close") as pool:
            await hold(pool.submit(self.close))
        await asyncio.sleep(0)

    async def drain(self) -> None:
        """Wait (off the loop, holding virtual time) until the writer has taken everything
        queued so far: used before the scan so the line stream starts with an idle writer."""
        import concurrent.futures

        from drivers.clock import hold

        if self._thread is None or self._closed or self._queue.unfinished_tasks == 0:
            return
        with concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="recorder-drain") as pool:
            await hold(pool.submit(self._queue.join))

    # ------------------------------------------------------------------ producer side (event loop)
    def _put(self, item: tuple) -> None:
        if self._error is not None:
            raise RecorderError(f"{self.path}: writer failed: {self._error!r}") from self._error
        if self._closed or self._thread is None:
            raise RecorderError(f"{self.path}: recorder is not open")
        try:
            self._queue.put_nowait(item)
        except queue.Full:
            self.stats.stalls += 1
            t0 = time.perf_counter()
            while True:
                try:
                    self._queue.put(item, timeout=1.0)
                    break
                except queue.Full:
                    if self._error is not None or not self._thread.is_alive():
                        raise RecorderError(f"{self.path}: writer stopped: {self._error!r}") from self._error
            self.stats.stall_s += time.perf_counter() - t0
        self.stats.max_queue = max(self.stats.max_queue, self._queue.qsize())
        if self.tap is not None:
            try:
                self.tap(item)
            except Exception:  # noqa: BLE001 - a live viewer never breaks a recording
                log.exception("recorder tap failed")

    def image(self, topic: str, array: np.ndarray, encoding: str, timestamp_ns: int, log_time_ns: int,
              frame_id: str, sequence: int = 0) -> None:
        """Queue an array as a foxglove.RawImage (the array must not be modified afterwards)."""
        self._put(("image", topic, array, encoding, timestamp_ns, log_time_ns, frame_id, sequence))

    def snapshot(self, topic: str, cube: np.ndarray, timestamp_ns: int, log_time_ns: int,
                 frame_id: str = "snapshot_camera", sequence: int = 0) -> None:
        self._put(("snapshot", topic, cube, timestamp_ns, log_time_ns, frame_id, sequence))

    def proto(self, topic: str, message: Any, log_time_ns: int, publish_time_ns: int | None = None,
              sequence: int = 0) -> None:
        self._put(("proto", topic, message, log_time_ns, publish_time_ns, sequence))

    def json(self, topic: str, obj: Any, log_time_ns: int, publish_time_ns: int | None = None,
             sequence: int = 0) -> None:
        self._put(("json", topic, obj, log_time_ns, publish_time_ns, sequence))

    def metadata(self, name: str, data: dict[str, Any]) -> None:
        self._put(("metadata", name, {str(k): str(v) for k, v in data.items()}))

    def attachment(self, name: str, media_type: str, data: bytes, log_time_ns: int) -> None:
        self._put(("attachment", name, media_type, data, log_time_ns))

    # ------------------------------------------------------------------ writer thread
    def _channel(self, topic: str, schema_key: str, proto_cls: Any | None) -> int:
        ch = self._channels.get(topic)
        if ch is not None:
            return ch
        assert self._writer is not None
        if schema_key not in self._schemas:
            if proto_cls is not None:
                self._schemas[schema_key] = register_schema(self._writer, proto_cls)
            else:
                name, schema = schemas.json_schema_for(topic)
                self._schemas[schema_key] = self._writer.register_schema(name, "jsonschema", schema)
        encoding = "protobuf" if proto_cls is not None else "json"
        ch = self._writer.register_channel(topic, encoding, self._schemas[schema_key])
        self._channels[topic] = ch
        return ch

    def _write_proto(self, topic: str, msg: Any, log_time: int, publish_time: int | None, seq: int) -> None:
        assert self._writer is not None
        cls = type(msg)
        ch = self._channel(topic, cls.DESCRIPTOR.full_name, cls)
        data = msg.SerializeToString()
        pub = log_time if publish_time is None else publish_time
        self._writer.add_message(ch, log_time, data, pub, seq)
        self.stats.messages += 1
        self.stats.bytes += len(data)

    def _handle(self, item: tuple) -> None:
        assert self._writer is not None
        kind = item[0]
        if kind == "image":
            _, topic, array, encoding, ts, log_time, frame_id, seq = item
            self._write_proto(topic, schemas.raw_image(array, encoding, ts, frame_id), log_time, ts, seq)
        elif kind == "snapshot":
            _, topic, cube, ts, log_time, frame_id, seq = item
            self._write_proto(topic, schemas.snapshot_image(cube, ts, frame_id), log_time, ts, seq)
        elif kind == "proto":
            _, topic, msg, log_time, pub, seq = item
            self._write_proto(topic, msg, log_time, pub, seq)
        elif kind == "json":
            _, topic, obj, log_time, pub, seq = item
            ch = self._channel(topic, "json:" + topic, None)
            data = schemas.json_bytes(obj)
            self._writer.add_message(ch, log_time, data, log_time if pub is None else pub, seq)
            self.stats.messages += 1
            self.stats.bytes += len(data)
        elif kind == "metadata":
            self._writer.add_metadata(item[1], item[2])
        elif kind == "attachment":
            _, name, media_type, data, log_time = item
            self._writer.add_attachment(log_time, log_time, name, media_type, data)
        else:  # pragma: no cover - programming error
            raise RecorderError(f"unknown queue item {kind!r}")

    def _flush(self) -> None:
        assert self._writer is not None and self._file is not None
        self._writer.flush()
        if self.fsync:
            os.fsync(self._file.fileno())
        self.stats.flushes += 1

    def _run(self) -> None:
        assert self._writer is not None and self._file is not None
        next_flush = time.monotonic() + self.flush_interval_s
        try:
            while True:
                timeout = max(0.0, next_flush - time.monotonic())
                try:
                    item = self._queue.get(timeout=timeout)
                except queue.Empty:
                    item = None
                if item is _STOP:
                    self._queue.task_done()
                    break
                if item is not None:
                    t0 = time.perf_counter()
                    try:
                        self._handle(item)
                    finally:
                        self._queue.task_done()
                    self.stats.write_s += time.perf_counter() - t0
                if time.monotonic() >= next_flush:
                    self._flush()
                    next_flush = time.monotonic() + self.flush_interval_s
            self._writer.finish()
            self._file.flush()
            if self.fsync:
                os.fsync(self._file.fileno())
        except BaseException as e:  # noqa: BLE001 - reported to the producer and on close
            self._error = e
            log.error("recorder %s: writer failed: %r", self.path, e)
            try:
                self._file.flush()
            except Exception:  # noqa: BLE001
                pass
            # keep draining so a blocked producer wakes up and sees the error
            while True:
                try:
                    item = self._queue.get(timeout=0.5)
                    self._queue.task_done()
                    if item is _STOP:
                        break
                except queue.Empty:
                    if self._closed:
                        break
        finally:
            try:
                self._file.close()
            except Exception:  # noqa: BLE001
                pass
