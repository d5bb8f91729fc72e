"""Record the .tlog fixtures of tests/data: three MAVLink sessions flown in lockstep.

    .venv/bin/python tests/data/record_fixtures.py [OUT_DIR]

- ``offboard.tlog``: an offboard companion (sysid 1 compid 191 would be PX4's; here a
  GCS-style 255/190 client): arm, NAV_TAKEOFF (AUTO.TAKEOFF -> AUTO.LOITER), a 1 s setpoint
  stream, OFFBOARD, a velocity square with yaw along each edge (set_velocity_ned style, mask
  0x9C7), two body-frame legs with yaw rate (set_velocity_body style, mask 0x5C7), NAV_LAND,
  auto-disarm.
- ``manual.tlog``: a ground station's virtual joystick (MANUAL_CONTROL at 25 Hz): POSCTL,
  arm, climb, fly forward, STABILIZED, back to POSCTL, descend, land, disarm.
- ``bad_input.tlog``: a session full of bad input (random bytes, bad CRC, truncated frames,
  unknown ids, NaN/inf and out-of-range fields, another sysid, refused commands) next to a
  few good MAVLink 1 and 2 frames; nothing of it may move the drone.

Every session runs ``sim_bridge.bridge.SimLoop`` (the bridge's own stepping code) with the
client on an in-memory link, tlog timestamps from ``FIXED_EPOCH_US`` plus simulated time, so
recording twice gives the same bytes. Each function returns the endpoint for inspection.
"""

from __future__ import annotations

import math
import struct
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from autopilot_emulator.mavlink_client import MavClient
from autopilot_emulator.mavlink_endpoint import Endpoint
from autopilot_emulator.messages import PositionTarget
from autopilot_emulator.tlog import TlogWriter
from autopilot_emulator.transports import MemoryLink
from sim_bridge.bridge import SimLoop, build_scenario

HERE = Path(__file__).resolve().parent
ARM = mavlink.MAV_CMD_COMPONENT_ARM_DISARM
SETPOINT_HZ = 20.0
"""MAVSDK's offboard resend rate, Hz."""
MANUAL_HZ = 25.0
"""QGC virtual joystick rate, Hz."""


class Session:
    """One vehicle, one in-memory link, one scripted client, one tlog."""

    def __init__(self, path: Path, profile: str = "gcs") -> None:
        self.tlog = TlogWriter.create(path)
        self.loop = SimLoop(build_scenario("hover"), self.tlog)
        self.ep: Endpoint = self.loop.endpoint(1)
        self.link = MemoryLink()
        self.ep.add_link(self.link.vehicle, profile)
        self.client = MavClient(self.link.client)
        self.sim = self.loop.sim
        self.setpoint: PositionTarget | None = None
        self.sticks: tuple[int, int, int, int] | None = None
        self._hz = self.sim.physics_hz

    def _every(self, hz: float) -> bool:
        return self.sim.steps % int(round(self._hz / hz)) == 0

    def fly(self, seconds: float, extra: Callable[[float], None] | None = None) -> None:
        """Run with the client's periodic traffic: heartbeat 1 Hz, setpoints, sticks."""
        def each(now: float) -> None:
            c = self.client
            if self._every(1.0):
                c.heartbeat()
            if self.setpoint is not None and self._every(SETPOINT_HZ):
                c.setpoint(self.setpoint, int(round(now * 1e3)))
            if self.sticks is not None and self._every(MANUAL_HZ):
                c.manual(*self.sticks)
            if extra is not None:
                extra(now)
            c.recv()
        self.loop.run(seconds, each)

    def close(self) -> Endpoint:
        self.client.recv()
        self.loop.close()
        return self.ep


def record_offboard(path: Path) -> Endpoint:
    s = Session(path)
    c = s.client
    c.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
              100_000)
    s.fly(1.0)
    c.command(ARM, 1.0)
    c.takeoff()
    s.fly(8.0)
    s.setpoint = PositionTarget.velocity_ned(0.0, 0.0, 0.0, yaw=0.0)
    s.fly(1.5)
    c.set_mode_px4(6)
    speed = 2.0
    for heading_deg, (vn, ve) in ((0, (speed, 0.0)), (90, (0.0, speed)), (180, (-speed, 0.0)),
                                  (270, (0.0, -speed))):
        yaw = math.radians(heading_deg)
        s.setpoint = PositionTarget.velocity_ned(vn, ve, 0.0, yaw=yaw)
        s.fly(5.0)
        s.setpoint = PositionTarget.velocity_ned(0.0, 0.0, 0.0, yaw=yaw)
        s.fly(1.0)
    s.setpoint = PositionTarget.velocity_body(1.5, 0.0, 0.0, yaw_rate=math.radians(30.0))
    s.fly(3.0)
    s.setpoint = PositionTarget.velocity_body(0.0, 0.0, 0.0, yaw_rate=0.0)
    s.fly(2.0)
    c.command(mavlink.MAV_CMD_NAV_LAND)
    s.setpoint = None
    s.fly(9.0)
    return s.close()


def record_manual(path: Path) -> Endpoint:
    s = Session(path)
    c = s.client
    s.sticks = (0, 0, 500, 0)
    s.fly(1.0)
    c.set_mode_px4(3)  # POSCTL
    s.fly(0.5)
    c.command(ARM, 1.0)
    s.fly(0.5)
    s.sticks = (0, 0, 850, 0)  # climb
    s.fly(3.0)
    s.sticks = (0, 0, 500, 0)  # hold
    s.fly(2.0)
    s.sticks = (600, 0, 500, 300)  # forward and yaw right
    s.fly(3.0)
    s.sticks = (0, 0, 500, 0)
    s.fly(3.0)
    s.sticks = (0, 0, 500, 0)  # centred: hover thrust in STABILIZED (MPC_THR_CURVE 0)
    c.set_mode_px4(7)
    s.fly(1.5)
    s.sticks = (0, 200, 500, 0)  # roll right a little
    s.fly(1.0)
    s.sticks = (0, 0, 500, 0)
    c.set_mode_px4(3)  # back to POSCTL: centred sticks hold
    s.fly(3.0)
    s.sticks = (0, 0, 0, 0)  # throttle down: descend at MPC_Z_VEL_MAX_DN
    s.fly(9.0)
    c.command(ARM, 0.0)
    s.fly(1.0)
    return s.close()


def bad_frames(codec: mavlink.MAVLink, rng: np.random.Generator) -> list[bytes]:
    """Datagrams of undecodable input: random bytes, bad CRC, truncated, unknown id."""
    good = bytes(codec.heartbeat_encode(6, 8, 0, 0, 4).pack(codec))
    out: list[bytes] = [rng.integers(0, 256, 40, dtype=np.uint8).tobytes() for _ in range(5)]
    for i in range(5):
        bad = bytearray(good)
        bad[-1] ^= 0x5A + i
        out.append(bytes(bad))  # bad CRC
        out.append(good[: len(good) - 3 - i])  # truncated
    # A well-formed MAVLink 2 frame with a message id the dialect does not have.
    payload = b"\x01\x02\x03"
    msgid = 0x0ABCDE
    header = struct.pack("<BBBBBBBHB", 0xFD, len(payload), 0, 0, 0, 255, 190, msgid & 0xFFFF,
                         msgid >> 16)
    out.append(header + payload + b"\x00\x00")
    return out


def record_bad_input(path: Path) -> Endpoint:
    s = Session(path)
    c = s.client
    rng = np.random.default_rng(3)
    nan, inf = math.nan, math.inf
    s.fly(1.0)
    for data in bad_frames(c.codec, rng):
        c.transport.write(data)
    s.fly(0.5)
    # Well-formed messages with bad content.
    c.setpoint(PositionTarget.velocity_ned(nan, 0.0, 0.0, yaw=0.0))
    c.setpoint(PositionTarget.velocity_ned(inf, 0.0, 0.0, yaw=0.0))
    c.setpoint(PositionTarget(frame=mavlink.MAV_FRAME_GLOBAL_INT, type_mask=0x9C7))
    c.setpoint(PositionTarget(type_mask=0x9C7 | 0x200))  # force setpoint
    c.setpoint(PositionTarget.position_ned(1e7, 0.0, -5.0))
    c.manual(5000, 0, 500, 0)
    c.manual(0, 0, -10, 0)
    c.command(ARM, nan)
    c.command(ARM, 5.0)
    c.command(mavlink.MAV_CMD_DO_SET_MODE, 1, nan, 0)
    c.command(mavlink.MAV_CMD_DO_SET_MODE, 1, 6, 0)  # OFFBOARD without a stream
    c.command(mavlink.MAV_CMD_DO_SET_MODE, 1, 42, 0)  # no such mode
    c.command(mavlink.MAV_CMD_NAV_TAKEOFF, *([nan] * 6), inf)
    c.command(mavlink.MAV_CMD_NAV_TAKEOFF)  # param7 0 m AMSL: below the ground
    c.command(mavlink.MAV_CMD_DO_FLIGHTTERMINATION, 1.0)  # unsupported here
    c.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_HEARTBEAT, 1e5)
    c.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, nan, 1e5)
    c.command(mavlink.MAV_CMD_REQUEST_MESSAGE, 9999)
    c.command(ARM, 1.0, target_system=7)  # another vehicle's: no ACK, counted
    c.send(c.codec.param_set_encode(1, 1, b"NO_SUCH_PARAM", 1.0, mavlink.MAV_PARAM_TYPE_REAL32))
    c.send(c.codec.param_set_encode(1, 1, b"MPC_XY_VEL_MAX", 500.0,
                                    mavlink.MAV_PARAM_TYPE_REAL32))
    c.send(c.codec.param_set_encode(1, 1, b"MIS_TAKEOFF_ALT", nan, mavlink.MAV_PARAM_TYPE_REAL32))
    c.send(c.codec.param_request_read_encode(1, 1, b"", 9999))
    s.fly(1.0)
    # A few good frames, MAVLink 1 among them: they are answered.
    c.send(c.codec.heartbeat_encode(6, 8, 0, 0, 4), mavlink1=True)
    c.send(c.codec.command_long_encode(1, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 0,
                                       mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0,
                                       0), mavlink1=True)
    c.send(c.codec.param_request_read_encode(1, 1, b"MIS_TAKEOFF_ALT", -1), mavlink1=True)
    s.fly(2.0)
    return s.close()


RECORDERS: dict[str, Callable[[Path], Endpoint]] = {
    "offboard.tlog": record_offboard,
    "manual.tlog": record_manual,
    "bad_input.tlog": record_bad_input,
}


def main(argv: list[str]) -> int:
    out = Path(argv[0]) if argv else HERE
    for name, record in RECORDERS.items():
        ep = record(out / name)
        print(f"{out / name}: rejected {ep.rejected.total} {ep.rejected.counts}, "
              f"acks {ep.acks}, mode {ep.commander.nav_state.px4_name}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
