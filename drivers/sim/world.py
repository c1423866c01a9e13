"""The simulated world shared by all sim devices: clock, scene, lamps, carrier motion, cameras.

A :class:`SimWorld` is built from a station config. The carrier is the moving part that holds
the scene: the linear stage of the pushbroom station (platform point ``q`` is at
``q - position * Y`` in the station frame) or the rotating holder of the snapshot station
(rotation about a vertical axis). Cameras render the scene as the carrier is *at the time of
their exposure*, so a stage that accelerates shows up in the data exactly as it would.

The world's ``truth_*`` members are the ground truth for tests and benchmarks; product code
never reads them.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike

from drivers.geometry import LineCameraOptics, PinholeIntrinsics, Pose

from .mechanics import AxisMechanics
from .render import Hits, Lamp, Raycaster, radiance
from .scene import Scene, gauge_scene, hemisphere_scene, merge, plant_scene, white_panel_scene
from .spectra import rgb_response, silicon_response

if TYPE_CHECKING:
    from .settings import SimulatedStation, SimulationConfig
    from .truth import StationTruth

LINE_CAMERA_K = 220.0  # DN per (W sr^-1 m^-2 ms) at peak response, before gain
SNAPSHOT_K = 160.0
RGB_K = 0.9  # full scale per (W sr^-1 m^-2 ms)
TOF_AMPLITUDE_K = 2.5e5  # amplitude units per (albedo / m^2)


@dataclass(frozen=True)
class LineCameraTruth:
    pose: Pose  # camera -> station
    optics: LineCameraOptics


class SimWorld:
    """Everything the simulated devices share. Build with :meth:`from_config`."""

    # Set by :meth:`from_config` only (a world built from a bare scene has none of them, and
    # reading one raises AttributeError, as ``getattr(world, "sim_config", None)`` relies on).
    config: SimulatedStation
    sim_config: SimulationConfig
    truth: StationTruth
    positioner: AxisMechanics | None
    _plant_scene: Scene | None
    _previous_scene: Scene

    def __init__(
        self,
        scene: Scene,
        lamps: list[Lamp],
        seed: int = 0,
        stage: AxisMechanics | None = None,
        rotation: AxisMechanics | None = None,
        rotation_axis_mm: np.ndarray | None = None,
    ) -> None:
        self.scene = scene
        self.lamps = {lamp.name: lamp for lamp in lamps}
        self.stage = stage
        self.rotation = rotation
        self.rotation_axis_mm = (
            np.zeros(3) if rotation_axis_mm is None else np.asarray(rotation_axis_mm, float)
        )
        self.rng = np.random.default_rng(seed)
        self._device_rngs: list[np.random.Generator] = []
        self.plant_id: str | None = None
        self._raycaster: Raycaster | None = None
        self.events: list[tuple[float, str]] = []  # (time, what) physical events, for tests
        self.calibration_source: str | None = (
            None  # a source in front of the line camera: hg_ar, comb
        )

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_config(cls, cfg: SimulatedStation) -> SimWorld:
        from .configure import simulation_of
        from .truth import station_truth

        sim = simulation_of(cfg)
        truth = station_truth(cfg)
        d = cfg.devices
        lamps = [
            Lamp(light.name, truth.lamps[light.name], light.power_w, light.color_temperature_k)
            for light in d.lights
        ]
        stage = rotation = None
        axis = None
        if d.stage is not None:
            s = d.stage
            ripple = getattr(s, "speed_ripple", 0.0)
            si = sim.imperfections.stage
            stage = AxisMechanics(
                s.travel_mm[0],
                s.travel_mm[1],
                s.max_speed_mm_s,
                s.accel_mm_s2,
                ripple=ripple,
                ripple_period=getattr(s, "speed_ripple_period_s", 3.0),
                position0=s.travel_mm[0],
                backlash=0.0 if sim.ideal else si.backlash_mm,
                encoder=0.0 if sim.ideal else si.encoder_mm,
            )
        if d.rotation is not None:
            r = d.rotation
            rotation = AxisMechanics(
                -1e9, 1e9, getattr(r, "max_speed_deg_s", 60.0), getattr(r, "accel_deg_s2", 120.0)
            )
            axis = np.asarray(r.axis_position_mm, float)
        scene = build_scene(
            sim, cfg.family, cfg.calibration.gauge_origin_mm, cfg.calibration.gauge_board_mm
        )
        from .imperfections import LampBehaviour

        behaviour = LampBehaviour.from_settings(sim.imperfections.lamps, sim.ideal)
        for lamp in lamps:
            lamp.behaviour = behaviour
        world = cls(
            scene, lamps, seed=sim.seed, stage=stage, rotation=rotation, rotation_axis_mm=axis
        )
        world.config = cfg
        world.sim_config = sim
        world._plant_scene = scene if sim.scene == "plant" else None
        world.truth = truth
        # the positioner brings the station to a plant; the simulated scene does not move with it
        p = d.positioner
        world.positioner = (
            None
            if p is None
            else AxisMechanics(
                p.travel_mm[0],
                p.travel_mm[1],
                p.max_speed_mm_s,
                p.accel_mm_s2,
                position0=p.travel_mm[0],
            )
        )
        return world

    # ------------------------------------------------------------------ scene state
    @property
    def raycaster(self) -> Raycaster:
        if self._raycaster is None:
            self._raycaster = Raycaster(self.scene)
        return self._raycaster

    def set_scene(self, scene: Scene) -> None:
        self.scene = scene
        self._raycaster = None

    def device_rng(self) -> np.random.Generator:
        """A sim device's own noise generator, drawn from the world's; :meth:`present_plant`
        reseeds it (in place) for each plant."""
        rng = np.random.default_rng(self.rng.integers(1 << 31))
        self._device_rngs.append(rng)
        return rng

    def present_plant(self, plant_id: str) -> None:
        """A capture of ``plant_id`` begins: with ``simulation.plants: per_id`` the plant scene
        becomes that plant's own generated plant (drivers/sim/plants.py) and every noise
        generator is reseeded from its plant seed, so two plant ids are two plants with two
        noise draws, and the same id gives the same plant again. Other scenes (gauge,
        hemispheres) and ``plants: fixed`` are left as they are."""
        sim = getattr(self, "sim_config", None)
        if sim is None or sim.scene != "plant" or getattr(sim, "plants", "fixed") != "per_id":
            return
        if self.scene is not getattr(self, "_plant_scene", None):
            return  # something else is in front of the station (the reference rig's hemispheres)
        from .plants import draw_plant, plant_scene, plant_seed

        seed = plant_seed(sim.seed, plant_id)
        if plant_id != self.plant_id:
            ox, oy, oz = sim.scene_origin_mm
            c = plant_centre(self.config.family)
            self._previous_scene = self.scene  # kept alive: device caches key on id(scene)
            self.set_scene(plant_scene((c[0] + ox, c[1] + oy, c[2] + oz), draw_plant(seed)))
            self._plant_scene = self.scene
            self.plant_id = plant_id
        for k, rng in enumerate([self.rng, *self._device_rngs]):
            rng.bit_generator.state = np.random.default_rng([seed, 100 + k]).bit_generator.state

    def set_reference_rig_position(self, index: int) -> dict[str, float]:
        """Place the hemisphere references at rig position ``index`` (001_...: 10 heights x 7
        horizontal positions); returns the position."""
        sim = self.sim_config
        n_h = 7
        n_v = max(1, int(np.ceil(sim.reference_rig_positions / n_h)))
        if not 0 <= index < sim.reference_rig_positions:
            raise ValueError(f"rig position {index} outside 0..{sim.reference_rig_positions - 1}")
        iv, ih = divmod(index, n_h)
        origin = np.asarray(reference_rig_origin(self.config.family, sim), float)
        span = 240.0 if self.config.family == "snapshot" else 120.0
        height = sim.plant.height_mm
        pos = origin + [
            (ih - (n_h - 1) / 2) * span / (n_h - 1),
            0.0,
            height * 0.1 * iv * (10 / max(n_v, 1)),
        ]
        self.set_scene(
            hemisphere_scene(tuple(pos), sim.hemisphere_count, sim.hemisphere_diameter_mm)
        )
        return {"index": index, "x_mm": float(pos[0]), "y_mm": float(pos[1]), "z_mm": float(pos[2])}

    @property
    def reference_rig_positions(self) -> int:
        """How many positions the simulated reference rig has."""
        return int(self.sim_config.reference_rig_positions)

    def lamps_on(self) -> list[Lamp]:
        return [lamp for lamp in self.lamps.values() if lamp.on]

    # ------------------------------------------------------------------ carrier
    def stage_position(self, t: float) -> float:
        """Where the scanning stage's carriage (and the scene on it) is at ``t`` (backlash included)."""
        return self.stage.carriage(t) if self.stage is not None else 0.0

    def holder_angle(self, t: float) -> float:
        return self.rotation.position(t) if self.rotation is not None else 0.0

    def carrier_pose(self, t: float) -> Pose:
        """Platform -> station at time ``t``."""
        if self.rotation is not None:
            a = np.radians(self.holder_angle(t))
            rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1.0]])
            return Pose(rz, self.rotation_axis_mm - rz @ self.rotation_axis_mm)
        return Pose(np.eye(3), np.array([0.0, -self.stage_position(t), 0.0]))

    def carrier_pose_at_position(self, position_mm: float) -> Pose:
        return Pose(np.eye(3), np.array([0.0, -position_mm, 0.0]))

    # ------------------------------------------------------------------ rendering
    def _trace(
        self, carrier: Pose, origin_station: np.ndarray, dirs_station: np.ndarray
    ) -> tuple[Hits, np.ndarray]:
        inv = carrier.inverse()
        origin = inv.apply(origin_station)
        dirs = dirs_station @ inv.rotation.T
        return self.raycaster.cast(origin, dirs), origin

    def _lamps_platform(self, carrier: Pose) -> tuple[list[tuple[np.ndarray, float]], list[Lamp]]:
        inv = carrier.inverse()
        on = self.lamps_on()
        return [(inv.apply(lamp.position_mm), lamp.intensity_w_sr) for lamp in on], on

    def line_radiance(
        self,
        truth: LineCameraTruth,
        wl_nm: np.ndarray,
        stage_positions_mm: ArrayLike,
        ss_v: int = 3,
        band_scale: np.ndarray | None = None,
        scan_blur_mm: float = 0.0,
        exposure_s: tuple[float, float] | None = None,
    ) -> np.ndarray:
        """Spectral radiance (pixels, bands) seen by a line camera whose exposure sweeps the
        given stage positions (one sub-sample per position, equally weighted), multiplied by
        ``band_scale`` (bands,) if given (a sensor response folded into the spectral basis).

        Each pixel integrates a footprint of one pixel pitch across the line and, along the scan,
        one pitch (the slit) plus ``scan_blur_mm`` (the platform's travel during the exposure);
        the chessboard's analytic box filter uses that footprint, so edges along the scan are
        integrated as a real exposure integrates them rather than point-sampled. ``exposure_s``
        (start, end in sim time) scales each lamp by its output then (warm-up, flicker, ageing:
        :class:`drivers.sim.imperfections.LampBehaviour`)."""
        optics = truth.optics
        f = optics.focal_length_px
        positions = np.atleast_1d(np.asarray(stage_positions_mm, float))
        ss_u = len(positions)
        dirs = _line_dirs(truth, ss_v, ss_u)  # (pixels, ss_v, ss_u, 3)
        basis = self.raycaster.spectral_basis(wl_nm)
        on = self.lamps_on()
        if not on:  # a dark room: no radiance at all
            return np.zeros((optics.pixels, len(wl_nm)), np.float32)
        acc = np.zeros((len(on), optics.pixels, len(self.raycaster.basis)))
        for j, p in enumerate(positions):
            carrier = self.carrier_pose_at_position(p)
            d = dirs[:, :, j, :].reshape(-1, 3)
            hits, origin = self._trace(carrier, truth.pose.translation, d)
            lamps_pf, _ = self._lamps_platform(carrier)
            pitch = np.where(hits.hit, hits.t, 0.0) / f
            footprint = np.stack([pitch / ss_v, pitch / ss_u + scan_blur_mm / ss_u], axis=-1)
            coef = self.raycaster.shade(hits, origin, lamps_pf, footprint)
            acc += coef.reshape(len(on), optics.pixels, ss_v, -1).mean(axis=2)
        acc /= ss_u
        t0, t1 = exposure_s if exposure_s is not None else (None, None)
        spectra = np.stack([lamp.spectrum(wl_nm) * lamp.output(t0, t1) for lamp in on])
        if band_scale is not None:
            spectra = spectra * band_scale
        return radiance(acc, spectra, basis)

    def pinhole_trace(self, pose: Pose, intr: PinholeIntrinsics, t: float) -> tuple[Hits, Pose]:
        """Central ray per pixel (row-major (H*W)) in the platform frame at time ``t``."""
        carrier = self.carrier_pose(t)
        rays = intr.pixel_rays().reshape(-1, 3)
        dirs = rays / np.linalg.norm(rays, axis=1, keepdims=True)
        hits, _ = self._trace(carrier, pose.translation, dirs @ pose.rotation.T)
        return hits, carrier

    def pinhole_radiance(
        self,
        pose: Pose,
        intr: PinholeIntrinsics,
        t: float,
        wl_nm: np.ndarray,
        ss: int = 2,
        exposure_ms: float | None = None,
        shading: np.ndarray | None = None,
    ) -> np.ndarray:
        """Spectral radiance (H, W, bands) of a pinhole camera at time ``t``, ``ss`` x ``ss``
        supersampled; with ``exposure_ms`` the lamps' output is that of an exposure of that
        length centred on ``t``. ``shading``: :meth:`pinhole_shading` of the same camera,
        scene and lamps, when already computed (the lamps' output at ``t`` is applied here)."""
        on = self.lamps_on()
        if not on:
            return np.zeros((intr.height, intr.width, len(wl_nm)), np.float32)
        acc = self.pinhole_shading(pose, intr, t, ss) if shading is None else shading
        basis = self.raycaster.spectral_basis(wl_nm)
        half = (exposure_ms or 0.0) / 2000.0
        spectra = (
            np.stack([lamp.spectrum(wl_nm) * lamp.output(t - half, t + half) for lamp in on])
            if on
            else np.zeros((0, len(wl_nm)))
        )
        return radiance(acc, spectra, basis).reshape(intr.height, intr.width, -1)

    def pinhole_shading(
        self, pose: Pose, intr: PinholeIntrinsics, t: float, ss: int = 2
    ) -> np.ndarray:
        """The geometric part of :meth:`pinhole_radiance`: shading coefficients (lamps on,
        H*W, basis) of the spectral basis per lamp, ``ss`` x ``ss`` supersampled. A function of
        the camera, the scene, the carrier's pose at ``t`` and which lamps are on, not of the
        lamps' output, so a camera looking at a still scene can keep it between frames."""
        carrier = self.carrier_pose(t)
        sub = (np.arange(ss) + 0.5) / ss - 0.5
        on = self.lamps_on()
        lamps_pf, _ = self._lamps_platform(carrier)
        acc = np.zeros((len(on), intr.height * intr.width, len(self.raycaster.basis)))
        origin = carrier.inverse().apply(pose.translation)
        for dy in sub:
            for dx in sub:
                dirs = _subpixel_dirs(intr, float(dx), float(dy))
                hits, _ = self._trace(carrier, pose.translation, dirs @ pose.rotation.T)
                footprint = np.where(hits.hit, hits.t, 0.0) / intr.fx / ss
                acc += self.raycaster.shade(hits, origin, lamps_pf, footprint)
        acc /= ss * ss
        return acc

    def depth_render(
        self, pose: Pose, intr: PinholeIntrinsics, t: float, ir_wavelength_nm: float = 850.0
    ) -> dict[str, np.ndarray]:
        """Noise-free z-depth (mm, NaN for no hit), incidence angle, IR amplitude (active
        illumination co-located with the sensor) and truth masks at time ``t``."""
        hits, carrier = self.pinhole_trace(pose, intr, t)
        h, w = intr.height, intr.width
        origin = carrier.inverse().apply(pose.translation)
        rays = intr.pixel_rays().reshape(-1, 3)
        cos_ray = 1.0 / np.linalg.norm(rays, axis=1)  # z component of the unit ray
        depth = np.where(hits.hit, hits.t * cos_ray, np.nan)
        to_cam = origin - hits.point
        dist = np.linalg.norm(to_cam, axis=1)
        cos_inc = np.einsum("ij,ij->i", hits.normal, to_cam / np.maximum(dist, 1e-9)[:, None])
        footprint = np.where(hits.hit, hits.t, 0.0) / intr.fx
        albedo = self.raycaster.albedo_at(hits, np.array([ir_wavelength_nm]), footprint)[:, 0]
        amp = np.where(
            hits.hit,
            TOF_AMPLITUDE_K
            * albedo
            * np.clip(cos_inc, 0, 1)
            / np.maximum(dist / 1000.0, 1e-3) ** 2,
            0.0,
        )
        obj = hits.obj
        rc = self.raycaster
        plant = np.where(obj >= 0, rc.is_plant[np.clip(obj, 0, None)], False)
        leaf = np.where(obj >= 0, rc.leaf_id[np.clip(obj, 0, None)], -1)
        return {
            "depth_mm": depth.reshape(h, w),
            "incidence_deg": np.degrees(np.arccos(np.clip(cos_inc, -1, 1))).reshape(h, w),
            "amplitude": amp.reshape(h, w),
            "plant_mask": plant.reshape(h, w),
            "leaf_id": leaf.reshape(h, w),
            "object": obj.reshape(h, w),
            "point_platform": hits.point.reshape(h, w, 3),
        }

    def rgb_render(
        self, pose: Pose, intr: PinholeIntrinsics, t: float, exposure_ms: float, ss: int = 2
    ) -> np.ndarray:
        """sRGB-encoded colour image (H, W, 3) uint8."""
        return srgb8(self.rgb_linear(pose, intr, t, ss) * exposure_ms)

    def rgb_linear(self, pose: Pose, intr: PinholeIntrinsics, t: float, ss: int = 2) -> np.ndarray:
        """Linear colour image (H, W, 3) per ms of exposure, in units of full scale (what
        a colour sensor integrates before its exposure, clipping and sRGB encoding)."""
        wl = np.linspace(400, 700, 31)
        rad = self.pinhole_radiance(pose, intr, t, wl, ss=ss)
        resp = rgb_response(wl)  # (31, 3)
        return RGB_K * (rad @ resp) / resp.sum(0)


def srgb8(linear: np.ndarray) -> np.ndarray:
    """Linear colour (full scale 1) -> sRGB-encoded uint8, clipped at full scale."""
    lin = np.clip(linear, 0, None)
    srgb = np.where(lin <= 0.0031308, 12.92 * lin, 1.055 * np.power(lin, 1 / 2.4) - 0.055)
    return np.clip(srgb * 255 + 0.5, 0, 255).astype(np.uint8)


_LINE_DIRS: dict[tuple[int, int, int, int], tuple[Pose, LineCameraOptics, np.ndarray]] = {}


def _line_dirs(truth: LineCameraTruth, ss_v: int, ss_u: int) -> np.ndarray:
    """Unit ray directions (pixels, ss_v, ss_u, 3), station frame, of a line camera's sub-pixel
    samples, through the lens's across-track distortion (:class:`LineCameraOptics`); the same
    for every line, so computed once per camera pose, optics and supersampling (the cache keys
    on the objects' identity and keeps them alive, so an id is never reused while cached)."""
    key = (id(truth.pose), id(truth.optics), ss_v, ss_u)
    hit = _LINE_DIRS.get(key)
    if hit is not None and hit[0] is truth.pose and hit[1] is truth.optics:
        return hit[2]
    if len(_LINE_DIRS) >= 32:
        _LINE_DIRS.clear()
    optics = truth.optics
    f = optics.focal_length_px
    v = np.arange(optics.pixels, dtype=float)
    sub_v = (np.arange(ss_v) + 0.5) / ss_v - 0.5
    sub_u = (np.arange(ss_u) + 0.5) / ss_u - 0.5
    vv = v[:, None, None] + sub_v[None, :, None] + 0 * sub_u[None, None, :]
    uu = 0 * v[:, None, None] + 0 * sub_v[None, :, None] + sub_u[None, None, :]
    dc = np.stack(
        [optics.undistort((vv - optics.principal_point_px) / f), uu / f, np.ones_like(vv)], -1
    )
    dc /= np.linalg.norm(dc, axis=-1, keepdims=True)
    dirs = dc @ truth.pose.rotation.T
    dirs.setflags(write=False)
    _LINE_DIRS[key] = (truth.pose, truth.optics, dirs)
    return dirs


@lru_cache(maxsize=8)
def _subpixel_dirs(intr: PinholeIntrinsics, dx: float, dy: float) -> np.ndarray:
    """Unit ray directions (H*W, 3), camera frame, through the sub-pixel offsets (dx, dy) of
    every pixel, undistorted through the lens (computed once per camera and offset)."""
    cols, rows = np.meshgrid(np.arange(intr.width) + dx, np.arange(intr.height) + dy)
    rays = intr.rays_at(cols, rows).reshape(-1, 3)
    dirs = rays / np.linalg.norm(rays, axis=1, keepdims=True)
    dirs.setflags(write=False)
    return dirs


# ------------------------------------------------------------------------------ scene choice
def plant_centre(family: str) -> tuple[float, float, float]:
    return (153.0, 120.0, 0.0) if family == "pushbroom" else (0.0, 0.0, 0.0)


def reference_rig_origin(family: str, sim) -> tuple[float, float, float]:
    ox, oy, oz = sim.scene_origin_mm
    c = plant_centre(family)
    return (c[0] + ox, c[1] + oy, c[2] + oz)


def build_scene(
    sim, family: str, gauge_origin_mm=(53.0, 20.0, 0.0), gauge_board_mm: float = 3.0
) -> Scene:
    """The scene named by the simulation config. The gauge is placed where the station config
    says it is (``calibration.gauge_origin_mm``), shifted by ``scene_origin_mm`` (which lets a
    test misplace it)."""
    ox, oy, oz = sim.scene_origin_mm
    if sim.scene == "gauge":
        g = gauge_origin_mm
        return gauge_scene((g[0] + ox, g[1] + oy, g[2] + oz), board_mm=gauge_board_mm)
    if sim.scene == "hemispheres":
        return hemisphere_scene(
            reference_rig_origin(family, sim), sim.hemisphere_count, sim.hemisphere_diameter_mm
        )
    if sim.scene == "white_panel":
        c = plant_centre(family)
        return white_panel_scene((c[0] + ox, c[1] + oy, c[2] + oz))
    if sim.scene == "empty":
        c = plant_centre(family)
        return plant_scene(c, leaves=1, seed=sim.seed).__class__()
    c = plant_centre(family)
    p = sim.plant
    return plant_scene(
        (c[0] + ox, c[1] + oy, c[2] + oz),
        leaves=p.leaves,
        seed=sim.seed,
        leaf_length_mm=p.leaf_length_mm,
        leaf_width_mm=p.leaf_width_mm,
        inclination_deg=p.inclination_deg,
        curvature_mm=p.curvature_mm,
        height_mm=p.height_mm,
        pot_diameter_mm=p.pot_diameter_mm,
    )


def line_camera_dn(
    rad: np.ndarray, wl_nm: np.ndarray, integration_ms: float, gain: float
) -> np.ndarray:
    """Expected (noise-free, dark-free) DN of a line/snapshot sensor from radiance."""
    return LINE_CAMERA_K * gain * integration_ms * rad * silicon_response(wl_nm)


__all__ = ["SimWorld", "LineCameraTruth", "build_scene", "merge", "line_camera_dn"]
