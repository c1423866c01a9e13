"""Station configuration: YAML files validated by pydantic.

A station file names its devices (each with a ``kind``: a real driver or ``sim``), their settings
and poses in the station frame (docs/conventions.md), the capture plan and where output goes.
The poses and optics in ``devices`` are what an operator knows: datasheet optics and a tape-measured
mounting (nominal values). A simulated station's hidden truth (actual poses, optics, imperfections)
is its ``simulation`` section, which only the simulator and the scorers read; calibration and
processing use the calibration and geometry files.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal, Union

import numpy as np
import yaml
from pydantic import Field, ValidationError, field_validator, model_validator

from drivers.geometry import wavelengths_nm
from drivers.settings import IntrinsicsConfig, LineOptics, PoseConfig, Strict, Vec3
from drivers.sim.settings import SimulationConfig  # the simulator owns its section's model

from plantfuse_station.monitor_config import AlertsConfig, FoxgloveConfig, WebConfig

INCH_MM = 25.4


class BandsConfig(Strict):
    start_nm: float = Field(gt=0)
    stop_nm: float = Field(gt=0)
    count: int = Field(ge=1)

    @model_validator(mode="after")
    def _order(self) -> BandsConfig:
        if self.count > 1 and self.stop_nm <= self.start_nm:
            raise ValueError(
                f"stop_nm ({self.stop_nm}) must be greater than start_nm ({self.start_nm})"
            )
        return self

    def wavelengths(self) -> np.ndarray:
        return wavelengths_nm(self.start_nm, self.stop_nm, self.count)


# ------------------------------------------------------------------------------ stages
class StageCommon(Strict):
    travel_mm: tuple[float, float] = (0.0, 300.0)
    max_speed_mm_s: float = Field(default=50.0, gt=0)
    accel_mm_s2: float = Field(default=200.0, gt=0)
    timeout_s: float = Field(default=5.0, gt=0)
    backlash_mm: float = Field(
        default=0.0,
        ge=0,
        le=1,
        description="the stage's measured backlash (dial gauge, "
        "or a forward and a reverse scan of the gauge): fusion shifts the positions of a "
        "reverse scan by it, since the carriage trails the motor the other way",
    )

    @field_validator("travel_mm")
    @classmethod
    def _travel(cls, v: tuple[float, float]) -> tuple[float, float]:
        if v[1] <= v[0]:
            raise ValueError(f"travel end ({v[1]}) must be greater than travel start ({v[0]})")
        return v


class SimStageConfig(StageCommon):
    """Simulated linear stage; it speaks Zaber ASCII over a pseudo-terminal to the real driver
    when ``serial: true``, else it is driven in-process."""

    kind: Literal["sim"]
    serial: bool = True
    mm_per_microstep: float = Field(default=0.000047625, gt=0)
    speed_ripple: float = Field(
        default=0.0, ge=0, lt=0.5, description="relative speed ripple during constant-speed moves"
    )
    speed_ripple_period_s: float = Field(default=3.0, gt=0)
    position_noise_mm: float = Field(default=0.0, ge=0)


class ZaberLink(Strict):
    """Where a Zaber ASCII controller axis is: serial port, baud rate, device address, axis."""

    port: str
    baudrate: int = 115200
    device_address: int = Field(default=1, ge=1, le=99)
    axis: int = Field(default=1, ge=1, le=9)


class ZaberStageConfig(StageCommon, ZaberLink):
    """Zaber ASCII protocol controller on a serial port."""

    kind: Literal["zaber"]
    mm_per_microstep: float = Field(default=0.000047625, gt=0)


StageConfig = Annotated[Union[SimStageConfig, ZaberStageConfig], Field(discriminator="kind")]


class SimRotationConfig(Strict):
    """Simulated rotating holder; with ``serial: true`` the real Zaber rotary driver turns it
    through a simulated controller on a pseudo-terminal (as the linear stage's ``serial``)."""

    kind: Literal["sim"]
    serial: bool = False
    deg_per_microstep: float = Field(default=0.000234375, gt=0)
    axis_position_mm: Vec3 = (0.0, 0.0, 0.0)
    max_speed_deg_s: float = Field(default=60.0, gt=0)
    accel_deg_s2: float = Field(default=120.0, gt=0)
    timeout_s: float = Field(default=5.0, gt=0)


class ZaberRotationConfig(ZaberLink):
    kind: Literal["zaber"]
    deg_per_microstep: float = Field(default=0.000234375, gt=0)
    axis_position_mm: Vec3 = (0.0, 0.0, 0.0)
    timeout_s: float = Field(default=5.0, gt=0)


RotationConfig = Annotated[
    Union[SimRotationConfig, ZaberRotationConfig], Field(discriminator="kind")
]


# ------------------------------------------------------------------------------ cameras
class LineCameraCommon(Strict):
    pixels: int = Field(ge=8)
    bands: BandsConfig
    frame_rate_hz: float = Field(gt=0, le=10000)
    integration_ms: float = Field(gt=0)
    bit_depth: int = Field(default=12, ge=8, le=16)
    pose: PoseConfig
    optics: LineOptics
    buffer_lines: int = Field(default=256, ge=1)
    temperature_range_c: tuple[float, float] | None = Field(
        default=None,
        description="operating temperature range from the datasheet (C; the device's own "
        "temperature readings): `devices check` fails a reading outside it",
    )
    dark_level_dn: float | None = Field(
        default=None,
        ge=0,
        description="the camera's dark level (DN; lens capped, or the datasheet): when given, "
        "every capture first takes dark lines with the lamps switched off and "
        "fails on the lamps if they are brighter (a welded relay contact, a lamp "
        "on another circuit, room light)",
    )
    dark_tolerance_dn: float = Field(
        default=20.0, gt=0, description="dark lines may exceed dark_level_dn by this"
    )
    shutter: bool = Field(
        default=False,
        description="the camera has a shutter the software can close: the "
        "capture's dark lines are then taken with it closed "
        "instead of switching the lamps off",
    )
    line_trigger: Literal["internal", "stage_position"] = Field(
        default="internal",
        description="what starts each line: the camera's clock at frame_rate_hz, or the "
        "stage's position-compare pulse every scan_speed / frame_rate mm "
        "(frame_rate_hz is then the line pitch's rate at scan speed)",
    )

    @model_validator(mode="after")
    def _integration_fits(self) -> LineCameraCommon:
        period_ms = 1000.0 / self.frame_rate_hz
        if self.integration_ms > period_ms:
            raise ValueError(
                f"integration_ms ({self.integration_ms}) is longer than the frame period "
                f"({period_ms:.3f} ms at {self.frame_rate_hz} Hz)"
            )
        return self


class SimLineCameraConfig(LineCameraCommon):
    kind: Literal["sim"]
    read_noise_dn: float = Field(default=2.0, ge=0)
    gain_dn_per_unit: float = Field(default=1.0, gt=0)
    dark_dn: float = Field(default=32.0, ge=0)


class GenicamLineCameraConfig(LineCameraCommon):
    kind: Literal["genicam"]
    cti_file: str
    serial_number: str | None = None


PYLON_PIXEL_BITS = {"Mono8": 8, "Mono10": 10, "Mono12": 12, "Mono16": 16}


class PylonCommon(Strict):
    """A Basler (or other GenICam) camera through the pylon SDK (pypylon, extra ``pylon``).

    Opened by ``serial_number`` or ``user_id`` (the DeviceUserID an operator writes into the
    camera), else the first camera found. ``trigger``: ``free_run`` at the configured frame
    rate, ``line`` for a hardware trigger on ``trigger_line`` (e.g. the stage controller's
    position-compare output wired to Line1), ``software`` for host-timed triggers.
    ``test_image``: the camera's built-in test pattern (pylon's camera emulation has
    Testimage1/2), for bring-up and the emulated stations."""

    serial_number: str | None = None
    user_id: str | None = None
    pixel_format: Literal["Mono8", "Mono10", "Mono12", "Mono16"] = "Mono12"
    offset_x: int = Field(default=0, ge=0)
    offset_y: int = Field(default=0, ge=0)
    trigger: Literal["free_run", "line", "software"] = "free_run"
    trigger_line: str = Field(default="Line1", pattern=r"^Line[0-9]$")
    trigger_activation: Literal["RisingEdge", "FallingEdge"] = "RisingEdge"
    test_image: Literal["Off", "Testimage1", "Testimage2"] | None = None
    timestamp_tick_hz: float | None = Field(
        default=None,
        gt=0,
        description="device timestamp tick rate (default: GevTimestampTickFrequency, "
        "else 1 GHz as USB3 Vision)",
    )
    device_buffers: int = Field(
        default=16, ge=2, le=1024, description="SDK grab buffers (MaxNumBuffer)"
    )
    emulation: bool = Field(
        default=False,
        description="use pylon's camera emulation (PYLON_CAMEMU): emulated "
        "cameras are ignored unless this is set",
    )

    @model_validator(mode="after")
    def _one_identity(self) -> PylonCommon:
        if self.serial_number and self.user_id:
            raise ValueError("give serial_number or user_id, not both")
        bits = PYLON_PIXEL_BITS[self.pixel_format]
        depth = getattr(self, "bit_depth", bits)
        if depth != bits:
            raise ValueError(
                f"bit_depth ({depth}) does not match pixel_format {self.pixel_format} ({bits} bits)"
            )
        return self


class PylonLineCameraConfig(LineCameraCommon, PylonCommon):
    """A pushbroom spectral camera on pylon: a GenICam area sensor whose frame is bands rows x
    pixels columns (the ROI). The band wavelengths come from ``wavelengths_file`` (the
    camera's calibration: one wavelength in nm per band, a text column or a JSON list) when
    given, else from ``bands``."""

    kind: Literal["pylon"]
    wavelengths_file: str | None = None


LineCameraConfig = Annotated[
    Union[SimLineCameraConfig, GenicamLineCameraConfig, PylonLineCameraConfig],
    Field(discriminator="kind"),
]


class SnapshotCommon(Strict):
    intrinsics: IntrinsicsConfig
    bands: BandsConfig
    integration_ms: float = Field(gt=0)
    bit_depth: int = Field(default=10, ge=8, le=16)
    pose: PoseConfig
    temperature_range_c: tuple[float, float] | None = Field(
        default=None,
        description="operating temperature range from the datasheet (C; the device's own "
        "temperature readings): `devices check` fails a reading outside it",
    )
    dark_level_dn: float | None = Field(
        default=None,
        ge=0,
        description="the camera's dark level (DN; lens capped, or the datasheet): a capture's "
        "dark frames (lamps off) brighter than this plus dark_tolerance_dn fail it "
        "on the lamps; without it the limit is 10 % of full scale",
    )
    dark_tolerance_dn: float = Field(
        default=20.0, gt=0, description="dark frames may exceed dark_level_dn by this"
    )


class SimSnapshotConfig(SnapshotCommon):
    kind: Literal["sim"]
    read_noise_dn: float = Field(default=1.5, ge=0)
    gain_dn_per_unit: float = Field(default=1.0, gt=0)
    dark_dn: float = Field(default=16.0, ge=0)


class XimeaSnapshotConfig(SnapshotCommon):
    kind: Literal["ximea"]
    serial_number: str | None = None


class PylonSnapshotConfig(SnapshotCommon, PylonCommon):
    """A snapshot mosaic camera on pylon: the sensor image (``mosaic`` x ``mosaic`` filter tiles)
    is unpacked into a (rows, cols, mosaic^2) cube; the ROI is ``intrinsics`` times ``mosaic``."""

    kind: Literal["pylon"]
    mosaic: int = Field(default=5, ge=1, le=8)

    @model_validator(mode="after")
    def _mosaic_bands(self) -> PylonSnapshotConfig:
        if self.mosaic * self.mosaic != self.bands.count:
            raise ValueError(
                f"a {self.mosaic}x{self.mosaic} mosaic gives {self.mosaic**2} bands, "
                f"bands.count is {self.bands.count}"
            )
        return self


SnapshotConfig = Annotated[
    Union[SimSnapshotConfig, XimeaSnapshotConfig, PylonSnapshotConfig], Field(discriminator="kind")
]


class DepthCommon(Strict):
    intrinsics: IntrinsicsConfig
    pose: PoseConfig
    min_range_mm: float = Field(default=500.0, gt=0)
    max_range_mm: float = Field(default=4500.0, gt=0)
    frame_rate_hz: float = Field(default=30.0, gt=0)
    temperature_range_c: tuple[float, float] | None = Field(
        default=None,
        description="operating temperature range from the datasheet (C; the device's own "
        "temperature readings): `devices check` fails a reading outside it",
    )

    @model_validator(mode="after")
    def _range(self) -> DepthCommon:
        if self.max_range_mm <= self.min_range_mm:
            raise ValueError(
                f"max_range_mm ({self.max_range_mm}) must exceed min_range_mm ({self.min_range_mm})"
            )
        return self


class SimTofConfig(DepthCommon):
    kind: Literal["sim_tof"]
    noise_mm_at_700: float = Field(default=1.5, ge=0, description="depth noise sigma at 0.7 m")
    dropout_fraction: float = Field(default=0.002, ge=0, le=1)
    max_incidence_deg: float = Field(default=82.0, gt=0, le=90)


class SimRgbdConfig(DepthCommon):
    kind: Literal["sim_rgbd"]
    noise_mm_at_700: float = Field(default=1.0, ge=0)
    dropout_fraction: float = Field(default=0.002, ge=0, le=1)
    max_incidence_deg: float = Field(default=82.0, gt=0, le=90)
    color_exposure_ms: float = Field(
        default=10.0,
        ge=0.01,
        le=200.0,
        description="the colour camera's exposure "
        "during captures (the target views of `plantfuse calibrate intrinsics "
        "--camera color` use its auto-exposure)",
    )
    color_auto_exposure: bool = Field(
        default=False,
        description="auto-exposure for the colour camera during "
        "captures too (highlights at 85 % of full scale, converging over frames)",
    )


class KinectV2Config(DepthCommon):
    kind: Literal["kinect_v2"]
    serial_number: str | None = None


class AzureKinectConfig(DepthCommon):
    kind: Literal["azure_kinect"]
    device_index: int = 0


class RealSenseConfig(DepthCommon):
    """An Intel RealSense RGB-D camera through librealsense (pyrealsense2, extra ``realsense``):
    colour ``intrinsics.width`` x ``height`` with depth aligned to it. ``serial_number`` picks
    the device; ``bag_file`` plays a recording instead (bring-up, tests). ``emitter``: the IR
    projector on or off during the captures."""

    kind: Literal["realsense"]
    serial_number: str | None = None
    bag_file: str | None = None
    depth_width: int = Field(default=848, ge=2)
    depth_height: int = Field(default=480, ge=2)
    emitter: bool = True
    frames_averaged: int = Field(
        default=1, ge=1, le=64, description="depth frames averaged (valid pixels only) per capture"
    )
    software_device_from_sim: bool = Field(
        default=False,
        description="a RealSense software device fed from the simulated world stands in for the "
        "camera (the emulated stations): the SDK path runs, the scene is simulated",
    )

    @model_validator(mode="after")
    def _one_source(self) -> RealSenseConfig:
        if (
            sum(bool(x) for x in (self.serial_number, self.bag_file, self.software_device_from_sim))
            > 1
        ):
            raise ValueError("give one of serial_number, bag_file, software_device_from_sim")
        return self


DepthConfig = Annotated[
    Union[SimTofConfig, SimRgbdConfig, KinectV2Config, AzureKinectConfig, RealSenseConfig],
    Field(discriminator="kind"),
]


class LightCommon(Strict):
    name: str = Field(min_length=1)
    position_mm: Vec3
    power_w: float = Field(default=60.0, gt=0)
    color_temperature_k: float = Field(default=3000.0, gt=500, lt=10000)
    warmup_s: float = Field(default=2.0, ge=0)
    timeout_s: float = Field(default=2.0, gt=0)
    flicker_hz: float | None = Field(
        default=None,
        gt=0,
        description="the lamp's flicker (an AC-fed halogen: "
        "twice the mains frequency, 100 or 120 Hz); config check warns when an "
        "integration time is not a whole number of its periods",
    )


class SimLightConfig(LightCommon):
    kind: Literal["sim"]


class UsbRelayConfig(LightCommon):
    """A USB HID relay board (the common DCTTECH 'USBRelayN' boards, 16c0:05df)."""

    kind: Literal["usb_relay"]
    vendor_id: int = 0x16C0
    product_id: int = 0x05DF
    channel: int = Field(default=1, ge=1, le=8)
    serial: str | None = None


LightConfig = Annotated[Union[SimLightConfig, UsbRelayConfig], Field(discriminator="kind")]


PRIMARY_HEAD = "top"  # the one head of a station file with ``line_camera`` + ``depth``


class HeadConfig(Strict):
    """One pushbroom head: a line camera and the depth sensor mounted with it, each with its own
    pose in the station frame (000_..., section 3.4: a top and a side head, each with its depth
    sensor, sharing the stage and the lamps)."""

    name: str = Field(min_length=1, max_length=32, pattern=r"^[a-z][a-z0-9_]*$")
    line_camera: LineCameraConfig
    depth: DepthConfig | None = None

    @model_validator(mode="after")
    def _has_depth(self) -> HeadConfig:
        if self.depth is None:
            raise ValueError(
                f"head {self.name!r} has no depth sensor (heads[].depth): every head's line "
                "camera is calibrated and fused through its own depth sensor"
            )
        return self

    @property
    def depth_sensor(self) -> DepthConfig:
        assert self.depth is not None  # the validator holds it
        return self.depth


class DevicesConfig(Strict):
    stage: StageConfig | None = None
    rotation: RotationConfig | None = None
    line_camera: LineCameraConfig | None = None
    snapshot_camera: SnapshotConfig | None = None
    depth: DepthConfig
    heads: list[HeadConfig] | None = Field(
        default=None,
        description="a pushbroom station with several heads (line camera + depth sensor each, "
        "sharing the stage and lamps); the first head is the primary one, which "
        "`line_camera` and `depth` then name (they may be omitted)",
    )
    lights: list[LightConfig] = Field(min_length=1)
    # a second linear axis that brings the station to a plant (gantry over a bench, conveyor):
    # a capture with a position moves it there first; schedules can list positions
    positioner: StageConfig | None = None
    positions: dict[str, float] = Field(
        default_factory=dict, description="named positioner positions (mm), e.g. {bench-A-1: 120.0}"
    )

    @model_validator(mode="before")
    @classmethod
    def _primary_head(cls, data: Any) -> Any:
        """With ``heads``, ``line_camera`` and ``depth`` default to the first head's."""
        if isinstance(data, dict) and isinstance(data.get("heads"), list) and data["heads"]:
            first = data["heads"][0]
            if isinstance(first, dict):
                data = dict(data)
                for key in ("line_camera", "depth"):
                    if data.get(key) is None and first.get(key) is not None:
                        data[key] = first[key]
        return data

    @model_validator(mode="after")
    def _heads(self) -> DevicesConfig:
        if self.heads is None:
            return self
        if not self.heads:
            raise ValueError("heads: give at least one head, or leave heads out")
        if self.snapshot_camera is not None or self.rotation is not None:
            raise ValueError(
                "heads are pushbroom heads: a station with heads has no snapshot_camera or rotation"
            )
        names = [h.name for h in self.heads]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ValueError(f"head names must be unique; repeated: {dup}")
        first = self.heads[0]
        if self.line_camera != first.line_camera or self.depth != first.depth:
            raise ValueError(
                f"devices.line_camera and devices.depth, when given beside heads, must be the "
                f"first head's ({first.name!r}); leave them out"
            )
        return self

    def head_list(self) -> list[HeadConfig]:
        """Every pushbroom head, the primary one first; a one-head file is one head named
        ``top``. Empty for a station without a line camera."""
        if self.heads:
            return list(self.heads)
        if self.line_camera is None:
            return []
        return [HeadConfig(name=PRIMARY_HEAD, line_camera=self.line_camera, depth=self.depth)]

    @property
    def multi_head(self) -> bool:
        return bool(self.heads) and len(self.heads or []) > 1

    @field_validator("lights")
    @classmethod
    def _unique_names(cls, v: list) -> list:
        names = [light.name for light in v]
        dup = {n for n in names if names.count(n) > 1}
        if dup:
            raise ValueError(f"light names must be unique; repeated: {sorted(dup)}")
        return v

    def position_problem(self, name: str) -> str:
        """'' if a capture can be taken at position ``name``, else why not."""
        if self.positioner is None:
            return f"position {name!r} asked for, but the station has no positioner (devices.positioner)"
        if name not in self.positions:
            return f"unknown position {name!r}; the station has {sorted(self.positions) or 'none'} (devices.positions)"
        return ""

    @model_validator(mode="after")
    def _positions_reachable(self) -> DevicesConfig:
        if self.positions and self.positioner is None:
            raise ValueError(
                f"positions {sorted(self.positions)} need a positioner (devices.positioner)"
            )
        if self.positioner is not None:
            lo, hi = self.positioner.travel_mm
            for name, mm in self.positions.items():
                if not lo <= mm <= hi:
                    raise ValueError(
                        f"position {name!r} at {mm} mm is outside the positioner's travel "
                        f"[{lo}, {hi}] mm"
                    )
        return self


# ------------------------------------------------------------------------------ capture plans
class PushbroomPlan(Strict):
    family: Literal["pushbroom"]
    scan_start_mm: float
    scan_end_mm: float
    scan_speed_mm_s: float = Field(gt=0)
    depth_frames: int = Field(default=20, ge=1)
    position_poll_hz: float = Field(default=20.0, gt=0)
    return_speed_mm_s: float | None = Field(default=None, gt=0)
    dark_lines: int = Field(
        default=32,
        ge=0,
        le=4096,
        description="lines recorded after every scan with the lamps "
        "off (or the shutter closed): the capture's own dark reference, which fusion "
        "subtracts per pixel and band (0: none; processing then falls back to the "
        "reference model's dark level)",
    )
    direction: Literal["forward", "reverse"] = Field(
        default="forward",
        description="forward scans from scan_start_mm to scan_end_mm, reverse from the end to "
        "the start; every line records its measured position, so the cube is "
        "oriented by position whichever way the stage ran",
    )
    watchdog_factor: float = Field(
        default=3.0,
        gt=1,
        description="a phase running longer than this times "
        "its planned duration (plus 30 s) is aborted, the station made safe",
    )

    @model_validator(mode="after")
    def _order(self) -> PushbroomPlan:
        if self.scan_end_mm <= self.scan_start_mm:
            raise ValueError(
                f"scan_end_mm ({self.scan_end_mm}) must be greater than "
                f"scan_start_mm ({self.scan_start_mm})"
            )
        return self

    @property
    def expected_lines(self) -> int:
        raise AttributeError("use StationConfig.expected_lines (needs the frame rate)")


class SnapshotPlan(Strict):
    family: Literal["snapshot"]
    views: int = Field(default=15, ge=1, le=360)
    start_angle_deg: float = 0.0
    depth_frames: int = Field(default=5, ge=1)
    settle_s: float = Field(default=0.2, ge=0)
    dark_frames: int = Field(
        default=8,
        ge=0,
        le=256,
        description="spectral frames taken before the lamps go on, "
        "with the lamps off (a snapshot camera has no shutter): the capture's own dark, "
        "which the registration stage subtracts per pixel and band (0: none; processing "
        "then falls back to the reference model's per-band dark level)",
    )
    watchdog_factor: float = Field(
        default=3.0,
        gt=1,
        description="a phase running longer than this times "
        "its planned duration (plus 30 s) is aborted, the station made safe",
    )


CapturePlan = Annotated[Union[PushbroomPlan, SnapshotPlan], Field(discriminator="family")]


class ProcessingConfig(Strict):
    stages: list[str] = ["fusion", "correction", "traits"]
    workers: int = Field(default=1, ge=1, le=64)
    calibration: str | None = None
    reference_model: str | None = None
    require_calibration: bool = Field(
        default=False,
        description="refuse captures without a usable calibration (default: capture anyway; "
        "the stages that need one fail with the reason, the others run)",
    )
    max_residual_px: float = Field(default=1.5, gt=0)


class CalibrationSettings(Strict):
    """Where the reference gauge sits and what a calibration must achieve to become current."""

    gauge_origin_mm: Vec3 = Field(
        default=(53.0, 20.0, 0.0),
        description="the gauge's (x-min, y-min) platform corner, platform frame",
    )
    gauge_board_mm: float = Field(
        default=3.0, ge=0, description="lower plane height above the platform"
    )
    max_rms_px: float = Field(
        default=1.0, gt=0, description="a fit with a larger RMS is not saved as current"
    )
    depth_frames: int = Field(default=20, ge=1)
    max_age_days: dict[str, float] = Field(
        default_factory=lambda: {"spectral": 365.0, "white": 7.0},
        description="a capture's preflight warns when a calibration of this kind (spectral: smile, keystone "
        "and bad pixels; white: the flat-field) is older than this many days",
    )
    white_lines: int = Field(
        default=64, ge=1, description="lines averaged per frame of `calibrate white`"
    )

    @field_validator("max_age_days")
    @classmethod
    def _known_kinds(cls, v: dict[str, float]) -> dict[str, float]:
        known = {"spectral", "white"}
        bad = sorted(set(v) - known)
        if bad:
            raise ValueError(f"unknown calibration kind(s) {bad}; known: {sorted(known)}")
        for k, days in v.items():
            if not days > 0:
                raise ValueError(f"max_age_days.{k} must be > 0, got {days}")
        return v

    target_squares: tuple[int, int] = Field(
        default=(9, 7),
        description="the area-camera target (`plantfuse calibrate intrinsics`): a chessboard of "
        "this many squares across and down (inner corners: one fewer each)",
    )
    target_square_mm: float = Field(default=30.0, gt=0, description="the target's square side")
    target_views: int = Field(
        default=16, ge=4, le=200, description="target poses per intrinsics calibration"
    )

    @field_validator("target_squares")
    @classmethod
    def _squares(cls, v: tuple[int, int]) -> tuple[int, int]:
        if min(v) < 3 or v[0] == v[1]:
            raise ValueError(
                f"target_squares {list(v)}: at least 3 x 3, and unequal (an unambiguous orientation)"
            )
        return v


class StorageConfig(Strict):
    output_dir: str = "captures"
    min_free_mb: float = Field(default=1024.0, ge=0)
    flush_interval_s: float = Field(default=0.5, gt=0, le=1.0)
    queue_messages: int = Field(default=512, ge=8)
    compression: Literal["none", "lz4", "zstd"] = Field(
        default="lz4",
        description="MCAP chunk compression of capture files; zstd (level 3 in python-mcap) "
        "is ~2x the line rate on one core, too tight for 54.6 MB/s under load",
    )


# the scan step / footprint ratios the gauge calibration is tested for (tests/test_calibration_range.py)
GAUGE_STEP_RATIO = (0.4, 2.5)


@dataclass(frozen=True)
class ScanSampling:
    """A pushbroom scan's sampling of the platform plane: the scan step along the travel and
    the across-line pixel footprint (camera height / focal length), both in mm."""

    step_mm: float
    footprint_mm: float
    ratio: float  # step / footprint; 1 = square pixels
    square_speed_mm_s: float  # the scan speed that would give square pixels

    def warnings(self) -> list[str]:
        lo, hi = GAUGE_STEP_RATIO
        if lo <= self.ratio <= hi:
            return []
        return [
            f"scan step {self.step_mm:.3f} mm is {self.ratio:.2f}x the across-line pixel footprint "
            f"{self.footprint_mm:.3f} mm, outside the {lo}-{hi}x the gauge calibration handles; "
            f"capture.scan_speed_mm_s {self.square_speed_mm_s:.2f} gives square pixels"
        ]


class StationConfig(Strict):
    station_id: str = Field(min_length=1, pattern=r"^[A-Za-z0-9_.-]+$")
    devices: DevicesConfig
    capture: CapturePlan
    simulation: SimulationConfig | None = None
    processing: ProcessingConfig = ProcessingConfig()
    calibration: CalibrationSettings = CalibrationSettings()
    storage: StorageConfig = StorageConfig()
    web: WebConfig | None = None  # the status web page (plantfuse_station.monitor.web)
    foxglove: FoxgloveConfig | None = (
        None  # the live Foxglove stream (plantfuse_station.monitor.foxglove_bridge)
    )
    alerts: AlertsConfig | None = None  # webhook / e-mail alerts (plantfuse_station.monitor.alerts)
    source_path: str | None = Field(default=None, exclude=True)

    @property
    def family(self) -> Literal["pushbroom", "snapshot"]:
        return self.capture.family

    @property
    def is_simulated(self) -> bool:
        kinds: list[str] = [
            d.kind
            for d in (
                self.devices.stage,
                self.devices.rotation,
                self.devices.line_camera,
                self.devices.snapshot_camera,
                self.devices.depth,
            )
            if d is not None
        ]
        kinds += [light.kind for light in self.devices.lights]
        for head in self.devices.heads or []:
            kinds += [head.line_camera.kind, head.depth_sensor.kind]
        return all(k.startswith("sim") for k in kinds)

    @model_validator(mode="after")
    def _family_devices(self) -> StationConfig:
        d = self.devices
        if isinstance(self.capture, PushbroomPlan):
            missing = [n for n in ("stage", "line_camera") if getattr(d, n) is None]
            if missing:
                raise ValueError(f"a pushbroom station needs devices {missing}")
            assert d.stage is not None
            lo, hi = d.stage.travel_mm
            for name in ("scan_start_mm", "scan_end_mm"):
                value = getattr(self.capture, name)
                if not lo <= value <= hi:
                    raise ValueError(
                        f"capture.{name} ({value}) is outside the stage travel [{lo}, {hi}]"
                    )
            if self.capture.scan_speed_mm_s > d.stage.max_speed_mm_s:
                raise ValueError(
                    f"capture.scan_speed_mm_s ({self.capture.scan_speed_mm_s}) exceeds "
                    f"devices.stage.max_speed_mm_s ({d.stage.max_speed_mm_s})"
                )
            if d.heads:
                rates = {h.line_camera.frame_rate_hz for h in d.heads}
                if len(rates) > 1:
                    raise ValueError(
                        f"heads: every head's line camera runs at one frame rate on the one "
                        f"scan; got {sorted(rates)} Hz"
                    )
        else:
            if d.heads:
                raise ValueError("devices.heads are pushbroom heads; this is a snapshot station")
            missing = [n for n in ("rotation", "snapshot_camera") if getattr(d, n) is None]
            if missing:
                raise ValueError(f"a snapshot station needs devices {missing}")
        return self

    def head_names(self) -> list[str]:
        """The pushbroom heads' names, the primary head first."""
        return [h.name for h in self.devices.head_list()]

    def for_head(self, name: str) -> StationConfig:
        """This station as seen by head ``name``: its ``line_camera`` and ``depth`` are the head's,
        and the head is first in ``heads`` (so one-head code -- the simulator, the gauge fit,
        fusion -- runs unchanged on each head). A one-head station is returned as it is."""
        heads = self.devices.head_list()
        by_name = {h.name: h for h in heads}
        if name not in by_name:
            raise ValueError(f"unknown head {name!r}; the station has {sorted(by_name)}")
        if not self.devices.heads:
            return self
        head = by_name[name]
        devices = self.devices.model_copy(
            update={
                "line_camera": head.line_camera,
                "depth": head.depth_sensor,
                "heads": [head, *(h for h in heads if h.name != name)],
            }
        )
        return self.model_copy(update={"devices": devices})

    def expected_lines(self) -> int:
        """Lines a pushbroom scan yields: scan length / (speed / frame rate)."""
        assert isinstance(self.capture, PushbroomPlan) and self.devices.line_camera is not None
        step = self.capture.scan_speed_mm_s / self.devices.line_camera.frame_rate_hz
        return int(np.floor((self.capture.scan_end_mm - self.capture.scan_start_mm) / step))

    def scan_sampling(self) -> ScanSampling | None:
        """How a pushbroom scan samples the platform (from the nominal optics and mounting);
        None for a snapshot station."""
        if not isinstance(self.capture, PushbroomPlan) or self.devices.line_camera is None:
            return None
        lc = self.devices.line_camera
        height = float(lc.pose.position_mm[2])
        footprint = height / lc.optics.focal_length_px
        step = self.capture.scan_speed_mm_s / lc.frame_rate_hz
        return ScanSampling(step, footprint, step / footprint, footprint * lc.frame_rate_hz)

    def flicker_warnings(self, max_residual: float = 0.05) -> list[str]:
        """A warning per camera integration that sees the lamps' flicker: the part of a flicker of
        period P that an integration T does not average out is |sin(pi T / P)| / (pi T / P);
        warned above ``max_residual``, with the nearest integration of whole periods."""
        out = []
        d = self.devices
        cams = [
            (n, c)
            for n, c in (("line_camera", d.line_camera), ("snapshot_camera", d.snapshot_camera))
            if c is not None
        ]
        for light in d.lights:
            if light.flicker_hz is None:
                continue
            period_ms = 1000.0 / light.flicker_hz
            for name, cam in cams:
                x = cam.integration_ms / period_ms
                residual = abs(np.sin(np.pi * x)) / (np.pi * x)
                if residual > max_residual:
                    whole = max(1, round(x)) * period_ms
                    out.append(
                        f"{name}.integration_ms {cam.integration_ms:g} sees {100 * residual:.0f} % of lamp "
                        f"{light.name}'s {light.flicker_hz:g} Hz flicker from one exposure to the next; {whole:g} ms (whole "
                        f"periods) sees none"
                    )
        return out

    def resolve(self, path: str | None) -> Path | None:
        """A path from the config, relative to the config file's folder."""
        if path is None:
            return None
        p = Path(path).expanduser()
        if not p.is_absolute() and self.source_path:
            p = Path(self.source_path).parent / p
        return p


# ------------------------------------------------------------------------------ loading
class ConfigError(Exception):
    """A config file is not valid; ``problems`` is a list of (field path, message, value)."""

    def __init__(self, source: str, problems: list[tuple[str, str, Any]]) -> None:
        self.source = source
        self.problems = problems
        lines = [f"{source}: {len(problems)} error(s)"]
        for loc, msg, value in problems:
            lines.append(f"  {loc}: {msg}" + ("" if value is NO_VALUE else f" (got {value!r})"))
        super().__init__("\n".join(lines))


NO_VALUE = object()  # a problem's value when there is none worth quoting (a whole section, a file)


def problems_of(err: ValidationError) -> list[tuple[str, str, Any]]:
    """A pydantic error as (field path, message, offending value or NO_VALUE) triples for ConfigError."""
    out = []
    for e in err.errors(include_url=False):
        loc = ".".join(str(p) for p in e["loc"]) or "(top level)"
        msg = e["msg"]
        if msg.startswith("Value error, "):
            msg = msg[len("Value error, ") :]
        value = e.get("input", NO_VALUE)
        if isinstance(value, dict):
            value = NO_VALUE  # a whole section: the path says enough
        out.append((loc, msg, value))
    return out


def load_yaml(path: str | Path) -> Any:
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise ConfigError(str(path), [("(file)", f"cannot read: {e.strerror}", NO_VALUE)]) from e
    except UnicodeDecodeError as e:
        raise ConfigError(
            str(path), [(f"byte {e.start}", "not a text file (not UTF-8)", NO_VALUE)]
        ) from None
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f"line {mark.line + 1}, column {mark.column + 1}" if mark else "(file)"
        raise ConfigError(
            str(path), [(where, f"not valid YAML: {getattr(e, 'problem', e)}", NO_VALUE)]
        ) from e


def parse_station(data: Any, source: str = "<config>") -> StationConfig:
    if not isinstance(data, dict):
        raise ConfigError(source, [("(top level)", "expected a mapping of settings", data)])
    try:
        cfg = StationConfig.model_validate({**data, "source_path": source})
    except ValidationError as e:
        raise ConfigError(source, problems_of(e)) from None
    return cfg


def load_station(path: str | Path) -> StationConfig:
    """Load and validate a station file; raises :class:`ConfigError` listing every problem."""
    return parse_station(load_yaml(path), str(Path(path).resolve()))
