"""The transports an endpoint serves MAVLink on, and the URLs that name them.

A transport moves encoded MAVLink bytes, one datagram per ``read``/``write``: ``UdpTransport``
(pymavlink ``mavutil`` udpin/udpout sockets, opened explicitly) or ``MemoryLink`` (the same
encoded frames through two in-memory queues, for training and tests). A URL may name the link
profile after a comma (``udpin:0.0.0.0:14550,gcs_sitl``); ``profile_for_url`` picks PX4's
default for it otherwise.
"""

from __future__ import annotations

import socket
from collections import deque
from typing import Any, Protocol

from autopilot_emulator.link import PROFILES

# PX4 SITL ports [PX4 rcS / px4-rc.mavlink].
PORT_ONBOARD = 14540
"""Offboard API (MAVSDK, companion) link: PX4 SITL sends to this port."""
PORT_GCS = 14550
"""Ground-station link: PX4 SITL sends to this port."""
UDP_RCVBUF_BYTES = 1 << 20
"""Socket receive buffer asked for: holds a 20,000 datagram/s burst between two polls."""


class Transport(Protocol):
    """Moves encoded MAVLink bytes; one ``read`` returns one datagram (b"" when none)."""

    def read(self) -> bytes: ...
    def write(self, data: bytes) -> None: ...
    def close(self) -> None: ...


class MemoryEnd:
    """One end of a ``MemoryLink``: writes go to the peer's inbox."""

    def __init__(self) -> None:
        self.inbox: deque[bytes] = deque()
        self.peer: MemoryEnd | None = None
        self.closed = False

    def read(self) -> bytes:
        inbox = self.inbox
        return inbox.popleft() if inbox else b""

    def pending(self) -> bool:
        """Whether a datagram waits to be read."""
        return bool(self.inbox)

    def write(self, data: bytes) -> None:
        peer = self.peer
        if peer is not None and not peer.closed:
            peer.inbox.append(bytes(data))

    def close(self) -> None:
        self.closed = True


class MemoryLink:
    """An in-process link: ``vehicle`` is the endpoint's transport, ``client`` the other end.

    Each ``write`` is one datagram of encoded MAVLink frames, exactly what UDP would carry.
    """

    def __init__(self) -> None:
        self.vehicle = MemoryEnd()
        self.client = MemoryEnd()
        self.vehicle.peer = self.client
        self.client.peer = self.vehicle


class UdpTransport:
    """pymavlink's UDP socket (``udpin:HOST:PORT`` listens, ``udpout:HOST:PORT`` sends).

    The socket is created by ``open()``, never by the constructor; a udpout socket to a
    local client is bound to 127.0.0.1 (its replies come back to it). Socket errors on write
    (nobody listening yet on a udpout port) are dropped like PX4 drops them; errors on read
    are counted in ``errors``.
    """

    def __init__(self, url: str) -> None:
        url = split_profile(url)[0]
        kind, _, address = url.partition(":")
        if kind not in ("udpin", "udpout") or address.count(":") != 1:
            raise ValueError(f"MAVLink URL {url!r}: expected udpin:HOST:PORT or udpout:HOST:PORT")
        host, port = address.split(":")
        if not port.isdigit() or not 0 < int(port) < 65536:
            raise ValueError(f"MAVLink URL {url!r}: bad port {port!r}")
        self.url = url
        self.host = host
        self.port = int(port)
        self.listen = kind == "udpin"
        self.errors = 0
        self._conn: Any = None

    def open(self) -> None:
        from pymavlink import mavutil

        self._conn = mavutil.mavudp(f"{self.host}:{self.port}", input=self.listen)
        if not self.listen:
            # Send from the loopback interface when the client is local: nothing of the
            # bridge is then reachable from outside unless a URL names another host.
            local = self.host in ("127.0.0.1", "localhost")
            self._conn.port.bind(("127.0.0.1" if local else "0.0.0.0", 0))
        try:
            self._conn.port.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, UDP_RCVBUF_BYTES)
        except OSError:
            pass  # the kernel's default buffer then; a burst may lose more datagrams

    @property
    def bound_port(self) -> int:
        """The local port of the socket (after open; useful with udpin port 0)."""
        return int(self._conn.port.getsockname()[1])

    def read(self) -> bytes:
        try:
            data = self._conn.recv()
        except OSError:
            self.errors += 1
            return b""
        return bytes(data) if data else b""

    def write(self, data: bytes) -> None:
        self._conn.write(data)

    def close(self) -> None:
        if self._conn is not None:
            self._conn.close()
            self._conn = None


def split_profile(url: str) -> tuple[str, str | None]:
    """``URL,PROFILE`` -> (URL, PROFILE); a plain URL -> (URL, None)."""
    base, sep, profile = url.partition(",")
    if sep and profile not in PROFILES:
        raise ValueError(f"MAVLink URL {url!r}: unknown link profile {profile!r} (expected one "
                         f"of {', '.join(sorted(PROFILES))})")
    return base, (profile if sep else None)


def profile_for_url(url: str) -> str:
    """PX4's link mode for a URL: ``URL,PROFILE`` names it (``gcs_sitl``: the GCS rates PX4
    SITL raises, ``onboard_low_bandwidth``, ...); else the 14540 link is "onboard", everything
    else "gcs"."""
    base, profile = split_profile(url)
    if profile is not None:
        return profile
    return "onboard" if base.rsplit(":", 1)[-1] == str(PORT_ONBOARD) else "gcs"

