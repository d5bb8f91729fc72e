"""The streams PX4 serves beyond the core telemetry, each built as PX4's mavlink stream of that
name builds it [src/modules/mavlink/streams/*.hpp], and the standard modes protocol
(AVAILABLE_MODES, CURRENT_MODE, AVAILABLE_MODES_MONITOR; MAVLink's development dialect, as PX4
builds it).

Every builder takes the endpoint, the link's codec and the simulated time and returns a
message (or None when there is nothing to say yet). The endpoint schedules them by the link's
stream rates (``STREAM_RATES_HZ``) and serves each on REQUEST_MESSAGE.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from pymavlink.dialects.v20 import common as mavlink
from pymavlink.dialects.v20 import development as dev

from autopilot_emulator import telemetry
from autopilot_emulator.messages import (
    FRAME_BODY_NED,
    IGNORE_AX,
    IGNORE_AY,
    IGNORE_AZ,
    IGNORE_PX,
    IGNORE_PY,
    IGNORE_PZ,
    IGNORE_VX,
    IGNORE_VY,
    IGNORE_VZ,
    IGNORE_YAW,
    IGNORE_YAW_RATE,
    NavState,
)
from sim_bridge.frames import euler_from_quat, heading_to_ned, quat_from_euler, wrap_pi

if TYPE_CHECKING:
    from autopilot_emulator.mavlink_endpoint import Endpoint

NAN = float("nan")

STREAM_IDS: dict[str, int] = {
    "ALTITUDE": mavlink.MAVLINK_MSG_ID_ALTITUDE,
    "ATTITUDE_TARGET": mavlink.MAVLINK_MSG_ID_ATTITUDE_TARGET,
    "POSITION_TARGET_LOCAL_NED": mavlink.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED,
    "POSITION_TARGET_GLOBAL_INT": mavlink.MAVLINK_MSG_ID_POSITION_TARGET_GLOBAL_INT,
    "NAV_CONTROLLER_OUTPUT": mavlink.MAVLINK_MSG_ID_NAV_CONTROLLER_OUTPUT,
    "ODOMETRY": mavlink.MAVLINK_MSG_ID_ODOMETRY,
    "TIMESYNC": mavlink.MAVLINK_MSG_ID_TIMESYNC,
    "SYSTEM_TIME": mavlink.MAVLINK_MSG_ID_SYSTEM_TIME,
    "SERVO_OUTPUT_RAW": mavlink.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW,
    "CURRENT_MODE": dev.MAVLINK_MSG_ID_CURRENT_MODE,
    "AVAILABLE_MODES_MONITOR": dev.MAVLINK_MSG_ID_AVAILABLE_MODES_MONITOR,
    "VIBRATION": mavlink.MAVLINK_MSG_ID_VIBRATION,
    "GPS_GLOBAL_ORIGIN": mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN,
}
"""The streams of this module by name; AVAILABLE_MODES is served on request only (PX4)."""

# Default rates in Hz, per link profile [PX4 mavlink_main.cpp configure_streams_to_default:
# MAVLINK_MODE_NORMAL (the GCS link), _ONBOARD, _ONBOARD_LOW_BANDWIDTH]; absent: on request.
STREAM_RATES_HZ: dict[str, dict[str, float]] = {
    "gcs": {
        "ALTITUDE": 1.0, "ATTITUDE_TARGET": 2.0, "POSITION_TARGET_LOCAL_NED": 1.0,
        "POSITION_TARGET_GLOBAL_INT": 1.0, "NAV_CONTROLLER_OUTPUT": 1.0,
        "SERVO_OUTPUT_RAW": 1.0, "SYSTEM_TIME": 1.0, "CURRENT_MODE": 0.5,
        "VIBRATION": 0.1, "GPS_GLOBAL_ORIGIN": 0.1,
    },
    "onboard": {
        "ALTITUDE": 10.0, "ATTITUDE_TARGET": 10.0, "POSITION_TARGET_LOCAL_NED": 10.0,
        "POSITION_TARGET_GLOBAL_INT": 10.0, "NAV_CONTROLLER_OUTPUT": 10.0, "ODOMETRY": 30.0,
        "SERVO_OUTPUT_RAW": 10.0, "SYSTEM_TIME": 1.0, "TIMESYNC": 10.0, "CURRENT_MODE": 0.5,
        "VIBRATION": 0.5, "GPS_GLOBAL_ORIGIN": 0.1,
    },
    "onboard_low_bandwidth": {
        "ALTITUDE": 10.0, "ODOMETRY": 30.0, "SYSTEM_TIME": 1.0, "TIMESYNC": 10.0,
        "CURRENT_MODE": 0.5, "GPS_GLOBAL_ORIGIN": 0.1,
    },
}
ONBOARD_LOW_BANDWIDTH_RATES_HZ: dict[str, float] = {
    "HEARTBEAT": 1.0, "SYS_STATUS": 5.0, "EXTENDED_SYS_STATE": 1.0,
    "ATTITUDE_QUATERNION": 50.0, "LOCAL_POSITION_NED": 30.0, "GLOBAL_POSITION_INT": 10.0,
    "GPS_RAW_INT": 1.0, "HOME_POSITION": 0.5, "BATTERY_STATUS": 0.5, "ESTIMATOR_STATUS": 1.0,
}
"""The core streams of PX4's ONBOARD_LOW_BANDWIDTH mode (a companion on a slow link)."""
GCS_SITL_RATES_HZ: dict[str, float] = {
    "ATTITUDE": 50.0, "ATTITUDE_QUATERNION": 50.0, "LOCAL_POSITION_NED": 50.0,
    "GLOBAL_POSITION_INT": 50.0,
}
"""PX4 SITL's rcS raises these on the GCS link (``mavlink stream -r 50 -s ... -u 14556``
lines of px4-rc.mavlink): the ``gcs_sitl`` profile is ``gcs`` with them."""

# Standard modes [PX4 mode_util::getStandardModeFromNavState, modes list of
# mavlink_main / AVAILABLE_MODES stream]; MAV_STANDARD_MODE (development.xml).
STANDARD_MODES: dict[NavState, int] = {
    NavState.POSCTL: dev.MAV_STANDARD_MODE_POSITION_HOLD,
    NavState.ORBIT: dev.MAV_STANDARD_MODE_ORBIT,
    NavState.ALTCTL: dev.MAV_STANDARD_MODE_ALTITUDE_HOLD,
    NavState.AUTO_RTL: dev.MAV_STANDARD_MODE_SAFE_RECOVERY,
    NavState.AUTO_LAND: dev.MAV_STANDARD_MODE_LAND,
    NavState.AUTO_TAKEOFF: dev.MAV_STANDARD_MODE_TAKEOFF,
    NavState.AUTO_MISSION: dev.MAV_STANDARD_MODE_MISSION,
}
AVAILABLE: tuple[NavState, ...] = (
    NavState.MANUAL, NavState.STABILIZED, NavState.ALTCTL, NavState.POSCTL,
    NavState.POSCTL_SLOW, NavState.ACRO, NavState.ORBIT, NavState.OFFBOARD,
    NavState.AUTO_TAKEOFF, NavState.AUTO_MISSION, NavState.AUTO_LOITER, NavState.AUTO_RTL,
    NavState.AUTO_LAND)
"""The modes AVAILABLE_MODES lists, in PX4's nav-state order of those flown here."""
MODE_NAMES: dict[NavState, str] = {
    NavState.MANUAL: "Manual", NavState.STABILIZED: "Stabilized", NavState.ALTCTL: "Altitude",
    NavState.POSCTL: "Position", NavState.POSCTL_SLOW: "Position Slow",
    NavState.ACRO: "Acro", NavState.ORBIT: "Orbit", NavState.OFFBOARD: "Offboard",
    NavState.AUTO_TAKEOFF: "Takeoff",
    NavState.AUTO_MISSION: "Mission", NavState.AUTO_LOITER: "Hold",
    NavState.AUTO_RTL: "Return", NavState.AUTO_LAND: "Land"}
"""AVAILABLE_MODES.mode_name (PX4's mode names, as QGC shows them)."""
NOT_USER_SELECTABLE = {NavState.ORBIT: dev.MAV_MODE_PROPERTY_NOT_USER_SELECTABLE}
"""PX4 marks modes entered by their command only (orbit: DO_ORBIT) not user selectable."""
AVAILABLE_MODES_SEQ = 1
"""AVAILABLE_MODES_MONITOR.seq: the mode set never changes at run time here."""


def standard_mode(state: NavState) -> int:
    return STANDARD_MODES.get(state, dev.MAV_STANDARD_MODE_NON_STANDARD)


def state_from_standard_mode(mode: int) -> NavState | None:
    for state, m in STANDARD_MODES.items():
        if m == mode:
            return state
    return None


def available_modes(ep: Endpoint, codec: Any, index: int) -> Any:
    """AVAILABLE_MODES of mode ``index`` (1-based, as the protocol counts)."""
    state = AVAILABLE[index - 1]
    return dev.MAVLink_available_modes_message(
        len(AVAILABLE), index, standard_mode(state), state.custom_mode,
        NOT_USER_SELECTABLE.get(state, 0), MODE_NAMES[state].encode())


def _altitude(ep: Endpoint, codec: Any, now: float) -> Any:
    n, e, d = ep.state.read_position_velocity()[:3]
    origin = ep.commander.origin
    home_down = telemetry.home_down(ep)
    amsl = origin.alt_m - d
    return codec.altitude_encode(_us(now), amsl, amsl, home_down - d, -d, NAN, NAN)


def _attitude_target(ep: Endpoint, codec: Any, now: float) -> Any:
    ap = ep.autopilot
    q = ap.q_sp
    rates = _rates_sp(ep)
    return codec.attitude_target_encode(_ms(now), 0, list(q), rates[0], rates[1], rates[2],
                                        min(max(ap.thrust, 0.0), 1.0))


def _rates_sp(ep: Endpoint) -> tuple[float, float, float]:
    ap = ep.autopilot
    c = ap._c
    if c is not None:
        r = c.state()["rates_sp"]
        return float(r[0]), float(r[1]), float(r[2])
    return ap.rates_sp


def setpoint_ned(ep: Endpoint) -> tuple[tuple[float, ...], tuple[float, ...],
                                        tuple[float, ...], float, float, bool]:
    """(pos, vel, acc, yaw, yawspeed, valid) of the position loop's setpoint now: the offboard
    setpoint in OFFBOARD (NED), else the commander's last mode setpoint; NaN for free axes."""
    cmd = ep.commander
    if cmd.nav_state is NavState.OFFBOARD and cmd._offboard_sp is not None:
        sp = cmd._offboard_sp
        m = sp.type_mask
        pos = (NAN if m & IGNORE_PX else sp.x, NAN if m & IGNORE_PY else sp.y,
               NAN if m & IGNORE_PZ else sp.z)
        vel = (NAN if m & IGNORE_VX else sp.vx, NAN if m & IGNORE_VY else sp.vy,
               NAN if m & IGNORE_VZ else sp.vz)
        acc = (NAN if m & IGNORE_AX else sp.afx, NAN if m & IGNORE_AY else sp.afy,
               NAN if m & IGNORE_AZ else sp.afz)
        if sp.frame == FRAME_BODY_NED:
            yaw_now = cmd.est.yaw
            pos = (NAN, NAN, NAN)
            vn, ve = heading_to_ned(vel[0], vel[1], yaw_now)
            an, ae = heading_to_ned(acc[0], acc[1], yaw_now)
            vel, acc = (vn, ve, vel[2]), (an, ae, acc[2])
        yaw = cmd._yaw_sp
        yawspeed = NAN if m & IGNORE_YAW_RATE else sp.yaw_rate
        if m & IGNORE_YAW and m & IGNORE_YAW_RATE:
            yaw = NAN
        return pos, vel, acc, yaw, yawspeed, True
    last = ep.autopilot.last_setpoint
    if last is None or last.kind != "position":
        return (NAN,) * 3, (NAN,) * 3, (NAN,) * 3, NAN, NAN, False
    return last.pos, last.vel, last.acc, last.yaw, last.yawspeed, True


def _type_mask(pos: tuple[float, ...], vel: tuple[float, ...], acc: tuple[float, ...],
               yaw: float, yawspeed: float) -> int:
    mask = 0
    for bits, vals in (((IGNORE_PX, IGNORE_PY, IGNORE_PZ), pos),
                       ((IGNORE_VX, IGNORE_VY, IGNORE_VZ), vel),
                       ((IGNORE_AX, IGNORE_AY, IGNORE_AZ), acc)):
        for bit, v in zip(bits, vals, strict=True):
            if math.isnan(v):
                mask |= bit
    if math.isnan(yaw):
        mask |= IGNORE_YAW
    if math.isnan(yawspeed):
        mask |= IGNORE_YAW_RATE
    return mask


def _z(v: float) -> float:
    return 0.0 if math.isnan(v) else v


def _position_target_local_ned(ep: Endpoint, codec: Any, now: float) -> Any:
    pos, vel, acc, yaw, ys, valid = setpoint_ned(ep)
    if not valid:
        return None
    mask = _type_mask(pos, vel, acc, yaw, ys)
    return codec.position_target_local_ned_encode(
        _ms(now), mavlink.MAV_FRAME_LOCAL_NED, mask, *map(_z, pos), *map(_z, vel),
        *map(_z, acc), _z(yaw), _z(ys))


def _position_target_global_int(ep: Endpoint, codec: Any, now: float) -> Any:
    pos, vel, acc, yaw, ys, valid = setpoint_ned(ep)
    if not valid:
        return None
    mask = _type_mask(pos, vel, acc, yaw, ys)
    cur = ep.state.read_position_velocity()
    n = cur[0] if math.isnan(pos[0]) else pos[0]
    e = cur[1] if math.isnan(pos[1]) else pos[1]
    d = cur[2] if math.isnan(pos[2]) else pos[2]
    lat, lon, alt = ep.commander.origin.geodetic_from_ned(n, e, d)
    return codec.position_target_global_int_encode(
        _ms(now), mavlink.MAV_FRAME_GLOBAL_INT, mask, int(round(lat * 1e7)),
        int(round(lon * 1e7)), alt, *map(_z, vel), *map(_z, acc), _z(yaw), _z(ys))


def _nav_controller_output(ep: Endpoint, codec: Any, now: float) -> Any:
    """PX4's multicopter NAV_CONTROLLER_OUTPUT: the attitude setpoint, the bearing and distance
    to the current target, the altitude error."""
    ap, cmd = ep.autopilot, ep.commander
    roll, pitch, yaw = euler_from_quat(ap.q_sp)
    n, e, d = ep.state.read_position_velocity()[:3]
    target = cmd._goto.end if cmd._goto is not None else cmd._hold
    bearing, dist, alt_err = 0, 0, 0.0
    if target is not None and not math.isnan(target[0]):
        dn, de = target[0] - n, target[1] - e
        dist = min(int(round(math.hypot(dn, de))), 65535)
        bearing = int(round(math.degrees(math.atan2(de, dn))))
    if target is not None and not math.isnan(target[2]):
        alt_err = d - target[2]
    return codec.nav_controller_output_encode(
        math.degrees(roll), math.degrees(pitch), int(round(math.degrees(wrap_pi(yaw)))),
        bearing, dist, alt_err, 0.0, 0.0)


def _odometry(ep: Endpoint, codec: Any, now: float) -> Any:
    """ODOMETRY: pose in LOCAL_NED, velocity in BODY_FRD (PX4's stream), covariances unknown."""
    n, e, d, vn, ve, vd = ep.state.read_position_velocity()
    roll, pitch, yaw = ep.state.read_euler()
    p, q, r = ep.state.read_rates()
    quat = quat_from_euler(roll, pitch, wrap_pi(yaw))
    # NED -> body: the transpose of the body-to-NED rotation of quat.
    w, x, y, z = quat
    rot = ((1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
           (2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
           (2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)))
    vb = tuple(rot[0][i] * vn + rot[1][i] * ve + rot[2][i] * vd for i in range(3))
    cov = [NAN] + [0.0] * 20
    return codec.odometry_encode(
        _us(now), mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_BODY_FRD, n, e, d, list(quat),
        vb[0], vb[1], vb[2], p, q, r, cov, cov, 0, mavlink.MAV_ESTIMATOR_TYPE_AUTOPILOT,
        100 if ep.autopilot.estimator is None else 0)


def _timesync(ep: Endpoint, codec: Any, now: float) -> Any:
    """A TIMESYNC request (tc1 0) with our simulated time in ns, as PX4 sends them."""
    return codec.timesync_encode(0, int(round(now * 1e9)))


def _system_time(ep: Endpoint, codec: Any, now: float) -> Any:
    """SYSTEM_TIME: no UNIX time (the simulation reads no wall clock: 0, as PX4 without a GPS
    time), the time since boot."""
    return codec.system_time_encode(0, _ms(now))


def _servo_output_raw(ep: Endpoint, codec: Any, now: float) -> Any:
    """The four ESC commands as PWM (PX4's default 1000-2000 us range); 0 while disarmed."""
    u = getattr(ep.truth, "motor_commands", (0.0, 0.0, 0.0, 0.0))
    if not ep.commander.armed:
        pwm = [0, 0, 0, 0]
    else:
        pwm = [int(round(1000.0 + 1000.0 * min(max(v, 0.0), 1.0))) for v in u]
    return codec.servo_output_raw_encode(_us(now) & 0xFFFFFFFF, 0, *pwm, 0, 0, 0, 0,
                                         0, 0, 0, 0, 0, 0, 0, 0)


def _current_mode(ep: Endpoint, codec: Any, now: float) -> Any:
    state = ep.commander.nav_state
    return dev.MAVLink_current_mode_message(standard_mode(state), state.custom_mode,
                                            ep.commander.intended_mode.custom_mode)


def _available_modes_monitor(ep: Endpoint, codec: Any, now: float) -> Any:
    return dev.MAVLink_available_modes_monitor_message(AVAILABLE_MODES_SEQ)


def _vibration(ep: Endpoint, codec: Any, now: float) -> Any:
    """No vibration is simulated (rigid airframe, no motor imbalance): 0 m/s^2, no clipping."""
    return codec.vibration_encode(_us(now), 0.0, 0.0, 0.0, 0, 0, 0)


def _gps_global_origin(ep: Endpoint, codec: Any, now: float) -> Any:
    o = ep.commander.origin
    return codec.gps_global_origin_encode(int(round(o.lat_deg * 1e7)),
                                          int(round(o.lon_deg * 1e7)),
                                          int(round(o.alt_m * 1000.0)), _us(now))


BUILDERS: dict[str, Callable[[Endpoint, Any, float], Any]] = {
    "ALTITUDE": _altitude,
    "ATTITUDE_TARGET": _attitude_target,
    "POSITION_TARGET_LOCAL_NED": _position_target_local_ned,
    "POSITION_TARGET_GLOBAL_INT": _position_target_global_int,
    "NAV_CONTROLLER_OUTPUT": _nav_controller_output,
    "ODOMETRY": _odometry,
    "TIMESYNC": _timesync,
    "SYSTEM_TIME": _system_time,
    "SERVO_OUTPUT_RAW": _servo_output_raw,
    "CURRENT_MODE": _current_mode,
    "AVAILABLE_MODES_MONITOR": _available_modes_monitor,
    "VIBRATION": _vibration,
    "GPS_GLOBAL_ORIGIN": _gps_global_origin,
}


def _us(t: float) -> int:
    return int(round(t * 1e6))


def _ms(t: float) -> int:
    return int(round(t * 1e3)) & 0xFFFFFFFF
