"""A minimal MAVLink client over a transport: what a scripted pilot, a test or the training
env uses to talk to an ``Endpoint`` in-process (the same encoded frames as over UDP)."""

from __future__ import annotations

import math
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

from autopilot_emulator import wire
from autopilot_emulator.link import COMPID
from autopilot_emulator.messages import PositionTarget
from autopilot_emulator.transports import Transport

GCS_SYSID = 255
"""QGroundControl's default system id."""
GCS_COMPID = mavlink.MAV_COMP_ID_MISSIONPLANNER
"""Component id 190, what QGC and MAVSDK use."""


class MavClient:
    """Encodes messages to a vehicle and decodes what it sends back."""

    def __init__(self, transport: Transport, target_system: int = 1, sysid: int = GCS_SYSID,
                 compid: int = GCS_COMPID) -> None:
        self.transport = transport
        self.target_system = target_system
        self.codec = mavlink.MAVLink(self, srcSystem=sysid, srcComponent=compid)
        self.codec.robust_parsing = True
        self.received: list[Any] = []

    def write(self, buf: bytes) -> None:
        """pymavlink's file interface: one encoded frame, one datagram."""
        self.transport.write(buf)

    def send(self, msg: Any, mavlink1: bool = False) -> None:
        wire.send(self.codec, msg, force_mavlink1=mavlink1)

    def command(self, command: int, *params: float, target_system: int | None = None) -> None:
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        self.send(self.codec.command_long_encode(
            self.target_system if target_system is None else target_system, COMPID, command, 0,
            *p))

    def heartbeat(self) -> None:
        self.send(self.codec.heartbeat_encode(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID,
                                              0, 0, mavlink.MAV_STATE_ACTIVE))

    def setpoint(self, sp: PositionTarget, time_boot_ms: int = 0) -> None:
        self.send(self.codec.set_position_target_local_ned_encode(
            time_boot_ms, self.target_system, COMPID, sp.frame, sp.type_mask, sp.x, sp.y, sp.z,
            sp.vx, sp.vy, sp.vz, sp.afx, sp.afy, sp.afz, sp.yaw, sp.yaw_rate))

    def manual(self, x: int, y: int, z: int, r: int, buttons: int = 0) -> None:
        self.send(self.codec.manual_control_encode(self.target_system, x, y, z, r, buttons))

    def set_mode_px4(self, main: int, sub: int = 0) -> None:
        self.command(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                     main, sub)

    def takeoff(self, altitude_amsl_m: float = math.nan) -> None:
        self.command(mavlink.MAV_CMD_NAV_TAKEOFF, *([math.nan] * 6), altitude_amsl_m)

    def recv(self) -> list[Any]:
        """Decode everything that has arrived; also appended to ``received``."""
        out: list[Any] = []
        while True:
            data = self.transport.read()
            if not data:
                break
            msgs = wire.parse_buffer(self.codec, data)
            if msgs:
                out.extend(m for m in msgs if m.get_type() != "BAD_DATA")
        self.received.extend(out)
        return out
