"""Acquisition daemon: recorder headroom over the camera's data rate, and a real-time scan.

* ``recorder_throughput_ratio_to_line_rate``: full-size lines (782 px x 582 bands x uint16)
  pushed through :class:`plantfuse_station.acquisition.recorder.Recorder` exactly as the capture sequence
  does (enqueue on the caller's thread, protobuf + MCAP + flush/fsync every
  ``storage.flush_interval_s`` on the writer thread, the station's ``storage.compression``),
  timed from the first enqueue to the closed file, over the camera's 54.6 MB/s (60 Hz).
* ``recorder_ratio_to_bare_writer``: our throughput over the same lines written by the same
  MCAP writer bare (:class:`plantfuse_station.acquisition.mcap_writer.ChunkedWriter`, same
  RawImage serialisation and compression, one thread, no queue, no flush/fsync) in the same
  run: < 1 is our overhead, > 1 the gain from the writer thread.
* ``python_mcap_bare_mb_s`` / ``foxglove_sdk_bare_mb_s``: the same lines through python-mcap's
  pure-Python ``Writer`` (the recorder's writer before) and through foxglove-sdk's Rust MCAP
  writer (which numbers messages itself, so it cannot keep a line's index: a reference, not a
  candidate), bare as above, in the same run; ``recorder_ratio_to_python_mcap`` is the gain.
* ``lines_lost`` / ``lines_late``: a full-size simulated capture on a real-time loop
  (``VirtualTimeLoop(realtime=True)``), with the scan shortened to a 10 s segment
  (140.4 mm at 14.04 mm/s, ~600 lines) so the run stays under a minute; rendering, recording
  and the event loop share this machine's CPU, so lost lines may come from the simulator
  being slower than the camera it replaces (``sim_line_render_ms`` says how close it is).
* ``capture_overhead_ratio``: that capture's wall time less the lamp warm-up, over the
  physical stage travel time (scan span at scan speed plus the return at return speed).
* ``phase_<name>_s`` / ``phase_<name>_cpu_s``: that capture's wall time and the process's CPU
  time (all threads) per phase (preflight, header, positioning, lamps: warm-up while the stage
  runs to its start, depth, scan, return, dark_lines, finish), timed around the phase
  functions (:mod:`benchmarks.phase_timing`); what the overhead ratio is made of. Since issue
  27 item 2 the phases overlap and no longer add up to the wall time: ``depth`` runs inside
  ``lamps`` (the frames during the warm-up, the stage at rest at the scan start) and
  ``dark_lines`` inside ``return`` (every head's at once, lamps off, while the stage goes back;
  on a two-head station ``dark_lines`` sums the heads' concurrent calls). With a sim camera
  slower than its line rate (``sim_line_render_ms`` over 16.7 ms) the scan phase also holds the
  stream's catch-up after the stage left the region (up to the camera's 256-line buffer):
  the simulator's lag, which ``prerendered_capture_overhead_ratio`` leaves out.
* ``prerendered_lines_lost``: the same real-time capture with the sim camera's lines rendered
  beforehand (its pacing, buffer and overrun accounting unchanged): a camera exactly as fast as
  the real one, so any line lost is lost by the daemon's path (reader, poller, recorder).
* ``two_heads_lines_lost`` (issue 25): the prerendered capture of the two-head station
  (configs/pushbroom-two-heads.sim.yaml: two full-size line cameras at 60 Hz, 2 x 54.6 MB/s into
  one recorder), lines summed over both heads; ``recorder_throughput_ratio_to_two_heads_line_rate``
  is the recorder's throughput over the two heads' data rate.
* ``lines_lost_under_load``: that prerendered capture again with ``load`` CPU-bound processes
  (``python -m benchmarks daemon --load N``, default 2: both cores of this machine busy) running
  beside it for its whole length, as when reprocessing or the page share the station computer.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks.common import Figure
from benchmarks.phase_timing import timed_phases
from plantfuse_station.recordings import schemas
from plantfuse_station.config import load_station
from plantfuse_station.acquisition.recorder import Recorder

CONFIG = Path(__file__).resolve().parents[1] / "configs" / "pushbroom.sim.yaml"
TWO_HEADS = Path(__file__).resolve().parents[1] / "configs" / "pushbroom-two-heads.sim.yaml"
LINE_RATE_MB_S = 782 * 582 * 2 * 60 / 1e6  # 54.6 MB/s


def _lines(cfg, n_distinct: int = 8) -> list[np.ndarray]:
    lc = cfg.devices.line_camera
    rng = np.random.default_rng(0)
    # 12-bit sensor data: dark offset + signal + noise, the statistics compression sees
    base = rng.uniform(100, 3000, (lc.pixels, lc.bands.count)).astype(np.float32)
    return [
        np.clip(base + rng.normal(0, 30, base.shape), 0, 4095).astype(np.uint16)
        for _ in range(n_distinct)
    ]


def _recorder_mb_s(path: Path, lines: list[np.ndarray], n: int, cfg, compression: str) -> float:
    st = cfg.storage
    rec = Recorder(
        path,
        compression=compression,
        flush_interval_s=st.flush_interval_s,
        queue_messages=st.queue_messages,
        fsync=True,
    ).open()
    t0 = time.perf_counter()
    for k in range(n):
        rec.image(schemas.TOPIC_LINE, lines[k % len(lines)], "mono16", k, k, "line_camera", k)
    rec.close()
    dt = time.perf_counter() - t0
    return n * lines[0].nbytes / 1e6 / dt


def _bare_mb_s(path: Path, lines: list[np.ndarray], n: int, compression: str) -> float:
    """The recorder's own writer, bare: same serialisation, one thread, no queue, no flush."""
    from mcap_protobuf.schema import build_file_descriptor_set

    from plantfuse_station.acquisition.mcap_writer import ChunkedWriter

    t0 = time.perf_counter()
    with open(path, "wb", buffering=0) as f:
        w = ChunkedWriter(f, chunk_size=4 << 20, compression=compression)
        w.start()
        sid = w.register_schema(
            "foxglove.RawImage",
            "protobuf",
            build_file_descriptor_set(schemas.RawImage).SerializeToString(),
        )
        ch = w.register_channel(schemas.TOPIC_LINE, "protobuf", sid)
        for k in range(n):
            w.add_message(
                ch,
                k,
                schemas.raw_image_parts(lines[k % len(lines)], "mono16", k, "line_camera"),
                k,
                k,
            )
        w.finish()
    dt = time.perf_counter() - t0
    return n * lines[0].nbytes / 1e6 / dt


def _foxglove_mb_s(path: Path, lines: list[np.ndarray], n: int, compression: str) -> float:
    """foxglove-sdk's Rust MCAP writer, bare (a reference: it sets sequence and publish time itself)."""
    import foxglove
    from foxglove.mcap import MCAPCompression, MCAPWriteOptions

    comp = {"lz4": MCAPCompression.Lz4, "zstd": MCAPCompression.Zstd, "none": None}[compression]
    ctx = foxglove.Context()
    t0 = time.perf_counter()
    w = foxglove.open_mcap(
        str(path),
        context=ctx,
        allow_overwrite=True,
        writer_options=MCAPWriteOptions(compression=comp, chunk_size=4 << 20),
    )
    ch = foxglove.Channel(
        schemas.TOPIC_LINE,
        message_encoding="protobuf",
        context=ctx,
        schema=foxglove.Schema(name="foxglove.RawImage", encoding="protobuf", data=b""),
    )
    for k in range(n):
        ch.log(
            schemas.raw_image(
                lines[k % len(lines)], "mono16", k, "line_camera"
            ).SerializeToString(),
            log_time=k,
        )
    w.close()
    dt = time.perf_counter() - t0
    return n * lines[0].nbytes / 1e6 / dt


def _python_mcap_mb_s(path: Path, lines: list[np.ndarray], n: int, compression: str) -> float:
    from mcap.writer import CompressionType, Writer
    from mcap_protobuf.schema import register_schema

    kind = {"lz4": CompressionType.LZ4, "zstd": CompressionType.ZSTD, "none": CompressionType.NONE}[
        compression
    ]
    t0 = time.perf_counter()
    with open(path, "wb") as f:
        w = Writer(f, chunk_size=4 << 20, compression=kind)
        w.start()
        ch = w.register_channel(
            schemas.TOPIC_LINE, "protobuf", register_schema(w, schemas.RawImage)
        )
        for k in range(n):
            msg = schemas.raw_image(lines[k % len(lines)], "mono16", k, "line_camera")
            w.add_message(ch, k, msg.SerializeToString(), k, k)
        w.finish()
    dt = time.perf_counter() - t0
    return n * lines[0].nbytes / 1e6 / dt


def _prerender(station, cam) -> None:
    """The sim camera's own pacing, buffer and overrun logic, with lines rendered beforehand: a
    camera exactly as fast as the real one, so only the daemon's path can lose lines."""
    orig = cam._produce
    for lamp in station.world.lamps.values():
        lamp.on = True
    pool = [orig(0.0) for _ in range(8)]
    for lamp in station.world.lamps.values():
        lamp.on = False
    k = iter(range(1 << 30))
    cam._produce = lambda t_mid: pool[next(k) % len(pool)]


def _realtime_capture(
    out: Path, scan_s: float, prerendered: bool = False, config: Path = CONFIG
) -> dict[str, float]:
    """One real-time capture of ``config`` with its scan cut to ``scan_s``; the line figures are
    summed over every head of the station (one for the shipped station)."""
    from drivers.sim.timeloop import run
    from plantfuse_station.acquisition.capture import capture_async
    from plantfuse_station.acquisition.station import build_station

    cfg = load_station(config)
    plan = cfg.capture.model_copy(
        update={"scan_end_mm": cfg.capture.scan_start_mm + scan_s * cfg.capture.scan_speed_mm_s}
    )
    cfg = cfg.model_copy(update={"capture": plan})
    station = build_station(cfg)
    cam = station.line_camera
    render_s: list[float] = []
    orig = cam._produce

    def produce(t_mid):
        t0 = time.perf_counter()
        r = orig(t_mid)
        render_s.append(time.perf_counter() - t0)
        return r

    cam._produce = produce
    if prerendered:
        for head in station.heads():
            _prerender(station, head.line_camera)
    wall: dict[str, float] = {}

    async def main():
        t0 = time.perf_counter()
        res = await capture_async(cfg, "bench", out, process=False, station=station)
        wall["s"] = time.perf_counter() - t0
        return res

    with timed_phases() as phases:
        res = run(main(), virtual=False)
    o = res.outcome
    warmup = max(lc.warmup_s for lc in cfg.devices.lights)
    span = plan.scan_end_mm - plan.scan_start_mm
    travel_s = span / plan.scan_speed_mm_s + span / (
        plan.return_speed_mm_s or cfg.devices.stage.max_speed_mm_s
    )
    capture_s = (o.ended_ns - o.started_ns) / 1e9
    # a several-head capture's ``heads`` holds every head's accounting, the primary's first
    per_head = list(o.heads.values()) or [
        {k: getattr(o, k) for k in ("lines_expected", "lines_recorded", "lines_lost", "lines_late")}
    ]

    def total(key: str) -> float:
        return float(sum(h.get(key, 0) for h in per_head))

    return {
        "outcome_ok": float(o.outcome == "completed"),
        "heads": float(len(per_head)),
        "lines_expected": total("lines_expected"),
        "lines_recorded": total("lines_recorded"),
        "lines_lost": total("lines_lost"),
        "lines_late": total("lines_late"),
        "capture_wall_s": capture_s,
        "capture_overhead_ratio": (capture_s - warmup) / travel_s,
        "stage_travel_s": travel_s,
        "sim_line_render_ms": 1e3 * float(np.median(render_s)) if render_s else float("nan"),
        "recorder_stalls": float(o.recorder.get("stalls", 0)),
        **{f"phase_{k}_s": v for k, v in phases.wall_s.items()},
        **{f"phase_{k}_cpu_s": v for k, v in phases.cpu_s.items()},
    }


def _burners(n: int) -> list[subprocess.Popen]:
    """``n`` CPU-bound processes (a busy loop each), to be ended with :func:`_stop`."""
    return [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(n)]


def _stop(procs: list[subprocess.Popen]) -> None:
    for p in procs:
        p.kill()
    for p in procs:
        p.wait()


def run(quick: bool = False, load: int = 2, smoke: bool = False) -> list[Figure]:
    """``smoke``: 30 lines per writer, 1 s real-time segments, one load process."""
    cfg = load_station(CONFIG)
    comp = cfg.storage.compression
    n = 30 if smoke else 180 if quick else 600  # 0.5 s / 3 s / 10 s of camera data
    if smoke:
        load = min(load, 1)
    quick = quick or smoke
    scan_s = 1.0 if smoke else 3.0 if quick else 10.0
    tmp = Path(tempfile.mkdtemp(prefix="bench-daemon-"))
    try:
        lines = _lines(cfg)
        ours = max(_recorder_mb_s(tmp / f"rec{k}.mcap", lines, n, cfg, comp) for k in range(2))
        bare = max(_bare_mb_s(tmp / f"bare{k}.mcap", lines, n, comp) for k in range(2))
        py = max(_python_mcap_mb_s(tmp / f"py{k}.mcap", lines, n, comp) for k in range(2))
        fox = max(_foxglove_mb_s(tmp / f"fox{k}.mcap", lines, n, comp) for k in range(2))
        figs = [
            Figure("recorder_mb_s", ours, "MB/s"),
            Figure("bare_writer_mb_s", bare, "MB/s"),
            Figure("python_mcap_bare_mb_s", py, "MB/s"),
            Figure("foxglove_sdk_bare_mb_s", fox, "MB/s"),
            Figure("camera_line_rate_mb_s", LINE_RATE_MB_S, "MB/s"),
            Figure("recorder_throughput_ratio_to_line_rate", ours / LINE_RATE_MB_S, "x"),
            Figure("recorder_ratio_to_bare_writer", ours / bare, "x"),
            Figure("recorder_ratio_to_python_mcap", ours / py, "x"),
        ]
        if not quick:
            z = _recorder_mb_s(tmp / "zstd.mcap", lines, n, cfg, "zstd")
            figs.append(Figure("recorder_zstd_ratio_to_line_rate", z / LINE_RATE_MB_S, "x"))
        for p in tmp.glob("*.mcap"):
            p.unlink()
        rt = _realtime_capture(tmp, scan_s)
        for p in tmp.glob("*.mcap"):
            p.unlink()
        pre = _realtime_capture(tmp, scan_s, prerendered=True)
        for p in tmp.glob("*.mcap"):
            p.unlink()
        burners = _burners(load)
        try:
            loaded = _realtime_capture(tmp, scan_s, prerendered=True)
        finally:
            _stop(burners)
        figs += [
            Figure("realtime_scan_s", scan_s, "s"),
            Figure("lines_expected", rt["lines_expected"], "lines"),
            Figure("lines_recorded", rt["lines_recorded"], "lines"),
            Figure("lines_lost", rt["lines_lost"], "lines"),
            Figure("lines_late", rt["lines_late"], "lines"),
            Figure("recorder_stalls", rt["recorder_stalls"], ""),
            Figure("sim_line_render_ms", rt["sim_line_render_ms"], "ms"),
            Figure("capture_wall_s", rt["capture_wall_s"], "s"),
            Figure("stage_travel_s", rt["stage_travel_s"], "s"),
            Figure("capture_overhead_ratio", rt["capture_overhead_ratio"], "x"),
            Figure("capture_completed", rt["outcome_ok"], ""),
            *[Figure(k, v, "s") for k, v in rt.items() if k.startswith("phase_")],
            Figure("prerendered_lines_recorded", pre["lines_recorded"], "lines"),
            Figure("prerendered_lines_lost", pre["lines_lost"], "lines"),
            Figure("prerendered_capture_overhead_ratio", pre["capture_overhead_ratio"], "x"),
            Figure("load_processes", float(load), ""),
            Figure("lines_expected_under_load", loaded["lines_expected"], "lines"),
            Figure("lines_lost_under_load", loaded["lines_lost"], "lines"),
            Figure("lines_late_under_load", loaded["lines_late"], "lines"),
            Figure("capture_overhead_ratio_under_load", loaded["capture_overhead_ratio"], "x"),
        ]
        for p in tmp.glob("*.mcap"):
            p.unlink()
        # issue 25 item 5: two full-size heads (2 x 54.6 MB/s at 60 Hz) on one recorder
        two = _realtime_capture(tmp, scan_s, prerendered=True, config=TWO_HEADS)
        figs += [
            Figure("two_heads_heads", two["heads"], ""),
            Figure("two_heads_lines_expected", two["lines_expected"], "lines"),
            Figure("two_heads_lines_recorded", two["lines_recorded"], "lines"),
            Figure("two_heads_lines_lost", two["lines_lost"], "lines"),
            Figure("two_heads_lines_late", two["lines_late"], "lines"),
            Figure("two_heads_capture_completed", two["outcome_ok"], ""),
            Figure(
                "recorder_throughput_ratio_to_two_heads_line_rate",
                ours / (2 * LINE_RATE_MB_S),
                "x",
            ),
        ]
        return figs
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
