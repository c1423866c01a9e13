"""A night unattended on the simulator: a schedule, a disk that fills and is freed, a second
daemon, captures started by hand beside the running daemon.

The daemon (``Daemon`` with the small test station ``tests/configs/daemon_pushbroom.yaml``) runs
on a real-time loop -- the wall clock, as ``plantfuse run`` does on a simulated station -- with
one capture every ``SLOT_S`` for ``NIGHT_S``, its output root on a tmpfs of ``DISK_MB`` this
benchmark mounts (root only; without it the disk-full part is left out and
``disk_full_tested`` is 0). During the night:

* the disk is filled to the last byte in the middle of the second capture's scan, as a ``dd``
  beside it would, and freed again once the daemon has skipped a slot (it pauses its schedule);
* ``plantfuse run`` is started on the same station file (a second daemon: it must refuse with
  exit 9 and one line);
* ``plantfuse capture`` is started by hand twice: once as an operator would (it finds the
  daemon's socket and is queued there, exit 0), once with a ``--socket`` that is not the
  daemon's, so it tries to take the station itself (exit 9, one line).

Figures (``benchmarks/results/night.json``): ``captures_scheduled`` (slots that came due:
captured, retried or skipped), ``captures_completed``, ``failures`` (failed captures, skipped
slots and refused commands) and ``failures_explained`` (of those, the ones with a reason, and
for the commands one line with the documented exit code), ``tracebacks`` (``Traceback`` in the
commands' output, ``--- Logging error ---`` in this process's stderr, error records with a
traceback in the daemon's log), ``lamps_left_on`` (lamps whose last record in any capture file
is on, plus the simulated lamps on at the end), ``lines_lost_recorded`` (lines an outcome
counts that its file does not hold).
"""

from __future__ import annotations

import io
import json
import logging
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import yaml

from benchmarks.common import Figure

ROOT = Path(__file__).resolve().parents[1]
STATION = ROOT / "tests" / "configs" / "daemon_pushbroom.yaml"
DISK_MB = 48
SLOT_S = 20.0
NIGHT_S = 240.0
RECHECK_S = 5.0  # the daemon's free-space recheck while paused (30 s in service)


class _Tee(io.TextIOBase):
    def __init__(self, inner) -> None:
        self.inner, self.text = inner, []

    def write(self, s: str) -> int:
        self.text.append(s)
        return self.inner.write(s)

    def flush(self) -> None:
        self.inner.flush()


class _Tracebacks(logging.Handler):
    def __init__(self) -> None:
        super().__init__(logging.ERROR)
        self.count = 0

    def emit(self, record: logging.LogRecord) -> None:
        if record.exc_info:
            self.count += 1


def _mount(path: Path) -> bool:
    path.mkdir(parents=True, exist_ok=True)
    if os.geteuid() != 0:
        return False
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={DISK_MB}m", "tmpfs", str(path)], capture_output=True)
    return r.returncode == 0


def _station_file(work: Path) -> Path:
    data = yaml.safe_load(STATION.read_text())
    data["storage"] = {"min_free_mb": 0, "flush_interval_s": 0.05}
    data["processing"]["stages"] = []
    path = work / "station.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def _cli(args: list[str], env: dict[str, str]) -> tuple[int, str]:
    r = subprocess.run([sys.executable, "-m", "plantfuse_station.cli", *args], capture_output=True, text=True,
                       env=env, timeout=300, cwd=ROOT)
    return r.returncode, r.stdout + r.stderr


def _file_counts(mcap: Path) -> tuple[int, int, dict[str, bool]]:
    """(lines the outcome counts, lines in the file, each lamp's last recorded state)."""
    from mcap.reader import make_reader

    from plantfuse_station.recordings import schemas

    lines, lamps, outcome = 0, {}, {}
    with open(mcap, "rb") as f:
        reader = make_reader(f)
        for _, channel, message in reader.iter_messages(topics=[schemas.TOPIC_LINE, schemas.TOPIC_LIGHTS]):
            if channel.topic == schemas.TOPIC_LINE:
                lines += 1
            else:
                d = json.loads(message.data)
                lamps[d["name"]] = bool(d["on"])
        for m in reader.iter_metadata():
            if m.name == "outcome":
                outcome = json.loads(m.metadata["json"])
    return int(outcome.get("lines_recorded", 0)), lines, lamps


class _Night:
    """The daemon on its thread and the events of the night."""

    def __init__(self, work: Path, disk: Path, full_disk: bool) -> None:
        from plantfuse_station.config import load_station
        from plantfuse_station.operation.observer import DaemonObserver
        from plantfuse_station.operation import daemon as daemon_module
        from plantfuse_station.operation.daemon import Daemon
        from plantfuse_station.operation.scheduler import Schedule

        daemon_module.DISK_RECHECK_S = RECHECK_S
        self.station_file = _station_file(work)
        self.disk, self.full_disk = disk, full_disk
        self.filler: Path | None = None
        night = self

        class Filler(DaemonObserver):
            def on_progress(self, plant_id, phase, fraction, detail):
                if night.full_disk and night.filler is None and phase == "scan" and fraction > 0.5 \
                        and night.daemon.stats.scheduled >= 1 and plant_id.startswith("N-"):
                    night.filler = fill_disk(night.disk)
                    time.sleep(0.3)  # the recorder's next flush meets the full disk

        schedule = Schedule.model_validate({"timezone": "UTC", "max_wait_s": SLOT_S, "overlap": "skip",
                                            "entries": [{"name": "night", "every": SLOT_S,
                                                         "plants": ["N-01"]}], "retry": {"attempts": 1}})
        self.daemon = Daemon(load_station(self.station_file), schedule, out_dir=disk,
                             until_ns=time.time_ns() + int(NIGHT_S * 1e9), observers=[Filler()])
        self.code: int | None = None
        self.thread = threading.Thread(target=self._main, daemon=True)

    def _main(self) -> None:
        from drivers.sim.timeloop import run

        self.code = run(self.daemon.run(), virtual=False)

    def wait_for(self, cond, timeout: float) -> bool:
        t0 = time.monotonic()
        while not cond():
            if time.monotonic() - t0 > timeout or not self.thread.is_alive():
                return False
            time.sleep(0.2)
        return True


def fill_disk(folder: Path) -> Path:
    """Fill the file system of ``folder`` to the last byte, as a `dd` beside a capture would (the
    disk-full tests use it too); returns the filler file, whose removal frees the room."""
    import errno

    filler = folder / "filler.bin"
    fd = os.open(filler, os.O_WRONLY | os.O_CREAT, 0o600)
    block = bytes(1 << 20)
    try:
        while True:
            try:
                os.write(fd, block)
            except OSError as e:
                if e.errno != errno.ENOSPC:
                    raise
                if len(block) == 1:
                    break
                block = block[: len(block) // 16]
    finally:
        os.close(fd)
    return filler


def _events(night: _Night, env: dict[str, str]) -> list[tuple[str, int, int, str]]:
    """The commands of the night: (what, exit code, expected code, output)."""
    d = night.daemon
    night.wait_for(lambda: d.state in ("idle", "capturing", "paused"), 60)
    out = []
    code, text = _cli(["run", "--config", str(night.station_file), "--out", str(night.disk)], env)
    out.append(("second daemon", code, 9, text))
    code, text = _cli(["capture", "--config", str(night.station_file), "--plant", "M-01", "--no-process",
                       "--no-progress"], env)
    out.append(("capture through the daemon", code, 0, text))
    code, text = _cli(["capture", "--config", str(night.station_file), "--plant", "M-02", "--no-process",
                       "--no-progress", "--socket", str(night.disk / "not-the-daemon.sock")], env)
    out.append(("capture beside the daemon", code, 9, text))
    return out


def run(quick: bool = False, smoke: bool = False) -> list[Figure]:
    """One night (its schedule is already minutes of wall clock: ``quick`` and ``smoke`` run the
    same night)."""
    work = Path(tempfile.mkdtemp(prefix="night-"))
    disk = work / "disk"
    full_disk = _mount(disk)
    os.environ["XDG_RUNTIME_DIR"] = str(work / "run")  # this night's own sockets and station locks
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    tee, tracebacks = _Tee(sys.stderr), _Tracebacks()
    sys.stderr = tee
    logging.getLogger().addHandler(tracebacks)
    try:
        night = _Night(work, disk, full_disk)
        night.thread.start()
        commands = _events(night, env)
        if full_disk:  # room again once the paused daemon has skipped a slot
            night.wait_for(lambda: night.filler is not None and night.daemon.stats.skipped > 0, NIGHT_S)
            if night.filler is not None:
                night.filler.unlink()
        night.thread.join(NIGHT_S + 300)
        return _score(night, commands, tee, tracebacks, full_disk)
    finally:
        sys.stderr = tee.inner
        logging.getLogger().removeHandler(tracebacks)
        if full_disk:
            subprocess.run(["umount", "-l", str(disk)], capture_output=True)


def _score(night: _Night, commands, tee: _Tee, tracebacks: _Tracebacks, full_disk: bool) -> list[Figure]:
    d = night.daemon
    hist = list(d.history)
    scheduled = sum(1 for h in hist if h["source"] != "manual") + len(d.skipped) + d.stats.missed
    failed = [h for h in hist if h["outcome"] != "completed"]
    explained = sum(1 for h in failed if h.get("reason")) + sum(1 for s in d.skipped if s.get("reason"))
    explained += sum(1 for _, code, want, text in commands
                     if want != 0 and code == want and len([ln for ln in text.splitlines() if ln.strip()]) == 1)
    failures = len(failed) + len(d.skipped) + sum(1 for _, _, want, _ in commands if want != 0)
    lost = lamps_on = 0
    for mcap in sorted(night.disk.glob("*.mcap")):
        counted, held, lamps = _file_counts(mcap)
        lost += max(0, counted - held)
        lamps_on += sum(1 for on in lamps.values() if on)
    if d.station is not None and d.station.world is not None:
        lamps_on += sum(1 for lamp in d.station.world.lamps.values() if lamp.on)
    n_tb = sum(text.count("Traceback") for _, _, _, text in commands)
    n_tb += "".join(tee.text).count("--- Logging error ---") + tracebacks.count
    for what, code, want, text in commands:
        print(f"  {what}: exit {code} (want {want}): {text.strip().splitlines()[-1] if text.strip() else ''}")
    for h in failed:
        print(f"  {h['plant_id']} {h['source']}: {h['outcome']}: {h['reason']}")
    return [Figure("captures_scheduled", scheduled), Figure("captures_completed", d.stats.completed),
            Figure("failures", failures), Figure("failures_explained", explained), Figure("tracebacks", n_tb),
            Figure("lamps_left_on", lamps_on), Figure("lines_lost_recorded", lost),
            Figure("disk_full_tested", int(full_disk and any(h.get("reason", "").startswith("disk full")
                                                             for h in hist))),
            Figure("daemon_exit_code", night.code if night.code is not None else -1)]
