"""Issue 14, items 2 and 4: ordinary mistakes get one line and a documented exit code, never a
traceback (the traceback goes to the log / comes with -v); a capture whose stages fail is not
``completed`` exit 0."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = Path(__file__).parent / "configs"
SMALL = CONFIGS / "faults_kill.yaml"


def plantfuse(
    *args: str, cwd: Path = ROOT, shell_pipe: str | None = None
) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    if shell_pipe:
        cmd = " ".join([sys.executable, "-m", "plantfuse_station.cli", *args]) + " | " + shell_pipe
        return subprocess.run(
            ["bash", "-o", "pipefail", "-c", cmd],
            capture_output=True,
            text=True,
            cwd=cwd,
            env=env,
            timeout=300,
        )
    return subprocess.run(
        [sys.executable, "-m", "plantfuse_station.cli", *args],
        capture_output=True,
        text=True,
        cwd=cwd,
        env=env,
        timeout=300,
    )


def one_line(run: subprocess.CompletedProcess) -> str:
    assert "Traceback" not in run.stdout + run.stderr
    lines = [line for line in run.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, run.stderr
    return lines[0]


def test_out_that_is_a_file(tmp_path):
    f = tmp_path / "afile"
    f.write_text("x")
    run = plantfuse(
        "capture", "--config", str(SMALL), "--plant", "p", "--out", str(f), "--no-process"
    )
    assert run.returncode == 2 and one_line(run) == f"--out {f}: exists and is not a folder"
    run = plantfuse(
        "capture", "--config", str(SMALL), "--plant", "p", "--out", str(f / "sub"), "--no-process"
    )
    assert (
        run.returncode == 2
        and one_line(run) == f"--out {f / 'sub'}: a part of the path is a file, not a folder"
    )


def test_replay_of_what_is_not_an_mcap_leaves_no_output(tmp_path):
    rand = tmp_path / "random.mcap"
    rand.write_bytes(os.urandom(4096))
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    folder = tmp_path / "folder.mcap"
    folder.mkdir()
    for path, words in (
        (rand, "not an MCAP file (at byte 0:"),
        (empty, "is empty (0 bytes), not an MCAP file"),
        (folder, "is a folder, not an MCAP file"),
    ):
        out = tmp_path / f"out-{path.stem}"
        run = plantfuse("replay", str(path), "--out", str(out))
        assert run.returncode == 2
        assert one_line(run).startswith(f"{path}: {words}")
        assert not out.exists()  # no stray products.json


def test_binary_points_csv(tmp_path):
    csv = tmp_path / "points.csv"
    csv.write_bytes(b"\xff\xfe\x00\x01" + os.urandom(256))
    run = plantfuse(
        "calibrate", "points", str(csv), "--out", str(tmp_path / "c.json"), "--station-id", "s"
    )
    assert run.returncode == 1
    assert one_line(run) == f"calibration failed: {csv}: not a text CSV file (byte 0 is not UTF-8)"


def test_status_into_head_is_not_a_broken_pipe(tmp_path):
    status = tmp_path / "st.json"
    status.write_text(
        json.dumps(
            {
                "station_id": "faults-kill",
                "state": "stopped",
                "updated_utc": "x",
                "last": [
                    {"plant_id": f"p{i}", "outcome": "completed", "mcap": None} for i in range(10)
                ],
                "stats": {"captures": 10, "completed": 10},
            }
        )
    )
    run = plantfuse("status", "--config", str(SMALL), "--status", str(status), shell_pipe="head -1")
    assert run.returncode == 0, run.stderr
    assert run.stdout.startswith("station faults-kill: stopped since x")
    assert "Traceback" not in run.stderr and "BrokenPipe" not in run.stderr


def test_global_options_after_the_subcommand_and_version(tmp_path):
    run = plantfuse("--version")
    assert run.returncode == 0 and run.stdout.startswith("plantfuse 0.")
    log = tmp_path / "x.log"
    run = plantfuse(
        "config",
        "check",
        str(ROOT / "configs" / "pushbroom.sim.yaml"),
        "-v",
        "--log-file",
        str(log),
    )
    assert run.returncode == 0, run.stderr
    run = plantfuse("replay", str(tmp_path / "none.mcap"), "--out", str(tmp_path / "o"), "-v")
    assert run.returncode == 2 and one_line(run) == f"{tmp_path / 'none.mcap'}: no such file"


def test_every_missing_device_in_one_run():
    run = plantfuse(
        "capture",
        "--config",
        str(ROOT / "configs" / "pushbroom.real.example.yaml"),
        "--plant",
        "p",
        "--out",
        "/tmp/plantfuse-test-nohw",
        "--no-process",
        "--no-progress",
    )
    assert run.returncode == 3, run.stdout + run.stderr
    out = run.stdout
    assert "acquisition refused (5 device(s) not available)" in out
    for device in ("stage", "line_camera", "depth", "halogen_west", "halogen_east"):
        assert f"  device {device}: " in out
    assert "/dev/ttyUSB0 is not present; serial ports present:" in out
    assert "pip install 'plantfuse-station[genicam]'" in out
    assert "NOT SAFE" not in out + run.stderr and "Traceback" not in out + run.stderr


def test_failed_stages_are_not_completed_exit_0(tmp_path):
    """Finding 2: a missing calibration; fusion fails. Acquisition and processing are reported
    apart, the exit code is 6, one line per failing stage, the reason in capture.log (the pipeline
    refuses the stage before it runs, naming the missing input: no exception, so no traceback; a
    stage that raises leaves its traceback there, test_daemon_replay)."""
    data = yaml.safe_load(SMALL.read_text())
    data["processing"] = {
        "stages": ["fusion", "traits"],
        "calibration": str(tmp_path / "missing.json"),
    }
    cfg = tmp_path / "station.yaml"
    cfg.write_text(yaml.safe_dump(data))
    check = plantfuse("config", "check", str(cfg))
    assert check.returncode == 1 and "stage fusion needs the calibration" in check.stderr
    run = plantfuse(
        "capture",
        "--config",
        str(cfg),
        "--plant",
        "p",
        "--out",
        str(tmp_path / "out"),
        "--no-progress",
    )
    text = run.stdout + run.stderr
    assert run.returncode == 6, text
    assert "acquisition completed" in run.stdout
    assert "  processing: failed (fusion, traits failed)" in run.stdout
    stage_lines = [line for line in run.stdout.splitlines() if line.startswith("  stage ")]
    assert any(line.startswith("  stage fusion failed: ") for line in stage_lines)
    assert "Traceback" not in text and "products.data" not in text
    logs = list((tmp_path / "out").glob("*/capture.log"))
    assert len(logs) == 1
    log_text = logs[0].read_text()
    assert "stage 'fusion' needs 'calibration'" in log_text and "lights_on" in log_text
    assert "stage 'traits' needs 'clouds' (point clouds; fusion failed)" in log_text


def test_every_calibrate_command_names_a_missing_station_file_with_exit_2(tmp_path):
    """A station file that does not exist is a usage mistake (exit 2) for every calibration, not an
    unexpected error (exit 1: some of them said 1, others 2)."""
    missing = str(tmp_path / "no-such-station.yaml")
    out = str(tmp_path / "calib.json")
    for args in (
        ("gauge", "--out", out),
        ("spectral",),
        ("white",),
        ("reference",),
        ("registration",),
        ("intrinsics", "--camera", "snapshot"),
        ("lamps",),
    ):
        run = plantfuse("calibrate", *args, "--config", missing)
        assert run.returncode == 2, (args, run.returncode, run.stderr)
        assert "Traceback" not in run.stdout + run.stderr
        assert "no-such-station.yaml" in run.stderr, (args, run.stderr)
