"""``replay`` and ``inspect`` on damaged capture files (issue 8): a recording cut short (no
summary, partial last chunk) or with a flipped byte is read up to / around the damage and the
damage is reported with its byte offset; a file that is not MCAP is a clear error. The capture
files are real ones from the simulated station, damaged afterwards."""

from __future__ import annotations

from pathlib import Path

import pytest


from drivers.sim.timeloop import run  # noqa: E402
from plantfuse_station.acquisition.capture import capture_async  # noqa: E402
from plantfuse_station.config import load_station  # noqa: E402
from plantfuse_station.recordings.inspect import format_inspection, inspect_capture  # noqa: E402
from plantfuse_station.recordings.salvage import scan  # noqa: E402
from plantfuse_station.recordings.replay import CaptureFileError, load_capture  # noqa: E402
from tests.fakes.mcap_damage import chunk_layout, flipped  # noqa: E402

CFG = Path(__file__).parent / "configs" / "faults_pushbroom.yaml"
LINE = "/line_camera/line"


@pytest.fixture(scope="module")
def capture_file(tmp_path_factory) -> bytes:
    out = tmp_path_factory.mktemp("cap")
    cfg = load_station(CFG)
    res = run(capture_async(cfg, "plant-1", out, process=False))
    assert res.outcome.outcome == "completed"
    return res.mcap_path.read_bytes()


def _line_chunks(data: bytes):
    """Chunks that hold line messages (ground truth from python-mcap's own reader)."""
    spans = chunk_layout(data)
    return [s for s in spans if len(s.messages) > 5]


def test_truncated_capture_replays_and_says_so(capture_file, tmp_path):
    spans = _line_chunks(capture_file)
    cut_chunk = spans[len(spans) // 2]
    p = tmp_path / "cut.mcap"
    p.write_bytes(capture_file[: (cut_chunk.offset + cut_chunk.end) // 2])
    truth = scan(p)
    inputs = load_capture(p, cache_dir=tmp_path / "cache")
    assert f"truncated at byte {cut_chunk.offset}" in inputs.recording.truncated
    assert inputs.cube is not None and inputs.cube.shape[0] == truth.messages[LINE] > 0
    d = inspect_capture(p)
    assert not d["complete"] and f"truncated at byte {cut_chunk.offset}" in d["truncated"]
    assert d["lines"]["recorded"] == truth.messages[LINE]
    assert "truncated at byte" in format_inspection(d)


def test_flipped_byte_skips_one_chunk_and_reads_on(capture_file, tmp_path):
    spans = _line_chunks(capture_file)
    victim = spans[1]
    p = tmp_path / "flip.mcap"
    p.write_bytes(flipped(capture_file, (victim.offset + victim.end) // 2, 0x40))
    inputs = load_capture(p, cache_dir=tmp_path / "cache")
    assert f"skipped at byte(s) {victim.offset}" in inputs.recording.truncated
    total = sum(
        1
        for s in chunk_layout(capture_file)
        for c, _ in s.messages
        if c == _line_channel(capture_file)
    )
    lost = sum(1 for c, _ in victim.messages if c == _line_channel(capture_file))
    assert inputs.cube.shape[0] == total - lost  # the chunks after the damage are read too
    d = inspect_capture(p)
    assert d["complete"] and "skipped" in d["truncated"]


def _line_channel(data: bytes) -> int:
    from mcap.records import Channel
    from mcap.stream_reader import StreamReader
    import io

    for rec in StreamReader(io.BytesIO(data)).records:
        if isinstance(rec, Channel) and rec.topic == LINE:
            return rec.id
    raise AssertionError("no line channel")


@pytest.mark.parametrize(
    "content",
    [b"", b"not an mcap file at all", b"\x89PNG\r\n\x1a\n" + b"\0" * 100],
    ids=["empty", "text", "png"],
)
def test_not_mcap_is_a_clear_error(content, tmp_path):
    p = tmp_path / "bad.mcap"
    p.write_bytes(content)
    with pytest.raises(CaptureFileError, match="at byte 0"):
        load_capture(p, cache_dir=tmp_path / "cache")
    with pytest.raises(CaptureFileError, match="at byte 0"):
        inspect_capture(p)
