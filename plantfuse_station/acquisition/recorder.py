"""MCAP recorder: one file per capture, written by a thread fed through a bounded queue.

The event loop only enqueues references to the arrays it already has (no copies, no
serialisation); the writer thread builds the protobuf messages (:mod:`.schemas`; an image is
a small protobuf head plus the array's own bytes, :func:`~plantfuse_station.recordings.schemas.raw_image_parts`),
feeds the :class:`~plantfuse_station.acquisition.mcap_writer.ChunkedWriter` (CRC, compression
and writes in native code, over the arrays without copying them) and, every
``flush_interval_s`` of real time, closes the chunk in progress (``flush()`` writes the open
chunk and its message indexes) and has the file fsynced. A crashed process therefore loses at
most the last interval: every chunk before it is complete in the file, and :func:`plantfuse_station.recordings.replay.iter_records` reads such a file (no
summary, no footer) back up to its last whole record.

The fsync runs on a third thread (``recorder-sync``) so the writer keeps taking lines while the
disk catches up: a process that dies loses nothing written before the last flush (the chunks
are in the page cache), and a power cut loses at most the writes since the last fsync that
completed, which the syncer starts as soon as a flush is done (about two intervals at worst).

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
from typing import Any, BinaryIO, cast

import numpy as np
from mcap_protobuf.schema import build_file_descriptor_set

from plantfuse_station.acquisition.mcap_writer import COMPRESSIONS, ChunkedWriter
from plantfuse_station.acquisition.disk_reserve import (
    BULK_KINDS,
    DiskFull,
    DiskReserve,
    ReservedFile,
    reserve_bytes,
)
from plantfuse_station.recordings import schemas

log = logging.getLogger(__name__)

COMPRESSION = COMPRESSIONS
PROFILE = "plantfuse"
_STOP = object()


class RecorderError(RuntimeError):
    """The recording failed (disk full, writer thread died); the message says why."""


def capture_file_name(
    station_id: str, plant_id: str, started_ns: int, simulated: bool = False
) -> str:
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
    syncs: int = 0  # fsyncs completed by the sync thread
    sync_s: float = 0.0  # time spent in them (beside the writer, not in its way)


class Recorder:
    """Write one capture's MCAP file off the event loop.

    Use ``open()``, the ``image``/``proto``/``json``/``metadata``/``attachment`` calls (cheap
    and non-blocking unless the queue is full), then ``close()`` (or ``aclose()`` on a loop).
    """

    def __init__(
        self,
        path: str | Path,
        *,
        compression: str = "zstd",
        chunk_size: int = 4 << 20,
        flush_interval_s: float = 0.5,
        queue_messages: int = 512,
        fsync: bool = True,
        disk_reserve: bool = False,
    ) -> None:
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
        self._writer: ChunkedWriter | None = None
        self.tap: Any = None  # called with each queued item on the producer side (must not block)
        self._sync_wanted = threading.Event()
        self._sync_stop = False
        self._syncer: threading.Thread | None = None
        # disk full at any moment: room held back for the end of the file (disk_reserve.py)
        self.disk: DiskReserve | None = (
            DiskReserve(self.path.parent, reserve_bytes(chunk_size)) if disk_reserve else None
        )

    # ------------------------------------------------------------------ lifecycle
    def open(self) -> Recorder:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if self.disk is None:
            self._file = open(self.path, "xb", buffering=0)
        else:  # the reserve first: no file when there is no room for it
            reserve = self.disk.hold()
            self._file = cast(BinaryIO, ReservedFile(open(self.path, "xb", buffering=0), reserve))
        self._writer = ChunkedWriter(
            self._file, chunk_size=self.chunk_size, compression=self.compression
        )
        from plantfuse_station import __version__

        self._writer.start(profile=PROFILE, library=f"plantfuse-station {__version__}")
        self._thread = threading.Thread(
            target=self._run, name=f"recorder-{self.path.stem}", daemon=True
        )
        if self.fsync:
            self._syncer = threading.Thread(
                target=self._sync_loop, name=f"recorder-sync-{self.path.stem}", daemon=True
            )
            self._syncer.start()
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
        if self.disk is not None and self.disk.full.is_set() and item[0] in BULK_KINDS:
            raise DiskFull(f"disk full: {self.path.parent} has no room left for {item[1]}")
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
                        raise RecorderError(
                            f"{self.path}: writer stopped: {self._error!r}"
                        ) from self._error
            self.stats.stall_s += time.perf_counter() - t0
        self.stats.max_queue = max(self.stats.max_queue, self._queue.qsize())
        if self.tap is not None:
            try:
                self.tap(item)
            except Exception:  # noqa: BLE001 - a live viewer never breaks a recording
                log.exception("recorder tap failed")

    def image(
        self,
        topic: str,
        array: np.ndarray,
        encoding: str,
        timestamp_ns: int,
        log_time_ns: int,
        frame_id: str,
        sequence: int = 0,
    ) -> None:
        """Queue an array as a foxglove.RawImage (the array must not be modified afterwards)."""
        self._put(("image", topic, array, encoding, timestamp_ns, log_time_ns, frame_id, sequence))

    def snapshot(
        self,
        topic: str,
        cube: np.ndarray,
        timestamp_ns: int,
        log_time_ns: int,
        frame_id: str = "snapshot_camera",
        sequence: int = 0,
    ) -> None:
        self._put(("snapshot", topic, cube, timestamp_ns, log_time_ns, frame_id, sequence))

    def proto(
        self,
        topic: str,
        message: Any,
        log_time_ns: int,
        publish_time_ns: int | None = None,
        sequence: int = 0,
    ) -> None:
        self._put(("proto", topic, message, log_time_ns, publish_time_ns, sequence))

    def json(
        self,
        topic: str,
        obj: Any,
        log_time_ns: int,
        publish_time_ns: int | None = None,
        sequence: int = 0,
    ) -> None:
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
                self._schemas[schema_key] = self._writer.register_schema(
                    proto_cls.DESCRIPTOR.full_name,
                    "protobuf",
                    build_file_descriptor_set(proto_cls).SerializeToString(),
                )
            else:
                name, schema = schemas.json_schema_for(topic)
                self._schemas[schema_key] = self._writer.register_schema(name, "jsonschema", schema)
        encoding = "protobuf" if proto_cls is not None else "json"
        ch = self._writer.register_channel(topic, encoding, self._schemas[schema_key])
        self._channels[topic] = ch
        return ch

    def _write_proto(
        self, topic: str, msg: Any, log_time: int, publish_time: int | None, seq: int
    ) -> None:
        assert self._writer is not None
        cls = type(msg)
        ch = self._channel(topic, cls.DESCRIPTOR.full_name, cls)
        data = msg.SerializeToString()
        pub = log_time if publish_time is None else publish_time
        self._writer.add_message(ch, log_time, data, pub, seq)
        self.stats.messages += 1
        self.stats.bytes += len(data)

    def _write_image(
        self,
        topic: str,
        parts: tuple[bytes, memoryview],
        log_time: int,
        publish_time: int,
        seq: int,
    ) -> None:
        assert self._writer is not None
        ch = self._channel(topic, schemas.RawImage.DESCRIPTOR.full_name, schemas.RawImage)
        self._writer.add_message(ch, log_time, parts, publish_time, seq)
        self.stats.messages += 1
        self.stats.bytes += len(parts[0]) + parts[1].nbytes

    def _handle(self, item: tuple) -> None:
        assert self._writer is not None
        kind = item[0]
        if self.disk is not None and self.disk.full.is_set() and kind in BULK_KINDS:
            self.disk.drop(item[1])  # queued before the disk filled: counted, not written
            return
        if kind == "image":
            _, topic, array, encoding, ts, log_time, frame_id, seq = item
            self._write_image(
                topic, schemas.raw_image_parts(array, encoding, ts, frame_id), log_time, ts, seq
            )
        elif kind == "snapshot":
            _, topic, cube, ts, log_time, frame_id, seq = item
            self._write_image(
                topic, schemas.snapshot_image_parts(cube, ts, frame_id), log_time, ts, seq
            )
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
        self._sync_wanted.set()
        self.stats.flushes += 1

    def _sync_loop(self) -> None:
        """fsync the file each time a flush asks for it, until the writer is done."""
        assert self._file is not None
        fd = self._file.fileno()
        while True:
            self._sync_wanted.wait()
            self._sync_wanted.clear()
            if self._sync_stop:
                return
            t0 = time.perf_counter()
            try:
                os.fsync(fd)
            except OSError as e:  # reported by the writer's own fsync at close
                log.warning("recorder %s: fsync failed: %r", self.path, e)
                return
            self.stats.syncs += 1
            self.stats.sync_s += time.perf_counter() - t0

    def _stop_syncer(self) -> None:
        if self._syncer is not None:
            self._sync_stop = True
            self._sync_wanted.set()
            self._syncer.join()
            self._syncer = None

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
            self._stop_syncer()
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
            self._stop_syncer()
            try:
                self._file.close()
            except Exception:  # noqa: BLE001
                pass
            if self.disk is not None:
                self.disk.close()
