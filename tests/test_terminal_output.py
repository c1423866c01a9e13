"""Quiet, useful terminal output: ``plantfuse capture`` prints a summary (outcome, counts, where
the products are, three pictures worth opening) and ``--list-products`` the full list; an aborted
snapshot capture says how many views it recorded; ``plantfuse run`` prints what it serves and one
line per capture."""

from __future__ import annotations

import io
import time
from pathlib import Path

from monitor_helpers import DaemonThread
from plantfuse_station.acquisition.capture import CaptureResult
from plantfuse_station.acquisition.sequence import CaptureOutcome
from plantfuse_station.cli import main
from plantfuse_station.commands.capture_summary import format_capture_result, pictures_worth_opening
from plantfuse_station.commands.daemon_terminal import TerminalReport
from plantfuse_station.config import load_station
from plantfuse_station.monitor_config import WebConfig
from plantfuse_station.monitor.web import WebServer

CONFIGS = Path(__file__).parent / "configs"


def _snapshot_products(d: Path, views: int = 15) -> dict[str, Path]:
    files: dict[str, Path] = {}
    for k in range(views):
        for kind in ("rgb", "depth"):
            files[f"preview_view{k:02d}_{kind}"] = d / f"preview_view{k:02d}_{kind}.png"
        for key in (f"cloud_ply_view{k:02d}", f"reflectance_ply_view{k}"):
            files[key] = d / f"{key}.ply"
            files[key + "_bands"] = d / f"{key}.bands.json"
        files[f"registration_view{k:02d}"] = d / f"registration_view{k:02d}.png"
        files[f"plant_figure_view{k}"] = d / f"plant_view{k}.png"
        files[f"traits_view{k}_csv"] = d / f"traits_view{k}.csv"
    files |= {
        "multiview_ply": d / "multiview.ply",
        "plant_figure": d / "plant.png",
        "leaf_spectra": d / "leaf_spectra.png",
        "correction_quicklook": d / "correction_quicklook.png",
        "traits_csv": d / "traits.csv",
    }
    return files


def test_a_snapshot_capture_prints_a_summary_and_lists_products_on_request(tmp_path):
    d = tmp_path / "cap"
    o = CaptureOutcome(
        "cap", "p", "snapshot", outcome="completed", views_expected=15, views_recorded=15
    )
    res = CaptureResult(
        tmp_path / "cap.mcap",
        o,
        products_dir=d,
        product_files=_snapshot_products(d),
        processing_requested=True,
    )
    res.processing = object()  # type: ignore[assignment]  # processed (the outcome reads "completed")
    r = res.to_dict()
    n = len(r["product_files"])
    assert n >= 140
    lines = format_capture_result(r)
    assert len(lines) <= 14, "\n".join(lines)
    text = "\n".join(lines)
    assert (
        lines[0] == "capture cap: acquisition completed" and "  views: 15 of 15 recorded" in lines
    )
    assert (
        f"processing: completed; {n} product files" in text
        and f"(all {n} product files: --list-products)" in text
    )
    first = lines.index("  open first:")
    assert lines[first + 1 : first + 4] == [
        "    plant.png",
        "    leaf_spectra.png",
        "    correction_quicklook.png",
    ]
    assert (
        "    point cloud (all views): multiview.ply" in lines and "    traits: traits.csv" in lines
    )
    full = format_capture_result(r, list_products=True)
    assert sum(1 for ln in full if ln.startswith("    ") and ": " in ln) == n
    assert "open first:" not in "\n".join(full)


def test_pictures_worth_opening_take_one_of_each_kind_whole_plant_first(tmp_path):
    only_previews = {
        f"preview_view{k:02d}_{kind}": tmp_path / f"preview_view{k:02d}_{kind}.png"
        for k in range(15)
        for kind in ("rgb", "depth")
    }
    assert [p.name for p in pictures_worth_opening(only_previews)] == [
        "preview_view00_rgb.png",
        "preview_view00_depth.png",
    ]
    pushbroom = {
        "quicklook_png": tmp_path / "quicklook.png",
        "depth_png": tmp_path / "depth.png",
        "preview_rgb": tmp_path / "preview_rgb.png",
        "plant_figure": tmp_path / "plant.png",
        "cloud_ply": tmp_path / "cloud.ply",
    }
    assert [p.name for p in pictures_worth_opening(pushbroom)] == [
        "plant.png",
        "quicklook.png",
        "depth.png",
    ]


def test_an_aborted_snapshot_capture_says_how_many_views_it_recorded(tmp_path):
    o = CaptureOutcome(
        "cap",
        "p",
        "snapshot",
        outcome="aborted",
        reason="SIGINT",
        phase="views",
        views_expected=15,
        views_recorded=7,
    )
    lines = format_capture_result(CaptureResult(tmp_path / "cap.mcap", o).to_dict())
    assert lines[0] == "capture cap: acquisition aborted in phase views (SIGINT); 7 of 15 recorded"
    assert "  views: 7 of 15 recorded" in lines


def test_a_two_head_capture_counts_every_heads_lines(tmp_path):
    o = CaptureOutcome(
        "cap",
        "p",
        "pushbroom",
        outcome="aborted",
        reason="SIGTERM",
        phase="scan",
        lines_expected=922,
        lines_recorded=400,
        lines_lost=0,
    )
    o.heads = {
        "top": {"lines_expected": 922, "lines_recorded": 400, "lines_lost": 0, "lines_late": 0},
        "side": {"lines_expected": 922, "lines_recorded": 397, "lines_lost": 2, "lines_late": 1},
    }
    lines = format_capture_result(CaptureResult(tmp_path / "cap.mcap", o).to_dict())
    assert lines[0] == "capture cap: acquisition aborted in phase scan (SIGTERM)"
    assert lines[1] == (
        "  lines: head top 400 recorded (922 expected), 0 lost, 0 late; "
        "head side 397 recorded (922 expected), 2 lost, 1 late"
    )
    o.heads = {}  # a one-head station: the outcome's own counts, as before
    lines = format_capture_result(CaptureResult(tmp_path / "cap.mcap", o).to_dict())
    assert lines[1] == "  lines: 400 recorded (922 expected), 0 lost, 0 late"


def test_a_real_capture_prints_its_summary(tmp_path, capsys):
    rc = main(
        [
            "capture",
            "--config",
            str(CONFIGS / "daemon_pushbroom.yaml"),
            "--plant",
            "p1",
            "--out",
            str(tmp_path),
            "--no-progress",
        ]
    )
    out = capsys.readouterr().out.splitlines()
    assert rc == 0, out
    assert out[0].startswith("capture ") and out[0].endswith(": acquisition completed")
    assert out[1].startswith("  lines: ") and " recorded (" in out[1]
    assert len(out) <= 12, out
    first = out.index("  open first:")
    products = Path(next(ln.split(None, 1)[1] for ln in out if ln.startswith("  products:")))
    pictures = [products / ln.strip() for ln in out[first + 1 :] if ln.startswith("    ")]
    assert pictures and all(p.is_file() and p.suffix == ".png" for p in pictures)


def test_the_daemon_prints_what_it_serves_and_one_line_per_capture(tmp_path):
    cfg = load_station(CONFIGS / "daemon_pushbroom.yaml")
    web = WebServer(WebConfig(port=0, refresh_s=60))
    term = io.StringIO()
    with DaemonThread(cfg, tmp_path, [web, TerminalReport([web], stream=term)]) as dt:
        t0 = time.monotonic()
        while "schedule:" not in term.getvalue() and time.monotonic() - t0 < 10:
            time.sleep(0.02)
        served = term.getvalue().splitlines()
        r = dt.capture("plant-x")
        assert r["ok"], r
    assert served[0].startswith("daemon-pb: daemon ") and served[0].endswith(
        "serving on simulated time"
    )
    assert served[1] == f"  control socket: {tmp_path / 'ctl.sock'}"
    assert served[2] == f"  status page:    http://127.0.0.1:{web.port}/"
    assert served[3] == f"  captures to:    {tmp_path}"
    assert served[4].startswith("  schedule:       none")
    after = term.getvalue().splitlines()[len(served) :]
    assert len(after) == 1, after
    assert (
        f"capture {r['result']['outcome']['capture_id']} (manual" in after[0]
        and "plant plant-x): completed" in after[0]
    )
    assert after[0].endswith(r["result"]["mcap_path"])


def test_plantfuse_run_prints_the_page_address_it_serves(tmp_path, capsys):
    rc = main(
        [
            "run",
            "--config",
            str(CONFIGS / "daemon_pushbroom.yaml"),
            "--web",
            "127.0.0.1:0",
            "--out",
            str(tmp_path),
            "--socket",
            str(tmp_path / "ctl.sock"),
            "--until",
            "3s",
        ]
    )
    err = capsys.readouterr().err.splitlines()
    assert rc == 0, err
    assert f"  control socket: {tmp_path / 'ctl.sock'}" in err
    page = [ln for ln in err if ln.startswith("  status page:    http://127.0.0.1:")]
    assert len(page) == 1 and not page[0].endswith(":0/")  # the bound port, not the asked-for 0
    assert f"  captures to:    {tmp_path}" in err and any(
        ln.startswith("daemon stopped:") for ln in err
    )
