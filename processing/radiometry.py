"""Radiometric correction of pushbroom samples: the capture's own dark and the white-reference
flat field.

What OpenHSI and the Specim / Resonon acquisition software do with every scan: subtract a dark
frame taken with no light on the sensor (it holds the per-pixel offset, DSNU, and the dark
current of *this* integration time at *this* sensor temperature, hot pixels included) and
divide by the pixels' relative response from a white-reference scan (PRNU):

    signal(v, b) = (DN(v, b) - dark(v, b)) / gain(v, b)

both at the *recorded* pixel, before the spectrograph's smile and keystone are undone
(:mod:`processing.spectral`), since gain and dark belong to the sensor's pixels. The gain is
relative (1 on average along the line), so the signal stays in DN above dark and the light-field
correction (:mod:`processing.correction`) turns it into reflectance.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

Sampler = Callable[[np.ndarray, np.ndarray], np.ndarray]


@dataclass(frozen=True)
class Radiometry:
    """Per-pixel dark (DN) and relative gain of one line camera, each (pixels, bands) or None."""

    dark: np.ndarray | None = None
    gain: np.ndarray | None = None
    note: str = ""

    def __post_init__(self) -> None:
        shapes = {a.shape for a in (self.dark, self.gain) if a is not None}
        if len(shapes) > 1:
            raise ValueError(
                f"dark {None if self.dark is None else self.dark.shape} and gain "
                f"{None if self.gain is None else self.gain.shape} frames differ in shape"
            )
        if self.gain is not None and not np.all(np.isfinite(self.gain) & (self.gain > 0)):
            raise ValueError(
                "gain must be finite and positive everywhere (mark dead pixels bad, gain 1)"
            )

    @property
    def shape(self) -> tuple[int, int] | None:
        a = self.dark if self.dark is not None else self.gain
        return None if a is None else (int(a.shape[0]), int(a.shape[1]))

    def wrap(self, sample: Sampler) -> Sampler:
        """``sample(u, v)`` -> (N, bands) recorded DN, as dark-subtracted, flat-fielded signal.
        The frames are interpolated linearly in ``v`` (exact at integer ``v``, which the
        smile/keystone correction asks for)."""
        if self.dark is None and self.gain is None:
            return sample
        dark = None if self.dark is None else np.asarray(self.dark, np.float32)
        gain = None if self.gain is None else np.asarray(self.gain, np.float32)

        def corrected(u: np.ndarray, v: np.ndarray) -> np.ndarray:
            out = sample(u, v)
            if len(out) == 0:
                return out
            frame = dark if dark is not None else gain
            assert frame is not None
            pixels = frame.shape[0]
            vv = np.clip(np.asarray(v, float), 0, pixels - 1)
            v0 = np.minimum(np.floor(vv).astype(np.int64), max(pixels - 2, 0))
            fv = (vv - v0).astype(np.float32)[:, None]
            v1 = np.minimum(v0 + 1, pixels - 1)
            if dark is not None:
                out = out - (dark[v0] * (1 - fv) + dark[v1] * fv)
            if gain is not None:
                out = out / (gain[v0] * (1 - fv) + gain[v1] * fv)
            return out.astype(np.float32, copy=False)

        return corrected


def mean_dark_per_band(dark: np.ndarray) -> np.ndarray:
    """The per-band dark level (bands,) of a (pixels, bands) dark frame (median over the line:
    hot pixels do not pull it), the form the reference model stores."""
    return np.median(np.asarray(dark, float), axis=0)
