"""Offboard setpoint and manual-control messages, decoded as PX4's mavlink_receiver decodes
them and handed to the commander (``SetpointReceiver``, one per endpoint):
SET_POSITION_TARGET_LOCAL_NED, SET_ATTITUDE_TARGET (MAVSDK attitude offboard),
SET_POSITION_TARGET_GLOBAL_INT (MAVSDK global-position offboard) and MANUAL_CONTROL.

A global target becomes a LOCAL_NED ``PositionTarget`` through the vehicle's local origin
(PX4 projects it with its global/local reference), so it flies exactly as a local one (and on
the compiled OFFBOARD tick). Each decoder returns the setpoint or a reason it is refused.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

from autopilot_emulator.commander import AttitudeTarget, Commander
from autopilot_emulator.messages import (
    DENIED,
    FRAME_LOCAL_NED,
    IGNORE_PX,
    IGNORE_PY,
    IGNORE_PZ,
    ManualControl,
    PositionTarget,
    Result,
)

NAN = float("nan")
# ATTITUDE_TARGET_TYPEMASK bits.
IGNORE_ROLL_RATE = mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE
IGNORE_PITCH_RATE = mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE
IGNORE_YAW_RATE = mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE
THRUST_BODY_SET = 32
"""ATTITUDE_TARGET_TYPEMASK_THRUST_BODY_SET (not in this pymavlink's common dialect)."""
IGNORE_THROTTLE = mavlink.ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE
IGNORE_ATTITUDE = mavlink.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE

GLOBAL_FRAMES = (mavlink.MAV_FRAME_GLOBAL_INT, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)
"""SET_POSITION_TARGET_GLOBAL_INT frames taken: altitude AMSL, or above home. PX4's third,
GLOBAL_TERRAIN_ALT_INT, needs a distance sensor this airframe does not have."""


def attitude_target(msg: Any) -> tuple[AttitudeTarget | None, str]:
    """SET_ATTITUDE_TARGET -> ``AttitudeTarget``. PX4: with the attitude in use, the body yaw
    rate (unless ignored) is its feed-forward and the roll/pitch rates are not used; with
    ATTITUDE_IGNORE the three body rates go to the rate loop; thrust is the normalised
    collective (0..1) unless THROTTLE_IGNORE; thrust_body only with THRUST_BODY_SET."""
    m = int(msg.type_mask)
    rates = None
    if m & IGNORE_ATTITUDE:
        # PX4: body rates for the rate controller, which needs all three.
        if m & (IGNORE_ROLL_RATE | IGNORE_PITCH_RATE | IGNORE_YAW_RATE):
            return None, ("ATTITUDE_IGNORE with a body rate ignored: a rate setpoint needs "
                          "roll, pitch and yaw rates")
        rates = (float(msg.body_roll_rate), float(msg.body_pitch_rate),
                 float(msg.body_yaw_rate))
    if m & THRUST_BODY_SET:
        tb = msg.thrust_body
        if abs(tb[0]) > 1e-6 or abs(tb[1]) > 1e-6:
            return None, "thrust_body x/y: a multicopter takes only z"
        thrust = -float(tb[2])
    elif m & IGNORE_THROTTLE:
        return None, "THROTTLE_IGNORE: a multicopter needs the thrust"
    else:
        thrust = float(msg.thrust)
    yaw_rate = NAN if m & IGNORE_YAW_RATE else float(msg.body_yaw_rate)
    q = tuple(float(v) for v in msg.q)
    return AttitudeTarget((q[0], q[1], q[2], q[3]), thrust, yaw_rate, rates), ""


def global_position_target(msg: Any, cmd: Commander) -> tuple[PositionTarget | None, str]:
    """SET_POSITION_TARGET_GLOBAL_INT -> a LOCAL_NED ``PositionTarget`` (the same type_mask:
    velocity, acceleration and yaw fields are NED already)."""
    frame = int(msg.coordinate_frame)
    if frame not in GLOBAL_FRAMES:
        return None, (f"SET_POSITION_TARGET_GLOBAL_INT frame {frame} not supported "
                      "(GLOBAL_INT=5, GLOBAL_RELATIVE_ALT_INT=6)")
    m = int(msg.type_mask)
    x = y = z = 0.0
    if not m & (IGNORE_PX | IGNORE_PY):
        lat, lon = msg.lat_int * 1e-7, msg.lon_int * 1e-7
        if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
            return None, f"latitude {lat} / longitude {lon} out of range"
        x, y, _ = cmd.origin.ned_from_geodetic(lat, lon, cmd.origin.alt_m)
    elif (m & IGNORE_PX) != (m & IGNORE_PY) >> 1:
        return None, "latitude and longitude must be used together"
    if not m & IGNORE_PZ:
        alt = float(msg.alt)
        if not math.isfinite(alt):
            return None, f"altitude {alt} is not finite"
        if frame == mavlink.MAV_FRAME_GLOBAL_INT:
            z = cmd.origin.alt_m - alt
        else:
            z = (cmd.home.down_m if cmd.home is not None else 0.0) - alt
    sp = PositionTarget(FRAME_LOCAL_NED, m, x, y, z, msg.vx, msg.vy, msg.vz, msg.afx, msg.afy,
                        msg.afz, msg.yaw, msg.yaw_rate)
    return sp, ""


class SetpointReceiver:
    """SET_POSITION_TARGET_LOCAL_NED / _GLOBAL_INT, SET_ATTITUDE_TARGET and MANUAL_CONTROL of
    one endpoint, handed to its commander. ``for_us(sysid, compid)`` checks (and counts) the
    addressing, ``reject(result, reason, cause)`` reports a refusal, ``count(cause)`` counts
    one the commander refused (it says why itself), ``clock()`` is the simulated time."""

    def __init__(self, commander: Commander, for_us: Callable[..., bool],
                 reject: Callable[[int, str, str], Result], count: Callable[[str], None],
                 clock: Callable[[], float]) -> None:
        self.commander = commander
        self._for_us = for_us
        self._reject = reject
        self._count = count
        self._clock = clock

    def _hand_over(self, decoded: Any, reason: str, what: str,
                   submit: Callable[[Any, float], Any]) -> None:
        """A decoded setpoint to the commander (``submit``), or its decoding's refusal."""
        if decoded is None:
            self.commander.counters.setpoints_rejected += 1
            self._reject(DENIED, f"{what} rejected: {reason}", "bad_setpoint")
        elif not submit(decoded, self._clock()).accepted:
            self._count("bad_setpoint")

    def on_attitude_target(self, link: Any, msg: Any) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            return
        target, reason = attitude_target(msg)
        self._hand_over(target, reason, "SET_ATTITUDE_TARGET",
                        self.commander.set_attitude_target)

    def on_global_target(self, link: Any, msg: Any) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            return
        sp, reason = global_position_target(msg, self.commander)
        self._hand_over(sp, reason, "Offboard setpoint", self.commander.set_position_target)

    def on_position_target(self, link: Any, msg: Any) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            return
        sp = PositionTarget(msg.coordinate_frame, msg.type_mask, msg.x, msg.y, msg.z,
                            msg.vx, msg.vy, msg.vz, msg.afx, msg.afy, msg.afz, msg.yaw,
                            msg.yaw_rate)
        if not self.commander.set_position_target(sp, self._clock()).accepted:
            self._count("bad_setpoint")

    def on_manual_control(self, link: Any, msg: Any) -> None:
        if not self._for_us(msg.target):
            return
        mc = ManualControl(msg.x, msg.y, msg.z, msg.r, msg.buttons)
        if not self.commander.set_manual_control(mc, self._clock()).accepted:
            self._count("bad_manual_control")
