"""Read a capture back from its MCAP file alone: :func:`load_capture` -> ``CaptureInputs``.

The file is read in one sequential pass (:func:`scan_capture`), so a recording cut short by a
crash (no summary, no footer, a torn last chunk) reads up to its last complete record; the
reason and byte offset of the cut are reported in ``inputs.recording.truncated``.

Streaming: hyperspectral lines go straight from the file into a scratch file that is then
memory-mapped as the cube ``(lines, pixels, bands)`` (a full cube is ~830 MB; it never sits in
memory). The scratch file is unlinked as soon as it is mapped (POSIX), so it disappears with
the last reference to the cube. Depth frames are averaged as they are read (running NaN-aware sums).

Depth averaging (the paper averages 20 frames, 000_... section 2.1): per pixel the mean of the
frames in which it is valid; a pixel valid in fewer than half the frames is NaN (a pixel that
is mostly invalid is usually a flying or multipath pixel whose few valid samples are outliers).
"""

from __future__ import annotations

import json
import logging
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np
from mcap.records import Attachment, Channel, Message, Metadata, Schema

from drivers.base import DepthFrame, SnapshotFrame
from drivers.geometry import PinholeIntrinsics
from drivers.flyscan import interp_positions

from plantfuse_station.recordings import schemas
from plantfuse_station.config import ConfigError, StationConfig, parse_station
from plantfuse_station.stages.pipeline import (
    CaptureInputs,
    LampInfo,
    RecordingInfo,
    SnapshotView,
    StationCalibration,
)

log = logging.getLogger(__name__)

MIN_VALID_FRACTION = 0.5


class CaptureFileError(ValueError):
    """A capture file cannot be used; the message names the file, topic or byte offset."""


# ------------------------------------------------------------------------------ raw pass
@dataclass
class CaptureLog:
    """What one sequential pass over a capture file saw (without the bulk arrays)."""

    path: Path
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    attachments: dict[str, bytes] = field(default_factory=dict)
    topics: dict[int, str] = field(default_factory=dict)
    encodings: dict[int, str] = field(default_factory=dict)
    schema_names: dict[int, str] = field(default_factory=dict)
    counts: dict[str, int] = field(default_factory=dict)
    first_log_ns: int | None = None
    last_log_ns: int | None = None
    truncated: str = ""
    complete: bool = False  # footer read

    def meta_json(self, name: str) -> dict[str, Any] | None:
        m = self.metadata.get(name)
        if m is None or "json" not in m:
            return None
        return json.loads(m["json"])


def scan_capture(
    path: str | Path, on_message: Callable[[str, Message, CaptureLog], None] | None = None
) -> CaptureLog:
    """One pass over ``path``; ``on_message(topic, message, log)`` for every message.

    Read with the salvage reader (:mod:`plantfuse_station.recordings.salvage`): a recording cut short
    by a crash reads up to its last complete chunk; a damaged chunk (CRC mismatch) is skipped
    and reading goes on after it. ``truncated`` then says what was wrong and at which byte."""
    from plantfuse_station.recordings.salvage import McapFormatError, open_mcap

    path = Path(path)
    out = CaptureLog(path)
    try:
        reader = open_mcap(path)
    except McapFormatError as e:
        raise CaptureFileError(str(e)) from None
    with reader:
        for rec in reader.records():
            _record(out, rec[1] if isinstance(rec, tuple) else rec, on_message)
        rep = reader.report
    out.complete = rep.complete
    if not rep.clean:
        out.truncated = damage_summary(rep)
        log.warning("%s: %s; read what is intact", path, out.truncated)
    return out


def damage_summary(rep) -> str:
    """One line for a damaged or unfinished file (a SalvageReport), naming byte offsets."""
    parts = []
    if rep.truncated_at is not None:
        parts.append(
            f"truncated at byte {rep.truncated_at} of {rep.size} (recording did not finish; no summary)"
        )
    elif not rep.complete:
        parts.append("file has no footer (recording did not finish)")
    if rep.chunks_dropped:
        parts.append(
            f"{len(rep.chunks_dropped)} damaged chunk(s) skipped at byte(s) "
            + ", ".join(str(d.offset) for d in rep.chunks_dropped if d.kind != "truncated")
        )
    other = [d for d in rep.damage if d.kind != "truncated"]
    if other:
        parts.append("; ".join(f"{d.kind} at byte {d.offset}" for d in other))
    return "; ".join(p for p in parts if not p.endswith("byte(s) ")) or "damaged"


def _record(out: CaptureLog, r: Any, on_message) -> None:
    if isinstance(r, Schema):
        out.schema_names[r.id] = r.name
    elif isinstance(r, Channel):
        out.topics[r.id] = r.topic
        out.encodings[r.id] = r.message_encoding
    elif isinstance(r, Message):
        topic = out.topics.get(r.channel_id)
        if topic is None:
            raise CaptureFileError(f"{out.path}: message on unknown channel {r.channel_id}")
        out.counts[topic] = out.counts.get(topic, 0) + 1
        out.first_log_ns = (
            r.log_time if out.first_log_ns is None else min(out.first_log_ns, r.log_time)
        )
        out.last_log_ns = (
            r.log_time if out.last_log_ns is None else max(out.last_log_ns, r.log_time)
        )
        if on_message is not None:
            on_message(topic, r, out)
    elif isinstance(r, Metadata):
        out.metadata[r.name] = dict(r.metadata)
    elif isinstance(r, Attachment):
        out.attachments[r.name] = bytes(r.data)


def iter_messages(
    path: str | Path, topics: set[str] | None = None
) -> Iterator[tuple[str, Message]]:
    """Every (topic, raw message) of a capture file in file order (small files; tests, tools)."""
    got: list[tuple[str, Message]] = []
    scan_capture(
        path, lambda t, m, _: got.append((t, m)) if topics is None or t in topics else None
    )
    yield from got


# ------------------------------------------------------------------------------ averaging
class DepthAverager:
    """Running NaN-aware mean of depth frames (+ amplitude, colour) for one view."""

    def __init__(self) -> None:
        self.sum: np.ndarray | None = None
        self.count: np.ndarray | None = None
        self.amp_sum: np.ndarray | None = None
        self.color_sum: np.ndarray | None = None
        self.frames = 0
        self.colors = 0
        self.first_ts = 0
        self.last_ts = 0

    def add_depth(self, depth: np.ndarray, ts: int) -> None:
        valid = np.isfinite(depth)
        if self.sum is None:
            self.sum = np.zeros(depth.shape, np.float64)
            self.count = np.zeros(depth.shape, np.int32)
            self.first_ts = ts
        elif self.sum.shape != depth.shape:
            raise CaptureFileError(
                f"depth frame shape {depth.shape} differs from the first {self.sum.shape}"
            )
        self.sum += np.where(valid, depth, 0.0)
        self.count += valid
        self.frames += 1
        self.last_ts = ts

    def add_amplitude(self, amp: np.ndarray) -> None:
        self.amp_sum = amp.astype(np.float64) if self.amp_sum is None else self.amp_sum + amp

    def add_color(self, color: np.ndarray) -> None:
        self.color_sum = (
            color.astype(np.float64) if self.color_sum is None else self.color_sum + color
        )
        self.colors += 1

    def frame(self, intrinsics: PinholeIntrinsics, sequence: int = 0) -> DepthFrame:
        if self.sum is None or self.count is None:
            raise CaptureFileError("no depth frames recorded")
        need = max(1, int(np.ceil(MIN_VALID_FRACTION * self.frames)))
        with np.errstate(invalid="ignore", divide="ignore"):
            mean = np.where(
                self.count >= need, self.sum / np.maximum(self.count, 1), np.nan
            ).astype(np.float32)
        amp = None if self.amp_sum is None else (self.amp_sum / self.frames).astype(np.float32)
        color = (
            None
            if self.color_sum is None
            else np.clip(np.rint(self.color_sum / self.colors), 0, 255).astype(np.uint8)
        )
        mid = self.first_ts + (self.last_ts - self.first_ts) // 2
        return DepthFrame(
            mean, intrinsics, mid, sequence, amplitude=amp, color=color, frames_averaged=self.frames
        )


def average_depth(frames: list[np.ndarray]) -> np.ndarray:
    """NaN-aware mean of depth frames (see module docstring); the pure form of DepthAverager."""
    avg = DepthAverager()
    for k, f in enumerate(frames):
        avg.add_depth(np.asarray(f, np.float32), k)
    assert avg.sum is not None and avg.count is not None
    need = max(1, int(np.ceil(MIN_VALID_FRACTION * avg.frames)))
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(avg.count >= need, avg.sum / np.maximum(avg.count, 1), np.nan).astype(
            np.float32
        )


# ------------------------------------------------------------------------------ load
def _cache_dir(mcap_path: Path) -> Path:
    """Where the cube's scratch file goes: ``$PLANTFUSE_CACHE_DIR``, else a ``.cache`` folder
    beside the capture (the disk preflight checked; ``/tmp`` may be RAM), else the temp dir."""
    env = os.environ.get("PLANTFUSE_CACHE_DIR")
    for d in ([Path(env)] if env else []) + [
        mcap_path.resolve().parent / ".cache",
        Path(tempfile.gettempdir()) / "plantfuse-cache",
    ]:
        try:
            d.mkdir(parents=True, exist_ok=True)
            if os.access(d, os.W_OK):
                return d
        except OSError:
            continue
    raise CaptureFileError(f"{mcap_path}: no writable folder for the cube's scratch file")


def _load_override(path: Path, cfg: StationConfig) -> dict[str, Any]:
    if cfg.family == "pushbroom":
        from calibration.model import load_calibration, station_optics

        load_calibration(
            path, cfg.station_id, **station_optics(cfg)
        )  # validates, names the field on error
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise CaptureFileError(f"{path}: cannot read calibration override: {e}") from None
    if not isinstance(data, dict):
        raise CaptureFileError(f"{path}: calibration must be a JSON object")
    return data


def station_of(log_: CaptureLog) -> StationConfig:
    meta = log_.metadata.get("station_config")
    if meta is None or "json" not in meta:
        raise CaptureFileError(
            f"{log_.path}: no station_config metadata (not a plantfuse capture?)"
        )
    try:
        return parse_station(json.loads(meta["json"]), meta.get("source_path") or str(log_.path))
    except (ConfigError, json.JSONDecodeError) as e:
        raise CaptureFileError(f"{log_.path}: recorded station config is not valid: {e}") from None


def load_capture(
    mcap_path: str | Path,
    calibration_override: Path | None = None,
    *,
    cache_dir: Path | None = None,
    head: str | None = None,
) -> CaptureInputs:
    """Everything the pipeline needs, from the capture file alone (see module docstring).

    ``head``: on a several-head station, another head than the primary one: its lines and depth
    frames (its ``/heads/<name>/...`` topics) with the shared stage poses and events, and its
    one-head view of the station (:meth:`StationConfig.for_head`) as ``station``; the primary
    head's own name reads the capture as without ``head`` (the other heads in ``heads``), and a
    name the recorded station has not is refused, naming the heads it has."""
    mcap_path = Path(mcap_path)
    if head is not None and head == _recorded_primary_head(mcap_path):
        head = None
    scratch_dir = Path(cache_dir) if cache_dir is not None else _cache_dir(mcap_path)
    scratch_dir.mkdir(parents=True, exist_ok=True)
    fd, scratch_name = tempfile.mkstemp(
        prefix=f"{mcap_path.stem}.", suffix=".cube", dir=scratch_dir
    )
    scratch = os.fdopen(fd, "wb")
    st: dict[str, Any] = {
        "line_shape": None,
        "line_seq": [],
        "line_ts": [],
        "line_rx": [],
        "meta": {},
        "poll_t": [],
        "poll_x": [],
        "events": [],
        "depth": {},
        "depth_cal": None,
        "snap_cal": None,
        "snap_img": {},
        "snap_meta": {},
        "holder": {},
        "dark_sum": None,
        "dark_n": 0,
        "snap_dark": [],
    }

    def averager(view: int) -> DepthAverager:
        return st["depth"].setdefault(view, DepthAverager())

    def on_message(topic: str, m: Message, lg: CaptureLog) -> None:
        where = f"{mcap_path}: {topic} message at log time {m.log_time}"
        topic_head, topic = schemas.split_head_topic(topic)
        if topic_head != head and topic in schemas.HEAD_TOPICS:
            return  # another head's
        if topic == schemas.TOPIC_LINE:
            img = schemas.RawImage.FromString(m.data)
            shape = (img.height, img.width)
            if (
                img.encoding != "mono16"
                or img.step != 2 * img.width
                or len(img.data) != 2 * img.width * img.height
            ):
                raise CaptureFileError(f"{where}: line is not a packed mono16 image")
            if st["line_shape"] is None:
                st["line_shape"] = shape
            elif st["line_shape"] != shape:
                raise CaptureFileError(
                    f"{where}: line shape {shape} differs from {st['line_shape']}"
                )
            scratch.write(img.data)
            st["line_seq"].append(m.sequence)
            st["line_ts"].append(schemas.stamp_ns(img.timestamp))
            st["line_rx"].append(m.log_time)
        elif topic == schemas.TOPIC_DARK_LINE:
            dark = schemas.decode_raw_image(schemas.RawImage.FromString(m.data), where).astype(
                np.float64
            )
            if st["dark_sum"] is None:
                st["dark_sum"] = dark
            elif st["dark_sum"].shape != dark.shape:
                raise CaptureFileError(
                    f"{where}: dark line shape {dark.shape} differs from {st['dark_sum'].shape}"
                )
            else:
                st["dark_sum"] += dark
            st["dark_n"] += 1
        elif topic == schemas.TOPIC_LINE_META:
            d = json.loads(m.data)
            st["meta"][int(d["index"])] = d
        elif topic == schemas.TOPIC_STAGE:
            ft = schemas.FrameTransform.FromString(m.data)
            st["poll_t"].append(schemas.stamp_ns(ft.timestamp))
            st["poll_x"].append(schemas.stage_position_of(ft))
        elif topic == schemas.TOPIC_DEPTH:
            img = schemas.RawImage.FromString(m.data)
            averager(m.sequence).add_depth(
                schemas.decode_raw_image(img, where), schemas.stamp_ns(img.timestamp)
            )
        elif topic == schemas.TOPIC_AMPLITUDE:
            averager(m.sequence).add_amplitude(
                schemas.decode_raw_image(schemas.RawImage.FromString(m.data), where)
            )
        elif topic == schemas.TOPIC_COLOR:
            averager(m.sequence).add_color(
                schemas.decode_raw_image(schemas.RawImage.FromString(m.data), where)
            )
        elif topic == schemas.TOPIC_DEPTH_CAL:
            st["depth_cal"] = schemas.decode_camera_calibration(
                schemas.CameraCalibration.FromString(m.data), where
            )
        elif topic == schemas.TOPIC_SNAPSHOT_CAL:
            st["snap_cal"] = schemas.decode_camera_calibration(
                schemas.CameraCalibration.FromString(m.data), where
            )
        elif topic == schemas.TOPIC_SNAPSHOT:
            st["snap_img"][m.sequence] = (schemas.RawImage.FromString(m.data), where)
        elif topic == schemas.TOPIC_SNAPSHOT_DARK:
            st["snap_dark"].append((schemas.RawImage.FromString(m.data), where))
        elif topic == schemas.TOPIC_SNAPSHOT_META:
            d = json.loads(m.data)
            st["snap_meta"][int(d["view"])] = d
        elif topic == schemas.TOPIC_HOLDER:
            st["holder"][m.sequence] = schemas.holder_angle_of(
                schemas.FrameTransform.FromString(m.data)
            )
        elif topic == schemas.TOPIC_EVENTS:
            st["events"].append(json.loads(m.data))

    try:
        try:
            lg = scan_capture(mcap_path, on_message)
        finally:
            scratch.close()
        inputs = _assemble(mcap_path, lg, st, Path(scratch_name), calibration_override, head)
        if head is None and inputs.station.devices.multi_head:  # the other heads too
            for name in inputs.station.head_names()[1:]:
                other = load_capture(
                    mcap_path, calibration_override, cache_dir=cache_dir, head=name
                )
                other.calibration = inputs.calibration
                inputs.heads[name] = other
        return inputs
    finally:
        # the cube stays readable through its memory map; the name can go now (POSIX)
        try:
            os.unlink(scratch_name)
        except OSError:
            pass


def _recorded_primary_head(mcap_path: Path) -> str | None:
    """The primary head's name of the station recorded in ``mcap_path`` (its ``station_config``
    metadata, which the capture's header writes before any message: the file is read up to it);
    None when the file has none (:func:`_assemble` then names what is wrong)."""
    from plantfuse_station.recordings.salvage import McapFormatError, open_mcap

    try:
        reader = open_mcap(mcap_path)
    except McapFormatError as e:
        raise CaptureFileError(str(e)) from None
    with reader:
        for rec in reader.records():
            r = rec[1] if isinstance(rec, tuple) else rec
            if isinstance(r, Metadata) and r.name == "station_config":
                lg = CaptureLog(mcap_path, metadata={"station_config": dict(r.metadata)})
                return station_of(lg).head_names()[0]
    return None


def _assemble(
    mcap_path: Path,
    lg: CaptureLog,
    st: dict[str, Any],
    scratch: Path,
    calibration_override: Path | None,
    head: str | None = None,
) -> CaptureInputs:
    cfg = station_of(lg)
    if head is not None:
        if head not in cfg.head_names()[1:]:
            raise CaptureFileError(
                f"{mcap_path}: no head {head!r} in the recorded station (its heads: "
                f"{cfg.head_names()})"
            )
        cfg = cfg.for_head(head)
    cap = lg.metadata.get("capture", {})
    outcome = lg.meta_json("outcome")
    calibration: StationCalibration | None = None
    if calibration_override is not None:
        calibration = StationCalibration(
            _load_override(Path(calibration_override), cfg), str(calibration_override)
        )
    elif "calibration.json" in lg.attachments:
        doc = json.loads(lg.attachments["calibration.json"])
        if not isinstance(doc, dict):
            raise CaptureFileError(f"{mcap_path}: attachment calibration.json is not a JSON object")
        calibration = StationCalibration(doc, "recorded")
    lamps = [
        LampInfo(lc.name, np.asarray(lc.position_mm, float), lc.power_w)
        for lc in cfg.devices.lights
    ]
    cal_meta = lg.metadata.get("calibration", {})
    recording = RecordingInfo(
        mcap_path=str(mcap_path),
        outcome=outcome,
        truncated=lg.truncated,
        calibration_source="" if calibration is None else calibration.source,
        calibration_problem=""
        if calibration is not None
        else (cal_meta.get("problem") or "no calibration recorded or given"),
        events=list(st["events"]),
        lines_planned=_header_count(cap, "lines_expected", mcap_path),
        views_planned=_header_count(cap, "views_expected", mcap_path),
    )
    inputs = CaptureInputs(
        capture_id=cap.get("capture_id", mcap_path.stem),
        station=cfg,
        calibration=calibration,
        family=cfg.family,
        plant_id=cap.get("plant_id", ""),
        started_ns=int(cap.get("started_ns", 0) or 0),
        lamps=lamps,
        recording=recording,
    )
    if cfg.family == "pushbroom":
        _assemble_pushbroom(inputs, cfg, st, scratch, mcap_path)
    else:
        _assemble_snapshot(inputs, cfg, st, mcap_path)
    return inputs


def _header_count(cap: dict[str, str], key: str, mcap_path: Path) -> int:
    """A count the capture's header planned (``capture`` metadata); 0 when it does not say."""
    raw = cap.get(key, "") or "0"
    try:
        value = int(raw)
    except ValueError:
        raise CaptureFileError(
            f"{mcap_path}: capture metadata {key} = {raw!r} is not a count"
        ) from None
    if value < 0:
        raise CaptureFileError(f"{mcap_path}: capture metadata {key} = {value} is negative")
    return value


def _assemble_pushbroom(
    inputs: CaptureInputs, cfg: StationConfig, st: dict[str, Any], scratch: Path, mcap_path: Path
) -> None:
    lcfg = cfg.devices.line_camera
    assert lcfg is not None
    if 0 in st["depth"]:
        if st["depth_cal"] is None:
            raise CaptureFileError(f"{mcap_path}: depth frames without {schemas.TOPIC_DEPTH_CAL}")
        inputs.depth = st["depth"][0].frame(st["depth_cal"])
    for ev in st["events"]:
        if ev.get("event") == "depth_done":
            inputs.depth_stage_position_mm = float(ev["stage_position_mm"])
    n = len(st["line_seq"])
    inputs.wavelengths_nm = lcfg.bands.wavelengths()
    if st["dark_n"]:
        dark = (st["dark_sum"] / st["dark_n"]).astype(np.float32)
        if dark.shape != (lcfg.pixels, lcfg.bands.count):
            raise CaptureFileError(
                f"{mcap_path}: dark lines are {dark.shape[0]} x {dark.shape[1]}, the recorded "
                f"config says {lcfg.pixels} pixels x {lcfg.bands.count} bands"
            )
        inputs.dark_frame, inputs.dark_lines = dark, int(st["dark_n"])
    if n == 0:
        return
    pixels, bands = st["line_shape"]
    if (pixels, bands) != (lcfg.pixels, lcfg.bands.count):
        raise CaptureFileError(
            f"{mcap_path}: lines are {pixels} x {bands}, the recorded config says "
            f"{lcfg.pixels} pixels x {lcfg.bands.count} bands"
        )
    seq = np.asarray(st["line_seq"], np.int64)
    if np.any(np.diff(seq) <= 0):
        raise CaptureFileError(f"{mcap_path}: line indices are not increasing in file order")
    inputs.cube = np.memmap(scratch, dtype="<u2", mode="r", shape=(n, pixels, bands))
    ts = np.asarray(st["line_ts"], np.int64)
    inputs.line_indices = seq
    inputs.line_timestamps_ns = ts
    pos = np.full(n, np.nan)
    for k, s in enumerate(seq.tolist()):
        d = st["meta"].get(s)
        if d is not None:
            pos[k] = float(d["stage_position_mm"])
    missing = ~np.isfinite(pos)
    if missing.any():
        if len(st["poll_t"]) < 2:
            raise CaptureFileError(
                f"{mcap_path}: {int(missing.sum())} lines have no measured position and "
                f"the file has too few stage poses to interpolate one"
            )
        mid = ts[missing] + int(lcfg.integration_ms * 5e5)
        order = np.argsort(np.asarray(st["poll_t"]))
        pos[missing] = interp_positions(
            mid, np.asarray(st["poll_t"], np.int64)[order], np.asarray(st["poll_x"])[order]
        )
        inputs.recording.positions_interpolated_from_poses = int(missing.sum())
    inputs.line_positions_mm = pos
    inputs.recording.line_received_ns = np.asarray(st["line_rx"], np.int64)
    inputs.recording.stage_poses = (
        np.asarray(st["poll_t"], np.int64),
        np.asarray(st["poll_x"], float),
    )


def _assemble_snapshot(
    inputs: CaptureInputs, cfg: StationConfig, st: dict[str, Any], mcap_path: Path
) -> None:
    scfg = cfg.devices.snapshot_camera
    assert scfg is not None
    for view in sorted(st["snap_img"]):
        img, where = st["snap_img"][view]
        meta = st["snap_meta"].get(view, {})
        bands = int(meta.get("bands", scfg.bands.count))
        cube = schemas.decode_snapshot(img, bands, where)
        wl = np.asarray(meta.get("wavelengths_nm", scfg.bands.wavelengths()), float)
        if st["snap_cal"] is None or st["depth_cal"] is None:
            raise CaptureFileError(f"{mcap_path}: snapshot views without recorded intrinsics")
        if view not in st["depth"]:
            raise CaptureFileError(f"{mcap_path}: view {view} has no depth frames")
        spectral = SnapshotFrame(
            cube,
            wl,
            st["snap_cal"],
            schemas.stamp_ns(img.timestamp),
            float(meta.get("exposure_ms", scfg.integration_ms)),
            int(meta.get("sequence", view)),
        )
        angle = float(meta.get("angle_deg", st["holder"].get(view, 0.0)))
        inputs.views.append(
            SnapshotView(angle, st["depth"][view].frame(st["depth_cal"], view), spectral)
        )
    _assemble_snapshot_dark(inputs, scfg, st["snap_dark"], mcap_path)


def _assemble_snapshot_dark(
    inputs: CaptureInputs, scfg: Any, frames: list[tuple[Any, str]], mcap_path: Path
) -> None:
    """The capture's own dark: the mean (rows, cols, bands) of its ``TOPIC_SNAPSHOT_DARK`` frames
    (none in recordings made before captures took them: ``inputs.dark_frame`` stays None)."""
    if not frames:
        return
    bands = scfg.bands.count
    acc: np.ndarray | None = None
    for img, where in frames:
        cube = schemas.decode_snapshot(img, bands, where)
        if acc is not None and cube.shape != acc.shape:
            raise CaptureFileError(
                f"{where}: dark frame shape {cube.shape} differs from {acc.shape}"
            )
        acc = cube.astype(np.float64) if acc is None else acc + cube
    assert acc is not None
    if inputs.views and acc.shape != inputs.views[0].spectral.cube.shape:
        raise CaptureFileError(
            f"{mcap_path}: dark frames are {acc.shape}, the snapshot views "
            f"{inputs.views[0].spectral.cube.shape}"
        )
    inputs.dark_frame = (acc / len(frames)).astype(np.float32)
    inputs.dark_frames = len(frames)
