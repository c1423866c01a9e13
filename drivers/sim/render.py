"""Ray casting and shading of the simulated world.

Rays are cast with Open3D's Embree-backed :class:`open3d.t.geometry.RaycastingScene` in the
platform frame (the carrier pose maps station rays into it). Each hit is shaded by every lamp
(a point source with inverse-square fall-off, cast shadows) through the Cook-Torrance BRDF of
:mod:`.brdf`. Because spectra enter linearly, shading returns per-lamp *coefficients* on a small
basis of spectra (one per material spectrum, plus a flat one for the specular lobe); a camera
turns them into digital numbers with one matrix product per lamp. Supersampling averages
coefficients, so edges (chessboard corners, leaf margins) are anti-aliased at almost no cost.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import open3d as o3d

from drivers.geometry import Pose

from .brdf import cook_torrance_factors
from .scene import Scene
from .spectra import SPECTRA, blackbody_shape

if TYPE_CHECKING:
    from threadpoolctl import ThreadpoolController

RADIANT_EFFICIENCY = 0.15  # fraction of electrical power radiated in 400-1000 nm by a halogen lamp


@dataclass
class Lamp:
    name: str
    position_mm: np.ndarray  # station frame
    power_w: float
    temperature_k: float = 3000.0
    on: bool = False
    on_since: float | None = None  # sim time of the last switch-on (None: warmed up long ago)
    hours_on: float = (
        0.0  # on-time accumulated in this simulation (h), before the current switch-on
    )
    behaviour: Any = None  # drivers.sim.imperfections.LampBehaviour (None: a constant source)

    def switch(self, on: bool, t: float) -> None:
        """Switch at sim time ``t``, keeping the warm-up and on-time bookkeeping."""
        if on and not self.on:
            self.on_since = t
        elif not on and self.on and self.on_since is not None:
            self.hours_on += max(0.0, t - self.on_since) / 3600.0
        self.on = bool(on)

    def output(self, t0: float | None = None, t1: float | None = None) -> float:
        """Output relative to a steady new lamp over the exposure [t0, t1] (1 without a behaviour
        or a time)."""
        if self.behaviour is None or t0 is None:
            return 1.0
        t1 = t0 if t1 is None else t1
        hours = self.hours_on + (
            max(0.0, t0 - self.on_since) / 3600.0 if self.on_since is not None else 0.0
        )
        return self.behaviour.output(t0, t1, self.on_since, hours)

    @property
    def intensity_w_sr(self) -> float:
        return self.power_w * RADIANT_EFFICIENCY / (4 * np.pi)

    def spectrum(self, wl_nm: np.ndarray) -> np.ndarray:
        return blackbody_shape(wl_nm, self.temperature_k)


@dataclass
class Hits:
    hit: np.ndarray  # (N,) bool
    t: np.ndarray  # (N,) ray parameter (mm along a unit direction)
    point: np.ndarray  # (N, 3) platform frame
    normal: np.ndarray  # (N, 3) platform frame, facing the ray origin
    obj: np.ndarray  # (N,) object index, -1 for a miss


def _square_wave_box(t: np.ndarray, width: np.ndarray) -> np.ndarray:
    """Box-filtered square wave (+1 on [0,1), -1 on [1,2), period 2) of ``width`` at ``t``."""

    def antiderivative(x: np.ndarray) -> np.ndarray:
        m = np.mod(x, 2.0)
        return 1.0 - np.abs(m - 1.0)

    w = np.maximum(width, 1e-6)
    filt = (antiderivative(t + w / 2) - antiderivative(t - w / 2)) / w
    point = np.where(np.mod(np.floor(t), 2.0) == 0, 1.0, -1.0)
    return np.where(width > 1e-6, filt, point)


class Raycaster:
    """Ray caster and shader over one :class:`Scene` (platform frame)."""

    def __init__(self, scene: Scene) -> None:
        self.scene = scene
        self._rc = o3d.t.geometry.RaycastingScene()
        self.basis = scene.spectra_names() + ["flat"]
        self._basis_index = {n: i for i, n in enumerate(self.basis)}
        self._tri_offset: list[int] = []
        for obj in scene.objects:
            mesh = o3d.t.geometry.TriangleMesh()
            mesh.vertex.positions = o3d.core.Tensor(obj.vertices.astype(np.float32))  # type: ignore[call-overload]  # open3d's stub wrongly requires dtype and device
            mesh.triangle.indices = o3d.core.Tensor(obj.triangles.astype(np.int32))  # type: ignore[call-overload]  # open3d's stub wrongly requires dtype and device
            self._rc.add_triangles(mesh)
        n = len(scene.objects)
        mats = [o.material for o in scene.objects]
        self._kd = np.array([m.kd for m in mats] + [0.0])
        self._ks = np.array([m.ks for m in mats] + [0.0])
        self._rough = np.array([m.roughness for m in mats] + [1.0])
        self._f0 = np.array([m.f0 for m in mats] + [0.04])
        self._white = np.array(
            [self._basis_index[m.checker.white if m.checker else m.spectrum] for m in mats] + [0]
        )
        self._black = np.array(
            [self._basis_index[m.checker.black if m.checker else m.spectrum] for m in mats] + [0]
        )
        self._checker_objs = [i for i, m in enumerate(mats) if m.checker is not None]
        self.is_plant = np.array([o.is_plant for o in scene.objects] + [False])
        self.leaf_id = np.array([o.leaf_id for o in scene.objects] + [-1])
        self._n_obj = n

    # ------------------------------------------------------------------ geometry
    def cast(self, origins: np.ndarray, dirs: np.ndarray) -> Hits:
        """Cast rays (platform frame; ``dirs`` unit) and return the hits."""
        origins = np.broadcast_to(origins, dirs.shape)
        rays = np.concatenate([origins, dirs], axis=-1).astype(np.float32).reshape(-1, 6)
        ans = self._rc.cast_rays(o3d.core.Tensor(rays))  # type: ignore[call-overload]  # open3d's stub wrongly requires dtype and device
        t = ans["t_hit"].numpy().astype(float)
        hit = np.isfinite(t)
        gid = ans["geometry_ids"].numpy().astype(np.int64)
        obj = np.where(hit, gid, -1)
        o = origins.reshape(-1, 3)
        d = dirs.reshape(-1, 3)
        tt = np.where(hit, t, 0.0)
        point = o + d * tt[:, None]
        normal = ans["primitive_normals"].numpy().astype(float)
        smooth = [i for i, ob in enumerate(self.scene.objects) if ob.vertex_normals is not None]
        if smooth:
            prim = ans["primitive_ids"].numpy().astype(np.int64)
            uv = ans["primitive_uvs"].numpy().astype(float)
            for i in smooth:
                sel = obj == i
                if sel.any():
                    ob = self.scene.objects[i]
                    tri = ob.triangles[prim[sel]]
                    vn = ob.vertex_normals
                    assert vn is not None  # ``smooth`` holds only objects with vertex normals
                    u, v = uv[sel, 0], uv[sel, 1]
                    n = (
                        (1 - u - v)[:, None] * vn[tri[:, 0]]
                        + u[:, None] * vn[tri[:, 1]]
                        + v[:, None] * vn[tri[:, 2]]
                    )
                    normal[sel] = n / np.linalg.norm(n, axis=1, keepdims=True)
        flip = np.einsum("ij,ij->i", normal, d) > 0
        normal[flip] *= -1
        normal[~hit] = 0.0
        return Hits(hit, np.where(hit, t, np.inf), point, normal, obj)

    def occluded(self, points: np.ndarray, normals: np.ndarray, target: np.ndarray) -> np.ndarray:
        """True where the segment from each point toward ``target`` hits something first."""
        start = points + normals * 0.05
        vec = target - start
        dist = np.linalg.norm(vec, axis=1)
        d = vec / dist[:, None]
        rays = np.concatenate([start, d], axis=1).astype(np.float32)
        t = self._rc.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()  # type: ignore[call-overload]  # open3d's stub wrongly requires dtype and device
        return t < dist * 0.999

    # ------------------------------------------------------------------ appearance
    def checker_weight(self, hits: Hits, footprint_mm: np.ndarray) -> np.ndarray:
        """Fraction of each sample's footprint that is the white of its chessboard (1 for
        objects without one). ``footprint_mm`` is the side of a square footprint per sample
        (scalar or (N,)), or (N, 2) extents along the platform's x and y axes for a footprint
        stretched along the scan (a pushbroom pixel: slit width plus motion during exposure)."""
        w = np.ones(len(hits.obj))
        fp_all = np.asarray(footprint_mm, float)
        for i in self._checker_objs:
            sel = hits.obj == i
            if not sel.any():
                continue
            ch = self.scene.objects[i].material.checker
            assert ch is not None
            local = ch.frame.inverse().apply(hits.point[sel])
            if fp_all.ndim == 2:
                ext = fp_all[sel] @ np.abs(
                    ch.frame.rotation[:2, :2]
                )  # platform-axis extents -> local
                fx, fy = ext[:, 0] / ch.square_mm, ext[:, 1] / ch.square_mm
            else:
                fx = fy = np.broadcast_to(fp_all, hits.obj.shape)[sel] / ch.square_mm
            sx = _square_wave_box(local[:, 0] / ch.square_mm, fx)
            sy = _square_wave_box(local[:, 1] / ch.square_mm, fy)
            w[sel] = 0.5 * (1.0 + sx * sy)
        return w

    def albedo_at(
        self, hits: Hits, wl_nm: np.ndarray, footprint_mm: np.ndarray | float = 0.0
    ) -> np.ndarray:
        """Diffuse albedo spectra (N, bands) of the hit surfaces (zero for misses)."""
        wl = np.atleast_1d(np.asarray(wl_nm, float))
        basis = np.stack([SPECTRA[n](wl) if n != "flat" else np.ones_like(wl) for n in self.basis])
        obj = np.where(hits.hit, hits.obj, self._n_obj)
        w = self.checker_weight(hits, np.asarray(footprint_mm, float))
        out = w[:, None] * basis[self._white[obj]] + (1 - w)[:, None] * basis[self._black[obj]]
        out[~hits.hit] = 0.0
        return out

    def shade(
        self,
        hits: Hits,
        view_origin: np.ndarray,
        lamps: list[tuple[np.ndarray, float]],
        footprint_mm: np.ndarray | float,
        shadows: bool = True,
    ) -> np.ndarray:
        """Radiance coefficients (lamps, N, basis): radiance at wavelength l of sample i is
        ``sum_j lamp_spectrum_j(l) * C[j, i, :] @ basis(l)`` (W sr^-1 m^-2 per unit spectrum).

        ``lamps`` are (position in the platform frame, radiant intensity W/sr) of lamps that are on.
        """
        n = len(hits.obj)
        k = len(self.basis)
        out = np.zeros((len(lamps), n, k))
        idx = np.flatnonzero(hits.hit)
        if len(idx) == 0 or not lamps:
            return out
        p, nrm, ob = hits.point[idx], hits.normal[idx], hits.obj[idx]
        to_view = view_origin - p if np.ndim(view_origin) == 1 else view_origin[idx] - p
        to_view /= np.linalg.norm(to_view, axis=1, keepdims=True)
        w = self.checker_weight(hits, np.asarray(footprint_mm, float))[idx]
        for j, (lamp_pos, intensity) in enumerate(lamps):
            vec = lamp_pos - p
            d_mm = np.linalg.norm(vec, axis=1)
            to_light = vec / d_mm[:, None]
            cos_i = np.einsum("ij,ij->i", nrm, to_light)
            irr = intensity * np.clip(cos_i, 0.0, None) / (d_mm / 1000.0) ** 2
            if shadows:
                lit = cos_i > 0
                if lit.any():
                    sub = np.flatnonzero(lit)
                    blocked = self.occluded(p[sub], nrm[sub], lamp_pos)
                    irr[sub[blocked]] = 0.0
            diff, spec = cook_torrance_factors(
                nrm, to_light, to_view, self._rough[ob], self._f0[ob]
            )
            dcoef = irr * self._kd[ob] * diff
            rows = idx  # distinct samples: a fancy-indexed += adds each once (no np.add.at needed)
            out[j, rows, self._white[ob]] += dcoef * w
            out[j, rows, self._black[ob]] += dcoef * (1 - w)
            out[j, rows, k - 1] += irr * self._ks[ob] * spec
        return out

    def spectral_basis(self, wl_nm: np.ndarray) -> np.ndarray:
        """The scene's basis spectra (K, bands) at ``wl_nm``; read-only, computed once per
        wavelength grid (a camera asks for the same grid every line, and a spectrum is a
        function of its name alone)."""
        wl = np.asarray(wl_nm, float)
        cache: dict[bytes, np.ndarray] = self.__dict__.setdefault("_basis_cache", {})
        key = wl.tobytes()
        basis = cache.get(key)
        if basis is None:
            basis = np.stack(
                [SPECTRA[n](wl) if n != "flat" else np.ones_like(wl) for n in self.basis]
            )
            basis.setflags(write=False)
            if len(cache) >= 16:
                cache.clear()
            cache[key] = basis
        return basis


def to_platform(carrier: Pose, points_station: np.ndarray) -> np.ndarray:
    return carrier.inverse().apply(points_station)


def dirs_to_platform(carrier: Pose, dirs_station: np.ndarray) -> np.ndarray:
    return np.asarray(dirs_station) @ carrier.rotation  # R^T applied to row vectors


_blas: ThreadpoolController | None = None


def _single_threaded_blas():
    """A context that runs BLAS on one thread. The products here are tiny (pixels x a dozen
    basis spectra x bands); OpenBLAS's thread hand-off costs 10-20x the product itself on a
    busy 2-core machine (measured 7.7 ms against 0.45 ms for 782 x 12 x 582)."""
    global _blas
    if _blas is None:
        from threadpoolctl import ThreadpoolController

        _blas = ThreadpoolController()
    return _blas.limit(limits=1, user_api="blas")


def radiance(coef: np.ndarray, lamp_spectra: np.ndarray, basis: np.ndarray) -> np.ndarray:
    """Spectral radiance (N, bands) from shading coefficients (lamps, N, K), lamp spectra
    (lamps, bands) and the spectral basis (K, bands): one matrix product over all lamps."""
    n_lamps, n, k = coef.shape
    if n_lamps == 0:
        return np.zeros((n, basis.shape[1]), np.float32)
    stacked = (
        (lamp_spectra[:, None, :] * basis[None, :, :]).reshape(n_lamps * k, -1).astype(np.float32)
    )
    flat = np.ascontiguousarray(coef.transpose(1, 0, 2).reshape(n, n_lamps * k), dtype=np.float32)
    with _single_threaded_blas():
        return flat @ stacked
