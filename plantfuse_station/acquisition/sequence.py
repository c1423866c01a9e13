"""The capture sequence: preflight, lights, depth first, then the spectral acquisition.

Pushbroom (000_..., section 2.1): lamps on and warm-up (the stage runs to its start position
meanwhile); ``capture.depth_frames`` depth frames while the plant is still; then a fly scan
(:mod:`drivers.flyscan`, docs/flyscan.md): the stage runs over ``scan_start_mm`` ..
``scan_end_mm`` at ``scan_speed_mm_s`` (``capture.direction`` forward or reverse) with the line
camera free-running or triggered by the stage's position, and back; lamps off. The stage starts a run-up ``v^2 / (2 a)`` (plus 50 ms at
speed) before the scan start and is stopped a run-out after it, so the whole scan span is at cruise speed and every
recorded line was taken with the stage moving (strictly monotonic positions).

Every line is stamped with its device timestamp and with the stage position *measured* at
mid-exposure: the stage is polled at ``capture.position_poll_hz`` during the scan and the
positions are interpolated linearly in time to each line's mid-exposure (extrapolated from the
last two polls at the ends). Fusion uses these, not the nominal constant speed. Lines lost
(camera frame-counter gaps, and the camera's own dropped-line count) and lines delivered late
are counted and recorded in the outcome.

Snapshot (001_..., section 2.1): first ``capture.dark_frames`` spectral frames with the lamps off
(the capture's own dark; light in them fails the capture with :class:`LampsNotDark` before a
lamp is switched on), then lamps on and warm-up, then for each of ``capture.views`` holder
angles: rotate, settle, RGB-D frames (``depth_frames``, averaged on read-back), one spectral frame.

Any error, cancellation or SIGTERM: the line camera is stopped, every device made safe
(``Station.make_safe``: stage stopped, lamps off), the recording closed cleanly with the outcome
``failed``/``aborted`` and the reason. A capture refused by preflight writes no file.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import os
import shutil
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from drivers.base import DepthFrame, LineFrame
from drivers.clock import now_ns, time_is_simulated
from drivers.errors import DeviceFault
from drivers.flyscan import FlyStatus, LineCameraFlyer, ScanPlan, StageFlyer
from drivers.aio import wait_for

from plantfuse_station.recordings import schemas
from plantfuse_station.config import PushbroomPlan, SnapshotPlan, StationConfig
from plantfuse_station.acquisition.recorder import Recorder, capture_file_name, unique_path
from plantfuse_station.acquisition.station import Station
from plantfuse_station.acquisition.viewer_records import record_event, record_frame_tree

log = logging.getLogger(__name__)

SATURATED_LINE_FRACTION = 0.01  # a line with more samples than this at full scale counts as saturated
LATE_LINE_S = 0.25  # a line delivered later than this after its exposure ended counts as late
POSITION_TOLERANCE_MM = 0.5  # a positioner that stops farther from its target failed the move
WATCHDOG_SLACK_S = 30.0  # added to every phase's limit: longer than a device call's own timeout and its retries, so the typed device error comes first
RUNAWAY_MARGIN = 0.05  # a scan may record 5 % more lines than its run (run-up to run-out) plans
DARK_LINES = 10  # lines averaged for the lamps-off dark check
SNAPSHOT_DARK_PERCENTILE = 99.0  # the snapshot dark check judges this percentile of the dark frames' mean
SNAPSHOT_DARK_FULL_SCALE = 0.10  # its limit without a configured dark level: this fraction of full scale
BACKLASH_APPROACH_MM = 1.0  # the depth / scan-start position is approached from this far below it
LAMP_OFF_SETTLE_S = 0.3  # a halogen filament's glow after switching off (~0.1-0.3 s)


class LampsNotDark(DeviceFault):
    """The lamps read back off, but the camera sees light (docs/hardware.md, "Lamps")."""


Progress = Callable[[str, float, str], None]


class PreflightError(RuntimeError):
    """The station is not fit to capture; the message names the device, file or figure."""


class WatchdogAbort(RuntimeError):
    """A phase overran its planned duration by the plan's ``watchdog_factor``."""

    def __init__(self, phase: str, planned_s: float, limit_s: float) -> None:
        super().__init__(f"watchdog: phase {phase} ran over {limit_s:.1f} s (planned {planned_s:.1f} s)")
        self.phase = phase


class RunawayScan(DeviceFault):
    """The line stream went on past the lines the scan plans (a camera that does not stop)."""


@dataclass
class CaptureOutcome:
    """What happened to one capture; written into the MCAP as metadata ``outcome``."""

    capture_id: str
    plant_id: str
    family: str
    outcome: str = "running"  # completed | incomplete | failed | aborted | refused
    reason: str = ""
    started_ns: int = 0
    ended_ns: int = 0
    lines_expected: int = 0
    lines_recorded: int = 0
    lines_lost: int = 0
    lines_in_scan: int = 0  # lines whose measured position lies in [scan_start_mm, scan_end_mm]
    lines_saturated: int = 0  # lines with more than SATURATED_LINE_FRACTION of their samples at full scale
    lines_late: int = 0
    index_gap_lines: int = 0
    device_dropped_lines: int = 0
    undelivered_lines: int = 0  # exposed before the scan end, still undelivered when it had to stop
    views_expected: int = 0
    views_recorded: int = 0
    dark_frames: int = 0  # snapshot: spectral frames recorded with the lamps off (the capture's dark)
    depth_frames: int = 0
    depth_stage_position_mm: float | None = None
    calibration: str = ""  # path used, or ""
    calibration_problem: str = ""
    recorder: dict[str, Any] = field(default_factory=dict)
    safe_errors: list[str] = field(default_factory=list)
    device_retries: int = 0  # device calls that failed and were repeated (plantfuse_station.acquisition.retry)
    device_retries_recovered: int = 0  # of those, calls a later attempt completed
    fault_device: str = ""  # the device whose error ended the capture, if any
    warnings: list[str] = field(default_factory=list)
    position: str = ""  # the positioner position the capture was taken at ("" without one)
    position_mm: float | None = None  # its measured position there
    phase: str = ""  # the phase the capture was in when it ended other than completed
    signal: str = ""  # the signal that aborted it (SIGINT, SIGTERM, SIGHUP), if one did
    lines_max: int = 0  # the runaway guard: a scan stops with a fault beyond this many lines
    devices_unavailable: dict[str, str] = field(default_factory=dict)  # refused at connect: device -> reason

    @property
    def ok(self) -> bool:
        return self.outcome == "completed"

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> CaptureOutcome:
        known = {f for f in cls.__dataclass_fields__}
        return cls(**{k: v for k, v in d.items() if k in known})


@dataclass
class CalibrationCheck:
    path: Path | None
    data: dict[str, Any] | None
    problem: str = ""


def check_calibration(cfg: StationConfig) -> CalibrationCheck:
    """Load the station's calibration (``processing.calibration``) if it can be used.

    Pushbroom files go through :func:`calibration.model.load_calibration` (schema and station
    id checked). Other families: a JSON object whose ``station_id``, if present, must match;
    a snapshot station's registration camera model, if present, must parse.
    """
    path = cfg.resolve(cfg.processing.calibration)
    if path is None:
        return CalibrationCheck(None, None, "no calibration configured (processing.calibration)")
    if not path.exists():
        return CalibrationCheck(path, None, f"calibration file {path} does not exist")
    try:
        if cfg.family == "pushbroom":
            from calibration.model import load_calibration, station_optics

            load_calibration(path, cfg.station_id, **station_optics(cfg))
        data = json.loads(path.read_text())
        if not isinstance(data, dict):
            raise ValueError(f"{path}: expected a JSON object")
        if data.get("station_id", cfg.station_id) != cfg.station_id:
            raise ValueError(f"{path}: calibration is for station {data.get('station_id')!r}, "
                             f"not {cfg.station_id!r}")
        if cfg.family == "snapshot":
            from processing.registration.camera_model import camera_model_from_calibration

            try:
                camera_model_from_calibration(data)
            except ValueError as e:
                raise ValueError(f"{path}: {e}") from None
    except (ValueError, OSError) as e:
        return CalibrationCheck(path, None, str(e))
    return CalibrationCheck(path, data)


def calibration_age_warnings(cfg: StationConfig) -> list[str]:
    """A warning for each radiometric / spectral calibration of a pushbroom station older than
    ``calibration.max_age_days`` of its kind (spectral: smile, keystone, bad pixels; white: the
    flat field). A missing or unreadable file is not warned about here: the fusion stage says
    what it applied."""
    if cfg.family != "pushbroom":
        return []
    from calibration.provenance import age_days
    from plantfuse_station.geometry import spectral_calibration_path, white_reference_path

    out = []
    commands = {"spectral": "plantfuse calibrate spectral", "white": "plantfuse calibrate white"}
    for kind, path in (("spectral", spectral_calibration_path(cfg)), ("white", white_reference_path(cfg))):
        limit = cfg.calibration.max_age_days.get(kind)
        if limit is None or not path.exists():
            continue
        try:
            created = _created_utc(path)
        except (OSError, ValueError, KeyError) as e:
            out.append(f"{kind} calibration {path} cannot be read for its date: {e}")
            continue
        age = age_days(created)
        if age > limit:
            when = f"{age:.0f} days old (made {created})" if np.isfinite(age) else "undated"
            out.append(f"{kind} calibration {path} is {when}, older than calibration.max_age_days.{kind} "
                       f"({limit:g}); run `{commands[kind]} --config ...`")
    return out


def _created_utc(path: Path) -> str:
    if path.suffix == ".npz":
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(str(z["meta"]))
    else:
        meta = json.loads(path.read_text())
    if not isinstance(meta, dict):
        raise ValueError("not a JSON object")
    return str(meta.get("provenance", {}).get("created_utc") or meta.get("created_utc", ""))


def _line_cube_bytes(cfg: StationConfig, extra_lines: int = 0) -> int:
    """Bytes of a pushbroom cube of the expected lines plus 15 % (run-up/out) and ``extra_lines``."""
    lc = cfg.devices.line_camera
    assert lc is not None
    return (int(cfg.expected_lines() * 1.15) + extra_lines) * lc.pixels * lc.bands.count * 2


def estimate_capture_bytes(cfg: StationConfig) -> int:
    """Uncompressed size of one capture's data (the recorder may compress; assume it does not)."""
    d = cfg.devices
    di = d.depth.intrinsics.to_intrinsics()
    depth_frame = di.width * di.height * (4 + (4 if d.depth.kind.endswith("tof") else 3))
    if isinstance(cfg.capture, PushbroomPlan):
        return (_line_cube_bytes(cfg, extra_lines=64 + cfg.capture.dark_lines)  # 64: slack
                + cfg.capture.depth_frames * depth_frame)
    assert d.snapshot_camera is not None
    si = d.snapshot_camera.intrinsics.to_intrinsics()
    spectral = si.width * si.height * d.snapshot_camera.bands.count * 2
    view = spectral + cfg.capture.depth_frames * depth_frame
    return cfg.capture.views * view + cfg.capture.dark_frames * spectral


def estimate_processing_bytes(cfg: StationConfig) -> tuple[int, int]:
    """Disk the processing of one capture needs beyond the capture itself: (products beside the
    capture, scratch). Pushbroom: the replayed cube's scratch file (one cube, see
    :mod:`plantfuse_station.recordings.replay`) and, with the ``fusion`` stage, its ENVI export (another
    cube); the clouds and pictures are small next to a cube, 5 % covers them. Snapshot frames
    are small: the capture size again covers the products."""
    stages = list(cfg.processing.stages)
    if not stages:
        return 0, 0
    if isinstance(cfg.capture, PushbroomPlan):
        cube = _line_cube_bytes(cfg)
        products = (cube if "fusion" in stages else 0) + cube // 20
        return products, cube
    return estimate_capture_bytes(cfg), 0


def _free_bytes(path: Path) -> tuple[Path, int]:
    probe = path
    while not probe.exists():
        probe = probe.parent
    return probe, shutil.disk_usage(probe).free


def _same_disk(a: Path, b: Path) -> bool:
    return os.stat(a).st_dev == os.stat(b).st_dev


def check_disk(cfg: StationConfig, out_dir: Path) -> str:
    """'' if there is room for a full capture, its processing (products and scratch, see
    :func:`estimate_processing_bytes`) plus ``storage.min_free_mb``, else the refusal. The
    scratch is counted on its own disk when ``$PLANTFUSE_CACHE_DIR`` puts it elsewhere."""
    probe, free = _free_bytes(out_dir)
    capture = estimate_capture_bytes(cfg)
    products, scratch = estimate_processing_bytes(cfg)
    reserve = int(cfg.storage.min_free_mb * 1e6)
    env = os.environ.get("PLANTFUSE_CACHE_DIR")
    if env and scratch:
        sprobe, sfree = _free_bytes(Path(env))
        if not _same_disk(sprobe, probe):
            if sfree < scratch:
                return (f"not enough free disk in PLANTFUSE_CACHE_DIR={env}: {sfree / 1e6:.0f} MB free, processing "
                        f"needs {scratch / 1e6:.0f} MB of scratch")
            scratch = 0
    need = capture + products + scratch + reserve
    if free < need:
        return (f"not enough free disk in {out_dir}: {free / 1e6:.0f} MB free, a capture needs "
                f"{capture / 1e6:.0f} MB, its processing {(products + scratch) / 1e6:.0f} MB "
                f"(stages {', '.join(cfg.processing.stages)}), plus storage.min_free_mb "
                f"({cfg.storage.min_free_mb:.0f} MB)")
    return ""


def _interp_positions(t_ns: np.ndarray, poll_t: np.ndarray, poll_x: np.ndarray) -> np.ndarray:
    """Linear interpolation of polled positions at times ``t_ns``; linear extrapolation from
    the two nearest polls outside the polled span."""
    t = t_ns.astype(np.float64)
    pt = poll_t.astype(np.float64)
    if len(pt) == 1:
        return np.full(len(t), poll_x[0])
    x = np.interp(t, pt, poll_x)
    lo, hi = t < pt[0], t > pt[-1]
    if lo.any():
        slope = (poll_x[1] - poll_x[0]) / (pt[1] - pt[0])
        x[lo] = poll_x[0] + slope * (t[lo] - pt[0])
    if hi.any():
        slope = (poll_x[-1] - poll_x[-2]) / (pt[-1] - pt[-2])
        x[hi] = poll_x[-1] + slope * (t[hi] - pt[-1])
    return x


class _ScanRecord:
    """What a capture records of its fly scan: every line with its measured position (the
    polled stage positions interpolated to mid-exposure), and the line accounting (lost, late,
    saturated, runaway, undelivered) in the outcome."""

    def __init__(self, seq: CaptureSequence, scan: ScanPlan) -> None:
        lcfg = seq.cfg.devices.line_camera
        assert lcfg is not None and seq.rec is not None
        self.seq, self.scan, self.rec, self.o = seq, scan, seq.rec, seq.outcome
        self.frame_period = 1.0 / lcfg.frame_rate_hz
        self.lag_s = lcfg.buffer_lines * self.frame_period + 1.0
        self.cam_name = seq.station.line_camera.name if seq.station.line_camera is not None else "line camera"
        # the runaway guard: the lines of the whole run (run-up to run-out) and the delivery
        # lag, plus a margin; a stream that goes on beyond is a camera that did not stop
        self.lines_max = int(np.ceil((scan.run_s + self.lag_s) * lcfg.frame_rate_hz * (1.0 + RUNAWAY_MARGIN)))
        self.pending: list[tuple[LineFrame, int]] = []  # lines whose mid-exposure is after the last poll
        self.last_index: int | None = None
        self.last_mid_ns = -1
        self.end_ns: int | None = None  # when a measured position was first past the region
        self.caught_up = asyncio.Event()  # the line stream has reached that moment

    async def read(self, cam_fly: LineCameraFlyer) -> None:
        async for line in cam_fly.collect():
            self.line(line)

    def line(self, line: LineFrame) -> None:
        o = self.o
        t_rx = now_ns()
        self.rec.image(schemas.TOPIC_LINE, line.data, "mono16", line.timestamp_ns, t_rx, "line_camera", line.index)
        if self.last_index is not None and line.index > self.last_index + 1:
            o.index_gap_lines += line.index - self.last_index - 1
        self.last_index = line.index
        o.lines_recorded += 1
        if o.lines_recorded >= o.lines_max:
            raise RunawayScan(self.cam_name, f"runaway scan: {o.lines_recorded} lines recorded, the run "
                                             f"plans at most {o.lines_max}")
        if line.saturated_fraction > SATURATED_LINE_FRACTION:
            o.lines_saturated += 1
        if (t_rx - line.timestamp_ns) / 1e9 - line.exposure_ms / 1000.0 > LATE_LINE_S:
            o.lines_late += 1
        mid = line.timestamp_ns + int(line.exposure_ms * 5e5)
        self.pending.append((line, mid))
        self.last_mid_ns = mid
        if self.end_ns is not None and mid >= self.end_ns:
            self.caught_up.set()
        self.stamp(False)

    def stamp(self, final: bool) -> None:
        """Position and record the pending lines the polls bracket (all of them if ``final``)."""
        poll_t, poll_x = self.seq._poll_t, self.seq._poll_x
        if not self.pending or not poll_t:
            return
        ready = [p for p in self.pending if final or p[1] <= poll_t[-1]]
        if not ready:
            return
        t_mid = np.array([p[1] for p in ready], np.int64)
        xs = _interp_positions(t_mid, np.asarray(poll_t, np.int64), np.asarray(poll_x))
        for (line, tm), x in zip(ready, xs):
            line.stage_position_mm = float(x)
            if self.scan.in_region(float(x)):
                self.o.lines_in_scan += 1
            self.rec.json(schemas.TOPIC_LINE_META,
                          {"index": line.index, "timestamp_ns": line.timestamp_ns, "mid_exposure_ns": tm,
                           "stage_position_mm": float(x), "exposure_ms": line.exposure_ms,
                           "saturated_fraction": line.saturated_fraction}, now_ns(), line.timestamp_ns,
                          line.index)
        del self.pending[:len(ready)]

    async def until_past_region(self, end: FlyStatus, reading: asyncio.Task[None], stage_fly: StageFlyer) -> None:
        """Until the stage's ``complete`` is done; a device error of either side is raised."""
        finished, _ = await asyncio.wait({end.future, reading}, return_when=asyncio.FIRST_COMPLETED)
        for t in finished:
            t.result()
        if reading in finished:
            raise DeviceFault(self.cam_name, "line stream ended during the scan")
        self.end_ns = stage_fly.end_passed_ns
        if self.end_ns is not None and self.last_mid_ns >= self.end_ns:
            self.caught_up.set()

    async def catch_up(self, reading: asyncio.Task[None]) -> None:
        """Lines are delivered with some latency (device and driver buffers): the camera is
        completed only once the stream has reached the moment the stage passed the region."""
        o = self.o
        caught = asyncio.get_running_loop().create_task(self.caught_up.wait())
        await asyncio.wait({caught, reading}, timeout=self.lag_s, return_when=asyncio.FIRST_COMPLETED)
        caught.cancel()
        if reading.done():
            reading.result()  # a device error while catching up
            raise DeviceFault(self.cam_name, "line stream ended during the scan")
        if not self.caught_up.is_set():
            end = self.end_ns or 0
            missing = int((end - self.last_mid_ns) / 1e9 / self.frame_period) if self.last_mid_ns > 0 else 0
            o.undelivered_lines = max(missing, 0)
            o.warnings.append(f"line stream still behind the scan end {self.lag_s:.1f} s after it; "
                              f"~{o.undelivered_lines} lines exposed before the scan end were never delivered")

    async def close(self, stage_fly: StageFlyer, reading: asyncio.Task[None] | None) -> None:
        """End polling and reading, bounded: a task that ignored its cancellation must not keep
        the hardware running (the camera is stopped and the station made safe after this,
        whatever they do); then position the lines still pending."""
        tasks = {t for t in (stage_fly.polling, reading) if t is not None}
        for t in tasks:
            t.cancel()
        if tasks:
            _, stuck = await asyncio.wait(tasks, timeout=0.5)
            for t in stuck:
                log.error("capture %s: task %s did not end when cancelled", self.o.capture_id, t.get_name())
        self.stamp(True)

    def account(self, device_dropped: int, polls: int) -> None:
        o = self.o
        o.device_dropped_lines = device_dropped
        o.lines_lost = max(o.index_gap_lines, o.device_dropped_lines) + o.undelivered_lines
        self.seq._event("scan_done", lines_recorded=o.lines_recorded, lines_lost=o.lines_lost,
                        lines_late=o.lines_late, index_gap_lines=o.index_gap_lines,
                        device_dropped_lines=o.device_dropped_lines, polls=polls)
        if o.lines_lost:
            o.warnings.append(f"{o.lines_lost} lines lost during the scan")
        if o.lines_saturated:
            o.warnings.append(f"{self.cam_name}: {o.lines_saturated} of {o.lines_recorded} lines saturated "
                              f"(more than {SATURATED_LINE_FRACTION:.0%} of samples at full scale)")
            self.seq._event("saturation", device=self.cam_name, lines=o.lines_saturated)


class CaptureSequence:
    """One capture of one plant on ``station``; ``await run()`` returns the outcome.

    ``hardware_lock`` makes the sequence the only owner of the hardware while it runs (the
    daemon shares one lock between scheduled and manual captures).
    """

    def __init__(self, station: Station, plant_id: str, out_dir: Path, *,
                 hardware_lock: asyncio.Lock | None = None, progress: Progress | None = None,
                 compression: str | None = None, fsync: bool = True, position: str | None = None) -> None:
        self.station = station
        self.cfg: StationConfig = station.config
        self.plant_id = plant_id
        self.position = position or None
        self.out_dir = Path(out_dir)
        self.lock = hardware_lock or asyncio.Lock()
        self.progress_cb = progress
        self.compression = compression or self.cfg.storage.compression
        self.fsync = fsync
        self.mcap_path: Path | None = None
        self.outcome = CaptureOutcome("", plant_id, self.cfg.family)
        self.calibration = CalibrationCheck(None, None)
        self.rec: Recorder | None = None
        self._poll_t: list[int] = []
        self._poll_x: list[float] = []
        self._not_the_scene: dict[str, str] = {}  # device -> why its images are not of the scene (describe)
        self.phase = "start"

    # ------------------------------------------------------------------ helpers
    @contextlib.asynccontextmanager
    async def _phase(self, phase: str, planned_s: float):
        """Run a phase under the watchdog: longer than ``watchdog_factor`` x ``planned_s`` +
        ``WATCHDOG_SLACK_S`` raises :class:`WatchdogAbort` (the caller's cleanup makes safe)."""
        self.phase = phase
        limit = planned_s * self.cfg.capture.watchdog_factor + WATCHDOG_SLACK_S
        timer = asyncio.timeout(limit)
        try:
            async with timer:
                yield
        except TimeoutError:
            if timer.expired():
                raise WatchdogAbort(phase, planned_s, limit) from None
            raise

    def _move_s(self, distance_mm: float, speed_mm_s: float, accel_mm_s2: float) -> float:
        """Planned duration of a move: cruise plus acceleration and deceleration."""
        return abs(distance_mm) / speed_mm_s + speed_mm_s / accel_mm_s2

    def _progress(self, phase: str, fraction: float, detail: str = "") -> None:
        if self.progress_cb is not None:
            try:
                self.progress_cb(phase, fraction, detail)
            except Exception:  # noqa: BLE001 - a broken progress bar must not break a capture
                log.exception("progress callback failed")

    def _event(self, event: str, **fields: Any) -> None:
        t = now_ns()
        log.info("capture %s: %s %s", self.outcome.capture_id, event, fields or "",
                 extra={"station": self.cfg.station_id, "capture_id": self.outcome.capture_id, "phase": self.phase})
        if self.rec is not None and self.rec.is_open:
            record_event(self.rec, self.outcome.capture_id, {"event": event, "time_ns": t, **fields}, t)

    async def _lights(self, on: bool) -> None:
        for light in self.station.lights:
            await light.set_on(on, timeout=self._light_timeout(light.name))
            if self.rec is not None and self.rec.is_open:
                t = now_ns()
                self.rec.json(schemas.TOPIC_LIGHTS, {"name": light.name, "on": on}, t)

    def _light_timeout(self, name: str) -> float:
        for lc in self.cfg.devices.lights:
            if lc.name == name:
                return lc.timeout_s
        return 2.0

    # ------------------------------------------------------------------ preflight
    async def preflight(self) -> None:
        """Refuse a capture that cannot succeed: unhealthy device, no disk, or (when
        ``processing.require_calibration``) no usable calibration."""
        problems: list[str] = []
        for name, dev in self.station.devices().items():
            try:
                health = await wait_for(dev.health(), 5.0)
                if not health.ok:
                    await wait_for(dev.connect(), 10.0)  # one reconnect attempt
                    health = await wait_for(dev.health(), 5.0)
                if not health.ok:
                    problems.append(f"device {name} unhealthy: {health.detail or 'no detail'}")
            except Exception as e:  # noqa: BLE001
                problems.append(f"device {name}: {e}")
        if self.station.stage is not None:
            try:
                await self.station.stage.position()
            except Exception as e:  # noqa: BLE001
                problems.append(f"device {self.station.stage.name}: cannot read position: {e}")
        if self.position is not None and self.cfg.devices.position_problem(self.position):
            problems.append(self.cfg.devices.position_problem(self.position))
        disk = check_disk(self.cfg, self.out_dir)
        if disk:
            problems.append(disk)
        self.calibration = check_calibration(self.cfg)
        if self.calibration.problem:
            self.outcome.calibration_problem = self.calibration.problem
            if self.cfg.processing.require_calibration:
                problems.append(f"calibration required: {self.calibration.problem}")
            else:
                from plantfuse_station.stages.pipeline import stages_needing_calibration

                needing = stages_needing_calibration(list(self.cfg.processing.stages))
                if needing:
                    self.outcome.warnings.append(f"processing stages {needing} need a calibration and will fail: "
                                                 f"{self.calibration.problem}")
        else:
            self.outcome.calibration = str(self.calibration.path)
        self.outcome.warnings += calibration_age_warnings(self.cfg)
        if problems:
            raise PreflightError("; ".join(problems))

    async def _go_to_position(self) -> None:
        """Move the positioner to the capture's position (before lamps and depth: the plant must
        be in place for both) and record where it stopped."""
        positioner, pcfg = self.station.positioner, self.cfg.devices.positioner
        assert positioner is not None and pcfg is not None and self.position is not None
        target = self.cfg.devices.positions[self.position]
        self._progress("positioning", 0.01, f"to {self.position} ({target:.1f} mm)")
        self._event("positioning", position=self.position, target_mm=target)
        lo, hi = pcfg.travel_mm
        async with self._phase("positioning", self._move_s(hi - lo, pcfg.max_speed_mm_s, pcfg.accel_mm_s2)):
            await positioner.move_to(target, wait=True, timeout=self._move_timeout(hi - lo, pcfg.max_speed_mm_s))
            measured, _ = await positioner.position(timeout=pcfg.timeout_s)
        if abs(measured - target) > POSITION_TOLERANCE_MM:
            raise DeviceFault(positioner.name, f"stopped at {measured:.3f} mm, not at position {self.position!r} "
                                               f"({target:.3f} mm)")
        self.outcome.position, self.outcome.position_mm = self.position, float(measured)
        self._event("positioned", position=self.position, target_mm=target, measured_mm=float(measured))

    # ------------------------------------------------------------------ run
    async def run(self) -> CaptureOutcome:
        async with self.lock:
            return await self._run_locked()

    async def _run_locked(self) -> CaptureOutcome:
        o = self.outcome
        o.started_ns = now_ns()
        o.capture_id = Path(capture_file_name(self.cfg.station_id, self.plant_id, o.started_ns,
                                              simulated=time_is_simulated())).stem
        self.phase = "preflight"
        self._progress("preflight", 0.0)
        try:
            await self.preflight()
        except PreflightError as e:
            o.outcome, o.reason, o.ended_ns = "refused", str(e), now_ns()
            log.error("capture %s refused: %s", o.capture_id, e)
            return o
        except asyncio.CancelledError as e:  # nothing recorded yet, no device moved: no file
            self._aborted(e)
            o.ended_ns = now_ns()
            raise
        self.mcap_path = unique_path(self.out_dir / f"{o.capture_id}.mcap")
        o.capture_id = self.mcap_path.stem
        from plantfuse_station.logs import capture_log

        logs = contextlib.ExitStack()  # the capture's own log, beside its products (capture.log)
        logs.enter_context(capture_log(self.mcap_path.with_suffix("") / "capture.log"))
        st = self.cfg.storage
        self.rec = Recorder(self.mcap_path, compression=self.compression, flush_interval_s=st.flush_interval_s,
                            queue_messages=st.queue_messages, fsync=self.fsync).open()
        self.rec.tap = getattr(self.station, "record_tap", None)  # live observers (monitor.observer)
        try:
            await self._write_header()
            self._event("started", plant_id=self.plant_id, family=self.cfg.family, position=self.position or "")
            if self.station.world is not None:  # a simulated station: the plant is placed in front of it
                self.station.world.present_plant(self.plant_id)
            if self.position is not None:
                await self._go_to_position()
            if isinstance(self.cfg.capture, PushbroomPlan):
                await self._pushbroom(self.cfg.capture)
            else:
                await self._snapshot(self.cfg.capture)
            o.outcome, o.reason = self._judge()
        except asyncio.CancelledError as e:
            self._aborted(e)
            raise
        except WatchdogAbort as e:
            o.outcome, o.reason, o.phase = "aborted", str(e), e.phase
            log.error("capture %s: %s", o.capture_id, e)
            self._event_quiet("watchdog", phase=e.phase, message=str(e))
        except Exception as e:  # noqa: BLE001 - every failure ends in a safe station and a closed file
            o.outcome, o.reason, o.phase = "failed", f"{type(e).__name__}: {e}", self.phase
            o.fault_device = getattr(e, "device", "")
            log.error("capture %s failed in phase %s: %s", o.capture_id, self.phase, e, exc_info=True)
            self._event_quiet("fault", device=o.fault_device, error=type(e).__name__, message=str(e),
                              phase=self.phase)
        finally:
            try:
                # the hardware is made safe and the file closed even if cancelled again meanwhile
                await complete_despite_cancel(self._finish())
            finally:
                logs.close()
        return o

    def _aborted(self, e: asyncio.CancelledError) -> None:
        o = self.outcome
        why = str(e.args[0]) if e.args and e.args[0] else "cancelled"
        o.outcome, o.reason, o.phase = "aborted", why, self.phase
        if why.startswith("SIG"):
            o.signal = why.split()[0]
        log.info("capture %s aborted (%s) in phase %s", o.capture_id, why, self.phase)

    def _judge(self) -> tuple[str, str]:
        """``completed``, or ``incomplete`` with the counts when the data do not cover the plan:
        a pushbroom scan with more than 1 % (at least 2) of its expected lines missing from the
        scan span (a camera that stalled, lines lost in transport), a snapshot run short of views."""
        o = self.outcome
        if self.cfg.family == "pushbroom":
            missing = o.lines_expected - o.lines_in_scan
            if missing > max(1, 0.01 * o.lines_expected):
                cam = self.station.line_camera.name if self.station.line_camera is not None else "line_camera"
                return "incomplete", (f"{cam}: {o.lines_in_scan} of {o.lines_expected} expected lines cover the scan "
                                      f"({missing} missing; {o.lines_lost} lost in transport, "
                                      f"{o.lines_recorded} recorded in all)")
        elif o.views_recorded < o.views_expected:
            return "incomplete", f"{o.views_recorded} of {o.views_expected} views recorded"
        return "completed", ""

    def _event_quiet(self, event: str, **fields: Any) -> None:
        """``_event`` for the failure path: a failed recorder must not hide the first error."""
        try:
            self._event(event, **fields)
        except Exception as e:  # noqa: BLE001
            log.warning("capture %s: could not record event %s: %s", self.outcome.capture_id, event, e)

    def _record_retries(self) -> None:
        """Every device call the retry layer repeated during this capture, as events."""
        retry_log = getattr(self.station, "retry_log", None)
        if not retry_log:
            return
        loop = asyncio.get_running_loop()
        t0 = loop.time() - (now_ns() - self.outcome.started_ns) / 1e9
        mine = [ev for ev in retry_log if ev.time_s >= t0]
        o = self.outcome
        o.device_retries = sum(1 for ev in mine if ev.recovered is None)
        o.device_retries_recovered = sum(1 for ev in mine if ev.recovered is True)
        for ev in mine:
            t_ns = now_ns() - int((loop.time() - ev.time_s) * 1e9)
            self._event_quiet("device_retry", device=ev.device, call=ev.call, attempt=ev.attempt, error=ev.error,
                              recovered=ev.recovered, at_ns=t_ns)

    async def _finish(self) -> None:
        """Safe hardware, outcome recorded, file closed -- also when cancelled again meanwhile."""
        o = self.outcome
        cam = self.station.line_camera

        async def stop_camera() -> list[str]:
            if cam is None:
                return []
            try:
                await wait_for(cam.stop(), 5.0)
            except Exception as e:  # noqa: BLE001
                return [f"{cam.name}: stop failed: {e!r}"]
            return []

        # lamps off and stage stopped do not wait for the camera (nor the camera for them)
        cam_errors, safe_errors = await asyncio.gather(stop_camera(), self.station.make_safe())
        o.safe_errors += cam_errors + safe_errors
        for axis in (self.station.stage, self.station.rotation):  # the scanning stage, the snapshot holder
            if axis is None:
                continue
            try:  # stopped means at rest, not decelerating
                await axis.wait_idle(timeout=10.0, poll_s=0.01)
            except BaseException as e:  # noqa: BLE001
                o.safe_errors.append(f"{axis.name}: not idle after stop: {e!r}")
        self._record_retries()
        if o.safe_errors:
            self._event_quiet("safe_state", problems=o.safe_errors)
        recording_error = ""
        try:  # a failed recorder (disk full) must not stop the outcome from being returned
            for light in self.station.lights:
                if self.rec is not None and self.rec.is_open:
                    self.rec.json(schemas.TOPIC_LIGHTS, {"name": light.name, "on": False, "safe": True}, now_ns())
        except Exception as e:  # noqa: BLE001
            recording_error = str(e)
        o.ended_ns = now_ns()
        if self.rec is not None:
            o.recorder = asdict(self.rec.stats)
            try:
                if not recording_error:
                    self._event("outcome", outcome=o.outcome, reason=o.reason)
                    self.rec.metadata("outcome", {"json": json.dumps(o.to_dict()), "outcome": o.outcome,
                                                  "reason": o.reason})
            except Exception as e:  # noqa: BLE001
                recording_error = str(e)
            try:
                await self.rec.aclose()
            except Exception as e:  # noqa: BLE001
                recording_error = recording_error or str(e)
            if recording_error:
                o.outcome = "failed"
                o.reason = (o.reason + "; " if o.reason else "") + f"recording: {recording_error}"
        self._progress("done", 1.0, o.outcome)
        log.info("capture %s %s%s", o.capture_id, o.outcome, f": {o.reason}" if o.reason else "")

    async def _write_header(self) -> None:
        from plantfuse_station import __version__

        assert self.rec is not None
        o = self.outcome
        t = now_ns()
        cfg_json = self.cfg.model_dump_json(indent=2)
        record_frame_tree(self.rec, self.cfg, t)
        self.rec.metadata("capture", {"capture_id": o.capture_id, "station_id": self.cfg.station_id,
                                      "plant_id": self.plant_id, "family": self.cfg.family,
                                      "started_ns": o.started_ns, "position": self.position or "",
                                      "lines_expected": self.cfg.expected_lines() if self.cfg.family == "pushbroom" else 0,
                                      "views_expected": getattr(self.cfg.capture, "views", 0)})
        self.rec.metadata("software", {"plantfuse_station": __version__, "python": _python_version()})
        self.rec.metadata("station_config", {"json": cfg_json, "source_path": self.cfg.source_path or ""})
        self.rec.attachment("station_config.json", "application/json", cfg_json.encode(), t)
        if self.cfg.source_path and Path(self.cfg.source_path).exists():
            self.rec.attachment("station_config.yaml", "application/yaml", Path(self.cfg.source_path).read_bytes(), t)
        if self.calibration.data is not None:
            self.rec.attachment("calibration.json", "application/json",
                                json.dumps(self.calibration.data, indent=2).encode(), t)
            self.rec.metadata("calibration", {"path": str(self.calibration.path), "status": "ok"})
        else:
            self.rec.metadata("calibration", {"path": str(self.calibration.path or ""), "status": "missing",
                                              "problem": self.calibration.problem})
        try:
            devices = await self.station.describe()
        except Exception as e:  # noqa: BLE001
            devices = {"error": repr(e)}
        self.rec.metadata("devices", {"json": schemas.json_bytes(devices).decode()})
        for name, desc in devices.items():  # e.g. a camera emulation's test pattern
            if isinstance(desc, dict) and desc.get("not_the_scene"):
                o.warnings.append(f"{name}: {desc['not_the_scene']}")
                self._not_the_scene[name] = str(desc["not_the_scene"])

    # ------------------------------------------------------------------ depth
    async def _depth_frames(self, n: int, view: int, phase: str, base: float, span: float) -> list[DepthFrame]:
        assert self.rec is not None
        depth = self.station.depth
        frames = []
        for i in range(n):
            frame = await depth.capture()
            t = now_ns()
            if i == 0:
                self.rec.proto(schemas.TOPIC_DEPTH_CAL, schemas.camera_calibration(frame.intrinsics, frame.timestamp_ns,
                                                                                   "depth"), t, frame.timestamp_ns, view)
            self.rec.image(schemas.TOPIC_DEPTH, frame.depth_mm, "32FC1", frame.timestamp_ns, t, "depth", view)
            if frame.amplitude is not None:
                self.rec.image(schemas.TOPIC_AMPLITUDE, frame.amplitude, "32FC1", frame.timestamp_ns, t, "depth", view)
            if frame.color is not None:
                self.rec.image(schemas.TOPIC_COLOR, frame.color, "rgb8", frame.timestamp_ns, t, "depth", view)
            frames.append(frame)
            self.outcome.depth_frames += 1
            self._progress(phase, base + span * (i + 1) / n, f"depth {i + 1}/{n}")
        return frames

    # ------------------------------------------------------------------ pushbroom
    def _record_pose(self, x: float, t: int) -> None:
        assert self.rec is not None
        self._poll_t.append(t)
        self._poll_x.append(x)
        self.rec.proto(schemas.TOPIC_STAGE, schemas.stage_transform(x, t), now_ns(), t)

    async def _poll_stage(self) -> tuple[float, int]:
        assert self.station.stage is not None and self.rec is not None
        x, t = await self.station.stage.position(timeout=self._stage_timeout())
        self._record_pose(x, t)
        return x, t

    def _stage_timeout(self) -> float:
        s = self.cfg.devices.stage
        return s.timeout_s if s is not None else 5.0

    def _scan_plan(self, plan: PushbroomPlan, rest: float, far: float) -> ScanPlan:
        """The fly scan of ``plan`` between the run-up/run-out bounds ``rest`` (low end, where
        the depth frames are taken and the stage returns) and ``far``."""
        lcfg = self.cfg.devices.line_camera
        assert lcfg is not None
        run_from, run_to = (rest, far) if plan.direction == "forward" else (far, rest)
        return ScanPlan(plan.scan_start_mm, plan.scan_end_mm, plan.scan_speed_mm_s, run_from, run_to,
                        lcfg.frame_rate_hz, lcfg.integration_ms, direction=plan.direction,
                        trigger=lcfg.line_trigger, poll_hz=plan.position_poll_hz)

    async def _pushbroom(self, plan: PushbroomPlan) -> None:
        stage, cam = self.station.stage, self.station.line_camera
        assert stage is not None and cam is not None and self.rec is not None
        scfg = self.cfg.devices.stage
        lcfg = self.cfg.devices.line_camera
        assert scfg is not None and lcfg is not None
        o = self.outcome
        o.lines_expected = self.cfg.expected_lines()
        lo, hi = stage.travel_mm
        run = plan.scan_speed_mm_s ** 2 / (2 * scfg.accel_mm_s2) + plan.scan_speed_mm_s * 0.05
        pre = max(lo, plan.scan_start_mm - run)
        post = min(hi, plan.scan_end_mm + run)
        scan = self._scan_plan(plan, pre, post)
        warmup = max((lc.warmup_s for lc in self.cfg.devices.lights), default=0.0)
        move_s = self._move_s(post - lo, scfg.max_speed_mm_s, scfg.accel_mm_s2)
        if lcfg.dark_level_dn is not None:
            await self._check_dark(lcfg)
        # lamps warm up while the stage runs to its start position
        async with self._phase("warm-up", max(warmup, move_s)):
            self._progress("warm-up", 0.02, f"lamps on, {warmup:.1f} s")
            await self._lights(True)
            self._event("lights_on", warmup_s=warmup)
            t_warm = asyncio.get_running_loop().time() + warmup
            await self._approach_from_below(pre, lo, post)
            await asyncio.sleep(max(0.0, t_warm - asyncio.get_running_loop().time()))
            await cam.configure(lcfg.frame_rate_hz, lcfg.integration_ms)
        # depth first, while the plant is still (the stage must not move meanwhile)
        async with self._phase("depth", plan.depth_frames / self.cfg.devices.depth.frame_rate_hz):
            self._event("depth_start", frames=plan.depth_frames)
            x0, _ = await self._poll_stage()
            await self._depth_frames(plan.depth_frames, 0, "depth", 0.05, 0.1)
            x1, _ = await self._poll_stage()
            if abs(x1 - x0) > 0.05:
                raise DeviceFault(stage.name, f"stage moved during the depth frames ({x0:.3f} -> {x1:.3f} mm)")
            o.depth_stage_position_mm = float((x0 + x1) / 2)
            self._event("depth_done", stage_position_mm=o.depth_stage_position_mm, frames=plan.depth_frames)
            await self.rec.drain()  # the depth frames are on disk before the line stream starts
        # a reverse scan first runs to its far end (a travel move, within the same phase)
        scan_s = (scan.run_s + lcfg.buffer_lines / lcfg.frame_rate_hz + 1.0
                  + self._move_s(abs(scan.run_from_mm - pre), scfg.max_speed_mm_s, scfg.accel_mm_s2))
        async with self._phase("run-up", scan_s):  # renamed "scan" once the stage enters the region
            await self._scan(scan)
        back_speed = plan.return_speed_mm_s or scfg.max_speed_mm_s
        async with self._phase("return", self._move_s(post - pre, back_speed, scfg.accel_mm_s2)):
            self._event("return_start")
            self._progress("return", 0.95, "stage back")
            await stage.move_to(pre, speed_mm_s=back_speed, wait=True,
                                timeout=self._move_timeout(post - pre, back_speed))
            await self._lights(False)
        self._event("lights_off")
        if plan.dark_lines:
            async with self._phase("dark", LAMP_OFF_SETTLE_S + 3 * plan.dark_lines / lcfg.frame_rate_hz + 1.0):
                await self._dark_reference(lcfg, plan.dark_lines)
        self._event("done")

    async def _approach_from_below(self, pre: float, lo: float, post: float) -> None:
        """To the depth / scan-start position ``pre``, arriving in the + direction: a leadscrew's
        backlash then has its play taken up the way a forward scan takes it up, whatever the
        stage did before (the previous capture's return arrives from above), so the depth frame
        and the lines see the carriage offset from the motor position the same way."""
        stage, scfg = self.station.stage, self.cfg.devices.stage
        assert stage is not None and scfg is not None
        timeout = self._move_timeout(abs(post - lo), scfg.max_speed_mm_s)
        here, _ = await stage.position(timeout=self._stage_timeout())
        if here > pre - BACKLASH_APPROACH_MM / 2 and pre - BACKLASH_APPROACH_MM >= lo:
            await stage.move_to(pre - BACKLASH_APPROACH_MM, wait=True, timeout=timeout)
        await stage.move_to(pre, wait=True, timeout=timeout)

    async def _dark_reference(self, lcfg, n: int) -> None:
        """The capture's own dark reference (OpenHSI / Specim practice: a dark frame with every
        capture): ``n`` lines at the scan's rate and integration with no light on the sensor --
        the shutter closed where the camera has one (``line_camera.shutter``), else the lamps off
        (they are, after the scan) -- recorded on ``TOPIC_DARK_LINE``. The dark level depends on
        the integration time and the sensor temperature, so it is taken at the scan's settings,
        seconds after it. Lines at full scale (light on the sensor) are left out and said; a
        camera error here costs the dark reference, not the scan already recorded: processing
        then falls back to the reference model's dark level, with a warning."""
        cam = self.station.line_camera
        assert cam is not None and self.rec is not None
        o = self.outcome
        how = "shutter closed" if lcfg.shutter else "lamps off"
        self._progress("dark", 0.97, f"{n} dark lines, {how}")
        recorded = saturated = 0
        level: list[float] = []
        try:
            await cam.set_trigger("internal")
            await cam.configure(lcfg.frame_rate_hz, lcfg.integration_ms)
            if lcfg.shutter:
                await cam.set_shutter(True)
            await asyncio.sleep(LAMP_OFF_SETTLE_S)
            await cam.start()
            try:
                async for line in cam.lines(timeout=max(1.0, 20.0 / lcfg.frame_rate_hz)):
                    if line.saturated_fraction > SATURATED_LINE_FRACTION:
                        saturated += 1
                    else:
                        self.rec.image(schemas.TOPIC_DARK_LINE, line.data, "mono16", line.timestamp_ns, now_ns(),
                                       "line_camera", recorded)
                        level.append(float(line.data.mean()))
                        recorded += 1
                    if recorded + saturated >= n:
                        break
            finally:
                await cam.stop()
                if lcfg.shutter:
                    await cam.set_shutter(False)
        except asyncio.CancelledError:
            raise
        except Exception as e:  # noqa: BLE001 - the scan is recorded; only its dark reference is lost
            o.warnings.append(f"{cam.name}: dark lines failed after {recorded} of {n} ({e}); processing falls "
                              f"back to the reference model's dark level")
            log.warning("capture %s: dark lines failed: %s", o.capture_id, e)
        if saturated:
            o.warnings.append(f"{cam.name}: {saturated} of {recorded + saturated} dark lines ({how}) at full scale "
                              f"were left out: is light reaching the sensor?")
        self._event("dark_lines", lines=recorded, saturated=saturated, how=how,
                    mean_dn=float(np.median(level)) if level else None, integration_ms=lcfg.integration_ms)

    async def _check_dark(self, lcfg) -> None:
        """The relay read-back is the board's coil state, not the light: with the lamps switched
        off, the line camera must see its dark level, or the capture fails on the lamps."""
        cam = self.station.line_camera
        assert cam is not None
        await self._lights(False)
        await cam.configure(lcfg.frame_rate_hz, lcfg.integration_ms)
        await cam.start()
        means: list[float] = []
        try:
            async for line in cam.lines(timeout=max(1.0, 20.0 / lcfg.frame_rate_hz)):
                means.append(float(line.data.mean()))
                if len(means) >= DARK_LINES:
                    break
        finally:
            await cam.stop()
        level = float(np.median(means))
        limit = lcfg.dark_level_dn + lcfg.dark_tolerance_dn
        self._event("dark_check", mean_dn=level, dark_level_dn=lcfg.dark_level_dn, limit_dn=limit, lines=len(means))
        if level > limit:
            names = ", ".join(light.name for light in self.station.lights)
            raise LampsNotDark(names, f"lamps read back off but {cam.name} sees light: dark lines at {level:.1f} DN, "
                                      f"dark level {lcfg.dark_level_dn:g} + {lcfg.dark_tolerance_dn:g} DN (a welded "
                                      f"relay contact, a lamp on another circuit, room light)")

    def _move_timeout(self, distance: float, speed: float) -> float:
        return 10.0 + 2.0 * distance / speed

    async def _snapshot_dark(self, scfg, n: int) -> None:
        """The snapshot capture's own dark (OpenHSI / Specim practice: a dark reference with every
        capture; the "baseline" of 001_..., "Experimental setup"): ``n`` frames at the views'
        integration with every lamp off (a mosaic snapshot camera has no shutter), recorded on
        ``TOPIC_SNAPSHOT_DARK`` before any lamp is switched on. The dark level is per pixel and band
        (offset non-uniformity, dark current, hot pixels) and drifts with the sensor's temperature,
        which a per-band level measured once (the reference model's) cannot follow.

        The relay read-back is the board's coil state, not the light: when the frames' mean, at its
        ``SNAPSHOT_DARK_PERCENTILE``-th percentile (a lit plant fills a small part of the image),
        exceeds ``dark_level_dn + dark_tolerance_dn`` (without a configured dark level:
        ``SNAPSHOT_DARK_FULL_SCALE`` of full scale), the capture fails with :class:`LampsNotDark`
        and no lamp is switched on."""
        cam = self.station.snapshot_camera
        assert cam is not None and self.rec is not None
        o = self.outcome
        pattern = self._not_the_scene.get(cam.name, "")
        if pattern:  # a camera emulation's test image: no light to measure, nothing to subtract
            o.warnings.append(f"{cam.name}: no dark frames taken ({pattern})")
            self._event("dark_frames", frames=0, how="skipped: the camera does not image the scene")
            return
        self._progress("dark", 0.01, f"{n} dark frames, lamps off")
        await self._lights(False)
        await asyncio.sleep(LAMP_OFF_SETTLE_S)  # a lamp of the previous capture still glowing
        acc: np.ndarray | None = None
        for k in range(n):
            frame = await cam.capture(scfg.integration_ms)
            self.rec.snapshot(schemas.TOPIC_SNAPSHOT_DARK, frame.cube, frame.timestamp_ns, now_ns(), sequence=k)
            acc = frame.cube.astype(np.float64) if acc is None else acc + frame.cube
            o.dark_frames += 1
        assert acc is not None
        mean = acc / n
        level = float(np.percentile(mean, SNAPSHOT_DARK_PERCENTILE))
        max_dn = (1 << scfg.bit_depth) - 1
        if scfg.dark_level_dn is not None:
            limit, basis = scfg.dark_level_dn + scfg.dark_tolerance_dn, (f"dark level {scfg.dark_level_dn:g} + "
                                                                          f"{scfg.dark_tolerance_dn:g} DN")
        else:
            limit, basis = SNAPSHOT_DARK_FULL_SCALE * max_dn, f"{SNAPSHOT_DARK_FULL_SCALE:.0%} of full scale"
        self._event("dark_frames", frames=n, how="lamps off", integration_ms=scfg.integration_ms,
                    median_dn=float(np.median(mean)), p99_dn=level, limit_dn=limit)
        if level > limit:
            names = ", ".join(light.name for light in self.station.lights)
            raise LampsNotDark(names, f"lamps read back off but {cam.name} sees light: dark frames at {level:.1f} DN "
                                      f"(99th percentile), limit {limit:.1f} DN ({basis}; a welded relay contact, a "
                                      f"lamp on another circuit, room light)")

    async def _scan(self, scan: ScanPlan) -> None:
        """The scan as a fly scan (drivers.flyscan): prepare the stage and the line camera,
        kick both off, record poses and lines until the stage is past the region, let the line
        stream catch up with that moment, complete the camera, stop the stage."""
        stage, cam, scfg = self.station.stage, self.station.line_camera, self.cfg.devices.stage
        assert stage is not None and cam is not None and scfg is not None
        o = self.outcome
        record = _ScanRecord(self, scan)
        stage_fly = StageFlyer(stage, on_position=self._record_pose, position_timeout_s=self._stage_timeout(),
                               travel_speed_mm_s=scfg.max_speed_mm_s)
        cam_fly = LineCameraFlyer(cam)
        o.lines_max = record.lines_max
        self._event("scan_start", start_mm=scan.start_mm, end_mm=scan.end_mm, speed_mm_s=scan.speed_mm_s,
                    run_from_mm=scan.run_from_mm, run_to_mm=scan.run_to_mm, direction=scan.direction,
                    trigger=scan.trigger)
        self._poll_t.clear()
        self._poll_x.clear()
        await stage_fly.prepare(scan)
        await cam_fly.prepare(scan, pulses=stage_fly)
        reading: asyncio.Task[None] | None = None
        try:
            await stage_fly.kickoff()
            await cam_fly.kickoff()
            end = stage_fly.complete()
            end.watch(self._scan_progress)
            reading = asyncio.get_running_loop().create_task(record.read(cam_fly), name="line-reader")
            await record.until_past_region(end, reading, stage_fly)
            await record.catch_up(reading)
            await cam_fly.complete()
            await stage_fly.end_polling()
            await stage_fly.poll()  # brackets the last lines (the stage is in its run-out)
            await asyncio.sleep(3 * record.frame_period)  # what the camera delivered before it stopped
        finally:
            await record.close(stage_fly, reading)
        await stage.stop()
        record.account(cam_fly.dropped_lines, len(self._poll_t))

    def _scan_progress(self, current: float, fraction: float, phase: str, **_: Any) -> None:
        self.phase = phase
        self._progress("scan", 0.15 + 0.8 * fraction, f"{current:.1f} mm, {self.outcome.lines_recorded} lines")

    # ------------------------------------------------------------------ snapshot
    async def _snapshot(self, plan: SnapshotPlan) -> None:
        rot, snap = self.station.rotation, self.station.snapshot_camera
        assert rot is not None and snap is not None and self.rec is not None
        scfg = self.cfg.devices.snapshot_camera
        rcfg = self.cfg.devices.rotation
        assert scfg is not None and rcfg is not None
        o = self.outcome
        o.views_expected = plan.views
        warmup = max((lc.warmup_s for lc in self.cfg.devices.lights), default=0.0)
        turn_speed = getattr(rcfg, "max_speed_deg_s", 10.0)  # a Zaber holder: assume a slow one
        turn_accel = getattr(rcfg, "accel_deg_s2", 20.0)
        if plan.dark_frames:
            async with self._phase("dark", LAMP_OFF_SETTLE_S + plan.dark_frames * (scfg.integration_ms / 1000.0 + 0.1)
                                   + 1.0):
                await self._snapshot_dark(scfg, plan.dark_frames)
        async with self._phase("warm-up", max(warmup, self._move_s(360.0, turn_speed, turn_accel))):
            self._progress("warm-up", 0.02, f"lamps on, {warmup:.1f} s")
            await self._lights(True)
            self._event("lights_on", warmup_s=warmup)
            t_warm = asyncio.get_running_loop().time() + warmup
            await rot.move_to(plan.start_angle_deg, wait=True, timeout=60.0)
            await asyncio.sleep(max(0.0, t_warm - asyncio.get_running_loop().time()))
        ax, ay, az = rcfg.axis_position_mm
        axis = (float(ax), float(ay), float(az))
        view_s = (self._move_s(360.0 / plan.views, turn_speed, turn_accel) + plan.settle_s
                  + plan.depth_frames / self.cfg.devices.depth.frame_rate_hz + scfg.integration_ms / 1000.0 + 1.0)
        for view in range(plan.views):
            async with self._phase("views", view_s):
                base, span = 0.05 + 0.9 * view / plan.views, 0.9 / plan.views
                angle = plan.start_angle_deg + 360.0 * view / plan.views
                self._progress("views", base, f"view {view + 1}/{plan.views}: rotating to {angle:.1f} deg")
                await rot.move_to(angle, wait=True, timeout=60.0)
                await asyncio.sleep(plan.settle_s)
                measured, _ = await rot.position()
                t = now_ns()
                self.rec.proto(schemas.TOPIC_HOLDER, schemas.holder_transform(measured, t, axis), t, t, view)
                self._event("view_start", view=view, angle_deg=measured, commanded_deg=angle)
                await self._depth_frames(plan.depth_frames, view, "views", base, span * 0.5)
                frame = await snap.capture(scfg.integration_ms)
                t = now_ns()
                if view == 0:
                    self.rec.proto(schemas.TOPIC_SNAPSHOT_CAL, schemas.camera_calibration(frame.intrinsics,
                                                                                          frame.timestamp_ns,
                                                                                          "snapshot_camera"),
                                   t, frame.timestamp_ns, view)
                self.rec.snapshot(schemas.TOPIC_SNAPSHOT, frame.cube, frame.timestamp_ns, t, sequence=view)
                self.rec.json(schemas.TOPIC_SNAPSHOT_META,
                              {"view": view, "angle_deg": measured, "commanded_deg": angle,
                               "bands": int(frame.cube.shape[2]), "rows": int(frame.cube.shape[0]),
                               "cols": int(frame.cube.shape[1]), "wavelengths_nm": np.asarray(frame.wavelengths_nm),
                               "exposure_ms": frame.exposure_ms, "timestamp_ns": frame.timestamp_ns,
                               "sequence": frame.sequence}, t, frame.timestamp_ns, view)
                o.views_recorded += 1
                self._progress("views", base + span, f"view {view + 1}/{plan.views} done")
        async with self._phase("return", self._move_s(360.0, turn_speed, turn_accel)):
            await rot.move_to(plan.start_angle_deg, wait=True, timeout=60.0)
            await self._lights(False)
        self._event("lights_off")
        self._event("done")


async def complete_despite_cancel(aw: Any) -> Any:
    """Await ``aw`` to its end even when the awaiting task is cancelled (again) meanwhile: the
    cancellation is re-raised once it is done. For the make-safe path, which a second Ctrl-C
    must never cut short."""
    task = asyncio.ensure_future(aw)
    cancelled: asyncio.CancelledError | None = None
    while True:
        try:
            result = await asyncio.shield(task)
            break
        except asyncio.CancelledError as e:
            if task.done():
                if task.cancelled():
                    raise
                result = task.result()
                break
            cancelled = e
    if cancelled is not None:
        raise cancelled
    return result


def _python_version() -> str:
    import sys

    return sys.version.split()[0]
