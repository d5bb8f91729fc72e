"""The station's MAVLink side: a ground station like QGroundControl (sysid 255, compid 190).

It listens on a UDP port of its own; the bridge's endpoint sends to it as it sends to QGC on
14550 (a ``udpout`` link with the GCS profile) and the station answers to the address the
vehicle's frames come from. Everything the page asks for (sticks, arming, modes) leaves here
as MAVLink (MANUAL_CONTROL, COMMAND_LONG): there is no other way into the simulation. The
HUD's mode, arming, altitude, speed and battery come back from the vehicle's telemetry.
"""

from __future__ import annotations

import socket
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from autopilot_emulator import wire
from autopilot_emulator.mavlink_client import GCS_COMPID, GCS_SYSID, MavClient
from autopilot_emulator.messages import NavState

HEARTBEAT_PERIOD_S = 1.0
"""A ground station's own HEARTBEAT, as QGC sends it."""
STREAM_RATES_HZ = {mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 20.0,
                   mavlink.MAVLINK_MSG_ID_VFR_HUD: 10.0}
"""Rates the station asks of its link (SET_MESSAGE_INTERVAL) for a live HUD."""


@dataclass
class Telemetry:
    """What the vehicle last said about itself (the HUD's MAVLink half)."""

    mode: str = "?"
    armed: bool = False
    alt_m: float = 0.0
    """VFR_HUD altitude (AMSL), m."""
    rel_alt_m: float = 0.0
    """GLOBAL_POSITION_INT relative altitude (above home), m."""
    groundspeed_m_s: float = 0.0
    climb_m_s: float = 0.0
    vel_ned_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """GLOBAL_POSITION_INT velocity, m/s."""
    heading_deg: float = 0.0
    battery_pct: int = -1
    failsafe_text: str = ""
    last_heartbeat_s: float = -1.0
    """time.monotonic() of the vehicle's last HEARTBEAT (-1: never)."""
    statustext: deque[str] = field(default_factory=lambda: deque(maxlen=8))


class StationLink:
    """UDP MAVLink client of the vehicle (sysid 1); ``open`` binds, ``close`` stops it."""

    def __init__(self, host: str = "127.0.0.1", target_system: int = 1) -> None:
        self.host = host
        self.target_system = target_system
        self.telemetry = Telemetry()
        self.manual_sent = 0
        self.manual_sent_at: deque[float] = deque(maxlen=500)
        """time.monotonic() of the last MANUAL_CONTROL sends (their rate in wall time)."""
        self.on_manual: Callable[[int, int, int, int], None] | None = None
        """Called with each MANUAL_CONTROL sent (the episode's stick log)."""
        self.acks: deque[tuple[int, int]] = deque(maxlen=32)
        """(command, result) of the last COMMAND_ACKs."""
        self._sock: socket.socket | None = None
        self._peer: tuple[str, int] | None = None
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._client = MavClient(self, target_system=target_system, sysid=GCS_SYSID,
                                 compid=GCS_COMPID)

    # -- transport for MavClient ------------------------------------------------------------
    def write(self, data: bytes) -> None:
        sock, peer = self._sock, self._peer
        if sock is None or peer is None:
            return  # no vehicle heard yet: nothing to send to (as QGC before a HEARTBEAT)
        try:
            sock.sendto(data, peer)
        except OSError:
            pass

    def read(self) -> bytes:
        return b""  # the receive thread reads the socket

    # -- life cycle --------------------------------------------------------------------------
    def open(self) -> int:
        """Bind the socket and start the receive and heartbeat threads; returns the port."""
        self._sock = sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.bind((self.host, 0))
        sock.settimeout(0.1)
        wire.start_socket_threads((self._receive_loop, self._heartbeat_loop), "station",
                                  self._threads)
        return self.port

    @property
    def port(self) -> int:
        assert self._sock is not None
        return int(self._sock.getsockname()[1])

    @property
    def url(self) -> str:
        """The bridge link that sends to this station."""
        return f"udpout:{self.host}:{self.port}"

    def close(self) -> None:
        wire.stop_socket_threads(self._stop, self._threads, self._sock)
        self._sock = None

    # -- sending -------------------------------------------------------------------------------
    def send_manual(self, x: int, y: int, z: int, r: int) -> None:
        """MANUAL_CONTROL in PX4's ranges: x pitch, y roll, r yaw -1000..1000, z 0..1000."""
        with self._lock:
            self._client.manual(x, y, z, r)
            self.manual_sent += 1
            self.manual_sent_at.append(time.monotonic())
        cb = self.on_manual
        if cb is not None:
            cb(x, y, z, r)

    def command(self, command: int, *params: float) -> None:
        with self._lock:
            self._client.command(command, *params)

    def set_mode(self, state: NavState) -> None:
        main, sub = state.value
        self.command(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                     main, sub)

    def arm(self, arm: bool = True) -> None:
        self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0 if arm else 0.0)

    # -- threads -------------------------------------------------------------------------------
    def _heartbeat_loop(self) -> None:
        while not self._stop.wait(HEARTBEAT_PERIOD_S):
            with self._lock:
                self._client.heartbeat()

    def _receive_loop(self) -> None:
        wire.receive_datagrams(lambda: self._sock, self._stop, self._on_datagram)

    def _on_datagram(self, msgs: list[Any], addr: Any) -> None:
        for msg in msgs:
            if msg.get_srcSystem() != self.target_system:
                continue
            if msg.get_srcComponent() == mavlink.MAV_COMP_ID_AUTOPILOT1 and addr != self._peer:
                self._peer = addr  # answer where the autopilot's frames come from
                for mid, hz in STREAM_RATES_HZ.items():
                    self.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mid, 1e6 / hz)
            self._on_message(msg)

    def _on_message(self, msg: Any) -> None:
        t = self.telemetry
        kind = msg.get_type()
        if kind == "HEARTBEAT":
            if msg.get_srcComponent() != mavlink.MAV_COMP_ID_AUTOPILOT1:
                return
            t.mode = mavutil.interpret_px4_mode(msg.base_mode, msg.custom_mode)
            t.armed = bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
            t.last_heartbeat_s = time.monotonic()
        elif kind == "VFR_HUD":
            t.alt_m = float(msg.alt)
            t.groundspeed_m_s = float(msg.groundspeed)
            t.climb_m_s = float(msg.climb)
            t.heading_deg = float(msg.heading)
        elif kind == "GLOBAL_POSITION_INT":
            t.rel_alt_m = msg.relative_alt / 1000.0
            t.vel_ned_m_s = (msg.vx / 100.0, msg.vy / 100.0, msg.vz / 100.0)
        elif kind == "SYS_STATUS":
            t.battery_pct = int(msg.battery_remaining)
        elif kind == "STATUSTEXT":
            text = str(msg.text)
            t.statustext.append(text)
            if text.startswith("Failsafe:"):
                t.failsafe_text = text
        elif kind == "COMMAND_ACK":
            self.acks.append((int(msg.command), int(msg.result)))
