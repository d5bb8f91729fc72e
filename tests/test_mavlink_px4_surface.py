"""The PX4 surface a ground station meets first, in process over the endpoint's encoded frames
(pymavlink codecs on both ends, MAVLink's development dialect on the client so that the
standard modes messages decode): every stream on request and by interval, the standard modes
protocol, the guided commands (positions checked), attitude and global-position offboard, the
set-mode, arm and takeoff semantics, and the clear rejections of bad input."""

from __future__ import annotations

import math
from typing import Any

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink
from pymavlink.dialects.v20 import development as dev

from autopilot_emulator import streams
from autopilot_emulator.link import PROFILES, STREAM_IDS
from autopilot_emulator.messages import FORCE_MAGIC, NavState
from autopilot_emulator.transports import UdpTransport, profile_for_url
from sim_bridge.frames import quat_from_euler
from tests.mavlink_helpers import ARM, Rig, of_type, texts

ACCEPTED, DENIED = mavlink.MAV_RESULT_ACCEPTED, mavlink.MAV_RESULT_DENIED
T_REJ, UNSUP = mavlink.MAV_RESULT_TEMPORARILY_REJECTED, mavlink.MAV_RESULT_UNSUPPORTED
NAN = math.nan
REQUEST = mavlink.MAV_CMD_REQUEST_MESSAGE
INTERVAL = mavlink.MAV_CMD_SET_MESSAGE_INTERVAL


def dev_rig(profile: str = "gcs") -> Rig:
    """A Rig whose client decodes the development dialect (CURRENT_MODE, AVAILABLE_MODES)."""
    r = Rig(profile)
    c = r.client
    c.codec = dev.MAVLink(c, srcSystem=255, srcComponent=190)
    c.codec.robust_parsing = True
    return r


def ack_of(r: Rig, msgs: list[Any], command: int) -> int:
    acks = [res for c, res in r.acks(msgs) if c == command]
    assert len(acks) == 1, r.acks(msgs)
    return acks[0]


def command_int(r: Rig, command: int, frame: int, p1: float, p2: float, p3: float, p4: float,
                lat_deg: float, lon_deg: float, z: float) -> None:
    def e7(v: float) -> int:
        return 0x7FFFFFFF if math.isnan(v) else int(round(v * 1e7))
    r.client.send(r.client.codec.command_int_encode(
        1, 1, frame, command, 0, 0, p1, p2, p3, p4, e7(lat_deg), e7(lon_deg), z))


def geo(r: Rig, n: float, e: float) -> tuple[float, float]:
    lat, lon, _ = r.cmd.origin.geodetic_from_ned(n, e, 0.0)
    return lat, lon


# -- streams ------------------------------------------------------------------------------
NEW_STREAMS = ("ALTITUDE", "ATTITUDE_TARGET", "POSITION_TARGET_LOCAL_NED",
               "POSITION_TARGET_GLOBAL_INT", "NAV_CONTROLLER_OUTPUT", "ODOMETRY", "TIMESYNC",
               "SYSTEM_TIME", "SERVO_OUTPUT_RAW", "CURRENT_MODE", "AVAILABLE_MODES_MONITOR",
               "VIBRATION", "GPS_GLOBAL_ORIGIN")


def test_every_stream_answers_request_message_and_set_message_interval() -> None:
    r = dev_rig("quiet")
    r.takeoff()
    assert set(NEW_STREAMS) <= set(STREAM_IDS)
    names = [n for n in STREAM_IDS if n != "HEARTBEAT"]
    for name in names:
        mid = STREAM_IDS[name]
        r.client.command(REQUEST, mid)
        got = r.run(0.1)
        assert ack_of(r, got, REQUEST) == ACCEPTED, name
        assert len(of_type(got, name)) == 1, name
    for name in names:  # 5 Hz for 2 s, then off
        mid = STREAM_IDS[name]
        r.client.command(INTERVAL, mid, 200_000)
        got = r.run(2.0)
        assert ack_of(r, got, INTERVAL) == ACCEPTED, name
        assert 9 <= len(of_type(got, name)) <= 11, (name, len(of_type(got, name)))
        r.client.command(INTERVAL, mid, -1)
        r.run(0.1)
        assert of_type(r.run(1.0), name) == [], name
    r.client.command(INTERVAL, mavlink.MAVLINK_MSG_ID_HEARTBEAT, 200_000)
    assert ack_of(r, r.run(0.1), INTERVAL) == DENIED  # PX4: the heartbeat's rate is fixed


def test_new_streams_report_the_flight() -> None:
    r = dev_rig("onboard")
    r.takeoff()
    got = r.run(1.0)
    n, e, d = r.position()
    alt = of_type(got, "ALTITUDE")[-1]
    assert r.cmd.home is not None
    assert alt.altitude_relative == pytest.approx(r.cmd.home.down_m - d, abs=0.02)
    assert alt.altitude_amsl == pytest.approx(r.cmd.origin.alt_m - d, abs=0.05)
    odo = of_type(got, "ODOMETRY")[-1]
    assert (odo.x, odo.y, odo.z) == pytest.approx((n, e, d), abs=0.05)
    assert odo.frame_id == mavlink.MAV_FRAME_LOCAL_NED
    assert odo.child_frame_id == mavlink.MAV_FRAME_BODY_FRD
    pt = of_type(got, "POSITION_TARGET_LOCAL_NED")[-1]  # AUTO.LOITER holds the takeoff point
    assert pt.type_mask & 0x7 == 0 and pt.z == pytest.approx(d, abs=0.05)
    glob = of_type(got, "POSITION_TARGET_GLOBAL_INT")[-1]
    assert glob.alt == pytest.approx(r.cmd.origin.alt_m - d, abs=0.05)
    att = of_type(got, "ATTITUDE_TARGET")[-1]
    assert sum(q * q for q in att.q) == pytest.approx(1.0, abs=1e-5)
    assert 0.2 < att.thrust < 0.4  # hover thrust of the F450 (MPC_THR_HOVER 0.27)
    servo = of_type(got, "SERVO_OUTPUT_RAW")[-1]
    assert all(1300 < pwm < 1700 for pwm in (servo.servo1_raw, servo.servo2_raw,
                                               servo.servo3_raw, servo.servo4_raw))
    origin = of_type(got, "GPS_GLOBAL_ORIGIN")
    assert not origin or origin[-1].altitude == round(r.cmd.origin.alt_m * 1000)
    ts = of_type(got, "TIMESYNC")
    assert len(ts) >= 9 and all(t.tc1 == 0 for t in ts)


def test_link_profiles_and_their_selection() -> None:
    assert profile_for_url("udpout:127.0.0.1:14540") == "onboard"
    assert profile_for_url("udpout:127.0.0.1:14550") == "gcs"
    assert profile_for_url("udpout:127.0.0.1:14550,gcs_sitl") == "gcs_sitl"
    assert profile_for_url("udpin:0.0.0.0:14580,onboard_low_bandwidth") == \
        "onboard_low_bandwidth"
    assert UdpTransport("udpout:127.0.0.1:14550,gcs_sitl").port == 14550
    with pytest.raises(ValueError, match="unknown link profile 'fast'"):
        profile_for_url("udpout:127.0.0.1:14550,fast")
    sitl = PROFILES["gcs_sitl"]
    assert sitl["ATTITUDE"] == 50.0 and sitl["LOCAL_POSITION_NED"] == 50.0
    assert sitl["SYS_STATUS"] == PROFILES["gcs"]["SYS_STATUS"]
    r = dev_rig("onboard_low_bandwidth")
    got = r.run(2.0)
    assert 95 <= len(of_type(got, "ATTITUDE_QUATERNION")) <= 101
    assert of_type(got, "ATTITUDE") == [] and len(of_type(got, "ODOMETRY")) >= 55


# -- standard modes -------------------------------------------------------------------------
def test_available_modes_and_current_mode_per_the_standard_modes_protocol() -> None:
    r = dev_rig()
    n = len(streams.AVAILABLE)
    r.client.command(REQUEST, dev.MAVLINK_MSG_ID_AVAILABLE_MODES, 0)
    got = r.run(0.1)
    assert ack_of(r, got, REQUEST) == ACCEPTED
    modes = of_type(got, "AVAILABLE_MODES")
    assert [m.mode_index for m in modes] == list(range(1, n + 1))
    assert {m.number_modes for m in modes} == {n}
    by_name = {m.mode_name.rstrip("\x00") if isinstance(m.mode_name, str)
               else m.mode_name.decode(): m for m in modes}
    assert by_name["Position"].standard_mode == dev.MAV_STANDARD_MODE_POSITION_HOLD
    assert by_name["Takeoff"].custom_mode == NavState.AUTO_TAKEOFF.custom_mode
    assert by_name["Hold"].standard_mode == dev.MAV_STANDARD_MODE_NON_STANDARD
    assert by_name["Orbit"].properties & dev.MAV_MODE_PROPERTY_NOT_USER_SELECTABLE
    assert len({m.custom_mode for m in modes}) == n
    r.client.command(REQUEST, dev.MAVLINK_MSG_ID_AVAILABLE_MODES, 3)
    got = r.run(0.1)
    assert [m.mode_index for m in of_type(got, "AVAILABLE_MODES")] == [3]
    for bad in (n + 1, -1, NAN):
        r.client.command(REQUEST, dev.MAVLINK_MSG_ID_AVAILABLE_MODES, bad)
        assert ack_of(r, r.run(0.1), REQUEST) == DENIED
    got = r.run(2.5)  # CURRENT_MODE at 0.5 Hz on the GCS link
    cur = of_type(got, "CURRENT_MODE")[-1]
    assert cur.custom_mode == NavState.AUTO_LOITER.custom_mode
    assert cur.standard_mode == dev.MAV_STANDARD_MODE_NON_STANDARD
    assert cur.intended_custom_mode == cur.custom_mode
    r.client.command(REQUEST, dev.MAVLINK_MSG_ID_AVAILABLE_MODES_MONITOR)
    mon = of_type(r.run(0.1), "AVAILABLE_MODES_MONITOR")
    assert [m.seq for m in mon] == [streams.AVAILABLE_MODES_SEQ]
    # DO_SET_STANDARD_MODE selects the PX4 mode of a standard mode.
    r.client.command(ARM, 1.0)
    r.client.command(dev.MAV_CMD_DO_SET_STANDARD_MODE, dev.MAV_STANDARD_MODE_TAKEOFF)
    got = r.run(0.5)
    assert ack_of(r, got, dev.MAV_CMD_DO_SET_STANDARD_MODE) == ACCEPTED
    assert r.cmd.nav_state is NavState.AUTO_TAKEOFF
    r.client.command(REQUEST, dev.MAVLINK_MSG_ID_CURRENT_MODE)
    cur = of_type(r.run(0.1), "CURRENT_MODE")[-1]
    assert cur.standard_mode == dev.MAV_STANDARD_MODE_TAKEOFF
    r.client.command(dev.MAV_CMD_DO_SET_STANDARD_MODE, 99)
    assert ack_of(r, r.run(0.1), dev.MAV_CMD_DO_SET_STANDARD_MODE) == mavlink.MAV_RESULT_FAILED


# -- guided commands -------------------------------------------------------------------------
def test_reposition_flies_to_the_point_at_cruise_speed_and_holds() -> None:
    r = Rig()
    r.takeoff()
    lat, lon = geo(r, 30.0, 20.0)
    command_int(r, mavlink.MAV_CMD_DO_REPOSITION, mavlink.MAV_FRAME_GLOBAL_INT, -1,
                mavlink.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE, 0, NAN, lat, lon,
                r.cmd.origin.alt_m + 8.0)
    assert ack_of(r, r.run(0.1), mavlink.MAV_CMD_DO_REPOSITION) == ACCEPTED
    speeds = []
    for _ in range(25):
        r.run(1.0)
        speeds.append(math.hypot(*r.airframe.read_position_velocity()[3:5]))
    n, e, d = r.position()
    assert (n, e, d) == pytest.approx((30.0, 20.0, -8.0), abs=0.1)
    assert r.cmd.nav_state is NavState.AUTO_LOITER
    assert max(speeds) < 5.0 * 1.15 and max(speeds) > 4.5  # MPC_XY_CRUISE 5 m/s
    yaw = math.degrees(r.airframe.read_euler()[2])
    assert yaw == pytest.approx(math.degrees(math.atan2(20.0, 30.0)), abs=2.0)  # path heading
    # DO_CHANGE_SPEED, then a COMMAND_LONG reposition (degrees, AMSL) with a yaw in radians.
    r.client.command(mavlink.MAV_CMD_DO_CHANGE_SPEED, 1, 2.0, -1)
    assert ack_of(r, r.run(0.1), mavlink.MAV_CMD_DO_CHANGE_SPEED) == ACCEPTED
    lat, lon = geo(r, 10.0, 20.0)
    r.client.command(mavlink.MAV_CMD_DO_REPOSITION, -1, 1, 0, math.radians(90.0), lat, lon,
                     NAN)
    assert ack_of(r, r.run(0.1), mavlink.MAV_CMD_DO_REPOSITION) == ACCEPTED
    speeds = []
    for _ in range(16):
        r.run(1.0)
        speeds.append(math.hypot(*r.airframe.read_position_velocity()[3:5]))
    assert r.position() == pytest.approx((10.0, 20.0, -8.0), abs=0.1)  # NaN altitude: kept
    assert 1.8 < max(speeds) < 2.3
    assert math.degrees(r.airframe.read_euler()[2]) == pytest.approx(90.0, abs=1.0)
    # DO_CHANGE_ALTITUDE (AMSL) climbs above the hold point.
    r.client.command(mavlink.MAV_CMD_DO_CHANGE_ALTITUDE, r.cmd.origin.alt_m + 12.0,
                     mavlink.MAV_FRAME_GLOBAL)
    assert ack_of(r, r.run(0.1), mavlink.MAV_CMD_DO_CHANGE_ALTITUDE) == ACCEPTED
    r.run(8.0)
    assert r.position() == pytest.approx((10.0, 20.0, -12.0), abs=0.1)


def test_orbit_flies_the_circle_with_its_yaw_behaviour() -> None:
    r = Rig()
    r.takeoff()
    lat, lon = geo(r, 10.0, 0.0)
    r.client.command(mavlink.MAV_CMD_DO_ORBIT, -6.0, 2.0, 0, NAN, lat, lon,
                     r.cmd.origin.alt_m + 5.0)
    got = r.run(0.1)
    assert ack_of(r, got, mavlink.MAV_CMD_DO_ORBIT) == ACCEPTED
    assert r.cmd.nav_state is NavState.ORBIT
    r.run(12.0)
    hb = of_type(r.run(1.0), "HEARTBEAT")[-1]
    assert hb.custom_mode == NavState.ORBIT.custom_mode  # POSCTL / ORBIT, as PX4 reports
    angles, dists = [], []
    for _ in range(40):
        r.run(0.25)
        n, e, d, vn, ve, _ = r.airframe.read_position_velocity()
        cn, ce = n - 10.0, e
        dists.append(math.hypot(cn, ce))
        angles.append(math.atan2(ce, cn))
        assert d == pytest.approx(-5.0, abs=0.2)
        assert math.hypot(vn, ve) == pytest.approx(2.0, abs=0.2)
        yaw = r.airframe.read_euler()[2]
        assert abs(math.remainder(yaw - math.atan2(-ce, -cn), 2 * math.pi)) < math.radians(8)
    assert min(dists) > 5.8 and max(dists) < 6.3
    turned = sum(math.remainder(b - a, 2 * math.pi) for a, b in zip(angles, angles[1:],
                                                                     strict=False))
    assert turned == pytest.approx(-10.0 * 2.0 / 6.0 * 39 / 40, rel=0.1)  # counter-clockwise
    # Too fast for the radius: cut to the centripetal limit sqrt(2 m/s^2 * r).
    r.client.command(mavlink.MAV_CMD_DO_ORBIT, 2.0, 8.0, NAN, NAN, NAN, NAN, NAN)
    assert ack_of(r, r.run(0.1), mavlink.MAV_CMD_DO_ORBIT) == ACCEPTED
    assert r.cmd._orbit is not None and r.cmd._orbit.velocity_m_s == pytest.approx(2.0)


@pytest.mark.parametrize(("command", "params", "result", "reason"), [
    (mavlink.MAV_CMD_DO_REPOSITION, (-1, 1, 0, NAN, 91.0, 8.0, NAN), DENIED, "out of range"),
    (mavlink.MAV_CMD_DO_REPOSITION, (-1, 1, 0, NAN, 47.4, NAN, NAN), DENIED, "both"),
    (mavlink.MAV_CMD_DO_REPOSITION, (-1, 4, 0, NAN, NAN, NAN, NAN), UNSUP, "flags"),
    (mavlink.MAV_CMD_DO_REPOSITION, (-1, 1, 0, NAN, NAN, NAN, math.inf), DENIED, "finite"),
    (mavlink.MAV_CMD_DO_REPOSITION, (-1, 1, 0, NAN, 48.0, 8.54, NAN), DENIED, "10000 m"),
    (mavlink.MAV_CMD_DO_CHANGE_SPEED, (1, NAN, -1), DENIED, "invalid"),
    (mavlink.MAV_CMD_DO_CHANGE_SPEED, (2, 3.0, -1), UNSUP, "speed type"),
    (mavlink.MAV_CMD_DO_CHANGE_ALTITUDE, (NAN, 0), DENIED, "not finite"),
    (mavlink.MAV_CMD_DO_CHANGE_ALTITUDE, (500.0, 1), UNSUP, "frame"),
    (mavlink.MAV_CMD_DO_ORBIT, (0.0, 1.0, 0, NAN, NAN, NAN, NAN), DENIED, "radius 0"),
    (mavlink.MAV_CMD_DO_ORBIT, (5.0, 1.0, 9, NAN, NAN, NAN, NAN), DENIED, "yaw behaviour"),
])
def test_bad_guided_commands_get_clear_rejections(command: int, params: tuple[float, ...],
                                                  result: int, reason: str) -> None:
    r = Rig()
    r.takeoff()
    before = r.position()
    r.client.command(command, *params)
    got = r.run(1.0)
    assert ack_of(r, got, command) == result
    assert any(reason in t for t in texts(got)), texts(got)
    assert r.position() == pytest.approx(before, abs=0.05)
    assert r.cmd.nav_state is NavState.AUTO_LOITER


def test_guided_commands_on_the_ground_are_refused() -> None:
    r = Rig()
    for command, params in ((mavlink.MAV_CMD_DO_REPOSITION, (-1, 1, 0, NAN, NAN, NAN, 500.0)),
                            (mavlink.MAV_CMD_DO_ORBIT, (5.0, 1.0, 0, NAN, NAN, NAN, NAN)),
                            (mavlink.MAV_CMD_DO_CHANGE_ALTITUDE, (500.0, 0))):
        r.client.command(command, *params)
        assert ack_of(r, r.run(0.2), command) == T_REJ
    r.client.command(mavlink.MAV_CMD_DO_CHANGE_SPEED, 1, 3.0, -1)  # a setting: taken
    assert ack_of(r, r.run(0.2), mavlink.MAV_CMD_DO_CHANGE_SPEED) == ACCEPTED


# -- offboard --------------------------------------------------------------------------------
def attitude_target(r: Rig, roll_deg: float, pitch_deg: float, yaw_deg: float, thrust: float,
                    mask: int = 0x07) -> None:
    q = quat_from_euler(math.radians(roll_deg), math.radians(pitch_deg), math.radians(yaw_deg))
    r.client.send(r.client.codec.set_attitude_target_encode(0, 1, 1, mask, list(q), 0, 0, 0,
                                                            thrust))


def test_attitude_offboard_flies_the_attitude_and_thrust() -> None:
    r = Rig()
    r.takeoff()
    n0, e0, d0 = r.position()

    def stream(seconds: float, *att: float) -> None:
        for _ in range(int(seconds * 20)):
            attitude_target(r, *att)
            r.run(0.05)
    stream(1.2, 0.0, 0.0, 0.0, 0.27)
    r.client.set_mode_px4(6)
    stream(0.2, 0.0, 0.0, 0.0, 0.27)
    assert r.cmd.nav_state is NavState.OFFBOARD
    stream(3.0, 0.0, -10.0, 0.0, 0.28)  # nose down 10 deg: north
    roll, pitch, yaw = r.airframe.read_euler()
    assert math.degrees(pitch) == pytest.approx(-10.0, abs=1.0)
    assert abs(math.degrees(roll)) < 1.0
    n, e, d = r.position()
    assert n - n0 > 4.0 and abs(e - e0) < 0.5 and abs(d - d0) < 2.0
    assert r.cmd.counters.setpoints_rejected == 0
    # Bad ones are refused with a reason, never flown: body rates with one ignored, thrust
    # beyond 1, a NaN quaternion.
    attitude_target(r, 0, 0, 0, 0.3, mask=0x80 | 0x04)
    attitude_target(r, 0, 0, 0, 1.5)
    r.client.send(r.client.codec.set_attitude_target_encode(0, 1, 1, 7, [NAN, 0, 0, 0], 0, 0,
                                                            0, 0.3))
    said = texts(r.run(0.2))
    assert any("needs roll, pitch and yaw rates" in t for t in said)
    assert any("thrust 1.5" in t for t in said) and any("not finite" in t for t in said)
    assert r.cmd.counters.setpoints_rejected == 3


def test_global_position_offboard_flies_to_the_point() -> None:
    r = Rig()
    r.takeoff()
    o = r.cmd.origin
    lat, lon = geo(r, 8.0, -6.0)
    mask = 0x09F8  # position + yaw (MAVSDK set_position_global)

    def send(frame: int, alt: float, lat_: float = lat, lon_: float = lon) -> None:
        r.client.send(r.client.codec.set_position_target_global_int_encode(
            0, 1, 1, frame, mask, int(round(lat_ * 1e7)), int(round(lon_ * 1e7)), alt, 0, 0, 0,
            0, 0, 0, math.radians(45.0), 0))
    for _ in range(24):
        send(mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 6.0)
        r.run(0.05)
    r.client.set_mode_px4(6)
    for _ in range(200):
        send(mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 6.0)
        r.run(0.05)
    assert r.cmd.nav_state is NavState.OFFBOARD
    home_d = r.cmd.home.down_m if r.cmd.home else 0.0
    assert r.position() == pytest.approx((8.0, -6.0, home_d - 6.0), abs=0.1)
    assert math.degrees(r.airframe.read_euler()[2]) == pytest.approx(45.0, abs=1.0)
    for _ in range(100):
        send(mavlink.MAV_FRAME_GLOBAL_INT, o.alt_m + 4.0)  # AMSL
        r.run(0.05)
    assert r.position()[2] == pytest.approx(-4.0, abs=0.1)
    send(mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT, 4.0)
    send(mavlink.MAV_FRAME_GLOBAL_INT, o.alt_m + 4.0, lat_=95.0)
    said = texts(r.run(0.2))
    assert any("frame 11 not supported" in t for t in said)
    assert any("out of range" in t for t in said)


def test_local_offset_frames_are_refused_as_px4_does() -> None:
    r = Rig()
    for frame in (mavlink.MAV_FRAME_LOCAL_OFFSET_NED, mavlink.MAV_FRAME_BODY_OFFSET_NED):
        r.client.send(r.client.codec.set_position_target_local_ned_encode(
            0, 1, 1, frame, 0x0DF8, 1.0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0))
    said = texts(r.run(0.2))
    assert sum("frame" in t and "not supported" in t for t in said) == 2


# -- modes, arming, takeoff --------------------------------------------------------------
def test_set_mode_base_mode_fallback_and_sub_modes() -> None:
    r = Rig()
    f = mavlink
    # Base mode without the custom flag: MANUAL_INPUT -> MANUAL (needs sticks: refused now).
    r.client.command(f.MAV_CMD_DO_SET_MODE, f.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED)
    got = r.run(0.1)
    assert ack_of(r, got, f.MAV_CMD_DO_SET_MODE) == T_REJ
    assert any("MANUAL denied" in t for t in texts(got))
    r.client.manual(0, 0, 500, 0)
    r.client.command(f.MAV_CMD_DO_SET_MODE, f.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
                     | f.MAV_MODE_FLAG_GUIDED_ENABLED)
    assert ack_of(r, r.run(0.1), f.MAV_CMD_DO_SET_MODE) == ACCEPTED
    assert r.cmd.nav_state is NavState.POSCTL
    r.client.manual(0, 0, 500, 0)
    r.client.command(f.MAV_CMD_DO_SET_MODE, f.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
                     | f.MAV_MODE_FLAG_STABILIZE_ENABLED)
    assert ack_of(r, r.run(0.1), f.MAV_CMD_DO_SET_MODE) == ACCEPTED
    assert r.cmd.nav_state is NavState.STABILIZED
    r.client.command(f.MAV_CMD_DO_SET_MODE, 0)
    got = r.run(0.1)
    assert ack_of(r, got, f.MAV_CMD_DO_SET_MODE) == UNSUP
    # POSCTL sub-modes: ORBIT selects POSCTL (PX4), SLOW the slow position mode.
    for sub, state in ((1, NavState.POSCTL), (2, NavState.POSCTL_SLOW), (0, NavState.POSCTL)):
        r.client.manual(0, 0, 500, 0)
        r.client.set_mode_px4(3, sub)
        assert ack_of(r, r.run(0.1), f.MAV_CMD_DO_SET_MODE) == ACCEPTED
        assert r.cmd.nav_state is state
    # AUTO with sub-mode 0 (and the AUTO base flag) is AUTO.MISSION: refused without a mission.
    for params in ((1, 4, 0), (f.MAV_MODE_FLAG_AUTO_ENABLED, 0, 0)):
        r.client.command(f.MAV_CMD_DO_SET_MODE, *params)
        got = r.run(0.1)
        assert ack_of(r, got, f.MAV_CMD_DO_SET_MODE) == f.MAV_RESULT_TEMPORARILY_REJECTED
        assert "Switching to MISSION denied: no mission uploaded" in texts(got)
    assert mavutil.interpret_px4_mode(0, NavState.POSCTL_SLOW.custom_mode) == "POSCTL"


def test_position_slow_mode_limits_the_stick_speed() -> None:
    r = Rig()
    r.takeoff()
    r.client.manual(0, 0, 500, 0)
    r.client.set_mode_px4(3, 2)
    r.run(0.1)
    assert r.cmd.nav_state is NavState.POSCTL_SLOW

    def sticks(seconds: float) -> None:
        for _ in range(int(seconds * 25)):
            r.client.manual(1000, 0, 500, 0)
            r.run(0.04)
    sticks(6.0)
    assert math.hypot(*r.airframe.read_position_velocity()[3:5]) == pytest.approx(3.0, abs=0.2)


def test_force_arm_runs_the_checks_and_force_disarm_works_in_the_air() -> None:
    r = Rig()
    r.client.command(mavlink.MAV_CMD_DO_SET_MODE, 1, 4, 6)  # AUTO.LAND: arming refused there
    r.run(0.1)
    r.client.command(ARM, 1.0, FORCE_MAGIC)
    got = r.run(0.2)
    assert ack_of(r, got, ARM) == T_REJ and not r.cmd.armed
    r.client.command(mavlink.MAV_CMD_DO_SET_MODE, 1, 4, 3)
    r.run(0.1)
    r.takeoff()
    r.client.command(ARM, 0.0)
    assert ack_of(r, r.run(0.2), ARM) == T_REJ and r.cmd.armed  # not landed
    r.client.command(ARM, 0.0, FORCE_MAGIC)
    got = r.run(0.2)
    assert ack_of(r, got, ARM) == ACCEPTED and not r.cmd.armed
    assert any("forced" in t for t in texts(got))


def test_takeoff_while_disarmed_switches_mode_then_arming_takes_off() -> None:
    r = Rig()
    r.client.takeoff()
    got = r.run(1.0)
    assert ack_of(r, got, mavlink.MAV_CMD_NAV_TAKEOFF) == ACCEPTED
    assert r.cmd.nav_state is NavState.AUTO_TAKEOFF and not r.cmd.armed
    assert r.position()[2] > -0.3
    r.client.command(ARM, 1.0)
    r.run(8.0)
    assert r.cmd.nav_state is NavState.AUTO_LOITER
    assert r.cmd.home is not None  # MIS_TAKEOFF_ALT above home
    assert r.cmd.home.down_m - r.position()[2] == pytest.approx(2.5, abs=0.15)


def fly_body_rates(inner_loop: str) -> tuple[tuple[float, ...], Any]:
    """Hover in attitude offboard, then 1 s of a 30 deg/s roll rate and 1 s of -30 deg/s
    (SET_ATTITUDE_TARGET with ATTITUDE_IGNORE, MAVSDK set_attitude_rate); the final state."""
    from autopilot_emulator.commander import AttitudeTarget
    from tests.flight_helpers import Flight

    f = Flight(inner_loop=inner_loop)
    f.takeoff(5.0)
    hover = AttitudeTarget((1.0, 0.0, 0.0, 0.0), 0.27)
    for _ in range(25):
        assert f.cmd.set_attitude_target(hover, f.now).accepted
        f.sim.run(0.04)
    assert f.set_mode(NavState.OFFBOARD).accepted
    for rate_deg_s in (30.0, -30.0):
        target = AttitudeTarget((1.0, 0.0, 0.0, 0.0), 0.28,
                                body_rates_rad_s=(math.radians(rate_deg_s), 0.0, 0.0))
        for _ in range(25):
            assert f.cmd.set_attitude_target(target, f.now).accepted
            f.sim.run(0.04)
        if rate_deg_s > 0:
            roll_after_first = f.v.airframe.read_euler()[0]
    return (*f.v.airframe.read_position_velocity(), *f.v.airframe.read_euler(),
            roll_after_first), f


def test_body_rate_offboard_flies_the_rates_on_both_backends() -> None:
    from autopilot_emulator import compiled
    from tests.compiled_helpers import in_ci

    state, f = fly_body_rates("python")
    roll_after_first = state[-1]
    assert math.degrees(roll_after_first) == pytest.approx(30.0 * 1.0, abs=4.0)
    assert abs(math.degrees(state[6])) < 4.0  # rolled back
    assert f.cmd.nav_state is NavState.OFFBOARD
    if compiled.available() or in_ci():  # in CI the compiled path must be there
        assert fly_body_rates("compiled")[0] == state  # bit for bit


def test_reposition_with_every_field_nan_pauses_ahead_at_the_braking_distance() -> None:
    """QGC's Pause: DO_REPOSITION with lat, lon, altitude and yaw NaN stops the goto under
    way, at its braking distance (v^2 / 2 MPC_ACC_HOR) and the altitude flown."""
    r = Rig()
    r.takeoff()
    lat, lon = geo(r, 60.0, 0.0)
    r.client.command(mavlink.MAV_CMD_DO_REPOSITION, -1, 1, 0, NAN, lat, lon, NAN)
    r.run(6.0)
    n0, _, d0 = r.position()
    v0 = r.airframe.read_position_velocity()[3]
    assert v0 > 4.0
    r.client.command(mavlink.MAV_CMD_DO_REPOSITION, -1, 1, 0, NAN, NAN, NAN, NAN)
    assert ack_of(r, r.run(0.02), mavlink.MAV_CMD_DO_REPOSITION) == ACCEPTED
    r.run(10.0)
    n, e, d = r.position()
    assert n - n0 == pytest.approx(v0 * v0 / (2 * 3.0), abs=1.5)  # MPC_ACC_HOR 3 m/s^2
    assert n < 40.0 and abs(e) < 0.2 and d == pytest.approx(d0, abs=0.2)
    assert math.hypot(*r.airframe.read_position_velocity()[3:5]) < 0.05
