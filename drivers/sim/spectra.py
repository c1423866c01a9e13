"""Spectra of the simulated world: lamps, sensor response and material reflectance.

All functions take wavelengths in nm and return arrays of the same shape. The reflectance
models are smooth, physically plausible curves, not measurements: a green leaf (chlorophyll
absorption in the blue and red, the red edge near 715 nm, the NIR plateau), printed paper, black
cloth and sintered PTFE (Teflon, the hemisphere references of 001_...).
"""

from __future__ import annotations

import numpy as np

from drivers.reference_materials import sintered_ptfe

H = 6.62607015e-34
C = 2.99792458e8
KB = 1.380649e-23


def blackbody_shape(wl_nm: np.ndarray, temperature_k: float) -> np.ndarray:
    """Planck spectral radiance at ``temperature_k``, scaled to a mean of 1 over 400-1000 nm."""

    def planck(wl: np.ndarray) -> np.ndarray:
        lam = np.asarray(wl, float) * 1e-9
        return 1.0 / (lam**5 * (np.exp(H * C / (lam * KB * temperature_k)) - 1.0))

    ref = planck(np.linspace(400, 1000, 61)).mean()
    return planck(wl_nm) / ref


def silicon_response(wl_nm: np.ndarray) -> np.ndarray:
    """Relative quantum efficiency of a silicon sensor (peak 1 near 650 nm)."""
    wl = np.asarray(wl_nm, float)
    return np.clip(np.exp(-0.5 * ((wl - 650.0) / 210.0) ** 2), 0.02, None)


def rgb_response(wl_nm: np.ndarray) -> np.ndarray:
    """Relative RGB filter responses (len(wl), 3), Gaussian approximations of a Bayer sensor."""
    wl = np.asarray(wl_nm, float)[..., None]
    centres = np.array([605.0, 540.0, 465.0])
    widths = np.array([35.0, 35.0, 30.0])
    return np.exp(-0.5 * ((wl - centres) / widths) ** 2)


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-x))


def leaf_reflectance(wl_nm: np.ndarray, chlorophyll: float = 1.0, nir: float = 0.50) -> np.ndarray:
    """A green leaf: low in blue and red (chlorophyll), green bump at 550 nm, red edge at
    ~715 nm rising to a NIR plateau of ``nir``, water dip near 970 nm."""
    wl = np.asarray(wl_nm, float)
    vis = 0.05 + 0.07 * np.exp(-0.5 * ((wl - 550.0) / 30.0) ** 2) / chlorophyll
    red_abs = 0.03 * chlorophyll * np.exp(-0.5 * ((wl - 675.0) / 15.0) ** 2)
    edge = _sigmoid((wl - (712.0 + 5.0 * chlorophyll)) / 11.0)
    water = 1.0 - 0.12 * np.exp(-0.5 * ((wl - 970.0) / 25.0) ** 2)
    return np.clip((vis - red_abs) * (1 - edge) + nir * edge * water, 0.01, 0.95)


def paper_white(wl_nm: np.ndarray) -> np.ndarray:
    wl = np.asarray(wl_nm, float)
    return 0.82 + 0.04 * _sigmoid((wl - 430.0) / 15.0)


def ink_black(wl_nm: np.ndarray) -> np.ndarray:
    wl = np.asarray(wl_nm, float)
    return 0.045 + 0.0 * wl


def black_cloth(wl_nm: np.ndarray) -> np.ndarray:
    wl = np.asarray(wl_nm, float)
    return 0.03 + 0.01 * (wl - 400.0) / 600.0


def ptfe(wl_nm: np.ndarray) -> np.ndarray:
    """Sintered PTFE (Teflon), as its certificate gives it (:mod:`drivers.reference_materials`)."""
    return sintered_ptfe(wl_nm)


def soil(wl_nm: np.ndarray) -> np.ndarray:
    wl = np.asarray(wl_nm, float)
    return 0.06 + 0.16 * (wl - 400.0) / 600.0


def pot_plastic(wl_nm: np.ndarray) -> np.ndarray:
    wl = np.asarray(wl_nm, float)
    return 0.08 + 0.0 * wl


def platform_grey(wl_nm: np.ndarray) -> np.ndarray:
    wl = np.asarray(wl_nm, float)
    return 0.12 + 0.0 * wl


class _SpectraTable(dict):
    """Spectrum functions by name; a ``prospect:...`` name (a leaf of given biochemistry,
    :mod:`drivers.sim.leaf_optics`) is resolved on first use."""

    def __missing__(self, name: str):
        from .leaf_optics import PREFIX, named_reflectance

        if not isinstance(name, str) or not name.startswith(PREFIX):
            raise KeyError(name)
        fn = named_reflectance(name)
        self[name] = fn
        return fn


SPECTRA = _SpectraTable(
    {
        "leaf": leaf_reflectance,
        "paper_white": paper_white,
        "ink_black": ink_black,
        "black_cloth": black_cloth,
        "ptfe": ptfe,
        "soil": soil,
        "pot": pot_plastic,
        "platform": platform_grey,
    }
)
