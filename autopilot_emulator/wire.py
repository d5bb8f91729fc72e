"""MAVLink 2 framing and parsing for pymavlink codecs, written out with cached structs.

``send(codec, msg)`` puts on the wire exactly the bytes ``codec.send(msg)`` would (header,
payload with trailing zeros stripped, CRC with the message's CRC_EXTRA) and updates the codec
the same way (sequence number, counters, the message's ``_msgbuf``). ``parse_buffer(codec,
data)`` returns what ``codec.parse_buffer(data)`` would for a datagram of whole, unsigned,
CRC-valid MAVLink 2 frames of known messages (every datagram of a healthy link) and leaves the
codec in the same state; anything else (a partial frame, bad CRC or prefix, MAVLink 1, a
signature, an unknown id, a codec with callbacks or buffered bytes) goes to pymavlink's own
parser, whole, so every error is reported exactly as before. The endpoint and the clients send
and receive everything through here: pymavlink's per-byte state machine and per-message
objects cost ~35 us a message, several times this. ``tests/test_wire.py`` compares bytes,
decoded fields and codec state with pymavlink's for every message the project sends.
"""

from __future__ import annotations

import operator
import socket
import struct
import threading
from collections.abc import Callable
from typing import Any

from fastcrc import crc16
from pymavlink.dialects.v20 import common as mavlink

_HEADER = struct.Struct("<BBBBBBBHB")
_HEADER_LEN = 10
_CRC = struct.Struct("<H")
_MCRF4XX = crc16.mcrf4xx

# Per message class: (getter of the wire-ordered fields, array lengths or None where there
# are no arrays, crc_extra byte, msg id), or None where the message has a text field (its own
# pack handles the encoding).
_Layout = tuple[Any, tuple[int, ...] | None, bytes, int]
_LAYOUT: dict[type, _Layout | None] = {}


def _layout(cls: type) -> _Layout | None:
    fields = tuple(cls.ordered_fieldnames)  # type: ignore[attr-defined]
    types = dict(zip(cls.fieldnames, cls.fieldtypes, strict=True))  # type: ignore[attr-defined]
    layout: _Layout | None = None
    if not any(types[f] == "char" for f in fields):
        lengths = tuple(cls.lengths)  # type: ignore[attr-defined]
        layout = (operator.attrgetter(*fields) if len(fields) > 1
                  else (lambda m, _g=operator.attrgetter(fields[0]): (_g(m),)),
                  None if all(n == 1 for n in lengths) else lengths,
                  bytes([cls.crc_extra]), cls.id)  # type: ignore[attr-defined]
    _LAYOUT[cls] = layout
    return layout


def pack(codec: Any, msg: Any) -> bytes | None:
    """The MAVLink 2 frame ``msg.pack(codec)`` would give, or None where pymavlink must pack
    it (a text field, or a signing link)."""
    cls = type(msg)
    layout = _LAYOUT[cls] if cls in _LAYOUT else _layout(cls)
    if layout is None or codec.signing.sign_outgoing:
        return None
    get, lengths, crc_extra, msg_id = layout
    values = get(msg)
    if lengths is not None:
        flat: list[Any] = []
        for v, n in zip(values, lengths, strict=True):
            if n == 1:
                flat.append(v)
            else:
                flat.extend(v)
        values = flat
    payload = msg.unpacker.pack(*values)
    body = payload.rstrip(b"\x00") or payload[:1]
    frame = _HEADER.pack(mavlink.PROTOCOL_MARKER_V2, len(body), 0, 0, codec.seq,
                         codec.srcSystem, codec.srcComponent, msg_id & 0xFFFF, msg_id >> 16) + body
    crc = _MCRF4XX(frame[1:] + crc_extra, 0xFFFF)
    buf = frame + _CRC.pack(crc)
    msg._payload = body
    msg._crc = crc
    msg._msgbuf = bytearray(buf)
    return buf


def send(codec: Any, msg: Any, force_mavlink1: bool = False) -> None:
    """``codec.send(msg)``, through ``pack`` where it can."""
    buf = None if force_mavlink1 or codec.send_callback is not None else encode(codec, msg)
    if buf is None:
        codec.send(msg, force_mavlink1=force_mavlink1)
        return
    codec.file.write(buf)


def encode(codec: Any, msg: Any) -> bytes | None:
    """The frame ``codec.send(msg)`` would write, with the codec counted as if it had been
    sent (sequence, counters), for a caller that writes several frames as one datagram; None
    (nothing counted) where pymavlink must send it itself."""
    if codec.send_callback is not None:
        return None
    buf = pack(codec, msg)
    if buf is None:
        return None
    codec.seq = (codec.seq + 1) % 256
    codec.total_packets_sent += 1
    codec.total_bytes_sent += len(buf)
    return buf


# Per message id: (class, crc_extra, unpacker, fields) for decoding, where fields gives each
# constructor argument as (index into the unpacked tuple, count, kind): kind 0 a number, 1 a
# text (NULs stripped), 2 an array (a list).
_Fields = tuple[tuple[int, int, int], ...]
_DECODE: dict[int, tuple[Any, bytes, Any, _Fields, tuple[int, ...] | None]] = {}


def _decoder(msg_id: int) -> tuple[Any, bytes, Any, _Fields, tuple[int, ...] | None] | None:
    """Build (and remember) the decoding entry of ``msg_id``; None for an unknown id."""
    cls = mavlink.mavlink_map.get(msg_id)
    if cls is None:
        return None
    lengths = list(cls.lengths)
    types = dict(zip(cls.fieldnames, cls.fieldtypes, strict=True))
    wire_types = [types[f] for f in cls.ordered_fieldnames]
    fields = []
    for order in cls.orders:
        tip = sum(lengths[:order])
        kind = 1 if wire_types[order] == "char" else (0 if lengths[order] == 1 else 2)
        fields.append((tip, lengths[order], kind))
    simple = (tuple(f[0] for f in fields) if all(f[2] == 0 for f in fields) else None)
    entry = (cls, bytes((cls.crc_extra,)), cls.unpacker, tuple(fields), simple)
    _DECODE[msg_id] = entry
    return entry


def _decode_all(data: bytes) -> list[Any] | None:
    """Every frame of ``data`` decoded as pymavlink's ``decode`` would, or None at the first
    thing that is not a whole, unsigned, valid MAVLink 2 frame of a known message."""
    out: list[Any] = []
    i = 0
    n = len(data)
    unpack_header = _HEADER.unpack_from
    header = mavlink.MAVLink_header
    while i < n:
        if n - i < _HEADER_LEN + 2 or data[i] != mavlink.PROTOCOL_MARKER_V2:
            return None
        _, mlen, incompat, compat, seq, src_sys, src_comp, id_low, id_high = unpack_header(
            data, i)
        end = i + _HEADER_LEN + mlen + 2
        if incompat != 0 or end > n:
            return None
        msg_id = id_low | (id_high << 16)
        dec = _DECODE.get(msg_id) or _decoder(msg_id)
        if dec is None:
            return None
        cls, crc_extra, unpacker, fields, simple = dec
        frame = data[i:end]
        crc = frame[-2] | (frame[-1] << 8)
        if _MCRF4XX(frame[1:-2] + crc_extra, 0xFFFF) != crc:
            return None
        payload = frame[_HEADER_LEN:-2]
        size = unpacker.size
        if len(payload) < size:
            payload += bytes(size - len(payload))
        t = unpacker.unpack(payload[:size])
        if simple is not None:
            args: list[Any] = [t[k] for k in simple]
        else:
            args = []
            for tip, count, kind in fields:
                if kind == 0:
                    args.append(t[tip])
                elif kind == 1 or isinstance(t[tip], bytes):  # pymavlink's test, too
                    args.append(t[tip].rstrip(b"\x00"))
                else:
                    args.append(list(t[tip:tip + count]))
        try:
            m = cls(*args)
        except Exception:  # noqa: BLE001 - pymavlink reports it; let it
            return None
        m._signed = False
        buf = bytearray(frame)
        m._msgbuf = buf
        m._payload = buf[6:-2]
        m._crc = crc
        m._header = header(msg_id, incompat, compat, mlen, seq, src_sys, src_comp)
        out.append(m)
        i = end
    return out


def parse_buffer(codec: Any, data: bytes) -> list[Any] | None:
    """``codec.parse_buffer(data)``, decoded here where the datagram allows (see above)."""
    if (not data or codec.buf_len() != 0 or not codec.robust_parsing
            or codec.callback is not None or codec.signing.secret_key is not None):
        return codec.parse_buffer(data)
    msgs = _decode_all(bytes(data))
    if msgs is None:
        return codec.parse_buffer(data)
    codec.total_bytes_received += len(data)
    codec.total_packets_received += len(msgs)
    codec.buf = bytearray()
    codec.buf_index = 0
    codec.expected_length = mavlink.HEADER_LEN_V2 + 2
    codec.have_prefix_error = False
    return msgs


def receive_datagrams(sock_of: Callable[[], socket.socket | None], stop: threading.Event,
                      on_messages: Callable[[list[Any], Any], None],
                      on_bad_datagram: Callable[[], None] | None = None) -> None:
    """A UDP receive loop for the project's MAVLink clients and components: until ``stop`` is
    set or the socket (``sock_of()``, re-read each time, None when closed) fails, every
    datagram's messages go to ``on_messages(msgs, sender_address)``; a datagram the parser
    chokes on resets the parser, is reported to ``on_bad_datagram`` and never stops the loop.
    The socket needs a timeout, so that ``stop`` is seen."""
    codec = mavlink.MAVLink(None)
    codec.robust_parsing = True
    while not stop.is_set():
        sock = sock_of()
        if sock is None:
            return
        try:
            data, addr = sock.recvfrom(65536)
        except TimeoutError:
            continue
        except OSError:
            return
        try:
            msgs = parse_buffer(codec, data) or []
        except Exception:  # noqa: BLE001 - a bad datagram must not stop the receiver
            if on_bad_datagram is not None:
                on_bad_datagram()
            codec = mavlink.MAVLink(None)
            codec.robust_parsing = True
            continue
        on_messages(msgs, addr)


def start_socket_threads(loops: tuple[Callable[[], None], ...], prefix: str,
                         threads: list[threading.Thread]) -> None:
    """Start each of ``loops`` (a socket's receive and periodic loops) as a daemon thread
    named ``prefix-<loop>``, appended to ``threads`` for ``stop_socket_threads``."""
    for loop in loops:
        t = threading.Thread(target=loop, daemon=True, name=f"{prefix}-{loop.__name__}")
        t.start()
        threads.append(t)


def stop_socket_threads(stop: threading.Event, threads: list[threading.Thread],
                        sock: socket.socket | None) -> None:
    """Stop what ``start_socket_threads`` started: set ``stop``, join the threads (1 s each),
    close ``sock``; the caller drops its reference to the socket."""
    stop.set()
    for t in threads:
        t.join(timeout=1.0)
    if sock is not None:
        sock.close()
