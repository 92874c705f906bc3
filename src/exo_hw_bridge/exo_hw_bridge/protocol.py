"""Wire protocol of the exoskeleton's Arduino Due link (ROS-free; stdlib only).

Teng, Gull and Bai (2020), section II.C: the Arduino Due runs the low-level loop and
talks to the laptop over a serial link. This module is the host side of that link's
codec; the device side is firmware/core/exo_protocol.c. Both follow doc/protocol.md
(protocol version 1) and both pass test_vectors/vectors.txt byte for byte.

Frame, before byte stuffing (all multi-byte fields little-endian)::

    version u8 | type u8 | seq u16 | len u8 | payload[len] | crc32 u32

``crc32`` is CRC-32/ISO-HDLC (zlib's) over version..payload. The frame is COBS-encoded
and sent as ``0x00 <cobs bytes> 0x00``: the leading delimiter ends any line noise that
came before, so a frame survives noise that stops before the frame starts.

Design choices (the paper gives none; reasons in doc/protocol.md):
  - COBS + 0x00 delimiter rather than SOF + length: resynchronises at the next 0x00
    whatever was corrupted, and a corrupted length field cannot swallow good frames.
  - CRC-32 rather than CRC-16: a bit flip in a COBS code byte moves zero bytes around,
    i.e. a multi-byte error that a 16-bit CRC misses with probability 2^-16; with the
    frame counts of a 500 Hz link that is one undetected frame every few hours of noise.
  - Fixed-point integers on the wire (driver counts, encoder counts, microseconds):
    the Due's Cortex-M3 has no FPU, and an integer cannot be NaN.
"""

from __future__ import annotations

import operator
import struct
import zlib
from dataclasses import dataclass, fields
from enum import IntEnum, IntFlag
from typing import ClassVar

PROTOCOL_VERSION = 1
HEADER_LEN = 5  # version, type, seq (2), len
CRC_LEN = 4
MAX_PAYLOAD = 64  # bytes
MIN_FRAME = HEADER_LEN + CRC_LEN  # 9 bytes, empty payload
MAX_FRAME = HEADER_LEN + MAX_PAYLOAD + CRC_LEN  # 73 bytes
MAX_ENCODED = MAX_FRAME + 1  # COBS adds one code byte per started 254-byte block
MAX_WIRE = MAX_ENCODED + 2  # with both delimiters
RESET_MAGIC = 0x54455352  # "RSET" in little-endian byte order (ESTOP_RESET payload)
GLOVE_NEVER_SWITCHED = 0xFFFFFFFF  # GloveState.ms_since_switch before the first switch

#: Decoder error kinds, in the order the checks run (doc/protocol.md section 4).
ERROR_KINDS = ("framing", "length", "crc", "version", "unknown_type")


class MsgType(IntEnum):
    """Message type byte: 0x01..0x7F host -> device, 0x81..0xFF device -> host."""

    HEARTBEAT = 0x01
    TORQUE_CMD = 0x02
    GLOVE_CMD = 0x03
    ENABLE = 0x04
    DISABLE = 0x05
    ESTOP = 0x06
    ESTOP_RESET = 0x07
    PARAM_SET = 0x08
    VERSION_REQUEST = 0x09
    JOINT_STATE = 0x81
    GLOVE_STATE = 0x82
    FAULT = 0x83
    FIRMWARE_VERSION = 0x84
    ACK = 0x85
    LINK_STATS = 0x86


class Mode(IntEnum):
    """Device mode (JOINT_STATE.mode, FAULT.mode)."""

    DISABLED = 0  # motors disabled, zero torque (boot state, after DISABLE or a watchdog trip)
    ENABLED = 1  # torque commands are applied (clamped to the limits)
    ESTOP = 2  # latched: zero torque, motors disabled until ESTOP_RESET


class Fault(IntFlag):
    """Fault flags (u16)."""

    ESTOP = 0x0001  # e-stop latched; only ESTOP_RESET clears it
    WATCHDOG = 0x0002  # device watchdog tripped; cleared by ENABLE or ESTOP_RESET
    LIMIT = 0x0004  # the last torque command was clamped to a torque limit (status)
    HW = 0x0008  # board reported a driver or encoder fault; latched until ESTOP_RESET
    OVERRUN = 0x0010  # board missed a control tick; cleared by ENABLE or ESTOP_RESET


class AckResult(IntEnum):
    """ACK.result."""

    OK = 0
    REFUSED_ESTOP = 1
    BAD_VALUE = 2
    UNKNOWN_PARAM = 3
    REFUSED_FAULT = 4


class ParamId(IntEnum):
    """PARAM_SET.param; the values each accepts are PARAM_RANGES."""

    WATCHDOG_TIMEOUT_MS = 1
    TORQUE_LIMIT = 2
    GLOVE_MIN_SWITCH_MS = 3
    STATE_DECIMATION = 4
    GLOVE_OFF_ON_ESTOP = 5


@dataclass(frozen=True)
class ParamRange:
    """The values one device parameter accepts: an integer in [low, high]. name is the field
    of the emulated device's DeviceParams and the key under bridge.yaml's ``device``;
    per_joint: PARAM_SET.index is the joint 0..2 (otherwise it must be 0)."""

    name: str
    low: int
    high: int
    per_joint: bool = False

    def accepts(self, value: int) -> bool:
        return self.low <= value <= self.high


#: The one table of device parameter ranges (doc/protocol.md section 6; the firmware's
#: exo_core.c checks the same bounds, which the shared "parameters" scenario tests).
PARAM_RANGES = {
    ParamId.WATCHDOG_TIMEOUT_MS: ParamRange("watchdog_timeout_ms", 5, 1000),  # ms
    ParamId.TORQUE_LIMIT: ParamRange("torque_limit_counts", 0, 32767, per_joint=True),  # driver counts
    ParamId.GLOVE_MIN_SWITCH_MS: ParamRange("glove_min_switch_ms", 0, 10000),  # ms
    ParamId.STATE_DECIMATION: ParamRange("state_decimation", 1, 100),  # control periods per JOINT_STATE
    ParamId.GLOVE_OFF_ON_ESTOP: ParamRange("glove_off_on_estop", 0, 1),  # 0/1
}
#: The same table by name.
PARAM_RANGE_BY_NAME = {r.name: r for r in PARAM_RANGES.values()}


class ProtocolError(Exception):
    """Base class of the protocol module's errors."""


class MessageError(ProtocolError, ValueError):
    """A message field has the wrong type, count or range, or a sequence number is invalid."""


class DecoderInputError(ProtocolError, TypeError):
    """FrameDecoder.feed was given something that is not bytes-like (a programming error)."""


_RANGES = {
    "B": (0, 0xFF),
    "b": (-0x80, 0x7F),
    "H": (0, 0xFFFF),
    "h": (-0x8000, 0x7FFF),
    "I": (0, 0xFFFFFFFF),
    "i": (-0x80000000, 0x7FFFFFFF),
}


def crc32(data: bytes) -> int:
    """CRC-32/ISO-HDLC: poly 0x04C11DB7 reflected, init/xorout 0xFFFFFFFF; check 0xCBF43926."""
    return zlib.crc32(data) & 0xFFFFFFFF


def cobs_encode(data: bytes) -> bytes:
    """Consistent Overhead Byte Stuffing: the result holds no 0x00 byte."""
    out = bytearray()
    block = bytearray()
    full = False  # the last block written was a full one (code 0xFF, no implied zero)
    for byte in data:
        if byte == 0:
            out.append(len(block) + 1)
            out += block
            block.clear()
            full = False
        else:
            block.append(byte)
            full = False
            if len(block) == 254:
                out.append(0xFF)
                out += block
                block.clear()
                full = True
    if not full:  # canonical COBS: no empty block after a final full one
        out.append(len(block) + 1)
        out += block
    return bytes(out)


def cobs_decode(data: bytes) -> bytes | None:
    """Inverse of cobs_encode; None if ``data`` is not a valid COBS sequence."""
    out = bytearray()
    i = 0
    n = len(data)
    while i < n:
        code = data[i]
        end = i + code
        if code == 0 or end > n:
            return None
        block = data[i + 1 : end]
        if 0 in block:
            return None
        out += block
        i = end
        if code != 0xFF and i < n:
            out.append(0)
    return bytes(out)


class _Message:
    """Mixin: a message is a frozen dataclass whose fields map onto LAYOUT in order.

    A field annotated as a 3-tuple takes three layout codes. Construction validates every
    value (integer, within its wire range), so a message object is always encodable.
    """

    TYPE: ClassVar[MsgType]
    LAYOUT: ClassVar[str]
    _COUNTS: ClassVar[dict] = {}

    def __post_init__(self) -> None:
        pos = 0
        for f in fields(self):
            count = self._COUNTS.get(f.name, 1)
            value = getattr(self, f.name)
            if count == 1:
                clean = _check_int(value, self.LAYOUT[pos], f"{type(self).__name__}.{f.name}")
            else:
                try:
                    items = list(value)
                except TypeError:
                    raise MessageError(
                        f"{type(self).__name__}.{f.name}: expected {count} integers, got {value!r}"
                    ) from None
                if len(items) != count:
                    raise MessageError(f"{type(self).__name__}.{f.name}: expected {count} values, got {len(items)}")
                clean = tuple(
                    _check_int(v, self.LAYOUT[pos + k], f"{type(self).__name__}.{f.name}[{k}]")
                    for k, v in enumerate(items)
                )
            object.__setattr__(self, f.name, clean)
            pos += count

    def to_fields(self) -> tuple:
        """The flat field values in LAYOUT order."""
        out: list = []
        for f in fields(self):
            value = getattr(self, f.name)
            out.extend(value if isinstance(value, tuple) else (value,))
        return tuple(out)

    @classmethod
    def from_fields(cls, values) -> _Message:
        """Build from flat field values in LAYOUT order."""
        values = tuple(values)
        if len(values) != len(cls.LAYOUT):
            raise MessageError(f"{cls.__name__}: expected {len(cls.LAYOUT)} fields, got {len(values)}")
        kwargs = {}
        pos = 0
        for f in fields(cls):
            count = cls._COUNTS.get(f.name, 1)
            kwargs[f.name] = values[pos] if count == 1 else tuple(values[pos : pos + count])
            pos += count
        return cls(**kwargs)


def _check_int(value, code: str, where: str) -> int:
    if isinstance(value, bool):
        value = int(value)
    try:
        number = operator.index(value)
    except TypeError:
        raise MessageError(f"{where}: expected an integer, got {value!r}") from None
    low, high = _RANGES[code]
    if not low <= number <= high:
        raise MessageError(f"{where}: {number} outside [{low}, {high}]")
    return number


# ----------------------------------------------------------------------------- host -> device
@dataclass(frozen=True)
class Heartbeat(_Message):
    """Keeps the device watchdog fed without commanding torque. No payload, no ack."""

    TYPE: ClassVar[MsgType] = MsgType.HEARTBEAT
    LAYOUT: ClassVar[str] = ""


@dataclass(frozen=True)
class TorqueCommand(_Message):
    """Motor-driver command per actuated joint, driver counts (int16), ACTUATED_JOINTS order.

    One count = ``torque_nm_per_count`` (0.01 N m) of joint torque, independent of the
    controller's unit (calibration.py). Feeds the watchdog; no ack.
    """

    TYPE: ClassVar[MsgType] = MsgType.TORQUE_CMD
    LAYOUT: ClassVar[str] = "hhh"
    _COUNTS: ClassVar[dict] = {"command_counts": 3}
    command_counts: tuple


@dataclass(frozen=True)
class GloveCommand(_Message):
    """BioServo glove switch: 1 = on (grasp), 0 = off (release). Acked."""

    TYPE: ClassVar[MsgType] = MsgType.GLOVE_CMD
    LAYOUT: ClassVar[str] = "B"
    on: int


@dataclass(frozen=True)
class Enable(_Message):
    """DISABLED -> ENABLED (refused in ESTOP or with a HW fault). Acked."""

    TYPE: ClassVar[MsgType] = MsgType.ENABLE
    LAYOUT: ClassVar[str] = ""


@dataclass(frozen=True)
class Disable(_Message):
    """ENABLED -> DISABLED (zero torque, motors disabled). Acked."""

    TYPE: ClassVar[MsgType] = MsgType.DISABLE
    LAYOUT: ClassVar[str] = ""


@dataclass(frozen=True)
class EStop(_Message):
    """Emergency stop: zero torque, motors disabled, latched until EStopReset. Acked."""

    TYPE: ClassVar[MsgType] = MsgType.ESTOP
    LAYOUT: ClassVar[str] = ""


@dataclass(frozen=True)
class EStopReset(_Message):
    """Releases the e-stop latch (-> DISABLED) and clears latched faults. Acked.

    ``magic`` must be RESET_MAGIC, so that no other frame can be mistaken for a reset.
    """

    TYPE: ClassVar[MsgType] = MsgType.ESTOP_RESET
    LAYOUT: ClassVar[str] = "I"
    magic: int = RESET_MAGIC


@dataclass(frozen=True)
class ParamSet(_Message):
    """Sets one device parameter (ParamId); ``index`` is the joint for per-joint ones. Acked."""

    TYPE: ClassVar[MsgType] = MsgType.PARAM_SET
    LAYOUT: ClassVar[str] = "BBi"
    param: int
    index: int
    value: int


@dataclass(frozen=True)
class VersionRequest(_Message):
    """Asks for a FirmwareVersion frame (which is the answer; no separate ack)."""

    TYPE: ClassVar[MsgType] = MsgType.VERSION_REQUEST
    LAYOUT: ClassVar[str] = ""


# ----------------------------------------------------------------------------- device -> host
@dataclass(frozen=True)
class JointState(_Message):
    """Sent every ``state_decimation`` control periods.

    device_time_us: device clock at the sample, us (u32, wraps after 71.6 min);
    encoder_counts: joint encoder counts (i32), zero at power-up;
    velocity_counts_per_s: (counts - previous counts) * 1e6 / dt_us, truncated toward zero;
    applied_counts: driver command actually applied after limits (0 unless ENABLED);
    last_command_seq: seq of the last TORQUE_CMD received; mode: Mode; faults: Fault.
    """

    TYPE: ClassVar[MsgType] = MsgType.JOINT_STATE
    LAYOUT: ClassVar[str] = "IiiiiiihhhHBH"
    _COUNTS: ClassVar[dict] = {"encoder_counts": 3, "velocity_counts_per_s": 3, "applied_counts": 3}
    device_time_us: int
    encoder_counts: tuple
    velocity_counts_per_s: tuple
    applied_counts: tuple
    last_command_seq: int
    mode: int
    faults: int


@dataclass(frozen=True)
class GloveState(_Message):
    """Glove requested and actual output (0/1), ms since the last switch (GLOVE_NEVER_SWITCHED)."""

    TYPE: ClassVar[MsgType] = MsgType.GLOVE_STATE
    LAYOUT: ClassVar[str] = "BBI"
    requested: int
    output: int
    ms_since_switch: int


@dataclass(frozen=True)
class FaultReport(_Message):
    """Sent when the mode or a reported fault flag changes: flags now, flags newly raised, mode."""

    TYPE: ClassVar[MsgType] = MsgType.FAULT
    LAYOUT: ClassVar[str] = "HHB"
    faults: int
    raised: int
    mode: int


@dataclass(frozen=True)
class FirmwareVersion(_Message):
    """Sent at boot and on VersionRequest. build_id: e.g. a git hash prefix; period in us."""

    TYPE: ClassVar[MsgType] = MsgType.FIRMWARE_VERSION
    LAYOUT: ClassVar[str] = "BBBBII"
    protocol_version: int
    major: int
    minor: int
    patch: int
    build_id: int
    control_period_us: int


@dataclass(frozen=True)
class Ack(_Message):
    """Answer to ENABLE, DISABLE, ESTOP, ESTOP_RESET, GLOVE_CMD and PARAM_SET.

    acked_seq/acked_type identify the command; result: AckResult; detail: message specific
    (PARAM_SET: the value in effect; GLOVE_CMD: 1 if the switch is deferred; ENABLE refused:
    the fault flags).
    """

    TYPE: ClassVar[MsgType] = MsgType.ACK
    LAYOUT: ClassVar[str] = "HBBi"
    acked_seq: int
    acked_type: int
    result: int
    detail: int


@dataclass(frozen=True)
class LinkStats(_Message):
    """The device decoder's counters and its dropped transmit frames, every 500 periods."""

    TYPE: ClassVar[MsgType] = MsgType.LINK_STATS
    LAYOUT: ClassVar[str] = "IIIIIII"
    frames_ok: int
    err_crc: int
    err_framing: int
    err_length: int
    err_version: int
    err_unknown_type: int
    tx_dropped: int


MESSAGE_CLASSES: dict = {
    cls.TYPE: cls
    for cls in (
        Heartbeat,
        TorqueCommand,
        GloveCommand,
        Enable,
        Disable,
        EStop,
        EStopReset,
        ParamSet,
        VersionRequest,
        JointState,
        GloveState,
        FaultReport,
        FirmwareVersion,
        Ack,
        LinkStats,
    )
}
_STRUCTS = {t: struct.Struct("<" + cls.LAYOUT) for t, cls in MESSAGE_CLASSES.items()}

HOST_TO_DEVICE = frozenset(t for t in MESSAGE_CLASSES if t < 0x80)
DEVICE_TO_HOST = frozenset(t for t in MESSAGE_CLASSES if t >= 0x80)


def payload_size(msg_type: int) -> int:
    """Payload length in bytes of a known message type."""
    return _STRUCTS[MsgType(msg_type)].size


def encode_payload(msg: _Message) -> bytes:
    """The payload bytes of a message (little-endian, LAYOUT order)."""
    return _STRUCTS[msg.TYPE].pack(*msg.to_fields())


def encode_raw(
    msg_type: int, seq: int, payload: bytes, version: int = PROTOCOL_VERSION, length: int | None = None
) -> bytes:
    """A wire frame from raw parts (tests and tools; ``length`` overrides the len byte).

    No check on the type or the payload: this is how test vectors build invalid frames.
    """
    header = struct.pack(
        "<BBHB", version & 0xFF, msg_type & 0xFF, seq & 0xFFFF, len(payload) if length is None else length
    )
    body = header + bytes(payload)
    body += struct.pack("<I", crc32(body))
    return b"\x00" + cobs_encode(body) + b"\x00"


def encode(msg: _Message, seq: int) -> bytes:
    """The complete wire frame ``0x00 COBS(frame) 0x00`` of ``msg`` with sequence number ``seq``."""
    if not isinstance(msg, _Message):
        raise MessageError(f"not a protocol message: {msg!r}")
    if isinstance(seq, bool) or not isinstance(seq, int) or not 0 <= seq <= 0xFFFF:
        raise MessageError(f"seq must be an integer in [0, 65535], got {seq!r}")
    return encode_raw(msg.TYPE, seq, encode_payload(msg))


@dataclass(frozen=True)
class DecodedFrame:
    """One accepted frame: header fields, raw payload and the decoded message."""

    version: int
    msg_type: MsgType
    seq: int
    payload: bytes
    message: _Message


class FrameDecoder:
    """Streaming decoder: ``feed(bytes) -> list[DecodedFrame]``; never raises on line data.

    Checks, in order (the first failure names the error kind and drops the frame):
    more than MAX_ENCODED bytes between delimiters -> "length"; invalid COBS -> "framing";
    shorter than MIN_FRAME -> "length"; CRC mismatch -> "crc"; version != 1 -> "version";
    len byte > MAX_PAYLOAD or inconsistent with the frame size -> "length"; type unknown or
    not accepted in this direction -> "unknown_type"; payload size wrong for the type ->
    "length". Empty frames (two delimiters in a row) are skipped silently.

    accept: "any", "device_to_host" (the host's decoder) or "host_to_device" (the device's).
    """

    def __init__(self, accept: str = "any") -> None:
        if accept == "any":
            self._accept = frozenset(MESSAGE_CLASSES)
        elif accept == "device_to_host":
            self._accept = DEVICE_TO_HOST
        elif accept == "host_to_device":
            self._accept = HOST_TO_DEVICE
        else:
            raise ProtocolError(f"accept must be 'any', 'device_to_host' or 'host_to_device', got {accept!r}")
        self._buf = bytearray()
        self._overflow = False
        self.frames_ok = 0
        self.bytes_in = 0
        self.errors = dict.fromkeys(ERROR_KINDS, 0)
        self.last_error: str | None = None

    @property
    def error_total(self) -> int:
        """Sum of all error counters."""
        return sum(self.errors.values())

    def reset(self) -> None:
        """Drop a partly received frame (e.g. after the port re-opened); counters stay."""
        self._buf.clear()
        self._overflow = False

    def feed(self, data: bytes | bytearray | memoryview) -> list:
        """Consume received bytes; return the frames completed by them, oldest first.

        Never raises on any byte content; raises DecoderInputError (state unchanged) only if
        ``data`` is not bytes, bytearray or memoryview (``bytes(5)`` would be five zeros).
        """
        if not isinstance(data, bytes | bytearray | memoryview):
            raise DecoderInputError(f"feed() needs bytes, bytearray or memoryview, got {type(data).__name__}")
        data = bytes(data)
        self.bytes_in += len(data)
        out: list = []
        start = 0
        while True:
            zero = data.find(0, start)
            if zero < 0:
                rest = data[start:]
                if not self._overflow:
                    if len(self._buf) + len(rest) > MAX_ENCODED:
                        self._overflow = True
                        self._buf.clear()
                    else:
                        self._buf += rest
                return out
            chunk = data[start:zero]
            start = zero + 1
            if self._overflow or len(self._buf) + len(chunk) > MAX_ENCODED:
                self._error("length")
            elif self._buf or chunk:
                frame = bytes(self._buf) + chunk if self._buf else chunk
                decoded = self._check(frame)
                if decoded is not None:
                    self.frames_ok += 1
                    out.append(decoded)
            self._buf.clear()
            self._overflow = False

    def _error(self, kind: str) -> None:
        self.errors[kind] += 1
        self.last_error = kind

    def _check(self, stuffed: bytes) -> DecodedFrame | None:
        raw = cobs_decode(stuffed)
        if raw is None:
            self._error("framing")
            return None
        n = len(raw)
        if n < MIN_FRAME:
            self._error("length")
            return None
        if crc32(raw[:-CRC_LEN]) != int.from_bytes(raw[-CRC_LEN:], "little"):
            self._error("crc")
            return None
        if raw[0] != PROTOCOL_VERSION:
            self._error("version")
            return None
        length = raw[4]
        if length > MAX_PAYLOAD or n != MIN_FRAME + length:
            self._error("length")
            return None
        msg_type = raw[1]
        if msg_type not in self._accept:
            self._error("unknown_type")
            return None
        layout = _STRUCTS[msg_type]
        if length != layout.size:
            self._error("length")
            return None
        payload = raw[HEADER_LEN : HEADER_LEN + length]
        kind = MsgType(msg_type)
        message = MESSAGE_CLASSES[kind].from_fields(layout.unpack(payload))
        return DecodedFrame(raw[0], kind, raw[2] | (raw[3] << 8), payload, message)


class SequenceTracker:
    """Counts lost frames from the sender's u16 sequence numbers.

    A jump forward by d (mod 65536, d < 32768) counts d - 1 lost frames; a jump backward
    (duplicate, reordering or a device reboot) counts as out_of_order and resynchronises.
    Call reset() on a FirmwareVersion frame (the device restarted its numbering).
    """

    def __init__(self) -> None:
        self.expected: int | None = None
        self.lost = 0
        self.out_of_order = 0
        self.received = 0

    def reset(self) -> None:
        """Forget the expected number (the counters stay)."""
        self.expected = None

    def update(self, seq: int) -> int:
        """Register one received sequence number; return the frames lost just before it."""
        self.received += 1
        lost = 0
        if self.expected is not None:
            gap = (seq - self.expected) & 0xFFFF
            if gap < 0x8000:
                lost = gap
                self.lost += gap
            else:
                self.out_of_order += 1
        self.expected = (seq + 1) & 0xFFFF
        return lost
