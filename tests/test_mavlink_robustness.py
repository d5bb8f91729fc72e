"""Bad input through the in-memory link: counted, reported, and never moves the drone.

The strongest check is determinism: a hovering vehicle fed garbage must fly the very same
trajectory, bit for bit, as one that is left alone.
"""

from __future__ import annotations

import math
import struct

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from autopilot_emulator.mavlink_client import MavClient
from autopilot_emulator.messages import PositionTarget
from tests.data.record_fixtures import bad_frames
from tests.mavlink_helpers import ARM, Rig, texts


def _hovering_offboard() -> Rig:
    rig = Rig()
    rig.takeoff()
    rig.setpoint = PositionTarget.velocity_ned(0.0, 0.0, 0.0, yaw=0.0)
    rig.run(1.0)
    rig.client.set_mode_px4(6)
    rig.run(1.0)
    assert rig.cmd.nav_state.px4_name == "OFFBOARD"
    return rig


def _garbage(rig: Rig, rng: np.random.Generator) -> list[bytes]:
    """One step's worth of every kind of bad input, as datagrams."""
    c = MavClient(rig.mem.client)  # its own codec: frames only, nothing sent yet
    frames = bad_frames(c.codec, rng)
    nan = math.nan
    bad_msgs = [
        c.codec.set_position_target_local_ned_encode(0, 1, 1, 1, 0x9C7, 0, 0, 0, nan, 0, 0, 0,
                                                     0, 0, 0, 0),
        c.codec.set_position_target_local_ned_encode(0, 1, 1, 1, 0x9C7, 0, 0, 0, math.inf, 0,
                                                     0, 0, 0, 0, 0, 0),
        c.codec.set_position_target_local_ned_encode(0, 1, 1, 6, 0x9C7, 0, 0, 0, 1, 0, 0, 0, 0,
                                                     0, 0, 0),  # frame 6: not LOCAL/BODY_NED
        c.codec.set_position_target_local_ned_encode(0, 7, 1, 1, 0x9C7, 0, 0, 0, 5, 0, 0, 0, 0,
                                                     0, 0, 0),  # for sysid 7
        c.codec.manual_control_encode(1, 2000, 0, 500, 0, 0),
        c.codec.manual_control_encode(7, 0, 0, 900, 0, 0),
        c.codec.command_long_encode(7, 1, ARM, 0, 0, 21196, 0, 0, 0, 0, 0),
        c.codec.command_long_encode(1, 1, mavlink.MAV_CMD_DO_SET_MODE, 0, 1, nan, 0, 0, 0, 0,
                                    0),
        c.codec.command_long_encode(1, 1, ARM, 0, nan, 21196, 0, 0, 0, 0, 0),
        c.codec.command_long_encode(1, 1, mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0,
                                    math.inf),
    ]
    frames += [bytes(m.pack(c.codec)) for m in bad_msgs]
    # A valid frame glued behind a truncated one in the same datagram: both lost, counted.
    hb = bytes(c.codec.heartbeat_encode(6, 8, 0, 0, 4).pack(c.codec))
    frames.append(hb[:7] + hb)
    return frames


def test_garbage_does_not_change_the_trajectory_bit_for_bit() -> None:
    clean = _hovering_offboard()
    dirty = _hovering_offboard()
    rng = np.random.default_rng(11)
    trace_clean, trace_dirty = [], []
    for i in range(250 * 4):
        if i % 5 == 0:
            for data in _garbage(dirty, rng):
                dirty.mem.client.write(data)
        if i % 12 == 0:
            for r in (clean, dirty):
                r.client.setpoint(r.setpoint)  # type: ignore[arg-type]
        clean.loop.step()
        dirty.loop.step()
        trace_clean.append(clean.airframe.read_position_velocity())
        trace_dirty.append(dirty.airframe.read_position_velocity())
    assert trace_clean == trace_dirty
    assert dirty.cmd.nav_state.px4_name == "OFFBOARD" and dirty.cmd.armed
    rej = dirty.ep.rejected.counts
    batches = 200
    assert rej["bad_prefix"] >= 5 * batches  # random bytes may also hold a stray magic byte
    assert rej["unknown_id"] >= batches  # random bytes decode as unknown ids too
    assert rej["bad_setpoint"] == 3 * batches
    assert rej["bad_manual_control"] == batches
    assert rej["wrong_target"] == 3 * batches
    assert rej["bad_command"] == 3 * batches
    assert rej["truncated"] >= 5 * batches
    assert rej["bad_crc"] >= 5 * batches
    assert clean.ep.rejected.total == 0
    # Reported: a summary STATUSTEXT at most once per second, counts included.
    dirty.client.recv()
    msgs = dirty.client.received
    summaries = [t for t in texts(msgs) if t.startswith("Rejected")]
    assert 3 <= len(summaries) <= 5


def test_truncated_datagram_does_not_swallow_the_next_one() -> None:
    rig = Rig()
    c = rig.client
    frame = bytes(c.codec.command_long_encode(1, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 0,
                                              mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0,
                                              0, 0, 0).pack(c.codec))
    rig.mem.client.write(frame[:20])
    rig.mem.client.write(frame)
    msgs = rig.step()
    assert rig.acks(msgs) == [(mavlink.MAV_CMD_REQUEST_MESSAGE, 0)]
    assert rig.ep.rejected.counts == {"truncated": 1}


def test_random_bytes_never_crash_the_endpoint() -> None:
    rig = Rig()
    rng = np.random.default_rng(5)
    for _ in range(3000):
        n = int(rng.integers(1, 300))
        data = bytearray(rng.integers(0, 256, n, dtype=np.uint8).tobytes())
        if rng.random() < 0.5:  # plant a plausible header
            data[0] = 0xFD if rng.random() < 0.5 else 0xFE
        rig.mem.client.write(bytes(data))
        if rng.random() < 0.1:
            rig.step()
    rig.run(0.1)
    assert rig.ep.rejected.total >= 3000
    assert not rig.cmd.armed and rig.cmd.nav_state.px4_name == "LOITER"
    assert math.hypot(*rig.position()[:2]) < 0.01
    rig.client.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    assert rig.acks(rig.step()) == [(mavlink.MAV_CMD_REQUEST_MESSAGE, 0)]


def test_out_of_range_fields_are_rejected_with_reasons() -> None:
    rig = Rig()
    c = rig.client
    c.manual(0, 0, 1001, 0)
    c.manual(-1001, 0, 500, 0)
    c.send(c.codec.param_set_encode(1, 1, b"COM_OBL_RC_ACT",
                                    struct.unpack("<f", struct.pack("<i", 99))[0],
                                    mavlink.MAV_PARAM_TYPE_INT32))
    c.setpoint(PositionTarget.position_ned(20_000.0, 0.0, -5.0))
    msgs = rig.step()
    said = texts(msgs)
    assert sum("MANUAL_CONTROL out of range" in t for t in said) == 2
    assert any("COM_OBL_RC_ACT: 99 outside" in t for t in said)
    assert "Offboard setpoint rejected: x = 20000 m beyond 10000 m" in said
    assert rig.ep.params["COM_OBL_RC_ACT"] == 0.0
    assert rig.ep.rejected.counts == {"bad_manual_control": 2, "bad_param": 1,
                                      "bad_setpoint": 1}


def test_burst_of_100k_messages_in_5_s_then_answers_at_once() -> None:
    """20,000 messages/s for 5 s of simulated time while hovering in OFFBOARD."""
    rig = _hovering_offboard()
    c = MavClient(rig.mem.client, sysid=200)
    nan = math.nan
    burst = [bytes(m.pack(c.codec)) for m in (
        c.codec.heartbeat_encode(6, 8, 0, 0, 4),
        c.codec.command_long_encode(9, 1, ARM, 0, 0, 21196, 0, 0, 0, 0, 0),
        c.codec.set_position_target_local_ned_encode(0, 1, 1, 1, 0x9C7, 0, 0, 0, nan, 0, 0, 0,
                                                     0, 0, 0, 0),
        c.codec.param_request_read_encode(1, 1, b"NOPE", -1),
    )]
    start = rig.position()
    per_step = 80  # 80 x 250 Hz = 20,000 messages/s
    for i in range(250 * 5):
        for k in range(per_step):
            rig.mem.client.write(burst[(i + k) % len(burst)])
        if i % 12 == 0:
            rig.client.setpoint(rig.setpoint)  # type: ignore[arg-type]
        rig.loop.step()
        rig.mem.client.inbox.clear()
    rig.step()  # the last writes reach the next poll
    end = rig.position()
    assert math.dist(start, end) < 0.1
    assert rig.cmd.nav_state.px4_name == "OFFBOARD" and rig.cmd.armed
    assert rig.ep.handled["HEARTBEAT"] >= 25_000
    assert rig.ep.rejected.counts["wrong_target"] == 25_000
    rig.client.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    assert rig.acks(rig.step()) == [(mavlink.MAV_CMD_REQUEST_MESSAGE, 0)]
