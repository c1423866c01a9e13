"""Station assembly: the drivers a config names, built by ``kind`` (real or sim).

This module is the device registry, the one place outside ``drivers/sim/`` (and tests and
benchmarks) that imports the simulator: a config ``kind`` maps to its driver class here, and a
simulated station's world, clock (:func:`run_on_station_clock`), gauge capture and reference rig
are reached through it (``tests/test_no_sim_in_production.py`` checks it).

Real drivers import their vendor SDKs lazily, so a station file that asks for a device whose
SDK is absent fails at connect time with :class:`drivers.errors.MissingDriverExtra`, naming the
extra to install, and a sim station needs none of them.
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import AsyncIterator
from dataclasses import dataclass, field
from typing import Any, Coroutine, TypeVar

from drivers.base import (
    DepthSensor,
    Device,
    Light,
    LinearStage,
    LineScanCamera,
    RotationStage,
    SnapshotCamera,
)

from plantfuse_station.config import StationConfig
from plantfuse_station.stages.contracts import CaptureInputs

T = TypeVar("T")


class StationConnectError(RuntimeError):
    """Devices that could not be connected, every one of them (name -> reason)."""

    def __init__(self, problems: dict[str, str]) -> None:
        self.problems = problems
        super().__init__("; ".join(f"{name}: {why}" for name, why in problems.items()))


def serial_port_hint(port: str) -> str:
    """What to try when a serial port cannot be opened: the ports present (with their USB ids),
    or the permission to fix."""
    import os

    if "://" in port:
        return ""
    if os.path.exists(port):
        if not os.access(port, os.R_OK | os.W_OK):
            return f"{port} exists but this user may not open it (add the user to the 'dialout' group, or a udev rule)"
        return ""
    try:
        from serial.tools import list_ports

        ports = [
            f"{p.device} ({p.vid:04x}:{p.pid:04x} {p.description})"
            if p.vid is not None
            else p.device
            for p in list_ports.comports()
        ]
    except Exception:  # noqa: BLE001 - the hint is a courtesy
        ports = []
    present = ", ".join(ports) if ports else "none"
    return f"{port} is not present; serial ports present: {present} (check the cable, or set the port in the station file)"


@dataclass(frozen=True)
class StationHead:
    """One pushbroom head's devices: its line camera and its depth sensor. ``topic_head`` is the
    name its recorded topics carry (None for the primary head, which keeps the one-head topics;
    :func:`plantfuse_station.recordings.schemas.head_topic`)."""

    name: str
    line_camera: LineScanCamera
    depth: DepthSensor
    topic_head: str | None


@dataclass
class Station:
    config: StationConfig
    depth: DepthSensor
    lights: list[Light]
    stage: LinearStage | None = None
    rotation: RotationStage | None = None
    line_camera: LineScanCamera | None = None
    snapshot_camera: SnapshotCamera | None = None
    positioner: LinearStage | None = None
    world: Any = None  # drivers.sim.world.SimWorld for a simulated station
    _closers: list[Any] = field(default_factory=list)
    retry_log: list[Any] = field(
        default_factory=list
    )  # filled by plantfuse_station.acquisition.retry.with_retries
    never_connected: set[str] = field(
        default_factory=set
    )  # devices whose connect failed and never succeeded
    record_tap: Any = (
        None  # set by the daemon: live observers of each recorded message (operation.observer)
    )
    # the pushbroom heads after the primary one (whose devices are line_camera and depth)
    other_heads: list[StationHead] = field(default_factory=list)

    def heads(self) -> list[StationHead]:
        """Every pushbroom head, the primary one (``line_camera`` + ``depth``) first; empty for a
        station without a line camera."""
        if self.line_camera is None:
            return []
        names = self.config.head_names()
        primary = StationHead(names[0] if names else "top", self.line_camera, self.depth, None)
        return [primary, *self.other_heads]

    def devices(self) -> dict[str, Device]:
        out: dict[str, Device] = {}
        for dev in (
            self.stage,
            self.rotation,
            self.positioner,
            self.line_camera,
            self.snapshot_camera,
            self.depth,
            *(d for h in self.other_heads for d in (h.line_camera, h.depth)),
            *self.lights,
        ):
            if dev is not None:
                out[dev.name] = dev
        return out

    async def connect(self, timeout: float = 10.0) -> None:
        """Connect every device (all of them tried, concurrently); raises
        :class:`StationConnectError` listing every one that failed, with a hint for serial ports."""
        devices = self.devices()
        results = await asyncio.gather(
            *(dev.connect(timeout) for dev in devices.values()), return_exceptions=True
        )
        problems: dict[str, str] = {}
        for (name, dev), res in zip(devices.items(), results):
            if isinstance(res, asyncio.CancelledError):
                raise res
            if isinstance(res, BaseException):
                if not isinstance(res, Exception):
                    raise res
                if getattr(dev, "_ever_connected", False) is False:
                    self.never_connected.add(name)
                problems[name] = self._connect_problem(name, res)
            else:
                self.never_connected.discard(name)
                try:
                    dev._ever_connected = True  # type: ignore[attr-defined]
                except AttributeError:
                    pass
        if problems:
            raise StationConnectError(problems)

    def _connect_problem(self, name: str, e: Exception) -> str:
        from drivers.errors import DeviceError

        text = str(e) if isinstance(e, DeviceError) else f"{type(e).__name__}: {e}"
        prefix = f"{name}: "
        text = text[len(prefix) :] if text.startswith(prefix) else text
        port = self._port_of(name)
        hint = serial_port_hint(port) if port else ""
        return text + (f" -- {hint}" if hint else "")

    def _port_of(self, name: str) -> str:
        d = self.config.devices
        for dev_name, c in (
            ("stage", d.stage),
            ("rotation", d.rotation),
            ("positioner", d.positioner),
        ):
            if name == dev_name and c is not None:
                return str(getattr(c, "port", "") or "")
        return ""

    async def make_safe(self) -> list[str]:
        """Stop every motion and switch every lamp off, verified by read-back and retried with
        back-off (:mod:`plantfuse_station.acquisition.safety`); returns the problems met (never raises),
        so one failing device does not leave another unsafe."""
        from plantfuse_station.acquisition.safety import make_safe_all

        # a device that never connected was never driven by us: "not safe" is not said of it
        devices = {n: d for n, d in self.devices().items() if n not in self.never_connected}
        return (await make_safe_all(devices)).messages()

    @contextlib.asynccontextmanager
    async def connected(self) -> AsyncIterator[Station]:
        """The station connected for one piece of work (a calibration's captures), then made safe
        and closed however the work ends."""
        await self.connect()
        try:
            yield self
        finally:
            await self.make_safe()
            await self.close()

    async def close(self) -> None:
        for dev in self.devices().values():
            try:
                await dev.close()
            except Exception:  # noqa: BLE001
                pass
        for closer in self._closers:
            res = closer()
            if asyncio.iscoroutine(res):
                await res

    async def describe(self) -> dict[str, Any]:
        return {name: await dev.describe() for name, dev in self.devices().items()}


def build_station(cfg: StationConfig) -> Station:
    """Construct (without connecting) the devices of ``cfg``."""
    world = None
    if is_simulated(cfg):
        from drivers.sim.world import SimWorld

        world = SimWorld.from_config(cfg)
    d = cfg.devices
    closers: list[Any] = []
    stage = _build_stage(d.stage, world, closers) if d.stage is not None else None
    positioner = (
        _build_stage(
            d.positioner,
            world,
            closers,
            "positioner",  # only SimWorld.from_config sets a positioner
            getattr(world, "positioner", None) if world else None,
        )
        if d.positioner is not None
        else None
    )
    rotation = _build_rotation(d.rotation, world, closers) if d.rotation is not None else None
    heads = d.heads or []
    primary = heads[0].name if heads else None  # a one-head file renders its one head as today
    line = (
        _build_line_camera(d.line_camera, world, head=primary)
        if d.line_camera is not None
        else None
    )
    snap = _build_snapshot(d.snapshot_camera, world) if d.snapshot_camera is not None else None
    depth = _build_depth(d.depth, world, head=primary)
    lights = [_build_light(light, world) for light in d.lights]
    others = [
        StationHead(
            h.name,
            _build_line_camera(h.line_camera, world, f"{h.name}_line_camera", head=h.name),
            _build_depth(h.depth_sensor, world, f"{h.name}_depth", head=h.name),
            h.name,
        )
        for h in heads[1:]
    ]
    station = Station(cfg, depth, lights, stage, rotation, line, snap, positioner, world, closers)
    station.other_heads = others
    return station


def is_simulated(cfg: StationConfig) -> bool:
    """Does ``cfg`` need the simulated world (a sim station, or any device of a sim kind)?"""
    return cfg.is_simulated or any(k.startswith("sim") for k in _kinds(cfg))


def run_on_station_clock(
    cfg: StationConfig,
    main: Coroutine[Any, Any, T],
    *,
    virtual: bool = True,
    start_wall_ns: int | None = None,
) -> T:
    """Run ``main`` on the clock the station lives on: a simulated station on the simulator's
    virtual-time loop (``virtual=False``: paced like real time), hardware on asyncio's own loop.
    Code that waits for real work off the loop holds that clock through :func:`drivers.clock.hold`.

    The station is owned (:func:`~plantfuse_station.acquisition.station_lock.station_lock`) while
    ``main`` runs: another owner (a daemon, a capture, a calibration) makes this raise
    :class:`~plantfuse_station.acquisition.station_lock.StationBusy` before any device is opened."""
    from plantfuse_station.acquisition.station_lock import StationBusy, station_lock

    with contextlib.ExitStack() as owned:
        try:
            owned.enter_context(station_lock(cfg.station_id))
        except StationBusy:
            main.close()  # never awaited: no "coroutine was never awaited" warning
            raise
        if is_simulated(cfg):
            from drivers.sim.timeloop import run

            return run(main, virtual=virtual, start_wall_ns=start_wall_ns)
        return asyncio.run(main)


def _gauge_inputs(cfg: StationConfig, station: StationConfig, scan: Any) -> CaptureInputs:
    """One head's simulated gauge scan as the capture inputs a gauge calibration takes."""
    return CaptureInputs(
        capture_id=f"{cfg.station_id}-gauge-sim",
        station=station,
        calibration=None,
        family="pushbroom",
        plant_id="gauge",
        depth=scan.depth,
        depth_stage_position_mm=scan.depth_stage_position_mm,
        cube=scan.cube,
        wavelengths_nm=scan.wavelengths_nm,
        line_positions_mm=scan.line_positions_mm,
        line_timestamps_ns=scan.line_timestamps_ns,
        line_indices=scan.line_indices,
    )


def simulated_gauge_capture(cfg: StationConfig, **kwargs: Any) -> CaptureInputs:
    """The simulator's gauge scan without the daemon (:func:`drivers.sim.gauge_capture.simulate_gauge_capture`),
    as the capture inputs a gauge calibration takes."""
    from drivers.sim.gauge_capture import simulate_gauge_capture

    return _gauge_inputs(cfg, cfg, simulate_gauge_capture(cfg, **kwargs))


def simulated_gauge_capture_heads(cfg: StationConfig) -> dict[str, CaptureInputs]:
    """The simulator's one gauge scan that every head of a several-head station sees
    (:func:`drivers.sim.gauge_capture.simulate_gauge_capture_heads`), as each head's capture
    inputs (``station``: the head's one-head view), by head name."""
    from drivers.sim.gauge_capture import simulate_gauge_capture_heads

    scans = simulate_gauge_capture_heads(cfg)
    return {name: _gauge_inputs(cfg, cfg.for_head(name), scan) for name, scan in scans.items()}


def simulated_scene(cfg: StationConfig, scene: str) -> StationConfig:
    """``cfg`` with its simulated world showing ``scene`` (:func:`drivers.sim.configure.with_scene`)."""
    from drivers.sim.configure import with_scene

    return with_scene(cfg, scene)


def simulated_reference_rig(station: Station):
    """The reference rig of a simulated station (:class:`drivers.sim.reference_rig.SimReferenceRig`)."""
    if station.world is None:
        raise ValueError(
            f"station {station.config.station_id!r} is not simulated: its rig is moved by the operator"
        )
    from drivers.sim.reference_rig import SimReferenceRig

    return SimReferenceRig(station.world)


def simulated_target_holder(
    station: Station, camera: str, positions: int | None = None, pair: bool = False
):
    """The calibration target held in front of ``camera`` of a simulated station
    (:class:`drivers.sim.target.SimTargetHolder`); ``pair``: for a camera pair's pose, near and far
    (``drivers.sim.target.PAIR_DISTANCES``)."""
    if station.world is None:
        raise ValueError(
            f"station {station.config.station_id!r} is not simulated: the operator holds the target"
        )
    from drivers.sim.target import DISTANCES, PAIR_DISTANCES, SimTargetHolder

    return SimTargetHolder(station.world, camera, positions, PAIR_DISTANCES if pair else DISTANCES)


def _kinds(cfg: StationConfig) -> list[str]:
    d = cfg.devices
    kinds = [
        x.kind
        for x in (d.stage, d.rotation, d.positioner, d.line_camera, d.snapshot_camera, d.depth)
        if x is not None
    ]
    for h in d.heads or []:
        kinds += [h.line_camera.kind, h.depth_sensor.kind]
    return kinds + [light.kind for light in d.lights]


def _build_stage(c, world, closers, name: str = "stage", axis=None) -> LinearStage:
    """The scanning stage, or (``name``, sim ``axis``) another linear axis such as the positioner."""
    if c.kind == "sim":
        axis = axis if axis is not None else world.stage
    if c.kind == "sim" and c.serial:
        # the real Zaber driver, talking Zaber ASCII through a pty to the simulated controller
        from drivers.sim.zaber_controller import SimSerialZaberStage, SimZaberController

        controller = SimZaberController(
            axis,
            c.mm_per_microstep,
            position_noise=c.position_noise_mm,
            rng=world.rng,
            name=name,
            events=world.events,
        )
        closers.append(controller.close)
        return SimSerialZaberStage(
            name,
            controller,
            travel_mm=c.travel_mm,
            max_speed_mm_s=c.max_speed_mm_s,
            accel_mm_s2=c.accel_mm_s2,
            timeout_s=c.timeout_s,
        )
    if c.kind == "sim":
        from drivers.sim.devices import SimLinearStage

        return SimLinearStage(name, world, position_noise_mm=c.position_noise_mm, axis=axis)
    from drivers.zaber.stage import ZaberLinearStage

    return ZaberLinearStage.from_config(name, c)


def _build_rotation(c, world, closers) -> RotationStage:
    if c.kind == "sim" and c.serial:
        from drivers.sim.zaber_controller import SimSerialZaberRotation, SimZaberController

        controller = SimZaberController(
            world.rotation, c.deg_per_microstep, rng=world.rng, name="rotation", events=world.events
        )
        closers.append(controller.close)
        return SimSerialZaberRotation("rotation", controller, timeout_s=c.timeout_s)
    if c.kind == "sim":
        from drivers.sim.devices import SimRotationStage

        return SimRotationStage("rotation", world)
    from drivers.zaber.stage import ZaberRotationStage

    return ZaberRotationStage.from_config("rotation", c)


def _build_line_camera(
    c, world, name: str = "line_camera", head: str | None = None
) -> LineScanCamera:
    """A line camera; ``head``: the simulated head it is (its pose and optics in the sim)."""
    if c.kind == "sim":
        from drivers.sim.devices import SimLineCamera

        return SimLineCamera(name, c, world, head=head)
    if c.kind == "pylon":
        from drivers.pylon import PylonLineCamera

        return PylonLineCamera(name, c)
    from drivers.vendor import GenicamLineCamera

    return GenicamLineCamera(name, c)


def _build_snapshot(c, world) -> SnapshotCamera:
    if c.kind == "sim":
        from drivers.sim.devices import SimSnapshotCamera

        return SimSnapshotCamera("snapshot_camera", c, world)
    if c.kind == "pylon":
        from drivers.pylon import PylonSnapshotCamera

        return PylonSnapshotCamera("snapshot_camera", c)
    from drivers.vendor import XimeaSnapshotCamera

    return XimeaSnapshotCamera("snapshot_camera", c)


def _build_depth(c, world, name: str = "depth", head: str | None = None) -> DepthSensor:
    """A depth sensor; ``head``: the simulated head it belongs to (its pose in the sim)."""
    if c.kind in ("sim_tof", "sim_rgbd"):
        from drivers.sim.devices import SimDepthSensor

        return SimDepthSensor(name, c, world, head=head)
    if c.kind == "realsense":
        from drivers.realsense import RealSenseSensor

        source = None
        if c.software_device_from_sim:
            from drivers.sim.realsense_feed import SimRealSenseFeed

            source = SimRealSenseFeed(c, world)
        return RealSenseSensor(name, c, source=source)
    from drivers.vendor import AzureKinectSensor, KinectV2Sensor

    return KinectV2Sensor(name, c) if c.kind == "kinect_v2" else AzureKinectSensor(name, c)


def _build_light(c, world) -> Light:
    if c.kind == "sim":
        from drivers.sim.devices import SimLight

        return SimLight(c.name, world)
    from drivers.usb_relay import UsbRelayLight

    return UsbRelayLight.from_config(c.name, c)
