"""A simulated station's ``simulation`` section: read it, or make a variant of the station with
other settings (another scene, another plant). Product code that prepares a simulated run (the
gauge calibration swaps the scene to the gauge) goes through here rather than reading the section.
"""

from __future__ import annotations

from .settings import SimulationConfig

__all__ = ["simulation_of", "with_scene", "with_simulation"]


def simulation_of(cfg):
    """``cfg.simulation``, or the defaults of a station file without the section."""
    if cfg.simulation is not None:
        return cfg.simulation
    return SimulationConfig()


def with_simulation(cfg, **updates):
    """A copy of station config ``cfg`` with ``simulation`` fields replaced."""
    return cfg.model_copy(update={"simulation": simulation_of(cfg).model_copy(update=updates)})


def with_scene(cfg, scene: str):
    """The same simulated station looking at another scene (``gauge``, ``hemispheres``, ...)."""
    if cfg.simulation is not None and cfg.simulation.scene == scene:
        return cfg
    return with_simulation(cfg, scene=scene)
