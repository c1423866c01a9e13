"""Stage warnings (Products.warn) travel from the worker's summary to the capture result, the
``plantfuse capture`` output and the daemon's status."""

from __future__ import annotations

from pathlib import Path

from plantfuse_station.acquisition.capture import CaptureResult, apply_processing_result
from plantfuse_station.commands.capture import _print_result
from plantfuse_station.commands.status import format_status
from plantfuse_station.stages.pipeline import Products
from plantfuse_station.recordings.processing_queue import ProcessingResult
from plantfuse_station.acquisition.sequence import CaptureOutcome


def test_warnings_reach_the_result_the_command_and_the_status(tmp_path: Path, capsys):
    products = Products(tmp_path)
    products.warn("registration", "stored camera model: has a camera moved?")
    products.warn("registration", "second")
    summary = {
        "mcap_path": str(tmp_path / "c.mcap"),
        "products_dir": str(tmp_path),
        "files": {},
        "metrics": {},
        "errors": {},
        "warnings": products.warnings,
        "stages_run": ["registration"],
    }
    proc = ProcessingResult.from_summary(summary)
    assert proc.ok and proc.warnings == {
        "registration": ["stored camera model: has a camera moved?", "second"]
    }
    result = CaptureResult(
        tmp_path / "c.mcap", CaptureOutcome("cap", "p", "snapshot", outcome="completed")
    )
    apply_processing_result(result, proc)
    d = result.to_dict()
    assert d["processing_warnings"] == proc.warnings
    assert _print_result(d, as_json=False) == 0  # a warning does not fail the capture
    out = capsys.readouterr().out
    assert (
        "stage registration warning: stored camera model: has a camera moved?" in out
        and "warning: second" in out
    )
    st = {
        "station_id": "s",
        "state": "idle",
        "last": [
            {
                "plant_id": "p",
                "outcome": "completed",
                "processing": "ok",
                "processing_warnings": proc.warnings,
            }
        ],
    }
    assert "registration warning: second" in format_status(st, live=True)
    # summaries written before warnings existed still load
    del summary["warnings"]
    assert ProcessingResult.from_summary(summary).warnings == {}
