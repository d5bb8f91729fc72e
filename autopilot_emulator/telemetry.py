"""The core telemetry of an endpoint: HEARTBEAT, SYS_STATUS, attitude, position, GPS, battery,
estimator and sensor streams, each built as PX4's mavlink stream of that name builds it, and
AUTOPILOT_VERSION.

Every builder takes the endpoint, the link's codec and the simulated time and returns a
message (or None when there is nothing to say yet), as the builders of ``streams`` do; the
endpoint schedules both sets by the link's stream rates and serves each on REQUEST_MESSAGE.
Positions and velocities come from the endpoint's navigation source (the estimate, or the
truth of a vehicle on truth); GPS_RAW_INT, HIGHRES_IMU and SCALED_PRESSURE report the sensors.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from pymavlink.dialects.v20 import common as mavlink

from autopilot_emulator.messages import NavState
from sim_bridge.battery import AMP_SECONDS_PER_MAH
from sim_bridge.frames import quat_from_euler, wrap_pi

if TYPE_CHECKING:
    from autopilot_emulator.mavlink_endpoint import Endpoint

# BATTERY_STATUS / SYS_STATUS report the power module (the simulated pack, sim_bridge/battery.py).
BATTERY_STATUS_CELLS = 10
"""Cells in BATTERY_STATUS.voltages; cells 11-14 go to voltages_ext."""
UNKNOWN_MV = 65535
"""MAVLink: a voltage (mV, uint16) not measured."""
BATTERY_TEMPERATURE_UNKNOWN = 32767
"""MAVLink: temperature (cdegC, int16) not measured."""
CHARGE_STATES = (mavlink.MAV_BATTERY_CHARGE_STATE_OK, mavlink.MAV_BATTERY_CHARGE_STATE_LOW,
                 mavlink.MAV_BATTERY_CHARGE_STATE_CRITICAL,
                 mavlink.MAV_BATTERY_CHARGE_STATE_EMERGENCY)
"""MAV_BATTERY_CHARGE_STATE by the commander's battery level (OK, LOW, CRITICAL, EMERGENCY)."""

# GPS_RAW_INT of a vehicle on truth (``ideal``): an exact 3D fix, 1 cm accuracy claimed.
GPS_FIX_TYPE = mavlink.GPS_FIX_TYPE_3D_FIX
GPS_SATELLITES = 12
GPS_HDOP_X100 = 80
"""GPS_RAW_INT eph/epv carry HDOP/VDOP x 100 (PX4 does); the accuracy in metres goes in
h_acc/v_acc (mm). Satellite geometry of a clear sky: HDOP 0.8, VDOP 1.2."""
GPS_VDOP_X100 = 120
NO_ACCURACY = 0xFFFFFFFF
"""GPS_RAW_INT h_acc / v_acc / vel_acc without a fix (mm): no accuracy to claim."""
GPS_LOST_S = 1.0
"""GPS_RAW_INT reports no fix when the receiver sent nothing for this long, s."""
STANDARD_PRESSURE_HPA = 1013.25

FLIGHT_SW_VERSION = (1 << 24) | (15 << 16) | (0 << 8) | 0xFF
"""AUTOPILOT_VERSION.flight_sw_version: PX4 v1.15.0 release (type byte 255 = official)."""
CAPABILITIES = (
    mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT
    | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
)
"""AUTOPILOT_VERSION.capabilities (the subset PX4 announces that this emulator serves)."""

# SYS_STATUS sensor bits reported present, enabled and (unless failing) healthy.
_S = mavlink
SENSORS = (
    _S.MAV_SYS_STATUS_SENSOR_3D_GYRO | _S.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | _S.MAV_SYS_STATUS_SENSOR_3D_MAG | _S.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | _S.MAV_SYS_STATUS_SENSOR_GPS | _S.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | _S.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION | _S.MAV_SYS_STATUS_SENSOR_YAW_POSITION
    | _S.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL | _S.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    | _S.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS | _S.MAV_SYS_STATUS_AHRS
    | _S.MAV_SYS_STATUS_SENSOR_BATTERY | _S.MAV_SYS_STATUS_PREARM_CHECK
)
_SENSOR_BITS = {
    "gyro": _S.MAV_SYS_STATUS_SENSOR_3D_GYRO, "accel": _S.MAV_SYS_STATUS_SENSOR_3D_ACCEL,
    "mag": _S.MAV_SYS_STATUS_SENSOR_3D_MAG, "baro": _S.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE,
    "gps": _S.MAV_SYS_STATUS_SENSOR_GPS}
HEALTH_EXTRA = _S.MAV_SYS_STATUS_GEOFENCE
"""Health bits reported without the sensor being present: the geofence, healthy unless
breached (MAVProxy's fence module reads a missing health bit as a breach)."""
ESTIMATOR_FLAGS_OK = (
    mavlink.ESTIMATOR_ATTITUDE | mavlink.ESTIMATOR_VELOCITY_HORIZ
    | mavlink.ESTIMATOR_VELOCITY_VERT | mavlink.ESTIMATOR_POS_HORIZ_REL
    | mavlink.ESTIMATOR_POS_HORIZ_ABS | mavlink.ESTIMATOR_POS_VERT_ABS
    | mavlink.ESTIMATOR_PRED_POS_HORIZ_REL | mavlink.ESTIMATOR_PRED_POS_HORIZ_ABS)
"""ESTIMATOR_STATUS flags of a healthy solution with GPS."""


def heartbeat_fields(ep: Endpoint) -> tuple[int, int, int]:
    """(base_mode, custom_mode, system_status) as PX4 reports them."""
    cmd = ep.commander
    state = cmd.nav_state
    base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    if cmd.armed:
        base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    if state.is_manual:
        base |= mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
        if state is not NavState.MANUAL:
            base |= mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
    elif state.is_auto or state in (NavState.OFFBOARD, NavState.ORBIT):
        base |= (mavlink.MAV_MODE_FLAG_AUTO_ENABLED | mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
                 | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED)
    if cmd.crashed is not None:
        status = mavlink.MAV_STATE_EMERGENCY
    elif cmd.failsafe is not None and cmd.armed:
        status = mavlink.MAV_STATE_CRITICAL
    elif cmd.armed:
        status = mavlink.MAV_STATE_ACTIVE
    else:
        status = mavlink.MAV_STATE_STANDBY
    return base, state.custom_mode, status


def _heartbeat(ep: Endpoint, codec: Any, now: float) -> Any:
    base, custom, status = heartbeat_fields(ep)
    return codec.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4,
                                  base, custom, status)


def _sys_status(ep: Endpoint, codec: Any, now: float) -> Any:
    cmd = ep.commander
    health = SENSORS | HEALTH_EXTRA
    if cmd.geofence_breached:
        health &= ~_S.MAV_SYS_STATUS_GEOFENCE
    if cmd.crashed is not None:
        health = 0
    elif cmd.arming_check(now):
        health &= ~mavlink.MAV_SYS_STATUS_PREARM_CHECK
    health &= ~_sensor_faults(ep)
    bat = ep.autopilot.read_power()
    if bat is None:
        mv, ca, pct = UNKNOWN_MV, -1, -1
    else:
        mv = min(int(round(bat.voltage_v * 1000.0)), UNKNOWN_MV - 1)
        ca = min(int(round(bat.current_a * 100.0)), 32767)
        pct = int(round(bat.remaining * 100.0))
    return codec.sys_status_encode(SENSORS, SENSORS, health, 0, mv, ca, pct, 0, 0, 0, 0, 0,
                                   0)


def _sensor_faults(ep: Endpoint) -> int:
    """SYS_STATUS health bits of failed sensors and of a lost position solution."""
    s = ep.autopilot.sensors
    if s is None:
        return 0
    bits = 0
    for unit, bit in _SENSOR_BITS.items():
        if s.faults[unit] != "ok":
            bits |= bit
    ekf = ep.autopilot.estimator
    if ekf is not None and not ekf.status.horizontal_valid:
        bits |= mavlink.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL | mavlink.MAV_SYS_STATUS_AHRS
    return bits


def _extended_sys_state(ep: Endpoint, codec: Any, now: float) -> Any:
    return codec.extended_sys_state_encode(mavlink.MAV_VTOL_STATE_UNDEFINED,
                                           int(ep.commander.landed_state))


def _attitude(ep: Endpoint, codec: Any, now: float) -> Any:
    roll, pitch, yaw = ep.state.read_euler()
    p, q, r = ep.state.read_rates()
    return codec.attitude_encode(time_boot_ms(now), roll, pitch, wrap_pi(yaw), p, q, r)


def _attitude_quaternion(ep: Endpoint, codec: Any, now: float) -> Any:
    roll, pitch, yaw = ep.state.read_euler()
    p, q, r = ep.state.read_rates()
    w, x, y, z = quat_from_euler(roll, pitch, wrap_pi(yaw))
    return codec.attitude_quaternion_encode(time_boot_ms(now), w, x, y, z, p, q, r)


def _local_position_ned(ep: Endpoint, codec: Any, now: float) -> Any:
    n, e, d, vn, ve, vd = ep.state.read_position_velocity()
    return codec.local_position_ned_encode(time_boot_ms(now), n, e, d, vn, ve, vd)


def _geo(ep: Endpoint, n: float, e: float, d: float) -> tuple[int, int, int]:
    lat, lon, alt = ep.commander.origin.geodetic_from_ned(n, e, d)
    return int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000.0))


def home_down(ep: Endpoint) -> float:
    """Down of home (0 before home is set), m: what relative altitudes are measured from."""
    home = ep.commander.home
    return home.down_m if home is not None else 0.0


def _global_position_int(ep: Endpoint, codec: Any, now: float) -> Any:
    n, e, d, vn, ve, vd = ep.state.read_position_velocity()
    lat, lon, alt = _geo(ep, n, e, d)
    rel = int(round((home_down(ep) - d) * 1000.0))
    hdg = int(round(math.degrees(ep.state.read_euler()[2]) * 100.0)) % 36000
    return codec.global_position_int_encode(
        time_boot_ms(now), lat, lon, alt, rel, _i16(vn * 100.0), _i16(ve * 100.0),
        _i16(vd * 100.0), hdg)


def _gps_raw_int(ep: Endpoint, codec: Any, now: float) -> Any:
    """The receiver's latest fix (its own error, delay and accuracy), not the estimate;
    on truth, the true position with a 1 cm accuracy."""
    sensors = ep.autopilot.sensors
    hdop, vdop = GPS_HDOP_X100, GPS_VDOP_X100
    if sensors is None:
        n, e, d, vn, ve, vd = ep.truth.read_position_velocity()
        fix, h_acc, v_acc, vel_acc, sats = GPS_FIX_TYPE, 10, 10, 10, GPS_SATELLITES
    else:
        g = sensors.last_gps
        if g is None:
            return codec.gps_raw_int_encode(time_us(now), mavlink.GPS_FIX_TYPE_NO_FIX, 0, 0, 0,
                                            65535, 65535, 65535, 65535, 0, 0, NO_ACCURACY,
                                            NO_ACCURACY, NO_ACCURACY)
        n, e, d, vn, ve, vd = g
        prof = sensors.profile
        fresh = now - sensors.gps_time_s - sensors.gps_delay_s <= GPS_LOST_S
        fix = GPS_FIX_TYPE if fresh else mavlink.GPS_FIX_TYPE_NO_FIX
        h_acc = int(round(prof.gps_eph_m * 1000.0)) if fresh else NO_ACCURACY
        v_acc = int(round(prof.gps_epv_m * 1000.0)) if fresh else NO_ACCURACY
        vel_acc = (max(10, int(round(prof.gps_vel_noise_h_m_s * 1000.0))) if fresh
                   else NO_ACCURACY)
        sats = prof.gps_satellites if fresh else 0
        if not fresh:
            hdop = vdop = 65535
    lat, lon, alt = _geo(ep, n, e, d)
    vel = min(int(round(math.hypot(vn, ve) * 100.0)), 65534)
    cog = int(round(math.degrees(math.atan2(ve, vn)) * 100.0)) % 36000 if vel > 10 else 65535
    return codec.gps_raw_int_encode(time_us(now), fix, lat, lon, alt, hdop, vdop, vel, cog, sats,
                                    0, h_acc, v_acc, vel_acc)


def _estimator_status(ep: Endpoint, codec: Any, now: float) -> Any:
    ekf = ep.autopilot.estimator
    if ekf is None:  # truth: every solution valid, exact
        return codec.estimator_status_encode(time_us(now), ESTIMATOR_FLAGS_OK, 0, 0, 0, 0, 0, 0,
                                             0.0, 0.0)
    st = ekf.status
    flags = 0
    if ekf.initialised:
        flags |= mavlink.ESTIMATOR_ATTITUDE
        if st.vertical_valid:
            flags |= (mavlink.ESTIMATOR_VELOCITY_VERT | mavlink.ESTIMATOR_POS_VERT_ABS
                      | mavlink.ESTIMATOR_PRED_POS_HORIZ_REL)
        if st.horizontal_valid:
            flags |= (mavlink.ESTIMATOR_VELOCITY_HORIZ | mavlink.ESTIMATOR_POS_HORIZ_REL
                      | mavlink.ESTIMATOR_POS_HORIZ_ABS | mavlink.ESTIMATOR_PRED_POS_HORIZ_ABS)
    if ep.autopilot.sensors.faults["gps"] != "ok":
        flags |= mavlink.ESTIMATOR_GPS_GLITCH
    return codec.estimator_status_encode(
        time_us(now), flags, float(st.vel_test_ratio), float(st.pos_horiz_test_ratio),
        float(st.pos_vert_test_ratio), float(st.mag_test_ratio), 0.0, 0.0,
        float(st.pos_horiz_accuracy_m), float(st.pos_vert_accuracy_m))


def _highres_imu(ep: Endpoint, codec: Any, now: float) -> Any:
    """The IMU, baro and mag as the autopilot reads them (true values on truth)."""
    s = ep.autopilot.sensors
    if s is None:
        st = ep.truth.state()  # type: ignore[attr-defined]
        acc, gyr = st.specific_force_frd_m_s2, st.rates_frd_rad_s
        mag = (math.nan, math.nan, math.nan)
        alt = -st.position_ned_m[2]
    else:
        k = 1.0 / s.tick_s
        acc = (s.dvel_body[0] * k, s.dvel_body[1] * k, s.dvel_body[2] * k)
        gyr = s.gyro
        mag = s.last_mag_gauss or (math.nan, math.nan, math.nan)
        alt = s.last_baro_alt_m if s.last_baro_alt_m is not None else math.nan
    alt_amsl = ep.commander.origin.alt_m + alt
    return codec.highres_imu_encode(time_us(now), *acc, *gyr, *mag, _pressure_hpa(alt_amsl),
                                    0.0, alt_amsl, 20.0, 0x1FFF)


def _scaled_pressure(ep: Endpoint, codec: Any, now: float) -> Any:
    s = ep.autopilot.sensors
    if s is None:
        alt = -ep.truth.read_position_velocity()[2]
    elif s.last_baro_alt_m is None:
        return None
    else:
        alt = s.last_baro_alt_m
    return codec.scaled_pressure_encode(
        time_boot_ms(now), _pressure_hpa(ep.commander.origin.alt_m + alt), 0.0, 2000)


def _home_position(ep: Endpoint, codec: Any, now: float) -> Any:
    home = ep.commander.home
    if home is None:
        # PX4 sets home on the ground before arming; here it is where the vehicle stands.
        n, e, d = ep.state.read_position_velocity()[:3]
        yaw = wrap_pi(ep.state.read_euler()[2])
    else:
        n, e, d, yaw = home.north_m, home.east_m, home.down_m, home.yaw_rad
    lat, lon, alt = _geo(ep, n, e, d)
    q = quat_from_euler(0.0, 0.0, yaw)
    return codec.home_position_encode(lat, lon, alt, n, e, d, q, 0.0, 0.0, 0.0, time_us(now))


def _vfr_hud(ep: Endpoint, codec: Any, now: float) -> Any:
    n, e, d, vn, ve, vd = ep.state.read_position_velocity()
    ground = math.hypot(vn, ve)
    heading = int(round(math.degrees(ep.state.read_euler()[2]))) % 360
    alt = ep.commander.origin.alt_m - d
    throttle = int(round(min(max(ep.autopilot.thrust, 0.0), 1.0) * 100.0))
    return codec.vfr_hud_encode(ground, ground, heading, throttle, alt, -vd)


def _battery_status(ep: Endpoint, codec: Any, now: float) -> Any:
    bat = ep.autopilot.read_power()
    if bat is None:
        return codec.battery_status_encode(
            0, mavlink.MAV_BATTERY_FUNCTION_ALL, mavlink.MAV_BATTERY_TYPE_LIPO,
            BATTERY_TEMPERATURE_UNKNOWN, [UNKNOWN_MV] * BATTERY_STATUS_CELLS, -1, -1, -1, -1)
    # No per-cell sensing: every cell reads the pack's average, as PX4 reports it then.
    n = bat.n_cells
    cell_mv = min(int(round(bat.voltage_v / n * 1000.0)), UNKNOWN_MV - 1)
    cells = [cell_mv] * min(n, BATTERY_STATUS_CELLS) + [UNKNOWN_MV] * max(
        0, BATTERY_STATUS_CELLS - n)
    ext = [cell_mv] * max(0, min(n - BATTERY_STATUS_CELLS, 4)) + [0] * 4
    left_as = bat.remaining * bat.capacity_mah * AMP_SECONDS_PER_MAH
    time_s = int(left_as / bat.current_a) if bat.current_a > 0.0 else 0
    state = CHARGE_STATES[ep.commander.battery_level(bat.remaining)]
    return codec.battery_status_encode(
        0, mavlink.MAV_BATTERY_FUNCTION_ALL, mavlink.MAV_BATTERY_TYPE_LIPO,
        BATTERY_TEMPERATURE_UNKNOWN, cells, min(int(round(bat.current_a * 100.0)), 32767),
        int(round(bat.discharged_mah)), -1, int(round(bat.remaining * 100.0)), time_s,
        state, ext[:4])


def autopilot_version(ep: Endpoint, codec: Any) -> Any:
    """AUTOPILOT_VERSION (served on request: REQUEST_MESSAGE, REQUEST_AUTOPILOT_CAPABILITIES)."""
    uid = 0x4344_0000_0000_0000 | ep.sysid  # "CD" + sysid
    return codec.autopilot_version_encode(
        CAPABILITIES, FLIGHT_SW_VERSION, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, uid)


BUILDERS: dict[str, Callable[[Endpoint, Any, float], Any]] = {
    "HEARTBEAT": _heartbeat,
    "SYS_STATUS": _sys_status,
    "EXTENDED_SYS_STATE": _extended_sys_state,
    "ATTITUDE": _attitude,
    "ATTITUDE_QUATERNION": _attitude_quaternion,
    "LOCAL_POSITION_NED": _local_position_ned,
    "GLOBAL_POSITION_INT": _global_position_int,
    "GPS_RAW_INT": _gps_raw_int,
    "HOME_POSITION": _home_position,
    "VFR_HUD": _vfr_hud,
    "BATTERY_STATUS": _battery_status,
    "ESTIMATOR_STATUS": _estimator_status,
    "HIGHRES_IMU": _highres_imu,
    "SCALED_PRESSURE": _scaled_pressure,
}


def _pressure_hpa(alt_amsl_m: float) -> float:
    """ISA static pressure at an altitude above mean sea level, hPa."""
    return STANDARD_PRESSURE_HPA * (1.0 - 2.25577e-5 * alt_amsl_m) ** 5.25588


def time_us(t: float) -> int:
    """Simulated time in microseconds (time_usec fields, the stream schedule)."""
    return int(round(t * 1e6))


def time_boot_ms(t: float) -> int:
    """Simulated time in milliseconds, as uint32 (time_boot_ms fields)."""
    return int(round(t * 1e3)) & 0xFFFFFFFF


def _i16(v: float) -> int:
    return max(-32767, min(32767, int(round(v))))
