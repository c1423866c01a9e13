"""A fly scan on the devices: prepare, kickoff, complete, collect.

The shape follows Bluesky's *flyable* devices and ophyd-async's status objects, written for
this station: a device taking part in a fly scan is told the whole scan once (``prepare``), is
set going (``kickoff``), reports when its part is over (``complete``) and hands over what it
acquired (``collect``). Each step returns a :class:`FlyStatus`, an awaitable over the work that
can be watched (progress) and cancelled.

Two flyers make a pushbroom scan:

* :class:`StageFlyer` runs a :class:`~drivers.base.LinearStage` from the run-up to the run-out
  at constant speed in either direction, reports the measured positions as they are polled and
  -- for a camera triggered by the stage's position -- emits a position-compare pulse every
  ``pitch_mm`` of the scan (emulated from the polled positions: the crossing time of each pitch
  position is interpolated between the two polls that bracket it).
* :class:`LineCameraFlyer` runs a :class:`~drivers.base.LineScanCamera` free-running at its
  line rate or, with ``trigger="stage_position"``, exposing one line per pulse of the stage.

The capture sequence composes the two; a reverse scan or a triggered camera is a different
:class:`ScanPlan`, not a different sequence.
"""

from __future__ import annotations

import asyncio
import logging
from dataclasses import dataclass
from typing import Any, AsyncIterator, Awaitable, Callable, Literal, Protocol, runtime_checkable

import numpy as np

from .base import LinearStage, LineFrame, LineScanCamera
from .errors import DeviceFault, DeviceTimeout

log = logging.getLogger(__name__)

Trigger = Literal["internal", "stage_position"]
Direction = Literal["forward", "reverse"]


# --------------------------------------------------------------------------- positions
def interp_positions(t_ns: np.ndarray, poll_t: np.ndarray, poll_x: np.ndarray) -> np.ndarray:
    """Linear interpolation of polled positions at times ``t_ns``; linear extrapolation from
    the two nearest polls outside the polled span."""
    t = t_ns.astype(np.float64)
    pt = poll_t.astype(np.float64)
    if len(pt) == 1:
        return np.full(len(t), poll_x[0])
    x = np.interp(t, pt, poll_x)
    lo, hi = t < pt[0], t > pt[-1]
    if lo.any():
        slope = (poll_x[1] - poll_x[0]) / (pt[1] - pt[0])
        x[lo] = poll_x[0] + slope * (t[lo] - pt[0])
    if hi.any():
        slope = (poll_x[-1] - poll_x[-2]) / (pt[-1] - pt[-2])
        x[hi] = poll_x[-1] + slope * (t[hi] - pt[-1])
    return x


# --------------------------------------------------------------------------- status
class FlyStatus:
    """The status of one step: await it for its result (or its error), ``watch`` it for
    progress, ``cancel`` it. ``done``/``success``/``exception()`` read it without waiting."""

    def __init__(self, aw: Awaitable[Any], name: str = "status") -> None:
        self.name = name
        self._task: asyncio.Future[Any] = asyncio.ensure_future(aw)
        self._watchers: list[Callable[..., None]] = []
        self.last: dict[str, Any] = {}

    @classmethod
    def finished(cls, name: str = "status") -> FlyStatus:
        async def nothing() -> None:
            return None

        return cls(nothing(), name)

    def __await__(self):
        return self._task.__await__()

    @property
    def done(self) -> bool:
        return self._task.done()

    @property
    def success(self) -> bool:
        return self._task.done() and not self._task.cancelled() and self._task.exception() is None

    def exception(self) -> BaseException | None:
        if not self._task.done() or self._task.cancelled():
            return None
        return self._task.exception()

    def cancel(self) -> None:
        self._task.cancel()

    @property
    def future(self) -> asyncio.Future[Any]:
        return self._task

    def watch(self, fn: Callable[..., None]) -> None:
        """``fn(**update)`` on every progress update (current, target, fraction, ...)."""
        self._watchers.append(fn)
        if self.last:
            fn(**self.last)

    def update(self, **fields: Any) -> None:
        self.last = fields
        for fn in list(self._watchers):
            try:
                fn(**fields)
            except Exception:  # noqa: BLE001 - a broken watcher must not break the scan
                log.exception("%s: progress watcher failed", self.name)

    def __repr__(self) -> str:
        state = "running" if not self.done else ("done" if self.success else "failed")
        return f"<FlyStatus {self.name} {state}>"


# --------------------------------------------------------------------------- plan
@dataclass(frozen=True)
class ScanPlan:
    """One fly scan. ``start_mm < end_mm`` bound the region of interest whatever the direction;
    the stage runs from ``run_from_mm`` to ``run_to_mm`` (run-up and run-out included), forward
    (increasing positions) or reverse. ``trigger`` says what starts each line's exposure: the
    camera's own clock at ``line_rate_hz`` or a stage position pulse every ``pitch_mm``."""

    start_mm: float
    end_mm: float
    speed_mm_s: float
    run_from_mm: float
    run_to_mm: float
    line_rate_hz: float
    integration_ms: float
    direction: Direction = "forward"
    trigger: Trigger = "internal"
    pitch_mm: float | None = None
    poll_hz: float = 20.0
    timeout_s: float | None = None

    @property
    def sign(self) -> float:
        return 1.0 if self.direction == "forward" else -1.0

    @property
    def first_mm(self) -> float:
        """The edge of the region the stage reaches first."""
        return self.start_mm if self.direction == "forward" else self.end_mm

    @property
    def last_mm(self) -> float:
        return self.end_mm if self.direction == "forward" else self.start_mm

    @property
    def run_s(self) -> float:
        return abs(self.run_to_mm - self.run_from_mm) / self.speed_mm_s

    @property
    def line_pitch_mm(self) -> float:
        return self.pitch_mm if self.pitch_mm is not None else self.speed_mm_s / self.line_rate_hz

    def fraction(self, x: float) -> float:
        """How far along the run (0 at run-from, 1 at run-to) position ``x`` is."""
        span = abs(self.run_to_mm - self.run_from_mm) or 1.0
        return min(1.0, max(0.0, self.sign * (x - self.run_from_mm) / span))

    def in_region(self, x: float) -> bool:
        return self.start_mm <= x <= self.end_mm

    def before_region(self, x: float) -> bool:
        return self.sign * (x - self.first_mm) < 0

    def past_region(self, x: float) -> bool:
        return self.sign * (x - self.last_mm) >= 0


@runtime_checkable
class Flyable(Protocol):
    """A device that takes part in a fly scan."""

    def prepare(self, plan: ScanPlan) -> FlyStatus: ...

    def kickoff(self) -> FlyStatus: ...

    def complete(self) -> FlyStatus: ...

    def collect(self) -> AsyncIterator[Any]: ...

    async def stop(self) -> None: ...


PositionSink = Callable[[float, int], None]
PulseSink = Callable[[int, float], None]


# --------------------------------------------------------------------------- stage
class StageFlyer:
    """A linear stage in a fly scan: constant-speed run, polled positions, position-compare.

    ``on_position(x_mm, t_ns)`` is called for every measured position as it is polled (the
    recorder writes it); pulse sinks (``add_pulse_sink``) get ``(t_ns, position_mm)`` for every
    ``plan.line_pitch_mm`` the stage advances inside the scan region and its run-up, in the
    scan's direction.
    """

    def __init__(
        self,
        stage: LinearStage,
        *,
        on_position: PositionSink | None = None,
        position_timeout_s: float = 5.0,
        travel_speed_mm_s: float | None = None,
    ) -> None:
        self.stage = stage
        self.name = stage.name
        self.on_position = on_position
        self.position_timeout_s = position_timeout_s
        self.travel_speed_mm_s = travel_speed_mm_s
        self.plan: ScanPlan | None = None
        self.samples: list[tuple[int, float]] = []  # (t_ns, x_mm)
        self._pulse_sinks: list[PulseSink] = []
        self._next_pulse = 0
        self._poller: asyncio.Task[None] | None = None
        self._complete: FlyStatus | None = None
        self.end_passed_ns: int | None = None

    def add_pulse_sink(self, sink: PulseSink) -> None:
        self._pulse_sinks.append(sink)

    async def poll(self) -> tuple[float, int]:
        x, t = await self.stage.position(timeout=self.position_timeout_s)
        self.samples.append((t, x))
        if self.on_position is not None:
            self.on_position(x, t)
        self._emit_pulses()
        return x, t

    def prepare(self, plan: ScanPlan) -> FlyStatus:
        """Take the stage to the run-up's start (at travel speed) and reset the record."""
        self.plan = plan
        self.samples.clear()
        self._next_pulse = 0
        self.end_passed_ns = None
        self._complete = None
        dist = abs(plan.run_to_mm - plan.run_from_mm)
        speed = self.travel_speed_mm_s or plan.speed_mm_s

        async def go() -> None:
            await self.stage.move_to(
                plan.run_from_mm,
                speed_mm_s=self.travel_speed_mm_s,
                wait=True,
                timeout=10.0 + 2.0 * dist / speed,
            )

        return FlyStatus(go(), f"{self.name} prepare")

    def kickoff(self) -> FlyStatus:
        """A first position, then the constant-speed move to the run-out; done once moving."""
        plan = self._plan()

        async def go() -> None:
            await self.poll()
            await self.stage.move_to(plan.run_to_mm, speed_mm_s=plan.speed_mm_s, wait=False)
            loop = asyncio.get_running_loop()
            passed: asyncio.Future[None] = loop.create_future()
            self._complete = FlyStatus(passed, f"{self.name} complete")
            self._poller = loop.create_task(self._run(passed), name="stage-poller")

        return FlyStatus(go(), f"{self.name} kickoff")

    def complete(self) -> FlyStatus:
        """Done when a measured position is past the scan region; watch it for progress
        (``current`` mm, ``fraction`` of the run, ``phase`` run-up or scan). Fails if the stage
        stops short or the run takes more than twice its planned time. Polling (and the
        position-compare pulses) go on through the run-out until :meth:`stop`."""
        if self._complete is None:
            raise RuntimeError(f"{self.name}: complete() before kickoff()")
        return self._complete

    async def collect(self) -> AsyncIterator[tuple[int, float]]:
        """The measured positions of the scan, (t_ns, x_mm), in time order."""
        for s in list(self.samples):
            yield s

    @property
    def polling(self) -> asyncio.Task[None] | None:
        """The task polling positions while the stage flies (None before kickoff)."""
        return self._poller

    async def end_polling(self) -> None:
        """Stop polling and pulsing (bounded: a poll that ignores cancellation is left behind)."""
        await _cancel_bounded(self._poller, self.name)

    async def stop(self) -> None:
        """Stop polling (bounded) and stop the stage."""
        await self.end_polling()
        await self.stage.stop()

    def _plan(self) -> ScanPlan:
        if self.plan is None:
            raise RuntimeError(f"{self.name}: kickoff() before prepare()")
        return self.plan

    async def _run(self, passed: asyncio.Future[None]) -> None:
        try:
            await self._fly(passed)
        except asyncio.CancelledError:
            if not passed.done():
                passed.cancel()
            raise
        except Exception as e:  # noqa: BLE001 - the scan's error goes to whoever awaits complete()
            if not passed.done():
                passed.set_exception(e)
            else:  # in the run-out: the sequence's own last poll meets it again
                log.warning("%s: polling in the run-out ended: %s", self.name, e)

    async def _fly(self, passed: asyncio.Future[None]) -> None:
        plan = self._plan()
        loop = asyncio.get_running_loop()
        period = 1.0 / plan.poll_hz
        deadline = loop.time() + (plan.timeout_s or 2.0 * plan.run_s + 10.0)
        t_next = loop.time()
        stalled_since: float | None = None
        status = self._complete
        while True:
            t_next += period
            await asyncio.sleep(max(0.0, t_next - loop.time()))
            x, t = await self.poll()
            if passed.done():
                continue  # the run-out: positions and pulses only
            if status is not None:
                status.update(
                    current=x,
                    target=plan.run_to_mm,
                    fraction=plan.fraction(x),
                    phase="run-up" if plan.before_region(x) else "scan",
                )
            if plan.past_region(x):
                self.end_passed_ns = t
                passed.set_result(None)
                continue
            if len(self.samples) > 2 and abs(self.samples[-1][1] - self.samples[-2][1]) < 1e-6:
                stalled_since = stalled_since or loop.time()
                if loop.time() - stalled_since > 1.0 and not await self.stage.is_moving():
                    raise DeviceFault(
                        self.name,
                        f"stage stopped at {x:.3f} mm before the scan end {plan.last_mm} mm",
                    )
            else:
                stalled_since = None
            if loop.time() > deadline:
                raise DeviceTimeout(self.name, f"scan did not reach {plan.last_mm} mm in time")

    def _emit_pulses(self) -> None:
        """Position-compare, emulated: a pulse at ``first_mm + k * pitch`` (in the scan's
        direction, starting one run-up ahead of the region so the first lines bracket it),
        stamped with the crossing time interpolated between the bracketing polls."""
        plan = self.plan
        if not self._pulse_sinks or plan is None or len(self.samples) < 2:
            return
        (t0, x0), (t1, x1) = self.samples[-2], self.samples[-1]
        s, pitch = plan.sign, plan.line_pitch_mm
        origin = plan.run_from_mm
        while True:
            target = origin + s * self._next_pulse * pitch
            if s * (target - plan.run_to_mm) > 0:
                return
            if s * (x1 - target) < 0:  # not reached yet
                return
            if s * (x0 - target) > 0 or x1 == x0:  # passed before the previous poll (first poll)
                t = t1
            else:
                t = t0 + int((t1 - t0) * (target - x0) / (x1 - x0))
            self._next_pulse += 1
            for sink in self._pulse_sinks:
                sink(t, target)


# --------------------------------------------------------------------------- line camera
class LineCameraFlyer:
    """A line camera in a fly scan, free-running or triggered by the stage's position."""

    def __init__(self, camera: LineScanCamera, *, line_timeout_s: float | None = None) -> None:
        self.camera = camera
        self.name = camera.name
        self.plan: ScanPlan | None = None
        self.line_timeout_s = line_timeout_s
        self.dropped0 = 0

    def prepare(self, plan: ScanPlan, pulses: StageFlyer | None = None) -> FlyStatus:
        """Configure rate and integration; with ``trigger="stage_position"``, arm the camera's
        external trigger and wire it to ``pulses`` (the stage flyer's position-compare)."""
        self.plan = plan
        cam = self.camera

        async def go() -> None:
            await cam.configure(plan.line_rate_hz, plan.integration_ms)
            await cam.set_trigger(plan.trigger)
            if plan.trigger == "stage_position":
                if pulses is None:
                    raise DeviceFault(
                        self.name, "a position-triggered line camera needs the stage's pulses"
                    )
                pulses.add_pulse_sink(cam.trigger_pulse)
            self.dropped0 = cam.dropped_lines

        return FlyStatus(go(), f"{self.name} prepare")

    def kickoff(self) -> FlyStatus:
        return FlyStatus(self.camera.start(), f"{self.name} kickoff")

    def complete(self) -> FlyStatus:
        """Stop acquiring (the sequence decides when: once the stream caught up with the stage)."""
        return FlyStatus(self.camera.stop(), f"{self.name} complete")

    def collect(self) -> AsyncIterator[LineFrame]:
        """Lines as they arrive (DeviceTimeout if none within the line timeout)."""
        plan = self.plan
        period = 1.0 / plan.line_rate_hz if plan is not None else 0.05
        return self.camera.lines(timeout=self.line_timeout_s or max(1.0, 20 * period))

    @property
    def dropped_lines(self) -> int:
        return self.camera.dropped_lines - self.dropped0

    async def stop(self) -> None:
        await self.camera.stop()


async def _cancel_bounded(task: asyncio.Task[Any] | None, name: str, timeout: float = 0.5) -> None:
    if task is None or task.done():
        return
    task.cancel()
    _, stuck = await asyncio.wait({task}, timeout=timeout)
    if stuck:
        log.error("%s: task %s did not end when cancelled", name, task.get_name())
