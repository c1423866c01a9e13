"""Leaf area of the generator's blades (flat, cupped 8 mm, cupped and arched 12 mm) at 0-70 deg,
ray-cast exactly by the small test station's ToF (2.6 mm pixels at 700 mm; tests/leaf_render.py):
``leaf_surface(...).area_mm2`` on the leaf's points as an unorganised set (the multiview path),
and the per-pixel footprint on the fitted surface (``processing.traits.fitted_pixel_areas``, the
organised path the traits stage uses), mean and worst over five azimuths. The truth is the mesh's
own area, part of which a steep cupped blade hides from the camera (not separated here).

    PYTHONPATH=$PWD python3 benchmarks/leaf_surface_synthetic.py
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from leaf_render import blade, mesh_area, render  # noqa: E402
from processing.leaf_surface import leaf_surface  # noqa: E402
from processing.traits import fitted_pixel_areas  # noqa: E402

FX = 274.0


def main() -> None:
    print("cupping_mm arch_mm incl_deg | unorganised mean/worst % | per-pixel mean/worst %")
    for cup, arch in ((0.0, 0.0), (8.0, 0.0), (8.0, 12.0)):
        for incl in (0.0, 30.0, 50.0, 60.0, 70.0):
            uo, pp = [], []
            for az in (0.0, 20.0, 45.0, 70.0, 110.0):
                v, t = blade(80.0, 40.0, cup, arch, incl, az)
                pts, ids = render([(v, t)], fx=FX)
                mask = ids == 0
                p = pts[mask]
                s = leaf_surface(p)
                normals = np.zeros(pts.shape)
                normals[mask] = s.normals_at(p)
                area = mesh_area(v, t)
                uo.append(100 * (s.area_mm2 / area - 1))
                per = fitted_pixel_areas(
                    np.where(mask[..., None], pts, np.nan), mask, normals, FX, FX
                )
                pp.append(100 * (per.sum() / area - 1))
            print(
                f"{cup:4.0f} {arch:4.0f} {incl:4.0f} | {np.mean(uo):+6.2f} {np.max(np.abs(uo)):5.2f} | "
                f"{np.mean(pp):+6.2f} {np.max(np.abs(pp)):5.2f}",
                flush=True,
            )


if __name__ == "__main__":
    main()
