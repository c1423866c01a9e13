"""The station geometry file (plantfuse_station.geometry): validation and the shipped sim files."""

from pathlib import Path

import numpy as np
import pytest

from plantfuse_station.config import ConfigError, load_station
from plantfuse_station.geometry import (
    ReferenceMaterial,
    geometry_from_config,
    geometry_path,
    load_geometry,
    write_geometry,
)

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("name", ["snapshot.sim.yaml", "pushbroom.sim.yaml"])
def test_shipped_geometry_matches_the_sim_mounting(name):
    cfg = load_station(ROOT / "configs" / name)
    shipped = load_geometry(geometry_path(cfg), cfg.station_id)
    nominal = geometry_from_config(cfg)
    measured = [lamp for lamp in shipped.lamps or [] if lamp.provenance is not None]
    # lamps measured by `plantfuse calibrate lamps` carry their provenance; the rest is the survey
    assert shipped.model_copy(update={"lamps": nominal.lamps}) == nominal, (
        f"regenerate: python -m plantfuse_station.geometry configs/{name}"
    )
    tape = dict(zip(*nominal.lamp_positions()))
    for lamp in shipped.lamps or []:
        if lamp.provenance is None:
            assert np.allclose(lamp.position_mm, tape[lamp.name]), lamp.name
    for lamp in measured:
        assert lamp.provenance["command"] == "plantfuse calibrate lamps"
        off = np.linalg.norm(np.subtract(lamp.position_mm, tape[lamp.name]))
        assert 0 < off < 3 * np.sqrt(3) * shipped.survey.lamp_position_error_mm, lamp.name


def test_geometry_validation_names_fields(tmp_path):
    p = tmp_path / "g.yaml"
    p.write_text(
        "station_id: s\nreference_material: {reflectance: 0.9, spectrum: [[400, 0.9], [500, 0.9]]}\n"
    )
    with pytest.raises(ConfigError, match="reference_material"):
        load_geometry(p)
    p.write_text("station_id: s\nreference_material: {spectrum: [[500, 0.9], [400, 0.9]]}\n")
    with pytest.raises(ConfigError, match="increasing"):
        load_geometry(p)
    p.write_text("station_id: s\nreference_material: {reflectance: 0.9}\n")
    with pytest.raises(ConfigError, match="station_id"):
        load_geometry(p, "other")


def test_reference_spectrum_interpolated_not_extrapolated():
    m = ReferenceMaterial(spectrum=[(600.0, 0.9), (700.0, 1.0)])
    assert np.allclose(m.at(np.array([650.0])), 0.95)
    with pytest.raises(ValueError, match="covers"):
        m.at(np.array([900.0]))


def test_roundtrip(tmp_path):
    cfg = load_station(ROOT / "configs" / "snapshot.sim.yaml")
    g = geometry_from_config(cfg)
    assert load_geometry(write_geometry(g, tmp_path / "x.yaml")) == g
    names, lamps = g.lamp_positions()
    assert names == ["halogen"] and lamps.shape == (1, 3)
