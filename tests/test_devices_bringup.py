"""``plantfuse devices list`` / ``devices check`` against pylon's camera emulation, the pty
Zaber stage and the simulated lamps and depth sensor."""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

from plantfuse_station.cli import main
from plantfuse_station.config import load_yaml

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def test_devices_list_shows_emulated_cameras_producers_and_sdks(monkeypatch, tmp_path, capsys):
    monkeypatch.setenv("PYLON_CAMEMU", "2")
    (tmp_path / "vendor_producer.cti").write_bytes(b"")
    monkeypatch.setenv("GENICAM_GENTL64_PATH", f"{tmp_path}{os.pathsep}{tmp_path / 'missing'}")
    assert main(["devices", "list", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    pylon = [r for r in rows if r["family"] == "pylon"]
    assert sorted(r["ids"]["serial_number"] for r in pylon) == ["0815-0000", "0815-0001"]
    assert all(r["detail"] == "BaslerCamEmu" for r in pylon)
    gentl = [r for r in rows if r["family"] == "gentl"]
    assert any(r["name"] == "vendor_producer.cti" for r in gentl)
    assert any(r["problem"] == "folder does not exist" for r in gentl)
    sdks = {r["ids"]["module"]: r["detail"] for r in rows if r["family"] == "sdk"}
    assert sdks["pypylon"] == "installed" and sdks["pyrealsense2"] == "installed"
    assert sdks["pyk4a"] == "absent (extra [kinect-azure])"
    assert any(r["family"] == "realsense" for r in rows)  # a row, a device or "none": never a crash
    assert main(["devices", "list"]) == 0
    assert "vendor_producer.cti" in capsys.readouterr().out


def test_devices_check_pushbroom_emulated(capsys):
    rc = main(["devices", "check", "--config", str(CONFIGS / "pushbroom.emulated.yaml"), "--json"])
    results = json.loads(capsys.readouterr().out)
    by = {(r["device"], r["check"]): r for r in results}
    grab = by[("line_camera", "grab lines")]
    # pylon's emulation generates the 782 x 582 frames in software: on a loaded machine it falls behind
    # 60 Hz and the check must say so (FAIL naming the rate or the lost lines, exit 3), not pass it
    others = [r for r in results if r is not grab]
    assert all(r["status"] == "ok" for r in others), [r for r in others if r["status"] != "ok"]
    lost = int(re.search(r"lost (\d+)", grab["detail"]).group(1))
    rate = float(re.search(r"([\d.]+) lines/s", grab["detail"]).group(1))
    assert (grab["status"] == "fail") == (lost > 0 or rate < 0.98 * 60), grab
    assert rc == (3 if grab["status"] == "fail" else 0)
    assert "0815-0000" in by[("line_camera", "connect")]["detail"]
    assert "port /dev/pts/" in by[("stage", "connect")]["detail"]  # the real Zaber driver on a pty
    assert "moved +1.000 mm" in by[("stage", "jog 1 mm and back")]["detail"]
    for lamp in ("halogen_west", "halogen_east"):
        assert (
            by[(lamp, "switch on, read back")]["ok"] and by[(lamp, "switch off, read back")]["ok"]
        )
    assert "lines/s over 30" in by[("line_camera", "grab lines")]["detail"]
    assert "valid" in by[("depth", "grab a frame")]["detail"]
    assert by[("station", "left safe (lamps off, stage stopped)")]["ok"]


def test_devices_check_reports_a_missing_camera_and_still_leaves_safe(tmp_path, capsys):
    data = load_yaml(CONFIGS / "pushbroom.emulated.yaml")
    data["devices"]["line_camera"]["serial_number"] = "4242-0000"
    path = tmp_path / "station.yaml"
    import yaml

    path.write_text(yaml.safe_dump(data))
    rc = main(["devices", "check", "--config", str(path)])
    out, err = capsys.readouterr()
    assert rc == 3 and "Traceback" not in out + err
    assert "FAIL" in out and "no emulated pylon camera with serial number 4242-0000" in out
    assert "all lamps read off, stage stopped" in out
    assert main(["devices", "check", "--config", str(tmp_path / "nope.yaml")]) == 2


def test_devices_check_snapshot_emulated(capsys):
    rc = main(["devices", "check", "--config", str(CONFIGS / "snapshot.emulated.yaml"), "--json"])
    results = json.loads(capsys.readouterr().out)
    by = {(r["device"], r["check"]): r for r in results}
    assert rc == 0, [r for r in results if not r["ok"]]
    assert all("None" not in r["detail"] for r in results)
    assert "serial_number 0815-0001" in by[("snapshot_camera", "connect")]["detail"]
    assert "204 x 208 x 25 bands" in by[("snapshot_camera", "grab a frame")]["detail"]
    assert "SIM-RS-0001" in by[("depth", "connect")]["detail"]
    assert (
        "640 x 360" in by[("depth", "grab a frame")]["detail"]
        and "with colour" in by[("depth", "grab a frame")]["detail"]
    )
