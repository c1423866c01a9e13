"""Capture of the hemisphere references at the rig positions (001_..., Experimental setup and
Fig. 1A) and assembly of the reference model's training set.

Sequence: a dark frame with every lamp off (the dark level the model's rates are measured
above), lamps on and warmed up, then for each rig position: move the rig (the sim places the
hemispheres; a real rig is moved by the operator, who confirms), average the depth frames,
take the spectral frame with auto-exposure (the integration is shortened until the brightest
pixel is below ``target_fraction`` of full scale: a saturated Teflon pixel carries no
information), and extract the samples off the event loop.

Pushbroom station (:func:`capture_pushbroom_references`): every rig position is a full capture
through the capture sequence (depth while still, then the scan), recorded to MCAP like any
other, replayed with :func:`plantfuse_station.recordings.replay.load_capture` and turned into samples by
:func:`calibration.reference_data.pushbroom_reference_samples` with the station calibration (the
same projection the fusion stage uses). The dark level is the median of lines taken with every
lamp off.
"""

from __future__ import annotations

import asyncio
import logging
from dataclasses import dataclass, field
from typing import Any, Callable, Protocol

import numpy as np

import shutil
import tempfile
from pathlib import Path

from calibration.model import PushbroomCalibration
from calibration.reference_data import pushbroom_reference_samples, snapshot_reference_samples
from calibration.reference_model import ReferenceDataset
from drivers.geometry import PinholeIntrinsics, Pose

from plantfuse_station.geometry import StationGeometry
from plantfuse_station.acquisition.station import Station

log = logging.getLogger(__name__)


class ReferenceRig(Protocol):
    positions: int

    async def move_to(self, index: int) -> dict[str, Any]: ...


class OperatorRig:
    """A manual rig: the operator moves the hemispheres and presses Enter (read off the loop)."""

    def __init__(self, positions: int, prompt: Callable[[str], str] = input) -> None:
        self.positions = positions
        self.prompt = prompt

    async def move_to(self, index: int) -> dict[str, Any]:
        loop = asyncio.get_running_loop()
        await loop.run_in_executor(
            None, self.prompt, f"place the references at rig position {index} and press Enter"
        )
        return {"index": index}


@dataclass
class CaptureReport:
    positions: list[dict[str, Any]] = field(default_factory=list)
    dark_dn: np.ndarray | None = None


async def depth_average(station: Station, frames: int):
    """The per-pixel mean of ``frames`` depth frames (NaN where half of them or fewer saw the pixel)
    and the last frame's intrinsics."""
    acc = None
    cnt = None
    last = None
    for _ in range(frames):
        f = await station.depth.capture()
        last = f
        d = f.depth_mm.astype(float)  # a copy: invalid pixels are zeroed in place
        ok = np.isfinite(d)
        d[~ok] = 0.0
        if acc is None or cnt is None:
            acc, cnt = d, ok.astype(int)
        else:
            acc += d
            cnt += ok
    assert last is not None and acc is not None and cnt is not None
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(cnt > frames // 2, acc / np.maximum(cnt, 1), np.nan).astype(np.float32)
    return mean, last.intrinsics


async def auto_exposure(
    station: Station,
    integration_ms: float,
    max_dn: int,
    target_fraction: float,
    dark: np.ndarray,
    tries: int = 4,
):
    """A snapshot frame whose brightest pixels stay below ``target_fraction`` of ``max_dn``: the
    integration time is shortened up to ``tries`` times while the 99.99th percentile is above it."""
    cam = station.snapshot_camera
    assert cam is not None
    for _ in range(tries):
        frame = await cam.capture(integration_ms)
        peak = float(np.percentile(frame.cube.max(axis=2), 99.99))
        if peak < target_fraction * max_dn or integration_ms < 0.05:
            return frame
        signal = max(peak - float(dark.max()), 1.0)
        integration_ms *= max(0.05, 0.9 * (target_fraction * max_dn - float(dark.max())) / signal)
    return frame


@dataclass
class _Samples:
    """The samples gathered per rig position: light-field features (and their names), rates and
    the position each sample came from."""

    feats: list[np.ndarray] = field(default_factory=list)
    rates: list[np.ndarray] = field(default_factory=list)
    groups: list[np.ndarray] = field(default_factory=list)
    names: list[str] = field(default_factory=list)

    def add(self, s: Any, position: int) -> None:
        self.names = s.light_field.names
        self.feats.append(s.light_field.features)
        self.rates.append(s.rate)
        self.groups.append(np.full(len(s.rate), position))


def _dataset(
    cfg,
    geometry: StationGeometry,
    samples: _Samples,
    wl: np.ndarray | None,
    dark: np.ndarray,
    n_positions: int,
    hint: str,
) -> ReferenceDataset:
    """The training set of the samples gathered per rig position; ValueError with ``hint`` when
    there is none."""
    if not samples.feats or sum(len(f) for f in samples.feats) == 0 or wl is None:
        raise ValueError(f"no reference samples were captured: {hint}")
    refl = geometry.reference_material.at(wl)
    return ReferenceDataset(
        np.concatenate(samples.feats),
        samples.names,
        np.concatenate(samples.rates),
        wl,
        np.concatenate(samples.groups),
        dark,
        refl,
        {
            "station_id": cfg.station_id,
            "family": cfg.family,
            "positions": n_positions,
            "reference_material": geometry.reference_material.name,
        },
    )


def _snapshot_views(
    geometry: StationGeometry,
    spectral_in_depth: Pose | None,
    spectral_intrinsics: PinholeIntrinsics | None,
) -> tuple[Pose, Pose, PinholeIntrinsics | None]:
    """(snapshot camera pose, depth pose, snapshot intrinsics or None: the frames' own): the
    geometry file's, or the fitted registration model and calibrated lens where given."""
    spec_pose, depth_pose = geometry.spectral_pose(), geometry.depth_pose()
    if spectral_in_depth is not None:
        spec_pose = depth_pose.compose(spectral_in_depth)
    spec_intr = (
        geometry.spectral_camera.intrinsics.to_intrinsics()
        if geometry.spectral_camera and geometry.spectral_camera.intrinsics
        else None
    )
    if spectral_intrinsics is not None:
        spec_intr = spectral_intrinsics
    return spec_pose, depth_pose, spec_intr


async def _snapshot_dark_then_lamps(
    station: Station, integration_ms: float
) -> tuple[np.ndarray, np.ndarray]:
    """The snapshot camera's dark level (median DN per band, every lamp off) and its wavelengths;
    then every lamp on and warmed up."""
    cam = station.snapshot_camera
    assert cam is not None
    for light in station.lights:
        await light.set_on(False)
    dark_frame = await cam.capture(integration_ms)
    dark = np.median(dark_frame.cube.reshape(-1, dark_frame.cube.shape[2]), axis=0).astype(float)
    for light, _ in zip(station.lights, station.config.devices.lights):
        await light.set_on(True)
    await asyncio.sleep(max(lcfg.warmup_s for lcfg in station.config.devices.lights))
    return dark, np.asarray(dark_frame.wavelengths_nm, float)


@dataclass(frozen=True)
class _SnapshotSetup:
    """What every rig position of a snapshot reference capture uses."""

    spectral_pose: Pose
    depth_pose: Pose
    spectral_intrinsics: PinholeIntrinsics | None  # None: each frame's own
    lamps_mm: Any
    integration_ms: float
    max_dn: int
    target_fraction: float
    dark: np.ndarray


async def _snapshot_position(station: Station, setup: _SnapshotSetup) -> tuple[Any, float]:
    """The reference samples at the rig's current position: the mean depth frame, one snapshot
    exposed to ``target_fraction`` of full scale; and the exposure used (ms)."""
    depth, dintr = await depth_average(station, station.config.capture.depth_frames)
    frame = await auto_exposure(
        station, setup.integration_ms, setup.max_dn, setup.target_fraction, setup.dark
    )
    intr = setup.spectral_intrinsics or frame.intrinsics
    s = await asyncio.get_running_loop().run_in_executor(
        None,
        lambda: snapshot_reference_samples(
            depth,
            dintr,
            setup.depth_pose,
            frame.cube,
            intr,
            setup.spectral_pose,
            setup.lamps_mm,
            frame.exposure_ms,
            setup.dark,
            setup.max_dn,
        ),
    )
    return s, frame.exposure_ms


async def capture_snapshot_references(
    station: Station,
    geometry: StationGeometry,
    rig: ReferenceRig,
    positions: list[int] | None = None,
    target_fraction: float = 0.8,
    spectral_in_depth: Pose | None = None,
    spectral_intrinsics: PinholeIntrinsics | None = None,
) -> tuple[ReferenceDataset, CaptureReport]:
    """Capture the references at ``positions`` (default: every rig position) with a connected
    snapshot ``station``; returns the training set and a per-position report.

    ``spectral_in_depth`` (snapshot camera -> RGB-D frame: the registration camera model, fitted
    from data) and ``spectral_intrinsics`` (its calibrated lens) replace the geometry file's
    surveyed snapshot pose and nominal intrinsics when given."""
    cfg, cam = station.config, station.snapshot_camera
    if cam is None or cfg.devices.snapshot_camera is None:
        raise ValueError(
            f"station {cfg.station_id!r} has no snapshot camera; reference capture needs one"
        )
    scfg = cfg.devices.snapshot_camera
    spec_pose, depth_pose, spec_intr = _snapshot_views(
        geometry, spectral_in_depth, spectral_intrinsics
    )
    positions = list(range(rig.positions)) if positions is None else list(positions)
    report = CaptureReport()
    dark, wl = await _snapshot_dark_then_lamps(station, scfg.integration_ms)
    report.dark_dn = dark
    setup = _SnapshotSetup(
        spec_pose,
        depth_pose,
        spec_intr,
        geometry.lamp_positions(cfg)[1],
        scfg.integration_ms,
        (1 << scfg.bit_depth) - 1,
        target_fraction,
        dark,
    )
    samples = await _sample_snapshot_positions(station, rig, positions, setup, report)
    ds = _dataset(
        cfg,
        geometry,
        samples,
        wl,
        dark,
        len(positions),
        "are the hemispheres in view of both cameras?",
    )
    return ds, report


async def _sample_snapshot_positions(
    station: Station,
    rig: ReferenceRig,
    positions: list[int],
    setup: _SnapshotSetup,
    report: CaptureReport,
) -> _Samples:
    """The references' samples at every rig position in turn (each position's counts into
    ``report``); the lamps off at the end, whatever happens."""
    assert station.depth is not None
    samples = _Samples()
    # the references are sampled from the depth and the spectral frame: the RGB-D colour image
    # is not used, so the sensor leaves it out where it can (the simulator then skips its render)
    color_was = await station.depth.set_color_enabled(False)
    try:
        for k in positions:
            where = await rig.move_to(k)
            s, exposure_ms = await _snapshot_position(station, setup)
            samples.add(s, k)
            report.positions.append({**where, "integration_ms": exposure_ms, **s.counts})
            log.info("rig position %d: %d samples at %.2f ms", k, s.counts["samples"], exposure_ms)
    finally:
        await station.depth.set_color_enabled(color_was)
        for light in station.lights:
            await light.set_on(False)
    return samples


async def _dark_lines(station: Station, lines: int = 24) -> np.ndarray:
    """Median DN per band of ``lines`` lines with every lamp off (the line camera's dark level)."""
    cam = station.line_camera
    assert cam is not None
    for light in station.lights:
        await light.set_on(False)
    got = []
    await cam.start()
    try:
        async for line in cam.lines(timeout=2.0):
            got.append(np.asarray(line.data))
            if len(got) >= lines:
                break
    finally:
        await cam.stop()
    return np.median(np.stack(got).reshape(-1, got[0].shape[-1]), axis=0).astype(float)


def _pushbroom_samples(
    mcap: Path,
    calibration: PushbroomCalibration,
    lamps_mm: Any,
    integration_ms: float,
    dark: np.ndarray,
    max_dn: int,
) -> tuple[Any, np.ndarray]:
    """The reference samples of one recorded scan (read back from its MCAP) and its wavelengths."""
    from plantfuse_station.recordings.replay import load_capture

    inputs = load_capture(mcap)
    if inputs.depth is None or inputs.cube is None or inputs.line_positions_mm is None:
        raise RuntimeError(f"{mcap}: reference capture has no depth frame, lines or line positions")
    s = pushbroom_reference_samples(
        inputs.depth.depth_mm,
        calibration,
        float(inputs.depth_stage_position_mm or 0.0),
        inputs.cube,
        inputs.line_positions_mm,
        lamps_mm,
        integration_ms,
        dark,
        max_dn,
    )
    return s, np.asarray(inputs.wavelengths_nm, float)


async def _record_reference_scan(station: Station, k: int, out_dir: Path) -> Path:
    """One recorded capture of the references at rig position ``k`` (no processing); its MCAP."""
    from plantfuse_station.acquisition.capture import run_capture

    result, _ = await run_capture(station, f"reference-{k:02d}", out_dir, process=False)
    if not result.ok or result.mcap_path is None:
        raise RuntimeError(
            f"rig position {k}: reference capture {result.outcome.outcome}: {result.outcome.reason}"
        )
    return result.mcap_path


async def capture_pushbroom_references(
    station: Station,
    geometry: StationGeometry,
    rig: ReferenceRig,
    calibration: PushbroomCalibration,
    positions: list[int] | None = None,
    work_dir: Path | None = None,
    keep_captures: bool = False,
) -> tuple[ReferenceDataset, CaptureReport]:
    """Capture the references at ``positions`` with a connected pushbroom ``station``: one
    recorded scan per rig position (kept in ``work_dir`` when ``keep_captures``)."""
    cfg = station.config
    lcfg = cfg.devices.line_camera
    if station.line_camera is None or lcfg is None:
        raise ValueError(
            f"station {cfg.station_id!r} has no line camera; pushbroom reference capture needs one"
        )
    max_dn = (1 << lcfg.bit_depth) - 1
    integration_ms = float(lcfg.integration_ms)
    _, lamps_mm = geometry.lamp_positions(cfg)
    positions = list(range(rig.positions)) if positions is None else list(positions)
    loop = asyncio.get_running_loop()
    report = CaptureReport()
    dark = await _dark_lines(station)
    report.dark_dn = dark
    own_dir = work_dir is None
    out_dir = Path(tempfile.mkdtemp(prefix="plantfuse-reference-")) if own_dir else Path(work_dir)  # type: ignore[arg-type]
    samples = _Samples()
    wl: np.ndarray | None = None
    try:
        for k in positions:
            where = await rig.move_to(k)
            mcap = await _record_reference_scan(station, k, out_dir)
            s, wl = await loop.run_in_executor(
                None, _pushbroom_samples, mcap, calibration, lamps_mm, integration_ms, dark, max_dn
            )
            if not keep_captures:
                mcap.unlink(missing_ok=True)
            samples.add(s, k)
            report.positions.append({**where, "integration_ms": integration_ms, **s.counts})
            log.info("rig position %d: %d samples", k, s.counts["samples"])
    finally:
        for light in station.lights:
            await light.set_on(False)
        if own_dir and not keep_captures:
            shutil.rmtree(out_dir, ignore_errors=True)
    ds = _dataset(
        cfg, geometry, samples, wl, dark, len(positions), "are the hemispheres in the scanned area?"
    )
    return ds, report
