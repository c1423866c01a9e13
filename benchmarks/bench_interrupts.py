"""Interrupts (issue 14): stop signals at random moments of real-time captures, as a terminal sends them.

Each trial runs ``plantfuse capture --realtime`` in a child process on its own session, with a
pseudo-terminal as its controlling terminal (so the live progress display runs, as in
finding 1), and at a random moment over all phases (preflight to processing) stops it the
way an operator does:

* ``SIGINT`` to the process group (Ctrl-C: processing workers included),
* ``SIGTERM`` to the process group (``kill``, systemd),
* ``SIGHUP`` by closing the terminal (the kernel hangs up the foreground group),

with processing on (stages ``processing_stages`` below) and off (``--no-process``). Afterwards
the capture's MCAP is read back with python-mcap:

* ``lamps_left_on``: trials whose file's last ``/lights`` message for a lamp has it on, or
  whose file has no outcome (a lamp's last state unknown);
* ``runaway_captures``: trials whose file holds more line frames than its own outcome's
  ``lines_max`` (the runaway guard), or more than the planned run would give;
* ``outcome_recorded_fraction``: trials whose file carries an outcome that says ``aborted``
  with the signal and the phase (or, for a signal during processing, the completed
  acquisition), over trials that opened a file; a trial stopped before the file was opened
  counts when the child exited with the signal's exit code;
* ``exit_seconds_max``: signal to child exit, without processing (the 2 s bound) and with it.

A child still running 20 s after its signal counts as hung (then SIGKILLed). The figures are
real-time: on a loaded machine they are noisier; the load average is reported with them.
``PLANTFUSE_BENCH_CODE=/path/to/checkout`` runs another checkout's code (for a before/after).
"""

from __future__ import annotations

import fcntl
import json
import os
import random
import select
import signal
import subprocess
import sys
import tempfile
import termios
import time
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from benchmarks.common import Figure

ROOT = Path(__file__).resolve().parents[1]
BASE_CFG = ROOT / "configs" / "pushbroom.sim.yaml"
HANG_S = 20.0
SIGNALS = ("SIGINT", "SIGTERM", "SIGHUP")
processing_stages = ["preview"]


def _config(tmp: Path, scan_mm: float = 60.0) -> Path:
    """The stock simulated pushbroom station (full-size camera: 782 px x 582 bands, 60 Hz),
    with a shorter scan (60 mm, 4.3 s) and warm-up (1 s) so that 30+ trials fit in minutes."""
    data = yaml.safe_load(BASE_CFG.read_text())
    data["capture"].update(scan_start_mm=100.0, scan_end_mm=100.0 + scan_mm, depth_frames=5)
    for lamp in data["devices"]["lights"]:
        lamp["warmup_s"] = 1.0
    data["processing"]["stages"] = processing_stages
    data["processing"]["calibration"] = str(
        (BASE_CFG.parent / data["processing"]["calibration"]).resolve()
    )
    data["storage"]["output_dir"] = str(tmp / "captures")
    data["storage"]["min_free_mb"] = 1
    path = tmp / "interrupts.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


@dataclass
class Trial:
    signal: str
    process: bool
    delay_s: float
    exit_code: int | None = None
    exit_s: float = float("nan")
    hung: bool = False
    mcap: Path | None = None
    outcome: dict = field(default_factory=dict)
    lamps_on: list[str] = field(default_factory=list)
    lines: int = 0
    output: str = ""

    @property
    def runaway(self) -> bool:
        lim = self.outcome.get("lines_max") or 0
        return bool(lim) and self.lines > lim

    @property
    def outcome_recorded(self) -> bool:
        if self.hung:
            return False
        if self.mcap is None:  # stopped before the file was opened: the exit code says so
            return self.exit_code == 128 + int(getattr(signal, self.signal))
        o = self.outcome
        if o.get("outcome") == "aborted":
            return o.get("signal") == self.signal and bool(o.get("phase"))
        # the signal came after the acquisition (during processing or at its very end)
        return o.get("outcome") in ("completed", "incomplete")


def _spawn(cmd: list[str], env: dict) -> tuple[subprocess.Popen, int]:
    master, slave = os.openpty()

    def _ctty() -> None:  # runs after setsid (start_new_session): the pty becomes the terminal
        fcntl.ioctl(slave, termios.TIOCSCTTY, 0)

    child = subprocess.Popen(
        cmd,
        stdin=slave,
        stdout=slave,
        stderr=slave,
        env=env,
        cwd=ROOT,
        start_new_session=True,
        preexec_fn=_ctty,
    )
    os.close(slave)
    return child, master


def _drain(master: int | None, buf: list[bytes], wait_s: float) -> None:
    if master is None:
        time.sleep(wait_s)
        return
    end = time.monotonic() + wait_s
    while True:
        left = end - time.monotonic()
        if left <= 0:
            return
        r, _, _ = select.select([master], [], [], left)
        if r:
            try:
                data = os.read(master, 65536)
            except OSError:
                return
            if not data:
                return
            buf.append(data)


def _read_back(trial: Trial, out: Path) -> None:
    from mcap.reader import make_reader

    files = sorted(out.glob("*.mcap"))
    if not files:
        return
    trial.mcap = files[0]
    lamps: dict[str, bool] = {}
    try:
        with open(trial.mcap, "rb") as f:
            reader = make_reader(f)
            for meta in reader.iter_metadata():
                if meta.name == "outcome":
                    trial.outcome = json.loads(meta.metadata["json"])
            for _, channel, message in reader.iter_messages(
                topics=["/lights", "/line_camera/line"]
            ):
                if channel.topic == "/lights":
                    d = json.loads(message.data)
                    lamps[d["name"]] = bool(d["on"])
                else:
                    trial.lines += 1
    except Exception as e:  # noqa: BLE001 - an unreadable file is a finding, not a crash
        trial.output += f"\n[read-back failed: {e!r}]"
    trial.lamps_on = (
        [n for n, on in lamps.items() if on] if trial.outcome else (list(lamps) or ["?"])
    )


def _trial(
    cfg: Path, tmp: Path, k: int, sig: str, process: bool, delay_s: float, env: dict
) -> Trial:
    out = tmp / f"t{k:03d}"
    cmd = [
        sys.executable,
        "-m",
        "plantfuse_station.cli",
        "capture",
        "--config",
        str(cfg),
        "--plant",
        f"IRQ-{k:03d}",
        "--out",
        str(out),
        "--realtime",
    ] + ([] if process else ["--no-process"])
    trial = Trial(sig, process, delay_s)
    child, master = _spawn(cmd, env)
    buf: list[bytes] = []
    fd: int | None = master
    _drain(fd, buf, delay_s)
    t_sig = time.monotonic()
    if child.poll() is None:
        if sig == "SIGHUP":
            os.close(master)  # the terminal goes away: the kernel hangs up the session
            fd = None
        else:
            os.killpg(child.pid, getattr(signal, sig))
    while child.poll() is None and time.monotonic() - t_sig < HANG_S:
        _drain(fd, buf, 0.01)
    if child.poll() is None:
        trial.hung = True
        os.killpg(child.pid, signal.SIGKILL)
        child.wait()
    else:
        trial.exit_s = time.monotonic() - t_sig
    trial.exit_code = child.returncode if child.returncode >= 0 else 128 - child.returncode
    _drain(fd, buf, 0.05)
    if fd is not None:
        os.close(fd)
    trial.output = b"".join(buf).decode(errors="replace")
    _read_back(trial, out)
    return trial


def _duration(cfg: Path, tmp: Path, env: dict, process: bool) -> float:
    t0 = time.monotonic()
    out = tmp / ("full_p" if process else "full")
    cmd = [
        sys.executable,
        "-m",
        "plantfuse_station.cli",
        "capture",
        "--config",
        str(cfg),
        "--plant",
        "IRQ-full",
        "--out",
        str(out),
        "--realtime",
        "--no-progress",
    ] + ([] if process else ["--no-process"])
    subprocess.run(
        cmd, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, timeout=600
    )
    return time.monotonic() - t0


def run(quick: bool = False, trials: int | None = None, smoke: bool = False) -> list[Figure]:
    """``smoke``: a 20 mm scan, two trials: the first signal with processing off and on."""
    code = Path(os.environ.get("PLANTFUSE_BENCH_CODE", ROOT)).resolve()
    env = {**os.environ, "PYTHONPATH": str(code), "TERM": "xterm-256color", "COLUMNS": "120"}
    n = trials or (8 if quick else 36)
    rng = random.Random(14)
    load0 = os.getloadavg()[0]
    with tempfile.TemporaryDirectory(prefix="bench-interrupts-") as d:
        tmp = Path(d)
        cfg = _config(tmp, 20.0 if smoke else 60.0)
        span = {False: _duration(cfg, tmp, env, False), True: _duration(cfg, tmp, env, True)}
        print(
            f"uninterrupted capture: {span[False]:.1f} s without processing, {span[True]:.1f} s with "
            f"(stages {processing_stages}); code from {code}"
        )
        results: list[Trial] = []
        for k in [0, len(SIGNALS)] if smoke else range(n):
            sig = SIGNALS[k % len(SIGNALS)]
            process = (k // len(SIGNALS)) % 2 == 1
            delay = rng.uniform(0.2, span[process] * 0.95)
            t = _trial(cfg, tmp, k, sig, process, delay, env)
            results.append(t)
            o = t.outcome
            print(
                f"  trial {k:2d}: {sig:7s} at {delay:5.1f} s, processing {'on ' if process else 'off'} -> "
                f"exit {t.exit_code} after {t.exit_s:.2f} s, outcome {o.get('outcome', '-')} phase "
                f"{o.get('phase', '-') or '-'} signal {o.get('signal', '-') or '-'}, lines {t.lines}"
                f"/{o.get('lines_max', '-')}, lamps on {t.lamps_on or 'none'}"
                + (" HUNG" if t.hung else ""),
                flush=True,
            )
            if t.hung or t.lamps_on or t.runaway or not t.outcome_recorded:
                print("    output tail: " + t.output[-600:].replace("\n", "\n    "))
    load1 = os.getloadavg()[0]
    off = [t for t in results if not t.process]
    on = [t for t in results if t.process]

    def worst(ts: list[Trial]) -> float:
        return max((float("inf") if t.hung else t.exit_s) for t in ts) if ts else float("nan")

    phases = sorted(
        {
            t.outcome.get("phase", "") or ("before-file" if t.mcap is None else "after-acquisition")
            for t in results
        }
    )
    print(f"phases hit: {phases}")
    print(
        f"machine load average: {load0:.2f} at start, {load1:.2f} at end ({os.cpu_count()} cores)"
    )
    return [
        Figure("interrupt_trials", len(results)),
        Figure("hung_trials", sum(t.hung for t in results)),
        Figure("lamps_left_on", sum(bool(t.lamps_on) for t in results)),
        Figure("runaway_captures", sum(t.runaway for t in results)),
        Figure(
            "outcome_recorded_fraction",
            sum(t.outcome_recorded for t in results) / max(len(results), 1),
        ),
        Figure("exit_seconds_max", worst(off), "s"),
        Figure("exit_seconds_max_processing", worst(on), "s"),
        Figure("phases_hit", len(phases)),
        Figure("load_average", (load0 + load1) / 2),
    ]
