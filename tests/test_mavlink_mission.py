"""The mission protocol (missions, geofences, rally points), AUTO.MISSION, the geofence and the
GCS-link-loss failsafe, in lockstep over the in-memory link with pymavlink frames; the real
clients (MAVSDK's Mission and Geofence plugins, MAVProxy's ``wp load``) over UDP."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import pytest
from pymavlink.dialects.v20 import common as mavlink

from autopilot_emulator.messages import NavState, PositionTarget
from autopilot_emulator.mission import MAX_ITEMS, MissionItem, plan_items
from autopilot_emulator.mission_protocol import (
    MISSION_PROTOCOL_TIMEOUT_S,
    MISSION_RETRY_TIMEOUT_S,
)
from sim_bridge.bridge import replay
from sim_bridge.frames import GeoOrigin
from tests.data.record_fixtures import Session
from tests.mavlink_helpers import ARM, Rig, of_type, read_tlog, texts

M = mavlink
ORIGIN = GeoOrigin()
WPT, LAND = M.MAV_CMD_NAV_WAYPOINT, M.MAV_CMD_NAV_LAND
REL_INT = M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
SQUARE = [(0.0, 0.0, 5.0), (15.0, 0.0, 5.0), (15.0, 15.0, 5.0), (0.0, 15.0, 5.0)]
"""A 15 m square at 5 m above home: north, east, height."""


def e7(n: float, e: float) -> tuple[int, int]:
    lat, lon, _ = ORIGIN.geodetic_from_ned(n, e, 0.0)
    return int(round(lat * 1e7)), int(round(lon * 1e7))


def item_int(c: Any, seq: int, n: float, e: float, h: float, command: int = WPT,
             mission_type: int = 0, p1: float = 0.0, p2: float = 0.0, p4: float = math.nan,
             frame: int = REL_INT) -> Any:
    x, y = e7(n, e)
    return c.codec.mission_item_int_encode(1, 1, seq, frame, command, 0, 1, p1, p2, 0.0, p4,
                                           x, y, h, mission_type)


def square(c: Any, land: bool = True) -> list[Any]:
    return [item_int(c, i, *w, command=LAND if land and i == len(SQUARE) - 1 else WPT)
            for i, w in enumerate(SQUARE)]


def upload(rig: Rig, items: list[Any], mission_type: int = 0, count: int | None = None,
           ticks: int = 50, answer_upto: int | None = None) -> list[Any]:
    """MISSION_COUNT then answer each request with its item (up to ``answer_upto``); returns
    every message the vehicle sent meanwhile."""
    c = rig.client
    c.send(c.codec.mission_count_encode(1, 1, len(items) if count is None else count,
                                        mission_type))
    got: list[Any] = []
    for _ in range(ticks):
        msgs = rig.step()
        got += msgs
        for m in msgs:
            if m.get_type() in ("MISSION_REQUEST_INT", "MISSION_REQUEST") and \
                    (answer_upto is None or m.seq < answer_upto) and m.seq < len(items):
                c.send(items[m.seq])
        if of_type(msgs, "MISSION_ACK"):
            break
    return got


def download(rig: Rig, mission_type: int = 0, legacy: bool = False) -> list[Any]:
    c = rig.client
    c.send(c.codec.mission_request_list_encode(1, 1, mission_type))
    items: list[Any] = []
    for _ in range(50):
        for m in rig.step():
            if m.get_type() == "MISSION_COUNT":
                count = m.count
                if count == 0:
                    return items
                req = c.codec.mission_request_encode if legacy else \
                    c.codec.mission_request_int_encode
                c.send(req(1, 1, 0, mission_type))
            elif m.get_type() in ("MISSION_ITEM_INT", "MISSION_ITEM"):
                items.append(m)
                if m.seq + 1 < count:
                    req = c.codec.mission_request_encode if legacy else \
                        c.codec.mission_request_int_encode
                    c.send(req(1, 1, m.seq + 1, mission_type))
                else:
                    c.send(c.codec.mission_ack_encode(1, 1, 0, mission_type))
                    rig.step()
                    return items
    raise AssertionError("download did not finish")


def ack_results(msgs: list[Any]) -> list[int]:
    return [m.type for m in of_type(msgs, "MISSION_ACK")]


# -- the protocol ------------------------------------------------------------------------------
def test_upload_and_download_round_trip_int_and_legacy() -> None:
    rig = Rig()
    items = square(rig.client)
    got = upload(rig, items)
    reqs = of_type(got, "MISSION_REQUEST_INT")
    assert [r.seq for r in reqs] == [0, 1, 2, 3]
    assert all((r.target_system, r.target_component) == (255, 190) for r in reqs)
    assert ack_results(got) == [M.MAV_MISSION_ACCEPTED]
    assert rig.cmd.missions.count(0) == 4
    rig.client.send(items[3])  # the last item again (as if our ACK was lost): ACKed again
    assert ack_results(rig.step()) == [M.MAV_MISSION_ACCEPTED]
    back = download(rig)
    assert [(m.seq, m.command, m.frame, m.x, m.y, m.z) for m in back] == [
        (i.seq, i.command, i.frame, i.x, i.y, i.z) for i in items]
    # Legacy float download: global frames without _INT, degrees in x/y.
    legacy = download(rig, legacy=True)
    assert [m.get_type() for m in legacy] == ["MISSION_ITEM"] * 4
    assert legacy[1].frame == M.MAV_FRAME_GLOBAL_RELATIVE_ALT
    assert legacy[1].x == pytest.approx(items[1].x * 1e-7, abs=1e-6)
    # Legacy float upload: PX4 keeps the form of the last exchange (the float download
    # above), so it asks with MISSION_REQUEST; MISSION_ITEM answers keep it there.
    c = rig.client
    lat, lon, _ = ORIGIN.geodetic_from_ned(5.0, 5.0, 0.0)
    floats = [c.codec.mission_item_encode(1, 1, i, M.MAV_FRAME_GLOBAL_RELATIVE_ALT, WPT, 0, 1,
                                          0, 0, 0, 0, lat, lon, 4.0 + i) for i in range(3)]
    got = upload(rig, floats)
    assert ack_results(got) == [M.MAV_MISSION_ACCEPTED]
    assert [m.get_type() for m in got if "REQUEST" in m.get_type()] == ["MISSION_REQUEST"] * 3
    stored = rig.cmd.missions.items(0)
    assert [it.z for it in stored] == [4.0, 5.0, 6.0]
    assert stored[0].lat_deg == pytest.approx(lat, abs=1e-5)  # float32 degrees
    # A MISSION_ITEM_INT answer switches back to MISSION_REQUEST_INT.
    got = upload(rig, square(c))
    assert [m.get_type() for m in got if "REQUEST" in m.get_type()] == [
        "MISSION_REQUEST", "MISSION_REQUEST_INT", "MISSION_REQUEST_INT", "MISSION_REQUEST_INT"]
    assert ack_results(got) == [M.MAV_MISSION_ACCEPTED]


def test_fence_and_rally_upload_download_and_clear_all() -> None:
    rig = Rig()
    c = rig.client
    poly = [item_int(c, i, n, e, 0.0, M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION, 1, p1=4)
            for i, (n, e) in enumerate([(-50, -50), (50, -50), (50, 50), (-50, 50)])]
    poly.append(item_int(c, 4, 20.0, 20.0, 0.0, M.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION, 1,
                         p1=5.0))
    assert ack_results(upload(rig, poly, mission_type=1)) == [M.MAV_MISSION_ACCEPTED]
    rally = [item_int(c, 0, 30.0, 0.0, 10.0, M.MAV_CMD_NAV_RALLY_POINT, 2)]
    assert ack_results(upload(rig, rally, mission_type=2)) == [M.MAV_MISSION_ACCEPTED]
    assert ack_results(upload(rig, square(c))) == [M.MAV_MISSION_ACCEPTED]
    assert [len(download(rig, t)) for t in (0, 1, 2)] == [4, 5, 1]
    assert [m.mission_type for m in download(rig, 1)] == [1] * 5
    # The fence holds: inside the square, outside the circle.
    fence = rig.cmd.geofence
    assert fence.breach((0.0, 0.0, -5.0), None) == ""
    assert "exclusion" in fence.breach((20.0, 21.0, -5.0), None)
    assert "inclusion" in fence.breach((60.0, 0.0, -5.0), None)
    c.send(c.codec.mission_clear_all_encode(1, 1, M.MAV_MISSION_TYPE_ALL))
    msgs = rig.step()
    assert [(m.type, m.mission_type) for m in of_type(msgs, "MISSION_ACK")] == [
        (M.MAV_MISSION_ACCEPTED, M.MAV_MISSION_TYPE_ALL)]
    assert [rig.cmd.missions.count(t) for t in (0, 1, 2)] == [0, 0, 0]
    assert not fence.active


def _bad(c: Any, what: str) -> list[Any]:
    good = square(c, land=False)
    if what == "unknown command":
        good[2] = item_int(c, 2, 1.0, 1.0, 5.0, command=M.MAV_CMD_DO_SET_SERVO,
                           frame=M.MAV_FRAME_MISSION)
    elif what == "unknown command id":
        good[2] = item_int(c, 2, 1.0, 1.0, 5.0, command=31999)
    elif what == "latitude 95":
        good[2] = c.codec.mission_item_int_encode(1, 1, 2, REL_INT, WPT, 0, 1, 0, 0, 0, 0,
                                                  950_000_000, 85_000_000, 5.0)
    elif what == "longitude 200":
        good[2] = c.codec.mission_item_int_encode(1, 1, 2, REL_INT, WPT, 0, 1, 0, 0, 0, 0,
                                                  473_000_000, 2_000_000_000, 5.0)
    elif what == "altitude nan":
        good[2] = item_int(c, 2, 1.0, 1.0, math.nan)
    elif what == "local frame":
        good[2] = item_int(c, 2, 1.0, 1.0, 5.0, frame=M.MAV_FRAME_LOCAL_NED)
    elif what == "fence vertex in a mission":
        good[2] = item_int(c, 2, 1.0, 1.0, 5.0, M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION,
                           p1=4)
    return good


@pytest.mark.parametrize(("what", "result"), [
    ("unknown command", M.MAV_MISSION_UNSUPPORTED),
    ("unknown command id", M.MAV_MISSION_UNSUPPORTED),
    ("latitude 95", M.MAV_MISSION_INVALID_PARAM5_X),
    ("longitude 200", M.MAV_MISSION_INVALID_PARAM6_Y),
    ("altitude nan", M.MAV_MISSION_INVALID_PARAM7),
    ("local frame", M.MAV_MISSION_UNSUPPORTED_FRAME),
    ("fence vertex in a mission", M.MAV_MISSION_ERROR),
])
def test_bad_item_is_nacked_and_the_old_mission_kept(what: str, result: int) -> None:
    rig = Rig()
    old = square(rig.client)
    assert ack_results(upload(rig, old)) == [M.MAV_MISSION_ACCEPTED]
    before = rig.cmd.missions.items(0)
    got = upload(rig, _bad(rig.client, what))
    assert ack_results(got) == [result]
    assert [r.seq for r in of_type(got, "MISSION_REQUEST_INT")] == [0, 1, 2]  # stopped there
    assert rig.cmd.missions.items(0) == before
    assert any("Mission item 2" in t and "refused" in t for t in texts(got)), texts(got)
    # A late repeat of item 1 is not taken for a finished upload (PX4 would re-ACK it).
    rig.client.send(_bad(rig.client, what)[1])
    assert ack_results(rig.step()) == [M.MAV_MISSION_ERROR]
    # Nothing is left half done: the next upload goes through.
    assert ack_results(upload(rig, square(rig.client, land=False))) == [M.MAV_MISSION_ACCEPTED]
    assert rig.ep.rejected.counts.get("bad_mission", 0) >= 1


def test_ten_thousand_items_are_refused_no_space() -> None:
    rig = Rig()
    upload(rig, square(rig.client))
    got = upload(rig, [], count=10_000)
    assert ack_results(got) == [M.MAV_MISSION_NO_SPACE]
    assert not of_type(got, "MISSION_REQUEST_INT")
    assert rig.cmd.missions.count(0) == 4
    assert any("at most 500" in t for t in texts(got))
    got = upload(rig, [], count=MAX_ITEMS[1] + 1, mission_type=1)
    assert ack_results(got) == [M.MAV_MISSION_NO_SPACE]


def test_abandoned_upload_times_out_and_keeps_the_old_mission() -> None:
    rig = Rig()
    upload(rig, square(rig.client))
    before = rig.cmd.missions.items(0)
    new = [item_int(rig.client, i, 1.0 * i, 0.0, 8.0) for i in range(6)]
    got = upload(rig, new, ticks=5, answer_upto=3)  # the client goes away after item 2
    assert not of_type(got, "MISSION_ACK")
    assert rig.ep.mission.busy and not rig.ep.idle()
    t0 = rig.sim.time_s
    later = rig.run(MISSION_PROTOCOL_TIMEOUT_S + 1.0)
    retries = [m for m in of_type(later, "MISSION_REQUEST_INT") if m.seq == 3]
    # Re-asked every MISSION_RETRY_TIMEOUT_S until MISSION_PROTOCOL_TIMEOUT_S passed.
    expected = MISSION_PROTOCOL_TIMEOUT_S / MISSION_RETRY_TIMEOUT_S
    assert expected - 3 <= len(retries) <= expected + 1, len(retries)
    assert "Operation timeout" in texts(later)
    assert any("Upload abandoned at item 3 of 6" in t for t in texts(later))
    assert not rig.ep.mission.busy
    assert rig.cmd.missions.items(0) == before
    assert rig.sim.time_s - t0 > MISSION_PROTOCOL_TIMEOUT_S
    # A late item is answered MAV_MISSION_ERROR (no transfer); a new upload works.
    c = rig.client
    c.send(new[3])
    assert ack_results(rig.step()) == [M.MAV_MISSION_ERROR]
    assert ack_results(upload(rig, new)) == [M.MAV_MISSION_ACCEPTED]
    assert rig.cmd.missions.count(0) == 6


def test_busy_and_wrong_partner_answers() -> None:
    rig = Rig()
    c = rig.client
    upload(rig, square(c), ticks=2, answer_upto=1)  # in progress
    other = c.codec.srcSystem
    c.codec.srcSystem = 42
    c.send(c.codec.mission_count_encode(1, 1, 3, 0))
    msgs = rig.step()
    acks = of_type(msgs, "MISSION_ACK")
    assert [(a.type, a.target_system) for a in acks] == [(M.MAV_MISSION_ERROR, 42)]
    c.send(c.codec.mission_clear_all_encode(1, 1, 0))
    assert "WPM: IGN CLEAR CMD: Busy" in texts(rig.step())
    c.codec.srcSystem = other
    # Broadcast target system is not for a mission (PX4 needs its own sysid).
    c.send(c.codec.mission_request_list_encode(0, 0, 0))
    assert not of_type(rig.step(), "MISSION_COUNT")
    assert rig.ep.rejected.counts["wrong_target"] == 1


# -- AUTO.MISSION -------------------------------------------------------------------------------
def fly(rig: Rig, seconds: float, until: Any = None) -> list[Any]:
    got: list[Any] = []
    for _ in range(int(seconds)):
        got += rig.run(1.0)
        if until is not None and until():
            break
    return got


def test_mission_flies_the_square_reports_progress_and_lands_at_the_last_item() -> None:
    rig = Rig()
    upload(rig, square(rig.client))
    c = rig.client
    ground = rig.position()[2]
    c.set_mode_px4(4, 4)  # disarmed: the mode switch is allowed, nothing moves
    rig.step()
    assert rig.cmd.nav_state is NavState.AUTO_MISSION and abs(rig.position()[2] - ground) < 0.01
    c.command(ARM, 1.0)
    corners: list[tuple[float, float, float]] = []
    got: list[Any] = []
    last = -1
    for _ in range(80):
        msgs = rig.run(0.5)
        got += msgs
        for m in of_type(msgs, "MISSION_ITEM_REACHED"):
            if m.seq != last:
                last = m.seq
                corners.append(rig.position())
        if not rig.cmd.armed and rig.cmd.took_off:
            break
    reached = [m.seq for m in of_type(got, "MISSION_ITEM_REACHED")]
    assert sorted(set(reached)) == [0, 1, 2, 3]
    assert reached == sorted(reached)  # in order (repeats at 1 Hz)
    currents = [m.seq for m in of_type(got, "MISSION_CURRENT")]
    assert sorted(set(currents)) == [0, 1, 2, 3] and currents == sorted(currents)
    assert all(m.total == 4 for m in of_type(got, "MISSION_CURRENT"))
    assert of_type(got, "MISSION_CURRENT")[-1].mission_state == M.MISSION_STATE_COMPLETE
    for (n, e, h), pos in zip(SQUARE[:3], corners[:3], strict=True):
        # reached within NAV_ACC_RAD (2 m) and NAV_MC_ALT_RAD (0.8 m) of each corner
        assert math.hypot(pos[0] - n, pos[1] - e) <= 2.0 and abs(-pos[2] - h) <= 0.8, pos
    n, e, d = rig.position()
    assert math.hypot(n - SQUARE[3][0], e - SQUARE[3][1]) < 1.0 and d > -0.2
    assert rig.cmd.nav_state is NavState.AUTO_MISSION and not rig.cmd.armed
    assert "Disarmed by auto-disarm after landing" in texts(got)
    assert rig.cmd.crashed is None


def test_mission_start_speed_hold_heading_and_return_item() -> None:
    rig = Rig()
    c = rig.client
    items = [
        item_int(c, 0, 0.0, 0.0, 4.0, M.MAV_CMD_NAV_TAKEOFF),
        c.codec.mission_item_int_encode(1, 1, 1, M.MAV_FRAME_MISSION, M.MAV_CMD_DO_CHANGE_SPEED,
                                        0, 1, 1, 2.0, -1, 0, 0, 0, 0.0),
        item_int(c, 2, 20.0, 0.0, 4.0, p1=3.0, p4=90.0),  # hold 3 s, face east
        item_int(c, 3, 0.0, 0.0, 4.0, M.MAV_CMD_NAV_LOITER_TIME, p1=2.0),
        c.codec.mission_item_int_encode(1, 1, 4, M.MAV_FRAME_MISSION,
                                        M.MAV_CMD_NAV_RETURN_TO_LAUNCH, 0, 1, 0, 0, 0, 0, 0, 0,
                                        0.0),
    ]
    assert ack_results(upload(rig, items)) == [M.MAV_MISSION_ACCEPTED]
    c.command(ARM, 1.0)
    c.command(M.MAV_CMD_MISSION_START, 0, 0)
    speeds: list[float] = []
    yaw_at_hold: list[float] = []
    hold_start: list[float] = []
    got: list[Any] = []
    for _ in range(300):
        got += rig.run(0.2)
        nav = rig.cmd.navigator
        vn, ve = rig.airframe.read_position_velocity()[3:5]
        if nav.current_seq == 2 and nav._phase == "goto":
            speeds.append(math.hypot(vn, ve))
        if nav.current_seq == 2 and nav._phase == "hold":
            hold_start.append(rig.sim.time_s)
            yaw_at_hold.append(rig.airframe.read_euler()[2])
        if rig.cmd.nav_state is NavState.AUTO_RTL:
            break
    acks = [(m.command, m.result) for m in of_type(got, "COMMAND_ACK")]
    assert (M.MAV_CMD_MISSION_START, M.MAV_RESULT_ACCEPTED) in acks
    assert max(speeds) == pytest.approx(2.0, abs=0.25)  # DO_CHANGE_SPEED, not MPC_XY_CRUISE 5
    assert abs(math.degrees(yaw_at_hold[0]) - 90.0) <= 12.0  # MIS_YAW_ERR
    assert hold_start[-1] - hold_start[0] >= 2.6  # the 3 s hold (sampled every 0.2 s)
    assert rig.cmd.nav_state is NavState.AUTO_RTL
    assert "Mission: returning to launch" in texts(got)
    reached = sorted({m.seq for m in of_type(got, "MISSION_ITEM_REACHED")})
    assert reached == [0, 1, 2, 3, 4]


def test_mission_mode_needs_a_mission_and_set_current_checks_the_index() -> None:
    rig = Rig()
    c = rig.client
    c.set_mode_px4(4, 4)
    msgs = rig.step()
    assert (M.MAV_CMD_DO_SET_MODE, M.MAV_RESULT_TEMPORARILY_REJECTED) in rig.acks(msgs)
    assert "Switching to MISSION denied: no mission uploaded" in texts(msgs)
    upload(rig, square(c))
    c.command(M.MAV_CMD_DO_SET_MISSION_CURRENT, 7)
    c.send(c.codec.mission_set_current_encode(1, 1, 9))
    c.command(M.MAV_CMD_DO_SET_MISSION_CURRENT, 2)
    msgs = rig.step()
    assert rig.acks(msgs) == [(M.MAV_CMD_DO_SET_MISSION_CURRENT, M.MAV_RESULT_DENIED),
                              (M.MAV_CMD_DO_SET_MISSION_CURRENT, M.MAV_RESULT_ACCEPTED)]
    assert "WPM: WP CURR CMD: Not in list" in texts(msgs)
    assert rig.cmd.navigator.current_seq == 2
    msgs = rig.step()  # reported at the next poll
    assert [m.seq for m in of_type(msgs, "MISSION_CURRENT")] == [2]


def test_patrol_items_from_plan_items_and_do_jump_loop() -> None:
    rig = Rig()
    items = plan_items([(0.0, 0.0, 4.0), (8.0, 0.0, 4.0)], ORIGIN)
    jump = MissionItem(2, M.MAV_FRAME_MISSION, M.MAV_CMD_DO_JUMP, 0.0, 2.0)
    rig.cmd.missions.replace(0, [*items, jump])
    rig.client.command(ARM, 1.0)
    rig.client.command(M.MAV_CMD_MISSION_START)
    got = fly(rig, 60, until=lambda: rig.cmd.navigator.finished)
    reached = [m.seq for m in of_type(got, "MISSION_ITEM_REACHED")]
    changes = [s for i, s in enumerate(reached) if i == 0 or s != reached[i - 1]]
    assert changes == [0, 1, 2, 0, 1, 2, 0, 1, 2][:len(changes)] and len(changes) == 9
    assert rig.cmd.navigator.finished and rig.cmd.armed  # hovering at the last waypoint


# -- geofence -----------------------------------------------------------------------------------
def _fly_out(params: dict[str, float]) -> tuple[Rig, list[Any], list[tuple[float, float]]]:
    """Offboard north at 3 m/s from home; the messages and the (time, north) trace."""
    rig = Rig(params=params)
    rig.takeoff()
    rig.setpoint = PositionTarget.velocity_ned(3.0, 0.0, 0.0, yaw=0.0)
    rig.run(1.2)
    rig.client.set_mode_px4(6)
    got: list[Any] = []
    trace: list[tuple[float, float]] = []
    for _ in range(700):
        got += rig.run(0.02)
        trace.append((rig.sim.time_s, rig.position()[0]))
    return rig, got, trace


@pytest.mark.parametrize(("action", "mode"), [
    (1, NavState.OFFBOARD), (2, NavState.AUTO_LOITER), (3, NavState.AUTO_RTL),
    (5, NavState.AUTO_LAND), (4, None)])
def test_geofence_breach_takes_gf_action(action: int, mode: NavState | None) -> None:
    rig, got, trace = _fly_out({"GF_ACTION": action, "GF_MAX_HOR_DIST": 20.0})
    said = texts(got)
    assert any(t.startswith("Geofence breached: ") and "GF_MAX_HOR_DIST 20 m" in t
               for t in said), said
    if mode is None:  # terminate: motors off, falling
        assert not rig.cmd.armed and "Disarmed by failsafe (geofence breached): terminate" \
            in said
        return
    assert rig.cmd.nav_state is mode
    if mode is NavState.OFFBOARD:  # warning only: it flew on
        assert rig.position()[0] > 30.0
        return
    # Acted at once (PX4: not deferred): in the tick that crossed 20 m, at 3 m/s.
    t_out, last = rig.cmd.mode_history[-1]
    assert last is mode
    north_then = next(n for t, n in trace if t >= t_out - 1e-9)
    assert 20.0 < north_then < 20.2, north_then


def test_uploaded_fence_polygon_with_hold() -> None:
    rig = Rig()
    c = rig.client
    poly = [item_int(c, i, n, e, 0.0, M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION, 1, p1=4)
            for i, (n, e) in enumerate([(-10, -10), (10, -10), (10, 10), (-10, 10)])]
    upload(rig, poly, mission_type=1)
    rig.takeoff()
    rig.setpoint = PositionTarget.velocity_ned(2.0, 0.0, 0.0, yaw=0.0)
    rig.run(1.2)
    c.set_mode_px4(6)
    got = fly(rig, 12)
    assert "Geofence breached: outside the fence's inclusion areas" in texts(got)
    assert rig.cmd.nav_state is NavState.AUTO_LOITER  # GF_ACTION's default: Hold
    health = [m.onboard_control_sensors_health & M.MAV_SYS_STATUS_GEOFENCE
              for m in of_type(got, "SYS_STATUS")]
    assert health[0] and not all(health)  # the geofence health bit drops while outside
    n = rig.position()[0]
    assert 9.5 < n < 13.0  # held where it crossed the fence


# -- link loss, RTL ---------------------------------------------------------------------------
def test_gcs_link_loss_holds_com_fail_act_t_then_returns() -> None:
    rig = Rig(params={"NAV_DLL_ACT": 2, "COM_DL_LOSS_T": 5.0})
    c = rig.client

    def beat(seconds: float) -> list[Any]:
        got: list[Any] = []
        for _ in range(int(seconds)):
            c.heartbeat()
            got += rig.run(1.0)
        return got

    c.command(ARM, 1.0)
    c.takeoff()
    beat(8.0)
    assert rig.cmd.nav_state is NavState.AUTO_LOITER
    t_last = rig.sim.time_s - 1.0
    got = fly(rig, 14)  # no more heartbeats
    said = texts(got)
    assert "Connection to ground station lost" in said
    assert "Failsafe: GCS connection lost, holding, RTL in 5 s" in said
    rtl = next(t for t, s in rig.cmd.mode_history if t > t_last and s is NavState.AUTO_RTL)
    # COM_DL_LOSS_T after the last heartbeat, then COM_FAIL_ACT_T (5 s) in Hold.
    assert 10.0 <= rtl - t_last <= 10.05, rtl - t_last
    # The link comes back: the failsafe ends, back to the mode flown before (Hold).
    said = texts(beat(2.0))
    assert "Data link regained" in said
    assert rig.cmd.nav_state is NavState.AUTO_LOITER and rig.cmd.failsafe is None


def test_gcs_link_loss_disabled_by_default_and_param_set_refuses_4() -> None:
    rig = Rig()
    c = rig.client
    c.heartbeat()
    rig.takeoff()
    got = fly(rig, 15)
    assert "Connection to ground station lost" in texts(got)
    assert rig.cmd.nav_state is NavState.AUTO_LOITER and rig.cmd.failsafe is None
    for name, value, ok in (("NAV_DLL_ACT", 4.0, False), ("NAV_DLL_ACT", 3.0, True),
                            ("GF_ACTION", 6.0, False), ("GF_MAX_HOR_DIST", 150.0, True),
                            ("RTL_DESCEND_ALT", 1.0, False), ("COM_DL_LOSS_T", 20.0, True)):
        spec = rig.cmd.params.spec(name)
        before = rig.cmd.params[name]
        raw = float(value)
        if spec.kind == "INT32":
            import struct
            raw = struct.unpack("<f", struct.pack("<i", int(value)))[0]
            ptype = M.MAV_PARAM_TYPE_INT32
        else:
            ptype = M.MAV_PARAM_TYPE_REAL32
        c.send(c.codec.param_set_encode(1, 1, name.encode(), raw, ptype))
        rig.step()
        assert rig.cmd.params[name] == (value if ok else before), name


def test_rtl_descends_to_rtl_descend_alt_and_waits_rtl_land_delay() -> None:
    rig = Rig(params={"RTL_DESCEND_ALT": 6.0, "RTL_LAND_DELAY": 3.0, "MIS_TAKEOFF_ALT": 12.0,
                      "RTL_RETURN_ALT": 12.0})
    rig.client.command(ARM, 1.0)
    rig.client.takeoff()
    rig.run(12.0)
    rig.client.command(M.MAV_CMD_NAV_RETURN_TO_LAUNCH)
    heights: list[tuple[float, float, str]] = []
    for _ in range(300):
        rig.run(0.1)
        heights.append((rig.sim.time_s, -rig.position()[2], rig.cmd._rtl_phase))
        if rig.cmd.landed:
            break
    loiter = [(t, h) for t, h, p in heights if p == "loiter"]
    assert loiter and loiter[-1][0] - loiter[0][0] == pytest.approx(3.0, abs=0.15)
    assert all(abs(h - 6.0) < 0.8 for _, h in loiter)
    assert rig.cmd.landed and rig.cmd.crashed is None


# -- replay ------------------------------------------------------------------------------------
def test_mission_session_replays_to_zero_deviation(tmp_path: Path) -> None:
    path = tmp_path / "mission.tlog"
    s = Session(path)
    c = s.client
    items = square(c)
    c.send(c.codec.mission_count_encode(1, 1, 4, 0))

    def answer(now: float) -> None:
        for m in c.recv():
            if m.get_type() == "MISSION_REQUEST_INT":
                c.send(items[m.seq])

    s.fly(2.0, answer)
    # Bad input on top, none of which may change the mission or the flight: an upload
    # abandoned after its count, 10,000 items, an item with an unknown command.
    c.send(c.codec.mission_count_encode(1, 1, 3, 0))
    s.fly(7.0)
    c.send(c.codec.mission_count_encode(1, 1, 10_000, 0))
    s.fly(1.0)
    bad = [item_int(c, 0, 0.0, 0.0, 5.0, command=31999)]
    c.send(c.codec.mission_count_encode(1, 1, 1, 0))

    def answer_bad(now: float) -> None:
        for m in c.recv():
            if m.get_type() == "MISSION_REQUEST_INT":
                c.send(bad[m.seq])

    s.fly(1.0, answer_bad)
    acks = [m.type for m in c.received if m.get_type() == "MISSION_ACK"]
    assert acks == [M.MAV_MISSION_ACCEPTED, M.MAV_MISSION_NO_SPACE, M.MAV_MISSION_UNSUPPORTED]
    c.command(ARM, 1.0)
    c.set_mode_px4(4, 4)
    s.fly(40.0)
    ep = s.close()
    assert not ep.commander.armed and ep.commander.missions.count(0) == 4
    out = replay(path)
    assert out["position_samples_compared"] > 30
    assert out["max_position_deviation_m"] == 0.0


# -- real clients over UDP ------------------------------------------------------------------------
def _position_at(log: dict[str, list[Any]], t: float) -> tuple[float, float]:
    """North and east (LOCAL_POSITION_NED) of the vehicle's last position at or before the
    tlog time ``t``."""
    before = [m for m in log["LOCAL_POSITION_NED"] if m._timestamp <= t]
    return before[-1].x, before[-1].y


def test_mavsdk_mission_plugin_uploads_flies_reports_progress_and_lands(tmp_path: Path) -> None:
    from tests.test_mavlink_udp import bridge, free_udp_port, run_client

    port = free_udp_port()
    tlog = tmp_path / "mission.tlog"
    with bridge(["--mavlink", f"udpout:127.0.0.1:{port}", "--speed", "2", "--tlog",
                 str(tlog)], tmp_path) as b:
        seen = run_client("mavsdk_mission.py", str(port), "mission")
        summary = b.stop()
    assert seen["ok"], seen
    flat = [x for it in seen["uploaded"] for x in it]
    assert [x for it in seen["downloaded"] for x in it] == pytest.approx(flat, abs=1e-6)
    progress = seen["progress"]
    assert progress[-1] == [4, 4]  # MAVSDK's "finished": current == total
    currents = [c for c, _ in progress]
    assert currents == sorted(currents) and set(currents) >= {1, 2, 3, 4}
    assert "MISSION" in seen["modes"]
    # Each corner passed within its 1 m acceptance radius: where the vehicle was, in the
    # tlog's simulated time, when it reported an item reached (not where a poll of the client
    # found it after MAVSDK's progress report, which a loaded machine delays).
    log = read_tlog(tlog)
    at_reached = [_position_at(log, m._timestamp) for m in log["MISSION_ITEM_REACHED"]]
    for n, e in [(20.0, 0.0), (20.0, 20.0)]:
        assert min(math.hypot(pn - n, pe - e) for pn, pe in at_reached) < 1.3, at_reached
    n, e, d = seen["final_position_ned_m"]
    assert math.hypot(n - 0.0, e - 20.0) < 1.0 and d > -0.3  # landed at the last item
    assert seen["in_air_at_end"] is False
    assert summary["armed"] is False and summary["mode"] == "MISSION"
    assert summary["rejected_total"] == 0
    assert summary["mission_acks"] == {"MAV_MISSION_ACCEPTED": 1}
    assert summary["mission_items"] == [9, 0, 0]  # MAVSDK's 4 items: 4 waypoints, 4 speeds, land
    out = replay(tlog)
    assert out["position_samples_compared"] > 10
    assert out["max_position_deviation_m"] == 0.0


def test_mavsdk_geofence_upload_and_gf_action_return(tmp_path: Path) -> None:
    from tests.test_mavlink_udp import bridge, free_udp_port, run_client

    port = free_udp_port()
    tlog = tmp_path / "fence.tlog"
    with bridge(["--mavlink", f"udpout:127.0.0.1:{port}", "--speed", "2", "--tlog",
                 str(tlog)], tmp_path) as b:
        seen = run_client("mavsdk_mission.py", str(port), "geofence")
        summary = b.stop()
    assert seen["ok"], seen
    assert seen["gf_action"] == 3
    assert summary["mission_items"] == [0, 4, 0]  # the fence polygon's 4 vertices
    modes = seen["modes"]
    assert modes.index("OFFBOARD") < modes.index("RETURN_TO_LAUNCH"), modes
    # Where the vehicle was at the breach (its STATUSTEXT, in the tlog's simulated time) and
    # the farthest east it went: the vehicle's own track, not a poll of the client's.
    log = read_tlog(tlog)
    t_breach = min(m._timestamp for m in log["STATUSTEXT"]
                   if m.text.startswith("Geofence breached"))
    assert 15.0 <= _position_at(log, t_breach)[1] < 16.5  # the fence's east edge is 15 m out
    assert max(m.y for m in log["LOCAL_POSITION_NED"]) < 19.0
    n, e, d = seen["final_position_ned_m"]
    assert math.hypot(n, e) < 2.0 and d > -0.3  # back home (NAV_ACC_RAD), landed
    assert summary["armed"] is False
    out = replay(tlog)
    assert out["max_position_deviation_m"] == 0.0


def test_mavproxy_wp_load_of_a_qgc_waypoint_file_flies_in_auto(tmp_path: Path) -> None:
    from tests.clients.mavproxy_mission import CORNERS_M, HEIGHT_M
    from tests.test_mavlink_udp import bridge, free_udp_port, run_client

    port = free_udp_port()
    state = tmp_path / "mavproxy"
    state.mkdir()
    tlog = tmp_path / "wp.tlog"
    with bridge(["--mavlink", f"udpout:127.0.0.1:{port}", "--speed", "2", "--tlog",
                 str(tlog)], tmp_path) as b:
        seen = run_client("mavproxy_mission.py", str(port), str(state))
        summary = b.stop()
    assert seen["ok"], seen
    assert "Unknown mode" in seen["seen"]["mode_auto"]  # MAVProxy 1.8's px4_map: no AUTO
    assert "MISSION" in seen["seen"]["mission_mode"]
    # ``wp list`` downloaded what was loaded: takeoff, two waypoints, land.
    assert [line.split()[0] for line in seen["listed"]] == ["22", "16", "16", "21"]
    assert summary["mode"] == "MISSION" and summary["armed"] is False
    log = read_tlog(tlog)
    reached = sorted({m.seq for m in log["MISSION_ITEM_REACHED"]})
    assert reached == [0, 1, 2, 3]
    items = [m for m in log["incoming"] if m.get_type() in ("MISSION_ITEM_INT", "MISSION_ITEM")]
    assert {m.seq: m.command for m in items} == {0: 22, 1: 16, 2: 16, 3: 21}  # by MAVProxy
    # The vehicle's own track (the tlog's positions): it reached each corner at HEIGHT_M and
    # landed at the last one.
    track = [(m.x, m.y, m.z) for m in log["LOCAL_POSITION_NED"]]
    assert min(abs(z + HEIGHT_M) for _, _, z in track) < 0.3
    n, e, d = track[-1]
    assert math.hypot(n - CORNERS_M[3][0], e - CORNERS_M[3][1]) < 1.0 and d > -0.3
    out = replay(tlog)
    assert out["max_position_deviation_m"] == 0.0


# -- scenario presets: a patrol route for traffic and the learner ------------------------------
PATROL = {"name": "patrol", "seed": 4,
          "geofence": {"x_min": -60, "x_max": 60, "y_min": -60, "y_max": 60,
                       "floor_alt_m": 0.0, "ceiling_alt_m": 40.0},
          "learner": {"start": [0.0, 0.0, 0.0], "mission": [[0, 0, 6], [10, 0, 6]]},
          "drone": [{"role": "target", "start": [20.0, 0.0, 5.0], "behaviour": "mission",
                     "speed_m_s": 3.0,
                     "mission": [[20, 0, 5], [30, 0, 7], [30, 10, 7], [20, 10, 5]]}]}


def _patrol_run(seconds: float) -> tuple[Any, list[tuple[float, float, float]]]:
    from sim_bridge.scenario import parse_scenario
    from sim_bridge.scenario_sim import ScenarioSim

    ss = ScenarioSim(parse_scenario(PATROL, "<test>"))
    target = ss.traffic[0].vehicle
    track = []
    for _ in range(int(seconds * 10)):
        ss.run(0.1)
        track.append(target.airframe.read_position_velocity()[:3])
    return ss, track


def test_traffic_mission_behaviour_patrols_through_its_navigator() -> None:
    ss, track = _patrol_run(60.0)
    target = ss.traffic[0].vehicle
    cmd = target.autopilot.commander
    assert cmd.nav_state is NavState.AUTO_MISSION and cmd.crashed is None
    nav = cmd.navigator
    # DO_CHANGE_SPEED, 4 waypoints, DO_JUMP: the loop went round more than once.
    assert cmd.missions.count(0) == 6 and nav.reached_count > 8
    for n, e, alt in PATROL["drone"][0]["mission"]:
        closest = min(math.dist(p, (n, e, -alt)) for p in track)
        assert closest < 2.5, (n, e, alt, closest)
    speeds = [math.dist(a, b) / 0.1 for a, b in zip(track, track[1:], strict=False)]
    assert max(speeds) < 3.6  # DO_CHANGE_SPEED 3 m/s (MPC_XY_CRUISE would be 5)
    # The learner's mission is in its store, not flown.
    learner = ss.learner.autopilot.commander
    assert learner.missions.count(0) == 2 and learner.nav_state is not NavState.AUTO_MISSION
    # Same seed, same flight.
    _, again = _patrol_run(20.0)
    assert again == track[:200]


@pytest.mark.parametrize(("drone", "message"), [
    ({"behaviour": "mission"}, "mission': needs at least one waypoint"),
    ({"behaviour": "hover", "mission": [[1, 1, 5]]}, "only for behaviour 'mission'"),
    ({"behaviour": "mission", "mission": [[1, 1, 0]]}, "must be above the ground"),
])
def test_mission_behaviour_errors_name_the_key(drone: dict[str, Any], message: str) -> None:
    from sim_bridge.scenario import ScenarioError, parse_scenario

    bad = dict(PATROL, drone=[{"role": "target", "start": [20.0, 0.0, 5.0], **drone}])
    with pytest.raises(ScenarioError, match=message):
        parse_scenario(bad, "<test>")


def test_patrol_preset_learner_downloads_and_flies_its_mission_target_patrols() -> None:
    from autopilot_emulator.mavlink_client import MavClient
    from autopilot_emulator.transports import MemoryLink
    from scenarios.presets import resolve
    from sim_bridge.bridge import SimLoop
    from sim_bridge.scenario_sim import ScenarioSim

    class PresetRig:
        """The patrol preset with the learner's endpoint on an in-memory link."""

        def __init__(self) -> None:
            self.ss = ScenarioSim(resolve("patrol"))
            self.loop = SimLoop(self.ss.sim, stepper=self.ss)
            self.ep = self.loop.endpoint(1)
            self.mem = MemoryLink()
            self.ep.add_link(self.mem.vehicle, "gcs")
            self.client = MavClient(self.mem.client)

        def step(self) -> list[Any]:
            for _ in range(self.loop.poll_every):
                self.loop.step()
            return self.client.recv()

    rig = PresetRig()
    got = download(rig)  # type: ignore[arg-type]
    assert [(m.command, round(m.z, 1)) for m in got] == [(WPT, 10.0)] * 3
    rig.client.command(M.MAV_CMD_MISSION_START)
    msgs: list[Any] = []
    for _ in range(40 * 50):
        msgs += rig.step()
        if rig.ep.commander.navigator.finished:
            break
    assert (M.MAV_CMD_MISSION_START, M.MAV_RESULT_ACCEPTED) in [
        (m.command, m.result) for m in of_type(msgs, "COMMAND_ACK")]
    assert rig.ep.commander.navigator.finished
    n, e, d = rig.ss.learner.airframe.read_position_velocity()[:3]
    assert math.hypot(n - 20.0, e - 10.0) < 2.0 and abs(d + 10.0) < 0.8
    target = rig.ss.target
    assert target is not None
    assert target.autopilot.commander.nav_state is NavState.AUTO_MISSION
    assert target.autopilot.commander.navigator.reached_count >= 2  # speed, first corner
    assert not rig.ss.events()  # no collision, no geofence violation


def test_rtl_returns_to_the_closest_rally_point_and_arming_outside_the_fence_is_denied() -> None:
    rig = Rig(params={"RTL_RETURN_ALT": 5.0})
    c = rig.client
    rally = [item_int(c, 0, 30.0, 0.0, 10.0, M.MAV_CMD_NAV_RALLY_POINT, 2),
             item_int(c, 1, -40.0, 0.0, 10.0, M.MAV_CMD_NAV_RALLY_POINT, 2)]
    assert ack_results(upload(rig, rally, mission_type=2)) == [M.MAV_MISSION_ACCEPTED]
    rig.takeoff()
    rig.setpoint = PositionTarget.position_ned(22.0, 0.0, -5.0, yaw=0.0)
    rig.run(1.2)
    c.set_mode_px4(6)
    fly(rig, 12)
    c.command(M.MAV_CMD_NAV_RETURN_TO_LAUNCH)
    rig.setpoint = None
    fly(rig, 40, until=lambda: rig.cmd.landed)
    n, e, _ = rig.position()
    assert rig.cmd.landed and math.hypot(n - 30.0, e) < 1.5  # 8 m to the rally point, 22 home
    # A fence that excludes where the vehicle stands: arming is refused (PX4's preflight check).
    rig2 = Rig()
    poly = [item_int(rig2.client, i, n, e, 0.0, M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION, 1,
                     p1=4) for i, (n, e) in enumerate([(10, 10), (20, 10), (20, 20), (10, 20)])]
    upload(rig2, poly, mission_type=1)
    rig2.client.command(ARM, 1.0)
    msgs = rig2.step()
    assert rig2.acks(msgs) == [(ARM, M.MAV_RESULT_TEMPORARILY_REJECTED)]
    assert "Arming denied: vehicle outside geofence" in texts(msgs)


def test_random_mission_traffic_never_breaks_the_handler() -> None:
    """2,000 mission-protocol messages with random fields (NaN, inf, huge counts, every
    frame and command id, all three stores and garbage types) from two senders: every one is
    handled (no handler error), the stores only ever hold items that pass the check, and a
    clean upload still works afterwards."""
    import numpy as np

    from autopilot_emulator.mission import check_item

    rng = np.random.default_rng(7)
    rig = Rig()
    c = rig.client
    specials = [math.nan, math.inf, -math.inf, 0.0, -1.0, 1e9, 3.0]

    def f() -> float:
        return float(rng.choice(specials)) if rng.uniform() < 0.3 else float(rng.normal(0, 50))

    def i32() -> int:
        return int(rng.integers(-2**31, 2**31))

    for k in range(2000):
        c.codec.srcSystem = 255 if rng.uniform() < 0.8 else 42
        mtype = int(rng.choice([0, 1, 2, 3, 255]))
        seq = int(rng.integers(0, 6))
        kind = int(rng.integers(0, 8))
        if kind == 0:
            msg = c.codec.mission_count_encode(1, 1, int(rng.integers(0, 65_536)) if
                                               rng.uniform() < 0.2 else int(rng.integers(0, 6)),
                                               mtype)
        elif kind == 1:
            msg = c.codec.mission_item_int_encode(
                1, 1, seq, int(rng.integers(0, 12)), int(rng.choice([16, 21, 22, 178, 5000, 177,
                                                                     19, 20, 31999, 183])),
                0, 1, f(), f(), f(), f(), i32(), i32(), f(), mtype)
        elif kind == 2:
            msg = c.codec.mission_item_encode(1, 1, seq, int(rng.integers(0, 12)), 16, 0, 1,
                                              f(), f(), f(), f(), f(), f(), f(), mtype)
        elif kind == 3:
            msg = c.codec.mission_request_int_encode(1, 1, seq, mtype)
        elif kind == 4:
            msg = c.codec.mission_request_list_encode(1, 1, mtype)
        elif kind == 5:
            msg = c.codec.mission_ack_encode(1, 1, int(rng.integers(0, 16)), mtype)
        elif kind == 6:
            msg = c.codec.mission_clear_all_encode(1, 1, mtype)
        else:
            msg = c.codec.mission_set_current_encode(1, 1, seq)
        c.send(msg)
        if k % 5 == 0:
            rig.step()
    rig.run(6.0)  # any transfer left open times out
    assert "handler_error" not in rig.ep.rejected.counts
    assert {"MAV_MISSION_ACCEPTED", "MAV_MISSION_ERROR", "MAV_MISSION_NO_SPACE",
            "MAV_MISSION_UNSUPPORTED_FRAME"} <= set(rig.ep.mission.results)
    for t in (0, 1, 2):
        assert all(check_item(it, t) == M.MAV_MISSION_ACCEPTED
                   for it in rig.cmd.missions.items(t))
    c.codec.srcSystem = 255
    assert ack_results(upload(rig, square(c))) == [M.MAV_MISSION_ACCEPTED]


def test_gf_action_none_checks_nothing_and_keeps_the_fast_tick() -> None:
    rig, got, _ = _fly_out({"GF_ACTION": 0, "GF_MAX_HOR_DIST": 20.0})
    assert not any(t.startswith("Geofence") for t in texts(got))
    assert rig.cmd.nav_state is NavState.OFFBOARD and rig.position()[0] > 30.0
    assert not rig.cmd.needs_python_tick
    rig.cmd.params.set("GF_ACTION", 2)
    assert rig.cmd.needs_python_tick  # the compiled OFFBOARD tick would skip the check


@pytest.mark.parametrize("fast", [False, True])
def test_geofence_and_link_loss_act_on_the_compiled_path_as_on_the_python_one(fast: bool) -> None:
    """``LockstepSim.advance`` in long stretches (the environments' path): with a geofence or a
    watched GCS link the compiled OFFBOARD tick declines, so the breach is caught in the same
    tick as on the Python reference, and the flights are identical to the bit."""
    from tests.compiled_helpers import require_compiled
    from tests.flight_helpers import Flight

    require_compiled()

    def run(fast_ticks: bool) -> tuple[list[tuple[float, ...]], Flight]:
        f = Flight(params={"GF_MAX_HOR_DIST": 15.0, "GF_ACTION": 2}, inner_loop="compiled")
        f.sim.fast_ticks = fast_ticks
        f.cmd.gcs_heartbeat(f.now)
        f.takeoff(5.0)
        sp = PositionTarget.velocity_ned(4.0, 0.0, 0.0, yaw=0.0)
        trace = []
        for _ in range(80):
            if f.cmd.nav_state is NavState.OFFBOARD or f.cmd.nav_state is NavState.AUTO_LOITER \
                    and len(trace) < 3:
                f.setpoint(sp)
            if len(trace) == 2:
                assert f.set_mode(NavState.OFFBOARD).accepted
            f.sim.advance(25)
            trace.append((*f.v.airframe.read_position_velocity(), float(len(
                f.cmd.mode_history))))
        return trace, f

    ref, fr = run(False)
    got, fg = run(fast)
    assert got == ref
    assert fg.cmd.nav_state is NavState.AUTO_LOITER  # GF_ACTION 2: Hold at the breach
    assert fg.cmd.needs_python_tick
    said = [t for _, t in fg.cmd.statustext]
    assert "Geofence breached: 15 m from home, GF_MAX_HOR_DIST 15 m" in said, said
    # Held at the point where it crossed 15 m (the brake overshoots and settles back).
    assert 14.5 < fg.v.airframe.read_position_velocity()[0] < 16.0
