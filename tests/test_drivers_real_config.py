"""The real-hardware example station validates and, with no hardware attached, fails to
connect with a typed error per device that names the device and what to do."""

from __future__ import annotations

import argparse
import importlib.util
import os
from pathlib import Path

import pytest

from drivers.errors import DeviceDisconnected, DeviceError, MissingDriverExtra
from drivers.sim.timeloop import run
from plantfuse_station.commands.config_check import run_check
from plantfuse_station.config import load_station
from plantfuse_station.acquisition.station import build_station

EXAMPLE = Path(__file__).resolve().parents[1] / "configs" / "pushbroom.real.example.yaml"


def test_example_config_check_names_the_files_its_stages_miss(capsys):
    """The example is valid, but a new station has no calibration nor reference model yet:
    the check says so per stage (issue 14: it used to say ok)."""
    assert run_check(argparse.Namespace(files=[str(EXAMPLE)])) == 1
    err = capsys.readouterr().err
    assert "2 missing file(s) for the configured stages" in err
    assert (
        "stage fusion needs the calibration: calibration file" in err
        and "pushbroom-lab-01.json does not exist" in err
    )
    assert "stage correction needs the reference model:" in err
    assert "Traceback" not in err


@pytest.mark.skipif(os.path.exists("/dev/ttyUSB0"), reason="a serial adapter is attached")
def test_example_station_without_hardware_gives_typed_errors():
    station = build_station(load_station(EXAMPLE))
    assert station.world is None  # nothing simulated

    async def main():
        errors = {}
        for name, dev in station.devices().items():
            with pytest.raises(DeviceError) as e:
                await dev.connect(1.0)
            errors[name] = e.value
            await dev.close()
        return errors

    errors = run(main())
    assert isinstance(errors["stage"], DeviceDisconnected) and "/dev/ttyUSB0" in str(
        errors["stage"]
    )
    for name, module, extra in [
        ("line_camera", "harvesters", "genicam"),
        ("depth", "pylibfreenect2", "kinect-v2"),
    ]:
        if importlib.util.find_spec(module) is None:
            assert isinstance(errors[name], MissingDriverExtra) and errors[name].extra == extra
    for name, err in errors.items():
        assert str(err).startswith(f"{name}: ")
