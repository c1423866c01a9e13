"""``plantfuse calibrate all --config STATION``: every calibration the station's family needs, in
order, in one guided run.

Pushbroom: geometry file, white reference (with its dark frame), spectral (smile, keystone, bad
pixels), gauge (camera, depth pose, depth-to-camera), lamps, reference model. Snapshot: geometry
file, snapshot lens intrinsics, camera pair from the chessboard target (registration), lamps,
reference model. Each step is the ``plantfuse calibrate ...`` command of its own (its output goes
to ``<out>/logs/<step>.log``); before it, the operator is told what to place on the stage (on
hardware the run waits for Enter; a simulated station places the target itself), and a progress
line runs while it measures.

Where it writes: ``--out-dir``, else the station's calibration folder (that of
``processing.calibration``) -- unless that folder is the software's own checkout (the shipped
calibrations), when it is ``$XDG_DATA_HOME/plantfuse/calibrations/<station_id>``
(``~/.local/share/...``). A file a step would replace is first copied into
``<out>/previous/<UTC time>/``; the report says what changed against it. When the folder is not
the station file's own, a copy of the station file pointing at it is written
(``<out>/<station_id>.station.yaml``): the steps run on it, and captures use the new
calibration with ``--config`` that file. The report: a table on the terminal, ``report.json`` and a
one-page ``report.png`` (residuals, uncertainties, changes); ``--json`` prints the report as JSON
and nothing else; ``--dry-run`` prints the plan and measures nothing.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import shutil
import sys
import time
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable

from plantfuse_station.config import ConfigError, StationConfig, load_station, load_yaml
from plantfuse_station.exit_codes import Exit


@dataclass(frozen=True)
class Step:
    name: str
    what: str
    place: str  # what the operator puts on the stage
    argv: Callable[
        [str, Path, str, bool], list[str]
    ]  # (station file, out dir, id, simulated) -> arguments
    outputs: Callable[[Path, str], list[Path]]
    needs: tuple[str, ...] = ()  # steps whose results it uses (a failure there skips it)


def _files(*names: str) -> Callable[[Path, str], list[Path]]:
    return lambda out, sid: [out / n.format(sid=sid) for n in names]


GEOMETRY = Step(
    "geometry",
    "station geometry file (mounting, lamps, reference material) from the station file",
    "nothing",
    lambda cfg, out, sid, sim: [],
    _files("{sid}.geometry.yaml"),
)
PUSHBROOM = (
    GEOMETRY,
    Step(
        "white",
        "white reference and dark frame of the line camera",
        "the white PTFE panel, flat under the line",
        lambda cfg, out, sid, sim: [
            "calibrate",
            "white",
            "--config",
            cfg,
            "--out",
            str(out / f"{sid}.white.npz"),
        ],
        _files("{sid}.white.npz"),
    ),
    Step(
        "spectral",
        "smile, keystone and bad pixels of the spectrograph",
        "the Hg/Ar lamp, then the halogen, then the comb, behind the diffuser (the step asks for each)",
        lambda cfg, out, sid, sim: [
            "calibrate",
            "spectral",
            "--config",
            cfg,
            "--out",
            str(out / f"{sid}.spectral.json"),
        ],
        _files("{sid}.spectral.json"),
    ),
    Step(
        "gauge",
        "line camera (focal length, principal point, distortion, pose) and depth sensor pose",
        "the reference gauge, at calibration.gauge_origin_mm on the platform",
        lambda cfg, out, sid, sim: (
            [
                "calibrate",
                "gauge",
                "--config",
                cfg,
                "--out",
                str(out / f"{sid}.json"),
                "--direct-sim",
            ]
            if sim
            else ["calibrate", "gauge", "--config", cfg, "--out", str(out / f"{sid}.json")]
        ),
        _files("{sid}.json"),
    ),
    Step(
        "lamps",
        "lamp positions from the reference hemispheres' shading",
        "the reference rig with its hemispheres",
        lambda cfg, out, sid, sim: [
            "calibrate",
            "lamps",
            "--config",
            cfg,
            "--geometry",
            str(out / f"{sid}.geometry.yaml"),
        ],
        _files("{sid}.geometry.yaml"),
        ("geometry", "gauge", "intrinsics", "registration"),
    ),
    Step(
        "reference",
        "reference (hemisphere) model of the light field",
        "the reference rig with its hemispheres",
        lambda cfg, out, sid, sim: [
            "calibrate",
            "reference",
            "--config",
            cfg,
            "--geometry",
            str(out / f"{sid}.geometry.yaml"),
            "--out",
            str(out / f"{sid}.reference.json"),
        ],
        _files("{sid}.reference.json", "{sid}.reference.npz", "{sid}.reference.pt"),
        ("geometry", "gauge", "intrinsics", "registration", "lamps"),
    ),
)
SNAPSHOT = (
    GEOMETRY,
    Step(
        "intrinsics",
        "snapshot camera lens (focal length, principal point, distortion)",
        "the chessboard target (the step poses it)",
        lambda cfg, out, sid, sim: [
            "calibrate",
            "intrinsics",
            "--config",
            cfg,
            "--camera",
            "snapshot",
            "--out",
            str(out / f"{sid}.intrinsics.json"),
        ],
        _files("{sid}.intrinsics.json"),
    ),
    Step(
        "registration",
        "camera pair (snapshot camera in the RGB-D frame) from the chessboard target",
        "the chessboard target, seen by both cameras",
        lambda cfg, out, sid, sim: [
            "calibrate",
            "registration",
            "--config",
            cfg,
            "--target",
            "--out",
            str(out / f"{sid}.json"),
        ],
        _files("{sid}.json"),
    ),
    PUSHBROOM[4],
    PUSHBROOM[5],
)
FAMILIES = {"pushbroom": PUSHBROOM, "snapshot": SNAPSHOT}


def register(sub: argparse._SubParsersAction) -> None:
    from plantfuse_station.commands.calibrate import calibrate_group

    text = "run every calibration the station needs, in order, with a report"
    p = calibrate_group(sub).add_parser(
        "all", help=text, description=__doc__.split("\n\n")[0] if __doc__ else text
    )
    p.add_argument("--config", required=True, metavar="STATION", help="station file")
    p.add_argument(
        "--out-dir",
        metavar="DIR",
        help="calibration folder to write (default: see the description)",
    )
    p.add_argument(
        "--steps", metavar="A,B", help="only these steps (default: all of the family's, in order)"
    )
    p.add_argument(
        "--dry-run", action="store_true", help="print the plan; measure nothing, write nothing"
    )
    p.add_argument(
        "--json", action="store_true", help="print the report as JSON (and nothing else)"
    )
    p.add_argument(
        "--yes", action="store_true", help="hardware: do not wait for Enter before each step"
    )
    p.set_defaults(func=run_all)


# ------------------------------------------------------------------------------ folders
def default_out_dir(cfg: StationConfig) -> Path:
    """The station's calibration folder, unless that is inside the software's checkout."""
    from plantfuse_station.geometry import calibration_dir, source_checkout, user_calibration_dir

    folder = calibration_dir(cfg).resolve()
    return user_calibration_dir(cfg) if folder.is_relative_to(source_checkout()) else folder


def station_for(cfg: StationConfig, out: Path) -> str:
    """The station file the steps run on: the station's own if ``out`` is its calibration folder,
    else a copy whose calibration paths point into ``out`` (its other paths made absolute)."""
    from plantfuse_station.geometry import calibration_dir

    if cfg.source_path and calibration_dir(cfg).resolve() == out.resolve():
        return str(cfg.source_path)
    data = load_yaml(cfg.source_path) if cfg.source_path else json.loads(cfg.model_dump_json())
    proc = data.setdefault("processing", {}) or {}
    data["processing"] = proc
    proc["calibration"] = str(out / f"{cfg.station_id}.json")
    proc["reference_model"] = str(out / f"{cfg.station_id}.reference.json")
    storage = data.setdefault("storage", {}) or {}
    data["storage"] = storage
    storage["output_dir"] = str(cfg.resolve(cfg.storage.output_dir))
    import yaml

    path = out / f"{cfg.station_id}.station.yaml"
    path.write_text(
        f"# {cfg.source_path} with its calibration in this folder (plantfuse calibrate all)\n"
        + yaml.safe_dump(data, sort_keys=False, default_flow_style=None, width=110)
    )
    return str(path)


def keep_previous(paths: list[Path], out: Path, stamp: str) -> list[tuple[Path, Path]]:
    """Copy every existing file of ``paths`` into ``out/previous/stamp/``; returns (file, copy)."""
    kept = []
    for p in paths:
        if p.exists():
            dest = out / "previous" / stamp / p.name
            dest.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(p, dest)
            kept.append((p, dest))
    return kept


# ------------------------------------------------------------------------------ figures
def figures(step: str, out: Path, sid: str) -> dict[str, Any]:
    """The headline figures of a step's result, from the files it wrote (empty if unreadable)."""
    try:
        return _FIGURES[step](out, sid)
    except Exception:  # a report must not fail on one unreadable figure
        return {}


def _gauge_figures(out: Path, sid: str) -> dict[str, Any]:
    d = json.loads((out / f"{sid}.json").read_text())
    if "focal_length_px" not in d:  # a snapshot calibration file
        return _registration_figures(out, sid)
    t = d.get("depth_to_camera", {}).get("translation_mm") or d.get("depth_to_camera", {}).get(
        "translation"
    )
    f = {
        "focal_length_px": d.get("focal_length_px"),
        "principal_point_px": d.get("principal_point_px"),
        "rms_u_px": d.get("rms_u_px"),
        "rms_v_px": d.get("rms_v_px"),
    }
    if t is not None:
        f["depth_to_camera_mm"] = [round(float(x), 3) for x in t]
    f["depth_range_offset_mm"] = d.get(
        "depth_range_offset_mm", 0.0
    )  # 0: none measured above its uncertainty
    u = d.get("uncertainty") or {}
    for k, v in u.items():
        if k not in ("method", "samples"):
            f[f"sigma_{k}"] = v
    if "depth_to_camera_translation_mm" in u:
        f["sigma_depth_to_camera_mm"] = u["depth_to_camera_translation_mm"]
    f["residuals"] = [
        (r.get("camera_du"), r.get("camera_dv"))
        for r in d.get("residuals", [])
        if r.get("camera_du") is not None
    ]
    return f


def _registration_figures(out: Path, sid: str) -> dict[str, Any]:
    import numpy as np

    d = json.loads((out / f"{sid}.json").read_text())
    m = d.get("snapshot_registration") or {}
    figs: dict[str, Any] = {
        k: m[k]
        for k in ("poses", "rms_px", "transfer_rms_px", "held_out_transfer_rms_px")
        if k in m
    }
    if "rvec" in m and "tvec_mm" in m:
        from scipy.spatial.transform import Rotation

        r = Rotation.from_rotvec(np.asarray(m["rvec"], float)).as_matrix()
        figs["snapshot_centre_mm"] = [
            round(float(x), 3) for x in -r.T @ np.asarray(m["tvec_mm"], float)
        ]
        u = m.get("uncertainty") or {}
        if "centre_mm" in u:
            figs["sigma_snapshot_centre_mm"] = u["centre_mm"]
    return figs


def _spectral_figures(out: Path, sid: str) -> dict[str, Any]:
    m = json.loads((out / f"{sid}.spectral.json").read_text())["metrics"]
    return {
        "smile_bands": m["smile"].get("effect_bands"),
        "sigma_smile_bands": m["smile"].get("effect_sigma_bands"),
        "smile_applied": m["smile"].get("applied"),
        "keystone_px": m["keystone"].get("effect_px"),
        "sigma_keystone_px": m["keystone"].get("effect_sigma_px"),
        "keystone_applied": m["keystone"].get("applied"),
        "bad_pixels": m.get("bad_pixels"),
    }


def _white_figures(out: Path, sid: str) -> dict[str, Any]:
    import numpy as np

    with np.load(out / f"{sid}.white.npz", allow_pickle=False) as z:
        meta = json.loads(str(z["meta"])) if "meta" in z.files else {}
    m = meta.get("metrics", {})
    return {
        k: m[k] for k in ("prnu_rms", "dead_pixels", "weak_bands", "output_vs_previous") if k in m
    }


def _geometry_figures(out: Path, sid: str) -> dict[str, Any]:
    from plantfuse_station.geometry import load_geometry

    geo = load_geometry(out / f"{sid}.geometry.yaml", sid)
    return {
        "lamps_mm": {
            lamp.name: [round(float(x), 2) for x in lamp.position_mm] for lamp in geo.lamps or []
        }
    }


def _intrinsics_figures(out: Path, sid: str) -> dict[str, Any]:
    d = json.loads((out / f"{sid}.intrinsics.json").read_text())
    cam = (d.get("cameras") or d).get("snapshot", {})
    i, u = cam.get("intrinsics", {}), cam.get("uncertainty", {})
    figs: dict[str, Any] = {k: cam[k] for k in ("rms_px", "held_out_rms_px") if k in cam}
    for k in ("fx", "fy", "cx", "cy"):
        if k in i:
            figs[f"{k}_px"] = i[k]
            if f"{k}_px" in u:
                figs[f"sigma_{k}_px"] = u[f"{k}_px"]
    if "distortion" in i:
        figs["distortion"] = i["distortion"]
        if "distortion" in u:
            figs["sigma_distortion"] = u["distortion"]
    return figs


def _reference_figures(out: Path, sid: str) -> dict[str, Any]:
    d = json.loads((out / f"{sid}.reference.json").read_text())
    t = d.get("metrics", {}).get("test", {})
    return {"test_r2_mean": t.get("r2_mean"), "test_rmse_norm_mean": t.get("rmse_norm_mean")}


_FIGURES: dict[str, Callable[[Path, str], dict[str, Any]]] = {
    "geometry": _geometry_figures,
    "white": _white_figures,
    "spectral": _spectral_figures,
    "gauge": _gauge_figures,
    "lamps": _geometry_figures,
    "reference": _reference_figures,
    "intrinsics": _intrinsics_figures,
    "registration": _registration_figures,
}


def changes(new: dict[str, Any], old: dict[str, Any]) -> dict[str, Any]:
    """Numeric figures that moved: ``{name: [old, new]}`` (lists element-wise, dicts one level down)."""
    out: dict[str, Any] = {}
    for k, v in new.items():
        if k == "residuals" or k not in old:
            continue
        o = old[k]
        if isinstance(v, dict) and isinstance(o, dict):
            sub = changes(v, o)
            if sub:
                out[k] = sub
        elif v != o and isinstance(v, (int, float, list)) and not isinstance(v, bool):
            out[k] = [o, v]
    return out


# ------------------------------------------------------------------------------ the run
@dataclass
class StepResult:
    name: str
    status: str  # ok, failed, skipped, planned
    seconds: float = 0.0
    command: str = ""
    log: str = ""
    error: str = ""
    figures: dict[str, Any] = field(default_factory=dict)
    previous: dict[str, Any] = field(default_factory=dict)
    changed: dict[str, Any] = field(default_factory=dict)
    kept: list[str] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        d = dict(self.__dict__)
        d["figures"] = {k: v for k, v in self.figures.items() if k != "residuals"}
        d["previous"] = {k: v for k, v in self.previous.items() if k != "residuals"}
        return d


def _run_step(argv: list[str], log: Path, capture: bool) -> int:
    from plantfuse_station.cli import main

    if not capture:
        return int(main(argv) or 0)
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf), contextlib.redirect_stderr(buf):
        try:
            rc = int(main(argv) or 0)
        except SystemExit as e:  # argparse
            rc = int(e.code or 0)
    log.write_text(buf.getvalue())
    return rc


def _step_runner(argv: list[str], log: Path, capture: bool) -> Callable[[], int]:
    return lambda: _run_step(argv, log, capture)


def _with_progress(label: str, work: Callable[[], int], quiet: bool) -> int:
    """``work()`` with a spinner and the elapsed time on the terminal (stderr)."""
    if quiet:
        return work()
    from rich.console import Console
    from rich.progress import Progress, SpinnerColumn, TextColumn, TimeElapsedColumn

    with Progress(
        SpinnerColumn(),
        TextColumn("{task.description}"),
        TimeElapsedColumn(),
        console=Console(file=sys.stderr),
        transient=True,
    ) as progress:
        progress.add_task(label, total=None)
        return work()


@dataclass(frozen=True)
class _Run:
    """What every step of one run shares."""

    cfg: StationConfig
    out: Path
    station_file: str
    stamp: str  # UTC time of the run: the folder of the files it replaces
    quiet: bool  # --json: nothing on the terminal but the report
    wait: bool  # hardware, without --yes: wait for Enter before each step
    say: Callable[..., None]

    @property
    def sid(self) -> str:
        return self.cfg.station_id


def run_all(args: argparse.Namespace) -> int:
    plan = _plan_of(args)
    if isinstance(plan, int):
        return plan
    cfg, steps, out = plan
    if args.dry_run:
        return _dry_run(cfg, steps, out, args)
    out.mkdir(parents=True, exist_ok=True)
    (out / "logs").mkdir(exist_ok=True)
    run = _Run(
        cfg,
        out,
        station_for(cfg, out),
        datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%SZ"),
        quiet=args.json,
        wait=not cfg.is_simulated and not args.yes,
        say=(lambda *a, **k: None) if args.json else print,
    )
    run.say(
        f"calibrating {run.sid} ({cfg.family}, {'simulated' if cfg.is_simulated else 'hardware'}) into {out}"
    )
    results: list[StepResult] = []
    failed = 0
    for k, step in enumerate(steps, 1):
        res = StepResult(step.name, "skipped")
        results.append(res)
        rc = _step(step, res, results[:-1], f"[{k}/{len(steps)}] {step.name}", run)
        failed = rc or failed
    _report(results, run, as_json=args.json)
    return failed  # the failed step's exit status (its command's), else 0


def _plan_of(args: argparse.Namespace) -> tuple[StationConfig, tuple[Step, ...], Path] | int:
    """The station, the steps to run (the family's, or those of ``--steps``) and the folder to write;
    an exit status (the mistake printed) when the station file or ``--steps`` is wrong."""
    try:
        cfg = load_station(args.config)
    except ConfigError as e:
        print(e, file=sys.stderr)
        return Exit.USAGE
    steps = FAMILIES.get(cfg.family)
    if steps is None:
        print(f"calibrate all: no calibration plan for the {cfg.family!r} family", file=sys.stderr)
        return Exit.USAGE
    if args.steps:
        wanted = [s.strip() for s in args.steps.split(",") if s.strip()]
        unknown = [s for s in wanted if s not in [st.name for st in steps]]
        if unknown:
            print(
                f"calibrate all: unknown step(s) {unknown} for a {cfg.family} station; its steps are "
                f"{[st.name for st in steps]}",
                file=sys.stderr,
            )
            return Exit.USAGE
        steps = tuple(s for s in steps if s.name in wanted)
    out = Path(args.out_dir).expanduser().resolve() if args.out_dir else default_out_dir(cfg)
    return cfg, steps, out


def _step(step: Step, res: StepResult, before: list[StepResult], label: str, run: _Run) -> int:
    """One step: skipped if a step it needs did not succeed; else its files kept, the operator told
    what to place, the measurement, and its figures against the previous ones. Its exit status."""
    missing = [r.name for r in before if r.name in step.needs and r.status != "ok"]
    if missing:
        res.error = f"needs {', '.join(missing)}, which did not succeed"
        run.say(f"{label}: skipped ({res.error})")
        return 0
    _before(step, res, label, run)
    t0 = time.perf_counter()
    rc = (
        _geometry_step(run.cfg, run.out, res)
        if step.name == "geometry"
        else _command_step(step, res, run)
    )
    res.seconds = round(time.perf_counter() - t0, 1)
    if rc != 0:
        res.status = "failed"
        run.say(f"      FAILED ({res.seconds:.0f} s): {res.error}")
        return rc
    res.status = "ok"
    res.figures = figures(step.name, run.out, run.sid)
    if res.log and Path(res.log).exists():
        res.kept += [
            line.split(": ", 1)[1]
            for line in Path(res.log).read_text().splitlines()
            if line.startswith("previous kept: ")
        ]
    res.changed = changes(res.figures, res.previous)
    run.say(
        f"      done ({res.seconds:.0f} s)"
        + (f"; previous kept in {Path(res.kept[0]).parent}" if res.kept else "")
    )
    return 0


def _before(step: Step, res: StepResult, label: str, run: _Run) -> None:
    """Before a step measures: the figures of the files it will replace, those files kept, and the
    operator told what it measures and what to place on the stage."""
    outputs = step.outputs(run.out, run.sid)
    res.previous = (
        figures(step.name, run.out, run.sid) if all(p.exists() for p in outputs[:1]) else {}
    )
    # white, spectral and reference keep their previous files themselves (see their logs)
    if step.name not in ("white", "spectral", "reference"):
        res.kept = [str(c) for _, c in keep_previous(outputs, run.out, run.stamp)]
    run.say(f"{label}: {step.what}")
    if step.place != "nothing":
        if run.cfg.is_simulated:
            run.say(f"      on the stage: {step.place} (the simulator places it)")
        elif run.wait:
            input(f"      place {step.place} on the stage, then press Enter ")


def _command_step(step: Step, res: StepResult, run: _Run) -> int:
    """The step's ``plantfuse calibrate ...`` command, its output in ``<out>/logs/<step>.log``
    (on hardware without ``--json``, on the terminal); a failure's last lines go into ``res.error``."""
    simulated = run.cfg.is_simulated
    argv = step.argv(run.station_file, run.out, run.sid, simulated)
    res.command = "plantfuse " + " ".join(argv)
    log = run.out / "logs" / f"{step.name}.log"
    res.log = str(log)
    rc = _with_progress(
        f"{step.name} ...", _step_runner(argv, log, simulated or run.quiet), run.quiet
    )
    if rc != 0:
        tail = log.read_text().strip().splitlines()[-3:] if log.exists() else []
        res.error = f"exit {rc}: " + " | ".join(tail)
    return rc


def _report(results: list[StepResult], run: _Run, as_json: bool) -> None:
    """``report.json`` and ``report.png`` in the folder; the report as JSON, or the table and where
    the files are, on the terminal."""
    cfg, out, sid, station_file = run.cfg, run.out, run.sid, run.station_file
    report: dict[str, Any] = {
        "station_id": sid,
        "family": cfg.family,
        "out_dir": str(out),
        "station_file": station_file,
        "created_utc": run.stamp,
        "steps": [r.as_dict() for r in results],
    }
    (out / "report.json").write_text(json.dumps(report, indent=1, default=str))
    png = _report_png(results, out / "report.png", sid)
    report["report_png"] = str(png) if png else None
    if as_json:
        print(json.dumps(report, default=str))
        return
    _print_table(results)
    run.say(f"report: {out / 'report.json'}" + (f", {png}" if png else ""))
    if station_file != str(cfg.source_path):
        run.say(
            f"to capture with this calibration: --config {station_file} (or point processing.calibration of "
            f"{cfg.source_path} at {out / (sid + '.json')})"
        )


def _geometry_step(cfg: StationConfig, out: Path, res: StepResult) -> int:
    """The geometry file: kept if the folder has one, else the station's own copied, else written
    from the station file's mounting (``python -m plantfuse_station.geometry``)."""
    from plantfuse_station.geometry import geometry_from_config, geometry_path, write_geometry

    dest = out / f"{cfg.station_id}.geometry.yaml"
    res.command = f"python -m plantfuse_station.geometry {cfg.source_path} --out {dest}"
    if dest.exists():
        res.log = "kept the folder's geometry file"
        return 0
    own = geometry_path(cfg)
    if own.exists():
        shutil.copy2(own, dest)
        res.log = f"copied {own}"
        return 0
    try:
        write_geometry(geometry_from_config(cfg), dest)
    except ValueError as e:
        res.error = str(e)
        return 1
    res.log = "written from the station file's mounting"
    return 0


def _dry_run(
    cfg: StationConfig, steps: tuple[Step, ...], out: Path, args: argparse.Namespace
) -> int:
    sid = cfg.station_id
    plan = []
    for step in steps:
        outputs = step.outputs(out, sid)
        argv = (
            step.argv(str(out / f"{sid}.station.yaml"), out, sid, cfg.is_simulated)
            if step.name != "geometry"
            else []
        )
        plan.append(
            {
                "step": step.name,
                "what": step.what,
                "place": step.place,
                "command": ("plantfuse " + " ".join(argv))
                if argv
                else "python -m plantfuse_station.geometry",
                "writes": [str(p) for p in outputs],
                "keeps_previous": [str(p) for p in outputs if p.exists()],
            }
        )
    if args.json:
        print(
            json.dumps(
                {
                    "station_id": sid,
                    "family": cfg.family,
                    "out_dir": str(out),
                    "dry_run": True,
                    "steps": plan,
                }
            )
        )
        return 0
    print(
        f"calibrate all (dry run, nothing measured): {sid}, {cfg.family}, "
        f"{'simulated' if cfg.is_simulated else 'hardware'}; would write into {out}"
    )
    for k, p in enumerate(plan, 1):
        print(f"[{k}/{len(plan)}] {p['step']}: {p['what']}")
        if p["place"] != "nothing":
            print(f"      place: {p['place']}")
        print(f"      runs:  {p['command']}")
        print(
            f"      writes: {', '.join(p['writes'])}"
            + (f" (previous kept: {len(p['keeps_previous'])})" if p["keeps_previous"] else "")
        )
    return 0


# ------------------------------------------------------------------------------ report
def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    if isinstance(v, list):
        return "[" + ", ".join(_fmt(x) for x in v) + "]"
    if isinstance(v, dict):
        return "; ".join(f"{k} {_fmt(x)}" for k, x in v.items())
    return str(v)


def headline(figs: dict[str, Any]) -> str:
    """The figures of one step, each with its standard uncertainty (``sigma_<name>``) beside it."""
    parts = []
    for k, v in figs.items():
        if k == "residuals" or k.startswith("sigma_"):
            continue
        sd = figs.get(f"sigma_{k}")
        parts.append(f"{k} {_fmt(v)}" + (f" +- {_fmt(sd)}" if sd is not None else ""))
    extra = {
        k[6:]: v
        for k, v in figs.items()
        if k.startswith("sigma_")
        and k[6:] not in figs
        and k not in ("sigma_method", "sigma_samples")
    }
    if extra:
        parts.append("uncertainties: " + "; ".join(f"{k} {_fmt(v)}" for k, v in extra.items()))
    return "; ".join(parts)


def _print_table(results: list[StepResult]) -> None:
    from rich.console import Console
    from rich.table import Table

    table = Table(title="calibration report")
    for col in ("step", "status", "s", "figures (+- standard uncertainty)", "changed (old -> new)"):
        table.add_column(col, overflow="fold")
    for r in results:
        ch = "; ".join(
            f"{k} {_fmt(v[0])} -> {_fmt(v[1])}"
            if isinstance(v, list) and len(v) == 2
            else f"{k}: {_fmt(v)}"
            for k, v in r.changed.items()
        ) or ("(first)" if not r.previous else "-")
        table.add_row(
            r.name,
            r.status if not r.error else f"{r.status}: {r.error}",
            f"{r.seconds:.0f}",
            headline(r.figures),
            ch,
        )
    Console().print(table)


def _report_png(results: list[StepResult], path: Path, sid: str) -> Path | None:
    """One page: the gauge's reprojection residuals (if any) and the table of figures."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    fig = plt.figure(figsize=(8.27, 11.69))
    res = next((r.figures.get("residuals") for r in results if r.figures.get("residuals")), None)
    top = 0.62
    if res:
        ax = fig.add_axes((0.12, 0.68, 0.8, 0.26))
        du = [a for a, _ in res]
        dv = [b for _, b in res]
        ax.scatter(du, dv, s=6)
        ax.set_xlabel("residual u (lines)")
        ax.set_ylabel("residual v (px)")
        ax.set_title("gauge corners: reprojection residuals")
        ax.axhline(0, lw=0.5, color="k")
        ax.axvline(0, lw=0.5, color="k")
    else:
        top = 0.94
    lines = [
        f"calibration of {sid}, {datetime.now(timezone.utc).isoformat(timespec='seconds')}",
        "",
    ]
    for r in results:
        lines.append(f"{r.name}: {r.status} ({r.seconds:.0f} s){'  ' + r.error if r.error else ''}")
        for part in headline(r.figures).split("; "):
            if part:
                lines.append(f"    {part}"[:110])
        for k, v in r.changed.items():
            lines.append(f"    changed {k}: {_fmt(v)}"[:110])
    fig.text(0.06, top, "\n".join(lines[:60]), va="top", family="monospace", fontsize=7)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
