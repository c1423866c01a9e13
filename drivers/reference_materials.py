"""The references a station is calibrated against, as their certificates give them: the
reflectance of the material its white references are made of, and the emission lines of the
wavelength-calibration lamp.

The simulated stations' hemispheres and white tiles are sintered PTFE; the simulator renders them
with this curve and a simulated station's geometry file quotes it as the material's certificate
(a real station's file gives its own spectrometer values instead).
"""

from __future__ import annotations

import numpy as np

__all__ = ["HG_AR_LINES_NM", "sintered_ptfe"]

# Hg and Ar emission lines (nm, in air) of a pen-ray wavelength-calibration lamp, with neighbours
# far enough apart for a 1-nm-per-band spectrograph (NIST Atomic Spectra Database)
HG_AR_LINES_NM = (
    404.656,
    435.833,
    546.074,
    696.543,
    738.398,
    763.511,
    811.531,
    852.144,
    912.297,
    965.779,
)


def sintered_ptfe(wl_nm: np.ndarray) -> np.ndarray:
    """Sintered PTFE (Teflon): near-flat, very high reflectance, a little lower in the blue."""
    wl = np.asarray(wl_nm, float)
    return 0.97 - 0.02 * np.exp(-(wl - 400.0) / 80.0)
