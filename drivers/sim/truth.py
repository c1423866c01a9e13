"""The hidden truth of a simulated station: where its cameras, depth sensor and lamps actually are
and what their optics actually are.

A station file states what an operator knows (nominal optics from datasheets, a tape-measured
mounting). The simulated station differs from that by realistic errors: what
``simulation.truth`` states explicitly, else the nominal value plus one draw of
``simulation.mounting_error`` (a few mm, about half a degree per axis, 1 % focal length), seeded by
``simulation.mounting_seed`` (default: from the station id) so a station keeps its errors from run
to run and whatever plant it images. ``simulation.ideal: true`` makes
the truth the nominal values exactly.

Only the simulator and the scorers in tests and benchmarks may call this module; calibration and
processing must get the same numbers from data (tests/test_truth_apart.py enforces it).
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from drivers.geometry import LineCameraOptics, PinholeIntrinsics, Pose

from .configure import simulation_of
from .settings import SimulatedStation

__all__ = ["HeadTruth", "StationTruth", "station_truth"]

_STREAM = (
    0x7E57  # the truth's own random stream: adding a draw elsewhere does not move the mounting
)
_LENS_STREAM = 0x1E45  # the lenses' own stream: switching a lens on or off moves nothing else

# Typical Brown-Conrady coefficients (k1, k2, p1, p2, k3) of each lens kind, which each station
# varies by ~10 % (radial) and a few 1e-4 (tangential, decentring):
# * ToF IR lens, 70 x 60 deg (Kinect V2's factory values as libfreenect2 reads them: ~0.09, -0.27,
#   0.09; the terms cancel in the middle, ~10 px at the corners);
# * RGB-D colour lens, 90 x 59 deg (a wide M12 lens: ~10 px of barrel half-way out);
# * snapshot camera, a 16 mm C-mount lens on a 2/3" sensor, ~40 deg: ~4 px pincushion-free barrel at
#   the corners;
# * pushbroom lens across the slit (Specim-like objective, +-8 deg): ~1 px at the line's ends.
TYPICAL_LENS = {
    "tof": (0.09, -0.27, 0.0, 0.0, 0.09),
    "rgbd": (0.08, -0.06, 0.0, 0.0, 0.0),
    "snapshot": (-0.12, 0.15, 0.0, 0.0, 0.0),
}
TYPICAL_LINE_LENS = (-0.12, 0.0)  # across-track (k1, k2)


@dataclass(frozen=True)
class HeadTruth:
    """Actual geometry of one pushbroom head: its line camera and its depth sensor."""

    line_camera_pose: Pose
    line_camera_optics: LineCameraOptics
    depth_pose: Pose
    depth_intrinsics: PinholeIntrinsics

    @property
    def depth_to_line_camera(self) -> Pose:
        return self.line_camera_pose.inverse().compose(self.depth_pose)


@dataclass(frozen=True)
class StationTruth:
    """Actual geometry of a simulated station (station frame, mm)."""

    line_camera_pose: Pose | None
    line_camera_optics: LineCameraOptics | None
    snapshot_pose: Pose | None
    snapshot_intrinsics: PinholeIntrinsics | None
    depth_pose: Pose
    depth_intrinsics: PinholeIntrinsics
    lamps: dict[str, np.ndarray]

    line_camera_distortion: tuple[float, float] = (
        0.0,
        0.0,
    )  # across-track (k1, k2), also in the optics
    # every pushbroom head by name, the primary one (whose line camera and depth sensor the fields
    # above are) first; empty for a station without a line camera
    heads: dict[str, HeadTruth] = field(default_factory=dict)

    def head(self, name: str | None) -> HeadTruth:
        """Head ``name`` (None: the primary head)."""
        if not self.heads:
            raise ValueError("the simulated station has no pushbroom head")
        if name is None:
            return next(iter(self.heads.values()))
        if name not in self.heads:
            raise ValueError(f"no head {name!r}; the station has {sorted(self.heads)}")
        return self.heads[name]

    @property
    def depth_to_line_camera(self) -> Pose:
        assert self.line_camera_pose is not None
        return self.line_camera_pose.inverse().compose(self.depth_pose)


def _perturbed_pose(nominal, rng: np.random.Generator, err, ideal: bool) -> Pose:
    pos = np.asarray(nominal.position_mm, float)
    rot = np.asarray(nominal.rotation_deg, float)
    dp, dr = rng.standard_normal(3), rng.standard_normal(3)  # drawn always: streams stay aligned
    if not ideal:
        pos = pos + err.position_mm * dp
        rot = rot + err.rotation_deg * dr
    return Pose.from_euler_deg(pos, rot)


def _perturbed_intrinsics(
    nominal: PinholeIntrinsics, rng: np.random.Generator, err, ideal: bool
) -> PinholeIntrinsics:
    df, dfy, dc = rng.standard_normal(), rng.standard_normal(), rng.standard_normal(2)
    if ideal or (err.area_focal_fraction == 0 and err.area_principal_point_px == 0):
        return nominal
    frac = err.area_focal_fraction
    scale = 1.0 + np.clip(frac * df, -2 * frac, 2 * frac)
    aspect = 1.0 + 0.001 * np.clip(dfy, -2, 2)  # pixels are square to 0.1 %
    c = err.area_principal_point_px
    return PinholeIntrinsics(
        nominal.width,
        nominal.height,
        nominal.fx * scale,
        nominal.fy * scale * aspect,
        nominal.cx + c * dc[0],
        nominal.cy + c * dc[1],
    )


def _lens(
    kind: str, rng: np.random.Generator, on: bool, scale: float
) -> tuple[float, float, float, float, float]:
    typical = np.asarray(TYPICAL_LENS[kind], float)
    radial, tangential = (
        rng.standard_normal(5),
        rng.standard_normal(2),
    )  # drawn always: streams stay aligned
    if not on:
        return (0.0, 0.0, 0.0, 0.0, 0.0)
    d = typical * (1.0 + 0.1 * np.clip(radial, -2, 2))
    d[2:4] = 3e-4 * np.clip(tangential, -2, 2)
    return tuple(float(x) for x in d * scale)  # type: ignore[return-value]


def station_truth(cfg: SimulatedStation) -> StationTruth:
    """The hidden truth of simulated station ``cfg``: every device's nominal pose and optics plus a
    draw of the mounting errors (one per station, whatever plant it images), where
    ``simulation.truth`` does not state it. The draws come in a fixed order (line camera, snapshot
    camera, depth sensor, lamps), each whether or not the truth overrides it."""
    sim = simulation_of(cfg)
    # one station keeps its errors whatever plant (``seed``) it images
    mseed = (
        sim.mounting_seed if sim.mounting_seed is not None else zlib.crc32(cfg.station_id.encode())
    )
    draws = _Draws(
        np.random.default_rng([int(mseed) & 0xFFFFFFFF, _STREAM]),
        np.random.default_rng([int(mseed) & 0xFFFFFFFF, _LENS_STREAM]),
        sim.mounting_error,
        sim.ideal,
        sim.imperfections.lens,
    )
    told = sim.truth
    d = cfg.devices
    if getattr(d, "heads", None):
        return _several_heads_truth(cfg, sim, int(mseed) & 0xFFFFFFFF, draws)
    if told.heads:
        raise ValueError(
            "simulation.truth.heads is for a station with devices.heads; a one-head station "
            "states simulation.truth.line_camera and .depth"
        )
    line_pose = line_optics = None
    line_k = (0.0, 0.0)
    if d.line_camera is not None:
        line_pose, line_optics = _true_line_camera(d.line_camera, told.line_camera, draws)
        line_k = (line_optics.k1, line_optics.k2)
    snap_pose = snap_intr = None
    if d.snapshot_camera is not None:
        snap_pose, snap_intr = _true_snapshot_camera(d.snapshot_camera, told.snapshot_camera, draws)
    depth_pose, depth_intr = _true_depth(d.depth, told.depth, draws)
    lamps = _true_lamps(d.lights, told.lights, draws)
    heads = {}
    if line_pose is not None and line_optics is not None:
        heads["top"] = HeadTruth(line_pose, line_optics, depth_pose, depth_intr)
    return StationTruth(
        line_pose, line_optics, snap_pose, snap_intr, depth_pose, depth_intr, lamps, line_k, heads
    )


def _several_heads_truth(cfg: Any, sim: Any, mseed: int, draws: _Draws) -> StationTruth:
    """A several-head station: each head's mounting and lens drawn from its own streams (seeded
    by the station and the head's name, so a head keeps its errors whatever the order or number
    of heads), the lamps from the station's stream."""
    told = sim.truth
    if told.line_camera != type(told.line_camera)() or told.depth != type(told.depth)():
        raise ValueError(
            "a station with devices.heads states its heads' truth in simulation.truth.heads "
            "(by head name), not in simulation.truth.line_camera / .depth"
        )
    heads_cfg = list(cfg.devices.heads)
    unknown = sorted(set(told.heads) - {h.name for h in heads_cfg})
    if unknown:
        raise ValueError(f"simulation.truth.heads names heads the station does not have: {unknown}")
    heads: dict[str, HeadTruth] = {}
    for h in heads_cfg:
        key = zlib.crc32(h.name.encode())
        hd = _Draws(
            np.random.default_rng([mseed, _STREAM, key]),
            np.random.default_rng([mseed, _LENS_STREAM, key]),
            draws.err,
            draws.ideal,
            draws.lens,
        )
        th = told.heads.get(h.name)
        lpose, loptics = _true_line_camera(
            h.line_camera, th.line_camera if th else type(told.line_camera)(), hd
        )
        dpose, dintr = _true_depth(h.depth, th.depth if th else type(told.depth)(), hd)
        heads[h.name] = HeadTruth(lpose, loptics, dpose, dintr)
    lamps = _true_lamps(cfg.devices.lights, told.lights, draws)
    p = next(iter(heads.values()))
    return StationTruth(
        p.line_camera_pose,
        p.line_camera_optics,
        None,
        None,
        p.depth_pose,
        p.depth_intrinsics,
        lamps,
        (p.line_camera_optics.k1, p.line_camera_optics.k2),
        heads,
    )


@dataclass
class _Draws:
    """The random streams of a station's truth (mounting, lenses) and what they are drawn for."""

    rng: np.random.Generator
    lens_rng: np.random.Generator
    err: Any  # MountingErrors
    ideal: bool
    lens: Any  # LensImperfections


def _true_line_camera(lc: Any, told: Any, dr: _Draws) -> tuple[Pose, LineCameraOptics]:
    """The line camera's true pose and optics (focal length, principal point, across-track lens)."""
    err = dr.err
    pose = _perturbed_pose(lc.pose, dr.rng, err, dr.ideal)
    df, dc = dr.rng.standard_normal(), dr.rng.standard_normal()
    f = lc.optics.focal_length_px
    c = lc.optics.principal_point_px
    if not dr.ideal:
        f *= 1.0 + np.clip(err.focal_fraction * df, -2 * err.focal_fraction, 2 * err.focal_fraction)
        c += err.principal_point_px * dc
    if told.pose is not None:
        pose = told.pose.to_pose()
    if told.optics is not None:
        f, c = told.optics.focal_length_px, told.optics.principal_point_px
    dk = dr.lens_rng.standard_normal(2)
    lk = (0.0, 0.0)
    if dr.lens.line_camera and not dr.ideal:
        lk = (
            float(TYPICAL_LINE_LENS[0] * (1 + 0.1 * np.clip(dk[0], -2, 2)) * dr.lens.scale),
            float(TYPICAL_LINE_LENS[1] * dr.lens.scale),
        )
    if told.distortion is not None:
        lk = tuple(float(x) for x in told.distortion)  # type: ignore[assignment]
    return pose, LineCameraOptics(lc.pixels, float(f), float(c), lk[0], lk[1])


def _true_snapshot_camera(sc: Any, told: Any, dr: _Draws) -> tuple[Pose, PinholeIntrinsics]:
    """The snapshot camera's true pose and intrinsics, with its lens distortion."""
    pose = _perturbed_pose(sc.pose, dr.rng, dr.err, dr.ideal)
    intr = _perturbed_intrinsics(sc.intrinsics.to_intrinsics(), dr.rng, dr.err, dr.ideal)
    if told.pose is not None:
        pose = told.pose.to_pose()
    if told.intrinsics is not None:
        intr = told.intrinsics.to_intrinsics()
    dist = _lens("snapshot", dr.lens_rng, dr.lens.snapshot and not dr.ideal, dr.lens.scale)
    if told.distortion is not None:
        dist = told.distortion
    return pose, intr.with_distortion(dist)


def _true_depth(dc: Any, told: Any, dr: _Draws) -> tuple[Pose, PinholeIntrinsics]:
    """The depth sensor's true pose and intrinsics. Its intrinsics are its factory calibration,
    which it reports with every frame (accurate): only its mounting is uncertain."""
    pose = _perturbed_pose(dc.pose, dr.rng, dr.err, dr.ideal)
    if told.pose is not None:
        pose = told.pose.to_pose()
    intr = (told.intrinsics or dc.intrinsics).to_intrinsics()
    kind = "tof" if dc.kind in ("sim_tof", "kinect_v2") else "rgbd"
    dist = _lens(kind, dr.lens_rng, dr.lens.depth and not dr.ideal, dr.lens.scale)
    if told.distortion is not None:
        dist = told.distortion
    return pose, intr.with_distortion(dist)


def _true_lamps(lights: Any, told: dict[str, Any], dr: _Draws) -> dict[str, np.ndarray]:
    """Each lamp's true filament position; a lamp the truth names but the station lacks is an error."""
    lamps: dict[str, np.ndarray] = {}
    for light in lights:
        dl = dr.rng.standard_normal(3)
        pos = np.asarray(light.position_mm, float) + (
            0.0 if dr.ideal else dr.err.lamp_position_mm * dl
        )
        if light.name in told:
            pos = np.asarray(told[light.name], float)
        lamps[light.name] = pos
    unknown = sorted(set(told) - set(lamps))
    if unknown:
        raise ValueError(
            f"simulation.truth.lights names lamps the station does not have: {unknown}"
        )
    return lamps
