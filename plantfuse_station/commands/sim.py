"""``plantfuse sim truth CAPTURE.mcap --out DIR``: the simulator's truth of a simulated capture,
for scorers outside the station (format: docs/simulation.md).

A simulator tool, not part of the station's processing: it reads the recorded station file,
plant id, stage position of the depth frame and holder angles of the capture, and hands them to
:mod:`drivers.sim.truth_file`, which rebuilds the simulated plant and writes its truth. Nothing
in processing, calibration or the stages reads what it writes (tests/test_truth_apart.py).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("sim", help="simulator tools (simulated stations only)")
    verbs = p.add_subparsers(dest="sim_command", required=True, metavar="VERB")
    t = verbs.add_parser(
        "truth", help="write the simulator's truth of a simulated capture (docs/simulation.md)"
    )
    t.add_argument("file", metavar="CAPTURE.mcap")
    t.add_argument(
        "--out", required=True, metavar="DIR", help="folder for truth.json and the leaf meshes"
    )
    t.add_argument(
        "--json", action="store_true", help="print the written truth.json's summary as JSON"
    )
    t.set_defaults(func=run_truth)


def recorded_context(path: Path) -> dict[str, Any]:
    """What the truth needs from the recording: station config, plant, capture id, the depth
    frame's stage position, the holder angle of every view, the spectral bands."""
    from plantfuse_station.recordings import schemas
    from plantfuse_station.recordings.replay import scan_capture, station_of

    events: list[dict[str, Any]] = []
    angles: dict[int, float] = {}
    snap_wl: list[float] | None = None

    def on_message(topic: str, m: Any, _lg: Any) -> None:
        nonlocal snap_wl
        if topic == schemas.TOPIC_EVENTS:
            events.append(json.loads(m.data))
        elif topic == schemas.TOPIC_SNAPSHOT_META:
            d = json.loads(m.data)
            angles[int(d["view"])] = float(d.get("angle_deg", 0.0))
            snap_wl = snap_wl or [float(w) for w in d.get("wavelengths_nm", [])] or None

    lg = scan_capture(path, on_message)
    cfg = station_of(lg)
    cap = lg.metadata.get("capture", {})
    depth_pos = None
    for ev in events:
        if ev.get("event") == "depth_done" and "stage_position_mm" in ev:
            depth_pos = float(ev["stage_position_mm"])
    if cfg.family == "pushbroom":
        assert cfg.devices.line_camera is not None
        wl = [float(w) for w in cfg.devices.line_camera.bands.wavelengths()]
    else:
        sc = cfg.devices.snapshot_camera
        wl = snap_wl or ([float(w) for w in sc.bands.wavelengths()] if sc is not None else [])
    return {
        "cfg": cfg,
        "plant_id": cap.get("plant_id", ""),
        "capture_id": cap.get("capture_id", path.stem),
        "depth_stage_position_mm": depth_pos,
        "view_angles_deg": [angles[k] for k in sorted(angles)],
        "wavelengths_nm": wl,
    }


def run_truth(args: argparse.Namespace) -> int:
    from plantfuse_station.commands._checks import mcap_input_problem, output_dir_problem
    from plantfuse_station.exit_codes import Exit
    from plantfuse_station.recordings.replay import CaptureFileError

    path, out = Path(args.file), Path(args.out)
    problem = mcap_input_problem(path) or output_dir_problem(out)
    if problem:
        print(problem, file=sys.stderr)
        return Exit.USAGE
    try:
        ctx = recorded_context(path)
    except CaptureFileError as e:
        print(str(e), file=sys.stderr)
        return Exit.USAGE
    cfg = ctx.pop("cfg")
    if not cfg.is_simulated:
        print(
            f"{path}: station {cfg.station_id!r} is not simulated: there is no simulator's truth to write",
            file=sys.stderr,
        )
        return Exit.USAGE
    import numpy as np

    from drivers.sim.truth_file import read_truth, write_truth

    written = write_truth(
        cfg,
        ctx["plant_id"],
        out,
        capture_id=ctx["capture_id"],
        depth_stage_position_mm=ctx["depth_stage_position_mm"],
        view_angles_deg=ctx["view_angles_deg"],
        wavelengths_nm=np.asarray(ctx["wavelengths_nm"]),
    )
    truth = read_truth(out)
    if args.json:
        print(
            json.dumps(
                {
                    "truth": str(written),
                    "plant_id": truth.plant_id,
                    "leaf_count": len(truth.leaves),
                    "plant_area_cm2": truth.plant_area_cm2,
                },
                indent=2,
            )
        )
    else:
        print(
            f"{path} -> {written}: plant {truth.plant_id!r}, {len(truth.leaves)} leaves, "
            f"{truth.plant_area_cm2:.2f} cm2 (meshes in {out / 'leaves'})"
        )
    return Exit.OK
