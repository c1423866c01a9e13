"""The MCAP project's conformance inputs (tests/data/mcap-conformance, 416 files with their
expected records) read exactly through the salvage reader behind ``inspect``, ``replay`` and
``reprocess``, through ``inspect`` and ``replay``'s message pass, and through ``recover``,
whose output python-mcap reads back with the same content. The files come from other writers'
conventions (padding after the known fields, schemaless channels, summaries with or without
repeated definitions): none may be called damaged or lose a record."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from mcap.records import Attachment, Channel, Metadata, Schema
from mcap.stream_reader import StreamReader

from plantfuse_station.recordings.inspect import inspect_capture
from plantfuse_station.recordings.salvage import open_mcap
from plantfuse_station.recordings.recover import RECOVERY_METADATA, recover
from plantfuse_station.recordings.replay import CaptureFileError, iter_messages, load_capture

DATA = Path(__file__).resolve().parent / "data" / "mcap-conformance"
INPUTS = sorted(DATA.rglob("*.mcap"))


def test_all_416_inputs_are_here() -> None:
    assert len(INPUTS) == 416 and all(p.with_suffix(".json").is_file() for p in INPUTS)


def _value(v):
    if isinstance(v, list):
        return bytes(int(x) for x in v)
    if isinstance(v, dict):
        return {k: _value(x) for k, x in v.items()}
    return v


def expected(path: Path) -> dict:
    """The data records of the expected stream: header, definitions (first time each), messages
    (with their topic), metadata, attachments; and the statistics' counts if there are any."""
    recs = json.loads(path.with_suffix(".json").read_text())["records"]
    out: dict = {
        "header": None,
        "schemas": {},
        "channels": {},
        "messages": [],
        "metadata": [],
        "attachments": [],
        "counts": None,
    }
    in_summary = False
    for r in recs:
        f = {k: _value(v) for k, v in r["fields"]}
        t = r["type"]
        if t == "Header":
            out["header"] = (f["profile"], f["library"])
        elif t == "DataEnd":
            in_summary = True
        elif t == "Schema" and not in_summary:
            out["schemas"].setdefault(int(f["id"]), (f["name"], f["encoding"], f["data"]))
        elif t == "Channel" and not in_summary:
            out["channels"].setdefault(
                int(f["id"]),
                (f["topic"], f["message_encoding"], int(f["schema_id"]), f["metadata"]),
            )
        elif t == "Message":
            out["messages"].append(
                (
                    int(f["channel_id"]),
                    int(f["sequence"]),
                    int(f["log_time"]),
                    int(f["publish_time"]),
                    f["data"],
                )
            )
        elif t == "Metadata":
            out["metadata"].append((f["name"], f["metadata"]))
        elif t == "Attachment":
            out["attachments"].append(
                (f["name"], f["media_type"], int(f["log_time"]), int(f["create_time"]), f["data"])
            )
        elif t == "Statistics":
            out["counts"] = {int(k): int(v) for k, v in f["channel_message_counts"].items()}
    return out


@pytest.mark.parametrize("path", INPUTS, ids=[p.stem for p in INPUTS])
def test_salvage_reader_reads_every_record_exactly(path: Path) -> None:
    exp = expected(path)
    got: dict = {"schemas": {}, "channels": {}, "messages": [], "metadata": [], "attachments": []}
    with open_mcap(path) as src:
        for rec in src.records():
            if isinstance(rec, tuple):
                ch, m = rec
                got["messages"].append(
                    (m.channel_id, m.sequence, m.log_time, m.publish_time, bytes(m.data))
                )
            elif isinstance(rec, Schema):
                assert rec.id not in got["schemas"]
                got["schemas"][rec.id] = (rec.name, rec.encoding, bytes(rec.data))
            elif isinstance(rec, Channel):
                assert rec.id not in got["channels"]
                got["channels"][rec.id] = (
                    rec.topic,
                    rec.message_encoding,
                    rec.schema_id,
                    dict(rec.metadata),
                )
            elif isinstance(rec, Metadata):
                got["metadata"].append((rec.name, dict(rec.metadata)))
            elif isinstance(rec, Attachment):
                got["attachments"].append(
                    (rec.name, rec.media_type, rec.log_time, rec.create_time, bytes(rec.data))
                )
        rep = src.report
    assert rep.clean and rep.complete, rep.describe()
    assert (rep.profile, rep.library) == exp["header"]
    for key in got:
        assert got[key] == exp[key], key
    if exp["counts"] is not None and exp["channels"]:
        assert rep.expected == {exp["channels"][c][0]: n for c, n in exp["counts"].items()}


@pytest.mark.parametrize("path", INPUTS, ids=[p.stem for p in INPUTS])
def test_inspect_and_replay_read_every_input_exactly(path: Path) -> None:
    exp = expected(path)
    d = inspect_capture(path)
    assert d["complete"] and d["truncated"] == ""
    topics = {}
    for c, (topic, *_rest) in exp["channels"].items():
        topics[topic] = topics.get(topic, 0) + sum(m[0] == c for m in exp["messages"])
    assert {c["topic"]: c["messages"] for c in d["channels"]} == topics
    assert d["metadata"] == sorted(n for n, _ in exp["metadata"])
    assert d["attachments"] == sorted(a[0] for a in exp["attachments"])
    got = [
        (t, m.sequence, m.log_time, m.publish_time, bytes(m.data)) for t, m in iter_messages(path)
    ]
    assert got == [(exp["channels"][m[0]][0],) + m[1:] for m in exp["messages"]]
    # not a plantfuse capture: replay's loader says so in one line instead of guessing
    with pytest.raises(CaptureFileError):
        load_capture(path)


@pytest.mark.parametrize("path", INPUTS, ids=[p.stem for p in INPUTS])
def test_recover_copies_every_input_exactly(path: Path, tmp_path: Path) -> None:
    exp = expected(path)
    res = recover(path, tmp_path / "r.mcap")
    assert res.report.clean and res.messages_written == len(exp["messages"])
    schemas, channels, messages, metadata, attachments = {}, {}, [], [], []
    with open(res.output, "rb") as f:
        for rec in StreamReader(f, validate_crcs=True).records:
            if isinstance(rec, Schema):
                schemas[rec.id] = (rec.name, rec.encoding, bytes(rec.data))
            elif isinstance(rec, Channel):
                channels[rec.id] = (
                    rec.topic,
                    rec.message_encoding,
                    schemas[rec.schema_id] if rec.schema_id else None,
                    dict(rec.metadata),
                )
            elif type(rec).__name__ == "Message":
                messages.append(
                    (
                        channels[rec.channel_id],
                        rec.sequence,
                        rec.log_time,
                        rec.publish_time,
                        bytes(rec.data),
                    )
                )
            elif isinstance(rec, Metadata):
                if rec.name != RECOVERY_METADATA:
                    metadata.append((rec.name, dict(rec.metadata)))
            elif isinstance(rec, Attachment):
                attachments.append(
                    (rec.name, rec.media_type, rec.log_time, rec.create_time, bytes(rec.data))
                )

    def channel(cid: int) -> tuple:
        topic, enc, sid, meta = exp["channels"][cid]
        return topic, enc, exp["schemas"][sid] if sid else None, meta

    assert messages == [(channel(m[0]),) + m[1:] for m in exp["messages"]]
    assert sorted(metadata) == sorted(exp["metadata"])
    assert attachments == exp["attachments"]
