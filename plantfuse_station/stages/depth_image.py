"""The depth frame a pushbroom head's cloud was fused from, for the ``traits`` stage.

:func:`processing.traits.leaf_traits` measures the depth pixels on a leaf that the line camera
missed from it (``depth_mm``); a one-head station and every head of a several-head station
(:mod:`plantfuse_station.stages.heads_traits`) hand it their own frame.
"""

from __future__ import annotations

import numpy as np

from plantfuse_station.stages.pipeline import CaptureInputs
from processing.cloud import SpectralCloud

__all__ = ["head_depth_image"]


def head_depth_image(inputs: CaptureInputs, cloud: SpectralCloud) -> np.ndarray | None:
    """The depth frame of ``inputs`` (a head's own inputs on a several-head station) when
    ``cloud`` was fused from it (its lattice and intrinsics' shape); None otherwise."""
    depth = inputs.depth
    if inputs.family != "pushbroom" or depth is None:
        return None
    image = np.asarray(depth.depth_mm)
    intr = cloud.depth_intrinsics
    lattice = None if intr is None else (intr.height, intr.width)
    if cloud.grid_shape is None or image.shape != tuple(cloud.grid_shape) or lattice != image.shape:
        return None
    return image
