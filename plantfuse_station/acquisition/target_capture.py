"""Images of the area-camera calibration target in several poses (OpenCV's
camera calibration: a chessboard seen in 10-20 poses).

For each pose the holder moves the target (the sim places it; on a real station the operator
holds it and presses Enter), and the camera takes one image: the snapshot camera's band-mean
image, the RGB-D's colour image (grey) or the ToF's IR amplitude image, lamps on. The images go
to :mod:`calibration.intrinsics`; nothing here knows where the target is.

The RGB-D colour camera (``camera`` ``color``, or ``depth`` on an RGB-D station) takes its target
views with its auto-exposure (:meth:`drivers.base.DepthSensor.set_color_exposure`; the fixed
exposure of a capture clips a white board lit from close by): each pose's image is the first whose
exposure has settled (within ``AE_SETTLED`` of the frame before, at most ``AE_FRAMES`` frames),
and the exposure it had before is set again afterwards. A sensor without that control keeps its
own exposure.
"""

from __future__ import annotations

import asyncio
from contextlib import asynccontextmanager
from typing import Any, AsyncIterator, Callable, Protocol

import numpy as np

from drivers.base import DepthFrame
from drivers.errors import DeviceFault
from drivers.geometry import PinholeIntrinsics
from plantfuse_station.acquisition.station import Station

AE_FRAMES = 8  # colour frames a pose may take for the auto-exposure to settle
AE_SETTLED = 0.05  # relative change of exposure from one frame to the next that counts as settled


class TargetHolder(Protocol):
    positions: int

    async def move_to(self, index: int) -> dict[str, Any]: ...


class OperatorHolder:
    """The operator holds the target in pose ``index`` and presses Enter (read off the loop)."""

    def __init__(
        self, positions: int, prompt: Callable[[str], str] = input, hint: str = ""
    ) -> None:
        self.positions = positions
        self.prompt = prompt
        self.hint = hint  # what else the poses need (a camera pair: near and far)

    async def move_to(self, index: int) -> dict[str, Any]:
        loop = asyncio.get_running_loop()
        await loop.run_in_executor(
            None,
            self.prompt,
            f"hold the target in pose {index + 1} of {self.positions} "
            f"(tilted, reaching another part of the image{self.hint}) and press Enter",
        )
        return {"index": index}


def grey(image: np.ndarray) -> np.ndarray:
    """An 8-bit grey image (percentile-stretched) of a camera image: (H, W), (H, W, 3) colour or
    (H, W, bands) cube. An 8-bit colour image is sRGB-encoded (RGB-D sensors deliver it so) and is
    linearised first: the corner finder's saddle model assumes intensity linear in the light, and
    the gamma skews every blurred edge toward the dark side (on the sim's 90-degree colour lens,
    16 views: the fitted focal length 0.4-0.5 % off the truth with the gamma, 0.03-0.3 % without)."""
    a = np.asarray(image, float)
    if a.ndim == 3 and a.shape[2] == 3 and np.asarray(image).dtype == np.uint8:
        c = a / 255.0
        a = np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)
    if a.ndim == 3:
        a = a.mean(axis=2)
    a = np.nan_to_num(a, nan=0.0)
    lo, hi = np.percentile(a, 0.5), np.percentile(a, 99.5)
    return np.clip((a - lo) / max(hi - lo, 1e-9) * 255.0, 0, 255).astype(np.uint8)


async def settled_color_frame(station: Station) -> DepthFrame:
    """An RGB-D frame whose colour auto-exposure has settled (see the module docstring); a frame
    that does not report its exposure is taken as it is."""
    f = await station.depth.capture()
    for _ in range(AE_FRAMES - 1):
        previous = f.color_exposure_ms
        f = await station.depth.capture()
        if previous is None or f.color_exposure_ms is None:
            break
        if abs(f.color_exposure_ms - previous) <= AE_SETTLED * previous:
            break
    return f


@asynccontextmanager
async def lamps_lit(station: Station) -> AsyncIterator[None]:
    """The station's lamps on and warmed up (``warmup_s``) for the body, off however it ends."""
    try:
        for light in station.lights:
            await light.set_on(True)
        if station.config.devices.lights:
            await asyncio.sleep(max(lc.warmup_s for lc in station.config.devices.lights))
        yield
    finally:
        for light in station.lights:
            await light.set_on(False)


async def capture_target_views(
    station: Station, holder: TargetHolder, camera: str, positions: list[int] | None = None
) -> tuple[list[np.ndarray], PinholeIntrinsics]:
    """One grey image of the target per pose of ``holder`` in ``camera`` (``snapshot``,
    ``depth``, or ``color``: the RGB-D's colour camera) of a connected station; returns the images
    and the intrinsics the camera reports."""
    cfg = station.config
    if camera == "color" and station.depth.modality != "rgbd":
        raise ValueError(
            f"station {cfg.station_id!r} has a ToF depth sensor: no colour camera (use --camera depth "
            "for its IR image)"
        )
    positions = list(range(holder.positions)) if positions is None else list(positions)
    images: list[np.ndarray] = []
    reported: PinholeIntrinsics | None = None
    auto = False
    previous_exposure: float | None = None
    if camera in ("depth", "color") and station.depth.modality == "rgbd":
        try:
            previous_exposure = await station.depth.set_color_exposure(None)
            auto = True
        except DeviceFault:
            pass  # no exposure control: the sensor's own
    try:
        async with lamps_lit(station):
            for k in positions:
                await holder.move_to(k)
                if camera == "snapshot":
                    if station.snapshot_camera is None or cfg.devices.snapshot_camera is None:
                        raise ValueError(f"station {cfg.station_id!r} has no snapshot camera")
                    frame = await station.snapshot_camera.capture(
                        cfg.devices.snapshot_camera.integration_ms
                    )
                    images.append(grey(frame.cube))
                    reported = frame.intrinsics
                elif camera in ("depth", "color"):
                    f = await (settled_color_frame(station) if auto else station.depth.capture())
                    img = f.color if f.color is not None else f.amplitude
                    if img is None:
                        raise ValueError(
                            "the depth sensor gives neither a colour nor an IR amplitude image"
                        )
                    images.append(grey(img))
                    reported = f.intrinsics
                else:
                    raise ValueError(f"no camera {camera!r}: snapshot, depth or color")
    finally:
        if auto:
            await station.depth.set_color_exposure(previous_exposure)
    assert reported is not None
    return images, reported


async def capture_target_pairs(
    station: Station, holder: TargetHolder, positions: list[int] | None = None
) -> tuple[list[np.ndarray], list[np.ndarray], PinholeIntrinsics, PinholeIntrinsics]:
    """For each pose of ``holder``, one grey image of the target from the RGB-D's colour camera and
    one from the snapshot camera, taken without moving the target (the registration calibration,
    :mod:`calibration.camera_pair`). Returns the colour images, the snapshot images and the
    intrinsics each camera reports."""
    cfg = station.config
    if station.snapshot_camera is None or cfg.devices.snapshot_camera is None:
        raise ValueError(f"station {cfg.station_id!r} has no snapshot camera")
    positions = list(range(holder.positions)) if positions is None else list(positions)
    colour: list[np.ndarray] = []
    snapshot: list[np.ndarray] = []
    rep_c: PinholeIntrinsics | None = None
    rep_s: PinholeIntrinsics | None = None
    async with lamps_lit(station):
        for k in positions:
            await holder.move_to(k)
            f = await station.depth.capture()
            if f.color is None:
                raise ValueError(
                    "the RGB-D sensor gives no colour image: the registration target needs one"
                )
            colour.append(grey(f.color))
            rep_c = f.intrinsics
            frame = await station.snapshot_camera.capture(
                cfg.devices.snapshot_camera.integration_ms
            )
            snapshot.append(grey(frame.cube))
            rep_s = frame.intrinsics
    if rep_c is None or rep_s is None:
        raise ValueError("no target pose to capture")
    return colour, snapshot, rep_c, rep_s
