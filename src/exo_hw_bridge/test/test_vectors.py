"""The shared codec test vectors (test_vectors/vectors.txt) against the Python codec.

The C firmware test (firmware/test/test_main.c, `make -C firmware test`) runs the same
file against the C codec, so both sides agree byte for byte. The independent anchors are
the CRC catalogue's check value (recomputed here with a bitwise CRC that does not use
zlib) and the COBS examples of Cheshire and Baker, written out by hand in the generator.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

from exo_hw_bridge import protocol as p

VECTORS_DIR = Path(__file__).resolve().parent.parent / "test_vectors"


def _records(kind: str) -> list[dict]:
    out = []
    for line in (VECTORS_DIR / "vectors.txt").read_text(encoding="ascii").splitlines():
        if line.startswith(kind + " "):
            out.append(dict(token.split("=", 1) for token in line.split()[1:]))
    return out


def _hex(value: str) -> bytes:
    return b"" if value == "-" else bytes.fromhex(value)


def _bitwise_crc32(data: bytes) -> int:
    """CRC-32/ISO-HDLC one bit at a time from its catalogue parameters (no zlib)."""
    crc = 0xFFFFFFFF
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = (crc >> 1) ^ (0xEDB88320 if crc & 1 else 0)
    return crc ^ 0xFFFFFFFF


def test_vectors_file_is_current_and_complete():
    spec = importlib.util.spec_from_file_location("generate_vectors", VECTORS_DIR / "generate_vectors.py")
    gen = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(gen)
    assert (VECTORS_DIR / "vectors.txt").read_text(encoding="ascii").splitlines() == gen.build_lines()
    valid_types = {r["type"] for r in _records("valid")}
    assert valid_types == {t.name for t in p.MsgType}, "every message type has a vector"
    assert {r["error"] for r in _records("invalid")} == set(p.ERROR_KINDS), "every error kind has a vector"


def test_crc_check_value_and_vectors():
    assert p.crc32(b"123456789") == 0xCBF43926 == _bitwise_crc32(b"123456789")
    records = _records("crc")
    assert len(records) >= 4
    for r in records:
        data = _hex(r["data"])
        assert p.crc32(data) == int(r["crc"], 16) == _bitwise_crc32(data)


def test_cobs_vectors_both_directions():
    records = _records("cobs")
    assert len(records) >= 10
    for r in records:
        raw, enc = _hex(r["raw"]), _hex(r["enc"])
        assert p.cobs_encode(raw) == enc
        assert 0 not in enc
        assert p.cobs_decode(enc) == raw


@pytest.mark.parametrize("record", _records("valid"), ids=lambda r: r["name"])
def test_valid_vector(record):
    cls = p.MESSAGE_CLASSES[p.MsgType[record["type"]]]
    values = [] if record["fields"] == "-" else [int(v) for v in record["fields"].split(",")]
    seq = int(record["seq"])
    wire = _hex(record["wire"])
    msg = cls.from_fields(values)
    assert p.encode_payload(msg) == _hex(record["payload"])
    assert p.encode(msg, seq) == wire
    dec = p.FrameDecoder()
    frames = dec.feed(wire)
    assert len(frames) == 1 and dec.error_total == 0
    (frame,) = frames
    assert (frame.version, frame.msg_type, frame.seq, frame.message) == (1, cls.TYPE, seq, msg)
    assert frame.message.to_fields() == tuple(values)
    # the directional decoders: accepted by its own direction, unknown_type in the other
    own, other = ("host_to_device", "device_to_host") if cls.TYPE < 0x80 else ("device_to_host", "host_to_device")
    assert len(p.FrameDecoder(own).feed(wire)) == 1
    wrong_way = p.FrameDecoder(other)
    assert wrong_way.feed(wire) == [] and wrong_way.errors["unknown_type"] == 1


@pytest.mark.parametrize("record", _records("invalid"), ids=lambda r: r["name"])
def test_invalid_vector(record):
    dec = p.FrameDecoder()
    assert dec.feed(_hex(record["wire"])) == []
    assert dec.errors[record["error"]] == 1
    assert dec.error_total == 1
    assert dec.last_error == record["error"]


def test_vectors_byte_at_a_time_and_concatenated():
    """Every valid wire, concatenated and fed one byte at a time, decodes in order."""
    valid = _records("valid")
    stream = b"".join(_hex(r["wire"]) for r in valid)
    dec = p.FrameDecoder()
    frames = [f for i in range(len(stream)) for f in dec.feed(stream[i : i + 1])]
    assert [f.seq for f in frames] == [int(r["seq"]) for r in valid]
    assert dec.error_total == 0
    # frames sharing a delimiter (0x00 between two frames only once) decode the same
    shared = b"\x00".join(_hex(r["wire"])[1:-1] for r in valid)
    assert [f.seq for f in p.FrameDecoder().feed(b"\x00" + shared + b"\x00")] == [int(r["seq"]) for r in valid]
