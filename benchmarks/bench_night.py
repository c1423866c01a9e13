"""A night unattended on the simulator: a schedule, a disk that fills and is freed, a second
daemon, captures started by hand beside the running daemon.

The daemon (``Daemon`` with the small test station ``tests/configs/daemon_pushbroom.yaml``) runs
on a real-time loop -- the wall clock, as ``plantfuse run`` does on a simulated station -- with
one capture every ``SLOT_S`` for ``NIGHT_S``, its output root on a tmpfs of ``DISK_MB`` this
benchmark mounts (root only; without it the disk-full part is left out and
``disk_full_tested`` is 0). During the night:

* the disk is filled to the last byte early in the second capture's scan, as a ``dd``
  beside it would, and freed again once the daemon has skipped a slot because it paused its
  schedule (``disk_full_tested``: 1 when a capture stopped with ``disk full`` and a slot was
  then skipped as paused);
* ``plantfuse run`` is started on the same station file (a second daemon: it must refuse with
  exit 9 and one line);
* ``plantfuse capture`` is started by hand twice: once as an operator would (it finds the
  daemon's socket and is queued there, exit 0), once with a ``--socket`` that is not the
  daemon's, so it tries to take the station itself (exit 9, one line);
* in the morning (the last slot done, the daemon still serving) the status page and
  ``plantfuse status`` are read side by side: the captures that still fit, the lamps, the last
  captures and their outcomes, the counts (``morning_mismatches``: what the two disagree on);
* one of the night's recordings is cut short inside its scan, as a crash would leave it, and
  replayed (``plantfuse replay``): it must exit 10 (partial) with its products marked partial
  (``truncated_replay_partial``).

Figures (``benchmarks/results/night.json``): ``captures_scheduled`` (slots that came due:
captured, retried or skipped), ``captures_completed``, ``failures`` (failed captures, skipped
slots and refused commands) and ``failures_explained`` (of those, the ones with a reason, and
for the commands one line with the documented exit code), ``tracebacks`` (``Traceback`` in the
commands' output, ``--- Logging error ---`` in this process's stderr, error records with a
traceback in the daemon's log), ``lamps_left_on`` (lamps whose last record in any capture file
is on, plus the simulated lamps on at the end), ``lines_lost_recorded`` (lines an outcome
counts that its file does not hold), ``morning_mismatches`` (0: the page and ``status`` agree)
and ``truncated_replay_partial`` (1: the cut recording replayed with exit 10, marked partial).
"""

from __future__ import annotations

import io
import json
import logging
import os
import re
import shutil
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request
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
        self.inner = inner
        self.text: list[str] = []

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
    r = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={DISK_MB}m", "tmpfs", str(path)], capture_output=True
    )
    return r.returncode == 0


def _station_file(work: Path) -> Path:
    data = yaml.safe_load(STATION.read_text())
    data["storage"] = {"min_free_mb": 0, "flush_interval_s": 0.05}
    data["processing"]["stages"] = []
    path = work / "station.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def _cli(args: list[str], env: dict[str, str]) -> tuple[int, str]:
    r = subprocess.run(
        [sys.executable, "-m", "plantfuse_station.cli", *args],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
        cwd=ROOT,
    )
    return r.returncode, r.stdout + r.stderr


def _file_counts(mcap: Path) -> tuple[int, int, dict[str, bool]]:
    """(lines the outcome counts, lines in the file, each lamp's last recorded state)."""
    from mcap.reader import make_reader

    from plantfuse_station.recordings import schemas

    lines, lamps, outcome = 0, {}, {}
    with open(mcap, "rb") as f:
        reader = make_reader(f)
        for _, channel, message in reader.iter_messages(
            topics=[schemas.TOPIC_LINE, schemas.TOPIC_LIGHTS]
        ):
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
        from plantfuse_station.monitor_config import WebConfig
        from plantfuse_station.operation.observer import DaemonObserver
        from plantfuse_station.monitor.web import WebServer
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
                if (
                    night.full_disk
                    and night.filler is None
                    and phase == "scan"
                    and fraction > 0.3
                    and night.daemon.stats.scheduled >= 1
                    and plant_id.startswith("N-")
                ):
                    night.filler = fill_disk(night.disk)
                    time.sleep(0.3)  # the recorder's next flush meets the full disk

        schedule = Schedule.model_validate(
            {
                "timezone": "UTC",
                "max_wait_s": SLOT_S,
                "overlap": "skip",
                "entries": [{"name": "night", "every": SLOT_S, "plants": ["N-01"]}],
                "retry": {"attempts": 1},
            }
        )
        self.web = WebServer(WebConfig(host="127.0.0.1", port=0))
        self.started = time.monotonic()
        self.daemon = Daemon(
            load_station(self.station_file),
            schedule,
            out_dir=disk,
            until_ns=time.time_ns() + int(NIGHT_S * 1e9),
            observers=[Filler(), self.web],
        )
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
    code, text = _cli(
        [
            "capture",
            "--config",
            str(night.station_file),
            "--plant",
            "M-01",
            "--no-process",
            "--no-progress",
        ],
        env,
    )
    out.append(("capture through the daemon", code, 0, text))
    code, text = _cli(
        [
            "capture",
            "--config",
            str(night.station_file),
            "--plant",
            "M-02",
            "--no-process",
            "--no-progress",
            "--socket",
            str(night.disk / "not-the-daemon.sock"),
        ],
        env,
    )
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
            night.wait_for(
                lambda: (
                    night.filler is not None
                    and any("schedule paused" in sk.reason for sk in night.daemon.skipped)
                ),
                NIGHT_S,
            )
            print(
                f"  disk: {'filled during a scan' if night.filler else 'never filled (no scan seen past half)'}"
            )
            if night.filler is not None:
                night.filler.unlink()
        else:
            print("  disk: not filled (a tmpfs mount needs root)")
        morning = _morning(night, env)
        night.thread.join(NIGHT_S + 300)
        replay = _truncated_replay(night, work, env)
        return _score(night, commands, tee, tracebacks, full_disk, morning, replay)
    finally:
        sys.stderr = tee.inner
        logging.getLogger().removeHandler(tracebacks)
        if full_disk:
            subprocess.run(["umount", "-l", str(disk)], capture_output=True)


def _get(port: int, path: str) -> str:
    with urllib.request.urlopen(f"http://127.0.0.1:{port}{path}", timeout=30) as r:
        return r.read().decode()


def _page_view(port: int) -> dict:
    """What the status page shows: captures that still fit, each lamp's state, the last
    captures and their outcomes (the ids and classes its template gives them)."""
    html = _get(port, "/")
    fit = re.search(r'id="fit">([^<]*)<', html)
    lamps = dict(re.findall(r'id="lamp-([^"]+)" class="lamp-[^"]*">([^<]*)<', html))
    last = re.findall(
        r'<a href="/captures/[^"]*">([^<]+)</a></td>\s*<td class="outcome-[^"]*">([^<]+)<', html
    )
    return {"fit": fit.group(1).strip() if fit else None, "lamps": lamps, "last": last}


def _status_view(night: _Night, env: dict[str, str]) -> tuple[dict, dict]:
    """What ``plantfuse status`` says, as text (the disk line) and as JSON."""
    args = ["status", "--config", str(night.station_file), "--out", str(night.disk)]
    _, text = _cli(args, env)
    _, js = _cli([*args, "--json"], env)
    fit = re.search(r"(\d+) more capture\(s\) fit", text)
    st = json.loads(js[js.index("{") :]) if "{" in js else {}
    return {"fit": fit.group(1) if fit else None, "text": text}, st


def _morning(night: _Night, env: dict[str, str]) -> dict:
    """The page and ``status`` read side by side right after a capture of the night's last slots
    ends, while the daemon still serves: the mismatches between them (empty when they agree). The
    page is read before and after ``status``; when a capture ran in between (the page changed),
    the reading is taken again after the next capture."""
    d = night.daemon
    night.wait_for(lambda: time.monotonic() - night.started > NIGHT_S - SLOT_S * 4.75, NIGHT_S + 60)
    for _ in range(3):
        n = len(d.history)
        if not night.wait_for(
            lambda n=n: len(d.history) > n and d.state == "idle" and d.current is None, SLOT_S * 1.5
        ):
            break
        port = night.web.port
        if port is None or not night.thread.is_alive():
            break
        page = _page_view(port)
        status_text, st = _status_view(night, env)
        if _page_view(port) == page:
            return {"mismatches": _compare(night, page, status_text, st)}
    return {"mismatches": ["the page and status could not be read between two captures"]}


def _compare(night: _Night, page: dict, status_text: dict, st: dict) -> list[str]:
    d = night.daemon
    mismatches = []
    if page["fit"] != status_text["fit"]:
        mismatches.append(
            f"captures that still fit: page {page['fit']}, status {status_text['fit']}"
        )
    status_last = [(r.get("capture_id") or "", r.get("outcome") or "") for r in st.get("last", [])]
    page_last = [(cid.strip(), outcome.strip()) for cid, outcome in page["last"]]
    if not page_last or sorted(page_last) != sorted(status_last[-len(page_last) :]):
        mismatches.append(f"last captures: page {page_last}, status {status_last}")
    lamps_page = {k: v.strip() for k, v in page["lamps"].items()}
    if d.station is not None and d.station.world is not None:
        lamps_sim = {k: "on" if lamp.on else "off" for k, lamp in d.station.world.lamps.items()}
        if any(lamps_page.get(k) != v for k, v in lamps_sim.items()):
            mismatches.append(f"lamps: page {lamps_page}, station {lamps_sim}")
    stats = st.get("stats") or {}
    if stats.get("completed") != d.stats.completed:
        mismatches.append(f"completed: status {stats.get('completed')}, daemon {d.stats.completed}")
    print(
        f"  morning: page fit {page['fit']}, status fit {status_text['fit']}, lamps {lamps_page}, "
        f"{len(page_last)} last captures on the page, {len(status_last)} in status"
    )
    return mismatches


def _cut_inside_scan(src: Path, dst: Path) -> None:
    """Copy ``src`` cut in the middle of a chunk of line messages written before the outcome
    (the file a crash mid-scan leaves: no summary, no outcome)."""
    from mcap.reader import make_reader

    from plantfuse_station.recordings import schemas

    with open(src, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    line_channels = {cid for cid, ch in summary.channels.items() if ch.topic == schemas.TOPIC_LINE}
    chunks = sorted(
        (c for c in summary.chunk_indexes if set(c.message_index_offsets) & line_channels),
        key=lambda c: c.chunk_start_offset,
    )
    cut = chunks[len(chunks) // 2]
    with open(src, "rb") as f:
        data = f.read(cut.chunk_start_offset + cut.chunk_length // 2)
    dst.write_bytes(data)


def _truncated_replay(night: _Night, work: Path, env: dict[str, str]) -> dict:
    """Replay a night recording cut short inside its scan: exit 10 and products marked partial."""
    done = [h for h in night.daemon.history if h.outcome == "completed" and h.mcap]
    if not done:
        return {"partial": 0, "detail": "no completed capture to cut"}
    cut = work / "cut.mcap"
    _cut_inside_scan(Path(str(done[0].mcap)), cut)
    out = work / "cut-products"
    code, text = _cli(["replay", str(cut), "--out", str(out), "--stages", "preview"], env)
    try:
        manifest = json.loads((out / "products.json").read_text())
    except (OSError, ValueError):
        manifest = {}
    shutil.rmtree(out, ignore_errors=True)
    ok = code == 10 and manifest.get("partial") is True
    last = text.strip().splitlines()[-1] if text.strip() else ""
    print(f"  truncated replay: exit {code} (want 10), partial {manifest.get('partial')}: {last}")
    return {"partial": int(ok), "tracebacks": text.count("Traceback")}


def _score(
    night: _Night,
    commands,
    tee: _Tee,
    tracebacks: _Tracebacks,
    full_disk: bool,
    morning: dict,
    replay: dict,
) -> list[Figure]:
    d = night.daemon
    hist = list(d.history)
    scheduled = sum(1 for h in hist if h.source != "manual") + len(d.skipped) + d.stats.missed
    failed = [h for h in hist if h.outcome != "completed"]
    explained = sum(1 for h in failed if h.reason) + sum(1 for s in d.skipped if s.reason)
    explained += sum(
        1
        for _, code, want, text in commands
        if want != 0 and code == want and len([ln for ln in text.splitlines() if ln.strip()]) == 1
    )
    failures = len(failed) + len(d.skipped) + sum(1 for _, _, want, _ in commands if want != 0)
    lost = lamps_on = 0
    for mcap in sorted(night.disk.glob("*.mcap")):
        counted, held, lamps = _file_counts(mcap)
        lost += max(0, counted - held)
        lamps_on += sum(1 for on in lamps.values() if on)
    if d.station is not None and d.station.world is not None:
        lamps_on += sum(1 for lamp in d.station.world.lamps.values() if lamp.on)
    n_tb = sum(text.count("Traceback") for _, _, _, text in commands)
    n_tb += (
        "".join(tee.text).count("--- Logging error ---")
        + tracebacks.count
        + replay.get("tracebacks", 0)
    )
    for what, code, want, text in commands:
        print(
            f"  {what}: exit {code} (want {want}): {text.strip().splitlines()[-1] if text.strip() else ''}"
        )
    for h in failed:
        print(f"  {h.plant_id} {h.source}: {h.outcome}: {h.reason}")
    for sk in d.skipped:
        print(f"  {sk.plant_id} slot skipped: {sk.reason}")
    for m in morning["mismatches"]:
        print(f"  morning mismatch: {m}")
    return [
        Figure("captures_scheduled", scheduled),
        Figure("captures_completed", d.stats.completed),
        Figure("failures", failures),
        Figure("failures_explained", explained),
        Figure("tracebacks", n_tb),
        Figure("lamps_left_on", lamps_on),
        Figure("lines_lost_recorded", lost),
        Figure(
            "disk_full_tested",
            int(
                full_disk
                and any(h.reason.startswith("disk full") for h in hist)
                and any("schedule paused" in sk.reason for sk in d.skipped)
            ),
        ),
        Figure("morning_mismatches", len(morning["mismatches"])),
        Figure("truncated_replay_partial", replay["partial"]),
        Figure("daemon_exit_code", night.code if night.code is not None else -1),
    ]
