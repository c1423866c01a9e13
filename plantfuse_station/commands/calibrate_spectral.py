"""``plantfuse calibrate spectral --config STATION``: measure the pushbroom spectrograph's smile,
keystone and bad pixels (:mod:`calibration.spectral`) and save them as
``<calibration folder>/<station_id>.spectral.json``, which the fusion stage then applies.

With the station lamps off, the line camera records averaged frames of: nothing (dark), a diffuser
lit by an Hg/Ar line lamp (smile), a diffuser lit by a halogen lamp (flat: dead pixels) and the
halogen behind a comb of narrow slots (keystone). On a simulated station the sim puts each
source in front of the camera; on a real one the operator does and presses Enter. A station with
several heads: every head's line camera in turn (or ``--head NAME``), each saved as
``<station_id>.<head>.spectral.json`` (the primary head keeps ``<station_id>.spectral.json``).
"""

from __future__ import annotations

import argparse
import asyncio
import sys
from typing import Callable

import numpy as np

from calibration.model import CalibrationError

from plantfuse_station.commands._heads import head_output_path, heads_to_calibrate
from plantfuse_station.config import ConfigError, load_station
from plantfuse_station.commands.calibrate import calibrate_group

SOURCES = (
    ("dark", None, "cover the lens (or close the shutter)"),
    ("hg_ar", "hg_ar", "place the Hg/Ar lamp behind the diffuser, filling the slit"),
    ("flat", "flat", "place the halogen lamp behind the diffuser"),
    ("comb", "comb", "put the comb target in front of the lit diffuser"),
)


def register(sub: argparse._SubParsersAction) -> None:
    p = calibrate_group(sub).add_parser(
        "spectral",
        help="measure the pushbroom spectrograph's smile, keystone and bad pixels",
        description=__doc__.split("\n\n")[0] if __doc__ else None,
    )
    p.add_argument("--config", required=True, metavar="STATION", help="pushbroom station file")
    p.add_argument(
        "--out",
        metavar="FILE.json",
        help="default: <calibration folder>/<station_id>.spectral.json (other heads: "
        "<station_id>.<head>.spectral.json); several heads: the primary head's, the others' "
        "beside it",
    )
    p.add_argument("--lines", type=int, default=32, help="lines averaged per source (default 32)")
    p.add_argument(
        "--head",
        metavar="NAME",
        help="a several-head station: only this head (default: every head in turn)",
    )
    p.set_defaults(func=run_spectral)


async def record_sources(
    station, lines: int, prompt: Callable[[str], str] = input, head: str | None = None
) -> dict[str, np.ndarray]:
    """Averaged frames (pixels, bands) of each calibration source, lamps off, seen by head
    ``head``'s line camera (None: the primary one)."""
    cam = station.line_camera
    if head is not None:
        cam = {h.name: h for h in station.heads()}[head].line_camera
    world = station.world
    frames: dict[str, np.ndarray] = {}
    for light in station.lights:
        await light.set_on(False)
    loop = asyncio.get_running_loop()
    for name, source, instruction in SOURCES:
        if world is not None:
            world.calibration_source = source
        else:
            await loop.run_in_executor(None, prompt, f"{instruction}, then press Enter")
        await cam.start()
        acc, n = None, 0
        try:
            async for frame in cam.lines(timeout=2.0):
                data = frame.data.astype(np.float64)
                acc = data if acc is None else acc + data
                n += 1
                if n >= lines:
                    break
        finally:
            await cam.stop()
        if acc is None:
            raise RuntimeError(f"the line camera gave no line of the {name} source")
        frames[name] = (acc / n).astype(np.float32)
    if world is not None:
        world.calibration_source = None
    return frames


def measure(
    frames: dict[str, np.ndarray], station_id: str, wavelengths_nm: np.ndarray, source: str
):
    """Smile, keystone and bad pixels from the recorded sources. A displacement whose largest
    size over the frame is not above two of its standard uncertainties (the delete-one-line
    jackknife: :func:`calibration.spectral.coefficient_covariance`) is not significant: it is
    kept in the metrics as measured, and not applied (its coefficients are zero)."""
    from calibration.spectral import (
        SpectralCalibration,
        bad_pixel_map,
        fill_bad_pixels,
        measure_keystone,
        measure_smile,
    )

    bad = bad_pixel_map(frames["dark"], frames["flat"])
    # dead and hot pixels would pull the lines' and the slots' centroids: their neighbours stand in
    dark = fill_bad_pixels(frames["dark"], bad)
    smile, sm = measure_smile(fill_bad_pixels(frames["hg_ar"], bad), dark, wavelengths_nm)
    keystone, km = measure_keystone(fill_bad_pixels(frames["comb"], bad), dark)
    for coef, m in ((smile, sm), (keystone, km)):
        m["measured_coef"] = [float(c) for c in coef]
        # below its uncertainty: not applied; an uncertainty that cannot be estimated (too few
        # lines or slots) says nothing against the measurement: applied, with a warning
        unknown = m.get("effect_sigma_bands", m.get("effect_sigma_px")) is None
        m["applied"] = bool(m["significant"]) or unknown
        m["uncertainty_unknown"] = unknown
        if not m["applied"]:
            coef[:] = 0.0
    pixels, bands = dark.shape
    return SpectralCalibration(
        station_id,
        pixels,
        bands,
        smile,
        keystone,
        bad,
        source=source,
        metrics={"smile": sm, "keystone": km, "bad_pixels": int(len(bad))},
    )


def describe(cal) -> list[str]:
    """One line per displacement: its size with its uncertainty, the fit RMS, applied or not."""
    out = []
    for name, unit, what in (("smile", "bands", "lines"), ("keystone", "px", "slots")):
        m = cal.metrics[name]
        n = len(m["lines_nm"]) if name == "smile" else m["slots"]
        at = m["effect_at"]
        verdict = (
            "applied (WARNING: its uncertainty could not be estimated)"
            if m.get("uncertainty_unknown")
            else "applied"
            if m["applied"]
            else "NOT significant (below 2 uncertainties): not applied"
        )
        sd = m[f"effect_sigma_{unit}"]
        sd_text = f"{sd:.3f}" if sd is not None else "? (too few lines to estimate it)"
        out.append(
            f"{name}: {m[f'effect_{unit}']:+.3f} +- {sd_text} {unit} at pixel "
            f"{at['pixel']:.0f}, band {at['band']:.0f} ({n} {what}, fit RMS {m[f'rms_{unit}']:.3f}): {verdict}"
        )
    return out


def run_spectral(args: argparse.Namespace) -> int:
    from plantfuse_station.acquisition.station import build_station, run_on_station_clock

    try:
        cfg = load_station(args.config)
    except ConfigError as e:
        print(e, file=sys.stderr)
        return 2
    if cfg.devices.line_camera is None:
        print(
            f"{args.config}: station {cfg.station_id!r} has no line camera; the spectral calibration is for "
            "pushbroom stations",
            file=sys.stderr,
        )
        return 2
    multi = cfg.devices.multi_head
    heads, problem = heads_to_calibrate(cfg, args.head)
    if problem:
        print(problem, file=sys.stderr)
        return 2
    station = build_station(cfg)

    async def go():
        async with station.connected():
            return [await record_sources(station, max(1, args.lines), head=h) for h in heads]

    recorded = run_on_station_clock(cfg, go())
    for head, frames in zip(heads, recorded):
        code = _save_spectral(args, cfg, head if multi else None, frames, len(heads) > 1)
        if code:
            return code
    return 0


def _save_spectral(
    args: argparse.Namespace, cfg, head: str | None, frames, several: bool = False
) -> int:
    """Measure one head's spectral calibration from its recorded sources and save it."""
    from plantfuse_station.geometry import default_output, keep_previous, spectral_calibration_path

    out = head_output_path(args.out, cfg, head, several, spectral_calibration_path)
    if not args.out:
        out, note = default_output(cfg, out)
        if note:
            print(note)
    what = f" --head {head}" if head is not None else ""
    label = f"head {head}: " if head is not None else ""
    lcfg = cfg.for_head(head).devices.line_camera if head is not None else cfg.devices.line_camera
    wl = lcfg.bands.wavelengths()
    try:
        cal = measure(
            frames,
            cfg.station_id,
            wl,
            f"plantfuse calibrate spectral{what}, {args.lines} lines per source",
        )
        if head is not None:
            cal.metrics["head"] = head
        from calibration.provenance import make_provenance
        from plantfuse_station import __version__

        cal.provenance = make_provenance(
            f"plantfuse calibrate spectral --config {args.config}{what} --lines {args.lines}",
            cfg.model_dump_json(),
            __version__,
            created_utc=cal.created_utc,
        )
    except CalibrationError as e:
        print(f"{label}spectral calibration failed: {e}", file=sys.stderr)
        return 1
    for line in describe(cal):
        print(label + line)
    print(f"{label}{len(cal.bad_pixels)} bad pixels")
    for name in ("smile", "keystone"):
        if not cal.metrics[name]["applied"]:
            print(
                f"warning: {label}the {name} is below its uncertainty; the fusion will not correct it",
                file=sys.stderr,
            )
    kept = keep_previous(out)
    if kept:
        print(f"previous kept: {kept}")
    cal.save(out)
    print(f"{label}spectral calibration saved: {out}")
    return 0
