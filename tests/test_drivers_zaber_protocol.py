"""Zaber ASCII protocol: formatting, parsing, checksums and error replies (pure, table-driven)."""

from __future__ import annotations

import pytest

from drivers.errors import ProtocolError
from drivers.zaber import protocol as zp


def with_cc(body: bytes, kind: bytes = b"@", eol: bytes = b"\r\n") -> bytes:
    return kind + body + b":%02X" % zp.lrc(body) + eol


# ------------------------------------------------------------------------------ checksum
def test_lrc_worked_example():
    # "01 tools echo": byte sum 1137 = 0x471 -> low byte 0x71 -> two's complement 0x8F
    assert sum(b"01 tools echo") == 1137
    assert zp.lrc(b"01 tools echo") == 0x8F


@pytest.mark.parametrize("payload", [b"", b"1 1 get pos", b"01 1 OK IDLE -- 0", b"\xff" * 7])
def test_lrc_makes_the_sum_vanish(payload):
    assert (sum(payload) + zp.lrc(payload)) & 0xFF == 0


# ------------------------------------------------------------------------------ commands
@pytest.mark.parametrize(
    "cmd, checksum, wire",
    [
        (zp.home(1, 1), False, b"/1 1 home\n"),
        (zp.status(1, 1), False, b"/1 1\n"),
        (zp.status(2, 0, message_id=5), False, b"/2 0 5\n"),
        (zp.get(1, 1, "pos", message_id=7), False, b"/1 1 7 get pos\n"),
        (zp.move_abs(1, 1, 20000), False, b"/1 1 move abs 20000\n"),
        (zp.move_abs(1, 1, 20000, 15360, 205), False, b"/1 1 move abs 20000 15360 205\n"),
        (zp.move_rel(1, 2, -500), False, b"/1 2 move rel -500\n"),
        (zp.move_vel(1, 1, -153600), False, b"/1 1 move vel -153600\n"),
        (zp.stop(3, 1), False, b"/3 1 stop\n"),
        (zp.estop(1, 1), False, b"/1 1 estop\n"),
        (zp.set_(1, 1, "maxspeed", 153600), False, b"/1 1 set maxspeed 153600\n"),
        (zp.set_(1, 1, "accel", 205), False, b"/1 1 set accel 205\n"),
        (zp.warnings(1, 1), False, b"/1 1 warnings\n"),
        (zp.warnings(1, 1, clear=True), False, b"/1 1 warnings clear\n"),
        (zp.get(1, 1, "pos", message_id=7), True, with_cc(b"1 1 7 get pos", b"/", b"\n")),
    ],
)
def test_command_encoding(cmd, checksum, wire):
    assert cmd.encode(checksum) == wire


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"device": 100, "axis": 1, "text": "home"}, "device address 100"),
        ({"device": 1, "axis": 10, "text": "home"}, "axis 10"),
        ({"device": 1, "axis": 1, "text": "home", "message_id": 100}, "message id 100"),
        ({"device": 1, "axis": 1, "text": "get pos:12"}, "reserved character"),
        ({"device": 1, "axis": 1, "text": "home\nstop"}, "reserved character"),
    ],
)
def test_command_rejects_bad_fields(kwargs, match):
    with pytest.raises(ValueError, match=match):
        zp.Command(**kwargs)


def test_move_needs_a_speed_for_an_accel():
    with pytest.raises(ValueError, match="needs a per-move speed"):
        zp.move_abs(1, 1, 100, None, 205)
    with pytest.raises(ValueError, match="must be positive"):
        zp.move_abs(1, 1, 100, 0)


@pytest.mark.parametrize(
    "cmd",
    [
        zp.home(1, 1),
        zp.get(1, 1, "pos", message_id=42),
        zp.status(0, 0),
        zp.move_abs(12, 3, -1, 100, 7, message_id=99),
    ],
)
@pytest.mark.parametrize("checksum", [False, True])
def test_parse_command_round_trip(cmd, checksum):
    parsed, ok = zp.parse_command(cmd.encode(checksum))
    assert parsed == cmd
    assert ok is (True if checksum else None)


def test_parse_command_bad_checksum():
    wire = zp.home(1, 1).encode(True)
    bad = wire[:-3] + (b"00" if wire[-3:-1] != b"00" else b"01") + b"\n"
    with pytest.raises(ProtocolError, match="bad checksum") as e:
        zp.parse_command(bad)
    assert e.value.raw == bad


# ------------------------------------------------------------------------------ replies
@pytest.mark.parametrize(
    "wire, fields",
    [
        (
            b"@01 0 OK IDLE -- 0\r\n",
            dict(
                device=1,
                axis=0,
                message_id=None,
                flag=zp.Flag.OK,
                status=zp.Status.IDLE,
                warning="--",
                data="0",
                checksum_ok=None,
            ),
        ),
        (
            b"@02 1 17 OK BUSY -- 123456\r\n",
            dict(device=2, axis=1, message_id=17, status=zp.Status.BUSY, data="123456"),
        ),
        (b"@01 1 RJ IDLE -- BADDATA\r\n", dict(flag=zp.Flag.RJ, data="BADDATA")),
        (
            b"@01 1 03 RJ BUSY WR BADCOMMAND",
            dict(message_id=3, flag=zp.Flag.RJ, warning="WR", data="BADCOMMAND"),
        ),
        (b"@01 1 OK IDLE FS 0\r\n", dict(warning="FS")),
        (b"@01 1 OK IDLE NI 02 NI WR\r\n", dict(warning="NI", data="02 NI WR")),
        (with_cc(b"01 1 05 OK IDLE -- -42"), dict(message_id=5, data="-42", checksum_ok=True)),
    ],
)
def test_parse_reply(wire, fields):
    r = zp.parse_message(wire)
    assert isinstance(r, zp.Reply)
    for k, v in fields.items():
        assert getattr(r, k) == v, k
    assert r.raw == wire


def test_reply_helpers():
    ok = zp.parse_message(b"@01 1 OK BUSY FS 250")
    assert ok.ok and ok.busy and ok.rejection is None and ok.fault == "FS" and ok.int_value() == 250
    rj = zp.parse_message(b"@01 1 RJ IDLE WR BADDATA")
    assert not rj.ok and rj.rejection == "BADDATA" and rj.fault is None
    assert "out of range" in rj.rejection_text()
    assert (
        zp.parse_message(b"@01 1 RJ IDLE -- NEWREASON").rejection_text()
        == "NEWREASON (unknown reason)"
    )
    with pytest.raises(ProtocolError, match="expected an integer"):
        zp.parse_message(b"@01 1 OK IDLE -- 7.38").int_value()
    assert zp.parse_message(b"@01 1 OK IDLE -- 7.38").float_value() == 7.38


def test_parse_info_and_alert():
    info = zp.parse_message(b"#01 0 COMMAND USAGE:\r\n")
    assert isinstance(info, zp.Info) and info.text == "COMMAND USAGE:" and info.message_id is None
    info = zp.parse_message(b"#01 1 09 note here")
    assert info.message_id == 9 and info.text == "note here"
    alert = zp.parse_message(b"!01 1 IDLE --\r\n")
    assert isinstance(alert, zp.Alert) and alert.status is zp.Status.IDLE and alert.warning == "--"
    alert = zp.parse_message(with_cc(b"02 1 BUSY FS", b"!"))
    assert alert.device == 2 and alert.warning == "FS"


@pytest.mark.parametrize(
    "wire, match",
    [
        (b"", "empty line"),
        (b"\r\n", "empty line"),
        (b"\x00\xff\x13garbage", "unknown message type"),
        (b"hello world\r\n", "unknown message type"),
        (b"@01 1 OK IDLE -- 0:00\r\n", "bad checksum"),
        (b"@01", "too few fields"),
        (b"@1 1 OK IDLE -- 0", "not two digits"),
        (b"@xx 1 OK IDLE -- 0", "is not a number"),
        (b"@00 1 OK IDLE -- 0", "device address 0 outside"),
        (b"@01 12 OK IDLE -- 0", "axis 12 outside"),
        (b"@01 1 OK IDLE --", "needs flag, status, warning and data"),
        (b"@01 1 KO IDLE -- 0", "neither OK nor RJ"),
        (b"@01 1 OK IDLING -- 0", "neither BUSY nor IDLE"),
        (b"@01 1 OK IDLE XX 0", "not a two-letter flag"),
        (b"@01 1 OK IDLE - 0", "not a two-letter flag"),
        (b"@01 1 100 OK IDLE -- 0", "message id 100 outside"),
        (b"@01 1 OK IDLE -- \xe9t\xe9", "non-ASCII byte at offset 17"),
        (b"@01 1 OK IDLE -- a\x07b", "control character at offset 18"),
        (b"!01 1 IDLE", "alert needs status and warning"),
    ],
)
def test_parse_errors_carry_the_raw_bytes(wire, match):
    with pytest.raises(ProtocolError, match=match) as e:
        zp.parse_message(wire, source="stage")
    assert e.value.raw == wire
    assert e.value.device == "stage"


def test_require_checksum():
    with pytest.raises(ProtocolError, match="no checksum"):
        zp.parse_message(b"@01 1 OK IDLE -- 0", require_checksum=True)
    assert zp.parse_message(with_cc(b"01 1 OK IDLE -- 0"), require_checksum=True).checksum_ok


@pytest.mark.parametrize(
    "cmd, wire, match",
    [
        (zp.get(1, 1, "pos", 4), b"@02 1 04 OK IDLE -- 0", "from device 2, expected 1"),
        (zp.get(1, 1, "pos", 4), b"@01 2 04 OK IDLE -- 0", "for axis 2, expected 1"),
        (zp.get(1, 1, "pos", 4), b"@01 1 05 OK IDLE -- 0", "message id 5, expected 4"),
        (zp.get(1, 1, "pos", 4), b"@01 1 OK IDLE -- 0", "message id None, expected 4"),
    ],
)
def test_check_reply_mismatch(cmd, wire, match):
    with pytest.raises(ProtocolError, match=match):
        zp.check_reply(zp.parse_message(wire), cmd)


def test_check_reply_accepts_match_and_broadcast():
    assert (
        zp.check_reply(zp.parse_message(b"@01 1 04 OK IDLE -- 0"), zp.get(1, 1, "pos", 4)).data
        == "0"
    )
    assert zp.check_reply(zp.parse_message(b"@03 0 OK IDLE -- 0"), zp.status(0, 0)).device == 3


@pytest.mark.parametrize(
    "data, flags", [("00", []), ("01 WR", ["WR"]), ("03 FS NI WR", ["FS", "NI", "WR"])]
)
def test_parse_warnings(data, flags):
    assert zp.parse_warnings(zp.parse_message(b"@01 1 OK IDLE -- " + data.encode())) == flags


@pytest.mark.parametrize(
    "data, match",
    [
        ("WR", "does not start with a count"),
        ("02 WR", "says 2 flag"),
        ("01 ZZ", "not a two-letter flag"),
    ],
)
def test_parse_warnings_errors(data, match):
    with pytest.raises(ProtocolError, match=match):
        zp.parse_warnings(zp.parse_message(b"@01 1 OK IDLE -- " + data.encode()))


def test_flag_tables():
    assert zp.flag_severity("FS") == "fault" and zp.flag_severity("WR") == "warning"
    assert zp.flag_severity("NI") == "notice" and zp.flag_severity("--") == "none"
    assert zp.describe_flag("FQ") == "FQ (encoder error)"


def test_format_reply_round_trip():
    wire = zp.format_reply(1, 1, 12, "RJ", "BUSY", "WR", "BADDATA", checksum=True)
    r = zp.parse_message(wire)
    assert (r.device, r.axis, r.message_id, r.flag, r.status, r.warning, r.data, r.checksum_ok) == (
        1,
        1,
        12,
        zp.Flag.RJ,
        zp.Status.BUSY,
        "WR",
        "BADDATA",
        True,
    )
    assert zp.parse_message(zp.format_alert(1, 1, "IDLE", "--")).status is zp.Status.IDLE
    assert zp.parse_message(zp.format_info(1, 0, None, "hello")).text == "hello"


def test_unit_conversions():
    # Zaber's defaults: maxspeed 153600 = 93750 microsteps/s; accel 205 ~ 1.25e6 microsteps/s^2
    assert zp.data_to_speed(153600) == pytest.approx(93750.0)
    assert zp.speed_to_data(93750.0) == 153600
    assert zp.data_to_accel(205) == pytest.approx(205 * 10000 / 1.6384)
    assert zp.accel_to_data(zp.data_to_accel(205)) == 205
    assert zp.accel_to_data(1e-9) == 1  # 0 would mean "no acceleration limit"
