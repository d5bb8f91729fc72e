"""The MAVLink endpoint in-process: PX4 conventions, rates, commands, params, signing."""

from __future__ import annotations

import math
import struct

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from autopilot_emulator.link import GCS_RATES_HZ, ONBOARD_RATES_HZ
from autopilot_emulator.mavlink_client import MavClient
from autopilot_emulator.messages import NavState, PositionTarget
from autopilot_emulator.telemetry import CAPABILITIES
from autopilot_emulator.transports import MemoryLink, UdpTransport, profile_for_url
from tests.mavlink_helpers import ARM, Rig, counts, modes, of_type, texts

MSG_LPN = mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED


@pytest.mark.parametrize("state", list(NavState))
def test_heartbeat_custom_mode_decodes_with_interpret_px4_mode(state: NavState) -> None:
    rig = Rig()
    rig.cmd.nav_state = state
    hb = of_type(rig.run(1.0), "HEARTBEAT")
    assert len(hb) == 1
    h = hb[0]
    assert (h.type, h.autopilot, h.get_srcSystem(), h.get_srcComponent()) == (2, 12, 1, 1)
    assert h.custom_mode == state.custom_mode
    assert mavutil.interpret_px4_mode(h.base_mode, h.custom_mode) == state.px4_name
    assert h.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert h.system_status == mavlink.MAV_STATE_STANDBY


def test_known_custom_mode_numbers() -> None:
    assert NavState.OFFBOARD.custom_mode == 393216
    assert NavState.POSCTL.custom_mode == 196608
    assert NavState.AUTO_LOITER.custom_mode == 50593792
    assert NavState.AUTO_TAKEOFF.custom_mode == 33816576
    assert NavState.AUTO_LAND.custom_mode == 100925440


@pytest.mark.parametrize("profile,rates", [("gcs", GCS_RATES_HZ), ("onboard", ONBOARD_RATES_HZ)])
def test_default_stream_rates(profile: str, rates: dict[str, float]) -> None:
    rig = Rig(profile)
    rig.run(0.004)  # the t = 0 burst of every stream
    got = counts(rig.run(10.0))
    for name, hz in rates.items():
        assert abs(got[name] - 10.0 * hz) <= 1, (name, got[name])


def test_link_profile_follows_px4_ports() -> None:
    assert profile_for_url("udpout:127.0.0.1:14540") == "onboard"
    assert profile_for_url("udpout:127.0.0.1:14550") == "gcs"
    with pytest.raises(ValueError):
        UdpTransport("tcp:127.0.0.1:5760")
    with pytest.raises(ValueError):
        UdpTransport("udpin:127.0.0.1:99999")


def test_set_message_interval_changes_stops_and_restores() -> None:
    rig = Rig()
    c = rig.client
    c.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, MSG_LPN, 50_000)  # 20 Hz
    msgs = rig.step()
    assert rig.acks(msgs) == [(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0)]
    assert abs(counts(rig.run(5.0))["LOCAL_POSITION_NED"] - 100) <= 1
    c.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, MSG_LPN, -1)
    rig.step()
    assert counts(rig.run(5.0))["LOCAL_POSITION_NED"] == 0
    c.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, MSG_LPN, 0)
    rig.run(0.004)
    assert abs(counts(rig.run(5.0))["LOCAL_POSITION_NED"] - 5) <= 1
    c.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_HEARTBEAT, 100_000)
    msgs = rig.step()
    assert rig.acks(msgs) == [(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAV_RESULT_DENIED)]


def test_request_message_and_autopilot_version() -> None:
    rig = Rig()
    rig.run(0.1)
    c = rig.client
    c.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    c.command(mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1)
    c.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_HOME_POSITION)
    msgs = rig.step()
    versions = of_type(msgs, "AUTOPILOT_VERSION")
    assert len(versions) == 2
    caps = versions[0].capabilities
    assert caps == CAPABILITIES
    assert caps & mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert caps & mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    assert len(of_type(msgs, "HOME_POSITION")) == 1
    assert [r for _, r in rig.acks(msgs)] == [0, 0, 0]
    # AUTOPILOT_VERSION is never streamed unasked.
    assert "AUTOPILOT_VERSION" not in counts(rig.run(3.0))


def test_command_ack_addressed_to_sender_for_every_command() -> None:
    rig = Rig()
    other = MavClient(rig.mem.client, sysid=42, compid=17)
    other.command(mavlink.MAV_CMD_NAV_LAND)
    other.command(31999)  # no such command here
    msgs = rig.step()
    acks = of_type(msgs, "COMMAND_ACK")
    assert [(a.command, a.result, a.target_system, a.target_component) for a in acks] == [
        (mavlink.MAV_CMD_NAV_LAND, 0, 42, 17), (31999, mavlink.MAV_RESULT_UNSUPPORTED, 42, 17)]
    said = texts(msgs)
    assert any("31999" in t and "not supported" in t for t in said)


def test_arm_takeoff_loiter_land_disarm_via_mavlink() -> None:
    rig = Rig()
    rig.run(0.5)
    c = rig.client
    c.command(ARM, 1.0)
    c.takeoff()
    msgs = rig.run(8.0)
    assert rig.acks(msgs) == [(ARM, 0), (mavlink.MAV_CMD_NAV_TAKEOFF, 0)]
    assert modes(of_type(msgs, "HEARTBEAT")) == ["TAKEOFF", "LOITER"]
    assert abs(rig.position()[2] + 2.5) < 0.3  # MIS_TAKEOFF_ALT
    landed = [m.landed_state for m in of_type(msgs, "EXTENDED_SYS_STATE")]
    assert landed[0] == 3 and landed[-1] == 2
    c.command(mavlink.MAV_CMD_NAV_LAND)
    msgs = rig.run(10.0)
    assert modes(of_type(msgs, "HEARTBEAT")) == ["LAND"]
    hb = of_type(msgs, "HEARTBEAT")
    assert hb[0].base_mode & 128 and not hb[-1].base_mode & 128  # auto-disarmed
    assert [m.landed_state for m in of_type(msgs, "EXTENDED_SYS_STATE")][-1] == 1


def test_command_int_takeoff() -> None:
    rig = Rig()
    c = rig.client
    c.command(ARM, 1.0)
    c.send(c.codec.command_int_encode(1, 1, mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_CMD_NAV_TAKEOFF,
                                      0, 0, math.nan, 0, 0, math.nan, 0, 0,
                                      rig.cmd.origin.alt_m + 4.0))
    msgs = rig.run(8.0)
    assert rig.acks(msgs) == [(ARM, 0), (mavlink.MAV_CMD_NAV_TAKEOFF, 0)]
    assert abs(rig.position()[2] + 4.0) < 0.3


def test_global_position_and_home() -> None:
    rig = Rig()
    rig.takeoff()
    msgs = rig.run(1.0)
    gp = of_type(msgs, "GLOBAL_POSITION_INT")[-1]
    lat, lon, alt = rig.cmd.origin.geodetic_from_ned(*rig.position())
    assert abs(gp.lat - lat * 1e7) <= 2 and abs(gp.lon - lon * 1e7) <= 2
    assert abs(gp.alt - alt * 1000) < 30 and abs(gp.relative_alt - 2500) < 300
    home = rig.ep._build(rig.link, "HOME_POSITION", rig.sim.time_s)
    assert (home.latitude, home.longitude) == (round(rig.cmd.origin.lat_deg * 1e7),
                                               round(rig.cmd.origin.lon_deg * 1e7))


def test_sys_status_prearm_bit() -> None:
    rig = Rig()
    st = of_type(rig.run(1.0), "SYS_STATUS")[-1]
    assert st.onboard_control_sensors_health & mavlink.MAV_SYS_STATUS_PREARM_CHECK
    rig.cmd.nav_state = NavState.AUTO_LAND  # arming refused in LAND: pre-arm fails
    st = of_type(rig.run(1.0), "SYS_STATUS")[-1]
    assert not st.onboard_control_sensors_health & mavlink.MAV_SYS_STATUS_PREARM_CHECK
    assert st.onboard_control_sensors_present & mavlink.MAV_SYS_STATUS_PREARM_CHECK


def test_param_list_read_set_bytewise_int32() -> None:
    rig = Rig()
    rig.run(0.01)
    c = rig.client
    c.send(c.codec.param_request_list_encode(1, 1))
    values = of_type(rig.step(), "PARAM_VALUE")
    names = rig.ep.params.names()
    assert len(values) == len(names)
    assert [v.param_index for v in values] == list(range(len(names)))
    assert {v.param_count for v in values} == {len(names)}
    by_name = {v.param_id: v for v in values}
    sysid = by_name["MAV_SYS_ID"]
    assert sysid.param_type == mavlink.MAV_PARAM_TYPE_INT32
    assert struct.unpack("<i", struct.pack("<f", sysid.param_value))[0] == 1
    assert by_name["MIS_TAKEOFF_ALT"].param_type == mavlink.MAV_PARAM_TYPE_REAL32
    assert by_name["MIS_TAKEOFF_ALT"].param_value == pytest.approx(2.5)
    # Set an INT32 bytewise and a FLOAT; each is echoed with the value now in force.
    four = struct.unpack("<f", struct.pack("<i", 4))[0]
    c.send(c.codec.param_set_encode(1, 1, b"COM_OBL_RC_ACT", four, mavlink.MAV_PARAM_TYPE_INT32))
    c.send(c.codec.param_set_encode(1, 1, b"MIS_TAKEOFF_ALT", 5.0, mavlink.MAV_PARAM_TYPE_REAL32))
    c.send(c.codec.param_set_encode(1, 1, b"MPC_Z_P", 99.0, mavlink.MAV_PARAM_TYPE_REAL32))
    msgs = rig.step()
    echoed = {v.param_id: v.param_value for v in of_type(msgs, "PARAM_VALUE")}
    assert rig.ep.params["COM_OBL_RC_ACT"] == 4.0
    assert struct.unpack("<i", struct.pack("<f", echoed["COM_OBL_RC_ACT"]))[0] == 4
    assert rig.ep.params["MIS_TAKEOFF_ALT"] == 5.0 and echoed["MIS_TAKEOFF_ALT"] == 5.0
    assert rig.ep.params["MPC_Z_P"] == 1.0 and echoed["MPC_Z_P"] == 1.0  # refused, unchanged
    assert any("MPC_Z_P" in t for t in texts(msgs))
    c.send(c.codec.param_request_read_encode(1, 1, b"MIS_TAKEOFF_ALT", -1))
    c.send(c.codec.param_request_read_encode(1, 1, b"", 0))
    got = of_type(rig.step(), "PARAM_VALUE")
    assert [(v.param_id, v.param_index) for v in got] == [
        ("MIS_TAKEOFF_ALT", names.index("MIS_TAKEOFF_ALT")), (names[0], 0)]
    # The takeoff altitude set over MAVLink is the one flown.
    rig.takeoff()
    assert abs(rig.position()[2] + 5.0) < 0.3


@pytest.mark.parametrize("mission_type", [0, 1, 2])
def test_mission_request_list_answers_count_zero(mission_type: int) -> None:
    rig = Rig()
    c = rig.client
    c.send(c.codec.mission_request_list_encode(1, 1, mission_type))
    counts_ = of_type(rig.step(), "MISSION_COUNT")
    assert [(m.count, m.mission_type, m.target_system, m.target_component) for m in counts_] == [
        (0, mission_type, 255, 190)]


def test_timesync_reply_carries_sim_time() -> None:
    rig = Rig()
    rig.run(2.0)
    c = rig.client
    c.send(c.codec.timesync_encode(0, 123456789))
    c.send(c.codec.timesync_encode(5, 1))  # a reply from the peer: not answered
    ts = of_type(rig.step(), "TIMESYNC")
    assert [(t.tc1, t.ts1) for t in ts] == [(2_000_000_000, 123456789)]


def test_offboard_needs_stream_and_loss_triggers_failsafe() -> None:
    rig = Rig()
    rig.takeoff()
    c = rig.client
    c.set_mode_px4(6)
    msgs = rig.run(0.1)
    assert rig.acks(msgs) == [(mavlink.MAV_CMD_DO_SET_MODE,
                               mavlink.MAV_RESULT_TEMPORARILY_REJECTED)]
    # 57 characters: sent as two chunks of one STATUSTEXT and reassembled whole.
    assert "Switching to OFFBOARD denied: no offboard setpoint stream" in texts(msgs)
    assert [m.chunk_seq for m in of_type(msgs, "STATUSTEXT") if m.id] == [0, 1]
    rig.setpoint = PositionTarget.velocity_ned(0.0, 0.0, 0.0, yaw=0.0)
    rig.run(1.0)
    c.set_mode_px4(6)
    msgs = rig.run(2.0)
    assert rig.acks(msgs) == [(mavlink.MAV_CMD_DO_SET_MODE, 0)]
    assert modes(of_type(msgs, "HEARTBEAT"))[-1] == "OFFBOARD"
    rig.setpoint = None  # stream stops: COM_OF_LOSS_T later the failsafe takes over
    msgs = rig.run(3.0)
    assert modes(of_type(msgs, "HEARTBEAT")) == ["OFFBOARD", "LOITER"]
    assert any("Failsafe" in t for t in texts(msgs))


def test_offboard_body_and_ned_velocity_through_mavlink() -> None:
    rig = Rig()
    rig.takeoff()
    rig.setpoint = PositionTarget.velocity_ned(0.0, 0.0, 0.0, yaw=math.radians(90.0))
    rig.run(1.0)
    rig.client.set_mode_px4(6)
    rig.run(3.0)
    rig.setpoint = PositionTarget.velocity_body(2.0, 0.0, 0.0, 0.0)  # forward = east now
    rig.run(4.0)
    vn, ve = rig.airframe.read_position_velocity()[3:5]
    assert abs(ve - 2.0) < 0.2 and abs(vn) < 0.2
    rig.setpoint = PositionTarget.velocity_ned(-1.0, 0.0, 0.0, yaw=math.radians(90.0))
    rig.run(4.0)
    vn, ve = rig.airframe.read_position_velocity()[3:5]
    assert abs(vn + 1.0) < 0.15 and abs(ve) < 0.15


def test_manual_control_drives_posctl_and_stabilized() -> None:
    rig = Rig()
    c = rig.client
    sticks = [0, 0, 500, 0]

    def each(now: float) -> None:
        if rig.sim.steps % 10 == 0:
            c.manual(*sticks)

    rig.loop.run(1.0, each)
    c.set_mode_px4(3)
    c.command(ARM, 1.0)
    sticks[2] = 900
    rig.loop.run(3.0, each)
    assert rig.position()[2] < -2.0
    sticks[2] = 500
    sticks[0] = 700
    rig.loop.run(3.0, each)
    assert rig.airframe.read_position_velocity()[3] > 2.0  # forward = north at yaw 0
    c.set_mode_px4(7)
    sticks[:] = [0, 0, 500, 0]  # centred: hover thrust (MPC_THR_CURVE 0)
    rig.loop.run(1.0, each)
    msgs = rig.client.recv()
    assert [r for _, r in rig.acks(msgs)] == [0, 0, 0]
    assert modes(of_type(msgs, "HEARTBEAT")) == ["LOITER", "POSCTL", "STABILIZED"]
    assert rig.cmd.nav_state is NavState.STABILIZED and rig.position()[2] < -3.0


def test_mavlink1_frames_accepted() -> None:
    rig = Rig()
    c = rig.client
    c.send(c.codec.command_long_encode(1, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 0,
                                       mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0,
                                       0), mavlink1=True)
    msgs = rig.step()
    assert rig.acks(msgs) == [(mavlink.MAV_CMD_REQUEST_MESSAGE, 0)]
    assert rig.ep.rejected.total == 0


def test_signing_rejects_unsigned_and_accepts_signed() -> None:
    rig = Rig()
    key = bytes(range(32))
    rig.ep.enable_signing(key)
    unsigned = rig.client
    unsigned.command(ARM, 1.0)
    msgs = rig.step()
    assert rig.acks(msgs) == []
    assert rig.ep.rejected.counts == {"bad_signature": 1}
    assert not rig.cmd.armed
    signed = MavClient(rig.mem.client)
    signed.codec.signing.secret_key = key
    signed.codec.signing.sign_outgoing = True
    signed.codec.signing.timestamp = 1
    signed.command(ARM, 1.0)
    rig.step()
    assert rig.cmd.armed
    wrong = MavClient(rig.mem.client)
    wrong.codec.signing.secret_key = bytes(32)
    wrong.codec.signing.sign_outgoing = True
    wrong.command(ARM, 0.0, 21196)
    rig.step()
    assert rig.cmd.armed and rig.ep.rejected.counts == {"bad_signature": 2}
    # Outgoing frames are signed (incompat flag 0x01).
    rig.ep.send_now(["HEARTBEAT"], rig.sim.time_s)
    raw = rig.mem.client.read()
    assert raw[0] == 0xFD and raw[2] & 0x01


def test_memory_link_carries_encoded_frames() -> None:
    link = MemoryLink()
    c = MavClient(link.client)
    c.heartbeat()
    raw = link.vehicle.read()
    assert raw[0] == 0xFD and raw[7] == 0  # MAVLink 2, HEARTBEAT id 0
    assert link.vehicle.read() == b""


def test_event_loop_equals_per_step_loop() -> None:
    """SimLoop.run's fast path (tight physics runs between events) makes the same calls as
    step() at every step: same frames out, same trajectory."""
    out = []
    for fast in (True, False):
        rig = Rig("onboard")
        raw: list[bytes] = []
        rig.client.command(ARM, 1.0)
        rig.client.takeoff()
        for _ in range(6):
            rig.loop.run(1.0, None if fast else (lambda now: None))
            while (data := rig.mem.client.read()):
                raw.append(data)
            rig.client.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, MSG_LPN, 7_000)
        out.append((raw, rig.airframe.read_position_velocity()))
    assert len(out[0][0]) > 2000
    assert out[0] == out[1]


def test_statustext_chunks() -> None:
    from autopilot_emulator.statustext import statustext_chunks

    assert statustext_chunks("short") == [b"short"]
    assert statustext_chunks("x" * 50) == [b"x" * 50]
    assert statustext_chunks("x" * 100) == [b"x" * 50, b"x" * 50, b""]
    assert statustext_chunks("y" * 120) == [b"y" * 50, b"y" * 50, b"y" * 20]
    assert sum(map(len, statustext_chunks("z" * 1000))) == 200


def test_snapshot_is_one_datagram_of_whole_frames_each_in_the_tlog(tmp_path) -> None:  # noqa: ANN001
    """``send_now`` puts a training snapshot on the link as one datagram: pymavlink parses it
    into the four messages in order with consecutive sequence numbers; the tlog holds one
    record per message, as for any other send."""
    import io

    from pymavlink.dialects.v20 import common as mavlink

    from autopilot_emulator.tlog import TlogWriter, read_records

    rig = Rig()
    path = tmp_path / "snap.tlog"
    rig.link.tlog = TlogWriter.create(path)
    names = ["HEARTBEAT", "EXTENDED_SYS_STATE", "LOCAL_POSITION_NED", "ATTITUDE_QUATERNION"]
    rig.mem.client.inbox.clear()
    rig.ep.send_now(names, rig.sim.time_s)
    raw = rig.mem.client.read()
    assert rig.mem.client.read() == b""  # one datagram
    ref = mavlink.MAVLink(io.BytesIO(), 255, 190)
    msgs = ref.parse_buffer(raw)
    assert [m.get_type() for m in msgs] == names
    seqs = [m.get_seq() for m in msgs]
    assert seqs == [(seqs[0] + k) % 256 for k in range(4)]
    rig.link.tlog.close()
    records = read_records(path)
    assert [bytes(m.get_msgbuf()) for m in msgs] == [frame for _, frame in records]
