"""Plants per hour: the daemon on a schedule of back-to-back captures, processing in its workers.

For each station family the :class:`~plantfuse_station.operation.daemon.Daemon` runs, on a
real-time loop (the wall clock, as ``plantfuse run`` does on a simulated station), a schedule
with a slot every second and ``overlap: wait``, so a new capture starts as soon as the previous
one is recorded; each recorded capture goes to the processing queue (the station file's
``processing.stages`` in ``processing.workers`` worker processes) as in production. The run
lasts ``DURATION_S`` per station (the full form: full-size ``configs/*.sim.yaml``, 582 bands
pushbroom, 15 views snapshot, 10 minutes each; it needs a quiet machine), then the daemon stops
gracefully (the running capture and the pending processing finish).

Figures, per family (``pushbroom_...``, ``snapshot_...``):

* ``plants_per_hour``: captures completed inside the window, per hour of window;
* ``capture_s_mean``: wall time of one capture (start to outcome);
* ``processing_backlog_at_end``: captures recorded but not yet processed when the window
  closed (goal 0: processing keeps up with acquisition), and ``processing_drain_s``: how long
  the graceful stop then took to finish them;
* ``window_s``: from the first capture's start (``startup_s`` after the daemon's) to the end;
* ``device_idle_share``: the share of the window with no capture running (the devices waiting
  for the computer: recorder close, queueing, the scheduler), from the captures' own start and
  end times;
* ``processing_failed``: processing jobs that did not succeed;
* ``cpu_seconds``: CPU time of this process and its finished children over the run.

``--smoke``: the small test stations (``tests/configs/daemon_*.yaml``, preview stage only) for
``SMOKE_S`` each: seconds, and the figures only say that the benchmark runs.
"""

from __future__ import annotations

import os
import shutil
import tempfile
import threading
import time
from pathlib import Path

from benchmarks.common import Figure

ROOT = Path(__file__).resolve().parents[1]
FULL = {
    "pushbroom": ROOT / "configs" / "pushbroom.sim.yaml",
    "snapshot": ROOT / "configs" / "snapshot.sim.yaml",
}
SMALL = {
    "pushbroom": ROOT / "tests" / "configs" / "daemon_pushbroom.yaml",
    "snapshot": ROOT / "tests" / "configs" / "daemon_snapshot.yaml",
}
DURATION_S = 600.0
QUICK_S = 120.0
SMOKE_S = 40.0
POLL_S = 0.2


def _cpu_seconds() -> float:
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


def run_station(config: Path, duration_s: float, out: Path) -> dict[str, float]:
    """One family's run (module docstring); returns its figures without the family prefix."""
    from drivers.sim.timeloop import run
    from plantfuse_station.config import load_station
    from plantfuse_station.operation.daemon import Daemon
    from plantfuse_station.operation.scheduler import Schedule

    cfg = load_station(config)
    schedule = Schedule.model_validate(
        {
            "timezone": "UTC",
            "overlap": "wait",
            "max_wait_s": duration_s + 60.0,
            "entries": [{"name": "throughput", "every": 1.0, "plants": ["T-01"]}],
            "retry": {"attempts": 1},
        }
    )
    start_ns = time.time_ns()
    until_ns = start_ns + int(duration_s * 1e9)
    daemon = Daemon(
        cfg,
        schedule,
        out_dir=out,
        socket=out / "daemon.sock",
        status=out / "status.json",
        until_ns=until_ns,
    )
    # the outcomes' own nanosecond times (the history's ISO times are whole seconds)
    spans: list[tuple[int, int, str]] = []
    record = daemon._record

    def keep(job, result):
        o = result.outcome
        if o.started_ns and o.ended_ns:
            spans.append((int(o.started_ns), int(o.ended_ns), o.outcome))
        return record(job, result)

    daemon._record = keep  # type: ignore[method-assign]
    code: list[int] = []
    thread = threading.Thread(
        target=lambda: code.append(run(daemon.run(), virtual=False)), daemon=True
    )
    cpu0 = _cpu_seconds()
    thread.start()
    backlog = None
    while thread.is_alive():
        if backlog is None and time.time_ns() >= until_ns:
            backlog = daemon.queue.pending  # read across threads: an int, a snapshot is enough
        time.sleep(POLL_S)
    thread.join()
    drain_s = (time.time_ns() - until_ns) / 1e9
    if not code or code[0] != 0:
        raise RuntimeError(
            f"{config.name}: daemon exited with {code[0] if code else 'no code'} "
            f"({daemon.stop_reason})"
        )
    if not spans:
        raise RuntimeError(
            f"{config.name}: no capture started in {duration_s:.0f} s (daemon start-up: "
            f"{daemon.stop_reason or 'no reason given'})"
        )
    # the window opens with the first capture (the daemon's start-up is not the steady state)
    window = (min(s for s, _, _ in spans), until_ns)
    busy_ns, done, capture_s = 0, 0, []
    for s, e, outcome in spans:
        capture_s.append((e - s) / 1e9)
        busy_ns += max(0, min(e, window[1]) - max(s, window[0]))
        if outcome == "completed" and e <= window[1]:
            done += 1
    results = daemon.queue.done
    window_s = (window[1] - window[0]) / 1e9
    return {
        "plants_per_hour": done / (window_s / 3600.0),
        "captures_completed": float(done),
        "captures": float(len(capture_s)),
        "capture_s_mean": sum(capture_s) / len(capture_s) if capture_s else float("nan"),
        "processing_backlog_at_end": float(
            backlog if backlog is not None else daemon.queue.pending
        ),
        "processing_drain_s": max(drain_s, 0.0),
        "processing_done": float(len(results)),
        "processing_failed": float(sum(1 for r in results if not r.ok)),
        "device_idle_share": 1.0 - busy_ns / (window[1] - window[0]),
        "cpu_seconds": _cpu_seconds() - cpu0,
        "window_s": window_s,
        "startup_s": (window[0] - start_ns) / 1e9,
    }


def run(quick: bool = False, smoke: bool = False) -> list[Figure]:
    """``smoke``: the small test stations for ``SMOKE_S`` each; ``quick``: the full-size
    stations for ``QUICK_S`` each."""
    configs = SMALL if smoke else FULL
    duration = SMOKE_S if smoke else QUICK_S if quick else DURATION_S
    figs: list[Figure] = []
    units = {
        "plants_per_hour": "1/h",
        "capture_s_mean": "s",
        "processing_drain_s": "s",
        "cpu_seconds": "s",
        "window_s": "s",
        "startup_s": "s",
    }
    for family, config in configs.items():
        out = Path(tempfile.mkdtemp(prefix=f"bench-throughput-{family}-"))
        try:
            got = run_station(config, duration, out)
        finally:
            shutil.rmtree(out, ignore_errors=True)
        print(
            f"{family}: {got['captures_completed']:.0f} captures in {duration:.0f} s, "
            f"{got['plants_per_hour']:.1f} plants/h, backlog {got['processing_backlog_at_end']:.0f}, "
            f"idle {100 * got['device_idle_share']:.1f} %",
            flush=True,
        )
        figs += [Figure(f"{family}_{k}", v, units.get(k, "")) for k, v in got.items()]
    figs.append(Figure("load_average_1min", os.getloadavg()[0]))
    return figs
