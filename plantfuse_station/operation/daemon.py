"""The station daemon: schedule, manual requests, one capture at a time, processing behind.

One :class:`Daemon` owns one station. Captures come from the schedule
(:mod:`plantfuse_station.operation.scheduler`) and from manual requests on the control socket
(``plantfuse capture`` while the daemon runs); both go through one job queue (manual first)
served by a single worker holding the hardware lock, so nothing ever fights for the hardware.
Processing of a finished capture runs in worker processes while the next capture acquires.

Control socket: a Unix socket, mode 0600, in the per-user runtime directory
(:mod:`plantfuse_station.operation.control`); newline-delimited JSON, one request line
(:data:`plantfuse_station.messages.ControlRequest`: ``status``, ``capture``, ``cancel``,
``queue``, ``stop``), parsed once into its model and dispatched on its type; one reply line (the
command's reply model, or an :class:`~plantfuse_station.messages.ErrorReply` naming the field and
value of a bad request: the daemon goes on). A ``capture`` is answered when it and its processing
are done. No network listener.

Status: a JSON file (atomically replaced), a :class:`~plantfuse_station.messages.DaemonStatus`:
the state, the current capture, the last captures, the next slots and missed/skipped slots;
``plantfuse status`` reads it (or asks the socket). SIGTERM/SIGINT: the running capture is
aborted safely (stage stopped, lamps off, file closed with outcome ``aborted``), the socket
removed, the status written.
"""

from __future__ import annotations

import asyncio
import collections
import itertools
import logging
import os
import signal
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from drivers.aio import wait_for
from drivers.clock import now_ns, time_is_simulated

from plantfuse_station import messages as msg
from plantfuse_station.operation import control
from plantfuse_station.acquisition.capture import CaptureResult, run_capture
from plantfuse_station.acquisition.capture import apply_processing_result as _apply
from plantfuse_station.config import StationConfig
from plantfuse_station.operation.observer import DaemonObserver, ObserverError, RecordTap, notify
from plantfuse_station.recordings.processing_queue import ProcessingQueue
from plantfuse_station.operation.scheduler import Schedule, SlotPlanner
from plantfuse_station.operation.scheduler import iso_utc as _iso
from plantfuse_station.acquisition.sequence import CaptureOutcome
from plantfuse_station.acquisition.station import Station, StationConnectError, build_station
from plantfuse_station.acquisition.station_lock import station_lock

log = logging.getLogger(__name__)


def _progress_streamer(writer: asyncio.StreamWriter):
    """A progress callback that sends :class:`~plantfuse_station.messages.ProgressLine` lines to
    the client ahead of its reply; a client that went away is ignored (the capture goes on)."""

    def send(phase: str, fraction: float, detail: str = "") -> None:
        if writer.is_closing():
            return
        try:
            writer.write(msg.ProgressLine(progress=(phase, float(fraction), str(detail))).to_line())
        except (ConnectionError, RuntimeError):
            pass

    return send


def _user() -> str:
    import getpass

    try:
        return getpass.getuser()
    except Exception:  # noqa: BLE001
        return str(os.getuid())


PRIORITY_MANUAL, PRIORITY_RETRY, PRIORITY_SCHEDULE = 0, 1, 2
DISK_RECHECK_S = 30.0  # while paused on a full disk, free space is looked at this often
CONNECT_FIRST_RETRY_S, CONNECT_MAX_RETRY_S = 1.0, 60.0  # back-off while devices are missing
REQUEST_LIMIT = 1 << 20  # bytes of one control request line


@dataclass
class Job:
    plant_id: str
    source: str  # manual | schedule | retry
    due_ns: int
    out_dir: Path
    process: bool = True
    entry: str = ""
    attempt: int = 0
    reply: asyncio.Future[msg.Message] | None = None
    enqueued_ns: int = 0
    position: str | None = None  # positioner position to capture at (devices.positions)
    progress: Any = None  # (phase, fraction, detail) callback: streams to the requesting client

    def describe(self) -> msg.JobInfo:
        return msg.JobInfo(
            plant_id=self.plant_id,
            source=self.source,
            entry=self.entry,
            attempt=self.attempt,
            due_utc=_iso(self.due_ns),
            due_ns=self.due_ns,
            position=self.position or "",
        )

    def answer(self, reply: msg.Message) -> None:
        """Answer the client that asked for this job (once; later answers are dropped)."""
        if self.reply is not None and not self.reply.done():
            self.reply.set_result(reply)


# counts since the start (scheduled: captures of schedule slots and their retries, what
# --max-captures counts)
DaemonStats = msg.DaemonStats


class Daemon:
    def __init__(
        self,
        cfg: StationConfig,
        schedule: Schedule | None = None,
        *,
        out_dir: Path | None = None,
        socket: Path | None = None,
        status: Path | None = None,
        max_captures: int | None = None,
        until_ns: int | None = None,
        process: bool = True,
        station: Station | None = None,
        observers: list[DaemonObserver] | None = None,
    ) -> None:
        self.cfg = cfg
        self.schedule = schedule
        if schedule is not None:
            from plantfuse_station.operation.scheduler import check_positions

            check_positions(schedule, cfg.devices)  # ConfigError naming each unknown position
        self.out_dir = control.output_dir(cfg, out_dir)
        self.socket_path = control.socket_path(cfg, socket)
        self.status_path = Path(status) if status else control.status_path(cfg, self.out_dir)
        self.max_captures = max_captures
        self.until_ns = until_ns
        self.process = process
        self.station = station
        self.stats = DaemonStats()
        self.state = "starting"
        self.current: Job | None = None
        self.history: collections.deque[msg.CaptureRecord] = collections.deque(maxlen=50)
        self.skipped: collections.deque[msg.SkippedSlot] = collections.deque(maxlen=100)
        self.stop_reason = ""
        self._jobs: asyncio.PriorityQueue[tuple[int, int, Job]] | None = None
        self._seq = itertools.count()
        self._stop: asyncio.Event | None = None
        self._capture_task: asyncio.Task | None = None
        self._cancel_requested = False
        self.device_problems: dict[str, str] = {}
        self._background: set[asyncio.Task] = set()
        self._planner: SlotPlanner | None = None
        self._server: asyncio.AbstractServer | None = None
        self.lock = asyncio.Lock()
        self.queue = ProcessingQueue(cfg.processing.workers)
        self.started_ns = 0
        self.observers: list[DaemonObserver] = list(
            observers or []
        )  # web page, live stream, alerts
        self.paused = ""  # why the schedule is paused (a full disk), or ""

    # ------------------------------------------------------------------ status
    def status(self) -> msg.DaemonStatus:
        state = "paused" if self.paused and self.state == "idle" else self.state
        t = now_ns()
        return msg.DaemonStatus(
            station_id=self.cfg.station_id,
            pid=os.getpid(),
            state=state,
            updated_ns=t,
            updated_utc=_iso(t),
            started_utc=_iso(self.started_ns),
            socket=str(self.socket_path),
            output_dir=str(self.out_dir),
            current=self.current.describe() if self.current else None,
            queued=self._jobs.qsize() if self._jobs else 0,
            processing_pending=self.queue.pending,
            last=[r.model_copy(deep=True) for r in list(self.history)[-10:]],
            next=self._upcoming(5),
            skipped=list(self.skipped)[-20:],
            stats=self.stats.model_copy(),
            schedule_last_seen_ns=self._planner.last_seen_ns if self._planner else None,
            schedule=self.schedule.source_path if self.schedule else None,
            stop_reason=self.stop_reason,
            config_path=self.cfg.source_path or "",
            config_digest=control.config_digest(self.cfg),
            user=_user(),
            stopped_utc=_iso(t) if self.state == "stopped" else None,
            simulated_time=self._simulated_time(),
            devices_waiting=dict(self.device_problems),
            clock="simulated" if self._simulated_time() else "wall",
            paused=self.paused or None,
        )

    def _upcoming(self, n: int) -> list[msg.SlotInfo]:
        if self._planner is None:
            return []
        return [msg.SlotInfo.model_validate(s) for s in self._planner.upcoming(now_ns(), n)]

    def _simulated_time(self) -> bool:
        return time_is_simulated()

    def _write_status(self) -> None:
        st = self.status()
        wire = st.to_wire()
        try:
            control.write_json_atomic(self.status_path, wire)
        except OSError as e:
            log.error("cannot write status %s: %s", self.status_path, e)
        try:
            control.write_json_atomic(
                control.runtime_status_path(self.cfg),
                {**wire, "status_file": str(self.status_path)},
            )
        except OSError as e:
            log.warning("cannot write the runtime status copy: %s", e)
        notify(self.observers, "on_status", wire)

    def _previous_last_seen(self) -> int | None:
        try:
            d = msg.DaemonStatus.model_validate_json(self.status_path.read_text())
        except (OSError, ValueError):
            return None
        if self.schedule is not None and d.schedule == self.schedule.source_path:
            return d.schedule_last_seen_ns or None
        return None

    # ------------------------------------------------------------------ jobs
    def submit(self, job: Job, priority: int) -> None:
        assert self._jobs is not None
        job.enqueued_ns = now_ns()
        self._jobs.put_nowait((priority, next(self._seq), job))
        self._write_status()

    def _busy(self) -> bool:
        return self.current is not None or (self._jobs is not None and not self._jobs.empty())

    def _skip(self, job: Job, reason: str) -> None:
        self.stats.skipped += 1
        rec = msg.SkippedSlot(**job.describe().model_dump(), reason=reason, at_utc=_iso(now_ns()))
        self.skipped.append(rec)
        log.warning("slot %s for %s skipped: %s", job.entry, job.plant_id, reason)
        job.answer(msg.ErrorReply(error=reason))

    async def _worker(self) -> None:
        """One job at a time, manual first, until stopped."""
        # run() builds the station before it starts this loop
        assert self._jobs is not None and self._stop is not None and self.station is not None
        while not self._stop.is_set():
            job = await self._next_job()
            if job is None:
                break
            if self._waited_too_long(job):
                continue
            await self._run_job(job)

    async def _next_job(self) -> Job | None:
        """The next job, or None once stopping (a job taken meanwhile goes back, answered in run())."""
        assert self._jobs is not None and self._stop is not None
        get = asyncio.ensure_future(self._jobs.get())
        stopping = asyncio.ensure_future(self._stop.wait())
        await asyncio.wait({get, stopping}, return_when=asyncio.FIRST_COMPLETED)
        stopping.cancel()
        if not get.done():
            get.cancel()
            await asyncio.gather(get, return_exceptions=True)
        if get.cancelled():
            return None
        _, _, job = get.result()
        if self._stop.is_set():  # stopping: no new capture
            self._jobs.put_nowait((PRIORITY_MANUAL, next(self._seq), job))
            return None
        return job

    def _waited_too_long(self, job: Job) -> bool:
        """A scheduled slot that waited longer than ``max_wait_s`` for the hardware is skipped;
        so is every scheduled or retried one while the schedule is paused (a full disk)."""
        if self.paused and job.source != "manual":
            self._skip(job, f"schedule paused: {self.paused}")
            return True
        if job.source != "schedule" or self.schedule is None:
            return False
        waited = (now_ns() - job.due_ns) / 1e9
        if waited <= self.schedule.max_wait_s:
            return False
        self._skip(
            job,
            f"waited {waited:.0f} s for the hardware (max_wait_s {self.schedule.max_wait_s:.0f})",
        )
        return True

    async def _run_job(self, job: Job) -> None:
        """Capture ``job``, record it, queue its processing and its retry; a cancelled capture
        (``plantfuse cancel``) is answered and the daemon goes on, a stop re-raises."""
        assert self.station is not None
        self.current = job
        self.state = "capturing"
        self._write_status()
        holder: dict[str, Any] = {}
        self._capture_task = asyncio.ensure_future(
            run_capture(
                self.station,
                job.plant_id,
                job.out_dir,
                process=job.process and self.process,
                queue=self.queue,
                hardware_lock=self.lock,
                wait_processing=False,
                started=lambda s: holder.update(seq=s),
                position=job.position,
                progress=self._progress_cb(job),
            )
        )
        try:
            result, proc_fut = await self._capture_task
        except asyncio.CancelledError:
            self._answer_aborted(job, holder.get("seq"))
            if not self._cancel_requested or (self._stop is not None and self._stop.is_set()):
                raise
            self._cancel_requested = False
            # plantfuse cancel: the capture ended safely (the sequence made the station safe)
            asyncio.current_task().uncancel()  # type: ignore[union-attr]
            return
        finally:
            self._capture_task = None
            self.current = None
            self.state = "idle"
        self._after_capture(job, result, proc_fut)

    def _answer_aborted(self, job: Job, seq: Any) -> None:
        """Record an aborted capture and answer its client (who prints the outcome)."""
        if seq is not None:
            aborted = CaptureResult(seq.mcap_path, seq.outcome)
            self._record(job, aborted)
            job.answer(_capture_reply(aborted))
        job.answer(msg.ErrorReply(error=f"capture aborted: {self.stop_reason or 'cancelled'}"))

    def _after_capture(
        self, job: Job, result: CaptureResult, proc_fut: asyncio.Future | None
    ) -> None:
        rec = self._record(job, result)
        if result.outcome.disk_full and not self.paused:
            self._pause_for_disk(result.outcome.reason)
        self._maybe_retry(job, result.outcome)
        if proc_fut is not None:
            self._spawn(self._await_processing(job, result, rec, proc_fut))
        else:
            job.answer(_capture_reply(result))
        if job.source != "manual":
            self.stats.scheduled += 1
        self._write_status()
        if self.max_captures is not None and self.stats.scheduled >= self.max_captures:
            self._request_stop(
                f"max captures ({self.max_captures} scheduled) reached", graceful=True
            )

    def _pause_for_disk(self, reason: str) -> None:
        """The disk filled: scheduled captures are skipped (said in status) until
        :meth:`_resume_when_room` sees room for a capture again."""
        self.paused = f"disk full in {self.out_dir} (resumes when a capture fits again)"
        log.error("schedule paused: %s; %s", self.paused, reason)
        self._spawn(self._resume_when_room())

    def _disk_problem(self) -> str:
        """'' once a capture fits again (the preflight's disk check: the capture, its processing,
        the recording's reserve, ``storage.min_free_mb``)."""
        from plantfuse_station.acquisition.preflight import check_disk

        try:
            return check_disk(self.cfg, self.out_dir, process=self.process)
        except OSError as e:
            return str(e)

    async def _resume_when_room(self) -> None:
        while self.paused:
            await asyncio.sleep(DISK_RECHECK_S)
            problem = self._disk_problem()
            if not problem:
                log.warning("disk has room again in %s: schedule resumed", self.out_dir)
                self.paused = ""
                self._write_status()

    def _record(self, job: Job, result: CaptureResult) -> msg.CaptureRecord:
        o: CaptureOutcome = result.outcome
        self.stats.captures += 1
        if o.outcome in ("completed", "incomplete", "failed", "refused", "aborted"):
            setattr(self.stats, o.outcome, getattr(self.stats, o.outcome) + 1)
        rec = msg.CaptureRecord(
            **job.describe().model_dump(),
            capture_id=o.capture_id,
            outcome=o.outcome,
            reason=o.reason,
            started_utc=_iso(o.started_ns) if o.started_ns else None,
            ended_utc=_iso(o.ended_ns) if o.ended_ns else None,
            mcap=str(result.mcap_path) if result.mcap_path else None,
            lines_recorded=o.lines_recorded,
            lines_lost=o.lines_lost,
            views_recorded=o.views_recorded,
            safe_errors=list(o.safe_errors),
            processing="queued" if job.process and self.process and result.mcap_path else "none",
        )
        self.history.append(rec)
        notify(self.observers, "on_capture_done", rec.to_wire())
        log.info(
            "capture %s (%s %s): %s %s", o.capture_id, job.source, job.plant_id, o.outcome, o.reason
        )
        return rec

    def _maybe_retry(self, job: Job, outcome: CaptureOutcome) -> None:
        if (
            outcome.outcome not in ("failed", "refused", "incomplete")
            or job.source == "manual"
            or self.schedule is None
        ):
            return
        policy = self.schedule.retry
        if job.attempt >= policy.attempts:
            log.error(
                "capture of %s (%s) failed after %d retries; giving up on this slot",
                job.plant_id,
                job.entry,
                job.attempt,
            )
            return
        delay = policy.delay_s(job.attempt + 1)
        self.stats.retries += 1
        retry = Job(
            job.plant_id,
            "retry",
            now_ns() + int(delay * 1e9),
            job.out_dir,
            job.process,
            job.entry,
            job.attempt + 1,
            position=job.position,
        )
        log.warning(
            "retrying %s (%s) in %.0f s (retry %d of %d)",
            job.plant_id,
            job.entry,
            delay,
            retry.attempt,
            policy.attempts,
        )

        async def later() -> None:
            await asyncio.sleep(delay)
            self.submit(retry, PRIORITY_RETRY)

        self._spawn(later())

    async def _await_processing(
        self, job: Job, result: CaptureResult, rec: msg.CaptureRecord, fut: asyncio.Future
    ) -> None:
        try:
            proc = await fut
            _apply(result, proc)
            rec.processing = "ok" if proc.ok else "errors"
            rec.processing_errors = dict(proc.errors)
            rec.processing_warnings = {k: list(v) for k, v in proc.warnings.items()}
            rec.products_dir = str(proc.products_dir)
        except Exception as e:  # noqa: BLE001
            rec.processing = f"failed: {e!r}"
        notify(self.observers, "on_processing_done", rec.to_wire())
        job.answer(_capture_reply(result))
        self._write_status()

    def _progress_cb(self, job: Job):
        """The capture's progress to the requesting client (if it streams) and the observers."""
        if not self.observers:
            return job.progress
        client = job.progress

        def cb(phase: str, fraction: float, detail: str = "") -> None:
            if client is not None:
                client(phase, fraction, detail)
            notify(self.observers, "on_progress", job.plant_id, phase, fraction, detail)

        return cb

    def _spawn(self, coro) -> asyncio.Task:
        t = asyncio.ensure_future(coro)
        self._background.add(t)
        t.add_done_callback(self._background.discard)
        return t

    # ------------------------------------------------------------------ schedule
    async def _scheduler(self) -> None:
        assert self.schedule is not None and self._planner is not None
        while True:
            due_ns, _ = self._planner.next_due()
            await asyncio.sleep(max(0.0, (due_ns - now_ns()) / 1e9))
            n_missed = len(self._planner.missed)
            slots = self._planner.due(now_ns())
            for m in self._planner.missed[n_missed:]:
                self.stats.missed += 1
                self.skipped.append(msg.SkippedSlot.model_validate(m))
            for slot in slots:
                busy = self._busy()  # the plants of one slot belong together
                for plant, position in slot.targets:
                    job = Job(
                        plant,
                        "schedule",
                        slot.due_ns,
                        self.out_dir,
                        True,
                        slot.entry,
                        position=position,
                    )
                    if busy and self.schedule.overlap == "skip":
                        self._skip(job, "a capture was running (overlap: skip)")
                        continue
                    self.submit(job, PRIORITY_SCHEDULE)
            self._write_status()

    # ------------------------------------------------------------------ socket
    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        """One request line, parsed once into its model; one reply line. A bad request gets an
        :class:`~plantfuse_station.messages.ErrorReply` naming the field and value, and the
        daemon goes on."""
        try:
            try:
                line = await reader.readline()
            except ValueError:  # no newline within the limit
                reply: msg.Message = msg.ErrorReply(
                    error=f"bad request: a request line is at most {REQUEST_LIMIT} bytes",
                    code="bad_request",
                )
            else:
                if not line:
                    return
                try:
                    reply = await self.handle_request(msg.parse_request(line), writer)
                except msg.BadRequest as e:
                    reply = msg.ErrorReply(error=f"bad request: {e}", code="bad_request")
            writer.write(reply.to_line())
            await writer.drain()
        except (ConnectionError, asyncio.IncompleteReadError):
            pass
        finally:
            writer.close()

    async def _dispatch(
        self, req: dict[str, Any], writer: asyncio.StreamWriter | None = None
    ) -> dict[str, Any]:
        """A request given as its JSON object (tests, in-process callers): its reply's JSON
        object; :class:`~plantfuse_station.messages.BadRequest` for a bad request."""
        reply = await self.handle_request(msg.parse_request(req), writer)
        return reply.to_wire()

    async def handle_request(
        self,
        req: msg.StatusRequest
        | msg.StopRequest
        | msg.CancelRequest
        | msg.QueueRequest
        | msg.CaptureRequest,
        writer: asyncio.StreamWriter | None = None,
    ) -> msg.Message:
        """Answer one parsed control request, by its type. A handler's own failure is an
        :class:`~plantfuse_station.messages.ErrorReply` (logged), never the daemon's end."""
        try:
            match req:
                case msg.StatusRequest():
                    return msg.StatusReply(status=self.status())
                case msg.CaptureRequest():
                    return await self._cmd_capture(req, writer)
                case msg.CancelRequest():
                    return self._cmd_cancel(req)
                case msg.QueueRequest():
                    return self._cmd_queue()
                case msg.StopRequest():
                    self._request_stop(req.reason, graceful=True)
                    return msg.OkReply()
        except (ValueError, OSError) as e:
            return msg.ErrorReply(error=f"{req.cmd}: {e}")
        except Exception as e:  # noqa: BLE001 - a request never takes the daemon down
            log.exception("control request %s failed", req.cmd)
            return msg.ErrorReply(
                error=f"{req.cmd}: internal error {type(e).__name__}: {e}", code="internal"
            )
        raise AssertionError(
            f"no handler for {type(req).__name__}"
        )  # pragma: no cover - the union is closed

    def _cmd_cancel(self, req: msg.CancelRequest) -> msg.CancelReply:
        if self._capture_task is None or self.current is None:
            return msg.CancelReply(cancelled=None)
        job = self.current
        self._cancel_requested = True
        self._capture_task.cancel(req.reason)
        return msg.CancelReply(cancelled=job.describe())

    def _cmd_queue(self) -> msg.QueueReply:
        pending = sorted(list(self._jobs._queue)) if self._jobs is not None else []  # type: ignore[attr-defined]
        return msg.QueueReply(
            current=self.current.describe() if self.current else None,
            pending=[job.describe() for _, _, job in pending],
            next=self._upcoming(10),
        )

    def _config_mismatch(self, req: msg.CaptureRequest) -> msg.ErrorReply | None:
        """The refusal of a request that comes with another configuration of this station."""
        theirs = req.config_digest
        mine = control.config_digest(self.cfg)
        if theirs is None or theirs == mine:
            return None
        return msg.ErrorReply(
            code="config_mismatch",
            error=f"this daemon runs {self.cfg.source_path or '(no file)'}, the request comes with "
            f"{req.config_path or 'another file'}: a different configuration of station "
            f"{self.cfg.station_id} (digest {mine} here, {theirs} there); capture with "
            f"--config {self.cfg.source_path}, or stop the daemon first (plantfuse stop)",
        )

    def _not_accepting(self) -> msg.ErrorReply | None:
        """Why no capture can be queued now (stopping, devices missing), or None."""
        if self._stop is not None and self._stop.is_set():
            return msg.ErrorReply(error="daemon is stopping")
        if self.device_problems:
            return msg.ErrorReply(
                code="waiting_for_devices",
                error="waiting for devices: "
                + "; ".join(f"{n}: {why}" for n, why in sorted(self.device_problems.items())),
            )
        return None

    async def _cmd_capture(
        self, req: msg.CaptureRequest, writer: asyncio.StreamWriter | None
    ) -> msg.Message:
        """Queue a manual capture (first in the queue); the reply comes when it and its
        processing are done. ``stream``: progress lines go to the client meanwhile."""
        refusal = self._config_mismatch(req) or self._not_accepting()
        if refusal is not None:
            return refusal
        if req.out_dir and Path(req.out_dir).resolve() != self.out_dir.resolve():
            return msg.ErrorReply(
                code="out_mismatch",
                error=f"this daemon writes every capture to {self.out_dir} (its output root, where its page "
                f"and status look), not {req.out_dir}: capture without --out, or stop the daemon "
                f"and start it with --out {req.out_dir}",
            )
        fut: asyncio.Future[msg.Message] = asyncio.get_running_loop().create_future()
        progress = _progress_streamer(writer) if req.stream and writer is not None else None
        self.submit(
            Job(
                req.plant_id,
                "manual",
                now_ns(),
                self.out_dir,
                req.process,
                "manual",
                reply=fut,
                position=req.position,
                progress=progress,
            ),
            PRIORITY_MANUAL,
        )
        return await fut

    async def _serve(self) -> None:
        path = self.socket_path
        if control.daemon_listening(path):
            raise RuntimeError(f"another daemon already listens on {path}")
        if path.exists() or path.is_symlink():
            path.unlink()  # stale socket of a crashed daemon
        path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
        old = os.umask(0o177)  # the socket is created 0600: no window with wider permissions
        try:
            self._server = await asyncio.start_unix_server(
                self._handle, str(path), limit=REQUEST_LIMIT
            )
        finally:
            os.umask(old)
        os.chmod(path, 0o600)

    # ------------------------------------------------------------------ devices
    async def _connect_devices(self) -> bool:
        """Connect the station; while devices are missing, say ``waiting for devices`` (status
        and log, the reason per device) and retry with back-off. False if stopped meanwhile."""
        assert self._stop is not None and self.station is not None
        delay = CONNECT_FIRST_RETRY_S
        while True:
            try:
                await self.station.connect()
            except StationConnectError as e:
                self.state = "waiting for devices"
                self.device_problems = dict(e.problems)
                for name, why in e.problems.items():
                    log.warning(
                        "waiting for devices: %s: %s (retry in %.0f s)",
                        name,
                        why,
                        delay,
                        extra={"station": self.cfg.station_id},
                    )
                self._write_status()
                wait_s = delay
                if self.until_ns is not None:
                    wait_s = min(wait_s, max(0.0, (self.until_ns - now_ns()) / 1e9))
                try:
                    await wait_for(self._stop.wait(), wait_s)
                except TimeoutError:
                    pass
                if self.until_ns is not None and now_ns() >= self.until_ns:
                    self._request_stop("until reached (devices still missing)", graceful=True)
                if self._stop.is_set():
                    return False
                delay = min(delay * 2, CONNECT_MAX_RETRY_S)
                continue
            if self.device_problems:
                log.info("devices connected: %s", ", ".join(sorted(self.device_problems)))
            self.device_problems = {}
            return True

    # ------------------------------------------------------------------ run
    def _request_stop(self, reason: str, graceful: bool = False) -> None:
        if self._stop is None or self._stop.is_set():
            return
        self.stop_reason = reason
        log.info("daemon stopping: %s", reason)
        self._graceful = graceful
        if not graceful and self._capture_task is not None:
            self._capture_task.cancel(reason)
        self._stop.set()

    async def run(self) -> int:
        """Serve until SIGTERM, ``stop``, ``max_captures`` or ``until``; returns an exit code.
        The station is owned (:func:`station_lock`) from before its devices are opened until
        they are closed: a second daemon or capture raises :class:`StationBusy` at once."""
        with station_lock(self.cfg.station_id):
            return await self._run_owned()

    async def _run_owned(self) -> int:
        self._stop = asyncio.Event()
        self._graceful = False
        self._jobs = asyncio.PriorityQueue()
        self.started_ns = now_ns()
        self.station = self.station or build_station(self.cfg)
        if self.schedule is not None:
            prev = self._previous_last_seen()
            self._planner = SlotPlanner(
                self.schedule, prev if prev and prev < now_ns() else now_ns()
            )
        self._signal_handlers(install=True)
        tasks: list[asyncio.Task] = []
        started_observers: list[DaemonObserver] = []
        code = 0
        try:
            await self._serve()  # first: status answers while the devices are awaited
            if not await self._connect_devices():
                return code
            await self._start_observers(started_observers)
            self.state = "idle"
            self._write_status()
            log.info("daemon for %s listening on %s", self.cfg.station_id, self.socket_path)
            tasks = self._service_tasks()
            code = await self._until_stopped(tasks)
        finally:
            await self._shut_down(tasks, started_observers)
        return code

    def _signal_handlers(self, install: bool) -> None:
        """SIGTERM, SIGINT and SIGHUP (its terminal closed) stop the daemon safely."""
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP):
            try:
                if install:
                    loop.add_signal_handler(sig, self._request_stop, sig.name)
                else:
                    loop.remove_signal_handler(sig)
            except (NotImplementedError, RuntimeError, ValueError):
                pass

    async def _start_observers(self, started: list[DaemonObserver]) -> None:
        """The recorder tap and each observer (web page, Foxglove, alerts); ``started`` collects
        those that started, to be stopped in reverse."""
        assert self.station is not None  # built by run()
        tap = RecordTap(self.observers)
        self.station.record_tap = tap if tap else None  # read by the capture sequence's recorder
        for o in self.observers:
            try:
                await o.start(self)
            except Exception as e:  # noqa: BLE001 - one clear line for the operator (run.py)
                raise ObserverError(f"{type(o).__name__} did not start: {e}") from e
            started.append(o)

    def _service_tasks(self) -> list[asyncio.Task]:
        """The worker, the scheduler (with a schedule) and the ``until`` timer."""
        tasks = [asyncio.ensure_future(self._worker())]
        if self.schedule is not None:
            tasks.append(asyncio.ensure_future(self._scheduler()))
        if self.until_ns is not None:
            until_ns = self.until_ns

            async def until() -> None:
                await asyncio.sleep(max(0.0, (until_ns - now_ns()) / 1e9))
                self._request_stop("until reached", graceful=True)

            tasks.append(asyncio.ensure_future(until()))
        return tasks

    async def _until_stopped(self, tasks: list[asyncio.Task]) -> int:
        """Wait for a stop request or a task that ended; a failed task is exit code 1. A graceful
        stop lets the running capture finish (no new job is taken)."""
        code = 0
        assert self._stop is not None  # made by run()
        stop_wait = asyncio.ensure_future(self._stop.wait())
        done, _ = await asyncio.wait({stop_wait, *tasks}, return_when=asyncio.FIRST_COMPLETED)
        for t in done:
            if t is not stop_wait and not t.cancelled() and t.exception() is not None:
                log.error("daemon task failed: %r", t.exception())
                self.stop_reason = f"internal error: {t.exception()!r}"
                code = 1
        stop_wait.cancel()
        if self._graceful and self._capture_task is not None:
            await asyncio.gather(asyncio.shield(self._capture_task), return_exceptions=True)
        return code

    async def _shut_down(
        self, tasks: list[asyncio.Task], started_observers: list[DaemonObserver]
    ) -> None:
        """Tasks cancelled, queued requests answered, the socket removed, the hardware made safe
        and closed, then the observers stopped (they report the stop)."""
        self.state = "stopping"
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        if self._jobs is not None:
            while not self._jobs.empty():
                _, _, job = self._jobs.get_nowait()
                job.answer(msg.ErrorReply(error=f"daemon stopped: {self.stop_reason}"))
        if self._graceful and self._background:
            await asyncio.gather(*list(self._background), return_exceptions=True)
        for t in list(self._background):
            t.cancel()
        await asyncio.gather(*list(self._background), return_exceptions=True)
        if self._server is not None:
            self._server.close()
            try:
                self.socket_path.unlink()
            except OSError:
                pass
        assert self.station is not None  # built by run()
        errors = await self.station.make_safe()
        if errors:
            log.error("make_safe on stop: %s", errors)
        await self.station.close()
        await self.queue.aclose()
        self._signal_handlers(install=False)
        self.state = "stopped"
        self._write_status()
        for o in reversed(started_observers):
            try:
                await o.stop()
            except Exception:  # noqa: BLE001
                log.exception("observer %s failed to stop", type(o).__name__)


def _capture_reply(result: CaptureResult) -> msg.CaptureReply:
    """A capture's reply: its result as :class:`~plantfuse_station.messages.CaptureResultInfo`."""
    return msg.CaptureReply(result=msg.CaptureResultInfo.model_validate(result.to_dict()))
