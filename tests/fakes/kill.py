"""SIGKILL a capture mid-scan and measure what survives.

The child process (``python -m tests.fakes.kill CONFIG OUT_DIR FLUSH_LOG [--virtual]``) runs
one real capture (``plantfuse_station.acquisition.capture.capture_once``, no processing) with the recorder
instrumented: after every completed ``Recorder._flush`` (the open chunk finished, its message
indexes written, the file fsynced: the recorder's own definition of "on disk") it appends the
number of line messages the writer had handed to the MCAP writer before that flush to
FLUSH_LOG, with ``os.write`` on an ``O_APPEND`` descriptor (no Python buffering, so the kernel
has it the moment the call returns, and SIGKILL cannot lose it).

The parent (:func:`kill_mid_scan`) starts the child, waits until the log shows the scan under
way, kills it with ``os.kill(pid, SIGKILL)`` and reads the truncated file back with the
salvage reader. ``lines readable / lines flushed`` is the figure the issue asks for; it can
only be 1.0 if every flushed chunk survives intact (lines in chunks the writer finished on its
own between flushes are readable too, so ``readable >= flushed``).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


@dataclass
class KillResult:
    mcap: Path | None
    flushed_lines: int  # lines on disk at the last flush before the kill
    flushes: int
    readable_lines: int
    readable_sequences: list[int]
    report: object  # plantfuse_station.recordings.salvage.SalvageReport
    returncode: int
    child_s: float

    @property
    def ratio(self) -> float:
        """lines readable (of those flushed) / lines flushed."""
        if self.flushed_lines == 0:
            return float("nan")
        return min(self.readable_lines, self.flushed_lines) / self.flushed_lines


def _flush_log(path: Path) -> list[int]:
    try:
        text = path.read_text()
    except FileNotFoundError:
        return []
    return [int(x) for x in text.split("\n")[:-1] if x.strip()]  # the last piece may be torn


def kill_mid_scan(
    config: Path,
    out_dir: Path,
    *,
    kill_after_lines: int,
    delay_s: float = 0.0,
    virtual: bool = False,
    timeout_s: float = 60.0,
) -> KillResult:
    """Run the child, SIGKILL it ``delay_s`` after at least ``kill_after_lines`` lines are
    flushed (a delay that is not a multiple of the flush interval lands mid-chunk)."""
    from plantfuse_station.recordings.salvage import open_mcap

    out_dir.mkdir(parents=True, exist_ok=True)
    log_path = out_dir / "flush.log"
    if log_path.exists():
        log_path.unlink()
    env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    cmd = [sys.executable, "-m", "tests.fakes.kill", str(config), str(out_dir), str(log_path)]
    if virtual:
        cmd.append("--virtual")
    t0 = time.monotonic()
    child = subprocess.Popen(
        cmd, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE
    )
    try:
        while True:
            if child.poll() is not None:
                err = child.stderr.read().decode(errors="replace") if child.stderr else ""
                raise RuntimeError(
                    f"capture finished (rc {child.returncode}) before {kill_after_lines} lines "
                    f"were flushed; flush log {_flush_log(log_path)}\n{err[-2000:]}"
                )
            log = _flush_log(log_path)
            if log and log[-1] >= kill_after_lines:
                time.sleep(delay_s)
                os.kill(child.pid, signal.SIGKILL)
                break
            if time.monotonic() - t0 > timeout_s:
                raise RuntimeError(
                    f"no {kill_after_lines} flushed lines within {timeout_s} s: {log}"
                )
            time.sleep(0.005)
        child.wait(10)
    finally:
        if child.poll() is None:
            child.kill()
            child.wait(10)
    child_s = time.monotonic() - t0
    log = _flush_log(log_path)  # final: nothing can be appended after the kill
    mcaps = sorted(out_dir.glob("*.mcap"))
    if not mcaps:
        raise RuntimeError(f"no capture file in {out_dir}")
    src = open_mcap(mcaps[-1])
    with src:
        seqs = [m.sequence for _s, _c, m in src.iter_messages(topics={"/line_camera/line"})]
        report = src.report
    return KillResult(
        mcaps[-1],
        log[-1] if log else 0,
        len(log),
        len(seqs),
        seqs,
        report,
        child.returncode,
        child_s,
    )


# ------------------------------------------------------------------------------ child
def _instrument(log_fd: int) -> None:
    from tests.fakes.flushes import FlushCounter

    FlushCounter(on_flush=lambda n: os.write(log_fd, f"{n}\n".encode())).install(setattr)


def main(argv: list[str]) -> int:
    import argparse

    p = argparse.ArgumentParser()
    p.add_argument("config")
    p.add_argument("out_dir")
    p.add_argument("flush_log")
    p.add_argument("--virtual", action="store_true")
    args = p.parse_args(argv)
    fd = os.open(args.flush_log, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    _instrument(fd)
    from plantfuse_station.acquisition.capture import capture_once
    from plantfuse_station.config import load_station

    capture_once(
        load_station(args.config),
        "killed-plant",
        Path(args.out_dir),
        process=False,
        virtual=args.virtual,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
