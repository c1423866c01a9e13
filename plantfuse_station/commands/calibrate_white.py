"""``plantfuse calibrate white --config STATION``: record the pushbroom camera's white reference
(a flat PTFE panel under the line, lamps on and warmed up) and its dark frame, and save the
per-pixel, per-band flat field (:mod:`calibration.white`) as
``<calibration folder>/<station_id>.white.npz``, which the fusion stage then applies.

Per session or on a schedule (OpenHSI / Specim practice); a capture's preflight warns when it is
older than ``calibration.max_age_days.white``. A station with several heads: every head's line
camera in turn (or ``--head NAME``), each saved as ``<station_id>.<head>.white.npz`` (the primary
head keeps ``<station_id>.white.npz``), so each head's fusion finds its own. On a simulated station the sim lays its PTFE panel
on the platform; on a real one the operator does and presses Enter. The integration time is the
capture's, shortened if the panel would saturate (the flat field is relative, so the signal per
ms is what is kept).
"""

from __future__ import annotations

import argparse
import asyncio
import sys
from pathlib import Path
from typing import Callable

import numpy as np

from calibration.model import CalibrationError

from plantfuse_station import __version__
from plantfuse_station.commands._heads import head_output_path, heads_to_calibrate
from plantfuse_station.config import ConfigError, StationConfig, load_station
from plantfuse_station.commands.calibrate import calibrate_group

SETTLE_S = 0.3  # lamp filament glow after switching off
PEAK_FRACTION = 0.85  # the panel's brightest sample may reach this fraction of full scale


def register(sub: argparse._SubParsersAction) -> None:
    p = calibrate_group(sub).add_parser(
        "white",
        help="record the pushbroom camera's white reference (flat field) from a PTFE panel",
        description=__doc__.split("\n\n")[0] if __doc__ else None,
    )
    p.add_argument("--config", required=True, metavar="STATION", help="pushbroom station file")
    p.add_argument(
        "--out",
        metavar="FILE.npz",
        help="default: <calibration folder>/<station_id>.white.npz (other heads: "
        "<station_id>.<head>.white.npz); several heads: the primary head's, the others' beside it",
    )
    p.add_argument(
        "--head",
        metavar="NAME",
        help="a several-head station: only this head (default: every head in turn)",
    )
    p.add_argument(
        "--lines", type=int, help="lines averaged per frame (default calibration.white_lines)"
    )
    p.add_argument(
        "--panel-reflectance",
        type=float,
        default=0.99,
        help="the panel's reflectance (sintered PTFE: 0.99; default)",
    )
    p.set_defaults(func=run_white)


async def _average(cam, lines: int) -> tuple[np.ndarray, float]:
    """Mean frame (pixels, bands) of ``lines`` lines and the largest saturated fraction seen."""
    await cam.start()
    acc, n, sat = None, 0, 0.0
    try:
        async for frame in cam.lines(timeout=2.0):
            data = frame.data.astype(np.float64)
            acc = data if acc is None else acc + data
            sat = max(sat, float(frame.saturated_fraction))
            n += 1
            if n >= lines:
                break
    finally:
        await cam.stop()
    if acc is None:
        raise RuntimeError(f"{cam.name} gave no line")
    return (acc / n).astype(np.float32), sat


async def record_white(
    station,
    cfg: StationConfig,
    lines: int,
    prompt: Callable[[str], str] = input,
    head: str | None = None,
) -> tuple[np.ndarray, np.ndarray, float]:
    """(white, dark, integration_ms): averaged frames of the lit panel and of no light, seen by
    head ``head``'s line camera (None: the primary one)."""
    from plantfuse_station.config import PushbroomPlan

    cam, lcfg, plan = station.line_camera, cfg.devices.line_camera, cfg.capture
    if head is not None:
        by_name = {h.name: h for h in station.heads()}
        cam = by_name[head].line_camera
        lcfg = cfg.for_head(head).devices.line_camera
    assert lcfg is not None and isinstance(plan, PushbroomPlan)
    loop = asyncio.get_running_loop()
    for light in station.lights:
        await light.set_on(False)
    if station.stage is not None:
        await station.stage.move_to(
            (plan.scan_start_mm + plan.scan_end_mm) / 2, wait=True, timeout=60.0
        )
    if station.world is None:
        await loop.run_in_executor(
            None,
            prompt,
            "lay the PTFE white panel flat on the platform under the line camera, then press Enter",
        )
    for light in station.lights:
        await light.set_on(True)
    await asyncio.sleep(max((lc.warmup_s for lc in cfg.devices.lights), default=0.0))
    await cam.set_trigger("internal")
    t_ms = float(lcfg.integration_ms)
    for _ in range(4):
        await cam.configure(lcfg.frame_rate_hz, t_ms)
        white, sat = await _average(cam, lines)
        peak = float(white.max())
        if sat == 0.0 and peak <= PEAK_FRACTION * cam.max_dn:
            break
        t_ms *= 0.8 * PEAK_FRACTION * cam.max_dn / max(peak, 1.0)
    else:
        raise CalibrationError(f"the white panel saturates {cam.name} even at {t_ms:.3f} ms")
    if lcfg.shutter:
        await cam.set_shutter(True)
    else:
        for light in station.lights:
            await light.set_on(False)
    await asyncio.sleep(SETTLE_S)
    try:
        dark, _ = await _average(cam, lines)
    finally:
        if lcfg.shutter:
            await cam.set_shutter(False)
    for light in station.lights:
        await light.set_on(False)
    return white, dark, t_ms


def white_reference(
    cfg: StationConfig,
    white: np.ndarray,
    dark: np.ndarray,
    integration_ms: float,
    panel_reflectance: float,
    command: str,
    head: str | None = None,
):
    from calibration.provenance import make_provenance
    from calibration.white import WhiteReference, measure_white

    rate, gain, dead, metrics = measure_white(white, dark, integration_ms)
    return WhiteReference(
        cfg.station_id,
        rate,
        gain,
        dead,
        integration_ms,
        panel_reflectance,
        make_provenance(command, cfg.model_dump_json(), __version__),
        metrics,
        head,
    )


def run_white(args: argparse.Namespace) -> int:
    from plantfuse_station.geometry import default_output, keep_previous, white_reference_path
    from plantfuse_station.acquisition.station import (
        build_station,
        is_simulated,
        run_on_station_clock,
        simulated_scene,
    )

    try:
        cfg = load_station(args.config)
    except ConfigError as e:
        print(e, file=sys.stderr)
        return 2
    if cfg.devices.line_camera is None or cfg.family != "pushbroom":
        print(
            f"{args.config}: station {cfg.station_id!r} is not a pushbroom station; the white reference is "
            "for its line camera",
            file=sys.stderr,
        )
        return 2
    if not 0 < args.panel_reflectance <= 1:
        print(
            f"--panel-reflectance must be in (0, 1], got {args.panel_reflectance}", file=sys.stderr
        )
        return 2
    lines = max(1, args.lines or cfg.calibration.white_lines)
    multi = cfg.devices.multi_head
    heads, problem = heads_to_calibrate(cfg, args.head)
    if problem:
        print(problem, file=sys.stderr)
        return 2
    station = build_station(simulated_scene(cfg, "white_panel") if is_simulated(cfg) else cfg)

    async def go():
        async with station.connected():
            return [await record_white(station, cfg, lines, head=h) for h in heads]

    try:
        recorded = run_on_station_clock(cfg, go())
    except (CalibrationError, RuntimeError) as e:
        print(f"white reference failed: {e}", file=sys.stderr)
        return 1
    for head, (white, dark, t_ms) in zip(heads, recorded):
        out = head_output_path(args.out, cfg, head, len(heads) > 1, white_reference_path)
        if not args.out:
            out, note = default_output(cfg, out)
            if note:
                print(note)
        what = f" --head {head}" if head is not None and multi else ""
        try:
            ref = white_reference(
                cfg,
                white,
                dark,
                t_ms,
                args.panel_reflectance,
                f"plantfuse calibrate white --config {args.config}{what}, {lines} lines per frame",
                head if multi else None,
            )
        except CalibrationError as e:
            print(f"white reference{what} failed: {e}", file=sys.stderr)
            return 1
        previous_note = compare_with_previous(ref, out)
        m = ref.metrics
        label = f"head {head}: " if multi else ""
        print(
            f"{label}white reference: {lines} lines at {t_ms:.2f} ms, panel peak "
            f"{m['panel_peak_dn']:.0f} DN; pixel response spread {100 * m['prnu_rms']:.2f} % RMS, "
            f"{m['dead_pixels']} dead pixels, {m['weak_bands']} bands too weak for a per-pixel gain"
        )
        if previous_note:
            print(previous_note)
        kept = keep_previous(out)
        if kept:
            print(f"previous kept: {kept}")
        ref.save(out)
        print(f"{label}white reference saved: {out}")
    return 0


def compare_with_previous(ref, path: Path) -> str:
    """The lamps' output against the white reference ``path`` holds (the one being replaced): the
    panel's median signal per ms, ratio new / old (halogen lamps age: a few % per few hundred
    hours; the reference model was trained with the lamps as they were then). '' without one;
    the ratio also goes into ``ref.metrics``."""
    from calibration.white import load_white_reference

    if not path.exists():
        return ""
    try:
        old = load_white_reference(path, ref.station_id, ref.pixels, ref.bands, head=ref.head)
    except CalibrationError as e:
        return f"previous white reference not compared: {e}"
    live = ~(ref.dead_mask() | old.dead_mask()) & (old.rate > 0)
    ratio = float(np.median(ref.rate[live] / old.rate[live])) if live.any() else float("nan")
    ref.metrics["output_vs_previous"] = ratio
    ref.metrics["previous_created_utc"] = old.created_utc
    return (
        f"lamp output {100 * (ratio - 1):+.1f} % against the previous white reference ({old.created_utc}); "
        f"past a few %, retrain the reference model (`plantfuse calibrate reference`)"
    )
