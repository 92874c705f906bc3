"""Codec behaviour and the decoder fuzz run (protocol.py, doc/protocol.md sections 2-5)."""

from __future__ import annotations

import struct
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from exo_hw_bridge import protocol as p


def _random_message(rng: np.random.Generator):
    cls = p.MESSAGE_CLASSES[list(p.MESSAGE_CLASSES)[rng.integers(len(p.MESSAGE_CLASSES))]]
    values = [int(rng.integers(lo, hi, endpoint=True)) for lo, hi in (p._RANGES[c] for c in cls.LAYOUT)]
    return cls.from_fields(values)


def _raw_wire(version: int, msg_type: int, seq: int, payload: bytes, length: int | None = None) -> bytes:
    return p.encode_raw(msg_type, seq, payload, version=version, length=length)


# ----------------------------------------------------------------------------- messages
def test_message_validation_is_specific():
    with pytest.raises(p.MessageError, match=r"TorqueCommand.command_counts\[1\]: 40000 outside"):
        p.TorqueCommand((0, 40000, 0))
    with pytest.raises(p.MessageError, match="expected 3 values"):
        p.TorqueCommand((1, 2))
    with pytest.raises(p.MessageError, match="expected an integer"):
        p.TorqueCommand((1.5, 0, 0))
    with pytest.raises(p.MessageError, match="expected an integer"):
        p.GloveCommand(float("nan"))
    with pytest.raises(p.MessageError, match="outside"):
        p.ParamSet(1, 0, 2**31)
    with pytest.raises(p.MessageError, match="seq"):
        p.encode(p.Heartbeat(), 65536)
    with pytest.raises(p.MessageError, match="seq"):
        p.encode(p.Heartbeat(), -1)
    with pytest.raises(p.MessageError, match="not a protocol message"):
        p.encode(b"\x01", 0)
    # numpy integers are integers; the stored values are plain ints
    msg = p.TorqueCommand(np.array([1, -2, 3], dtype=np.int16))
    assert msg.command_counts == (1, -2, 3) and all(type(v) is int for v in msg.command_counts)


def test_frame_sizes_match_the_spec():
    sizes = {t.name: len(p.encode(cls.from_fields([0] * len(cls.LAYOUT)), 0)) for t, cls in p.MESSAGE_CLASSES.items()}
    # wire bytes = 2 delimiters + 1 COBS code byte + 5 header + payload + 4 CRC
    assert sizes["TORQUE_CMD"] == 18 and sizes["HEARTBEAT"] == 12 and sizes["JOINT_STATE"] == 51
    assert max(p.payload_size(t) for t in p.MESSAGE_CLASSES) <= p.MAX_PAYLOAD
    assert max(sizes.values()) <= p.MAX_WIRE
    # COBS never adds more than one byte to a frame of at most 73 bytes, whatever the content
    rng = np.random.default_rng(1)
    for _ in range(200):
        msg = _random_message(rng)
        assert len(p.encode(msg, int(rng.integers(65536)))) == 2 + 1 + p.MIN_FRAME + p.payload_size(msg.TYPE)


def test_feed_rejects_non_bytes_without_state_change():
    dec = p.FrameDecoder()
    dec.feed(p.encode(p.Heartbeat(), 3)[:-3])  # part of a frame is buffered
    with pytest.raises(p.DecoderInputError):
        dec.feed(5)
    with pytest.raises(p.DecoderInputError):
        dec.feed("00ff")
    assert dec.bytes_in == 9 and dec.error_total == 0
    frames = dec.feed(p.encode(p.Heartbeat(), 3)[-3:])
    assert [f.seq for f in frames] == [3]
    with pytest.raises(p.ProtocolError):
        p.FrameDecoder("sideways")


def test_noise_before_frame_without_delimiter_costs_only_the_noise():
    """The leading 0x00 of every frame ends whatever noise came before it."""
    dec = p.FrameDecoder()
    frames = dec.feed(b"\x13\x37\xff" + p.encode(p.EStop(), 9))
    assert [f.msg_type for f in frames] == [p.MsgType.ESTOP]
    assert dec.error_total == 1  # the three noise bytes, judged as one (framing) frame


def test_oversize_run_across_feeds_is_one_length_error():
    dec = p.FrameDecoder()
    for _ in range(10):
        assert dec.feed(b"\x11" * 50) == []
    frames = dec.feed(p.encode(p.Heartbeat(), 1))
    assert [f.seq for f in frames] == [1]
    assert dec.errors["length"] == 1 and dec.error_total == 1


def test_sequence_tracker_counts_gaps_wraps_and_reboots():
    tr = p.SequenceTracker()
    assert [tr.update(s) for s in (65533, 65534, 65535, 0, 3, 4)] == [0, 0, 0, 0, 2, 0]
    assert tr.lost == 2 and tr.out_of_order == 0
    tr.update(2)  # backwards: duplicate or reboot
    assert tr.out_of_order == 1 and tr.expected == 3
    tr.reset()
    assert tr.update(500) == 0 and tr.lost == 2


# ----------------------------------------------------------------------------- fuzz
def _corruptions(rng: np.random.Generator, n_bytes: int):
    """Yield (kind, bytes) pieces of line noise until n_bytes have been produced."""
    produced = 0
    kinds = ("random", "bit_flip", "truncated", "oversize", "version", "length_byte", "unknown_type", "crc")
    while produced < n_bytes:
        kind = kinds[rng.integers(len(kinds))]
        msg = _random_message(rng)
        seq = int(rng.integers(65536))
        if kind == "random":
            piece = rng.integers(0, 256, size=int(rng.integers(1, 300)), dtype=np.uint8).tobytes()
        elif kind == "bit_flip":
            wire = bytearray(p.encode(msg, seq))
            # 1..3 distinct bits between the delimiters (the same bit twice would undo itself)
            for bit in rng.choice(np.arange(8, 8 * (len(wire) - 1)), size=int(rng.integers(1, 4)), replace=False):
                wire[int(bit) // 8] ^= 1 << (int(bit) % 8)
            piece = bytes(wire)
        elif kind == "truncated":
            wire = p.encode(msg, seq)
            piece = wire[: int(rng.integers(2, len(wire) - 1))]
        elif kind == "oversize":
            piece = rng.integers(1, 256, size=int(rng.integers(p.MAX_ENCODED + 1, 400)), dtype=np.uint8).tobytes()
        elif kind == "version":
            piece = _raw_wire(int(rng.integers(2, 256)), msg.TYPE, seq, p.encode_payload(msg))
        elif kind == "length_byte":
            payload = p.encode_payload(msg)
            wrong = int(rng.integers(0, 256))
            piece = _raw_wire(1, msg.TYPE, seq, payload, length=wrong if wrong != len(payload) else wrong + 1)
        elif kind == "unknown_type":
            bad_type = int(rng.choice([t for t in range(256) if t not in p.MESSAGE_CLASSES]))
            piece = _raw_wire(
                1, bad_type, seq, rng.integers(0, 256, size=int(rng.integers(0, 65)), dtype=np.uint8).tobytes()
            )
        else:  # valid frame structure with a wrong CRC
            body = struct.pack("<BBHB", 1, msg.TYPE, seq, p.payload_size(msg.TYPE)) + p.encode_payload(msg)
            crc = p.crc32(body) ^ int(rng.integers(1, 2**32))
            piece = b"\x00" + p.cobs_encode(body + struct.pack("<I", crc)) + b"\x00"
        produced += len(piece)
        yield kind, piece


def test_fuzz_million_noise_bytes_recovers_every_planted_frame_and_accepts_nothing_else():
    """>= 10^6 bytes of noise and corrupted frames, valid frames interleaved, random chunking."""
    start = time.perf_counter()
    rng = np.random.default_rng(20200520)
    planted = []
    pieces = []
    noise_bytes = 0
    seq = 0
    for _kind, piece in _corruptions(rng, 1_000_000):
        pieces.append(piece)
        noise_bytes += len(piece)
        if rng.random() < 0.5:
            msg = _random_message(rng)
            planted.append((seq, msg))
            pieces.append(p.encode(msg, seq))
            seq = (seq + 1) & 0xFFFF
    stream = b"".join(pieces)
    dec = p.FrameDecoder()
    got = []
    pos = 0
    cuts = rng.integers(1, 4096, size=len(stream) // 512 + 10)
    for cut in cuts:
        if pos >= len(stream):
            break
        got.extend(dec.feed(memoryview(stream)[pos : pos + int(cut)]))
        pos += int(cut)
    got.extend(dec.feed(stream[pos:]))
    elapsed = time.perf_counter() - start
    assert noise_bytes >= 1_000_000
    assert len(planted) > 5000
    # exactly the planted frames, in order: nothing lost, nothing corrupted accepted
    assert [(f.seq, f.message) for f in got] == planted
    assert dec.frames_ok == len(planted)
    assert all(dec.errors[kind] > 100 for kind in p.ERROR_KINDS), dec.errors
    assert dec.bytes_in == len(stream)
    assert elapsed < 20.0
    print(f"fuzz: {noise_bytes} noise bytes, {len(planted)} frames, errors {dec.errors}, {elapsed:.1f} s")


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=400), st.lists(st.integers(0, 400), max_size=5))
def test_any_accepted_frame_was_literally_on_the_line(data, cuts):
    """Property: feed never raises, and every accepted frame's canonical encoding is in the input."""
    dec = p.FrameDecoder()
    frames = []
    pos = 0
    for cut in sorted(cuts):
        frames += dec.feed(data[pos:cut])
        pos = max(pos, cut)
    frames += dec.feed(data[pos:])
    for f in frames:
        assert p.encode(f.message, f.seq)[1:-1] in data


@settings(max_examples=200, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(0, 65535), st.data())
def test_single_bit_flip_anywhere_is_never_accepted(seed, seq, data):
    msg = _random_message(np.random.default_rng(seed))
    wire = bytearray(p.encode(msg, seq))
    bit = data.draw(st.integers(8, 8 * (len(wire) - 1) - 1))  # any bit between the delimiters
    wire[bit // 8] ^= 1 << (bit % 8)
    dec = p.FrameDecoder()
    assert dec.feed(bytes(wire)) == []
    assert dec.error_total >= 1
