"""``preview`` stage: quick-look PNGs of a capture (three-band composite, colourised depth).

Needs no calibration, so it runs on every capture; the other stages may fail for lack of one.
Every picture is titled with the capture, the plant and the view, names its bands (true colour
when the camera has bands near 640/550/460 nm, else a named false-colour composite) and gives
depth a colour bar in mm (:mod:`processing.figures`).
Pushbroom: ``preview_rgb.png`` (lines down, pixels across) and ``preview_depth.png``.
Snapshot: one sheet of all views each, ``preview_rgb.png`` and ``preview_depth.png``.
"""

from __future__ import annotations

from processing.figures import (
    Caption,
    composite_bands,
    make_depth_figure,
    make_depth_sheet,
    make_scan_preview,
    make_view_sheet,
    save_figure,
)
from processing.preview import pseudo_rgb

from plantfuse_station.stages.pipeline import CaptureInputs, Products, register_stage


@register_stage("preview", uses=("cube", "wavelengths_nm", "depth", "views"))
def preview(inputs: CaptureInputs, products: Products) -> None:
    if inputs.family == "pushbroom":
        if inputs.cube is None or inputs.wavelengths_nm is None or len(inputs.cube) == 0:
            raise ValueError("capture has no hyperspectral lines to preview")
        caption = Caption(inputs.capture_id, inputs.plant_id, family="pushbroom")
        idx, nm, true = composite_bands(inputs.wavelengths_nm)
        rgb = pseudo_rgb(inputs.cube, inputs.wavelengths_nm, bands=idx)
        products.add_file(
            "preview_rgb",
            save_figure(
                make_scan_preview(rgb, nm, true, caption), products.path("preview_rgb.png")
            ),
        )
        if inputs.depth is not None:
            frames = inputs.depth.frames_averaged
            what = f"depth frame (mean of {frames} frames)" if frames > 1 else "depth frame"
            products.add_file(
                "preview_depth",
                save_figure(
                    make_depth_figure(inputs.depth.depth_mm, what, caption, "ToF camera"),
                    products.path("preview_depth.png"),
                ),
            )
        products.metrics["preview_lines"] = int(len(inputs.cube))
        return
    if not inputs.views:
        raise ValueError("capture has no snapshot views to preview")
    caption = Caption(
        inputs.capture_id, inputs.plant_id, None, len(inputs.views), family="snapshot"
    )
    wl = inputs.views[0].spectral.wavelengths_nm
    idx, nm, true = composite_bands(wl)
    images = [
        pseudo_rgb(v.spectral.cube, v.spectral.wavelengths_nm, bands=idx) for v in inputs.views
    ]
    angles = [float(v.angle_deg) for v in inputs.views]
    products.add_file(
        "preview_rgb",
        save_figure(
            make_view_sheet(images, nm, true, caption, angles), products.path("preview_rgb.png")
        ),
    )
    products.add_file(
        "preview_depth",
        save_figure(
            make_depth_sheet([v.rgbd.depth_mm for v in inputs.views], caption, angles_deg=angles),
            products.path("preview_depth.png"),
        ),
    )
    products.metrics["preview_views"] = len(inputs.views)
