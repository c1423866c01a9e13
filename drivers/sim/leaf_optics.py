"""Leaf reflectance from a leaf optical model: PROSPECT-D (Féret et al. 2017, Remote Sens.
Environ. 193, 204-215), computed by the ``prosail`` package over 400-2500 nm at 1 nm.

A leaf's biochemistry (:class:`LeafBiochemistry`: structure N, chlorophyll a+b, carotenoids,
anthocyanins, equivalent water thickness, dry matter) names its spectrum in the scene as a string
(``prospect:N=1.5,cab=40,...``, see :func:`spectrum_name`), so the renderer's spectral basis
(one basis spectrum per material spectrum name) gets one spectrum per leaf without a change to
the renderer; :func:`drivers.sim.spectra.spectrum_function` resolves such names here.

The leaf is rendered opaque (the renderer has no transmission): the reflectance PROSPECT-D gives
for a single leaf over a black background is the diffuse albedo.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from functools import lru_cache

import numpy as np

PREFIX = "prospect:"
WL_MODEL_NM = np.arange(400.0, 2501.0)  # PROSPECT-D's output grid


@dataclass(frozen=True)
class LeafBiochemistry:
    """PROSPECT-D inputs: ``n`` leaf structure (layers), ``cab`` chlorophyll a+b (ug cm^-2),
    ``car`` carotenoids (ug cm^-2), ``ant`` anthocyanins (ug cm^-2), ``cw`` equivalent water
    thickness (cm), ``cm`` dry matter (g cm^-2); brown pigments are 0 (green, healthy leaves)."""

    n: float = 1.5
    cab: float = 40.0
    car: float = 8.0
    ant: float = 1.0
    cw: float = 0.012
    cm: float = 0.005


_FIELDS = ("n", "cab", "car", "ant", "cw", "cm")


def spectrum_name(bio: LeafBiochemistry) -> str:
    """The scene spectrum name of a leaf with this biochemistry (round-trips through
    :func:`parse_name`)."""
    return PREFIX + ",".join(f"{k}={getattr(bio, k):.6g}" for k in _FIELDS)


def parse_name(name: str) -> LeafBiochemistry:
    if not name.startswith(PREFIX):
        raise ValueError(f"not a PROSPECT spectrum name: {name!r}")
    values: dict[str, float] = {}
    for part in name[len(PREFIX) :].split(","):
        key, _, value = part.partition("=")
        if key not in _FIELDS:
            raise ValueError(
                f"PROSPECT spectrum name {name!r}: unknown parameter {key!r} (known: {_FIELDS})"
            )
        values[key] = float(value)
    return LeafBiochemistry(**values)


@lru_cache(maxsize=4096)
def _model_reflectance(bio: LeafBiochemistry) -> np.ndarray:
    import prosail  # imported here: only scenes with PROSPECT leaves need it (and numba's start-up)

    _, refl, _ = prosail.run_prospect(
        bio.n, bio.cab, bio.car, 0.0, bio.cw, bio.cm, ant=bio.ant, prospect_version="D"
    )
    out = np.asarray(refl, float)
    out.setflags(write=False)
    return out


def reflectance(bio: LeafBiochemistry, wl_nm: np.ndarray) -> np.ndarray:
    """Leaf reflectance at ``wl_nm`` (linear interpolation of the 1 nm model; held constant
    outside 400-2500 nm)."""
    return np.interp(np.asarray(wl_nm, float), WL_MODEL_NM, _model_reflectance(bio))


def named_reflectance(name: str):
    """A spectrum function (wavelengths -> reflectance) for a ``prospect:`` spectrum name."""
    bio = parse_name(name)
    return lambda wl_nm: reflectance(bio, wl_nm)


# ------------------------------------------------------------------------------ variation
# plant-to-plant spread (lognormal-ish, 1 sigma, relative) and leaf-to-leaf spread within a plant
PLANT_MEAN = LeafBiochemistry()
PLANT_SPREAD = {"n": 0.08, "cab": 0.30, "car": 0.25, "ant": 0.6, "cw": 0.20, "cm": 0.20}
LEAF_SPREAD = {"n": 0.04, "cab": 0.20, "car": 0.15, "ant": 0.4, "cw": 0.10, "cm": 0.10}
BOUNDS = {
    "n": (1.05, 2.5),
    "cab": (8.0, 90.0),
    "car": (1.5, 20.0),
    "ant": (0.0, 8.0),
    "cw": (0.004, 0.04),
    "cm": (0.002, 0.015),
}


def _vary(
    base: LeafBiochemistry, spread: dict[str, float], rng: np.random.Generator
) -> LeafBiochemistry:
    values = asdict(base)
    for k, s in spread.items():
        lo, hi = BOUNDS[k]
        v = values[k] if values[k] > 0 else 0.5
        # rounded as spectrum_name writes it, so a leaf's name gives its biochemistry back exactly
        values[k] = float(f"{np.clip(v * np.exp(rng.normal(0.0, s)), lo, hi):.6g}")
    return LeafBiochemistry(**values)


def draw_plant(rng: np.random.Generator, leaves: int) -> list[LeafBiochemistry]:
    """Biochemistry of each of a plant's ``leaves``: a plant mean drawn around
    :data:`PLANT_MEAN`, then each leaf around the plant mean (chlorophyll varies ~20 % leaf to
    leaf, ~30 % plant to plant)."""
    plant = _vary(PLANT_MEAN, PLANT_SPREAD, rng)
    return [_vary(plant, LEAF_SPREAD, rng) for _ in range(leaves)]
