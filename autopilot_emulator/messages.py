"""The command and setpoint structures the commander takes.

They mirror MAVLink messages field for field (COMMAND_LONG, SET_POSITION_TARGET_LOCAL_NED,
MANUAL_CONTROL) so that the MAVLink endpoint decodes a frame straight into one, and scripted
callers build the same thing by hand. PX4 custom-mode encoding lives here too.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink

# MAV_RESULT values the commander answers with.
ACCEPTED = mavlink.MAV_RESULT_ACCEPTED
TEMPORARILY_REJECTED = mavlink.MAV_RESULT_TEMPORARILY_REJECTED
DENIED = mavlink.MAV_RESULT_DENIED
UNSUPPORTED = mavlink.MAV_RESULT_UNSUPPORTED
FAILED = mavlink.MAV_RESULT_FAILED

FORCE_MAGIC = 21196.0
"""COMPONENT_ARM_DISARM param2 that forces arming/disarming past the checks (PX4)."""

# SET_POSITION_TARGET_LOCAL_NED type_mask ignore bits.
IGNORE_PX, IGNORE_PY, IGNORE_PZ = 0x1, 0x2, 0x4
IGNORE_VX, IGNORE_VY, IGNORE_VZ = 0x8, 0x10, 0x20
IGNORE_AX, IGNORE_AY, IGNORE_AZ = 0x40, 0x80, 0x100
FORCE_SETPOINT = 0x200
IGNORE_YAW, IGNORE_YAW_RATE = 0x400, 0x800
FRAME_LOCAL_NED = mavlink.MAV_FRAME_LOCAL_NED
FRAME_BODY_NED = mavlink.MAV_FRAME_BODY_NED

MANUAL_AXIS_UNUSED = 32767
"""MANUAL_CONTROL value (INT16_MAX) that marks an axis as not sent."""


@dataclass(frozen=True, slots=True)
class CommandLong:
    """A COMMAND_LONG (or COMMAND_INT converted to it)."""

    command: int
    params: tuple[float, float, float, float, float, float, float] = (0.0,) * 7
    source_system: int = 255
    source_component: int = 190
    confirmation: int = 0
    frame: int = -1
    """COMMAND_INT's MAV_FRAME (params 5/6 then in degrees, converted from degE7); -1 for a
    COMMAND_LONG (positions AMSL)."""


@dataclass(frozen=True, slots=True)
class PositionTarget:
    """A SET_POSITION_TARGET_LOCAL_NED; units m, m/s, m/s^2, rad, rad/s."""

    frame: int = FRAME_LOCAL_NED
    type_mask: int = 0
    x: float = 0.0
    y: float = 0.0
    z: float = 0.0
    vx: float = 0.0
    vy: float = 0.0
    vz: float = 0.0
    afx: float = 0.0
    afy: float = 0.0
    afz: float = 0.0
    yaw: float = 0.0
    yaw_rate: float = 0.0

    @classmethod
    def velocity_ned(
        cls, vn: float, ve: float, vd: float, yaw: float | None = None,
        yaw_rate: float | None = None,
    ) -> PositionTarget:
        """Velocity in LOCAL_NED with yaw (MAVSDK set_velocity_ned, mask 0x9C7) or yaw rate."""
        mask = IGNORE_PX | IGNORE_PY | IGNORE_PZ | IGNORE_AX | IGNORE_AY | IGNORE_AZ
        mask |= IGNORE_YAW if yaw is None else 0
        mask |= IGNORE_YAW_RATE if yaw_rate is None else 0
        return cls(FRAME_LOCAL_NED, mask, vx=vn, vy=ve, vz=vd, yaw=yaw or 0.0,
                   yaw_rate=yaw_rate or 0.0)

    @classmethod
    def velocity_body(
        cls, forward: float, right: float, down: float, yaw_rate: float = 0.0
    ) -> PositionTarget:
        """Velocity in BODY_NED with yaw rate (MAVSDK set_velocity_body, mask 0x5C7)."""
        mask = (IGNORE_PX | IGNORE_PY | IGNORE_PZ | IGNORE_AX | IGNORE_AY | IGNORE_AZ
                | IGNORE_YAW)
        return cls(FRAME_BODY_NED, mask, vx=forward, vy=right, vz=down, yaw_rate=yaw_rate)

    @classmethod
    def position_ned(
        cls, north: float, east: float, down: float, yaw: float | None = None,
        velocity: tuple[float, float, float] | None = None,
        accel: tuple[float, float, float] | None = None,
    ) -> PositionTarget:
        """Position in LOCAL_NED, optionally with velocity/acceleration feed-forward and yaw."""
        mask = IGNORE_YAW_RATE
        mask |= IGNORE_YAW if yaw is None else 0
        mask |= (IGNORE_VX | IGNORE_VY | IGNORE_VZ) if velocity is None else 0
        mask |= (IGNORE_AX | IGNORE_AY | IGNORE_AZ) if accel is None else 0
        v = velocity or (0.0, 0.0, 0.0)
        a = accel or (0.0, 0.0, 0.0)
        return cls(FRAME_LOCAL_NED, mask, north, east, down, v[0], v[1], v[2], a[0], a[1], a[2],
                   yaw or 0.0, 0.0)


@dataclass(frozen=True, slots=True)
class ManualControl:
    """A MANUAL_CONTROL: x pitch (forward +), y roll (right +), r yaw (right +) in
    [-1000, 1000]; z throttle in [0, 1000] (500 = centre)."""

    x: int = 0
    y: int = 0
    z: int = 500
    r: int = 0
    buttons: int = 0


@dataclass(frozen=True, slots=True)
class Result:
    """Outcome of a command or setpoint: a MAV_RESULT and, when not accepted, the reason."""

    result: int
    reason: str = ""

    @property
    def accepted(self) -> bool:
        return self.result == ACCEPTED


# PX4 custom modes [commander/px4_custom_mode.h].
MAIN_MANUAL, MAIN_ALTCTL, MAIN_POSCTL, MAIN_AUTO, MAIN_ACRO, MAIN_OFFBOARD, MAIN_STABILIZED = (
    1, 2, 3, 4, 5, 6, 7)
SUB_AUTO_READY, SUB_AUTO_TAKEOFF, SUB_AUTO_LOITER, SUB_AUTO_MISSION, SUB_AUTO_RTL, \
    SUB_AUTO_LAND = 1, 2, 3, 4, 5, 6
SUB_POSCTL_POSCTL, SUB_POSCTL_ORBIT, SUB_POSCTL_SLOW = 0, 1, 2


class NavState(enum.Enum):
    """The flight modes this autopilot flies, with their PX4 (main, sub) mode numbers."""

    MANUAL = (MAIN_MANUAL, 0)
    STABILIZED = (MAIN_STABILIZED, 0)
    ALTCTL = (MAIN_ALTCTL, 0)
    POSCTL = (MAIN_POSCTL, SUB_POSCTL_POSCTL)
    POSCTL_SLOW = (MAIN_POSCTL, SUB_POSCTL_SLOW)
    """Position mode at the MC_SLOW_DEF_* limits (PX4 NAVIGATION_STATE_POSITION_SLOW)."""
    ORBIT = (MAIN_POSCTL, SUB_POSCTL_ORBIT)
    """MAV_CMD_DO_ORBIT (PX4 NAVIGATION_STATE_ORBIT, reported as POSCTL / ORBIT)."""
    ACRO = (MAIN_ACRO, 0)
    OFFBOARD = (MAIN_OFFBOARD, 0)
    AUTO_TAKEOFF = (MAIN_AUTO, SUB_AUTO_TAKEOFF)
    AUTO_LOITER = (MAIN_AUTO, SUB_AUTO_LOITER)
    AUTO_MISSION = (MAIN_AUTO, SUB_AUTO_MISSION)
    AUTO_RTL = (MAIN_AUTO, SUB_AUTO_RTL)
    AUTO_LAND = (MAIN_AUTO, SUB_AUTO_LAND)

    @property
    def custom_mode(self) -> int:
        """HEARTBEAT custom_mode: main mode in bits 16-23, sub mode in bits 24-31."""
        main, sub = self.value
        return (main << 16) | (sub << 24)

    @property
    def px4_name(self) -> str:
        """The name ``pymavlink.mavutil.interpret_px4_mode`` gives this mode."""
        return _PX4_NAMES[self]

    @property
    def is_manual(self) -> bool:
        """Modes flown from MANUAL_CONTROL sticks."""
        return self in (NavState.MANUAL, NavState.STABILIZED, NavState.ALTCTL, NavState.POSCTL,
                        NavState.POSCTL_SLOW, NavState.ACRO)

    @property
    def is_auto(self) -> bool:
        return self.value[0] == MAIN_AUTO

    @classmethod
    def from_px4(cls, main: int, sub: int) -> NavState | None:
        """The mode of a DO_SET_MODE (main, sub) pair, or None when not flown here (PX4's
        Commander: AUTO with sub-mode 0 is AUTO.MISSION; POSCTL's sub-modes other than
        POSCTL_SLOW, ORBIT among them, select POSCTL; other main modes ignore the sub-mode)."""
        if main == MAIN_AUTO and sub == 0:
            sub = SUB_AUTO_MISSION
        elif main == MAIN_POSCTL:
            sub = SUB_POSCTL_SLOW if sub == SUB_POSCTL_SLOW else SUB_POSCTL_POSCTL
        elif main != MAIN_AUTO:
            sub = 0
        return cls._value2member_map_.get((main, sub))  # type: ignore[return-value]

    @classmethod
    def from_custom_mode(cls, custom_mode: int) -> NavState | None:
        main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
        state = cls._value2member_map_.get((main, sub))
        return state if state is not None else cls.from_px4(main, sub)  # type: ignore[return-value]


_PX4_NAMES = {
    NavState.MANUAL: "MANUAL",
    NavState.STABILIZED: "STABILIZED",
    NavState.ALTCTL: "ALTCTL",
    NavState.POSCTL: "POSCTL",
    NavState.POSCTL_SLOW: "POSCTL",
    NavState.ORBIT: "POSCTL",
    NavState.ACRO: "ACRO",
    NavState.OFFBOARD: "OFFBOARD",
    NavState.AUTO_TAKEOFF: "TAKEOFF",
    NavState.AUTO_LOITER: "LOITER",
    NavState.AUTO_MISSION: "MISSION",
    NavState.AUTO_RTL: "RTL",
    NavState.AUTO_LAND: "LAND",
}


class LandedState(enum.IntEnum):
    """EXTENDED_SYS_STATE.landed_state (MAV_LANDED_STATE)."""

    ON_GROUND = 1
    IN_AIR = 2
    TAKEOFF = 3
    LANDING = 4
