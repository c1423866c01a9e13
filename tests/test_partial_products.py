"""Partial data is never silent: a recording with lines missing (cut short by a crash) replays to
products marked ``partial`` (products.json, every trait row, no plant total), ``inspect`` says
so, and ``plantfuse replay`` exits with its own code; the whole recording replays with exit 0 and
its plant totals. How "missing" is judged: the header's planned count against the lines in the
scan span, or the views recorded (plantfuse_station/stages/completeness.py)."""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import pytest

from plantfuse_station.cli import main as cli_main
from plantfuse_station.config import load_station
from plantfuse_station.exit_codes import Exit
from plantfuse_station.stages.completeness import judge, lines_in_span
from tests.fakes.mcap_damage import chunk_layout

CONFIGS = Path(__file__).parent / "configs"
STAGES = "fusion,traits"


def test_the_judgement_follows_the_acquisitions_rule() -> None:
    assert not judge("lines", 911, 911).partial
    assert not judge("lines", 911, 902).partial  # 9 missing: within 1 %
    got = judge("lines", 911, 377, truncated="truncated at byte 5 of 9")
    assert got.partial and got.planned == 911 and got.recorded == 377
    assert (
        got.reason.startswith("377 of 911 planned lines in the scan span (534 missing)")
        and "byte 5" in got.reason
    )
    assert (
        judge("lines", 100, 99).partial is False and judge("lines", 100, 98).partial
    )  # at least 2 missing
    assert judge("views", 15, 14).partial and not judge("views", 15, 15).partial
    # no plan in the header: the recorded outcome decides
    assert not judge("lines", 0, 300).partial
    assert judge("lines", 0, 300, "incomplete", "line_camera: 300 of 911").partial
    assert lines_in_span(None, 0, 1) == 0
    assert lines_in_span([5.0, 10.0, 15.0, float("nan"), 20.0], 20.0, 10.0) == 3  # a reverse scan


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """A simulated capture of the small fusion station (no processing) and its calibration."""
    from plantfuse_station.acquisition.capture import capture_once
    from sim_truth import truth_calibration

    cfg = load_station(CONFIGS / "fusion_small.yaml")
    cfg = cfg.model_copy(
        update={
            "capture": cfg.capture.model_copy(update={"depth_frames": 3}),  # fewer renders
            # a chunk every 50 ms of wall clock: many line chunks to cut between, whatever the load
            "storage": cfg.storage.model_copy(update={"flush_interval_s": 0.05}),
        }
    )
    root = tmp_path_factory.mktemp("partial")
    res = capture_once(cfg, "partial-1", root, process=False, virtual=True)
    assert res.outcome.outcome == "completed"
    cal = root / "calibration.json"
    truth_calibration(cfg).save(cal)
    return Path(res.mcap_path), cal


def _replay(mcap: Path, cal: Path, out: Path) -> tuple[int, dict, dict]:
    code = cli_main(
        ["replay", str(mcap), "--out", str(out), "--calibration", str(cal), "--stages", STAGES]
    )
    return (
        code,
        json.loads((out / "products.json").read_text()),
        json.loads((out / "traits.json").read_text()),
    )


def _cut_after_half_the_lines(data: bytes) -> int:
    """A byte inside the first chunk after the one where half of the recording's lines are in:
    the file keeps at least half of its lines (the plant's middle, where its leaves are) and
    loses the rest. The writer closes chunks by size and by its flush interval on the wall
    clock, so how many lines a chunk holds depends on the machine's load: the cut follows the
    lines, not the chunks' order."""
    chunks = chunk_layout(data)
    per_channel = Counter(ch for c in chunks for ch, _ in c.messages)
    lines = per_channel.most_common(1)[0][0]  # the line images: the most messages of any channel
    total, seen = per_channel[lines], 0
    for k, c in enumerate(chunks[:-1]):
        seen += sum(1 for ch, _ in c.messages if ch == lines)
        if 2 * seen >= total:
            after = chunks[k + 1]
            assert any(ch == lines for ch, _ in after.messages), "no lines after the cut"
            return (after.offset + after.end) // 2
    raise AssertionError(f"half of the {total} lines are only in the last chunk: no cut keeps half")


def test_a_whole_recording_is_not_partial(recorded, tmp_path, capsys) -> None:
    mcap, cal = recorded
    code, manifest, traits = _replay(mcap, cal, tmp_path / "whole")
    assert code == Exit.OK, capsys.readouterr()
    assert manifest["partial"] is False and manifest["completeness"]["planned"] > 100
    assert manifest["errors"] == {}
    assert manifest["metrics"]["plant_area_cm2"] > 0 and traits["plant"]["area_cm2"] > 0
    assert traits["plant"]["leaf_count"] == len(traits["leaves"]) > 0
    assert not any(r["partial"] for r in traits["leaves"])


def test_a_truncated_recording_replays_partial_with_its_own_exit_code(
    recorded, tmp_path, capsys
) -> None:
    mcap, cal = recorded
    data = mcap.read_bytes()
    short = tmp_path / "cut.mcap"
    short.write_bytes(data[: _cut_after_half_the_lines(data)])

    code, manifest, traits = _replay(short, cal, tmp_path / "cut")
    out = capsys.readouterr().out
    assert code == Exit.PARTIAL == 10
    assert "partial:" in out and "no plant totals" in out
    done = manifest["completeness"]
    assert manifest["partial"] is True and done["partial"] and done["unit"] == "lines"
    assert (
        0 < done["recorded"] < done["planned"]
        and f"{done['recorded']} of {done['planned']}" in done["reason"]
    )
    assert "truncated at byte" in done["reason"]
    assert manifest["errors"] == {}  # the stages ran: the leaves that were scanned are measured
    assert manifest["metrics"]["plant_area_cm2"] is None and "partial" in manifest["metrics"]
    assert any("partial data" in w for w in manifest["warnings"]["traits"])
    assert traits["meta"]["completeness"] == done
    assert traits["leaves"] and all(
        r["partial"] and "partial_scan" in r["quality"] for r in traits["leaves"]
    )
    plant = traits["plant"]
    assert plant["partial"] and plant["area_cm2"] is None and plant["leaf_count"] is None
    assert plant["leaves_found"] == len(traits["leaves"]) and "partial scan" in plant["totals_note"]
    # inspect says so before any processing
    assert cli_main(["inspect", str(short), "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["completeness"]["partial"] and d["completeness"]["planned"] == done["planned"]
    assert cli_main(["inspect", str(short)]) == 0
    assert "partial " in capsys.readouterr().out


def test_the_web_catalog_says_partial_and_sums_nothing(tmp_path) -> None:
    """The status page's capture view reads products.json's completeness: the capture is shown
    partial and its plant row (the plant-over-time charts) has no leaf count or total area."""
    import math

    import numpy as np

    from plantfuse_station.monitor.catalog import Catalog
    from processing.trait_products import write_leaf_traits
    from processing.trait_schema import Completeness
    from processing.traits import LeafTraits

    (tmp_path / "cap.mcap").write_bytes(b"\x89MCAP0\r\n")  # no summary: a capture cut short
    prod = tmp_path / "cap"
    wl = np.linspace(400, 1000, 31)
    spec = (0.05 + 0.45 / (1 + np.exp(-(wl - 715) / 12))).tolist()
    leaves = [
        LeafTraits(k, 300, 10.0 + k, 9.5 + k, 30.0, [0, 0, 1], [0, 0, 0], 0.8, spec)
        for k in range(2)
    ]
    done = Completeness(
        partial=True, unit="lines", planned=911, recorded=377, reason="377 of 911 planned lines"
    )
    write_leaf_traits(
        prod,
        "traits",
        leaves,
        wl,
        capture_id="cap",
        plant_id="p",
        quantity="reflectance",
        completeness=done,
    )
    (prod / "products.json").write_text(
        json.dumps({"completeness": done.model_dump(), "partial": True})
    )
    info = Catalog(tmp_path).capture("cap")
    assert info is not None and info.partial == "377 of 911 planned lines" and len(info.leaves) == 2
    plant = info.plant_traits()
    assert math.isnan(plant["leaf_area_cm2"]) and math.isnan(plant["leaf_count"])
    assert 0.7 < plant["ndvi"] < 0.95  # the means of the leaves seen are still given
    (prod / "products.json").write_text(
        json.dumps({"completeness": {**done.model_dump(), "partial": False}})
    )
    whole = Catalog(tmp_path).capture("cap")
    assert whole.partial == "" and whole.plant_traits()["leaf_area_cm2"] == 21.0


def test_every_exit_code_is_in_the_readme_table() -> None:
    import re

    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    documented = {int(m) for m in re.findall(r"^\| (\d+) \|", readme, flags=re.M)}
    codes = {int(e) for e in Exit if e is not Exit.SIGNAL_BASE}
    assert codes <= documented, sorted(codes - documented)
    assert len(Exit.__members__) == len(list(Exit)), "two exit codes share a number (an Enum alias)"


def test_a_snapshot_recording_missing_views_replays_partial(tmp_path, capsys) -> None:
    """Views planned by the header but not in the file: the products say so and replay exits 10."""
    import io

    from mcap.records import Channel
    from mcap.stream_reader import StreamReader

    from plantfuse_station.acquisition.capture import capture_once
    from plantfuse_station.recordings import schemas

    cfg = load_station(CONFIGS / "faults_snapshot.yaml")
    res = capture_once(cfg, "snap-partial", tmp_path / "cap", process=False, virtual=True)
    data = Path(res.mcap_path).read_bytes()
    channel = next(
        r.id
        for r in StreamReader(io.BytesIO(data)).records
        if isinstance(r, Channel) and r.topic == schemas.TOPIC_SNAPSHOT
    )
    holding = [c for c in chunk_layout(data) if any(ch == channel for ch, _ in c.messages)]
    short = tmp_path / "short.mcap"
    short.write_bytes(data[: holding[-1].offset])  # cut before the chunk of the last view's frame
    code = cli_main(["replay", str(short), "--out", str(tmp_path / "out"), "--stages", "preview"])
    assert code == Exit.PARTIAL
    done = json.loads((tmp_path / "out" / "products.json").read_text())["completeness"]
    assert done["partial"] and done["unit"] == "views" and done["planned"] == cfg.capture.views
    assert (
        done["recorded"] < cfg.capture.views
        and f"of {cfg.capture.views} planned views recorded" in done["reason"]
    )
    capsys.readouterr()
    assert cli_main(["inspect", str(short), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["completeness"] == done
