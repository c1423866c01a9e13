"""Retries with back-off, and reconnects, for the device calls where repeating is safe.

Which calls are retried is a judgement per call, not a blanket policy (a repeated relative move
would move twice; a scan cannot be resumed after its line stream broke):

* depth frames (``DepthSensor.capture``): a frame timeout is usually one missed frame, and a
  frame with *no* valid pixel at all is a glitch of the sensor (or it is blocked, which a
  repeat confirms): retried, then a :class:`DeviceFault` saying so;
* snapshot frames: the same for timeouts;
* lamps (``set_on``/``is_on``): idempotent, every device error is retried (a relay that did not
  close often does on the next pulse);
* stage/holder *reads* and ``stop`` (``position``, ``is_moving``, ``angle``): retried after a
  reconnect when the port vanished. Moves are never repeated here: the Zaber driver already
  repeats the commands that are safe to repeat after a garbled reply, and a rejected move has
  a cause that a repeat does not fix.

Installed by the capture path with :func:`with_retries` (``build_station`` returns the bare
drivers, so ``isinstance(station.stage, ZaberLinearStage)`` holds for code that needs the
driver). A vanished device (:class:`DeviceDisconnected`) is reconnected before the next attempt. Every
retry is appended to ``log`` (:class:`RetryEvent`), which the capture sequence records as
events, and logged as a warning. The proxies keep the interface type of what they wrap, so
``isinstance(station.depth, DepthSensor)`` still holds; ``inner`` is the wrapped device.
"""

from __future__ import annotations

import asyncio
import logging
from dataclasses import dataclass
from typing import Any, Awaitable, Callable, Iterator, TypeVar

from drivers.base import (
    DepthFrame,
    DepthSensor,
    Device,
    DeviceHealth,
    Light,
    LinearStage,
    MotionStage,
    RotationStage,
    SnapshotCamera,
    SnapshotFrame,
)
from drivers.errors import (
    DeviceDisconnected,
    DeviceError,
    DeviceFault,
    DeviceTimeout,
    ProtocolError,
)

log = logging.getLogger(__name__)
T = TypeVar("T")


@dataclass(frozen=True)
class RetryPolicy:
    """The station's one retry policy: how many attempts, and the exponential back-off between
    them. Used by the device proxies here, the safe-state code (:data:`plantfuse_station.acquisition.safety.SAFE_POLICY`)
    and the scheduler's capture retries (:meth:`plantfuse_station.operation.scheduler.RetryPolicy.policy`)."""

    attempts: int = 3  # in all, the first included
    first_backoff_s: float = 0.25
    factor: float = 2.0
    max_backoff_s: float = 4.0

    def delay_s(self, retry: int) -> float:
        """The wait before retry number ``retry`` (1-based): ``first * factor^(retry-1)``, capped."""
        if retry < 1:
            raise ValueError(f"retry numbers start at 1, got {retry}")
        return min(self.max_backoff_s, self.first_backoff_s * self.factor ** (retry - 1))

    def delays(self) -> Iterator[float]:
        """The waits between the attempts (``attempts - 1`` of them)."""
        for retry in range(1, self.attempts):
            yield self.delay_s(retry)


@dataclass(frozen=True)
class RetryEvent:
    time_s: float  # loop time
    device: str
    call: str
    attempt: int  # the attempt that failed (1-based)
    error: str
    recovered: bool | None = None  # filled on the final event of a call: did a later attempt work


DEFAULT_POLICY = RetryPolicy()


def _with_history(err: BaseException, attempts: int, first: str) -> BaseException:
    """The last error, same type, its message saying how often it was tried and what the first
    failure was (often the root cause: a vanished port before the 'not connected' that follows)."""
    if not isinstance(err, DeviceError) or attempts < 2:
        return err
    note = f"{err.detail} ({attempts} attempts"
    note += f"; first: {first})" if not first.endswith(str(err)) else ")"
    try:
        return type(err)(err.device, note)
    except TypeError:  # an error type with another signature
        return err


class _Retrying:
    inner: Device
    policy: RetryPolicy
    log: list[RetryEvent]
    name: str

    async def _call(
        self,
        call: str,
        fn: Callable[[], Awaitable[T]],
        retry_on: tuple[type[BaseException], ...],
        check: Callable[[T], str] | None = None,
    ) -> T:
        loop = asyncio.get_running_loop()
        delays = list(self.policy.delays())
        failed: list[RetryEvent] = []
        for attempt in range(1, self.policy.attempts + 1):
            try:
                result = await fn()
                problem = check(result) if check is not None else ""
                if not problem:
                    if failed:
                        self.log.append(
                            RetryEvent(loop.time(), self.name, call, attempt, "", recovered=True)
                        )
                        log.warning(
                            "%s: %s worked at attempt %d after: %s",
                            self.name,
                            call,
                            attempt,
                            failed[-1].error,
                        )
                    return result
                err: BaseException = DeviceFault(self.name, problem)
            except retry_on as e:
                err = e
            ev = RetryEvent(loop.time(), self.name, call, attempt, f"{type(err).__name__}: {err}")
            failed.append(ev)
            self.log.append(ev)
            if attempt == self.policy.attempts:
                self.log.append(
                    RetryEvent(loop.time(), self.name, call, attempt, ev.error, recovered=False)
                )
                log.error("%s: %s failed %d times; last: %s", self.name, call, attempt, ev.error)
                raise _with_history(err, attempt, failed[0].error) from err
            await asyncio.sleep(delays[attempt - 1])
            if isinstance(err, DeviceDisconnected):
                try:
                    await reconnect(self.inner)
                except DeviceError as e:  # still gone: the next attempt fails and backs off again
                    self.log.append(
                        RetryEvent(
                            loop.time(), self.name, "connect", attempt, f"{type(e).__name__}: {e}"
                        )
                    )
        raise AssertionError("unreachable")

    def _own(self, **attrs: Any) -> None:
        for k, v in attrs.items():
            object.__setattr__(self, k, v)

    # ------------------------------------------------------------------ transparency
    def __getattr__(self, item: str) -> Any:
        """Driver extras and internals (``reconnect``, ``axis``, a sim's ``_shoot``) are the
        wrapped device's."""
        try:
            inner = self.__dict__["inner"]
        except KeyError:
            raise AttributeError(item) from None
        return getattr(inner, item)

    def __setattr__(self, name: str, value: Any) -> None:
        # setting an attribute the proxy does not have (a test patching a sim internal)
        # reaches the wrapped device, which is where it is used
        inner = self.__dict__.get("inner")
        if (
            inner is not None
            and name not in self.__dict__
            and not hasattr(type(self), name)
            and hasattr(inner, name)
        ):
            setattr(inner, name, value)
        else:
            object.__setattr__(self, name, value)

    # ------------------------------------------------------------------ Device
    async def connect(self, timeout: float = 10.0) -> None:
        await self.inner.connect(timeout)

    async def close(self) -> None:
        await self.inner.close()

    async def describe(self) -> dict[str, Any]:
        return await self.inner.describe()

    async def health(self) -> DeviceHealth:
        return await self.inner.health()

    async def make_safe(self) -> None:
        await self.inner.make_safe()  # plantfuse_station.acquisition.safety retries and verifies it


_LINK = (DeviceTimeout, DeviceDisconnected, ProtocolError)


class RetryingDepthSensor(_Retrying, DepthSensor):
    inner: DepthSensor  # the wrapped driver, with its own interface

    def __init__(self, inner: DepthSensor, policy: RetryPolicy, log_: list[RetryEvent]) -> None:
        DepthSensor.__init__(self, inner.name)
        self._own(inner=inner, policy=policy, log=log_)
        self._own(modality=inner.modality, intrinsics=inner.intrinsics)

    async def capture(self, timeout: float = 5.0) -> DepthFrame:
        def no_pixels(f: DepthFrame) -> str:
            return "depth frame has no valid pixel" if f.valid_fraction == 0.0 else ""

        return await self._call("capture", lambda: self.inner.capture(timeout), _LINK, no_pixels)

    async def set_color_exposure(self, exposure_ms: float | None) -> float | None:
        return await self.inner.set_color_exposure(exposure_ms)

    async def set_color_enabled(self, enabled: bool) -> bool:
        return await self.inner.set_color_enabled(enabled)


class RetryingSnapshotCamera(_Retrying, SnapshotCamera):
    inner: SnapshotCamera  # the wrapped driver, with its own interface

    def __init__(self, inner: SnapshotCamera, policy: RetryPolicy, log_: list[RetryEvent]) -> None:
        SnapshotCamera.__init__(self, inner.name)
        self._own(inner=inner, policy=policy, log=log_)
        self._own(wavelengths_nm=inner.wavelengths_nm, intrinsics=inner.intrinsics)

    async def capture(self, integration_ms: float, timeout: float = 5.0) -> SnapshotFrame:
        return await self._call(
            "capture", lambda: self.inner.capture(integration_ms, timeout), _LINK
        )


class RetryingLight(_Retrying, Light):
    inner: Light  # the wrapped driver, with its own interface

    def __init__(self, inner: Light, policy: RetryPolicy, log_: list[RetryEvent]) -> None:
        Light.__init__(self, inner.name)
        self._own(inner=inner, policy=policy, log=log_)

    async def set_on(self, on: bool, timeout: float = 2.0) -> None:
        await self._call(f"set_on({on})", lambda: self.inner.set_on(on, timeout), (DeviceError,))

    async def is_on(self, timeout: float = 2.0) -> bool:
        return await self._call("is_on", lambda: self.inner.is_on(timeout), (DeviceError,))


class _RetryingMotion(_Retrying):
    """The reads and the stop of the one motion interface (drivers.base.MotionStage), shared by the
    linear and rotary proxies; the moves are never retried (a repeated move is not the same move)."""

    inner: MotionStage

    async def position(self, timeout: float = 5.0) -> tuple[float, int]:
        return await self._call(
            "position", lambda: self.inner.position(timeout), (DeviceDisconnected,)
        )

    async def is_moving(self, timeout: float = 5.0) -> bool:
        return await self._call(
            "is_moving", lambda: self.inner.is_moving(timeout), (DeviceDisconnected,)
        )

    async def stop(self, timeout: float = 5.0) -> None:
        await self._call("stop", lambda: self.inner.stop(timeout), _LINK)


class RetryingLinearStage(_RetryingMotion, LinearStage):
    inner: LinearStage  # the wrapped driver, with its own interface

    def __init__(self, inner: LinearStage, policy: RetryPolicy, log_: list[RetryEvent]) -> None:
        LinearStage.__init__(self, inner.name)
        self._own(inner=inner, policy=policy, log=log_)
        self._own(travel_mm=inner.travel_mm)

    async def home(self, timeout: float = 60.0) -> None:
        await self.inner.home(timeout)

    async def move_to(
        self,
        position_mm: float,
        speed_mm_s: float | None = None,
        wait: bool = True,
        timeout: float = 60.0,
    ) -> None:
        await self.inner.move_to(position_mm, speed_mm_s, wait, timeout)

    async def move_at(self, speed_mm_s: float) -> None:
        await self.inner.move_at(speed_mm_s)


class RetryingRotationStage(_RetryingMotion, RotationStage):
    inner: RotationStage  # the wrapped driver, with its own interface

    def __init__(self, inner: RotationStage, policy: RetryPolicy, log_: list[RetryEvent]) -> None:
        RotationStage.__init__(self, inner.name)
        self._own(inner=inner, policy=policy, log=log_)

    async def home(self, timeout: float = 60.0) -> None:
        await self.inner.home(timeout)

    async def move_to(
        self, position: float, speed: float | None = None, wait: bool = True, timeout: float = 60.0
    ) -> None:
        await self.inner.move_to(position, speed, wait, timeout)


async def reconnect(dev: Device, timeout: float = 10.0) -> None:
    """Re-open a device whose link vanished: its driver's ``reconnect`` (which tears the old
    port down first) if it has one, else ``connect``."""
    if isinstance(dev, _Retrying):
        return await reconnect(dev.inner, timeout)
    again = getattr(dev, "reconnect", None)
    await (again(timeout) if again is not None else dev.connect(timeout))


def with_retries(station, policy: RetryPolicy = DEFAULT_POLICY) -> list[RetryEvent]:
    """Put retrying proxies in front of ``station``'s devices (in place, once: a device that
    already has one keeps it) and return the shared retry log, ``station.retry_log``. The capture
    path installs them (``plantfuse_station.acquisition.capture.run_capture``); ``build_station`` returns the
    bare drivers. The line camera is left alone: its stream cannot be repeated, the capture
    sequence counts what it lost instead."""
    events = station.retry_log if isinstance(getattr(station, "retry_log", None), list) else []

    def wrap(dev, cls):
        return dev if dev is None or isinstance(dev, _Retrying) else cls(dev, policy, events)

    station.depth = wrap(station.depth, RetryingDepthSensor)
    station.lights = [wrap(light, RetryingLight) for light in station.lights]
    station.stage = wrap(station.stage, RetryingLinearStage)
    station.rotation = wrap(station.rotation, RetryingRotationStage)
    station.snapshot_camera = wrap(station.snapshot_camera, RetryingSnapshotCamera)
    station.retry_log = events
    return events


def unwrap(dev: Device) -> Device:
    """The device behind any retrying proxies."""
    while isinstance(dev, _Retrying):
        dev = dev.inner
    return dev


__all__ = ["RetryPolicy", "RetryEvent", "with_retries", "unwrap", "DEFAULT_POLICY"]
