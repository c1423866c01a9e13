"""Issue 14, item 3: one daemon contract.

A daemon (here in a thread, on its own event loop) owns the station; a client with another
configuration of the same station is refused with both files named; ``plantfuse queue``,
``cancel`` and ``stop`` talk to it; ``status`` with only the config is true after the stop.
"""

from __future__ import annotations

import asyncio
import threading
import time
from pathlib import Path

import yaml

from plantfuse_station.operation import control
from plantfuse_station.cli import main
from plantfuse_station.config import load_station
from plantfuse_station.operation.daemon import Daemon

CONFIGS = Path(__file__).parent / "configs"


def _configs(tmp_path: Path) -> tuple[Path, Path]:
    data = yaml.safe_load((CONFIGS / "daemon_pushbroom.yaml").read_text())
    data.setdefault("storage", {})["output_dir"] = str(tmp_path / "captures")
    mine = tmp_path / "station.yaml"
    mine.write_text(yaml.safe_dump(data))
    data["capture"]["scan_end_mm"] = 140.0  # the same station, another geometry
    other = tmp_path / "other.yaml"
    other.write_text(yaml.safe_dump(data))
    return mine, other


class DaemonThread:
    def __init__(self, cfg_path: Path) -> None:
        self.cfg = load_station(cfg_path)
        self.daemon = Daemon(self.cfg, process=False)
        self.code: int | None = None
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        self.code = asyncio.run(self.daemon.run())

    def __enter__(self) -> DaemonThread:
        self.thread.start()
        sock = control.socket_path(self.cfg)
        t0 = time.monotonic()
        while not control.daemon_listening(sock):
            assert time.monotonic() - t0 < 20, "daemon did not start"
            time.sleep(0.05)
        return self

    def __exit__(self, *exc) -> None:
        if self.thread.is_alive():
            main(["stop", "--config", str(self.cfg.source_path)])
        self.thread.join(30)


def test_a_client_with_another_config_is_refused_then_stop_and_status(
    tmp_path, monkeypatch, capsys
):
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(tmp_path / "run"))
    mine, other = _configs(tmp_path)
    with DaemonThread(mine) as dt:
        code = main(["capture", "--config", str(other), "--plant", "p", "--no-process"])
        err = capsys.readouterr().err
        assert code == 7
        assert f"this daemon runs {mine}" in err and f"the request comes with {other}" in err
        assert "a different configuration of station daemon-pb" in err and "Traceback" not in err
        assert dt.daemon.stats.captures == 0  # nothing was recorded for the refused request

        assert main(["queue", "--config", str(mine)]) == 0
        out = capsys.readouterr().out
        assert "station daemon-pb: idle" in out and "pending requests: 0" in out

        assert main(["cancel", "--config", str(mine)]) == 0
        assert "no capture running, nothing cancelled" in capsys.readouterr().out

        # the same file is accepted and captured (the client prints the paths)
        assert main(["capture", "--config", str(mine), "--plant", "p", "--no-process"]) == 0
        out = capsys.readouterr().out
        assert "acquisition completed" in out and "MCAP:" in out

        # the client can follow the daemon's progress, as a local capture's bar does
        phases: list[str] = []
        reply = asyncio.run(
            control.request_streaming(
                control.socket_path(dt.cfg),
                {
                    "cmd": "capture",
                    "plant_id": "q",
                    "process": False,
                    "config_digest": control.config_digest(dt.cfg),
                },
                lambda phase, fraction, detail: phases.append(phase),
            )
        )
        assert reply["ok"] and reply["result"]["outcome"]["outcome"] == "completed"
        assert {"preflight", "warm-up", "depth", "scan", "return", "done"} <= set(phases)

        assert main(["stop", "--config", str(mine)]) == 0
        assert "stopping" in capsys.readouterr().out
        dt.thread.join(30)
        assert dt.code == 0

    # status needs only the config, and is true after the stop
    assert main(["status", "--config", str(mine)]) == 0
    out = capsys.readouterr().out
    assert "station daemon-pb: stopped since" in out
    assert "next slots" not in out and "processing queued" not in out
    assert "stats: 2 capture(s): 2 completed" in out
    assert "more capture(s) fit" in out and "GB free" in out
    assert f"config: {mine}" in out


def test_no_daemon_gives_one_line_and_exit_7(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(tmp_path / "run"))
    mine, _ = _configs(tmp_path)
    for verb in ("stop", "cancel", "queue"):
        assert main([verb, "--config", str(mine)]) == 7
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "no daemon runs for station daemon-pb" in err
    assert main(["status", "--config", str(mine)]) == 7
    assert "has the daemon run?" in capsys.readouterr().err


def test_cancel_aborts_the_running_capture_safely_and_the_daemon_goes_on(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(tmp_path / "run"))
    mine, _ = _configs(tmp_path)
    with DaemonThread(mine) as dt:
        sock = control.socket_path(dt.cfg)
        replies: dict = {}

        def client() -> None:
            replies["capture"] = asyncio.run(
                control.request(sock, {"cmd": "capture", "plant_id": "c", "process": False})
            )

        t = threading.Thread(target=client)
        t.start()
        t0 = time.monotonic()
        while dt.daemon.current is None and time.monotonic() - t0 < 20:
            time.sleep(0.02)
        time.sleep(1.0)  # lamps on, warming up
        assert main(["cancel", "--config", str(mine)]) == 0
        t.join(30)
        res = replies["capture"]
        assert res["ok"] and res["result"]["outcome"]["outcome"] == "aborted"
        assert "plantfuse cancel" in res["result"]["outcome"]["reason"]
        assert not any(lamp.on for lamp in dt.daemon.station.world.lamps.values())
        # still serving
        assert asyncio.run(control.request(sock, {"cmd": "status"}))["status"]["state"] == "idle"


def test_daemon_waits_for_a_missing_serial_port_and_captures_once_it_appears(tmp_path):
    """Issue 14, item 5: no crash loop. The stage's serial port does not exist when the daemon
    starts; it says `waiting for devices` with the reason, refuses captures meanwhile, retries
    with back-off, and captures once the port (a pty served by the simulated Zaber controller)
    appears."""
    import os

    from drivers.sim.timeloop import run
    from drivers.sim.zaber_controller import SimZaberController, announce_writes
    from drivers.zaber.stage import ZaberLinearStage
    from plantfuse_station.acquisition.station import build_station

    cfg = load_station(CONFIGS / "daemon_pushbroom.yaml")
    station = build_station(cfg)
    port = tmp_path / "ttyPF0"
    upm = 0.000047625
    controller = SimZaberController(
        station.world.stage, upm, rng=station.world.rng, name="stage", events=station.world.events
    )
    station._closers.append(controller.close)
    s = cfg.devices.stage
    station.stage = ZaberLinearStage(
        "stage",
        str(port),
        mm_per_microstep=upm,
        travel_mm=s.travel_mm,
        max_speed_mm_s=s.max_speed_mm_s,
        accel_mm_s2=s.accel_mm_s2,
    )
    announce_writes(
        station.stage
    )  # same-loop peer on virtual time: hold the clock for bytes in flight
    sock = tmp_path / "d.sock"
    d = Daemon(
        cfg,
        station=station,
        out_dir=tmp_path / "captures",
        socket=sock,
        status=tmp_path / "st.json",
        process=False,
    )

    async def client():
        while not sock.exists():
            await asyncio.sleep(0.1)
        await asyncio.sleep(0.5)
        waiting = (await control.request(sock, {"cmd": "status"}))["status"]
        refused = await control.request(
            sock, {"cmd": "capture", "plant_id": "early", "process": False}
        )
        await asyncio.sleep(3.0)
        os.symlink(controller.start(), port)  # the adapter is plugged in
        t0 = asyncio.get_running_loop().time()
        while (await control.request(sock, {"cmd": "status"}))["status"]["state"] != "idle":
            assert asyncio.get_running_loop().time() - t0 < 120
            await asyncio.sleep(0.5)
        reply = await control.request(
            sock, {"cmd": "capture", "plant_id": "late", "process": False}
        )
        await control.request(sock, {"cmd": "stop"})
        return waiting, refused, reply

    async def main():
        c = asyncio.ensure_future(client())
        code = await d.run()
        return code, await c

    code, (waiting, refused, reply) = run(main())
    assert code == 0
    assert waiting["state"] == "waiting for devices"
    assert (
        list(waiting["devices_waiting"]) == ["stage"]
        and str(port) in waiting["devices_waiting"]["stage"]
    )
    assert not refused["ok"] and refused["error"].startswith(
        "waiting for devices: stage: cannot open"
    )
    assert reply["ok"] and reply["result"]["outcome"]["outcome"] == "completed"
    assert d.stats.captures == 1 and not any(lamp.on for lamp in station.world.lamps.values())


def test_plantfuse_run_without_hardware_waits_instead_of_dying(tmp_path):
    import subprocess
    import sys

    root = Path(__file__).resolve().parents[1]
    cmd = [
        sys.executable,
        "-m",
        "plantfuse_station.cli",
        "run",
        "--config",
        str(root / "configs" / "pushbroom.real.example.yaml"),
        "--until",
        "3s",
        "--socket",
        str(tmp_path / "d.sock"),
        "--status",
        str(tmp_path / "st.json"),
        "--out",
        str(tmp_path / "out"),
    ]
    run = subprocess.run(
        cmd,
        capture_output=True,
        text=True,
        cwd=root,
        timeout=120,
        env={**__import__("os").environ, "PYTHONPATH": str(root)},
    )
    text = run.stdout + run.stderr
    assert run.returncode == 0, text
    assert (
        "waiting for devices: stage: cannot open /dev/ttyUSB0" in text
        and "serial ports present" in text
    )
    assert (
        "waiting for devices: halogen_west:" in text and "waiting for devices: line_camera:" in text
    )
    assert "NOT SAFE" not in text and "Traceback" not in text
    assert "daemon stopped: until reached (devices still missing)" in text


def test_ctrl_c_in_a_client_leaves_the_daemons_capture_running_and_says_how_to_cancel(
    tmp_path, monkeypatch, capsys
):
    """Issue 14: a client's Ctrl-C stops only the waiting; the message names `plantfuse cancel`."""
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(tmp_path / "run"))
    mine, _ = _configs(tmp_path)
    real = control.request_streaming

    async def interrupted(path, obj, on_progress, timeout=None):
        def progress(*a) -> None:
            raise KeyboardInterrupt  # the terminal's Ctrl-C, while the daemon streams progress

        return await real(path, obj, progress, timeout)

    monkeypatch.setattr(control, "request_streaming", interrupted)
    with DaemonThread(mine) as dt:
        rc = main(
            ["capture", "--config", str(mine), "--plant", "k", "--out", str(tmp_path / "captures")]
        )
        err = capsys.readouterr().err
        assert rc == 130 and "Traceback" not in err
        assert f"plantfuse cancel --config {mine}" in err and "goes on with the capture" in err
        t0 = time.monotonic()
        while dt.daemon.current is None and time.monotonic() - t0 < 20:
            time.sleep(0.02)
        assert (
            dt.daemon.current is not None and dt.daemon.current.plant_id == "k"
        )  # still capturing
        assert main(["cancel", "--config", str(mine)]) == 0
        t0 = time.monotonic()
        while dt.daemon.current is not None and time.monotonic() - t0 < 30:
            time.sleep(0.05)
        assert not any(lamp.on for lamp in dt.daemon.station.world.lamps.values())
