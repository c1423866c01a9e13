"""Cook-Torrance BRDF (Lambertian diffuse + GGX/Trowbridge-Reitz specular), as the Discussion
of 001_... proposes for leaves and references: ``f = kd * rho / pi + ks * D F G / (4 cos_i cos_o)``.

Vectorised over samples; returns the two geometric factors that multiply the diffuse albedo
spectrum and the (spectrally flat) specular term, so spectra are applied once per material.
"""

from __future__ import annotations

import numpy as np


def ggx_distribution(cos_h: np.ndarray, roughness: np.ndarray | float) -> np.ndarray:
    a2 = np.asarray(roughness, float) ** 4  # alpha = roughness^2 (Disney convention)
    d = cos_h**2 * (a2 - 1.0) + 1.0
    return a2 / (np.pi * d * d)


def smith_g1(cos_t: np.ndarray, roughness: np.ndarray | float) -> np.ndarray:
    k = (np.asarray(roughness, float) + 1.0) ** 2 / 8.0
    return cos_t / (cos_t * (1.0 - k) + k)


def schlick_fresnel(cos_d: np.ndarray, f0: float | np.ndarray = 0.04) -> np.ndarray:
    return f0 + (1.0 - f0) * (1.0 - cos_d) ** 5


def cook_torrance_factors(
    normal: np.ndarray,
    to_light: np.ndarray,
    to_view: np.ndarray,
    roughness: np.ndarray | float,
    f0: float | np.ndarray = 0.04,
) -> tuple[np.ndarray, np.ndarray]:
    """Per-sample factors (diffuse, specular) such that the reflected radiance is
    ``E * (kd * rho * diffuse + ks * specular)`` for irradiance ``E`` on the surface.

    ``normal``, ``to_light`` and ``to_view`` are unit vectors (N, 3).
    """
    cos_i = np.einsum("ij,ij->i", normal, to_light)
    cos_o = np.einsum("ij,ij->i", normal, to_view)
    half = to_light + to_view
    half /= np.linalg.norm(half, axis=1, keepdims=True) + 1e-12
    cos_h = np.clip(np.einsum("ij,ij->i", normal, half), 0.0, 1.0)
    cos_d = np.clip(np.einsum("ij,ij->i", to_light, half), 0.0, 1.0)
    lit = (cos_i > 0) & (cos_o > 0)
    ci = np.clip(cos_i, 1e-6, 1.0)
    co = np.clip(cos_o, 1e-6, 1.0)
    spec = (
        ggx_distribution(cos_h, roughness)
        * schlick_fresnel(cos_d, f0)
        * smith_g1(ci, roughness)
        * smith_g1(co, roughness)
        / (4.0 * ci * co)
    )
    diffuse = np.where(lit, 1.0 / np.pi, 0.0)
    return diffuse, np.where(lit, spec, 0.0)
