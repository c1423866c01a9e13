"""Fault-injecting wrappers around any :mod:`drivers.base` device (usually the sim devices).

Each wrapper implements the same interface as the device it wraps and forwards to it, except
where a fault is armed. Faults are plain attributes, so a test (or the soak's random fault
picker) arms them before or during a capture. They fail the way hardware fails: a stalled
camera *times out* (it does not raise at once), a vanished USB device raises
``DeviceDisconnected`` on every call until it comes back, a dead relay leaves the lamp in its
old state. Install them on a built station with :func:`wrap_station`.
"""

from __future__ import annotations

import asyncio
from dataclasses import replace
from typing import Any, AsyncIterator

import numpy as np

from drivers.base import (
    DepthFrame,
    DepthSensor,
    Device,
    DeviceHealth,
    Light,
    LinearStage,
    LineFrame,
    LineScanCamera,
    RotationStage,
    SnapshotCamera,
    SnapshotFrame,
)
from drivers.errors import DeviceDisconnected, DeviceFault, DeviceTimeout


class _Outage:
    """A wrapped device (``inner``) whose link can vanish for a while (``vanish(for_s)``) and come
    back by itself; connecting through a vanished link fails, closing and describing delegate."""

    name: str
    inner: Any
    _back_at: float | None = None
    _defaults: dict[str, Any]

    def _remember_defaults(self) -> None:
        self._defaults = {
            k: (set(v) if isinstance(v, set) else v)
            for k, v in vars(self).items()
            if k not in ("inner", "name", "_defaults") and not k.startswith("_") and not callable(v)
        }

    def disarm(self) -> None:
        """Every fault off (the link back, counters kept)."""
        for k, v in self._defaults.items():
            if k in ("delivered", "dropped_here", "calls", "polls", "off_attempts"):
                continue
            setattr(self, k, set(v) if isinstance(v, set) else v)
        self._back_at = None

    def vanish(self, for_s: float) -> None:
        self._back_at = asyncio.get_running_loop().time() + for_s

    @property
    def gone(self) -> bool:
        if self._back_at is None:
            return False
        if asyncio.get_running_loop().time() >= self._back_at:
            self._back_at = None
            return False
        return True

    def _link(self) -> None:
        if self.gone:
            raise DeviceDisconnected(self.name, "device vanished from the bus (USB link lost)")

    async def connect(self, timeout: float = 5.0) -> None:
        self._link()
        await self.inner.connect(timeout)

    async def close(self) -> None:
        await self.inner.close()

    async def describe(self) -> dict[str, Any]:
        return await self.inner.describe()


class FaultyLineCamera(_Outage, LineScanCamera):
    """Line camera faults, counted in delivered lines (``k`` = 0, 1, ... in delivery order):

    * ``drop`` (set of k) / ``drop_every`` (every n-th line): lost in transport, the frame
      counter shows the gap (``count_drops``: also in the camera's ``dropped_lines``);
    * ``stall_after``: after that many lines no line arrives any more: ``lines()`` times out;
    * ``saturate_from``: lines from k on are clipped at full scale (lamp too bright);
    * ``vanish_after`` (+ ``vanish_s``): the camera drops off the bus mid-scan.
    """

    def __init__(self, inner: LineScanCamera) -> None:
        super().__init__(inner.name)
        self.inner = inner
        self.wavelengths_nm = inner.wavelengths_nm
        self.pixels = inner.pixels
        self.max_dn = inner.max_dn
        self.drop: set[int] = set()
        self.drop_every = 0
        self.count_drops = False
        self.stall_after: int | None = None
        self.saturate_from: int | None = None
        self.vanish_after: int | None = None
        self.vanish_s = 5.0
        self.delivered = 0
        self.dropped_here = 0
        self._remember_defaults()

    async def health(self) -> DeviceHealth:
        return DeviceHealth(False, "not on the bus") if self.gone else await self.inner.health()

    async def configure(self, frame_rate_hz: float, integration_ms: float) -> None:
        self._link()
        await self.inner.configure(frame_rate_hz, integration_ms)

    async def start(self) -> None:
        self._link()
        await self.inner.start()

    async def stop(self) -> None:
        await self.inner.stop()  # stopping a camera that is gone is a no-op on its side

    @property
    def dropped_lines(self) -> int:
        return self.inner.dropped_lines + (self.dropped_here if self.count_drops else 0)

    async def lines(self, timeout: float = 1.0) -> AsyncIterator[LineFrame]:  # type: ignore[override]
        k = 0
        async for line in self.inner.lines(timeout):
            self._link()
            if self.vanish_after is not None and k >= self.vanish_after:
                self.vanish_after = None
                self.vanish(self.vanish_s)
                self._link()
            if self.stall_after is not None and k >= self.stall_after:
                await asyncio.sleep(timeout)
                raise DeviceTimeout(self.name, f"no line within {timeout:.2f} s")
            this, k = k, k + 1
            if this in self.drop or (
                self.drop_every and this % self.drop_every == self.drop_every - 1
            ):
                self.dropped_here += 1
                continue
            if self.saturate_from is not None and this >= self.saturate_from:
                line = replace(
                    line, data=np.full_like(line.data, self.max_dn), saturated_fraction=1.0
                )
            self.delivered += 1
            yield line


class FaultyDepthSensor(_Outage, DepthSensor):
    """Depth faults by call number (0, 1, ...): ``no_frame`` (times out), ``all_invalid``
    (every pixel NaN, as with the lens covered or the scene out of range), ``vanish_at``."""

    def __init__(self, inner: DepthSensor) -> None:
        super().__init__(inner.name)
        self.inner = inner
        self.modality = inner.modality
        self.intrinsics = inner.intrinsics
        self.no_frame: set[int] = set()
        self.all_invalid: set[int] = set()
        self.calls = 0
        self._remember_defaults()

    async def health(self) -> DeviceHealth:
        return DeviceHealth(False, "not on the bus") if self.gone else await self.inner.health()

    async def capture(self, timeout: float = 5.0) -> DepthFrame:
        k, self.calls = self.calls, self.calls + 1
        self._link()
        if k in self.no_frame:
            await asyncio.sleep(timeout)
            raise DeviceTimeout(self.name, f"no depth frame within {timeout:.1f} s")
        frame = await self.inner.capture(timeout)
        if k in self.all_invalid:
            frame = replace(frame, depth_mm=np.full_like(frame.depth_mm, np.nan))
        return frame


class FaultySnapshotCamera(_Outage, SnapshotCamera):
    """Snapshot faults by call number: ``no_frame`` (times out), ``saturate`` (clipped at full
    scale)."""

    def __init__(self, inner: SnapshotCamera) -> None:
        super().__init__(inner.name)
        self.inner = inner
        self.wavelengths_nm = inner.wavelengths_nm
        self.intrinsics = inner.intrinsics
        self.no_frame: set[int] = set()
        self.saturate: set[int] = set()
        self.calls = 0
        self._remember_defaults()

    async def capture(self, integration_ms: float, timeout: float = 5.0) -> SnapshotFrame:
        k, self.calls = self.calls, self.calls + 1
        self._link()
        if k in self.no_frame:
            await asyncio.sleep(timeout)
            raise DeviceTimeout(self.name, f"no frame within {timeout:.1f} s")
        frame = await self.inner.capture(integration_ms, timeout)
        if k in self.saturate:
            max_dn = int(getattr(self.inner, "max_dn", np.iinfo(frame.cube.dtype).max))
            frame = replace(frame, cube=np.full_like(frame.cube, max_dn))
        return frame


class FaultyLight(_Outage, Light):
    """A lamp on a relay that can fail:

    * ``fail_on``: the relay does not close: ``set_on(True)`` raises, the lamp stays dark
      (``fail_on_attempts``: only the next N attempts fail);
    * ``silent_fail_on``: ``set_on(True)`` returns but the lamp stays dark (only a read-back
      shows it);
    * ``stuck_on_attempts``: the next N switch-off attempts (``set_on(False)``/``make_safe``)
      fail and leave the lamp burning; later ones work (a relay that sticks, then releases);
    * ``hang``: every call hangs (a USB HID board that stopped answering, a driver stuck in a
      blocking read): only timeouts get the caller out.
    """

    def __init__(self, inner: Light) -> None:
        super().__init__(inner.name)
        self.inner = inner
        self.fail_on = False
        self.fail_on_attempts = 0
        self.silent_fail_on = False
        self.stuck_on_attempts = 0
        self.hang = False
        self.off_attempts = 0
        self._remember_defaults()

    async def set_on(self, on: bool, timeout: float = 2.0) -> None:
        self._link()
        await self._hang()
        if on:
            if self.fail_on or self.fail_on_attempts > 0:
                self.fail_on_attempts = max(0, self.fail_on_attempts - 1)
                raise DeviceFault(self.name, "relay did not switch on (read-back: off)")
            if self.silent_fail_on:
                return
            await self.inner.set_on(True, timeout)
            return
        self._off()
        await self.inner.set_on(False, timeout)

    async def _hang(self) -> None:
        if self.hang:
            await asyncio.Event().wait()  # forever

    def _off(self) -> None:
        self.off_attempts += 1
        if self.stuck_on_attempts > 0:
            self.stuck_on_attempts -= 1
            raise DeviceFault(self.name, "relay did not switch off (read-back: on)")

    async def is_on(self, timeout: float = 2.0) -> bool:
        self._link()
        await self._hang()
        return await self.inner.is_on(timeout)

    async def make_safe(self) -> None:
        self._link()
        await self._hang()
        self._off()
        await self.inner.make_safe()


class FaultyLinearStage(_Outage, LinearStage):
    """Stage faults: ``reject_moves`` (the next N moves are rejected by the controller, as a
    Zaber ``RJ`` reply), ``vanish_after_polls`` (+ ``vanish_s``: the serial port disappears
    mid-scan; the controller keeps running its move, as real ones do, until it is told to
    stop), ``position_timeouts`` (the next N position reads get no reply)."""

    def __init__(self, inner: LinearStage) -> None:
        super().__init__(inner.name)
        self.inner = inner
        self.travel_mm = inner.travel_mm
        self.reject_moves = 0
        self.vanish_after_polls: int | None = None
        self.vanish_s = 2.0
        self.position_timeouts = 0
        self.polls = 0
        self._remember_defaults()

    async def health(self) -> DeviceHealth:
        return DeviceHealth(False, "port gone") if self.gone else await self.inner.health()

    async def home(self, timeout: float = 60.0) -> None:
        self._link()
        await self.inner.home(timeout)

    async def move_to(
        self,
        position_mm: float,
        speed_mm_s: float | None = None,
        wait: bool = True,
        timeout: float = 60.0,
    ) -> None:
        self._link()
        if self.reject_moves > 0:
            self.reject_moves -= 1
            raise DeviceFault(
                self.name, f"controller rejected move to {position_mm:.3f} mm: RJ BUSY"
            )
        await self.inner.move_to(position_mm, speed_mm_s, wait, timeout)

    async def move_at(self, speed_mm_s: float) -> None:
        self._link()
        await self.inner.move_at(speed_mm_s)

    async def position(self, timeout: float = 5.0) -> tuple[float, int]:
        self.polls += 1
        if self.vanish_after_polls is not None and self.polls > self.vanish_after_polls:
            self.vanish_after_polls = None
            self.vanish(self.vanish_s)
        self._link()
        if self.position_timeouts > 0:
            self.position_timeouts -= 1
            await asyncio.sleep(timeout)
            raise DeviceTimeout(self.name, f"no reply to 'get pos' within {timeout:.1f} s")
        return await self.inner.position(timeout)

    async def is_moving(self, timeout: float = 5.0) -> bool:
        self._link()
        return await self.inner.is_moving(timeout)

    async def stop(self, timeout: float = 5.0) -> None:
        self._link()
        await self.inner.stop(timeout)


class FaultyRotationStage(_Outage, RotationStage):
    def __init__(self, inner: RotationStage) -> None:
        super().__init__(inner.name)
        self.inner = inner
        self.reject_moves = 0
        self._remember_defaults()

    async def home(self, timeout: float = 60.0) -> None:
        self._link()
        await self.inner.home(timeout)

    async def move_to(
        self, position: float, speed: float | None = None, wait: bool = True, timeout: float = 60.0
    ) -> None:
        self._link()
        if self.reject_moves > 0:
            self.reject_moves -= 1
            raise DeviceFault(
                self.name, f"controller rejected rotation to {position:.2f} deg: RJ BUSY"
            )
        await self.inner.move_to(position, speed, wait, timeout)

    async def position(self, timeout: float = 5.0) -> tuple[float, int]:
        self._link()
        return await self.inner.position(timeout)

    async def is_moving(self, timeout: float = 5.0) -> bool:
        self._link()
        return await self.inner.is_moving(timeout)

    async def stop(self, timeout: float = 5.0) -> None:
        self._link()
        await self.inner.stop(timeout)


def _wrap(dev: Device, cls) -> tuple[Device, Device]:
    """Insert ``cls`` right in front of the real device, behind any retrying proxy (so the
    station's retries see the faults, as they would see hardware's). Returns (slot value, fake)."""
    from plantfuse_station.acquisition.retry import _Retrying

    if isinstance(dev, _Retrying):
        parent = dev
        while isinstance(parent.inner, _Retrying):
            parent = parent.inner
        fake = cls(parent.inner)
        parent.inner = fake
        return dev, fake
    fake = cls(dev)
    return fake, fake


def wrap_station(station) -> dict[str, Device]:
    """Put a faulty wrapper (faults disarmed) in front of every device of ``station`` and return
    the wrappers by device name. ``station.world`` is untouched: it is what tests check."""
    out: dict[str, Device] = {}
    for slot, cls in (
        ("line_camera", FaultyLineCamera),
        ("stage", FaultyLinearStage),
        ("rotation", FaultyRotationStage),
        ("depth", FaultyDepthSensor),
        ("snapshot_camera", FaultySnapshotCamera),
    ):
        dev = getattr(station, slot)
        if dev is not None:
            value, fake = _wrap(dev, cls)
            setattr(station, slot, value)
            out[fake.name] = fake
    lights = []
    for light in station.lights:
        value, fake = _wrap(light, FaultyLight)
        lights.append(value)
        out[fake.name] = fake
    station.lights = lights
    return out


def world_is_safe(world, t: float | None = None) -> list[str]:
    """What is unsafe on the simulated world at loop time ``t`` (default now): burning lamps,
    a moving stage or holder. Empty means safe. This reads the physics, not the drivers."""
    if t is None:
        t = asyncio.get_running_loop().time()
    bad = [f"lamp {name} is on" for name, lamp in world.lamps.items() if lamp.on]
    if world.stage is not None and world.stage.busy(t):
        bad.append(f"stage still moving at {world.stage.position(t):.2f} mm")
    if world.rotation is not None and world.rotation.busy(t):
        bad.append("holder still rotating")
    return bad
