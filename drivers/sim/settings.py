"""The simulator's settings: a simulated station file's ``simulation:`` section (the simulated
world, its hidden truth and the sensors' imperfections).

The simulator owns this model; the station file model (:mod:`plantfuse_station.config`) takes it
from here for its ``simulation`` field. Only ``drivers/sim`` and the scorers in ``tests/`` and
``benchmarks/`` read the section (tests/test_truth_apart.py holds it).
"""

from __future__ import annotations

from typing import Any, Literal, Protocol

from pydantic import Field

from drivers.settings import IntrinsicsConfig, LineOptics, PoseConfig, Strict, Vec3

__all__ = [
    "DepthImperfections",
    "Imperfections",
    "LampImperfections",
    "LensImperfections",
    "LineCameraImperfections",
    "MountingErrors",
    "PlantSpec",
    "SimulatedStation",
    "SimulationConfig",
    "SimulationTruth",
    "SnapshotCameraImperfections",
    "StageImperfections",
    "TrueCamera",
    "TrueHead",
    "TrueLineCamera",
]


class PlantSpec(Strict):
    """A simulated plant: leaves as elliptic, gently curved blades on a stem."""

    leaves: int = Field(default=3, ge=1, le=20)
    leaf_length_mm: tuple[float, float] = (60.0, 90.0)
    leaf_width_mm: tuple[float, float] = (35.0, 50.0)
    inclination_deg: tuple[float, float] = (15.0, 55.0)
    curvature_mm: float = Field(default=4.0, ge=0, description="sag of the blade across its width")
    height_mm: float = Field(default=120.0, gt=0)
    pot_diameter_mm: float = Field(default=90.0, gt=0)


class MountingErrors(Strict):
    """How far a simulated station's hidden truth lies from its station file's nominal values when
    ``simulation.truth`` does not state it: 1-sigma spreads, drawn once per station from the seed
    (a tape-measured mounting is good to a few mm and about a degree; a lens's focal length to
    1-2 % of its datasheet value)."""

    position_mm: float = Field(
        default=2.0, ge=0, description="camera and depth-sensor centres, per axis"
    )
    rotation_deg: float = Field(default=0.5, ge=0, description="per Euler angle")
    focal_fraction: float = Field(
        default=0.01,
        ge=0,
        lt=0.2,
        description="line camera: relative focal length error (the gauge fit measures it)",
    )
    principal_point_px: float = Field(default=1.5, ge=0, description="line camera")
    area_focal_fraction: float = Field(
        default=0.0,
        ge=0,
        lt=0.2,
        description="snapshot camera: relative focal length error. 0 by default: "
        "processing takes the snapshot intrinsics its frames report, "
        "and no area-camera intrinsics calibration exists yet",
    )
    area_principal_point_px: float = Field(default=0.0, ge=0, description="snapshot camera")
    lamp_position_mm: float = Field(
        default=5.0, ge=0, description="lamp filament positions, per axis"
    )


class TrueLineCamera(Strict):
    pose: PoseConfig | None = None
    optics: LineOptics | None = None
    distortion: tuple[float, float] | None = Field(
        default=None, description="across-track (k1, k2)"
    )


class TrueCamera(Strict):
    pose: PoseConfig | None = None
    intrinsics: IntrinsicsConfig | None = None
    distortion: tuple[float, float, float, float, float] | None = Field(
        default=None, description="Brown-Conrady (k1, k2, p1, p2, k3), OpenCV order"
    )


class TrueHead(Strict):
    """The actual line camera and depth sensor of one head of a several-head station."""

    line_camera: TrueLineCamera = TrueLineCamera()
    depth: TrueCamera = TrueCamera()


class SimulationTruth(Strict):
    """The actual poses and optics of a simulated station, where a test wants to state them; what is
    not stated is the nominal value plus a draw of :class:`MountingErrors`. A station with
    ``devices.heads`` states its heads' truth in ``heads`` (by head name), not in
    ``line_camera`` / ``depth``."""

    line_camera: TrueLineCamera = TrueLineCamera()
    snapshot_camera: TrueCamera = TrueCamera()
    depth: TrueCamera = TrueCamera()
    heads: dict[str, TrueHead] = Field(
        default_factory=dict, description="head name -> its true line camera and depth sensor"
    )
    lights: dict[str, Vec3] = Field(
        default_factory=dict, description="lamp name -> true position (mm)"
    )


class LineCameraImperfections(Strict):
    """A simulated pushbroom spectrograph's departures from the ideal (drivers/sim/imperfections.py);
    0 turns an effect off."""

    smile_nm: float = Field(
        default=1.5,
        ge=0,
        le=20,
        description="band-centre shift at the line's ends (nm; "
        "1.5 bands of a 1-nm-per-band spectrograph)",
    )
    keystone_px: float = Field(
        default=0.5, ge=0, le=5, description="across-track shift at the frame's corners (px)"
    )
    prnu: float = Field(
        default=0.01, ge=0, lt=0.5, description="per-pixel gain spread (relative, 1 sigma)"
    )
    dsnu_dn: float = Field(
        default=1.5, ge=0, description="per-pixel dark offset spread (DN, 1 sigma)"
    )
    dark_current_dn_per_ms: float = Field(default=0.2, ge=0)
    dark_current_spread: float = Field(
        default=0.3, ge=0, description="per-pixel dark current spread (log, 1 sigma)"
    )
    dark_doubling_k: float = Field(
        default=7.0, gt=0, description="dark current doubles every this many kelvin"
    )
    warmup_k: float = Field(default=4.0, ge=0, description="sensor warm-up over a session (K)")
    warmup_s: float = Field(default=1800.0, gt=0, description="warm-up time constant")
    hot_pixel_fraction: float = Field(default=2e-5, ge=0, lt=0.01)
    dead_pixel_fraction: float = Field(default=2e-5, ge=0, lt=0.01)
    hot_dn: float = Field(default=300.0, ge=0, description="extra dark signal of a hot pixel (DN)")


class SnapshotCameraImperfections(Strict):
    """A simulated snapshot (mosaic) camera's dark signal (drivers/sim/imperfections.py:
    AreaDarkModel); 0 turns an effect off (the defaults: the shipped snapshot sim config turns
    them on). Every band of a mosaic sensor is its own set of pixels, so each effect is per pixel
    and band."""

    dsnu_dn: float = Field(
        default=0.0, ge=0, description="per-pixel dark offset spread (DN, 1 sigma)"
    )
    dark_current_dn_per_ms: float = Field(default=0.0, ge=0)
    dark_current_spread: float = Field(
        default=0.3, ge=0, description="per-pixel dark current spread (log, 1 sigma)"
    )
    dark_doubling_k: float = Field(
        default=7.0, gt=0, description="dark current doubles every this many kelvin"
    )
    warmup_k: float = Field(default=0.0, ge=0, description="sensor warm-up over a session (K)")
    warmup_s: float = Field(default=1800.0, gt=0, description="warm-up time constant")
    hot_pixel_fraction: float = Field(default=0.0, ge=0, lt=0.01)
    hot_dn: float = Field(default=150.0, ge=0, description="extra dark signal of a hot pixel (DN)")


class DepthImperfections(Strict):
    """A simulated depth sensor's departures from independent Gaussian noise
    (drivers/sim/imperfections.py: DepthNoiseModel); 0 turns an effect off."""

    temporal_correlation: float = Field(
        default=0.5, ge=0, lt=1, description="frame-to-frame noise correlation"
    )
    amplitude_noise: bool = Field(
        default=True, description="ToF: noise grows as 1/sqrt(IR amplitude)"
    )
    max_noise_gain: float = Field(default=4.0, ge=1)
    wiggle_mm: float = Field(
        default=1.0, ge=0, description="ToF distance-dependent systematic error amplitude"
    )
    wiggle_period_mm: float = Field(default=900.0, gt=0)
    multipath_gain: float = Field(
        default=0.2,
        ge=0,
        description="ToF: bias per mm a pixel lies behind its neighbourhood (concave parts)",
    )
    multipath_max_mm: float = Field(default=5.0, ge=0)
    flying_pixel_probability: float = Field(
        default=0.5, ge=0, le=1, description="ToF: at depth jumps"
    )
    edge_jump_mm: float = Field(default=25.0, gt=0)
    disparity_subpixel: float = Field(
        default=1 / 16, ge=0, description="RGB-D disparity quantum (px)"
    )
    baseline_mm: float = Field(default=50.0, gt=0, description="RGB-D stereo baseline")
    edge_hole_probability: float = Field(
        default=0.6, ge=0, le=1, description="RGB-D: invalid at depth jumps"
    )


class LampImperfections(Strict):
    """A simulated halogen lamp's departures from a constant source (drivers/sim/imperfections.py:
    LampBehaviour); 0 turns an effect off (the defaults: the shipped sim configs turn them on)."""

    warmup_fraction: float = Field(
        default=0.0,
        ge=0,
        lt=1,
        description="output missing at switch-on "
        "(the filament heating), recovering "
        "with warmup_tau_s",
    )
    warmup_tau_s: float = Field(default=0.4, gt=0)
    drift_fraction: float = Field(
        default=0.0,
        ge=0,
        lt=0.5,
        description="slow warm-up drift over minutes (bulb wall, reflector, housing)",
    )
    drift_tau_s: float = Field(default=150.0, gt=0)
    flicker_depth: float = Field(
        default=0.0,
        ge=0,
        lt=0.5,
        description="relative output modulation at twice the mains frequency",
    )
    mains_hz: float = Field(default=50.0, gt=0)
    ageing_per_100h: float = Field(
        default=0.0, ge=0, lt=0.5, description="relative output lost per 100 h on"
    )
    hours: float = Field(
        default=0.0, ge=0, description="the lamps' hours on when the simulation starts"
    )


class StageImperfections(Strict):
    """A simulated linear stage's departures from an ideal axis (drivers/sim/mechanics.py); 0 turns an
    effect off (the defaults: the shipped sim configs turn them on). The speed ripple is the stage's
    own ``speed_ripple``."""

    backlash_mm: float = Field(
        default=0.0,
        ge=0,
        le=1,
        description="lost motion on reversal: the carriage stays put for this much motor travel",
    )
    encoder_mm: float = Field(
        default=0.0,
        ge=0,
        le=0.1,
        description="resolution of the reported position (an encoder's count)",
    )


class LensImperfections(Strict):
    """Lens distortion of the simulated cameras (Brown-Conrady, drivers/geometry.py), one switch per
    camera; the coefficients (drivers/sim/truth.py) are a typical lens of each kind, varied per
    station, times ``scale``. ``depth`` is the ToF's IR lens or the RGB-D's colour lens (its depth
    is registered to colour); both report it with their factory calibration, as their SDKs do.
    The snapshot and line cameras know nothing of their lenses: calibration measures them."""

    depth: bool = True
    snapshot: bool = True
    line_camera: bool = Field(
        default=True, description="across-track distortion of the pushbroom lens"
    )
    scale: float = Field(default=1.0, ge=0, le=3)


class Imperfections(Strict):
    line_camera: LineCameraImperfections = LineCameraImperfections()
    snapshot_camera: SnapshotCameraImperfections = SnapshotCameraImperfections()
    depth: DepthImperfections = DepthImperfections()
    lamps: LampImperfections = LampImperfections()
    stage: StageImperfections = StageImperfections()
    lens: LensImperfections = LensImperfections()


class SimulationConfig(Strict):
    """The simulated world and its hidden truth. Only ``drivers/sim`` and the scorers in ``tests/``
    and ``benchmarks/`` read this section (tests/test_truth_apart.py enforces it)."""

    scene: Literal["plant", "gauge", "hemispheres", "white_panel", "empty"] = "plant"
    seed: int = 0
    plants: Literal["fixed", "per_id"] = Field(
        default="fixed",
        description="fixed: every capture sees the one plant of `plant` (seeded by `seed`); "
        "per_id: each plant id is its own generated plant with its own noise "
        "(drivers/sim/plants.py, PROSPECT-D leaf spectra)",
    )
    ideal: bool = Field(
        default=False,
        description="the sim is exactly the nominal station, with no "
        "mounting errors and no sensor imperfections",
    )
    mounting_error: MountingErrors = MountingErrors()
    mounting_seed: int | None = Field(
        default=None, description="draw of the mounting errors (default: from station_id)"
    )
    truth: SimulationTruth = SimulationTruth()
    imperfections: Imperfections = Imperfections()
    plant: PlantSpec = PlantSpec()
    scene_origin_mm: Vec3 = (0.0, 0.0, 0.0)
    hemisphere_diameter_mm: float = Field(default=100.0, gt=0)
    hemisphere_count: int = Field(default=4, ge=1, le=16)
    reference_rig_positions: int = Field(default=70, ge=1)


class SimulatedStation(Protocol):
    """What the simulator reads of a station file (:class:`plantfuse_station.config.StationConfig`
    provides it): the station's identity and family, its devices' nominal settings, its capture
    plan and calibration settings (gauge placement, depth frames), and its ``simulation`` section."""

    @property
    def station_id(self) -> str: ...

    @property
    def family(self) -> str: ...

    @property
    def is_simulated(self) -> bool: ...

    @property
    def devices(self) -> Any: ...

    @property
    def capture(self) -> Any: ...

    @property
    def calibration(self) -> Any: ...

    @property
    def simulation(self) -> SimulationConfig | None: ...
