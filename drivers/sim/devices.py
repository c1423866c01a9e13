"""Simulated devices: each implements its :mod:`drivers.base` interface over the shared world.

They run on whatever loop they are awaited on (virtual or real time). Rendering is CPU work,
so it runs on a per-device worker thread (holding virtual time while it runs), never on the
event loop.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import zlib
from typing import Any, AsyncIterator

import numpy as np

from drivers.base import (
    DepthFrame,
    DepthSensor,
    DeviceHealth,
    Light,
    LinearStage,
    LineFrame,
    LineScanCamera,
    RotationStage,
    SnapshotCamera,
    SnapshotFrame,
)
from drivers.clock import loop_time_of_ns, now_ns
from drivers.errors import DeviceDisconnected, DeviceFault, DeviceTimeout
from drivers.aio import wait_for
from drivers.geometry import PinholeIntrinsics, Pose

from .imperfections import AreaDarkModel, DepthNoiseModel, LineSensorModel, source_image
from .mechanics import AxisMechanics
from .spectra import silicon_response
from .timeloop import VirtualTimeLoop, hold_time
from .world import LINE_CAMERA_K, SNAPSHOT_K, TOF_AMPLITUDE_K, LineCameraTruth, SimWorld, srgb8

ELECTRONS_PER_DN = 4.0


class NoiseBank:
    """Pre-drawn standard normal samples; slices at random offsets give cheap fresh noise."""

    def __init__(self, rng: np.random.Generator, size: int = 1 << 22) -> None:
        self.rng = rng
        self.bank = rng.standard_normal(size, dtype=np.float32)

    def draw(self, shape: tuple[int, ...]) -> np.ndarray:
        n = int(np.prod(shape))
        if n > len(self.bank) // 2:
            return self.rng.standard_normal(shape, dtype=np.float32)
        start = int(self.rng.integers(0, len(self.bank) - n))
        return self.bank[start : start + n].reshape(shape)


def sensor_dn(
    expected: np.ndarray,
    noise: NoiseBank,
    dark_dn: float | np.ndarray,
    read_noise_dn: float,
    max_dn: int,
) -> tuple[np.ndarray, float]:
    """Digitise expected signal (DN above dark): shot noise, read noise, dark offset, clipping.
    Works in float32 in place: this runs once per line at the camera's line rate."""
    sig = np.maximum(expected, 0.0, dtype=np.float32)
    sigma = sig * np.float32(1.0 / ELECTRONS_PER_DN)
    sigma += np.float32(read_noise_dn**2)
    np.sqrt(sigma, out=sigma)
    sigma *= noise.draw(sig.shape)
    sigma += sig
    sigma += np.asarray(dark_dn, np.float32)
    sigma += np.float32(0.5)  # round to nearest on the truncating cast below
    saturated = float(np.count_nonzero(sigma >= max_dn + 0.5)) / sigma.size
    np.clip(sigma, 0.0, max_dn + 0.25, out=sigma)
    return sigma.astype(np.uint16), saturated


class _SimConnection:
    """Connection state of a simulated device: ``connect`` opens, ``close`` always succeeds,
    and every call that would need the hardware checks :meth:`_require_connected`."""

    connected = False
    name: str

    async def connect(self, timeout: float = 5.0) -> None:
        self.connected = True

    async def close(self) -> None:
        self.connected = False
        self._shutdown()

    def _require_connected(self) -> None:
        if not self.connected:
            raise DeviceDisconnected(self.name, "not connected")

    def _shutdown(self) -> None:
        """Release what the device holds (threads); nothing by default."""


class _Threaded(_SimConnection):
    """A simulated device with its own render thread."""

    _pool: concurrent.futures.ThreadPoolExecutor | None = None

    def _executor(self) -> concurrent.futures.ThreadPoolExecutor:
        if self._pool is None:
            self._pool = concurrent.futures.ThreadPoolExecutor(
                1, thread_name_prefix=f"sim-{self.name}"
            )
        return self._pool

    async def _render(self, fn, *args):
        loop = asyncio.get_running_loop()
        if isinstance(loop, VirtualTimeLoop) and not loop.realtime:
            # on virtual time nothing waits in real time: render inline, so the simulated
            # device is never slower than its specification however slow this machine is
            return fn(*args)
        return await hold_time(self._executor().submit(fn, *args))

    def _shutdown(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=False, cancel_futures=True)
            self._pool = None


# ------------------------------------------------------------------------------ motion
class SimLinearStage(_SimConnection, LinearStage):
    """In-process simulated linear stage (``serial: false``); the serial path puts the real
    Zaber driver in front of :class:`drivers.sim.zaber_controller.SimZaberController`."""

    def __init__(
        self,
        name: str,
        world: SimWorld,
        position_noise_mm: float = 0.0,
        axis: AxisMechanics | None = None,
    ) -> None:
        super().__init__(name)
        self.world = world
        resolved = axis if axis is not None else world.stage  # default: the scanning stage
        assert resolved is not None
        self.axis: AxisMechanics = resolved
        self.travel_mm = (self.axis.low, self.axis.high)
        self.position_noise_mm = position_noise_mm

    def _t(self) -> float:
        return asyncio.get_running_loop().time()

    async def describe(self) -> dict[str, Any]:
        return {
            "model": "simulated linear stage",
            "travel_mm": list(self.travel_mm),
            "max_speed_mm_s": self.axis.max_speed,
            "accel_mm_s2": self.axis.accel,
        }

    async def home(self, timeout: float = 60.0) -> None:
        self._require_connected()
        arrival = self.axis.home(self._t())
        await self._wait_until(arrival, timeout)

    async def _wait_until(self, arrival: float, timeout: float) -> None:
        delay = arrival - self._t()
        if delay > timeout:
            raise DeviceTimeout(self.name, f"move needs {delay:.1f} s, timeout {timeout:.1f} s")
        await asyncio.sleep(max(0.0, delay))

    async def move_to(
        self,
        position_mm: float,
        speed_mm_s: float | None = None,
        wait: bool = True,
        timeout: float = 60.0,
    ) -> None:
        self._require_connected()
        try:
            arrival = self.axis.move_abs(self._t(), position_mm, speed_mm_s, ripple=True)
        except ValueError as e:
            raise DeviceFault(self.name, str(e)) from None
        self.world.events.append((self._t(), f"{self.name} move_to {position_mm:.3f}"))
        if wait:
            await self._wait_until(arrival, timeout)

    async def move_at(self, speed_mm_s: float) -> None:
        self._require_connected()
        self.axis.move_vel(self._t(), speed_mm_s)

    async def position(self, timeout: float = 5.0) -> tuple[float, int]:
        self._require_connected()
        x = self.axis.reported(self._t())
        if self.position_noise_mm:
            x += float(self.world.rng.normal(0, self.position_noise_mm))
        return x, now_ns()

    async def is_moving(self, timeout: float = 5.0) -> bool:
        self._require_connected()
        return self.axis.busy(self._t())

    async def stop(self, timeout: float = 5.0) -> None:
        self.axis.stop(self._t())
        self.world.events.append((self._t(), f"{self.name} stop"))


class SimRotationStage(_SimConnection, RotationStage):
    def __init__(self, name: str, world: SimWorld) -> None:
        super().__init__(name)
        assert world.rotation is not None
        self.world = world
        self.axis = world.rotation

    async def describe(self) -> dict[str, Any]:
        return {
            "model": "simulated rotating holder",
            "axis_position_mm": self.world.rotation_axis_mm.tolist(),
        }

    def _t(self) -> float:
        return asyncio.get_running_loop().time()

    async def _arrive(self, arrival: float, timeout: float) -> None:
        delay = arrival - self._t()
        if delay > timeout:
            raise DeviceTimeout(self.name, f"rotation needs {delay:.1f} s, timeout {timeout:.1f} s")
        await asyncio.sleep(max(0.0, delay))

    async def home(self, timeout: float = 60.0) -> None:
        """To 0 degrees (a rotary axis has no end to home against; a Zaber rotary homes to its
        index mark, 0)."""
        self._require_connected()
        await self._arrive(self.axis.home(self._t()), timeout)

    async def move_to(
        self, position: float, speed: float | None = None, wait: bool = True, timeout: float = 60.0
    ) -> None:
        self._require_connected()
        try:
            arrival = self.axis.move_abs(self._t(), position, speed)
        except ValueError as e:
            raise DeviceFault(self.name, str(e)) from None
        if wait:
            await self._arrive(arrival, timeout)
        elif arrival - self._t() > timeout:
            raise DeviceTimeout(
                self.name, f"rotation needs {arrival - self._t():.1f} s, timeout {timeout:.1f} s"
            )

    async def position(self, timeout: float = 5.0) -> tuple[float, int]:
        self._require_connected()
        return self.axis.position(self._t()), now_ns()

    async def is_moving(self, timeout: float = 5.0) -> bool:
        self._require_connected()
        return self.axis.busy(self._t())

    async def stop(self, timeout: float = 5.0) -> None:
        self.axis.stop(self._t())


# ------------------------------------------------------------------------------ light
class SimLight(_SimConnection, Light):
    def __init__(self, name: str, world: SimWorld) -> None:
        super().__init__(name)
        self.world = world

    async def describe(self) -> dict[str, Any]:
        lamp = self.world.lamps[self.name]
        # what a driver knows is the station file's (nominal) position, not the hidden truth
        nominal = {light.name: light.position_mm for light in self.world.config.devices.lights}
        return {
            "model": "simulated halogen lamp",
            "position_mm": list(nominal.get(self.name, ())),
            "power_w": lamp.power_w,
        }

    async def set_on(self, on: bool, timeout: float = 2.0) -> None:
        if on:  # switching off is always allowed: it is the safe state
            self._require_connected()
        self.world.lamps[self.name].switch(bool(on), asyncio.get_running_loop().time())
        self.world.events.append(
            (asyncio.get_running_loop().time(), f"{self.name} {'on' if on else 'off'}")
        )

    async def is_on(self, timeout: float = 2.0) -> bool:
        return self.world.lamps[self.name].on

    async def make_safe(self) -> None:
        self.world.lamps[self.name].switch(False, asyncio.get_running_loop().time())


# ------------------------------------------------------------------------------ line camera
class SimLineCamera(_Threaded, LineScanCamera):
    """Free-running pushbroom camera: line k is exposed over [t0 + k/rate, + integration] and
    rendered from the scene at the stage position of mid-exposure."""

    def __init__(
        self, name: str, cfg, world: SimWorld, supersample: int = 2, head: str | None = None
    ) -> None:
        super().__init__(name)
        self.cfg = cfg
        self.world = world
        self.head = head
        self.pixels = cfg.pixels
        self.wavelengths_nm = cfg.bands.wavelengths()
        self.max_dn = (1 << cfg.bit_depth) - 1
        self.frame_rate_hz = cfg.frame_rate_hz
        self.integration_ms = cfg.integration_ms
        truth = world.truth
        if truth.line_camera_pose is None or truth.line_camera_optics is None:
            raise ValueError(
                f"{name}: the simulated station has no line camera (devices.line_camera is not set)"
            )
        # a head of a several-head station renders from that head's pose and optics
        th = truth.head(head) if head is not None else None
        self.truth = (
            LineCameraTruth(th.line_camera_pose, th.line_camera_optics)
            if th is not None
            else LineCameraTruth(truth.line_camera_pose, truth.line_camera_optics)
        )
        sim = world.sim_config
        wl = self.wavelengths_nm
        stream = [int(sim.seed) & 0xFFFFFFFF, 0x11E]
        if head is not None:  # each head's spectrograph has its own imperfections
            stream.append(zlib.crc32(head.encode()))
        self.sensor = LineSensorModel.draw(
            sim.imperfections.line_camera,
            cfg.pixels,
            len(wl),
            np.random.default_rng(stream),
            sim.ideal,
            float(wl[1] - wl[0]) if len(wl) > 1 else 1.0,
        )
        self.supersample = supersample
        self._response = (
            LINE_CAMERA_K * cfg.gain_dn_per_unit * silicon_response(self.wavelengths_nm)
        ).astype(np.float32)
        self._noise = NoiseBank(world.device_rng())
        self._queue: asyncio.Queue[LineFrame] | None = None
        self._task: asyncio.Task | None = None
        self._dropped = 0
        self._counter = 0
        self._external = False  # line exposures start on trigger pulses, not the camera's clock
        self._pulses: asyncio.Queue[int] | None = None
        self.shutter_closed = False

    async def set_shutter(self, closed: bool) -> None:
        if not getattr(self.cfg, "shutter", False):
            raise DeviceFault(
                self.name, "this simulated camera has no shutter (line_camera.shutter)"
            )
        self.shutter_closed = bool(closed)

    async def close(self) -> None:
        await self.stop()
        await super().close()

    async def set_trigger(self, trigger: str) -> None:
        """``stage_position``: one line per :meth:`trigger_pulse` (the stage's position-compare)."""
        if trigger not in ("internal", "stage_position"):
            raise DeviceFault(self.name, f"no {trigger} trigger input")
        self._external = trigger == "stage_position"

    def trigger_pulse(self, t_ns: int, position_mm: float) -> None:
        """A trigger edge at host time ``t_ns`` (the exposure starts then)."""
        if self._external and self._pulses is not None:
            self._pulses.put_nowait(t_ns)

    async def describe(self) -> dict[str, Any]:
        return {
            "model": "simulated pushbroom line camera",
            "pixels": self.pixels,
            "bands": len(self.wavelengths_nm),
            "wavelengths_nm": self.wavelengths_nm.tolist(),
            "bit_depth": self.cfg.bit_depth,
            "frame_rate_hz": self.frame_rate_hz,
            "integration_ms": self.integration_ms,
        }

    async def configure(self, frame_rate_hz: float, integration_ms: float) -> None:
        if integration_ms > 1000.0 / frame_rate_hz:
            raise DeviceFault(
                self.name,
                f"integration {integration_ms} ms exceeds frame period at {frame_rate_hz} Hz",
            )
        self.frame_rate_hz = frame_rate_hz
        self.integration_ms = integration_ms

    @property
    def dropped_lines(self) -> int:
        return self._dropped

    def render_line(self, t_mid: float) -> tuple[np.ndarray, float]:
        """Noise-free expected DN above dark (pixels, bands) for an exposure centred on ``t_mid``."""
        # one stage position per line: the motion during a 12 ms exposure (0.17 mm at 14 mm/s) is
        # below the line pitch, and the chessboard's analytic box filter already blurs edges
        position = self.world.stage_position(t_mid)
        if self.shutter_closed:  # no light reaches the sensor: its dark level only
            return np.zeros((self.pixels, len(self.wavelengths_nm)), np.float32), position
        source = getattr(self.world, "calibration_source", None)
        if source is not None:  # a spectral-line lamp or a comb target fills the slit
            return source_image(
                source, self.pixels, self.wavelengths_nm, 0.5 * self.max_dn
            ), position
        speed = abs(self.world.stage.velocity(t_mid)) if self.world.stage is not None else 0.0
        half = self.integration_ms / 2000.0
        dn = self.world.line_radiance(
            self.truth,
            self.wavelengths_nm,
            [position],
            ss_v=self.supersample,
            band_scale=self._response * self.integration_ms,
            scan_blur_mm=speed * self.integration_ms / 1000.0,
            exposure_s=(t_mid - half, t_mid + half),
        )
        return dn, position

    def expected_dn(self, t_mid: float) -> np.ndarray:
        """Noise-free DN above dark as the real sensor records it: the ideal image through the
        spectrograph's smile and keystone and the pixels' gains."""
        ideal, _ = self.render_line(t_mid)
        return self.sensor.record(ideal)

    def dark_level(self, t_mid: float) -> np.ndarray | float:
        """Expected dark level (DN): per pixel and band, at the sensor's temperature at ``t_mid``."""
        return self.sensor.dark_dn(self.cfg.dark_dn, self.integration_ms, t_mid)

    def _produce(self, t_mid: float) -> tuple[np.ndarray, float]:
        return sensor_dn(
            self.expected_dn(t_mid),
            self._noise,
            self.dark_level(t_mid),
            self.cfg.read_noise_dn,
            self.max_dn,
        )

    async def start(self) -> None:
        self._require_connected()
        if self._task is not None:
            return
        self._queue = asyncio.Queue()
        self._pulses = asyncio.Queue()
        run = self._run_triggered if self._external else self._run
        self._task = asyncio.get_running_loop().create_task(run(), name=f"{self.name}-acquire")

    def _deliver(self, frame: LineFrame) -> None:
        assert self._queue is not None
        if self._queue.qsize() >= self.cfg.buffer_lines:
            self._queue.get_nowait()
            self._dropped += 1
        self._queue.put_nowait(frame)

    async def _run_triggered(self) -> None:
        """One line per trigger pulse, rendered at the stage position of its mid-exposure;
        a pulse during the previous exposure is missed, as a real sensor's is (overtrigger)."""
        loop = asyncio.get_running_loop()
        assert self._pulses is not None
        t_free = -float("inf")
        while True:
            t_ns = await self._pulses.get()
            t_start = loop_time_of_ns(t_ns)
            if t_start < t_free - 1e-9:
                self._dropped += 1
                continue
            t_free = t_start + self.integration_ms / 1000.0
            t_end = t_start + self.integration_ms / 1000.0
            await asyncio.sleep(max(0.0, t_end - loop.time()))
            data, sat = await self._render(self._produce, (t_start + t_end) / 2)
            self._deliver(
                LineFrame(self._counter, t_ns, data, self.integration_ms, saturated_fraction=sat)
            )
            self._counter += 1

    async def _run(self) -> None:
        loop = asyncio.get_running_loop()
        period = 1.0 / self.frame_rate_hz
        t0 = loop.time()
        k = 0
        assert self._queue is not None
        while True:
            t_start = t0 + k * period
            t_end = t_start + self.integration_ms / 1000.0
            await asyncio.sleep(max(0.0, t_end - loop.time()))
            data, sat = await self._render(self._produce, (t_start + t_end) / 2)
            stamp = now_ns() - int(round((loop.time() - t_start) * 1e9))
            frame = LineFrame(
                self._counter, stamp, data, self.integration_ms, saturated_fraction=sat
            )
            self._counter += 1
            if self._queue.qsize() >= self.cfg.buffer_lines:
                self._queue.get_nowait()
                self._dropped += 1
            self._queue.put_nowait(frame)
            k += 1
            # frames the hardware exposed while this host was late (a busy machine, a slow
            # render) are delivered late, not lost, while they fit in the camera's buffer;
            # beyond it the camera overruns and skips them, as a real camera does
            behind = int((loop.time() - (t0 + k * period)) // period)
            room = self.cfg.buffer_lines - self._queue.qsize()
            if behind > room:
                lost = behind - max(room, 0)
                self._dropped += lost
                self._counter += lost
                k += lost

    async def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
            try:
                await self._task
            except (asyncio.CancelledError, Exception):
                pass
            self._task = None
            self._pulses = None

    async def lines(self, timeout: float = 1.0) -> AsyncIterator[LineFrame]:
        if self._queue is None:
            raise DeviceFault(self.name, "acquisition not started")
        while True:
            try:
                yield await wait_for(self._queue.get(), timeout)
            except asyncio.TimeoutError:
                if (
                    self._task is not None
                    and self._task.done()
                    and self._task.exception() is not None
                ):
                    raise DeviceFault(
                        self.name, f"acquisition failed: {self._task.exception()!r}"
                    ) from None
                raise DeviceTimeout(self.name, f"no line within {timeout:.2f} s") from None


# ------------------------------------------------------------------------------ depth
COLOR_EXPOSURE_MS = (0.01, 200.0)  # the colour camera's exposure range
AE_TARGET = (
    0.85  # auto-exposure: the image's highlights (AE_PERCENTILE) at this fraction of full scale
)
AE_PERCENTILE = 99.5
AE_MAX_STEP = 4.0  # at most this factor from one frame's exposure to the next


def auto_exposure_step(linear: np.ndarray, exposure_ms: float) -> float:
    """The next frame's exposure (ms) of the sim colour camera's auto-exposure, from this frame's
    linear image per ms (full scale 1): highlight metering -- the brightest pixels' brightest
    channel (its ``AE_PERCENTILE``-th percentile) is brought to ``AE_TARGET`` of full scale, by at most a
    factor ``AE_MAX_STEP`` a frame (a RealSense RGB sensor's auto-exposure also converges over a
    few frames; it meters the mean of a region of interest instead, which a bright target on a
    dark background would still clip). A black image opens the exposure by ``AE_MAX_STEP``."""
    peak = np.asarray(linear, float).max(axis=2)
    metered = (
        float(np.percentile(peak, AE_PERCENTILE)) * exposure_ms
    )  # clipping is 1.0: this is unclipped
    factor = (
        AE_MAX_STEP
        if metered <= 0
        else float(np.clip(AE_TARGET / metered, 1 / AE_MAX_STEP, AE_MAX_STEP))
    )
    return float(np.clip(exposure_ms * factor, *COLOR_EXPOSURE_MS))


class SimDepthSensor(_Threaded, DepthSensor):
    """ToF (``sim_tof``: depth + IR amplitude) or RGB-D (``sim_rgbd``: colour + registered
    depth). Depth noise grows with the square of range: sigma = noise_mm_at_700 * (z / 700)^2."""

    def __init__(self, name: str, cfg, world: SimWorld, head: str | None = None) -> None:
        super().__init__(name)
        self.cfg = cfg
        self.world = world
        self.head = head
        self.modality = "tof" if cfg.kind == "sim_tof" else "rgbd"
        th = world.truth.head(head) if head is not None else None
        # its factory calibration, reported with every frame; its pose is hidden truth
        self.intrinsics = th.depth_intrinsics if th is not None else world.truth.depth_intrinsics
        self.pose: Pose = th.depth_pose if th is not None else world.truth.depth_pose
        self.rng = world.device_rng()
        sim = world.sim_config
        # the IR amplitude of a 50 % surface at 0.7 m: the noise_mm_at_700 reference
        self.errors = DepthNoiseModel(
            sim.imperfections.depth,
            self.modality,
            self.intrinsics.fx,
            self.rng,
            TOF_AMPLITUDE_K * 0.5 / 0.49,
            sim.ideal,
        )
        self._cache: tuple[tuple, Any, dict] | None = None  # (key, the scene it keys on, render)
        self._seq = 0
        # frames carry the colour image (RGB-D); off: the colour render is not made at all
        self.color_enabled = self.modality == "rgbd"
        # the colour camera's exposure (RGB-D): fixed, or auto (None) as a RealSense's RGB sensor
        self.color_exposure_ms = float(getattr(cfg, "color_exposure_ms", 10.0))
        self.color_auto_exposure = bool(getattr(cfg, "color_auto_exposure", False))

    async def describe(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "model": f"simulated {'ToF' if self.modality == 'tof' else 'RGB-D'} depth sensor",
            "modality": self.modality,
            "intrinsics": self.intrinsics.to_dict(),
            "range_mm": [self.cfg.min_range_mm, self.cfg.max_range_mm],
        }
        if self.modality == "rgbd":
            out.update(
                color_exposure_ms=self.color_exposure_ms,
                color_auto_exposure=self.color_auto_exposure,
            )
        return out

    async def set_color_exposure(self, exposure_ms: float | None) -> float | None:
        """The colour camera's exposure: ``exposure_ms``, or None for auto-exposure
        (:func:`auto_exposure_step`); returns the previous setting (None: it was auto)."""
        if self.modality != "rgbd":
            raise DeviceFault(self.name, "a ToF sensor has no colour camera")
        if (
            exposure_ms is not None
            and not COLOR_EXPOSURE_MS[0] <= exposure_ms <= COLOR_EXPOSURE_MS[1]
        ):
            raise DeviceFault(
                self.name,
                f"colour exposure {exposure_ms} ms outside {COLOR_EXPOSURE_MS[0]}.."
                f"{COLOR_EXPOSURE_MS[1]} ms",
            )
        previous = None if self.color_auto_exposure else self.color_exposure_ms
        self.color_auto_exposure = exposure_ms is None
        if exposure_ms is not None:
            self.color_exposure_ms = float(exposure_ms)
        return previous

    async def set_color_enabled(self, enabled: bool) -> bool:
        """Colour on or off in the frames (RGB-D; a ToF sensor has none: stays off); off, the
        colour render (the costliest part of a frame of a new scene) is skipped. Returns the
        previous setting."""
        previous = self.color_enabled
        self.color_enabled = bool(enabled) and self.modality == "rgbd"
        return previous

    def _color(self, clean: dict) -> tuple[np.ndarray, float]:
        """This frame's sRGB colour at the current exposure (encoded once per scene and
        exposure), and that exposure; auto-exposure then sets the next frame's."""
        exposure = self.color_exposure_ms
        linear = clean["color_linear"]
        if self.color_auto_exposure:
            self.color_exposure_ms = auto_exposure_step(linear, exposure)
        cached = clean.get("color_srgb")
        if cached is None or cached[0] != exposure:
            cached = clean["color_srgb"] = (exposure, srgb8(linear * exposure))
        return cached[1], exposure

    def _clean(self, t: float) -> dict:
        carrier = self.world.carrier_pose(t)
        key = (
            tuple(np.round(carrier.matrix().ravel(), 6)),
            id(self.world.scene),
            tuple(lamp.on for lamp in self.world.lamps.values()),
        )
        if self._cache is not None and self._cache[0] == key:
            out = self._cache[2]
        else:
            out = self.world.depth_render(self.pose, self.intrinsics, t)
            # the scene is held with the render, so its id cannot be reused by another scene
            self._cache = (key, self.world.scene, out)
        if self.color_enabled and "color_linear" not in out:
            out["color_linear"] = self.world.rgb_linear(self.pose, self.intrinsics, t)
        return out

    def _still(self, clean: dict) -> dict:
        """What every frame of one clean render shares (noise sigma, systematic bias, depth
        jumps, out-of-range pixels): functions of the clean render alone, computed once per
        render and kept beside it, so frames of a still scene pay only for their random draws."""
        still = clean.get("still")
        if still is None:
            z = clean["depth_mm"]
            sigma = self.cfg.noise_mm_at_700 * (np.nan_to_num(z, nan=700.0) / 700.0) ** 2
            still = clean["still"] = {
                "sigma": sigma * self.errors.sigma_gain(clean.get("amplitude")),
                "biased": z + self.errors.systematic(z),
                "edges": self.errors.edge_map(z),
                "invalid": (
                    ~np.isfinite(z)
                    | (z < self.cfg.min_range_mm)
                    | (z > self.cfg.max_range_mm)
                    | (clean["incidence_deg"] > self.cfg.max_incidence_deg)
                ),
            }
        return still

    def _frame(self, t: float) -> dict:
        clean = self._clean(t)
        z = clean["depth_mm"]
        still = self._still(clean)
        noisy = still["sigma"] * self.errors.unit_noise(z.shape)
        noisy += still["biased"]
        noisy = self.errors.quantise(self.errors.apply_edges(still["edges"], noisy))
        invalid = still["invalid"] | (self.rng.random(z.shape) < self.cfg.dropout_fraction)
        noisy = noisy.astype(np.float32)
        noisy[invalid] = np.nan
        amp = None
        if self.modality == "tof":
            a = clean["amplitude"]
            amp = (
                a + np.sqrt(np.clip(a, 0, None)) * self.rng.standard_normal(a.shape) + 5.0
            ).astype(np.float32)
        color, exposure = self._color(clean) if self.color_enabled else (None, None)
        return {"depth": noisy, "amplitude": amp, "color": color, "color_exposure_ms": exposure}

    async def capture(self, timeout: float = 5.0) -> DepthFrame:
        self._require_connected()
        loop = asyncio.get_running_loop()
        await asyncio.sleep(1.0 / self.cfg.frame_rate_hz)
        t = loop.time()
        out = await self._render(self._frame, t)
        self._seq += 1
        return DepthFrame(
            out["depth"],
            self.intrinsics,
            now_ns(),
            self._seq,
            amplitude=out["amplitude"],
            color=out["color"],
            color_exposure_ms=out["color_exposure_ms"],
        )

    async def health(self) -> DeviceHealth:
        return DeviceHealth(self.connected, "" if self.connected else "not connected")


# ------------------------------------------------------------------------------ snapshot
class SimSnapshotCamera(_Threaded, SnapshotCamera):
    def __init__(self, name: str, cfg, world: SimWorld, supersample: int = 2) -> None:
        super().__init__(name)
        self.cfg = cfg
        self.world = world
        self.wavelengths_nm = cfg.bands.wavelengths()
        self.intrinsics = cfg.intrinsics.to_intrinsics()  # nominal: what the driver reports
        truth = world.truth
        if truth.snapshot_intrinsics is None or truth.snapshot_pose is None:
            raise ValueError(
                f"{name}: the simulated station has no snapshot camera (devices.snapshot_camera is not set)"
            )
        self.true_intrinsics: PinholeIntrinsics = truth.snapshot_intrinsics  # hidden truth, renders
        self.pose: Pose = truth.snapshot_pose  # hidden truth
        self.max_dn = (1 << cfg.bit_depth) - 1
        self.supersample = supersample
        self._noise = NoiseBank(world.device_rng(), size=1 << 21)
        sim = world.sim_config
        shape = (self.true_intrinsics.height, self.true_intrinsics.width, len(self.wavelengths_nm))
        # its own generator (as the line camera's): drawing it leaves the other devices' noise as it was
        self.sensor = AreaDarkModel.draw(
            sim.imperfections.snapshot_camera,
            shape,
            np.random.default_rng([int(sim.seed) & 0xFFFFFFFF, 0x5AD]),
            sim.ideal,
        )
        self._seq = 0
        self._shading_cache: tuple[tuple, tuple, np.ndarray] | None = None

    async def describe(self) -> dict[str, Any]:
        return {
            "model": "simulated snapshot multispectral camera",
            "bands": len(self.wavelengths_nm),
            "wavelengths_nm": self.wavelengths_nm.tolist(),
            "intrinsics": self.intrinsics.to_dict(),
            "bit_depth": self.cfg.bit_depth,
        }

    def _shading(self, t: float) -> np.ndarray | None:
        """The scene's shading coefficients (:meth:`SimWorld.pinhole_shading`), kept while the
        carrier, the scene and the set of lamps on stay the same (auto-exposure retakes the
        same still scene at other integrations); None with every lamp off."""
        w = self.world
        if not w.lamps_on():
            return None
        key = (
            tuple(np.round(w.carrier_pose(t).matrix().ravel(), 6)),
            id(w.scene),
            id(w.raycaster),
            tuple(
                (lamp.on, *np.asarray(lamp.position_mm, float).tolist())
                for lamp in w.lamps.values()
            ),
        )
        if self._shading_cache is None or self._shading_cache[0] != key:
            # the scene and raycaster are held with it, so their ids cannot be reused by others
            shading = w.pinhole_shading(self.pose, self.true_intrinsics, t, self.supersample)
            self._shading_cache = (key, (w.scene, w.raycaster), shading)
        return self._shading_cache[2]

    def expected(self, t: float, integration_ms: float) -> np.ndarray:
        rad = self.world.pinhole_radiance(
            self.pose,
            self.true_intrinsics,
            t,
            self.wavelengths_nm,
            ss=self.supersample,
            exposure_ms=integration_ms,
            shading=self._shading(t),
        )
        resp = SNAPSHOT_K * self.cfg.gain_dn_per_unit * silicon_response(self.wavelengths_nm)
        return rad * resp * integration_ms

    def dark_dn(self, t: float, integration_ms: float) -> np.ndarray:
        """The sensor's expected dark level (rows, cols, bands) at loop time ``t`` (hidden truth)."""
        return self.sensor.dark_dn(self.cfg.dark_dn, integration_ms, t)

    def _shoot(self, t: float, integration_ms: float) -> np.ndarray:
        dn, _ = sensor_dn(
            self.expected(t, integration_ms),
            self._noise,
            self.dark_dn(t, integration_ms),
            self.cfg.read_noise_dn,
            self.max_dn,
        )
        return dn

    async def capture(self, integration_ms: float, timeout: float = 5.0) -> SnapshotFrame:
        self._require_connected()
        loop = asyncio.get_running_loop()
        t0 = loop.time()
        await asyncio.sleep(integration_ms / 1000.0)
        cube = await self._render(self._shoot, t0 + integration_ms / 2000.0, integration_ms)
        self._seq += 1
        return SnapshotFrame(
            cube, self.wavelengths_nm, self.intrinsics, now_ns(), integration_ms, self._seq
        )
