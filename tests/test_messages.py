"""The message models every side of the daemon speaks (plantfuse_station/messages.py): each
round-trips through its JSON and validates against its own JSON Schema; the daemon's socket
answers a bad request with an error naming the field and value and goes on serving; the CLI
reads the replies; the page serves every schema at /api/schema; the MCAP JSON channels carry the
same schemas."""

from __future__ import annotations

import asyncio
import dataclasses
import json
import threading
import urllib.error
import urllib.request
from pathlib import Path

import pytest
from jsonschema import Draft202012Validator

from plantfuse_station import messages as msg
from plantfuse_station.config import load_station
from plantfuse_station.operation import control

CONFIGS = Path(__file__).parent / "configs"

JOB = msg.JobInfo(
    plant_id="P-1",
    source="schedule",
    entry="morning",
    attempt=1,
    due_utc="2026-12-22T06:00:00+00:00",
    due_ns=1_797_919_200_000_000_000,
    position="bench-2",
)
SLOT = msg.SlotInfo(
    entry="morning",
    due_ns=1_797_919_200_000_000_000,
    due_utc="2026-12-22T06:00:00+00:00",
    plants=["P-1", "P-2"],
)
RECORD = msg.CaptureRecord(
    **JOB.model_dump(),
    capture_id="st_P-1_20261222T060000Z",
    outcome="completed",
    started_utc="2026-12-22T06:00:00+00:00",
    ended_utc="2026-12-22T06:01:40+00:00",
    mcap="/data/st_P-1.mcap",
    lines_recorded=911,
    processing="errors",
    processing_errors={"traits": "no leaves"},
    processing_warnings={"registration": ["camera moved?"]},
    products_dir="/data/st_P-1",
)
STATUS = msg.DaemonStatus(
    station_id="st",
    pid=42,
    state="capturing",
    updated_ns=5,
    updated_utc="now",
    current=JOB,
    queued=2,
    last=[RECORD],
    next=[SLOT],
    skipped=[msg.SkippedSlot(entry="noon", reason="missed (downtime)")],
    stats=msg.DaemonStats(captures=3, completed=2, failed=1),
    clock="simulated",
    simulated_time=True,
    devices_waiting={"stage": "no reply"},
    paused="disk full",
)
OUTCOME = msg.OutcomeInfo(
    capture_id="c",
    plant_id="P-1",
    family="pushbroom",
    outcome="partial",
    recorder={"queue_max": 12, "dropped": [1, 2]},
    depth_stage_position_mm=20.3,
)
RESULT = msg.CaptureResultInfo(
    mcap_path="/data/c.mcap",
    outcome=OUTCOME,
    product_files={"cloud": "/data/c/cloud.ply"},
    processing_outcome="completed",
)
PROGRESS = msg.ProgressEvent(
    plant_id="P-1", phase="scan", fraction=0.5, detail="455/911 lines", wall_ns=7
)

LEAF = msg.LeafInfo(leaf_id=1, area_cm2=3.5, inclination_deg=20.0, ndvi=0.7, pri=None)
CAPTURE = msg.CaptureSummary(
    capture_id="st_P-1_20261222T060000Z",
    plant_id="P-1",
    mcap="st_P-1_20261222T060000Z.mcap",
    started_ns=1,
    ended_ns=2_000_000_001,
    duration_s=2.0,
    outcome="completed",
    images=["st_P-1_20261222T060000Z/quicklook.png"],
    thumbnail="st_P-1_20261222T060000Z/quicklook.png",
    downloads=[("MCAP", "st_P-1_20261222T060000Z.mcap")],
    leaves=[LEAF],
    plant={"leaf_count": 1.0, "leaf_area_cm2": 3.5, "pri": None},
    metrics={"registration": {"views": 3, "joint": {"joint": True}}},
    wavelengths_nm=[550.0, 670.0],
)
EXAMPLES: list[msg.Message | msg.BaseModel] = [
    msg.StatusRequest(cmd="status"),
    msg.StopRequest(cmd="stop", reason="maintenance"),
    msg.CancelRequest(cmd="cancel"),
    msg.QueueRequest(cmd="queue"),
    msg.CaptureRequest(
        cmd="capture",
        plant_id="P-1",
        position="bench-2",
        process=False,
        stream=True,
        config_digest="abcd",
        config_path="/etc/st.yaml",
    ),
    msg.ErrorReply(error="daemon is stopping", code="waiting_for_devices"),
    msg.OkReply(),
    msg.StatusReply(status=STATUS),
    msg.CancelReply(cancelled=JOB),
    msg.CancelReply(cancelled=None),
    msg.QueueReply(current=JOB, pending=[JOB], next=[SLOT]),
    msg.CaptureReply(result=RESULT),
    msg.CaptureQueued(queued="P-1"),
    msg.ProgressLine(progress=("scan", 0.25, "228 lines")),
    JOB,
    SLOT,
    msg.SkippedSlot(**JOB.model_dump(), reason="busy", at_utc="now"),
    RECORD,
    msg.DaemonStats(captures=1),
    STATUS,
    PROGRESS,
    OUTCOME,
    RESULT,
    msg.ProcessingSummary(
        mcap_path="/d/c.mcap",
        products_dir="/d/c",
        files={"cloud": "/d/c/cloud.ply"},
        metrics={"plant": {"leaf_count": 4, "area_cm2": 12.5}, "partial": None},
        errors={"traits": "x"},
        warnings={"fusion": ["w"]},
        stages_run=["fusion"],
        seconds=3.5,
        inputs=msg.InputsInfo(truncated="at byte 1234", outcome="incomplete"),
        completeness={"partial": True, "unit": "lines", "planned": 911, "recorded": 600},
        partial=True,
    ),
    msg.InputsInfo(calibration_source="recorded"),
    msg.DiskInfo(free_gb=1.5, captures_fit=3),
    msg.DeviceHealth(
        ok=False, detail="no reply", values={"warnings": ["WR"]}, level="problem", summary="PROBLEM"
    ),
    msg.LampCard(on=None, state="unknown", source="the relay did not answer", wall_ns=1),
    msg.PageStatus(
        **dict(STATUS),
        progress=PROGRESS,
        disk=msg.DiskInfo(free_gb=2.0),
        lamps={"left": msg.LampCard(on=True, state="on", source="relay", wall_ns=2)},
        warnings=["w"],
    ),
    LEAF,
    CAPTURE,
    msg.CaptureList([CAPTURE, msg.CaptureSummary(capture_id="c0", plant_id="P-1", mcap="c0.mcap")]),
]


def test_every_model_has_an_example():
    assert {type(m) for m in EXAMPLES} == set(msg.MODELS)


@pytest.mark.parametrize("example", EXAMPLES, ids=lambda m: type(m).__name__)
def test_round_trip_through_json_and_its_schema(example):
    model = type(example)
    wire = json.loads(json.dumps(example.model_dump(mode="json")))
    assert model.model_validate(wire) == example
    schema = model.model_json_schema()
    Draft202012Validator.check_schema(schema)
    Draft202012Validator(schema).validate(wire)


def test_requests_parse_once_into_their_type():
    for req in EXAMPLES[:5]:
        assert isinstance(req, msg.Message)
        assert msg.parse_request(req.to_line()) == req
        assert msg.parse_request(req.to_wire()) == req


@pytest.mark.parametrize(
    "line, says",
    [
        (
            b'{"cmd": "dance"}',
            "cmd: unknown command 'dance' (one of status, capture, cancel, queue, stop)",
        ),
        (b'{"plant_id": "P-1"}', "cmd: missing"),
        (b'{"cmd": "capture", "plant_id": 7}', "plant_id: Input should be a valid string (got 7)"),
        (b'{"cmd": "capture", "plant_id": "P-1", "process": "maybe"}', "process:"),
        (b'{"cmd": "capture", "plant_id": "P-1", "process": "maybe"}', "(got 'maybe')"),
        (b'{"cmd": "capture"}', "plant_id: Field required"),
        (b'{"cmd": "capture", "plant_id": "bad plant"}', "' ' at offset 3"),
        (b'{"cmd": "stop", "reasn": "typo"}', "reasn: Extra inputs are not permitted (got 'typo')"),
        (b"[1, 2]", "a request is a JSON object with a 'cmd', got list"),
        (b'{"cmd": "status"', "not JSON"),
    ],
)
def test_a_bad_request_is_named(line, says):
    with pytest.raises(msg.BadRequest) as e:
        msg.parse_request(line)
    assert says in str(e.value)


def test_replies_are_read_as_their_command_s_model():
    assert isinstance(msg.parse_reply("queue", {"ok": False, "error": "x"}), msg.ErrorReply)
    assert msg.parse_reply("queue", msg.QueueReply(current=JOB).to_wire()).current == JOB
    with pytest.raises(ValueError, match="QueueReply.*pending"):
        msg.parse_reply("queue", {"ok": True, "pending": 3})


def test_the_outcome_and_result_models_follow_the_dataclasses():
    """A field added to CaptureOutcome, CaptureResult or Job shows up in the models (and schema)."""
    from plantfuse_station.acquisition.capture import CaptureResult
    from plantfuse_station.acquisition.outcome import CaptureOutcome
    from plantfuse_station.operation.daemon import Job

    assert {f.name for f in dataclasses.fields(CaptureOutcome)} == set(msg.OutcomeInfo.model_fields)
    result = CaptureResult(
        Path("/d/c.mcap"), CaptureOutcome("c", "p", "snapshot", outcome="completed")
    )
    assert set(result.to_dict()) == set(msg.CaptureResultInfo.model_fields)
    assert msg.CaptureResultInfo.model_validate(result.to_dict()).outcome.outcome == "completed"
    assert set(Job("p", "manual", 0, Path(".")).describe().model_fields_set) == set(
        msg.JobInfo.model_fields
    )


class _Serving:
    """A daemon's control socket served on its own loop (no devices: status, queue, cancel and
    the parsing of every request run as in a running daemon)."""

    def __init__(self, tmp_path: Path) -> None:
        from plantfuse_station.operation.daemon import Daemon

        self.cfg_path = CONFIGS / "daemon_pushbroom.yaml"
        self.sock = tmp_path / "d.sock"
        self.daemon = Daemon(
            load_station(self.cfg_path),
            out_dir=tmp_path / "out",
            socket=self.sock,
            status=tmp_path / "st.json",
        )
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, daemon=True)

    def __enter__(self) -> _Serving:
        self.thread.start()
        asyncio.run_coroutine_threadsafe(self.daemon._serve(), self.loop).result(10)
        self.daemon.state = "idle"
        return self

    def __exit__(self, *exc) -> None:
        async def close() -> None:
            assert self.daemon._server is not None
            self.daemon._server.close()
            await self.daemon._server.wait_closed()

        asyncio.run_coroutine_threadsafe(close(), self.loop).result(10)
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(10)
        self.loop.close()


async def _raw(sock: Path, line: bytes) -> dict:
    reader, writer = await asyncio.open_unix_connection(str(sock))
    writer.write(line)
    await writer.drain()
    reply = json.loads(await asyncio.wait_for(reader.readline(), 10))
    writer.close()
    return reply


def test_the_socket_answers_bad_requests_and_goes_on(tmp_path):
    with _Serving(tmp_path) as s:
        for line, says in [
            (b'{"cmd": "launch"}\n', "unknown command 'launch'"),
            (
                b'{"cmd": "capture", "plant_id": ["P-1"]}\n',
                "plant_id: Input should be a valid string",
            ),
            (b'{"cmd": "capture", "plant_id": "P-1", "process": "often"}\n', "process:"),
            (b"not json\n", "not JSON"),
            (b'"status"\n', "got str"),
        ]:
            reply = asyncio.run(_raw(s.sock, line))
            err = msg.ErrorReply.model_validate(reply)  # an error reply, nothing else
            assert err.code == "bad_request" and says in err.error, (line, err)
        from plantfuse_station.operation.daemon import REQUEST_LIMIT

        reply = asyncio.run(
            _raw(s.sock, b'{"cmd": "status", "pad": "' + b"x" * REQUEST_LIMIT + b'"}\n')
        )
        assert f"at most {REQUEST_LIMIT} bytes" in msg.ErrorReply.model_validate(reply).error
        # ... and the daemon still serves: its status validates against the model and its schema
        reply = asyncio.run(control.request(s.sock, msg.StatusRequest(cmd="status")))
        Draft202012Validator(msg.StatusReply.model_json_schema()).validate(reply)
        st = msg.StatusReply.model_validate(reply).status
        assert (
            st.station_id == s.daemon.cfg.station_id
            and st.state == "idle"
            and st.clock in ("wall", "simulated")
        )
        assert st.config_digest == control.config_digest(s.daemon.cfg)
        assert s.daemon.stats.captures == 0
        # a capture request of another configuration is refused with its code, no capture queued
        refusal = asyncio.run(
            control.ask(
                s.sock, msg.CaptureRequest(cmd="capture", plant_id="P-1", config_digest="0" * 16)
            )
        )
        assert isinstance(refusal, msg.ErrorReply) and refusal.code == "config_mismatch"
        assert s.daemon._jobs is None or s.daemon._jobs.empty()


def test_the_cli_reads_the_daemon_s_replies(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(tmp_path / "run"))
    from plantfuse_station.cli import main

    with _Serving(tmp_path) as s:
        args = ["--config", str(s.cfg_path), "--socket", str(s.sock)]
        assert main(["queue", *args]) == 0
        out = capsys.readouterr().out
        assert f"station {s.daemon.cfg.station_id}: idle" in out and "pending requests: 0" in out
        assert main(["cancel", *args]) == 0
        assert "no capture running, nothing cancelled" in capsys.readouterr().out
        assert main(["queue", "--json", *args]) == 0
        assert msg.QueueReply.model_validate_json(capsys.readouterr().out).current is None
        assert main(["status", "--json", *args]) == 0
        doc = json.loads(capsys.readouterr().out)
        assert doc.pop("live") is True
        assert msg.DaemonStatus.model_validate(doc).state == "idle"
        assert main(["status", *args]) == 0
        assert f"station {s.daemon.cfg.station_id}: idle" in capsys.readouterr().out


def test_the_status_file_is_the_status_model(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(tmp_path / "run"))  # the runtime copy goes there

    async def write() -> None:
        s.daemon._write_status()

    with _Serving(tmp_path) as s:
        asyncio.run_coroutine_threadsafe(write(), s.loop).result(10)
    doc = json.loads((tmp_path / "st.json").read_text())
    Draft202012Validator(msg.DaemonStatus.model_json_schema()).validate(doc)
    assert msg.DaemonStatus.model_validate(doc).station_id == s.daemon.cfg.station_id


def _get_json(url: str):
    with urllib.request.urlopen(url, timeout=10) as r:
        return r.status, json.loads(r.read())


def test_the_page_serves_every_schema_and_a_valid_status(tmp_path):
    from plantfuse_station.monitor_config import WebConfig
    from plantfuse_station.monitor.web import WebServer
    from plantfuse_station.recordings import messages as mcap_messages
    from plantfuse_station.recordings.schemas import JSON_MODELS, json_schema_for

    web = WebServer(WebConfig(port=0), out_dir=tmp_path)
    web.start_thread()
    try:
        web.on_status(STATUS.to_wire())
        web.on_progress("P-1", "scan", 0.5, "half")
        code, doc = _get_json(f"http://127.0.0.1:{web.port}/api/schema")
        assert code == 200
        names = {m.__name__ for m in (*msg.MODELS, *mcap_messages.MODELS)} | {"ControlRequest"}
        assert set(doc) == names
        for name, schema in doc.items():
            Draft202012Validator.check_schema(schema)
        # the request union: every command, discriminated on cmd
        assert set(doc["ControlRequest"]["discriminator"]["mapping"]) == set(msg.COMMANDS)
        # the capture file's JSON channels carry the very schemas the page serves
        for topic, model in JSON_MODELS.items():
            assert json.loads(json_schema_for(topic)[1]) == doc[model.__name__], topic
        code, st = _get_json(f"http://127.0.0.1:{web.port}/api/status")
        assert code == 200
        Draft202012Validator(doc["PageStatus"]).validate(st)
        page = msg.PageStatus.model_validate(st)
        assert page.progress is not None and page.progress.phase == "scan" and page.current == JOB
        assert (
            "capture st_P-1_20261222T060000Z: completed" not in page.warnings
        )  # a completed capture warns not
        assert any("noon" in w for w in page.warnings)
    finally:
        web.stop_thread()


def test_a_worker_s_summary_and_products_json_are_processing_summaries(tmp_path):
    """What a processing worker hands back (here for a capture file that cannot be read) and the
    products.json it writes are ProcessingSummary documents; the daemon reads them as such."""
    from plantfuse_station.recordings.processing_queue import ProcessingResult, process_capture

    (tmp_path / "c.mcap").write_bytes(b"not an mcap")
    summary = process_capture(str(tmp_path / "c.mcap"), str(tmp_path / "c"), [], None)
    typed = msg.ProcessingSummary.model_validate(summary)
    assert "load" in typed.errors and typed.products_dir == str(tmp_path / "c")
    manifest = msg.ProcessingSummary.model_validate_json(
        (tmp_path / "c" / "products.json").read_text()
    )
    assert manifest.errors == typed.errors and manifest.products_dir == "."
    result = ProcessingResult.from_summary(summary)
    assert not result.ok and result.products_dir == tmp_path / "c"
    with pytest.raises(ValueError, match="errors"):
        ProcessingResult.from_summary({**summary, "errors": ["not", "a", "table"]})


def _post_json(url: str, body: object, headers: dict[str, str]) -> tuple[int, dict]:
    req = urllib.request.Request(
        url,
        data=json.dumps(body).encode(),
        method="POST",
        headers={"Content-Type": "application/json", **headers},
    )
    try:
        with urllib.request.urlopen(req, timeout=10) as r:
            return r.status, json.loads(r.read())
    except urllib.error.HTTPError as e:
        return e.code, json.loads(e.read())


def test_the_page_s_control_requests_are_the_socket_s_models(tmp_path, monkeypatch):
    """A capture the page asks for is a CaptureRequest (a bad one a 400 naming the field); a
    cancel goes to the daemon as a CancelRequest."""
    from plantfuse_station.monitor_config import WebConfig
    from plantfuse_station.monitor.web import WebServer

    monkeypatch.setenv("XDG_RUNTIME_DIR", str(tmp_path / "run"))
    control_token = "control-token-0123456789"
    with _Serving(tmp_path) as s:
        web = WebServer(WebConfig(port=0, control_token=control_token), out_dir=tmp_path / "out")
        web._daemon, web._daemon_loop = s.daemon, s.loop
        web.start_thread()
        try:
            url = f"http://127.0.0.1:{web.port}/api/control"
            auth = {"X-Control-Token": control_token}
            for body, says in [
                (
                    {"plant_id": "P-1", "process": "often"},
                    "process: Input should be a valid boolean",
                ),
                ({"plant_id": "P-1", "bogus": 1}, "bogus: Extra inputs are not permitted"),
                ({"plant_id": "bad plant"}, "' ' at offset 3"),
                (["P-1"], "got list"),
            ]:
                code, reply = _post_json(f"{url}/capture", body, auth)
                assert code == 400 and says in msg.ErrorReply.model_validate(reply).error, (
                    body,
                    reply,
                )
            code, reply = _post_json(f"{url}/cancel", {}, auth)
            assert code == 202 and msg.OkReply.model_validate(reply).ok
            assert s.daemon.stats.captures == 0 and s.daemon.current is None
        finally:
            web.stop_thread()
