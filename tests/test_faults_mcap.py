"""Damaged MCAP files: truncation, flipped bytes, not MCAP at all (issue 8, bad input and
crash-safe recording). The ground truth of which chunk held which message comes from
python-mcap's own stream reader on the intact file (tests/fakes/mcap_damage.py)."""

from __future__ import annotations

import argparse
import json
import random

import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType

from plantfuse_station.commands import recover as recover_cmd
from plantfuse_station.recordings.salvage import McapFormatError, is_complete, open_mcap, scan
from plantfuse_station.recordings.recover import RECOVERY_METADATA, recover
from tests.fakes.mcap_damage import chunk_layout, flipped, topic_of, truncated, write_sample

VARIANTS = {
    "zstd": dict(compression=CompressionType.ZSTD),
    "lz4": dict(compression=CompressionType.LZ4),
    "uncompressed": dict(compression=CompressionType.NONE),
}


@pytest.fixture(scope="module", params=list(VARIANTS))
def sample(request, tmp_path_factory):
    path = tmp_path_factory.mktemp("mcap") / f"{request.param}.mcap"
    truth = write_sample(path, **VARIANTS[request.param])
    data = path.read_bytes()
    return request.param, data, truth, chunk_layout(data)


def read_back(path) -> tuple[dict[tuple[str, int], bytes], object]:
    got = {}
    src = open_mcap(path)
    with src:
        for _schema, ch, msg in src.iter_messages():
            key = (ch.topic, msg.sequence)
            assert key not in got, f"message {key} read twice"
            got[key] = bytes(msg.data)
        return got, src.report


def test_intact_file_is_clean(sample, tmp_path):
    _, data, truth, spans = sample
    p = tmp_path / "ok.mcap"
    p.write_bytes(data)
    got, rep = read_back(p)
    assert got == truth
    assert rep.clean and rep.complete and rep.has_summary and is_complete(p)
    assert rep.chunks_ok == len(spans) and rep.expected == {
        t: sum(k[0] == t for k in truth) for t in ("/line_camera/line", "/events")
    }
    assert rep.metadata == 1 and rep.attachments == 1


def test_truncation_keeps_every_complete_chunk(sample, tmp_path):
    """Cut the file anywhere (each chunk boundary and around it, inside headers, at random):
    exactly the messages of chunks that were wholly written are read, byte for byte, and the
    truncation point is reported."""
    name, data, truth, spans = sample
    cuts = {8, 9, 20, len(data) - 1}
    for s in spans:
        cuts |= {s.offset, s.offset + 1, s.offset + 9, s.offset + 30, s.end - 1, s.end, s.end + 1}
    cuts |= set(random.Random(name).sample(range(8, len(data)), 40))
    p = tmp_path / "cut.mcap"
    for cut in sorted(c for c in cuts if 8 <= c < len(data)):
        p.write_bytes(truncated(data, cut))
        got, rep = read_back(p)
        whole = {(topic_of(c), q) for s in spans if s.end <= cut for c, q in s.messages}
        assert set(got) == whole, f"cut at {cut}"
        assert all(got[k] == truth[k] for k in got)
        assert not rep.complete and not rep.clean
        partial = [s for s in spans if s.offset < cut < s.end]
        if partial:
            assert rep.truncated_at == partial[0].offset
            assert [d.offset for d in rep.chunks_dropped] == [partial[0].offset]
            assert f"truncated at byte {partial[0].offset}" in rep.describe()


def test_flipped_bytes_lose_at_most_the_chunk_they_hit(sample, tmp_path):
    """Flip a bit anywhere (random offsets plus every field of every chunk header): nothing
    wrong is ever read, only the hit chunk's messages can be lost, and a loss is reported at
    that chunk's byte offset."""
    name, data, truth, spans = sample
    offsets = set(random.Random(f"flip-{name}").sample(range(8, len(data) - 8), 60))
    for s in spans:
        offsets |= {
            s.offset,
            s.offset + 1,
            s.offset + 4,
            s.offset + 8,
            s.offset + 9 + 17,
            s.offset + 9 + 25,
            s.offset + 9 + 29,
            (s.offset + s.end) // 2,
            s.end - 1,
        }
    p = tmp_path / "flip.mcap"
    for off in sorted(offsets):
        for mask in (0x01, 0x80):
            p.write_bytes(flipped(data, off, mask))
            got, rep = read_back(p)
            assert all(got[k] == truth[k] for k in got), f"wrong payload after flip at {off}"
            lost = set(truth) - set(got)
            hit = [s for s in spans if s.offset <= off < s.end]
            if lost:
                assert hit, f"flip at {off} outside any chunk lost {len(lost)} messages"
                assert lost <= {(topic_of(c), q) for c, q in hit[0].messages}, f"flip at {off}"
                assert hit[0].offset in {d.offset for d in rep.problems()}, (off, rep.describe())
                assert not rep.clean


def test_crc_mismatch_reports_offset_and_reads_on(tmp_path):
    p = tmp_path / "a.mcap"
    truth = write_sample(p, compression=CompressionType.NONE)
    data = p.read_bytes()
    spans = chunk_layout(data)
    victim = spans[1]
    p.write_bytes(flipped(data, (victim.offset + victim.end) // 2))
    got, rep = read_back(p)
    assert [(d.offset, d.kind) for d in rep.chunks_dropped] == [(victim.offset, "crc_mismatch")]
    assert rep.chunks_dropped[0].messages_lost == len(victim.messages)
    assert len(got) == len(truth) - len(victim.messages)
    assert rep.chunks_ok == len(spans) - 1
    assert f"byte {victim.offset}: crc_mismatch" in rep.describe()


def test_lost_channel_definition_is_taken_from_the_damaged_chunk(tmp_path):
    """The writer defines each channel only in the first chunk that used it; if that chunk is
    damaged and the file has no summary (truncated), later chunks keep their channel."""
    p = tmp_path / "a.mcap"
    write_sample(p, compression=CompressionType.NONE)
    data = p.read_bytes()
    spans = chunk_layout(data)
    first = spans[0]
    # damage a message payload near the end of the first chunk, cut the summary off
    bad = truncated(flipped(data, first.end - 40), spans[-1].end)
    p.write_bytes(bad)
    got, rep = read_back(p)
    assert rep.channels_from_damaged_chunks == ["/line_camera/line", "/events"]
    later = {(topic_of(c), q) for s in spans[1:] for c, q in s.messages}
    assert set(got) == later and rep.orphan_messages == 0


def test_unchunked_file_truncation(tmp_path):
    p = tmp_path / "plain.mcap"
    truth = write_sample(p, chunked=False, lines=60)
    data = p.read_bytes()
    for cut in random.Random(3).sample(range(8, len(data)), 30):
        p.write_bytes(truncated(data, cut))
        got, rep = read_back(p)
        assert all(got[k] == truth[k] for k in got)
        # messages are read in order up to the cut: a prefix of the line sequence
        seqs = sorted(q for t, q in got if t == "/line_camera/line")
        assert seqs == list(range(len(seqs)))


NOT_MCAP = {
    "empty": b"",
    "short": b"\x89MC",
    "text": b"station_id: pushbroom-sim-01\ndevices: {}\n",
    "png": b"\x89PNG\r\n\x1a\n" + b"\0" * 64,
    "mcap-v1-magic": b"\x89MCAP1\r\n" + b"\0" * 64,
    "zip": b"PK\x03\x04" + b"\0" * 64,
}


@pytest.mark.parametrize("name", list(NOT_MCAP))
def test_not_mcap_is_a_clear_error(name, tmp_path):
    p = tmp_path / f"{name}.mcap"
    p.write_bytes(NOT_MCAP[name])
    with pytest.raises(McapFormatError) as ei:
        scan(p)
    assert ei.value.offset == 0 and "at byte 0" in str(ei.value) and str(p) in str(ei.value)


def test_missing_file_is_a_clear_error(tmp_path):
    with pytest.raises(McapFormatError, match="cannot open"):
        scan(tmp_path / "nope.mcap")


def test_magic_then_garbage_reports_offset_8(tmp_path):
    p = tmp_path / "g.mcap"
    p.write_bytes(b"\x89MCAP0\r\n" + bytes(random.Random(0).randrange(256) for _ in range(5000)))
    rep = scan(p)
    assert rep.total_messages == 0 and not rep.clean
    assert rep.problems()[0].offset == 8


# ------------------------------------------------------------------------------ recover
def test_recover_writes_complete_indexed_file(tmp_path):
    src = tmp_path / "cap.mcap"
    truth = write_sample(src)
    data = src.read_bytes()
    spans = chunk_layout(data)
    cut = (spans[3].offset + spans[3].end) // 2
    src.write_bytes(flipped(truncated(data, cut), (spans[1].offset + spans[1].end) // 2))
    res = recover(src)
    assert res.output == tmp_path / "cap.recovered.mcap" and src.read_bytes()[:cut] is not None
    expected = {(topic_of(c), q) for s in (spans[0], spans[2]) for c, q in s.messages}
    assert res.messages_written == len(expected)
    with open(res.output, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert (
            summary is not None
            and summary.chunk_indexes
            and summary.statistics.message_count == len(expected)
        )
        got = {(ch.topic, m.sequence): m.data for _s, ch, m in reader.iter_messages()}
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    assert set(got) == expected and all(got[k] == truth[k] for k in got)
    assert meta["station"] == {"station_id": "faults-test"}
    rec = meta[RECOVERY_METADATA]
    assert rec["truncated_at"] == str(spans[3].offset) and rec["chunks_dropped"] == "2"
    assert rec["dropped_offsets"] == f"{spans[1].offset},{spans[3].offset}"
    # a recovered file is itself clean
    assert scan(res.output).clean


def test_recover_keeps_attachments_and_metadata_of_a_complete_file(tmp_path):
    src = tmp_path / "cap.mcap"
    write_sample(src)
    res = recover(src, tmp_path / "out.mcap")
    with open(res.output, "rb") as f:
        reader = make_reader(f)
        atts = [(a.name, a.data) for a in reader.iter_attachments()]
    assert atts == [("calibration.json", b'{"rms": 0.4}')]


def test_recover_refuses_to_overwrite_source(tmp_path):
    src = tmp_path / "cap.mcap"
    write_sample(src, lines=10)
    with pytest.raises(ValueError, match="refusing to overwrite"):
        recover(src, src)


def _cli(argv):
    parser = argparse.ArgumentParser()
    recover_cmd.register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(argv)
    return args.func(args)


def test_recover_command(tmp_path, capsys):
    src = tmp_path / "cap.mcap"
    write_sample(src)
    data = src.read_bytes()
    src.write_bytes(data[: len(data) * 2 // 3])
    assert _cli(["recover", str(src), "--out", str(tmp_path / "fixed.mcap"), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert (
        out["truncated_at"] is not None
        and out["messages_written"] == sum(out["messages"].values()) > 0
    )
    assert (tmp_path / "fixed.mcap").exists()
    assert _cli(["recover", str(src)]) == 0
    text = capsys.readouterr().out
    assert "truncated at byte" in text and "complete and indexed" in text
    bad = tmp_path / "bad.mcap"
    bad.write_text("not mcap")
    assert _cli(["recover", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "at byte 0" in err and "not an MCAP file" in err


@pytest.mark.parametrize("tail", ["zeros", "garbage"])
def test_crash_tail_of_zeros_or_garbage(sample, tmp_path, tail):
    """After a power loss a filesystem may leave the file's last blocks zero-filled (allocated,
    never written) or holding stale bytes: everything before is read, the tail is reported."""
    name, data, truth, spans = sample
    cut = (spans[2].offset + spans[2].end) // 2
    extra = (
        bytes(300_000)
        if tail == "zeros"
        else bytes(random.Random(1).randrange(256) for _ in range(30_000))
    )
    p = tmp_path / "tail.mcap"
    p.write_bytes(data[:cut] + extra)
    got, rep = read_back(p)
    assert set(got) == {(topic_of(c), q) for s in spans[:2] for c, q in s.messages}
    assert all(got[k] == truth[k] for k in got)
    assert spans[2].offset in {d.offset for d in rep.problems()} and rep.truncated_at is not None
    if tail == "zeros":
        assert "all zero" in rep.describe()


def test_partial_last_chunk_on_request(sample, tmp_path):
    """``partial=True`` also reads the complete messages at the start of a torn last chunk
    (counted as unverified); they are exactly the first messages of that chunk, byte for byte."""
    name, data, truth, spans = sample
    torn = spans[3]
    p = tmp_path / "torn.mcap"
    p.write_bytes(data[: torn.offset + (torn.end - torn.offset) * 3 // 4])
    whole = {(topic_of(c), q) for s in spans[:3] for c, q in s.messages}
    with open_mcap(p, partial=True) as src:
        got = {(ch.topic, m.sequence): bytes(m.data) for _s, ch, m in src.iter_messages()}
        rep = src.report
    extra = [k for k in got if k not in whole]
    assert whole <= set(got) and all(got[k] == truth[k] for k in got)
    assert extra == [(topic_of(c), q) for c, q in torn.messages[: len(extra)]]
    assert rep.unverified_messages == len(extra)
    if name == "uncompressed":  # compressed frames of this size hold one block: nothing decodes
        assert len(extra) > 0 and "torn last chunk" in rep.describe()
    res = recover(p, tmp_path / "out.mcap", partial=True)
    assert res.messages_written == len(got)
