"""``preview`` stage: quick-look PNGs of a capture (pseudo-RGB cube, colourised depth).

Needs no calibration, so it runs on every capture; the other stages may fail for lack of one.
Pushbroom: ``preview_rgb.png`` (lines down, pixels across) and ``preview_depth.png``.
Snapshot: per view ``preview_view{NN}_rgb.png`` (bands nearest 640/550/460 nm of the 650-950 nm
camera, i.e. its first bands) and ``preview_view{NN}_depth.png``.
"""

from __future__ import annotations

import cv2
import numpy as np

from processing.preview import colorize_depth, pseudo_rgb

from plantfuse_station.stages.pipeline import CaptureInputs, Products, register_stage


def _write_png(products: Products, key: str, name: str, rgb: np.ndarray) -> None:
    path = products.path(name)
    if not cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
        raise OSError(f"cannot write {path}")
    products.add_file(key, path)


@register_stage("preview", uses=("cube", "wavelengths_nm", "depth", "views"))
def preview(inputs: CaptureInputs, products: Products) -> None:
    if inputs.family == "pushbroom":
        if inputs.cube is None or inputs.wavelengths_nm is None or len(inputs.cube) == 0:
            raise ValueError("capture has no hyperspectral lines to preview")
        _write_png(products, "preview_rgb", "preview_rgb.png", pseudo_rgb(inputs.cube, inputs.wavelengths_nm))
        if inputs.depth is not None:
            _write_png(products, "preview_depth", "preview_depth.png", colorize_depth(inputs.depth.depth_mm))
        products.metrics["preview_lines"] = int(len(inputs.cube))
        return
    if not inputs.views:
        raise ValueError("capture has no snapshot views to preview")
    for k, view in enumerate(inputs.views):
        cube = view.spectral.cube
        _write_png(products, f"preview_view{k:02d}_rgb", f"preview_view{k:02d}_rgb.png",
                   pseudo_rgb(cube, view.spectral.wavelengths_nm))
        _write_png(products, f"preview_view{k:02d}_depth", f"preview_view{k:02d}_depth.png",
                   colorize_depth(view.rgbd.depth_mm))
    products.metrics["preview_views"] = len(inputs.views)
