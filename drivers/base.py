"""Abstract async device interfaces and the frames they produce.

Every device is a small class with ``connect``/``close``/``describe``; every I/O call takes a
timeout and raises a typed error from :mod:`drivers.errors`. The shape follows ophyd-async's
devices: construction does no I/O, ``connect`` does, and ``describe`` returns the metadata that
the recorder stores beside the data.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass, field
from typing import Any, AsyncIterator, Literal

import numpy as np
from numpy.typing import NDArray

from .geometry import PinholeIntrinsics

DEFAULT_TIMEOUT_S = 10.0


# --------------------------------------------------------------------------- frames
@dataclass
class LineFrame:
    """One pushbroom line: ``data`` is (pixels, bands) digital numbers.

    ``index`` is the camera's own frame counter, so gaps reveal dropped lines.
    ``stage_position_mm`` is the measured stage position at mid-exposure, filled by the
    capture sequence from the controller's position reports (None until then).
    """

    index: int
    timestamp_ns: int
    data: NDArray[np.uint16]
    exposure_ms: float
    stage_position_mm: float | None = None
    saturated_fraction: float = 0.0


@dataclass
class DepthFrame:
    """A depth frame: z-depth in mm (NaN where invalid) with the intrinsics it was taken with.

    ToF sensors fill ``amplitude`` (IR amplitude image); RGB-D sensors fill ``color`` (H, W, 3
    uint8, RGB) with the depth registered to the colour camera.
    """

    depth_mm: NDArray[np.float32]
    intrinsics: PinholeIntrinsics
    timestamp_ns: int
    sequence: int = 0
    amplitude: NDArray[np.float32] | None = None
    color: NDArray[np.uint8] | None = None
    frames_averaged: int = 1
    color_exposure_ms: float | None = None  # the colour image's exposure, when the sensor says it

    @property
    def valid_fraction(self) -> float:
        return float(np.isfinite(self.depth_mm).mean())


@dataclass
class SnapshotFrame:
    """A snapshot spectral frame: ``cube`` is (rows, cols, bands) digital numbers."""

    cube: NDArray[np.uint16]
    wavelengths_nm: NDArray[np.float64]
    intrinsics: PinholeIntrinsics
    timestamp_ns: int
    exposure_ms: float
    sequence: int = 0


@dataclass
class DeviceHealth:
    ok: bool
    detail: str = ""
    values: dict[str, Any] = field(default_factory=dict)


# --------------------------------------------------------------------------- devices
class Device(abc.ABC):
    """A device: no I/O on construction, ``connect`` opens it, ``close`` is always safe."""

    def __init__(self, name: str) -> None:
        self.name = name

    @abc.abstractmethod
    async def connect(self, timeout: float = DEFAULT_TIMEOUT_S) -> None: ...

    @abc.abstractmethod
    async def close(self) -> None: ...

    @abc.abstractmethod
    async def describe(self) -> dict[str, Any]:
        """Static metadata for the recording (model, serial, settings)."""

    async def health(self) -> DeviceHealth:
        return DeviceHealth(True)

    async def make_safe(self) -> None:
        """Put the device in its safe state (stage stopped, lamp off). Never raises for a
        device that is already safe; called on every abort."""

    async def __aenter__(self):
        await self.connect()
        return self

    async def __aexit__(self, *exc) -> None:
        await self.close()


class MotionStage(Device):
    """One motion axis, linear (mm) or rotary (degrees), with one interface for both: absolute
    moves, the measured position with the host time it was valid, home, busy, stop."""

    units: str = ""

    @abc.abstractmethod
    async def home(self, timeout: float = 60.0) -> None: ...

    @abc.abstractmethod
    async def move_to(
        self, position: float, speed: float | None = None, wait: bool = True, timeout: float = 60.0
    ) -> None:
        """Absolute move (speed in units/s, None for the axis's own); ``wait`` blocks until the
        axis is idle at the target."""

    @abc.abstractmethod
    async def position(self, timeout: float = DEFAULT_TIMEOUT_S) -> tuple[float, int]:
        """Measured position (in ``units``) and the host time (ns) at which it was valid."""

    @abc.abstractmethod
    async def is_moving(self, timeout: float = DEFAULT_TIMEOUT_S) -> bool: ...

    @abc.abstractmethod
    async def stop(self, timeout: float = DEFAULT_TIMEOUT_S) -> None: ...

    async def wait_idle(self, timeout: float = 60.0, poll_s: float = 0.05) -> None:
        import asyncio

        from .errors import DeviceTimeout

        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout
        while await self.is_moving():
            if loop.time() > deadline:
                raise DeviceTimeout(self.name, f"still moving after {timeout:.1f} s")
            await asyncio.sleep(poll_s)

    async def make_safe(self) -> None:
        await self.stop()


class LinearStage(MotionStage):
    """A linear scanning stage, positions in mm along its axis."""

    units = "mm"
    travel_mm: tuple[float, float]

    @abc.abstractmethod
    async def move_to(
        self,
        position_mm: float,
        speed_mm_s: float | None = None,
        wait: bool = True,
        timeout: float = 60.0,
    ) -> None:
        """Absolute move; ``wait`` blocks until the stage is idle at the target."""

    @abc.abstractmethod
    async def move_at(self, speed_mm_s: float) -> None:
        """Start a constant-speed move (sign gives direction) until a limit or ``stop``."""


class RotationStage(MotionStage):
    """A rotating sample holder, angles in degrees. ``rotate_to``/``angle`` are the motion
    interface (``move_to``/``position``) in the holder's words."""

    units = "deg"

    async def rotate_to(self, angle_deg: float, timeout: float = 60.0) -> None:
        await self.move_to(angle_deg, wait=True, timeout=timeout)

    async def angle(self, timeout: float = DEFAULT_TIMEOUT_S) -> float:
        return (await self.position(timeout))[0]


class LineScanCamera(Device):
    """A pushbroom camera streaming lines of (pixels, bands)."""

    wavelengths_nm: NDArray[np.float64]
    pixels: int
    max_dn: int

    @abc.abstractmethod
    async def configure(self, frame_rate_hz: float, integration_ms: float) -> None: ...

    @abc.abstractmethod
    async def start(self) -> None:
        """Start free-running acquisition at the configured frame rate."""

    @abc.abstractmethod
    async def stop(self) -> None: ...

    @abc.abstractmethod
    def lines(self, timeout: float = 1.0) -> AsyncIterator[LineFrame]:
        """Lines as they arrive; raises DeviceTimeout if none arrives within ``timeout``."""

    @property
    @abc.abstractmethod
    def dropped_lines(self) -> int:
        """Lines the device produced that were lost before delivery (buffer overrun)."""

    async def set_trigger(self, trigger: str) -> None:
        """What starts each line: ``internal`` (free-run at the configured rate, every camera)
        or ``stage_position`` (one line per edge of the stage's position-compare output)."""
        if trigger != "internal":
            from .errors import DeviceFault

            raise DeviceFault(self.name, f"{type(self).__name__} has no {trigger} trigger input")

    def trigger_pulse(self, t_ns: int, position_mm: float) -> None:
        """A trigger edge at host time ``t_ns``, delivered in software (the simulation's wire
        from the stage's position-compare output); a camera wired to the stage ignores it."""

    async def set_shutter(self, closed: bool) -> None:
        """Close (dark reference with the lamps on) or open the camera's shutter; a camera
        without one raises :class:`DeviceFault` (the capture then switches the lamps off)."""
        from .errors import DeviceFault

        raise DeviceFault(self.name, f"{type(self).__name__} has no shutter")

    async def make_safe(self) -> None:
        await self.stop()


class SnapshotCamera(Device):
    wavelengths_nm: NDArray[np.float64]
    intrinsics: PinholeIntrinsics

    @abc.abstractmethod
    async def capture(
        self, integration_ms: float, timeout: float = DEFAULT_TIMEOUT_S
    ) -> SnapshotFrame: ...


class DepthSensor(Device):
    """ToF (depth + IR amplitude) or RGB-D (colour + registered depth)."""

    modality: Literal["tof", "rgbd"]
    intrinsics: PinholeIntrinsics

    @abc.abstractmethod
    async def capture(self, timeout: float = DEFAULT_TIMEOUT_S) -> DepthFrame: ...

    async def set_color_exposure(self, exposure_ms: float | None) -> float | None:
        """Set the RGB-D colour camera's exposure (ms), or None for its auto-exposure; returns the
        previous setting (None: it was auto). A sensor without that control raises
        :class:`DeviceFault` (its colour keeps the exposure it has)."""
        from .errors import DeviceFault

        raise DeviceFault(self.name, f"{type(self).__name__} has no colour exposure control")

    async def set_color_enabled(self, enabled: bool) -> bool:
        """Whether frames carry the RGB-D colour image (a depth-only capture, such as the
        reference rig's, need not pay for it); returns the previous setting. A sensor that
        cannot leave its colour out keeps delivering it (this default: colour stays on), so a
        caller must not rely on ``DepthFrame.color`` being None afterwards."""
        return True


class Light(Device):
    """A lamp on a relay or dimmer."""

    @abc.abstractmethod
    async def set_on(self, on: bool, timeout: float = DEFAULT_TIMEOUT_S) -> None: ...

    @abc.abstractmethod
    async def is_on(self, timeout: float = DEFAULT_TIMEOUT_S) -> bool: ...

    async def make_safe(self) -> None:
        await self.set_on(False)
