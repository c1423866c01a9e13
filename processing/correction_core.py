"""The per-point arithmetic of the reflectance correction shared by the three-step path
(:func:`processing.correction.correct_cloud`) and the one-pass path
(:func:`processing.correction_image.correct_image`): the flag bits, the bounds, the predictor
protocol, the reference floor and the blockwise reflectance (001_..., "ANN modeling":
``reflectance = (DN - dark) / t / reference x rho``). A module of its own so that the two
paths import it and not each other.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

__all__ = [
    "FLAG_NEGATIVE",
    "FLAG_NEAR_ZERO",
    "FLAG_ABOVE_BOUND",
    "FLAG_NO_REFERENCE",
    "FLAG_SATURATED",
    "FLAG_EDGE",
    "FLAG_SHADOW",
    "FLAG_NORMAL",
    "FLAG_NAMES",
    "CorrectionBounds",
    "ReferencePredictor",
    "reference_floor",
    "reflectance_block",
]

FLAG_NEGATIVE = 1  # reflectance < 0 (plant signal below dark)
FLAG_NEAR_ZERO = 2  # 0 <= reflectance < bounds.near_zero
FLAG_ABOVE_BOUND = 4  # reflectance > bounds.upper (specular highlight, model error)
FLAG_NO_REFERENCE = (
    8  # no features (no normal) or predicted reference below bounds.min_reference_fraction
)
FLAG_SATURATED = 16  # the plant DN was at full scale
FLAG_EDGE = 32  # near another surface, off its own plane, or a margin pixel reading unlike its leaf
FLAG_SHADOW = 64  # a lamp is blocked by another surface (cast shadow; not correctable, see lightfield.shadowed)
FLAG_NORMAL = 128  # the normal's plane fit does not fit its window (fold, margin, another surface): unreliable
FLAG_NAMES = {
    FLAG_NEGATIVE: "negative",
    FLAG_NEAR_ZERO: "near_zero",
    FLAG_ABOVE_BOUND: "above_bound",
    FLAG_NO_REFERENCE: "no_reference",
    FLAG_SATURATED: "saturated",
    FLAG_EDGE: "edge",
    FLAG_SHADOW: "shadow",
    FLAG_NORMAL: "normal_fit",
}


@dataclass(frozen=True)
class CorrectionBounds:
    near_zero: float = 0.005
    upper: float = 1.0
    min_reference_fraction: float = 0.01  # of the largest reference rate of the band in training

    def __post_init__(self) -> None:
        if not 0 <= self.near_zero < self.upper:
            raise ValueError(
                f"bounds need 0 <= near_zero ({self.near_zero}) < upper ({self.upper})"
            )
        if not 0 <= self.min_reference_fraction < 1:
            raise ValueError(
                f"min_reference_fraction must be in [0, 1), got {self.min_reference_fraction}"
            )


class ReferencePredictor(Protocol):
    """Gives the reference rate (N, B) for features (N, F) with columns ``names``."""

    names: list[str]
    method: str

    def predict(self, features: np.ndarray) -> np.ndarray: ...


def reference_floor(
    bounds: CorrectionBounds, reference_max: np.ndarray | None, n_bands: int
) -> np.ndarray:
    """The reference rate (B,) float32 below which a point has no usable reference:
    ``bounds.min_reference_fraction`` x the band's largest training rate, at least 1e-12."""
    floor = np.zeros(n_bands, np.float32)
    if reference_max is not None:
        floor = bounds.min_reference_fraction * np.asarray(reference_max, np.float32)
    return np.maximum(floor, np.float32(1e-12)).astype(np.float32)


def reflectance_block(
    pr: np.ndarray,
    rr: np.ndarray,
    rho: np.ndarray,
    floor: np.ndarray,
    bounds: CorrectionBounds,
    refl: np.ndarray,
    flags: np.ndarray,
) -> None:
    """:func:`reflectance_from_rates` on float32 rates ``pr``, ``rr`` (n, B) with ``rho`` and
    ``floor`` (B,) or tiled to (n, B), written into
    ``refl`` (n, B) float32 and ``flags`` (n, B) uint8 (the saturation bit aside): in place, on
    uint8 views of the boolean masks, so a block that fits the CPU cache costs a few passes."""
    ok = rr > floor  # False also for NaN
    with np.errstate(divide="ignore", invalid="ignore"):
        np.divide(pr, np.where(ok, rr, np.float32(np.nan)), out=refl)  # NaN without a reference
    refl *= rho
    # uint8 adds and multiplies, not shifts (numpy's uint8 shifts are not vectorised: ~10x slower)
    np.subtract(np.uint8(1), ok.view(np.uint8), out=flags)
    flags *= np.uint8(FLAG_NO_REFERENCE)
    with np.errstate(invalid="ignore"):
        # negative -> 2 - 1 == FLAG_NEGATIVE; 0 <= r < near_zero -> 2 == FLAG_NEAR_ZERO
        low = (refl < np.float32(bounds.near_zero)).view(np.uint8)
        low += low
        low -= (refl < 0).view(np.uint8)
        flags |= low
        above = (refl > np.float32(bounds.upper)).view(np.uint8)
        above *= np.uint8(FLAG_ABOVE_BOUND)
        flags |= above
