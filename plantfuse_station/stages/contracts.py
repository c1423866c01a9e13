"""The typed data the processing stages exchange (DESIGN.md "Stages exchange typed data").

:class:`CaptureInputs` is one capture as the stages see it, the same whether it comes from a
live run or from replaying its MCAP file (:func:`plantfuse_station.recordings.replay.load_capture`):
the station's config (:class:`~plantfuse_station.config.StationConfig`), its calibration
(:class:`StationCalibration`), the recorded frames, the stage options (:class:`StageOptions`)
and what replay noticed about the file (:class:`RecordingInfo`, for reports, not for stages).

:class:`StageData` is the in-memory hand-over between stages (``Products.data``): each field is
given by the stages that declare it in ``gives`` and read by those that declare it in ``needs``
or ``uses`` (:func:`plantfuse_station.stages.pipeline.register_stage`). What a stage reads of a
point cloud is a typed field of :class:`processing.cloud.SpectralCloud`, never a ``meta`` key.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Literal, Mapping

import numpy as np
from pydantic import JsonValue

from drivers.base import DepthFrame, SnapshotFrame
from drivers.geometry import Pose
from plantfuse_station.config import StationConfig
from processing.cloud import SpectralCloud
from processing.fusion import FusionOptions

if TYPE_CHECKING:  # heavy imports (torch, SimpleITK), only for the annotations
    from calibration.model import PushbroomCalibration
    from calibration.reference_model import ReferenceModel
    from processing.multiview import MultiviewResult
    from processing.plant_model import PlantModel
    from processing.registration import RegistrationParams
    from processing.registration.camera_model import CameraModel
    from processing.registration.result import Registration
    from processing.traits import LeafTraits

Family = Literal["pushbroom", "snapshot"]
# the calibration file's keys for the RGB-D camera's pose in the station frame, in order of preference
RGBD_POSE_KEYS = ("rgbd_to_station", "depth_to_station")


@dataclass
class LampInfo:
    name: str
    position_mm: np.ndarray  # station frame
    power_w: float


@dataclass
class SnapshotView:
    """One view of the snapshot station: holder angle, RGB-D frame (colour + registered depth,
    averaged over the configured frames) and the spectral frame."""

    angle_deg: float
    rgbd: DepthFrame
    spectral: SnapshotFrame


@dataclass(frozen=True)
class StationCalibration:
    """The station calibration file (JSON, as recorded with the capture or given to replay) and
    the typed views of it the stages use. Parsed when a stage asks, so a broken part fails only
    the stages that need it (the others' products are still made); every error names the file's
    field."""

    document: Mapping[str, object]  # the file as read (recorded as calibration.json)
    source: str = "recorded"  # "recorded", or the path of the override given to replay

    @property
    def station_id(self) -> str | None:
        sid = self.document.get("station_id")
        return None if sid is None else str(sid)

    def pushbroom(self, where: str) -> PushbroomCalibration:
        """The pushbroom calibration (000_..., 2.3); ``where`` prefixes the errors
        (:class:`calibration.model.CalibrationError` naming the field)."""
        from calibration.model import PushbroomCalibration

        return PushbroomCalibration.from_dict(dict(self.document), source=where)

    def rgbd_pose(self) -> Pose | None:
        """The RGB-D camera's pose in the station frame (``rgbd_to_station`` or
        ``depth_to_station``, a :meth:`Pose.to_dict`), None when the file gives none."""
        for key in RGBD_POSE_KEYS:
            value = self.document.get(key)
            if value is not None:
                try:
                    if not isinstance(value, dict):
                        raise TypeError(f"expected an object, got {type(value).__name__}")
                    return Pose.from_dict(value)
                except (KeyError, ValueError, TypeError) as e:
                    raise ValueError(f"calibration[{key!r}] is not a pose: {e}") from None
        return None

    def camera_model(self) -> CameraModel | None:
        """The snapshot registration's stored camera model (``plantfuse calibrate registration``),
        None when the file has none; :class:`CameraModelError` when it is malformed."""
        from processing.registration.camera_model import camera_model_from_calibration

        return camera_model_from_calibration(dict(self.document))


@dataclass
class StageOptions:
    """Options of the stages (defaults are the stations' normal processing)."""

    # fusion (000_..., 2.3): processing.fusion.FusionOptions; export_cube False skips cube.hdr/raw
    # (it doubles the capture's size)
    fusion: FusionOptions = field(default_factory=FusionOptions)
    export_cube: bool = True
    # DN offset of the camera's dark level: taken off the snapshot spectra by the registration
    # stage (recorded on each cloud, SpectralCloud.dark_subtracted_dn) and off the DN before NDVI
    # (quick looks, PLY scalars, segmentation)
    dark_dn: float = 0.0
    # the pushbroom camera's smile/keystone/bad-pixel file; None: <calibration folder>/<station>.spectral.json
    spectral_calibration: Path | None = None
    # the pushbroom white reference (plantfuse calibrate white); None: <calibration folder>/<station>.white.npz
    white_reference: Path | None = None
    # snapshot registration (001_..., "Multimodal image registration"); None: RegistrationParams()
    registration: RegistrationParams | None = None
    # correction (001_..., Fig. 3B)
    correction_method: Literal["ann", "search"] = "ann"
    # "separable": the reference rate's spectral shape from the reference samples, its size from
    # the model (processing.reference_shape; keeps band ratios such as the red-edge CI free of the
    # model's per-band errors); "model": the model's own rate in every band
    reference_shape: Literal["model", "separable"] = "model"
    edge_radius_px: int = 2
    normal_window: int = 7
    normal_residual_factor: float | None = 3.0
    # segmentation and traits (000_..., 2.4)
    ndvi_threshold: float = 0.5
    box_mm: tuple[tuple[float, float], tuple[float, float], tuple[float, float]] | None = None
    use_ndvi: bool = True
    min_leaf_area_mm2: float = 300.0
    # the ToF's unlabelled mixed returns at leaf outlines rejoin their leaf (pushbroom only). On
    # since the outline classes look through the ToF's dropout gaps and read the depth image
    # (processing.occlusion): on 8 held-out plants x 2 realistic stations (benchmarks
    # plant_area) it raised the leaves labelled >= 98 % 0.72 -> 0.90 (shipped ToF) and
    # 0.41 -> 0.79, and moved the plant area bias -7.7 -> -6.4 % and -8.0 -> -6.4 % (p95
    # 16.6 -> 15.1 % and 17.0 -> 15.9 %). It was off before because, with every dropout counted as
    # an occluder, it made plant areas worse (p95 8.44 -> 8.82 %, benchmarks traits)
    claim_mixed_rims: bool = True

    def __post_init__(self) -> None:
        if self.correction_method not in ("ann", "search"):
            raise ValueError(
                f"correction_method must be 'ann' or 'search', got {self.correction_method!r}"
            )
        if self.reference_shape not in ("model", "separable"):
            raise ValueError(
                f"reference_shape must be 'model' or 'separable', got {self.reference_shape!r}"
            )
        for name in ("edge_radius_px", "normal_window"):
            if int(getattr(self, name)) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)!r}")


@dataclass
class RecordingInfo:
    """What replay noticed about the capture file: for the reports (products.json, reprocess's
    warnings), not an input of any stage."""

    mcap_path: str = ""  # "" when the inputs were not read from a file
    outcome: dict[str, object] | None = None  # the recorded outcome metadata; None: not recorded
    truncated: str = ""  # where and why the file was cut short; "" when whole
    calibration_source: str = ""  # "recorded", the override's path, or "" (none)
    calibration_problem: str = ""  # why there is no calibration
    events: list[dict[str, object]] = field(default_factory=list)
    line_received_ns: np.ndarray | None = None  # pushbroom: host time each line arrived
    stage_poses: tuple[np.ndarray, np.ndarray] | None = (
        None  # (times ns, positions mm) of the stage polls
    )
    positions_interpolated_from_poses: int = 0  # lines whose position came from the stage polls
    # what the capture's header says it planned (0: not recorded); stages.completeness judges
    lines_planned: int = 0
    views_planned: int = 0

    @property
    def outcome_name(self) -> str:
        value = (self.outcome or {}).get("outcome")
        return "incomplete" if value is None else str(value)


@dataclass
class CaptureInputs:
    """Everything the processing stages may use of one capture.

    Pushbroom: ``depth`` (averaged ToF frame, taken with the stage at ``depth_stage_position_mm``)
    and the cube ``(lines, pixels, bands)`` (may be a ``numpy.memmap``: stream it, never copy it
    whole) with per-line measured stage positions and device timestamps.
    Snapshot: ``views``.
    """

    capture_id: str
    station: StationConfig
    calibration: StationCalibration | None
    family: Family
    plant_id: str = ""
    started_ns: int = 0
    lamps: list[LampInfo] = field(default_factory=list)
    # pushbroom
    depth: DepthFrame | None = None
    depth_stage_position_mm: float | None = None
    cube: np.ndarray | None = None
    wavelengths_nm: np.ndarray | None = None
    line_positions_mm: np.ndarray | None = None
    line_timestamps_ns: np.ndarray | None = None
    line_indices: np.ndarray | None = None
    # the capture's own dark reference: mean DN of what it recorded with no light on the sensor;
    # pushbroom (pixels, bands) from its dark lines (TOPIC_DARK_LINE), snapshot (rows, cols, bands)
    # from its dark frames (TOPIC_SNAPSHOT_DARK); None for recordings made before captures took one
    dark_frame: np.ndarray | None = None
    dark_lines: int = 0
    dark_frames: int = 0  # snapshot: frames averaged into dark_frame
    # snapshot
    views: list[SnapshotView] = field(default_factory=list)
    # the correction stage's reference model: a loaded one or its path; None: the station's default path
    reference_model: ReferenceModel | Path | None = None
    options: StageOptions = field(default_factory=StageOptions)
    recording: RecordingInfo = field(default_factory=RecordingInfo)
    # a several-head pushbroom station: the other heads' inputs by head name (each with its
    # lines, depth frame and its one-head view of the station); empty for one head
    heads: dict[str, CaptureInputs] = field(default_factory=dict)


@dataclass
class StageData:
    """The in-memory hand-over between stages (``Products.data``). A field is None until a
    stage gives it."""

    # per view, in view order: DN clouds (fusion, registration), replaced by reflectance clouds
    # by the correction stage
    clouds: list[SpectralCloud] | None = None
    clouds_dn: list[SpectralCloud] | None = (
        None  # the DN clouds, kept when correction replaced them
    )
    registrations: list[Registration] | None = None  # snapshot: each registered view's mapping
    # snapshot: the views as registration used them, lenses undistorted (pinhole intrinsics)
    pinhole_views: list[SnapshotView] | None = None
    multiview: MultiviewResult | None = None  # snapshot: the merged plant model
    traits: list[list[LeafTraits]] | None = None  # per cloud: its leaves
    model: PlantModel | None = None  # the plant as a triangle mesh with per-vertex spectra
    # a several-head pushbroom station: every head's cloud in reflectance (flat-white, per-point
    # attribute "flat_white" = 1, until the correction stage puts in the light-field corrected
    # cloud of each head that has a reference model; DN for a head without a white reference),
    # their DN clouds (the fusion's, for the correction; the primary head's is clouds_dn[0] /
    # clouds[0] before correction), and their merge in the station frame (per-point attributes
    # "head", "shared", "flat_white")
    head_clouds: dict[str, SpectralCloud] | None = None
    head_clouds_dn: dict[str, SpectralCloud] | None = None
    merged_cloud: SpectralCloud | None = None


@dataclass
class Products:
    out_dir: Path
    files: dict[str, Path] = field(default_factory=dict)
    metrics: dict[str, JsonValue] = field(default_factory=dict)  # JSON figures: products.json
    data: StageData = field(default_factory=StageData)  # in-memory hand-over between stages
    errors: dict[str, str] = field(default_factory=dict)
    stages_run: list[str] = field(default_factory=list)
    # things an operator should see although the stage succeeded (e.g. a camera seems to have
    # moved since calibration): {stage: [message, ...]}, shown by `plantfuse capture` and status
    warnings: dict[str, list[str]] = field(default_factory=dict)

    def warn(self, stage: str, message: str) -> None:
        self.warnings.setdefault(stage, []).append(message)

    def add_file(self, key: str, path: Path) -> Path:
        self.files[key] = Path(path)
        return Path(path)

    def path(self, name: str) -> Path:
        self.out_dir.mkdir(parents=True, exist_ok=True)
        return self.out_dir / name
