"""Processing of finished captures in worker processes, so acquisition never waits on CPU work.

A worker (:func:`process_capture`) reads the capture back from its MCAP alone
(:func:`plantfuse_station.recordings.replay.load_capture`: the same path a replay takes, so a live run and
a replay give the same products), runs the station's ``processing.stages`` through
:func:`plantfuse_station.stages.pipeline.run_pipeline`, writes the products into a folder beside the
MCAP, a ``products.json`` manifest and a ``products.mcap`` (every product file as an
attachment, PNG quick-looks also as ``foxglove.CompressedImage`` messages, the final point
clouds as ``foxglove.PointCloud`` messages on ``/products/cloud/...``, metrics and stage errors
as metadata). A failing stage is recorded in the manifest; it never loses the capture.

On the event loop the worker's future is awaited through :func:`drivers.clock.hold`, so on a
loop that keeps its own time (the simulator's virtual time) the clock does not jump past real
work that is still running.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import json
import logging
import multiprocessing
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from plantfuse_station.messages import ProcessingSummary

if TYPE_CHECKING:
    from plantfuse_station.stages.contracts import StageData
    from processing.cloud import SpectralCloud

log = logging.getLogger(__name__)

MAX_ATTACHMENT_BYTES = 256 << 20  # larger product files are referenced by path in the manifest


@dataclass
class ProcessingResult:
    mcap_path: Path
    products_dir: Path
    files: dict[str, Path] = field(default_factory=dict)
    metrics: dict[str, Any] = field(default_factory=dict)
    errors: dict[str, str] = field(default_factory=dict)
    stages_run: list[str] = field(default_factory=list)
    products_mcap: Path | None = None
    manifest: Path | None = None
    seconds: float = 0.0
    warnings: dict[str, list[str]] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return not self.errors

    @classmethod
    def from_summary(cls, d: dict[str, Any] | ProcessingSummary) -> ProcessingResult:
        """The worker's summary (a :class:`~plantfuse_station.messages.ProcessingSummary`, or its
        JSON object) as the daemon keeps it."""
        s = d if isinstance(d, ProcessingSummary) else ProcessingSummary.model_validate(d)
        return cls(
            Path(s.mcap_path),
            Path(s.products_dir),
            {k: Path(v) for k, v in s.files.items()},
            dict(s.metrics),
            dict(s.errors),
            list(s.stages_run),
            Path(s.products_mcap) if s.products_mcap else None,
            Path(s.manifest) if s.manifest else None,
            s.seconds,
            {k: list(v) for k, v in s.warnings.items()},
        )


def products_dir_for(mcap_path: Path) -> Path:
    """The folder of a capture's products: beside the MCAP, named after it."""
    return mcap_path.with_suffix("")


def _jsonable(o: Any) -> Any:
    import numpy as np

    if isinstance(o, np.ndarray):
        return o.tolist() if o.size <= 10_000 else f"<array {o.shape} {o.dtype}>"
    if isinstance(o, (np.floating, np.integer, np.bool_)):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    return repr(o)


def product_clouds(data: StageData) -> dict[str, SpectralCloud]:
    """The point clouds a pipeline left in ``products.data``, by topic suffix: the final
    per-view clouds (reflectance after the correction stage, DN otherwise) and the merged
    multiview model."""
    out: dict[str, SpectralCloud] = {}
    for cloud in data.clouds or []:
        out[f"view{cloud.view_id:02d}"] = cloud
    if data.multiview is not None:
        out["multiview"] = data.multiview.cloud
    return out


def write_products_mcap(
    path: Path,
    capture_id: str,
    summary: dict[str, Any],
    clouds: dict[str, SpectralCloud] | None = None,
    stamp_ns: int | None = None,
) -> Path:
    """Record the products of one capture into ``path`` (an MCAP of its own); ``clouds``
    (topic suffix -> :class:`processing.cloud.SpectralCloud`) become ``foxglove.PointCloud``
    messages on ``/products/cloud/<suffix>``, in the frame the cloud names (``cloud.frame``).

    ``stamp_ns``: the time every message and attachment carries, the capture's start (on the
    capture file's own clock), so that the products open on the capture's timeline next to it
    (e.g. both files in Foxglove); the wall clock when it is unknown (0 or None)."""
    from mcap.writer import CompressionType, Writer

    from plantfuse_station import __version__

    t = int(stamp_ns) if stamp_ns else time.time_ns()
    tmp = path.with_suffix(".mcap.tmp")
    with open(tmp, "wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD)
        w.start(profile="plantfuse-products", library=f"plantfuse-station {__version__}")
        w.add_metadata(
            "products",
            {
                "capture_id": capture_id,
                "stages_run": json.dumps(summary["stages_run"]),
                "errors": json.dumps(summary["errors"]),
                "warnings": json.dumps(summary.get("warnings", {})),
                "metrics": json.dumps(summary["metrics"], default=_jsonable),
                "software_version": __version__,
            },
        )
        _write_product_files(w, summary["files"], t)
        if clouds:
            _write_product_clouds(w, clouds, t)
        w.finish()
    tmp.replace(path)
    return path


MEDIA_TYPES = {
    ".png": "image/png",
    ".json": "application/json",
    ".ply": "application/ply",
    ".csv": "text/csv",
    ".npy": "application/x-npy",
}


def _write_product_files(w: Any, files: dict[str, Any], t: int) -> None:
    """Every product file up to :data:`MAX_ATTACHMENT_BYTES` as an attachment; a PNG also as a
    ``foxglove.CompressedImage`` message on ``/products/<key>``."""
    from mcap_protobuf.schema import register_schema

    from plantfuse_station.recordings import schemas

    image_schema: int | None = None
    image_channels: dict[str, int] = {}
    for key, name in sorted(files.items()):
        p = Path(name)
        if not p.exists() or p.stat().st_size > MAX_ATTACHMENT_BYTES:
            continue
        data = p.read_bytes()
        w.add_attachment(t, t, p.name, MEDIA_TYPES.get(p.suffix, "application/octet-stream"), data)
        if p.suffix != ".png":
            continue
        if image_schema is None:
            image_schema = register_schema(w, schemas.CompressedImage)
        if key not in image_channels:
            image_channels[key] = w.register_channel(f"/products/{key}", "protobuf", image_schema)
        msg = schemas.CompressedImage(
            timestamp=schemas.stamp(t), frame_id=key, data=data, format="png"
        )
        w.add_message(image_channels[key], t, msg.SerializeToString(), t)


def _write_product_clouds(w: Any, clouds: dict[str, SpectralCloud], t: int) -> None:
    """Each non-empty cloud as a ``foxglove.PointCloud`` message on ``/products/cloud/<suffix>``,
    in the frame it names (``station`` when it names none)."""
    from mcap_protobuf.schema import register_schema

    from processing.export import pointcloud_message

    cloud_schema = None
    for suffix, cloud in sorted(clouds.items()):
        if len(cloud) == 0:
            continue
        msg = pointcloud_message(cloud, t, frame_id=cloud.frame or "station")
        if cloud_schema is None:
            cloud_schema = register_schema(w, type(msg))
        ch = w.register_channel(f"/products/cloud/{suffix}", "protobuf", cloud_schema)
        w.add_message(ch, t, msg.SerializeToString(), t)


def process_capture(
    mcap_path: str,
    out_dir: str | None,
    stages: list[str] | None = None,
    calibration_override: str | None = None,
) -> dict[str, Any]:
    """Worker entry point (runs in a child process): load, run the pipeline, write products.
    Never raises: failures are in the returned summary's ``errors``."""
    from plantfuse_station.logs import capture_log

    mcap = Path(mcap_path)
    out = Path(out_dir) if out_dir else products_dir_for(mcap)
    out.mkdir(parents=True, exist_ok=True)
    with capture_log(out / "capture.log"):  # stage tracebacks go there, not to the terminal
        return _process_capture(mcap, out, stages, calibration_override)


def _process_capture(
    mcap: Path, out: Path, stages: list[str] | None, calibration_override: str | None
) -> dict[str, Any]:
    from plantfuse_station.stages.completeness import capture_completeness
    from plantfuse_station.stages.pipeline import run_pipeline
    from plantfuse_station.recordings.replay import load_capture

    t0 = time.perf_counter()
    summary: dict[str, Any] = {
        "mcap_path": str(mcap),
        "products_dir": str(out),
        "files": {},
        "metrics": {},
        "errors": {},
        "warnings": {},
        "stages_run": [],
        "products_mcap": None,
        "manifest": None,
    }
    capture_id = mcap.stem
    started_ns = 0
    clouds: dict[str, SpectralCloud] = {}
    try:
        inputs = load_capture(mcap, Path(calibration_override) if calibration_override else None)
        capture_id, started_ns = inputs.capture_id, inputs.started_ns
        names = list(stages) if stages is not None else list(inputs.station.processing.stages)
        if inputs.calibration is None and not inputs.recording.calibration_problem:
            inputs.recording.calibration_problem = "no calibration"
        products = run_pipeline(inputs, out, names)
        clouds = product_clouds(products.data)
        summary["files"] = {k: str(v) for k, v in products.files.items()}
        summary["metrics"] = json.loads(json.dumps(products.metrics, default=_jsonable))
        summary["errors"] = dict(products.errors)
        summary["warnings"] = {k: list(v) for k, v in products.warnings.items()}
        summary["stages_run"] = list(products.stages_run)
        if inputs.calibration is None:
            for name, err in summary["errors"].items():
                summary["errors"][name] = (
                    f"{err} (no calibration: {inputs.recording.calibration_problem})"
                )
        summary["inputs"] = {
            "truncated": inputs.recording.truncated,
            "outcome": inputs.recording.outcome_name,
            "calibration_source": inputs.recording.calibration_source,
        }
        # lines or views missing mark every product partial (stages/completeness.py)
        summary["completeness"] = capture_completeness(inputs).model_dump()
        summary["partial"] = bool(summary["completeness"]["partial"])
        del inputs, products
    except Exception as e:  # noqa: BLE001 - the capture file stays; the error is reported
        summary["errors"]["load"] = f"{type(e).__name__}: {e}"
        log.error("processing %s failed: %s\n%s", mcap, e, traceback.format_exc())
    summary["seconds"] = time.perf_counter() - t0
    write_products_folder(out, capture_id, started_ns, summary, clouds)
    del clouds
    return summary


def write_products_folder(
    out: Path,
    capture_id: str,
    started_ns: int,
    summary: dict[str, Any],
    clouds: dict[str, SpectralCloud],
) -> dict[str, Any]:
    """The two files every products folder has, live or reprocessed: ``products.mcap``
    (:func:`write_products_mcap`) and ``products.json`` (the summary, with the paths of the
    files in the folder relative to it, so the folder can be moved). Fills ``summary``'s
    ``products_mcap`` and ``manifest`` (absolute paths) and returns it."""
    try:
        summary["products_mcap"] = str(
            write_products_mcap(out / "products.mcap", capture_id, summary, clouds, started_ns)
        )
    except Exception as e:  # noqa: BLE001 - the capture and the other products stay
        summary["errors"]["products_mcap"] = f"{type(e).__name__}: {e}"
    manifest = out / "products.json"
    summary["manifest"] = str(manifest)
    manifest.write_text(json.dumps(manifest_doc(summary, out), indent=2, default=_jsonable) + "\n")
    return summary


def manifest_doc(summary: dict[str, Any], folder: Path) -> dict[str, Any]:
    """``products.json``'s content: ``summary`` with paths inside ``folder`` made relative."""

    def rel(v: Any) -> Any:
        if v is None:
            return None
        p = Path(v)
        try:
            return p.relative_to(folder).as_posix() or "."
        except ValueError:
            return str(p)

    doc = dict(summary)
    doc["files"] = {k: rel(v) for k, v in summary.get("files", {}).items()}
    for key in ("products_dir", "products_mcap", "manifest"):
        if key in doc:
            doc[key] = rel(doc[key])
    return doc


def _worker_init() -> None:
    """Workers leave Ctrl-C and a closed terminal to their parent: the terminal signals the
    whole process group, and the parent decides (it ends them with SIGTERM when it stops)."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGHUP, signal.SIG_IGN)


class ProcessingQueue:
    """Runs :func:`process_capture` for finished captures on a process pool.

    ``submit`` returns an awaitable; a crashed worker (``BrokenProcessPool``) is reported as
    that capture's error and the pool is rebuilt for the next one.
    """

    def __init__(self, workers: int = 1, mp_context: str = "spawn") -> None:
        self.workers = workers
        self.mp_context = mp_context
        self._pool: concurrent.futures.ProcessPoolExecutor | None = None
        self.pending = 0
        self.done: list[ProcessingResult] = []

    def _executor(self) -> concurrent.futures.ProcessPoolExecutor:
        if self._pool is None:
            self._pool = concurrent.futures.ProcessPoolExecutor(
                self.workers,
                mp_context=multiprocessing.get_context(self.mp_context),
                initializer=_worker_init,
            )
        return self._pool

    async def process(
        self,
        mcap_path: Path,
        out_dir: Path | None = None,
        stages: list[str] | None = None,
        calibration_override: Path | None = None,
    ) -> ProcessingResult:
        from drivers.clock import hold

        self.pending += 1
        try:
            fut = self._executor().submit(
                process_capture,
                str(mcap_path),
                str(out_dir) if out_dir else None,
                stages,
                str(calibration_override) if calibration_override else None,
            )
            try:
                summary = await hold(fut)
            except concurrent.futures.process.BrokenProcessPool as e:
                self._pool = None
                out = out_dir or products_dir_for(Path(mcap_path))
                summary = {
                    "mcap_path": str(mcap_path),
                    "products_dir": str(out),
                    "files": {},
                    "errors": {"worker": f"processing worker died: {e}"},
                }
            result = ProcessingResult.from_summary(summary)
            self.done.append(result)
            return result
        finally:
            self.pending -= 1

    def terminate(self) -> None:
        """End the workers now (a stop signal): queued work is dropped, running work killed."""
        if self._pool is None:
            return
        pool, self._pool = self._pool, None
        procs = list(getattr(pool, "_processes", {}).values())  # no public handle on the workers
        pool.shutdown(wait=False, cancel_futures=True)
        for proc in procs:
            if proc.is_alive():
                proc.terminate()

    def close(self, wait: bool = True) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=wait, cancel_futures=not wait)
            self._pool = None

    async def aclose(self) -> None:
        if self._pool is not None:
            pool, self._pool = self._pool, None
            await asyncio.get_running_loop().run_in_executor(None, pool.shutdown, True)
