"""The Foxglove live stream: a WebSocket client speaking Foxglove's protocol
(foxglove.sdk.v1, the SDK's successor of foxglove.websocket.v1) subscribes during a real capture and receives line, pose, lamp and
event messages; a client that never reads does not slow the capture down."""

from __future__ import annotations

import json
import struct
import threading
import time
from pathlib import Path

from monitor_helpers import DaemonThread
from plantfuse_station.config import load_station
from plantfuse_station.monitor_config import FoxgloveConfig
from plantfuse_station.monitor.foxglove_bridge import FoxgloveBridge

CONFIGS = Path(__file__).parent / "configs"


class FoxgloveClient(threading.Thread):
    """Subscribes to every advertised channel; counts binary messages per topic."""

    def __init__(self, port: int, read_delay_s: float = 0.0) -> None:
        super().__init__(daemon=True)
        self.port, self.read_delay_s = port, read_delay_s
        self.channels: dict[int, dict] = {}
        self.subs: dict[int, str] = {}
        self.messages: dict[str, list[bytes]] = {}
        self.stop = threading.Event()
        self.ready = threading.Event()
        self.error: BaseException | None = None

    def run(self) -> None:
        from websockets.sync.client import connect

        try:
            with connect(
                f"ws://127.0.0.1:{self.port}",
                subprotocols=["foxglove.sdk.v1"],
                max_size=64 << 20,
                open_timeout=10,
            ) as ws:
                self.ready.set()
                next_sub = 1
                while not self.stop.is_set():
                    try:
                        m = ws.recv(timeout=0.2)
                    except TimeoutError:
                        continue
                    if isinstance(m, str):
                        d = json.loads(m)
                        if d.get("op") == "advertise":
                            subs = []
                            for ch in d["channels"]:
                                self.channels[ch["id"]] = ch
                                self.subs[next_sub] = ch["topic"]
                                subs.append({"id": next_sub, "channelId": ch["id"]})
                                next_sub += 1
                            ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                    else:
                        assert m[0] == 1  # message data
                        sub_id, _log_time = struct.unpack_from("<IQ", m, 1)
                        self.messages.setdefault(self.subs[sub_id], []).append(m[13:])
                    if self.read_delay_s:
                        time.sleep(self.read_delay_s)
        except BaseException as e:  # noqa: BLE001
            self.error = e
            self.ready.set()


def test_a_websocket_client_receives_line_pose_and_lamp_messages_during_a_capture(tmp_path):
    cfg = load_station(CONFIGS / "daemon_pushbroom.yaml")
    bridge = FoxgloveBridge(FoxgloveConfig(port=0, line_rate_hz=20, pose_rate_hz=20))
    with DaemonThread(cfg, tmp_path, [bridge], virtual=False) as d:
        fast = FoxgloveClient(bridge.port)
        stalled = FoxgloveClient(bridge.port, read_delay_s=5.0)  # reads one message every 5 s
        fast.start()
        stalled.start()
        assert fast.ready.wait(10) and stalled.ready.wait(10)
        assert fast.error is None, fast.error
        time.sleep(0.5)  # advertise + subscribe
        r = d.capture("plant-fox")
        time.sleep(0.5)
        fast.stop.set()
        stalled.stop.set()
        fast.join(10)
    o = r["result"]["outcome"]
    assert o["outcome"] == "completed" and o["lines_lost"] == 0
    got = fast.messages
    assert len(got.get("/live/line", [])) >= 5, {k: len(v) for k, v in got.items()}
    assert len(got.get("/live/stage", [])) >= 5
    assert len(got.get("/live/waterfall", [])) >= 1
    assert len(got.get("/live/depth", [])) >= 1
    lamps = [json.loads(b) for b in got.get("/live/lights", [])]
    assert {(m["name"], m["on"]) for m in lamps} >= {
        ("lamp_w", True),
        ("lamp_w", False),
        ("lamp_e", True),
    }
    events = [json.loads(b)["event"] for b in got.get("/live/events", [])]
    assert "started" in events and "scan_done" in events and "outcome" in events
    topics = {ch["topic"]: ch for ch in fast.channels.values()}
    assert topics["/live/line"]["schemaName"] == "foxglove.RawImage"
    assert topics["/live/stage"]["schemaName"] == "foxglove.PoseInFrame"
    # decoded with Foxglove's own protobuf schemas: the line image is decimated as configured,
    # (64 px / 2) x (8 bands / 2) mono16, and the pose is the platform's in metres
    from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
    from foxglove_schemas_protobuf.RawImage_pb2 import RawImage

    img = RawImage.FromString(got["/live/line"][-1])
    assert (img.width, img.height, img.encoding, len(img.data)) == (4, 32, "mono16", 4 * 32 * 2)
    ys = [-PoseInFrame.FromString(b).pose.position.y * 1000 for b in got["/live/stage"]]
    assert min(ys) < 101 and max(ys) > 119  # the scan ran 100 -> 120 mm (and the run-up before)
    wf = RawImage.FromString(got["/live/waterfall"][-1])
    assert wf.width == 32 and 1 <= wf.height <= 200
    assert bridge.counts["line"] >= len(got["/live/line"])
