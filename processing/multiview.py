"""Multiview fusion of the snapshot station (001_..., Fig. 3A: "with the fusion of multiview point
clouds and the mapping of corrected multispectral textures, the 3D multispectral point cloud
model was constructed").

Each view's cloud (station frame, taken with the holder at its angle) is brought into the holder
frame by the inverse holder rotation (the initial pose), then refined by point-to-plane ICP
(Open3D ``registration_icp``) against the views merged so far. Points of all views are binned in
a voxel grid in the holder frame: a voxel seen by several views is one surface patch, its
spectrum is the mean of the views' voxel means, and the spread between views is the RMS spectral
distance between each pair of views' spectra (the paper's Eq. 5 distance; it reports the mean
distance and the range).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from drivers.geometry import Pose

from .cloud import SpectralCloud

__all__ = ["holder_pose", "MultiviewResult", "merge_views", "view_spread"]


def holder_pose(
    angle_deg: float,
    axis_point_mm: np.ndarray,
    axis_direction: np.ndarray | tuple[float, float, float] = (0.0, 0.0, 1.0),
) -> Pose:
    """Holder -> station at holder angle ``angle_deg`` (rotation by the angle about the axis
    through ``axis_point_mm``, right-handed about ``axis_direction``)."""
    from scipy.spatial.transform import Rotation

    d = np.asarray(axis_direction, float)
    d = d / np.linalg.norm(d)
    r = Rotation.from_rotvec(np.radians(angle_deg) * d).as_matrix()
    c = np.asarray(axis_point_mm, float)
    return Pose(r, c - r @ c)


@dataclass
class MultiviewResult:
    cloud: SpectralCloud  # merged, holder frame: one point per voxel
    view_poses: list[Pose]  # per view: station (at that view) -> holder, after ICP
    icp_fitness: list[float]
    icp_rmse_mm: list[float]
    spread: dict[str, float] = field(default_factory=dict)
    voxel_views: np.ndarray | None = None  # (V,) number of views per merged voxel


def _icp(
    source: np.ndarray,
    target: np.ndarray,
    init: np.ndarray,
    max_dist_mm: float,
    normal_radius_mm: float,
) -> tuple[np.ndarray, float, float]:
    import open3d as o3d

    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(source))
    tgt = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(target))
    tgt.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=normal_radius_mm, max_nn=30))
    res = o3d.pipelines.registration.registration_icp(
        src,
        tgt,
        max_dist_mm,
        init,
        o3d.pipelines.registration.TransformationEstimationPointToPlane(),
        o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=40),
    )
    return np.asarray(res.transformation), float(res.fitness), float(res.inlier_rmse)


def _voxel_keys(points: np.ndarray, voxel_mm: float) -> np.ndarray:
    """One integer per voxel of a fixed grid (origin at 0 of the holder frame); the offset keeps
    indices of any plausible scene (+-1000 km) positive."""
    q = np.floor(points / voxel_mm).astype(np.int64) + 1_000_000
    return (q[:, 0] * 2_000_003 + q[:, 1]) * 2_000_003 + q[:, 2]


def view_spread(
    keys_per_view: list[np.ndarray], spectra_per_view: list[np.ndarray], min_views: int = 2
) -> dict[str, float]:
    """Mean and mean range of the pairwise RMS spectral distance between views of the same voxel
    (keys), over voxels seen by at least ``min_views`` views (NaN spectra ignored)."""
    per_view = []
    for keys, spec in zip(keys_per_view, spectra_per_view):
        ok = np.all(np.isfinite(spec), axis=1)
        u, inv = np.unique(keys[ok], return_inverse=True)
        s = np.zeros((len(u), spec.shape[1]))
        np.add.at(s, inv, spec[ok])
        s /= np.bincount(inv, minlength=len(u))[:, None]
        per_view.append((u, s))
    allkeys = (
        np.unique(np.concatenate([u for u, _ in per_view])) if per_view else np.zeros(0, np.int64)
    )
    nb = spectra_per_view[0].shape[1] if spectra_per_view else 0
    stack = np.full((len(per_view), len(allkeys), nb), np.nan)
    for i, (u, s) in enumerate(per_view):
        stack[i, np.searchsorted(allkeys, u)] = s
    seen = np.isfinite(stack[..., 0])
    multi = seen.sum(0) >= min_views
    st = stack[:, multi]
    dists, ranges = [], []
    n = len(per_view)
    pair_d = []
    for i in range(n):
        for j in range(i + 1, n):
            d = np.sqrt(np.mean((st[i] - st[j]) ** 2, axis=1))
            pair_d.append(d)
    if pair_d and st.shape[1]:
        pd = np.stack(pair_d)  # (pairs, voxels), NaN where a view is missing
        with np.errstate(all="ignore"):
            dists = np.nanmean(pd, axis=0)
            ranges = np.nanmax(pd, axis=0)
        return {
            "voxels_multi_view": int(multi.sum()),
            "mean_distance": float(np.nanmean(dists)),
            "mean_max_distance": float(np.nanmean(ranges)),
            "median_distance": float(np.nanmedian(dists)),
        }
    return {
        "voxels_multi_view": 0,
        "mean_distance": float("nan"),
        "mean_max_distance": float("nan"),
        "median_distance": float("nan"),
    }


def merge_views(
    clouds: list[SpectralCloud],
    angles_deg: list[float],
    axis_point_mm: np.ndarray,
    axis_direction: np.ndarray | tuple[float, float, float] = (0.0, 0.0, 1.0),
    voxel_mm: float = 3.0,
    icp: bool = True,
    icp_max_dist_mm: float = 6.0,
    use: list[np.ndarray] | None = None,
) -> MultiviewResult:
    """Merge per-view clouds (station frame) into one holder-frame model (see module doc).
    ``use`` (per view, bool (N,)) selects the points that take part (e.g. plant, unflagged)."""
    if len(clouds) != len(angles_deg):
        raise ValueError(f"{len(clouds)} clouds but {len(angles_deg)} holder angles")
    if not clouds:
        raise ValueError("no views to merge")
    nb = clouds[0].spectra.shape[1]
    if any(c.spectra.shape[1] != nb for c in clouds):
        raise ValueError("views have different band counts")
    poses, fit, rmse = [], [], []
    pts_h: list[np.ndarray] = []
    model = None
    for k, (c, a) in enumerate(zip(clouds, angles_deg)):
        sel = np.ones(len(c), bool) if use is None else np.asarray(use[k], bool)
        init = holder_pose(a, axis_point_mm, axis_direction).inverse()  # station -> holder
        p = init.apply(c.points_mm)
        pose = init
        if icp and model is not None and sel.sum() >= 30:
            t, f, r = _icp(p[sel], model, np.eye(4), icp_max_dist_mm, 3 * voxel_mm)
            delta = Pose(t[:3, :3], t[:3, 3])
            p = delta.apply(p)
            pose = delta.compose(init)
            fit.append(f)
            rmse.append(r)
        else:
            fit.append(float("nan"))
            rmse.append(float("nan"))
        poses.append(pose)
        pts_h.append(p)
        model = p[sel] if model is None else np.vstack([model, p[sel]])
    keys = [_voxel_keys(p, voxel_mm) for p in pts_h]
    specs = [
        np.where((np.ones(len(c), bool) if use is None else use[k])[:, None], c.spectra, np.nan)
        for k, c in enumerate(clouds)
    ]
    spread = view_spread(keys, specs)
    # merged model: mean of per-view voxel means, position the mean point
    k_all = np.concatenate([kk[np.all(np.isfinite(s), 1)] for kk, s in zip(keys, specs)])
    view_ids = np.concatenate(
        [np.full(int(np.all(np.isfinite(s), 1).sum()), i) for i, s in enumerate(specs)]
    )
    p_all = np.concatenate([p[np.all(np.isfinite(s), 1)] for p, s in zip(pts_h, specs)])
    s_all = np.concatenate([s[np.all(np.isfinite(s), 1)] for s in specs])
    u, inv = np.unique(k_all, return_inverse=True)
    # per (voxel, view) means first, so a view with many points in a voxel does not dominate
    pair = inv * len(clouds) + view_ids
    up, pinv = np.unique(pair, return_inverse=True)
    cnt = np.bincount(pinv, minlength=len(up)).astype(float)
    ps = np.zeros((len(up), 3))
    ss = np.zeros((len(up), nb))
    np.add.at(ps, pinv, p_all)
    np.add.at(ss, pinv, s_all)
    ps /= cnt[:, None]
    ss /= cnt[:, None]
    vox = up // len(clouds)
    nv = np.bincount(vox, minlength=len(u)).astype(float)
    mp = np.zeros((len(u), 3))
    ms = np.zeros((len(u), nb))
    np.add.at(mp, vox, ps)
    np.add.at(ms, vox, ss)
    mp /= np.maximum(nv, 1)[:, None]
    ms /= np.maximum(nv, 1)[:, None]
    merged = SpectralCloud(
        mp,
        ms.astype(np.float32),
        clouds[0].wavelengths_nm,
        quantity=clouds[0].quantity,
        view_id=-1,
        attributes={"views": nv.astype(np.int16)},
        frame="holder",
        meta={"voxel_mm": voxel_mm, "views": len(clouds)},
    )
    return MultiviewResult(merged, poses, fit, rmse, spread, nv.astype(int))
