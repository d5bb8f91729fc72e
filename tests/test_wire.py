"""autopilot_emulator.wire frames and parses exactly as pymavlink does.

Every message of the common dialect, with deterministic field values that fill every byte,
is packed by both (same bytes, same codec state) and parsed by both (same fields, header,
buffers, counters); malformed datagrams take pymavlink's path and come out the same too.
"""

from __future__ import annotations

import math
import random
import struct
from typing import Any

import pytest
from pymavlink.dialects.v20 import common as mavlink

from autopilot_emulator import wire

RANGES = {
    "uint8_t": (0, 255), "int8_t": (-128, 127), "uint16_t": (0, 65535),
    "int16_t": (-32768, 32767), "uint32_t": (0, 2**32 - 1), "int32_t": (-2**31, 2**31 - 1),
    "uint64_t": (0, 2**64 - 1), "int64_t": (-2**63, 2**63 - 1),
}


class _Sink:
    def __init__(self) -> None:
        self.frames: list[bytes] = []

    def write(self, buf: bytes) -> None:
        self.frames.append(bytes(buf))


def _codec(sysid: int = 1) -> Any:
    c = mavlink.MAVLink(_Sink(), srcSystem=sysid, srcComponent=1)
    c.robust_parsing = True
    return c


def _value(kind: str, rng: random.Random, zero_tail: bool) -> Any:
    if zero_tail:
        return 0.0 if kind in ("float", "double") else (b"" if kind == "char" else 0)
    if kind == "char":
        return b"counterdrone"
    if kind in ("float", "double"):
        v = rng.uniform(-1e4, 1e4)
        return struct.unpack("<f", struct.pack("<f", v))[0] if kind == "float" else v
    lo, hi = RANGES[kind]
    return rng.randint(lo, hi)


def _message(cls: Any, rng: random.Random, zero_tail: bool = False) -> Any:
    args = []
    types = dict(zip(cls.fieldnames, cls.fieldtypes, strict=True))
    lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths, strict=True))
    for k, name in enumerate(cls.fieldnames):
        # The last fields zero (zero_tail) exercise MAVLink 2's payload truncation.
        tail = zero_tail and k >= len(cls.fieldnames) // 2
        kind, n = types[name], lengths[name]
        if n and kind != "char":
            args.append([_value(kind, rng, tail) for _ in range(n)])
        else:
            args.append(_value(kind, rng, tail))
    return cls(*args)


ALL = sorted(mavlink.mavlink_map.items())


def _same_message(a: Any, b: Any) -> None:
    assert type(a) is type(b)
    da, db = a.to_dict(), b.to_dict()
    assert repr(da) == repr(db)  # repr: NaN-proof and type-exact
    assert a.get_msgbuf() == b.get_msgbuf()
    assert a.get_payload() == b.get_payload()
    assert a.get_crc() == b.get_crc()
    assert vars(a.get_header()) == vars(b.get_header())
    assert a.get_signed() == b.get_signed()
    # Every attribute (the decoder builds messages without their constructor).
    va, vb = dict(vars(a)), dict(vars(b))
    assert va.pop("_header").__dict__ == vb.pop("_header").__dict__
    assert repr(sorted(va.items())) == repr(sorted(vb.items()))


@pytest.mark.parametrize("zero_tail", [False, True])
def test_every_message_packs_to_pymavlinks_bytes(zero_tail: bool) -> None:
    ref, mine = _codec(), _codec()
    packed = 0
    for msg_id, cls in ALL:
        for rep in range(3):
            seed = msg_id * 10 + rep
            msg = _message(cls, random.Random(seed), zero_tail)
            twin = _message(cls, random.Random(seed), zero_tail)
            ref.send(twin)
            wire.send(mine, msg)
            assert mine.file.frames[-1] == ref.file.frames[-1], cls.msgname
            if wire._LAYOUT.get(cls) is not None:
                packed += 1
                assert msg.get_msgbuf() == twin.get_msgbuf()
    assert (mine.seq, mine.total_packets_sent, mine.total_bytes_sent) == (
        ref.seq, ref.total_packets_sent, ref.total_bytes_sent)
    assert packed >= 0.8 * 3 * len(ALL)  # all but the messages with text fields


def test_every_message_parses_to_pymavlinks_message() -> None:
    rng = random.Random(11)
    sender = _codec(42)
    frames = []
    for _, cls in ALL:
        for zero_tail in (False, True):
            sender.send(_message(cls, rng, zero_tail))
            frames.append(sender.file.frames[-1])
    ref, mine = _codec(), _codec()
    for frame in frames:
        a = ref.parse_buffer(frame)
        b = wire.parse_buffer(mine, frame)
        assert a is not None and b is not None and len(a) == len(b) == 1
        _same_message(a[0], b[0])
    # Several frames in one datagram, as a UDP peer may send them.
    blob = b"".join(frames[:40])
    a, b = ref.parse_buffer(blob), wire.parse_buffer(mine, blob)
    assert a is not None and b is not None and len(a) == len(b) == 40
    for x, y in zip(a, b, strict=True):
        _same_message(x, y)
    for attr in ("total_packets_received", "total_bytes_received", "total_receive_errors",
                 "expected_length", "buf_index"):
        assert getattr(mine, attr) == getattr(ref, attr), attr
    assert mine.buf_len() == ref.buf_len() == 0


def _frame(codec: Any) -> bytes:
    codec.send(codec.attitude_encode(1, 0.1, 0.2, 0.3, 0.0, 0.0, math.nan))
    return codec.file.frames[-1]


def _sign(codec: Any, key: bytes, outgoing: bool) -> None:
    codec.signing.secret_key = key
    codec.signing.sign_outgoing = outgoing
    codec.signing.link_id = 0
    codec.signing.timestamp = 1


def _bad_datagrams() -> dict[str, bytes]:
    c = _codec()
    good = _frame(c)
    bad_crc = good[:-1] + bytes([good[-1] ^ 0xFF])
    c1 = _codec()
    c1.send(c1.heartbeat_encode(2, 12, 0, 0, 4), force_mavlink1=True)
    signed = _codec()
    _sign(signed, b"\x01" * 32, True)
    signed.send(signed.heartbeat_encode(2, 12, 0, 0, 4))
    unknown = bytearray(good)
    unknown[7:10] = (0x39, 0x30, 0x00)  # msg id 12345
    return {
        "truncated": good[:-3],
        "bad_crc": bad_crc,
        "garbage_prefix": b"\x00\x13" + good,
        "garbage_tail": good + b"\xfe\x01",
        "mavlink1": c1.file.frames[-1],
        "signed": signed.file.frames[-1],
        "unknown_id": bytes(unknown),
        "good_then_bad_crc": good + bad_crc,
    }


@pytest.mark.parametrize("name", sorted(_bad_datagrams()))
def test_malformed_datagrams_come_out_as_pymavlink_reports_them(name: str) -> None:
    data = _bad_datagrams()[name]
    ref, mine = _codec(), _codec()
    a = ref.parse_buffer(data) or []
    b = wire.parse_buffer(mine, data) or []
    assert [m.get_type() for m in a] == [m.get_type() for m in b]
    for x, y in zip(a, b, strict=True):
        assert repr(x.to_dict()) == repr(y.to_dict())
    assert mine.buf_len() == ref.buf_len()
    assert mine.total_receive_errors == ref.total_receive_errors
    # The next good datagram parses the same on both after the bad one.
    follow = _frame(_codec())
    a2, b2 = ref.parse_buffer(follow) or [], wire.parse_buffer(mine, follow) or []
    assert [m.get_type() for m in a2] == [m.get_type() for m in b2]


def test_signing_codec_takes_pymavlinks_path() -> None:
    tx = _codec()
    _sign(tx, b"\x02" * 32, True)
    wire.send(tx, tx.heartbeat_encode(2, 12, 0, 0, 4))
    frame = tx.file.frames[-1]
    assert frame[2] & mavlink.MAVLINK_IFLAG_SIGNED
    rx = _codec()
    _sign(rx, b"\x02" * 32, False)
    out = wire.parse_buffer(rx, frame)
    assert out is not None and out[0].get_type() == "HEARTBEAT" and out[0].get_signed()
