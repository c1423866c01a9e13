"""The pushbroom line camera on the real pylon SDK (pylon's camera emulation), in real time.

- ``pylon_frame_rate_ratio_to_configured``: frames per second a free-running emulated camera
  (782 x 582 Mono12, the pushbroom frame) delivers through :class:`drivers.pylon.PylonLineCamera`,
  over the rate configured (60 Hz).
- ``pylon_lines_lost`` over a 20 s real-time scan of ``configs/pushbroom.emulated.yaml``
  (``plantfuse capture`` path, software trigger, recording on), with the lines recorded and
  expected beside it.
- ``recorder_ratio_to_bare_writer``: the time the capture recorder
  (:class:`plantfuse_station.acquisition.recorder.Recorder`: queue, writer thread, RawImage encoding, lz4,
  flushes with fsync) takes to write the same emulated lines, over a bare ``mcap`` Writer
  writing their raw bytes with the same chunking and compression (best of 3 each).

Real time on a shared machine: the figures depend on the load, which is printed too.
"""

from __future__ import annotations

import asyncio
import os
import tempfile
import time
from pathlib import Path

from benchmarks.common import Figure, best_of

os.environ["PYLON_CAMEMU"] = str(max(1, int(os.environ.get("PYLON_CAMEMU", "0") or 0)))

CONFIG = Path(__file__).resolve().parents[1] / "configs" / "pushbroom.emulated.yaml"


def _free_run(seconds: float):
    from drivers.pylon import PylonLineCamera
    from plantfuse_station.config import load_station

    cfg = load_station(CONFIG).devices.line_camera
    cfg = cfg.model_copy(update={"trigger": "free_run"})

    async def main():
        cam = PylonLineCamera("line_camera", cfg)
        await cam.connect()
        try:
            await cam.start()
            lines, t0 = [], None
            async for line in cam.lines(timeout=2.0):
                if t0 is None:
                    t0 = time.monotonic()
                lines.append(line)
                if time.monotonic() - t0 >= seconds:
                    break
            elapsed = time.monotonic() - t0
            await cam.stop()
            return lines, elapsed, cam.dropped_lines
        finally:
            await cam.close()

    return asyncio.run(main())


def _scan(seconds: float):
    from plantfuse_station.acquisition.capture import capture_once
    from plantfuse_station.config import load_yaml, parse_station

    data = load_yaml(CONFIG)
    speed = data["capture"]["scan_speed_mm_s"]
    data["capture"].update(scan_start_mm=10.0, scan_end_mm=10.0 + speed * seconds, depth_frames=2)
    for light in data["devices"]["lights"]:
        light["warmup_s"] = 0.5
    cfg = parse_station(data, str(CONFIG))
    with tempfile.TemporaryDirectory() as tmp:
        res = capture_once(cfg, "bench", Path(tmp), process=False, virtual=False)
    return res.outcome


def _recorder_ratio(lines) -> float:
    from mcap.writer import CompressionType, Writer

    from plantfuse_station.acquisition.recorder import Recorder

    def recorder():
        with tempfile.TemporaryDirectory() as tmp:
            rec = Recorder(Path(tmp) / "r.mcap", compression="lz4").open()
            for ln in lines:
                rec.image(
                    "/line_camera/line",
                    ln.data,
                    "mono16",
                    ln.timestamp_ns,
                    ln.timestamp_ns,
                    "line_camera",
                    ln.index,
                )
            rec.close()

    def bare():
        with tempfile.TemporaryDirectory() as tmp:
            with open(Path(tmp) / "b.mcap", "wb") as f:
                w = Writer(f, chunk_size=4 << 20, compression=CompressionType.LZ4)
                w.start()
                sid = w.register_schema("raw", "", b"")
                ch = w.register_channel("/line_camera/line", "application/octet-stream", sid)
                for ln in lines:
                    w.add_message(ch, ln.timestamp_ns, ln.data.tobytes(), ln.timestamp_ns, ln.index)
                w.finish()
                f.flush()
                os.fsync(f.fileno())

    return best_of(recorder) / best_of(bare)


def run(quick: bool = False, smoke: bool = False) -> list[Figure]:
    """``smoke``: 1 s free run, 2 s scan."""
    load0 = os.getloadavg()[0]
    lines, elapsed, dropped = _free_run(1.0 if smoke else 2.0 if quick else 5.0)
    rate = (len(lines) - 1) / elapsed
    scan_s = 2.0 if smoke else 5.0 if quick else 20.0
    o = _scan(scan_s)
    ratio = _recorder_ratio(lines[:300])
    return [
        Figure("pylon_frame_rate_ratio_to_configured", rate / 60.0),
        Figure("pylon_free_run_lines_lost", float(dropped), "lines"),
        Figure("pylon_scan_seconds", scan_s, "s"),
        Figure("pylon_lines_lost", float(o.lines_lost), "lines"),
        Figure("pylon_lines_recorded", float(o.lines_recorded), "lines"),
        Figure("pylon_lines_expected", float(o.lines_expected), "lines"),
        Figure("pylon_lines_late", float(o.lines_late), "lines"),
        Figure("pylon_scan_completed", 1.0 if o.outcome == "completed" else 0.0),
        Figure("recorder_ratio_to_bare_writer", ratio, "x time"),
        Figure("load_average_1min_start", load0),
        Figure("load_average_1min_end", os.getloadavg()[0]),
    ]
