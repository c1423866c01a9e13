"""Station assembly: the drivers a config names, built by ``kind`` (real or sim).

Real drivers import their vendor SDKs lazily, so a station file that asks for a device whose
SDK is absent fails at connect time with :class:`drivers.errors.MissingDriverExtra`, naming the
extra to install, and a sim station needs none of them.
"""

from __future__ import annotations

import asyncio
from dataclasses import dataclass, field
from typing import Any

from drivers.base import DepthSensor, Device, Light, LinearStage, LineScanCamera, RotationStage, SnapshotCamera

from .config import StationConfig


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
    retry_log: list[Any] = field(default_factory=list)  # filled by plantfuse_station.retry.with_retries
    record_tap: Any = None  # set by the daemon: live observers of each recorded message (monitor.observer)

    def devices(self) -> dict[str, Device]:
        out: dict[str, Device] = {}
        for dev in (self.stage, self.rotation, self.positioner, self.line_camera, self.snapshot_camera, self.depth,
                    *self.lights):
            if dev is not None:
                out[dev.name] = dev
        return out

    async def connect(self, timeout: float = 10.0) -> None:
        for dev in self.devices().values():
            await dev.connect(timeout)

    async def make_safe(self) -> list[str]:
        """Stop every motion and switch every lamp off, verified by read-back and retried with
        back-off (:mod:`plantfuse_station.safety`); returns the problems met (never raises),
        so one failing device does not leave another unsafe."""
        from .safety import make_safe_all

        return (await make_safe_all(self.devices())).messages()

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
    if cfg.is_simulated or any(k.startswith("sim") for k in _kinds(cfg)):
        from drivers.sim.world import SimWorld

        world = SimWorld.from_config(cfg)
    d = cfg.devices
    closers: list[Any] = []
    stage = _build_stage(d.stage, world, closers) if d.stage is not None else None
    positioner = (_build_stage(d.positioner, world, closers, "positioner", world.positioner if world else None)
                  if d.positioner is not None else None)
    rotation = _build_rotation(d.rotation, world, closers) if d.rotation is not None else None
    line = _build_line_camera(d.line_camera, world) if d.line_camera is not None else None
    snap = _build_snapshot(d.snapshot_camera, world) if d.snapshot_camera is not None else None
    depth = _build_depth(d.depth, world)
    lights = [_build_light(light, world) for light in d.lights]
    return Station(cfg, depth, lights, stage, rotation, line, snap, positioner, world, closers)


def _kinds(cfg: StationConfig) -> list[str]:
    d = cfg.devices
    kinds = [x.kind for x in (d.stage, d.rotation, d.positioner, d.line_camera, d.snapshot_camera, d.depth)
             if x is not None]
    return kinds + [light.kind for light in d.lights]


def _build_stage(c, world, closers, name: str = "stage", axis=None) -> LinearStage:
    """The scanning stage, or (``name``, sim ``axis``) another linear axis such as the positioner."""
    if c.kind == "sim":
        axis = axis if axis is not None else world.stage
    if c.kind == "sim" and c.serial:
        # the real Zaber driver, talking Zaber ASCII through a pty to the simulated controller
        from drivers.sim.zaber_controller import SimSerialZaberStage, SimZaberController

        controller = SimZaberController(axis, c.mm_per_microstep, position_noise=c.position_noise_mm,
                                        rng=world.rng, name=name, events=world.events)
        closers.append(controller.close)
        return SimSerialZaberStage(name, controller, travel_mm=c.travel_mm, max_speed_mm_s=c.max_speed_mm_s,
                                   accel_mm_s2=c.accel_mm_s2, timeout_s=c.timeout_s)
    if c.kind == "sim":
        from drivers.sim.devices import SimLinearStage

        return SimLinearStage(name, world, position_noise_mm=c.position_noise_mm, axis=axis)
    from drivers.zaber.stage import ZaberLinearStage

    return ZaberLinearStage.from_config(name, c)


def _build_rotation(c, world, closers) -> RotationStage:
    if c.kind == "sim" and c.serial:
        from drivers.sim.zaber_controller import SimSerialZaberRotation, SimZaberController

        controller = SimZaberController(world.rotation, c.deg_per_microstep, rng=world.rng, name="rotation",
                                        events=world.events)
        closers.append(controller.close)
        return SimSerialZaberRotation("rotation", controller, timeout_s=c.timeout_s)
    if c.kind == "sim":
        from drivers.sim.devices import SimRotationStage

        return SimRotationStage("rotation", world)
    from drivers.zaber.stage import ZaberRotationStage

    return ZaberRotationStage.from_config("rotation", c)


def _build_line_camera(c, world) -> LineScanCamera:
    if c.kind == "sim":
        from drivers.sim.devices import SimLineCamera

        return SimLineCamera("line_camera", c, world)
    from drivers.vendor import GenicamLineCamera

    return GenicamLineCamera("line_camera", c)


def _build_snapshot(c, world) -> SnapshotCamera:
    if c.kind == "sim":
        from drivers.sim.devices import SimSnapshotCamera

        return SimSnapshotCamera("snapshot_camera", c, world)
    from drivers.vendor import XimeaSnapshotCamera

    return XimeaSnapshotCamera("snapshot_camera", c)


def _build_depth(c, world) -> DepthSensor:
    if c.kind in ("sim_tof", "sim_rgbd"):
        from drivers.sim.devices import SimDepthSensor

        return SimDepthSensor("depth", c, world)
    from drivers.vendor import AzureKinectSensor, KinectV2Sensor

    return KinectV2Sensor("depth", c) if c.kind == "kinect_v2" else AzureKinectSensor("depth", c)


def _build_light(c, world) -> Light:
    if c.kind == "sim":
        from drivers.sim.devices import SimLight

        return SimLight(c.name, world)
    from drivers.usb_relay import UsbRelayLight

    return UsbRelayLight.from_config(c.name, c)
