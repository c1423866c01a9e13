"""Test helper: a small organised spectral cloud of two leaves, one over the other, as a depth
sensor looking down sees them (no simulator: the unit tests of the plant model and its page)."""

from __future__ import annotations

import numpy as np

from drivers.geometry import PinholeIntrinsics
from processing.cloud import SpectralCloud

W, H, FX = 96, 80, 120.0
BANDS = 12


def two_leaves(bands: int = BANDS, heads: bool = False) -> SpectralCloud:
    """Depth frame cloud (``frame`` "depth", +Z along the view) of a floor at 700 mm and two
    elliptic leaves at 600 mm (label 0) and 590 mm (label 1, partly over leaf 0), 10 mm apart in
    depth where they overlap: a face joining them would be a bridge. Spectra rise with the band
    on the leaves (NDVI > 0) and are flat on the floor; ``plant`` marks the leaves.
    ``heads``: the right half of the image carries ``head`` 1."""
    intr = PinholeIntrinsics(W, H, FX, FX, (W - 1) / 2, (H - 1) / 2)
    rays = intr.pixel_rays()
    r, c = np.mgrid[0:H, 0:W]
    z = np.full((H, W), 700.0)
    lab = np.full((H, W), -1)
    in0 = ((c - 38) / 22.0) ** 2 + ((r - 40) / 15.0) ** 2 <= 1
    in1 = ((c - 60) / 20.0) ** 2 + ((r - 38) / 14.0) ** 2 <= 1
    z[in0] = 600.0 + 0.1 * (c[in0] - 38)  # gently tilted
    lab[in0] = 0
    z[in1] = 590.0
    lab[in1] = 1
    pts = (rays * z[..., None]).reshape(-1, 3)
    wl = np.linspace(450.0, 950.0, bands)
    leaf = lab.ravel() >= 0
    spectra = np.where(
        leaf[:, None], 200.0 + 800.0 * (wl[None, :] > 700.0), 400.0 + 0 * wl[None, :]
    ).astype(np.float32)
    spectra += np.arange(len(pts))[:, None].astype(np.float32) % 7  # distinct values per vertex
    cloud = SpectralCloud(
        pts,
        spectra,
        wl,
        grid_index=np.stack([r.ravel(), c.ravel()], 1),
        grid_shape=(H, W),
        frame="depth",
        depth_intrinsics=intr,
        attributes={"plant": leaf, "leaf_id": lab.ravel().astype(np.int64)},
    )
    if heads:
        cloud.attributes["head"] = (c.ravel() >= W // 2).astype(np.int64)
    return cloud
