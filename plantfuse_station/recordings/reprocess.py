"""Reprocessing a season of captures: replay many MCAP files through the pipeline, in parallel.

One capture is one *job*: replay the MCAP (:func:`plantfuse_station.recordings.replay.load_capture`), run the
pipeline stages into a private temporary directory, write a manifest, then move the directory
into place with a rename. The shape follows make: a product records the content hash of
everything it was made from (its *key*), and a capture whose key is unchanged is skipped.

Key (``manifest.json["key"]``), all content hashes, never times or paths:

* ``capture_sha256``: the MCAP file, hashed streaming in 1 MiB chunks. The digest is cached in
  ``OUT/.hashes`` against the file's inode, size, mtime and ctime (any write changes the last
  two, and ctime cannot be set back), so a rerun over an unchanged season reads no capture;
  ``rehash=True`` (``--rehash``) ignores the cache. As in git's "racy" check, a file changed
  less than ``RACY_NS`` before it was hashed is not cached (file times are coarse: a write in
  the same clock tick as the hash would not show), so a capture still being written is always
  hashed again;
* ``calibration_sha256``: the ``--calibration`` file's bytes (``null``: the calibration recorded
  in the capture, which the capture hash already covers);
* ``reference_model_sha256``: the reference model file, or every file of a model directory;
* ``input_files``: files the stages read beyond the capture (``--input-file``, e.g. the station
  geometry file the correction stage loads), by name and content hash;
* ``stages``: the stage list, in order (``"recorded"``: the stages each capture's recorded
  station config names, which the capture hash covers);
* ``software``: this package's version, a hash of the source files that shape a product (the
  pipeline, replay, stages, ``processing/``, ``calibration/``) and the versions of the numerical
  libraries. It is computed on the worker that runs the job, since that is the code that runs.

Atomicity. A job writes into ``OUT/.partial/<name>.<random>/`` and commits with ``os.replace``; an
existing (outdated) product is first renamed into ``.partial`` and deleted after the commit. A run
killed at any moment therefore leaves either the old product, the new one, or none, never a mix;
``.partial`` is emptied when the next run starts (under an exclusive lock on ``OUT/.lock``, so two
runs never share an output directory). Product files carry no wall-clock time, host or
temporary path, so the same inputs give the same bytes on any machine and any executor; metrics
named ``*_seconds`` (a stage's wall time, e.g. the fusion stage's ``fusion_seconds``) are run
timings and go to the index only, never into the manifest.

Layout of ``OUT``: ``<capture path relative to the captures' common folder>/`` (the stages'
files and ``manifest.json``), ``index.csv`` (+ ``index.parquet`` with pyarrow), ``reprocess.log``
(the local workers' log: stage tracebacks), ``.lock``, ``.hashes/`` (the digest cache) and,
while a run is going, ``.partial/``.

Memory. A worker runs one job at a time and holds one capture (replay memory-maps or streams the
cube); results sent back are a few scalars. Locally, ``ProcessPoolExecutor(max_tasks_per_child=N)``
replaces each worker process after N captures, so fragmentation or a leak in a stage cannot grow
without bound, and a worker that dies (out of memory, killed) is retried once in a fresh pool and
then reported failed. On Dask, start workers with one thread each and a memory limit
(``dask worker ADDRESS --nworkers K --nthreads 1 --memory-limit 4GiB``): the nanny restarts a
worker that exceeds it, the scheduler retries its job, and a job that keeps killing workers ends
as ``KilledWorker`` and is reported failed. :func:`check_dask_workers` warns about workers
without a limit or with more than one thread.
"""

from __future__ import annotations

import contextlib
import fcntl
import glob as globmod
import hashlib
import importlib
import json
import logging
import math
import os
import shutil
import socket
import time
import uuid
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from datetime import datetime, timezone
from functools import lru_cache
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Iterable, Iterator, Sequence, cast

from plantfuse_station.recordings.processing_queue import product_clouds, write_products_folder

if TYPE_CHECKING:
    from plantfuse_station.stages.contracts import RecordingInfo

log = logging.getLogger(__name__)

MANIFEST = "manifest.json"
MANIFEST_FORMAT = 1
PARTIAL = ".partial"
HASH_CACHE = ".hashes"
RACY_NS = 2_000_000_000
LOCK = ".lock"
INDEX_CSV = "index.csv"
INDEX_PARQUET = "index.parquet"
WORKER_LOG = "reprocess.log"
CHUNK = 1 << 20
MCAP_MAGIC = b"\x89MCAP0\r\n"
NOT_CAPTURE_PROFILES = frozenset({"plantfuse-products"})
DEFAULT_TASKS_PER_CHILD = 8
TIMING_SUFFIX = "_seconds"  # metrics so named are run timings, kept out of the manifest
INDEX_COLUMNS = ("capture", "plant", "time", "station", "outcome", "reason", "product")

# files whose content shapes a product (relative to the repository/site-packages root)
_SOFTWARE_SOURCES = (
    "plantfuse_station/stages/pipeline.py",
    "plantfuse_station/recordings/replay.py",
    "plantfuse_station/recordings/schemas.py",
    "plantfuse_station/recordings/reprocess.py",
    "plantfuse_station/stages",
    "processing",
    "calibration",
    "drivers/geometry.py",
)
_SOFTWARE_LIBRARIES = (
    "numpy",
    "scipy",
    "opencv-python-headless",
    "open3d",
    "SimpleITK",
    "scikit-image",
    "torch",
    "mcap",
    "mcap-protobuf-support",
    "protobuf",
)


class ReprocessError(RuntimeError):
    """The run cannot start (no captures, output directory locked, unreadable calibration)."""


# ------------------------------------------------------------------------------ hashing
def sha256_file(path: str | Path, chunk: int = CHUNK) -> str:
    """Hex SHA-256 of a file, read in ``chunk``-byte pieces (a 1 GB capture is never in memory)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def sha256_tree(path: str | Path) -> str:
    """SHA-256 of a file, or of a directory: every file's relative path and content, sorted."""
    path = Path(path)
    if path.is_file():
        return sha256_file(path)
    if not path.is_dir():
        raise FileNotFoundError(f"{path}: no such file or directory")
    h = hashlib.sha256()
    for p in sorted(q for q in path.rglob("*") if q.is_file() and "__pycache__" not in q.parts):
        h.update(p.relative_to(path).as_posix().encode() + b"\0")
        h.update(sha256_file(p).encode() + b"\n")
    return h.hexdigest()


@lru_cache(maxsize=1)
def software_identity() -> dict[str, str]:
    """What the products depend on in the running code (see the module docstring)."""
    from importlib import metadata

    from plantfuse_station import __version__

    root = Path(__file__).resolve().parents[1]
    h = hashlib.sha256()
    for rel in _SOFTWARE_SOURCES:
        p = root / rel
        files = sorted(p.rglob("*.py")) if p.is_dir() else ([p] if p.is_file() else [])
        for f in files:
            h.update(f.relative_to(root).as_posix().encode() + b"\0" + f.read_bytes() + b"\0")
    ident = {"plantfuse-station": __version__, "code_sha256": h.hexdigest()}
    for lib in _SOFTWARE_LIBRARIES:
        try:
            ident[lib] = metadata.version(lib)
        except metadata.PackageNotFoundError:
            ident[lib] = "absent"
    return ident


def key_digest(key: dict[str, Any]) -> str:
    return hashlib.sha256(
        json.dumps(key, sort_keys=True, separators=(",", ":")).encode()
    ).hexdigest()


# ------------------------------------------------------------------------------ jobs
@dataclass(frozen=True)
class Job:
    """One capture to reprocess; small and picklable (it travels to worker processes)."""

    capture: str  # MCAP path, readable by the worker
    name: str  # product directory, relative to out_dir (posix)
    out_dir: str
    stages: tuple[str, ...] | None  # None: as the capture's station config says
    calibration: str | None = None
    calibration_sha256: str | None = None
    reference_model: str | None = None
    reference_model_sha256: str | None = None
    stage_modules: tuple[str, ...] = ()
    force: bool = False
    input_files: tuple[tuple[str, str], ...] = ()  # (file name, sha256) of extra inputs
    rehash: bool = False


@dataclass
class Result:
    capture: str
    name: str
    outcome: str  # "done" | "skipped" | "failed"
    reason: str = ""
    capture_id: str = ""
    plant_id: str = ""
    station_id: str = ""
    started_ns: int = 0
    metrics: dict[str, Any] = field(default_factory=dict)
    seconds: float = 0.0
    worker: str = ""
    peak_rss_mb: float = 0.0  # the worker process's peak resident set so far (not in products)
    cpu_seconds: float = 0.0  # CPU time of this job in its worker

    @classmethod
    def failed(cls, job: Job, reason: str, **kw: Any) -> Result:
        return cls(job.capture, job.name, "failed", reason, **kw)


def mcap_profile(path: str | Path) -> str | None:
    """The profile string of an MCAP file's header record (``None`` if the file does not start
    like an MCAP file). Reads a few hundred bytes: magic, opcode 0x01, uint64 record length,
    then the profile as a uint32-length-prefixed string (MCAP spec, "Header")."""
    try:
        with open(path, "rb") as f:
            head = f.read(512)
    except OSError:
        return None
    if len(head) < 21 or head[:8] != MCAP_MAGIC or head[8] != 0x01:
        return None
    n = int.from_bytes(head[17:21], "little")
    if 21 + n > len(head):
        return None
    return head[21 : 21 + n].decode("utf-8", "replace")


def find_captures(
    specs: str | Path | Sequence[str | Path], exclude: Iterable[str | Path] = ()
) -> list[Path]:
    """MCAP files named by ``specs``: directories (searched recursively), glob patterns
    (``**`` allowed) or files. Paths under any of ``exclude`` (the output directory) are left
    out, and so are products MCAPs that live processing writes beside the captures (profile
    ``plantfuse-products``); a file that is not MCAP at all stays in, to be reported as failed.
    Sorted, without duplicates."""
    if isinstance(specs, (str, Path)):
        specs = [specs]
    excluded = [Path(e).resolve() for e in exclude]
    found: set[Path] = set()
    for spec in specs:
        p = Path(spec).expanduser()
        if p.is_dir():
            found.update(q for q in p.rglob("*.mcap") if q.is_file())
        elif p.is_file():
            found.add(p)
        else:
            matches = [Path(m) for m in globmod.glob(str(p), recursive=True)]
            found.update(m for m in matches if m.is_file() and m.suffix == ".mcap")
            found.update(q for m in matches if m.is_dir() for q in m.rglob("*.mcap") if q.is_file())
    out = []
    for q in found:
        r = q.resolve()
        if any(r.is_relative_to(e) for e in excluded) or mcap_profile(r) in NOT_CAPTURE_PROFILES:
            continue
        out.append(r)
    return sorted(set(out))


def product_names(captures: Sequence[Path]) -> dict[Path, str]:
    """Product directory name of each capture: its path relative to the captures' common
    folder, without ``.mcap`` (so captures of one name in two folders do not collide)."""
    if not captures:
        return {}
    root = Path(os.path.commonpath([str(c.parent) for c in captures]))
    return {c: c.relative_to(root).with_suffix("").as_posix() for c in captures}


def make_jobs(
    captures: Sequence[Path],
    out_dir: str | Path,
    stages: Sequence[str] | None,
    *,
    calibration: str | Path | None = None,
    reference_model: str | Path | None = None,
    stage_modules: Sequence[str] = (),
    force: bool = False,
    input_files: Sequence[str | Path] = (),
    rehash: bool = False,
) -> list[Job]:
    out = Path(out_dir).resolve()
    cal_hash = ref_hash = None
    if calibration is not None:
        calibration = Path(calibration).resolve()
        try:
            cal_hash = sha256_file(calibration)
        except OSError as e:
            raise ReprocessError(
                f"--calibration {calibration}: cannot read: {e.strerror}"
            ) from None
    if reference_model is not None:
        reference_model = Path(reference_model).resolve()
        try:
            ref_hash = sha256_tree(reference_model)
        except OSError as e:
            raise ReprocessError(f"--reference-model {reference_model}: cannot read: {e}") from None
    extra = []
    for f in input_files:
        try:
            extra.append((Path(f).name, sha256_tree(f)))
        except OSError as e:
            raise ReprocessError(f"--input-file {f}: cannot read: {e}") from None
    names = product_names(list(captures))
    return [
        Job(
            str(c),
            names[c],
            str(out),
            None if stages is None else tuple(stages),
            None if calibration is None else str(calibration),
            cal_hash,
            None if reference_model is None else str(reference_model),
            ref_hash,
            tuple(stage_modules),
            force,
            tuple(sorted(extra)),
            rehash,
        )
        for c in captures
    ]


# ------------------------------------------------------------------------------ the worker side
def capture_digest(path: Path, cache_dir: Path, rehash: bool = False) -> str:
    """SHA-256 of a capture file, from the cache when its inode, size, mtime and ctime are
    those it was hashed with (see the module docstring), else streamed and cached."""
    now_ns = time.time_ns()
    st = os.stat(path)
    stamp = [st.st_ino, st.st_size, st.st_mtime_ns, st.st_ctime_ns]
    entry = cache_dir / f"{hashlib.sha256(str(path).encode()).hexdigest()[:32]}.json"
    if not rehash:
        try:
            cached = json.loads(entry.read_text())
            if cached.get("path") == str(path) and cached.get("stat") == stamp:
                return str(cached["sha256"])
        except (OSError, ValueError, KeyError, AttributeError):
            pass
    digest = sha256_file(path)
    if max(st.st_mtime_ns, st.st_ctime_ns) > now_ns - RACY_NS:
        return digest  # changed just now: its times might not show the next change
    cache_dir.mkdir(parents=True, exist_ok=True)
    tmp = entry.with_name(f".{entry.name}.{uuid.uuid4().hex[:8]}")
    tmp.write_text(json.dumps({"path": str(path), "stat": stamp, "sha256": digest}))
    os.replace(tmp, entry)
    return digest


def job_key(job: Job, capture_sha256: str) -> dict[str, Any]:
    key: dict[str, Any] = {
        "capture_sha256": capture_sha256,
        "calibration_sha256": job.calibration_sha256,
        "reference_model_sha256": job.reference_model_sha256,
        "stages": "recorded" if job.stages is None else list(job.stages),
        "software": software_identity(),
    }
    if job.input_files:
        key["input_files"] = [list(f) for f in job.input_files]
    if job.stage_modules:
        key["stage_modules"] = {m: _module_sha256(m) for m in job.stage_modules}
    return key


@lru_cache(maxsize=64)
def _module_sha256(name: str) -> str:
    """Source hash of an extra stage module (importing it registers its stages)."""
    mod = importlib.import_module(name)
    path = getattr(mod, "__file__", None)
    return sha256_file(path) if path else "builtin"


def read_manifest(product_dir: Path) -> dict[str, Any] | None:
    try:
        data = json.loads((product_dir / MANIFEST).read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def process_job(job: Job) -> Result:
    """Reprocess one capture (run in a worker process). Never raises: every failure comes back
    as a ``failed`` result with its reason, so one bad file does not stop the others."""
    t0, c0 = time.perf_counter(), time.process_time()
    worker = f"{socket.gethostname()}:{os.getpid()}"
    try:
        res = _process(job)
    except Exception as e:  # noqa: BLE001 - reported per capture
        log.exception("capture %s failed", job.capture)
        res = Result.failed(job, _reason(e))
    res.seconds = time.perf_counter() - t0
    res.cpu_seconds = time.process_time() - c0
    res.worker = worker
    res.peak_rss_mb = peak_rss_mb()
    return res


def peak_rss_mb() -> float:
    """This process's peak resident set (MB). Linux: ``VmHWM`` of ``/proc/self/status``, since
    ``ru_maxrss`` survives ``execve`` and so shows the parent's peak in a spawned worker."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _reason(e: BaseException) -> str:
    text = str(e).strip().splitlines()
    return f"{type(e).__name__}: {text[0] if text else ''}".rstrip(": ")


def _process(job: Job) -> Result:
    out = Path(job.out_dir)
    final = out / job.name
    capture = Path(job.capture)
    try:
        digest = capture_digest(capture, out / HASH_CACHE, rehash=job.rehash)
    except OSError as e:
        return Result.failed(job, f"cannot read {capture}: {e.strerror}")
    key = job_key(job, digest)
    old = read_manifest(final)
    if not job.force and old is not None and old.get("key") == key and old.get("outcome") == "done":
        info = old.get("capture", {})
        return Result(
            job.capture,
            job.name,
            "skipped",
            "unchanged",
            str(info.get("capture_id", "")),
            str(info.get("plant_id", "")),
            str(info.get("station_id", "")),
            int(info.get("started_ns", 0)),
            flatten_metrics(old.get("metrics", {})),
        )

    from plantfuse_station.stages.completeness import capture_completeness
    from plantfuse_station.stages.pipeline import run_pipeline
    from plantfuse_station.recordings.replay import load_capture

    inputs = load_capture(
        capture, calibration_override=None if job.calibration is None else Path(job.calibration)
    )
    if job.reference_model is not None:
        inputs.reference_model = Path(job.reference_model)
    warnings = capture_warnings(inputs.recording)
    done = capture_completeness(inputs)  # lines or views missing: every product says partial
    if done.partial:
        warnings.append(f"partial: {done.reason}; products marked partial, no plant totals")
    info = {
        "capture_id": str(inputs.capture_id),
        "plant_id": str(inputs.plant_id),
        "station_id": str(inputs.station.station_id),
        "family": str(inputs.family),
        "started_ns": int(inputs.started_ns),
        "file": capture.name,
    }

    partial_root = out / PARTIAL
    partial_root.mkdir(parents=True, exist_ok=True)
    tmp = partial_root / f"{job.name.replace('/', '__')}.{uuid.uuid4().hex[:12]}"
    tmp.mkdir()
    try:
        stages = (
            list(job.stages) if job.stages is not None else list(inputs.station.processing.stages)
        )
        products = run_pipeline(inputs, tmp, stages)
        recording = inputs.recording
        del inputs  # the cube (memmap) goes before the next job arrives
        warnings += [f"stage {k}: {m}" for k, msgs in products.warnings.items() for m in msgs]
        if products.errors:
            reason = "; ".join([f"stage {k}: {v}" for k, v in products.errors.items()] + warnings)
            return Result.failed(job, reason, **_info_kw(info))
        metrics, timings = split_timings(json_safe(products.metrics))
        # the same products folder as a live capture's: products.mcap and products.json (no
        # timings, no absolute paths: the same inputs give the same bytes)
        summary = {
            "mcap_path": capture.name,
            "products_dir": str(tmp),
            "files": dict(products.files),
            "metrics": metrics,
            "errors": {},
            "warnings": dict(products.warnings),
            "stages_run": list(products.stages_run),
            "products_mcap": None,
            "manifest": None,
            "inputs": {
                "truncated": recording.truncated,
                "outcome": recording.outcome_name,
                "calibration_source": Path(recording.calibration_source).name,
            },
            "completeness": done.model_dump(),
            "partial": done.partial,
        }
        write_products_folder(
            tmp, info["capture_id"], info["started_ns"], summary, product_clouds(products.data)
        )
        if summary["errors"]:
            return Result.failed(job, f"products: {summary['errors']}", **_info_kw(info))
        manifest = {
            "format": MANIFEST_FORMAT,
            "outcome": "done",
            "key": key,
            "key_sha256": key_digest(key),
            "capture": info,
            "warnings": warnings,
            "stages_run": list(products.stages_run),
            "partial": done.partial,
            "files": _file_table(tmp),
            "metrics": metrics,
        }
        _write_durable(
            tmp / MANIFEST,
            (json.dumps(manifest, indent=2, sort_keys=True, allow_nan=False) + "\n").encode(),
        )
        _fsync_dir(tmp)
        commit(tmp, final, partial_root)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return Result(
        job.capture,
        job.name,
        "done",
        "; ".join(warnings),
        **_info_kw(info),
        metrics={**flatten_metrics(metrics), **flatten_metrics(timings)},
    )


def capture_warnings(recording: RecordingInfo) -> list[str]:
    """What replay noticed about a capture that a user should see: a file cut short, or a
    capture that did not complete (its recorded outcome)."""
    out = []
    if recording.truncated:
        out.append(f"capture file truncated: {recording.truncated}")
    outcome = recording.outcome
    if outcome is not None and outcome.get("outcome") not in (None, "completed"):
        reason = outcome.get("reason") or ""
        out.append(f"capture outcome {outcome.get('outcome')}" + (f": {reason}" if reason else ""))
    elif outcome is None and recording.mcap_path:
        out.append("capture outcome not recorded (recording did not finish)")
    return out


def _info_kw(info: dict[str, Any]) -> dict[str, Any]:
    return {
        "capture_id": info["capture_id"],
        "plant_id": info["plant_id"],
        "station_id": info["station_id"],
        "started_ns": info["started_ns"],
    }


def _file_table(root: Path) -> dict[str, dict[str, Any]]:
    """Every file a stage wrote (relative posix path -> sha256, bytes), fsynced on the way."""
    table = {}
    for p in sorted(q for q in root.rglob("*") if q.is_file()):
        with open(p, "rb") as f:
            os.fsync(f.fileno())
        table[p.relative_to(root).as_posix()] = {
            "sha256": sha256_file(p),
            "bytes": p.stat().st_size,
        }
    return table


def _write_durable(path: Path, data: bytes) -> None:
    with open(path, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def commit(tmp: Path, final: Path, partial_root: Path) -> None:
    """Move a finished product directory into place. An older product is renamed aside first
    (a directory cannot be replaced by rename while it has files), so a kill between the two
    renames leaves no product, never half of one; the next run reprocesses it."""
    final.parent.mkdir(parents=True, exist_ok=True)
    if final.exists():
        aside = partial_root / f"old.{uuid.uuid4().hex[:12]}"
        os.replace(final, aside)
        os.replace(tmp, final)
        shutil.rmtree(aside, ignore_errors=True)
    else:
        os.replace(tmp, final)
    _fsync_dir(final.parent)


# ------------------------------------------------------------------------------ metrics
def json_safe(obj: Any) -> Any:
    """Metrics as plain JSON: numpy scalars/arrays to Python, non-finite floats to None, keys
    to strings (sorted on output), large arrays summarised by their shape."""
    import numpy as np

    if isinstance(obj, dict):
        return {str(k): json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return json_safe(obj.tolist()) if obj.size <= 4096 else {"array_shape": list(obj.shape)}
    if isinstance(obj, np.generic):
        return json_safe(obj.item())
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if obj is None or isinstance(obj, (bool, int, str)):
        return obj
    if isinstance(obj, Path):
        return obj.name
    return str(obj)


def split_timings(metrics: dict[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    """Split off run timings (metrics named ``*_seconds``, at any depth) from the metrics of
    the product. A stage's wall time differs on every run, so it goes to the run's index and
    not into the manifest, which must be the same bytes for the same inputs."""

    def split(d: dict[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
        keep: dict[str, Any] = {}
        timing: dict[str, Any] = {}
        for k, v in d.items():
            if isinstance(v, dict):
                a, b = split(v)
                if a or not b:
                    keep[k] = a
                if b:
                    timing[k] = b
            elif k.endswith(TIMING_SUFFIX):
                timing[k] = v
            else:
                keep[k] = v
        return keep, timing

    return split(metrics)


def flatten_metrics(obj: Any, prefix: str = "", max_columns: int = 500) -> dict[str, Any]:
    """Scalars of a nested metrics dict as ``a.b.0.c`` columns (the index's trait columns)."""
    out: dict[str, Any] = {}

    def walk(o: Any, p: str) -> None:
        if len(out) >= max_columns:
            return
        if isinstance(o, dict):
            for k in sorted(o):
                walk(o[k], f"{p}.{k}" if p else str(k))
        elif isinstance(o, list):
            for i, v in enumerate(o):
                walk(v, f"{p}.{i}" if p else str(i))
        elif o is None or isinstance(o, (bool, int, float, str)):
            out[p] = o

    walk(json_safe(obj), prefix)
    return out


# ------------------------------------------------------------------------------ running
@dataclass
class RunReport:
    results: list[Result]
    out_dir: Path
    index_csv: Path | None = None
    index_parquet: Path | None = None
    seconds: float = 0.0
    executor: str = ""

    def count(self, outcome: str) -> int:
        return sum(r.outcome == outcome for r in self.results)

    @property
    def failed(self) -> list[Result]:
        return [r for r in self.results if r.outcome == "failed"]


OnResult = Callable[[Result], None]


@contextlib.contextmanager
def output_lock(out_dir: Path) -> Iterator[None]:
    """Exclusive lock on ``OUT/.lock`` for the run; released by the kernel if the run dies."""
    out_dir.mkdir(parents=True, exist_ok=True)
    fd = os.open(out_dir / LOCK, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise ReprocessError(
                f"{out_dir} is in use by another reprocess run (lock {out_dir / LOCK})"
            ) from None
        yield
    finally:
        os.close(fd)


def clean_partial(out_dir: Path) -> int:
    """Remove what killed runs left in ``OUT/.partial``; returns how many entries."""
    root = out_dir / PARTIAL
    if not root.is_dir():
        return 0
    n = 0
    for p in root.iterdir():
        shutil.rmtree(p, ignore_errors=True) if p.is_dir() else p.unlink(missing_ok=True)
        n += 1
    return n


def reprocess(
    specs: str | Path | Sequence[str | Path],
    out_dir: str | Path,
    *,
    stages: Sequence[str] | None = None,
    calibration: str | Path | None = None,
    reference_model: str | Path | None = None,
    workers: int | None = None,
    scheduler: str | Any | None = None,
    tasks_per_child: int = DEFAULT_TASKS_PER_CHILD,
    stage_modules: Sequence[str] = (),
    force: bool = False,
    input_files: Sequence[str | Path] = (),
    rehash: bool = False,
    on_start: Callable[[int], None] | None = None,
    on_result: OnResult | None = None,
) -> RunReport:
    """Reprocess every capture ``specs`` names into ``out_dir`` (see the module docstring).

    ``scheduler``: a Dask scheduler address (or a ``dask.distributed.Client``/cluster object);
    ``None`` runs ``workers`` local processes (default: the CPUs this process may use).
    ``on_start(n)`` is called with the number of captures, ``on_result`` with each result as
    it arrives (for a progress display). Writes ``index.csv`` (and ``index.parquet`` when
    pyarrow is installed) in ``out_dir``.
    """
    t0 = time.perf_counter()
    out = Path(out_dir).resolve()
    captures = find_captures(specs, exclude=[out])
    if not captures:
        raise ReprocessError(
            f"no MCAP captures found in {list(specs) if not isinstance(specs, (str, Path)) else specs}"
        )
    check_stages(stages, stage_modules)
    with output_lock(out):
        stale = clean_partial(out)
        if stale:
            log.warning(
                "%s: removed %d unfinished product(s) left by an interrupted run", out, stale
            )
        jobs = make_jobs(
            captures,
            out,
            stages,
            calibration=calibration,
            reference_model=reference_model,
            stage_modules=stage_modules,
            force=force,
            input_files=input_files,
            rehash=rehash,
        )
        if on_start is not None:
            on_start(len(jobs))
        results: list[Result] = []
        order = {j.capture: i for i, j in enumerate(jobs)}

        def got(res: Result) -> None:
            results.append(res)
            if on_result is not None:
                on_result(res)

        finished = False
        try:
            if scheduler is None:
                n = workers or len(os.sched_getaffinity(0))
                run_local(jobs, n, tasks_per_child, got, log_path=out / WORKER_LOG)
                executor = f"local processes x{n}"
            else:
                executor = run_dask(jobs, scheduler, got)
            finished = True
        finally:  # interrupted too: the index lists what was finished
            results.sort(key=lambda r: order[r.capture])
            index = write_index(results, out)
        report = RunReport(results, out, *index, executor=executor)
        if finished:
            shutil.rmtree(out / PARTIAL, ignore_errors=True)
    report.seconds = time.perf_counter() - t0
    return report


def check_stages(stages: Sequence[str] | None, stage_modules: Sequence[str] = ()) -> None:
    """Refuse unknown stage names before any work starts (naming the known ones)."""
    from plantfuse_station.stages.pipeline import available_stages

    if stages is not None and not stages:
        raise ReprocessError("no stages given")
    for mod in stage_modules:
        try:
            importlib.import_module(mod)
        except ImportError as e:
            raise ReprocessError(f"--stage-module {mod}: cannot import: {e}") from None
    known = available_stages()
    unknown = [s for s in stages or () if s not in known]
    if unknown:
        raise ReprocessError(f"unknown stage(s) {unknown}; known: {sorted(known)}")


def run_local(
    jobs: Sequence[Job],
    workers: int,
    tasks_per_child: int,
    on_result: OnResult,
    log_path: Path | None = None,
) -> None:
    """Run ``jobs`` on ``workers`` spawned processes, each replaced after ``tasks_per_child``.

    At most ``workers`` jobs are handed to the pool at a time (a new one as each finishes):
    with a queued backlog, CPython 3.11-3.14's ``ProcessPoolExecutor`` deadlocks once a worker
    retires at ``max_tasks_per_child`` (python/cpython#115634: a stale idle-worker token stops
    the replacement from being spawned). It also means a worker that dies (crashed in native
    code, killed, out of memory), which breaks the whole pool, takes only the jobs that were
    running with it: those are rerun one at a time on a single worker, which names the culprit
    (reported failed, not retried again), and the rest go on at full width.

    Workers log (stage tracebacks, replay warnings) to ``log_path``, appending, so a season's
    failures do not flood the terminal; the reasons are in the results and the index.
    """
    queue = list(jobs)
    started_ns = time.time_ns()
    while queue:
        lost, queue = _run_pool(queue, workers, tasks_per_child, on_result, log_path)
        if lost:
            log.warning(
                "a worker process died; rerunning %d capture(s) one at a time to find which",
                len(lost),
            )
        for job in lost:

            def again_result(res: Result, job: Job = job) -> None:
                on_result(_made_in_this_run(res, job, started_ns))

            again, _ = _run_pool([job], 1, tasks_per_child, again_result, log_path)
            if again:
                on_result(
                    Result.failed(
                        job,
                        "worker process died while processing this capture "
                        "(crashed, killed, or out of memory)",
                    )
                )


def _made_in_this_run(res: Result, job: Job, started_ns: int) -> Result:
    """A job lost with a broken pool may have committed its product just before the pool broke:
    rerun, it is found unchanged ("skipped"), but it was made in this run, so it is "done"."""
    manifest = Path(job.out_dir) / job.name / MANIFEST
    if res.outcome == "skipped" and manifest.exists() and manifest.stat().st_mtime_ns >= started_ns:
        return Result(
            **{
                **res.__dict__,
                "outcome": "done",
                "reason": "finished just before a worker process died",
            }
        )
    return res


# what a worker imports at its start rather than in its first capture: the stages (matplotlib
# with them) and, when a correction may run, the reference model's torch (2-3 s, issue 27)
WARM_MODULES = (
    "plantfuse_station.stages.pipeline",
    "processing.figures",
    "matplotlib.figure",
    "matplotlib.backends.backend_agg",
    "mpl_toolkits.axes_grid1.anchored_artists",
)
WARM_CORRECTION = ("calibration.reference_model",)


def warm_modules(jobs: Sequence[Job]) -> tuple[str, ...]:
    """The modules a worker for ``jobs`` imports when it starts (:data:`WARM_MODULES`, and the
    reference model's when a job runs the correction stage or the station's own stages)."""
    corr = any(j.stages is None or "correction" in j.stages for j in jobs)
    return WARM_MODULES + (WARM_CORRECTION if corr else ())


def _worker_init(log_path: str | None, level: int, warm: Sequence[str] = ()) -> None:
    """Initializer of a local worker process: its log records go to the run's log file, and the
    ``warm`` modules are imported (the stages registered), so a worker's first capture costs
    what the others do."""
    if log_path is not None:
        logging.basicConfig(
            filename=log_path,
            level=level,
            force=True,
            format=f"%(asctime)s %(levelname)s [{os.getpid()}] %(name)s: %(message)s",
        )
    t0 = time.perf_counter()
    for name in warm:
        try:
            importlib.import_module(name)
        except Exception:  # noqa: BLE001 - the job that needs it reports the failure
            log.warning("worker start: cannot import %s", name, exc_info=True)
    if "plantfuse_station.stages.pipeline" in warm:
        from plantfuse_station.stages.pipeline import available_stages

        available_stages()
    if "matplotlib.figure" in warm:  # the fonts load at a figure's first text
        import io

        from matplotlib.figure import Figure

        fig = Figure(figsize=(1, 1), dpi=10)
        fig.suptitle("warm")
        fig.savefig(io.BytesIO(), format="png")
    log.debug("worker start: %d modules imported in %.2f s", len(warm), time.perf_counter() - t0)


def _run_pool(
    jobs: Sequence[Job],
    workers: int,
    tasks_per_child: int,
    on_result: OnResult,
    log_path: Path | None = None,
) -> tuple[list[Job], list[Job]]:
    """Run ``jobs`` on one pool, ``workers`` in flight at a time. Returns the jobs lost when
    the pool broke and those not yet started (both empty when all finished)."""
    import multiprocessing
    from concurrent.futures import FIRST_COMPLETED, wait

    todo = list(jobs)
    todo.reverse()  # pop() from the end keeps the submission order
    pool = ProcessPoolExecutor(
        max_workers=min(workers, len(jobs)),
        mp_context=multiprocessing.get_context("spawn"),
        max_tasks_per_child=tasks_per_child,
        initializer=_worker_init,
        initargs=(
            None if log_path is None else str(log_path),
            min(logging.getLogger().getEffectiveLevel(), logging.WARNING),
            warm_modules(jobs),
        ),
    )
    running: dict[Any, Job] = {}
    lost: list[Job] = []
    try:
        while todo or running:
            while todo and len(running) < workers and not lost:
                job = todo.pop()
                running[pool.submit(process_job, job)] = job
            if not running:
                break
            done, _ = wait(running, return_when=FIRST_COMPLETED)
            for fut in done:
                job = running.pop(fut)
                try:
                    res = fut.result()
                except BrokenProcessPool:
                    lost.append(job)
                    continue
                on_result(res)
            if lost and not running:
                break
    except BaseException:  # Ctrl-C, a failing callback: stop at once
        pool.shutdown(wait=False, cancel_futures=True)
        raise
    pool.shutdown(wait=True)
    order = {id(j): i for i, j in enumerate(jobs)}
    return sorted(lost, key=lambda j: order[id(j)]), todo[::-1]


def run_dask(jobs: Sequence[Job], scheduler: str | Any, on_result: OnResult) -> str:
    """Run ``jobs`` on a Dask distributed cluster; returns a description of it."""
    from dask.distributed import Client, as_completed

    own = not hasattr(scheduler, "submit")  # an address (or a cluster object): our own client
    try:
        client: Client = Client(scheduler) if own else cast(Client, scheduler)
    except (OSError, TimeoutError, ValueError) as e:
        raise ReprocessError(
            f"--scheduler {scheduler}: cannot connect to the Dask scheduler: {e}"
        ) from None
    try:
        for warning in check_dask_workers(client):
            log.warning("%s", warning)
        run_id = uuid.uuid4().hex[:8]
        futures = {}
        for i, job in enumerate(jobs):
            fut = client.submit(
                process_job, job, key=f"plantfuse-reprocess-{run_id}-{i}", pure=False
            )
            futures[fut] = job
        for fut in as_completed(futures):
            job = futures.pop(fut)
            try:
                res = fut.result()
            except Exception as e:  # noqa: BLE001 - KilledWorker, lost connection: per capture
                res = Result.failed(job, _reason(e))
            fut.release()
            on_result(res)
        n = len(client.scheduler_info().get("workers", {}))
        rpc = client.scheduler
        return f"dask {'?' if rpc is None else rpc.address} ({n} workers)"
    finally:
        if own:
            client.close()


def check_dask_workers(client: Any) -> list[str]:
    """Warnings about workers that could run out of memory on ~1 GB captures."""
    out = []
    for addr, w in client.scheduler_info().get("workers", {}).items():
        threads, limit = w.get("nthreads", 1), w.get("memory_limit", 0)
        if threads > 1:
            out.append(
                f"dask worker {addr} has {threads} threads: it will hold {threads} captures at once; "
                "start workers with --nthreads 1"
            )
        if not limit:
            out.append(f"dask worker {addr} has no memory limit; start it with --memory-limit")
    return out


# ------------------------------------------------------------------------------ index
def index_rows(results: Sequence[Result]) -> tuple[list[str], list[dict[str, Any]]]:
    metric_cols = sorted({k for r in results for k in r.metrics})
    cols = list(INDEX_COLUMNS) + [c for c in metric_cols if c not in INDEX_COLUMNS]
    rows = []
    for r in results:
        when = (
            datetime.fromtimestamp(r.started_ns / 1e9, tz=timezone.utc)
            .isoformat(timespec="milliseconds")
            .replace("+00:00", "Z")
            if r.started_ns
            else ""
        )
        row = {
            "capture": Path(r.capture).name,
            "plant": r.plant_id,
            "time": when,
            "station": r.station_id,
            "outcome": r.outcome,
            "reason": r.reason,
            "product": r.name if r.outcome != "failed" else "",
        }
        row.update({k: v for k, v in r.metrics.items() if k not in INDEX_COLUMNS})
        rows.append(row)
    return cols, rows


def write_index(results: Sequence[Result], out_dir: Path) -> tuple[Path, Path | None]:
    """``index.csv`` (always) and ``index.parquet`` (when pyarrow is installed), each written
    to a temporary name and renamed."""
    import csv

    cols, rows = index_rows(results)
    csv_path = out_dir / INDEX_CSV
    tmp = csv_path.with_name(f".{INDEX_CSV}.{uuid.uuid4().hex[:8]}")
    with open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=cols, extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
    os.replace(tmp, csv_path)
    parquet = None
    try:
        import pyarrow  # noqa: F401
    except ImportError:
        pass
    else:
        import pandas as pd

        parquet = out_dir / INDEX_PARQUET
        tmpq = parquet.with_name(f".{INDEX_PARQUET}.{uuid.uuid4().hex[:8]}")
        pd.DataFrame(rows, columns=cols).to_parquet(tmpq, index=False)
        os.replace(tmpq, parquet)
    return csv_path, parquet
