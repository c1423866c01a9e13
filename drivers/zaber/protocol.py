"""Zaber ASCII protocol: formatting commands and parsing replies, pure functions, no I/O.

The protocol (Zaber Technologies, "ASCII Protocol Manual", firmware 6.06+ and firmware 7) is
line-oriented text:

* command  ``/[device] [axis] [id] command [args][:CC]\\n`` -- device 0 = all, 1-99; axis 0 =
  the whole device, 1-9; the message id (0-99) needs device and axis to be given;
* reply    ``@dd a [id] FLAG STATUS WARN DATA[:CC]\\r\\n`` -- FLAG ``OK``/``RJ``, STATUS
  ``BUSY``/``IDLE``, WARN the highest-priority warning flag (``--`` for none), DATA the return
  value or, for ``RJ``, the rejection reason (``BADCOMMAND``, ``BADDATA``, ...);
* info     ``#dd a [id] text`` -- extra lines after some replies;
* alert    ``!dd a STATUS WARN`` -- unsolicited (``comm.alert 1``), e.g. when a move finishes.

``CC`` is an optional LRC checksum: the sum of the bytes after the type character up to the
colon, modulo 256, two's-complemented, as two upper-case hex digits (so payload + CC sums to 0
mod 256).

Units on the wire (A- and X-series, firmware 6/7): positions in microsteps; speed data =
microsteps/s x 1.6384; acceleration data = microsteps/s^2 x 1.6384 / 10000 (Zaber "Set
Target Speed" and "Set Acceleration", A-Series Motorized Devices). Conversions live in
:func:`speed_to_data` and friends so the driver and the simulated controller share them.

Every parse failure raises :class:`drivers.errors.ProtocolError` carrying the raw bytes.
"""

from __future__ import annotations

import enum
import re
from dataclasses import dataclass
from typing import Union

from drivers.errors import ProtocolError

SPEED_DATA_PER_USTEP_S = 1.6384
ACCEL_DATA_PER_USTEP_S2 = 1.6384 / 10000.0
MAX_MESSAGE_ID = 99


# ------------------------------------------------------------------------------ checksum
def lrc(payload: bytes) -> int:
    """Zaber's longitudinal redundancy check of ``payload`` (the bytes between the type
    character and the colon)."""
    return (-sum(payload)) & 0xFF


def _split_checksum(body: bytes) -> tuple[bytes, int | None]:
    """``body`` without a trailing ``:CC`` and the checksum value (None if absent)."""
    if len(body) >= 3 and body[-3:-2] == b":":
        cc = body[-2:]
        if re.fullmatch(rb"[0-9A-Fa-f]{2}", cc):
            return body[:-3], int(cc, 16)
    return body, None


# ------------------------------------------------------------------------------ flags
class Flag(str, enum.Enum):
    OK = "OK"
    RJ = "RJ"


class Status(str, enum.Enum):
    BUSY = "BUSY"
    IDLE = "IDLE"


#: Warning flags (ASCII manual, "Warning Flags"): F* faults, W* warnings, N* notices.
WARNING_FLAGS: dict[str, str] = {
    "FF": "critical system error",
    "FD": "driver disabled",
    "FQ": "encoder error",
    "FS": "stalled and stopped",
    "FT": "excessive twist",
    "FB": "stream bounds error",
    "FP": "interpolated path deviation",
    "FE": "limit error",
    "FM": "peripheral inactive",
    "FO": "over-drive limit exceeded",
    "WH": "device not homed",
    "WL": "unexpected limit trigger",
    "WP": "invalid calibration type",
    "WV": "voltage out of range",
    "WT": "controller temperature high",
    "WM": "displaced when stationary",
    "WR": "no reference position",
    "NC": "manual control",
    "NI": "command interrupted",
    "ND": "stream discontinuity",
    "NU": "setting update pending",
    "NJ": "joystick calibrating",
}

#: Rejection reasons carried in the data field of an ``RJ`` reply.
REJECTION_REASONS: dict[str, str] = {
    "AGAIN": "command interrupted during processing; send it again",
    "BADAXIS": "the command needs an axis number",
    "BADCOMMAND": "command or setting not recognised",
    "BADDATA": "data out of range or malformed",
    "BADMESSAGEID": "message id malformed or out of range",
    "BADSPLIT": "multi-line command split incorrectly",
    "DEVICEONLY": "the command applies to the whole device, not an axis",
    "DRIVERDISABLED": "the motor driver is disabled",
    "FULL": "command buffer full",
    "LOCKSTEP": "the axis is in a lockstep group",
    "NOACCESS": "insufficient access level",
    "PARKED": "the axis is parked",
    "REMOTE": "the command needs the device to be addressed directly",
    "STATUSBUSY": "the device is busy",
    "SYSTEMERROR": "the device has a system error",
}

_FLAG_RE = re.compile(r"^(?:--|[FWN][A-Z])$")


def flag_severity(flag: str) -> str:
    """``fault``, ``warning``, ``notice`` or ``none`` for a two-letter warning flag."""
    return (
        {"F": "fault", "W": "warning", "N": "notice"}.get(flag[:1], "none")
        if flag != "--"
        else "none"
    )


def describe_flag(flag: str) -> str:
    return f"{flag} ({WARNING_FLAGS.get(flag, 'unknown flag')})"


# ------------------------------------------------------------------------------ messages
@dataclass(frozen=True)
class Command:
    """One command to one device/axis. ``text`` is the command word(s) and arguments, e.g.
    ``"move abs 20000"``; the empty text is the status query."""

    device: int
    axis: int
    text: str
    message_id: int | None = None

    def __post_init__(self) -> None:
        if not 0 <= self.device <= 99:
            raise ValueError(f"device address {self.device} outside 0..99")
        if not 0 <= self.axis <= 9:
            raise ValueError(f"axis {self.axis} outside 0..9")
        if self.message_id is not None and not 0 <= self.message_id <= MAX_MESSAGE_ID:
            raise ValueError(f"message id {self.message_id} outside 0..{MAX_MESSAGE_ID}")
        if any(c in self.text for c in "\r\n:/"):
            raise ValueError(f"command text {self.text!r} contains a reserved character")

    def encode(self, checksum: bool = True) -> bytes:
        parts = [str(self.device), str(self.axis)]
        if self.message_id is not None:
            parts.append(str(self.message_id))
        if self.text:
            parts.append(self.text)
        body = " ".join(parts).encode("ascii")
        if checksum:
            body += b":%02X" % lrc(body)
        return b"/" + body + b"\n"

    @property
    def verb(self) -> str:
        return self.text.split(" ", 1)[0] if self.text else ""

    @property
    def args(self) -> list[str]:
        return self.text.split()[1:]


@dataclass(frozen=True)
class Reply:
    device: int
    axis: int
    message_id: int | None
    flag: Flag
    status: Status
    warning: str  # "--" for none
    data: str
    raw: bytes = b""
    checksum_ok: bool | None = None  # None: the reply carried no checksum

    @property
    def ok(self) -> bool:
        return self.flag is Flag.OK

    @property
    def busy(self) -> bool:
        return self.status is Status.BUSY

    @property
    def rejection(self) -> str | None:
        """The rejection reason of an ``RJ`` reply (None for ``OK``)."""
        return None if self.ok else self.data

    def rejection_text(self) -> str:
        reason = self.data
        return f"{reason} ({REJECTION_REASONS.get(reason, 'unknown reason')})"

    @property
    def fault(self) -> str | None:
        """The warning flag if it is a fault (F*), else None."""
        return self.warning if flag_severity(self.warning) == "fault" else None

    def int_value(self, source: str = "zaber") -> int:
        try:
            return int(self.data)
        except ValueError:
            raise ProtocolError(
                source, f"expected an integer in the data field, got {self.data!r}", self.raw
            ) from None

    def float_value(self, source: str = "zaber") -> float:
        try:
            return float(self.data)
        except ValueError:
            raise ProtocolError(
                source, f"expected a number in the data field, got {self.data!r}", self.raw
            ) from None


@dataclass(frozen=True)
class Info:
    device: int
    axis: int
    message_id: int | None
    text: str
    raw: bytes = b""


@dataclass(frozen=True)
class Alert:
    device: int
    axis: int
    status: Status
    warning: str
    raw: bytes = b""


Message = Union[Reply, Info, Alert]


# ------------------------------------------------------------------------------ parsing
def _decode(body: bytes, raw: bytes, source: str) -> str:
    """``body`` (the line after its type character) as text; offsets count from the line start."""
    try:
        text = body.decode("ascii")
    except UnicodeDecodeError as e:
        raise ProtocolError(source, f"non-ASCII byte at offset {e.start + 1}", raw) from None
    if any(not (32 <= ord(c) < 127) for c in text):
        off = next(i for i, c in enumerate(text) if not 32 <= ord(c) < 127)
        raise ProtocolError(source, f"control character at offset {off + 1}", raw)
    return text


def _check_sum(body: bytes, raw: bytes, source: str) -> tuple[bytes, bool | None]:
    payload, cc = _split_checksum(body)
    if cc is None:
        return payload, None
    if (sum(payload) + cc) & 0xFF:
        raise ProtocolError(source, f"bad checksum {cc:02X} (expected {lrc(payload):02X})", raw)
    return payload, True


def _int_field(tok: str, what: str, lo: int, hi: int, raw: bytes, source: str) -> int:
    if not tok.isdigit():
        raise ProtocolError(source, f"{what} {tok!r} is not a number", raw)
    v = int(tok)
    if not lo <= v <= hi:
        raise ProtocolError(source, f"{what} {v} outside {lo}..{hi}", raw)
    return v


def parse_message(line: bytes, source: str = "zaber", require_checksum: bool = False) -> Message:
    """Parse one line from a device (without or with its ``\\r\\n``)."""
    raw = line
    line = line.rstrip(b"\r\n")
    if not line:
        raise ProtocolError(source, "empty line", raw)
    kind = line[:1]
    if kind not in (b"@", b"#", b"!"):
        raise ProtocolError(source, f"unknown message type {kind!r} (expected @, # or !)", raw)
    body, ok = _check_sum(line[1:], raw, source)
    if require_checksum and ok is None:
        raise ProtocolError(source, "reply carries no checksum", raw)
    text = _decode(body, raw, source)
    tok = text.split(" ")
    if len(tok) < 2:
        raise ProtocolError(source, "too few fields", raw)
    if len(tok[0]) != 2:
        raise ProtocolError(source, f"device address {tok[0]!r} is not two digits", raw)
    device = _int_field(tok[0], "device address", 1, 99, raw, source)
    axis = _int_field(tok[1], "axis", 0, 9, raw, source)
    rest = tok[2:]
    if kind == b"!":
        if len(rest) < 2:
            raise ProtocolError(source, "alert needs status and warning fields", raw)
        status = _status(rest[0], raw, source)
        warn = _warning(rest[1], raw, source)
        return Alert(device, axis, status, warn, raw)
    msg_id = None
    if rest and rest[0].isdigit():
        msg_id = _int_field(rest[0], "message id", 0, MAX_MESSAGE_ID, raw, source)
        rest = rest[1:]
    if kind == b"#":
        return Info(device, axis, msg_id, " ".join(rest), raw)
    if len(rest) < 4:
        raise ProtocolError(
            source, f"reply needs flag, status, warning and data; got {len(rest)} field(s)", raw
        )
    try:
        flag = Flag(rest[0])
    except ValueError:
        raise ProtocolError(source, f"reply flag {rest[0]!r} is neither OK nor RJ", raw) from None
    status = _status(rest[1], raw, source)
    warn = _warning(rest[2], raw, source)
    data = " ".join(rest[3:])
    return Reply(device, axis, msg_id, flag, status, warn, data, raw, ok)


def _status(tok: str, raw: bytes, source: str) -> Status:
    try:
        return Status(tok)
    except ValueError:
        raise ProtocolError(source, f"status {tok!r} is neither BUSY nor IDLE", raw) from None


def _warning(tok: str, raw: bytes, source: str) -> str:
    if not _FLAG_RE.match(tok):
        raise ProtocolError(source, f"warning field {tok!r} is not a two-letter flag or --", raw)
    return tok


def check_reply(reply: Reply, command: Command, source: str = "zaber") -> Reply:
    """Check that ``reply`` answers ``command`` (same device, axis and message id)."""
    if command.device != 0 and reply.device != command.device:
        raise ProtocolError(
            source, f"reply from device {reply.device}, expected {command.device}", reply.raw
        )
    if command.axis != 0 and reply.axis not in (command.axis, 0):
        raise ProtocolError(
            source, f"reply for axis {reply.axis}, expected {command.axis}", reply.raw
        )
    if reply.message_id != command.message_id:
        raise ProtocolError(
            source,
            f"reply has message id {reply.message_id}, expected {command.message_id}",
            reply.raw,
        )
    return reply


def parse_warnings(reply: Reply, source: str = "zaber") -> list[str]:
    """The flags of a ``warnings`` reply, whose data is ``NN [FLAG ...]``."""
    tok = reply.data.split()
    if not tok or not tok[0].isdigit():
        raise ProtocolError(
            source, f"warnings reply data {reply.data!r} does not start with a count", reply.raw
        )
    n = int(tok[0])
    flags = tok[1:]
    if len(flags) != n:
        raise ProtocolError(
            source, f"warnings reply says {n} flag(s) but lists {len(flags)}", reply.raw
        )
    for f in flags:
        _warning(f, reply.raw, source)
    return flags


# ------------------------------------------------------------------------------ the device side
def parse_command(line: bytes, source: str = "zaber") -> tuple[Command, bool | None]:
    """Parse a command line as a device does; returns the command and whether its checksum
    was present and right (None: absent). A wrong checksum raises :class:`ProtocolError`."""
    raw = line
    line = line.strip(b"\r\n")
    if not line.startswith(b"/"):
        raise ProtocolError(source, "command does not start with /", raw)
    body, ok = _check_sum(line[1:], raw, source)
    text = _decode(body, raw, source).strip()
    tok = text.split()
    nums: list[int] = []
    while tok and tok[0].isdigit() and len(nums) < 3:
        nums.append(int(tok.pop(0)))
    device = nums[0] if nums else 0
    axis = nums[1] if len(nums) > 1 else 0
    msg_id = nums[2] if len(nums) > 2 else None
    try:
        return Command(device, axis, " ".join(tok), msg_id), ok
    except ValueError as e:
        raise ProtocolError(source, str(e), raw) from None


def format_reply(
    device: int,
    axis: int,
    message_id: int | None,
    flag: Flag | str,
    status: Status | str,
    warning: str,
    data: str | int,
    checksum: bool = False,
) -> bytes:
    parts = [f"{device:02d}", str(axis)]
    if message_id is not None:
        parts.append(f"{message_id:02d}")
    parts += [Flag(flag).value, Status(status).value, warning, str(data)]
    body = " ".join(parts).encode("ascii")
    if checksum:
        body += b":%02X" % lrc(body)
    return b"@" + body + b"\r\n"


def format_info(device: int, axis: int, message_id: int | None, text: str) -> bytes:
    parts = (
        [f"{device:02d}", str(axis)]
        + ([f"{message_id:02d}"] if message_id is not None else [])
        + [text]
    )
    return b"#" + " ".join(parts).encode("ascii") + b"\r\n"


def format_alert(device: int, axis: int, status: Status | str, warning: str) -> bytes:
    return f"!{device:02d} {axis} {Status(status).value} {warning}\r\n".encode("ascii")


# ------------------------------------------------------------------------------ commands
def home(device: int, axis: int, message_id: int | None = None) -> Command:
    return Command(device, axis, "home", message_id)


def move_abs(
    device: int,
    axis: int,
    position_ustep: int,
    speed_data: int | None = None,
    accel_data: int | None = None,
    message_id: int | None = None,
) -> Command:
    """``move abs``; with ``speed_data`` (and ``accel_data``) the firmware-7 per-move form
    ``move abs POS SPEED ACCEL``."""
    return Command(
        device, axis, _move_text("abs", position_ustep, speed_data, accel_data), message_id
    )


def move_rel(
    device: int,
    axis: int,
    distance_ustep: int,
    speed_data: int | None = None,
    accel_data: int | None = None,
    message_id: int | None = None,
) -> Command:
    return Command(
        device, axis, _move_text("rel", distance_ustep, speed_data, accel_data), message_id
    )


def _move_text(kind: str, value: int, speed: int | None, accel: int | None) -> str:
    text = f"move {kind} {int(value)}"
    if accel is not None and speed is None:
        raise ValueError("a per-move acceleration needs a per-move speed")
    if speed is not None:
        if speed <= 0:
            raise ValueError(f"per-move speed must be positive, got {speed}")
        text += f" {int(speed)}"
        if accel is not None:
            text += f" {int(accel)}"
    return text


def move_vel(device: int, axis: int, speed_data: int, message_id: int | None = None) -> Command:
    return Command(device, axis, f"move vel {int(speed_data)}", message_id)


def stop(device: int, axis: int, message_id: int | None = None) -> Command:
    return Command(device, axis, "stop", message_id)


def estop(device: int, axis: int, message_id: int | None = None) -> Command:
    return Command(device, axis, "estop", message_id)


def status(device: int, axis: int, message_id: int | None = None) -> Command:
    """The empty command: a reply carrying BUSY/IDLE and the top warning flag."""
    return Command(device, axis, "", message_id)


def get(device: int, axis: int, setting: str, message_id: int | None = None) -> Command:
    return Command(device, axis, f"get {setting}", message_id)


def set_(
    device: int, axis: int, setting: str, value: int | float, message_id: int | None = None
) -> Command:
    return Command(device, axis, f"set {setting} {value}", message_id)


def warnings(device: int, axis: int, clear: bool = False, message_id: int | None = None) -> Command:
    return Command(device, axis, "warnings clear" if clear else "warnings", message_id)


# ------------------------------------------------------------------------------ units
def speed_to_data(ustep_per_s: float) -> int:
    return int(round(ustep_per_s * SPEED_DATA_PER_USTEP_S))


def data_to_speed(data: float) -> float:
    return data / SPEED_DATA_PER_USTEP_S


def accel_to_data(ustep_per_s2: float) -> int:
    return max(1, int(round(ustep_per_s2 * ACCEL_DATA_PER_USTEP_S2)))


def data_to_accel(data: float) -> float:
    return data / ACCEL_DATA_PER_USTEP_S2
