"""Test-only pipeline stages for the reprocessing tests (imported on the workers with
``stage_modules=["reprocess_stages"]``).

``reprocess_summary`` writes a small deterministic product (per-band statistics of the cube as
``.npy`` and JSON) and nested metrics, so the index's trait columns have something to show.
``reprocess_warn`` succeeds with a stage warning.
``reprocess_hang`` writes half a product and, for the plant named in ``$REPROCESS_TEST_HANG_PLANT``,
drops a marker file (``$REPROCESS_TEST_HANG_MARKER``) and sleeps: the kill test SIGKILLs the run
there, in the middle of a product. ``reprocess_crash`` kills its own worker process.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np

from plantfuse_station.stages.pipeline import CaptureInputs, Products, register_stage


@register_stage("reprocess_summary")
def summary(inputs: CaptureInputs, products: Products) -> None:
    if inputs.cube is None or len(inputs.cube) == 0:
        raise ValueError("capture has no hyperspectral lines")
    mean = np.zeros(inputs.cube.shape[2])
    for start in range(0, len(inputs.cube), 16):  # streamed, as a real stage must
        mean += np.asarray(inputs.cube[start : start + 16], float).sum(axis=(0, 1))
    mean /= inputs.cube.shape[0] * inputs.cube.shape[1]
    valid = float(np.isfinite(inputs.depth.depth_mm).mean()) if inputs.depth is not None else 0.0
    np.save(products.path("band_mean.npy"), mean.astype(np.float32))
    products.add_file("band_mean", products.path("band_mean.npy"))
    products.path("summary.json").write_text(
        json.dumps({"lines": len(inputs.cube), "band_mean": mean.tolist()}, sort_keys=True) + "\n"
    )
    products.add_file("summary", products.path("summary.json"))
    products.metrics["traits"] = {
        "lines": int(len(inputs.cube)),
        "band_mean_dn": np.float32(mean.mean()),
        "depth_valid_fraction": valid,
        "focal_length_px": None
        if inputs.calibration is None
        else inputs.calibration.pushbroom("test").focal_length_px,
        "bands": [
            {"nm": float(w), "mean_dn": float(m)}
            for w, m in zip(inputs.wavelengths_nm[:2], mean[:2])
        ],
    }


@register_stage("reprocess_warn")
def warn(inputs: CaptureInputs, products: Products) -> None:
    """Succeeds with a warning (as the registration stage does when a camera seems to have moved)."""
    products.warn("reprocess_warn", f"check plant {inputs.plant_id}")


@register_stage("reprocess_crash")
def crash(inputs: CaptureInputs, products: Products) -> None:
    """Kills its worker process outright (as the kernel's OOM killer would) for the plant named
    in ``$REPROCESS_TEST_CRASH_PLANT``."""
    if inputs.plant_id and inputs.plant_id == os.environ.get("REPROCESS_TEST_CRASH_PLANT"):
        os.kill(os.getpid(), 9)


@register_stage("reprocess_hang")
def hang(inputs: CaptureInputs, products: Products) -> None:
    products.path("first_half.bin").write_bytes(b"\0" * 4096)
    if inputs.plant_id and inputs.plant_id == os.environ.get("REPROCESS_TEST_HANG_PLANT"):
        Path(os.environ["REPROCESS_TEST_HANG_MARKER"]).write_text(str(os.getpid()))
        time.sleep(120)  # killed here
    products.path("second_half.bin").write_bytes(b"\1" * 4096)
