"""Traffic drones are MAVLink clients of their own vehicles: their commands are validated and
counted by the vehicle's endpoint, written to the bridge's .tlog (pymavlink reads them back)
and replayed from it to the same flight."""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path
from typing import Any

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from autopilot_emulator.link import COMPID
from autopilot_emulator.messages import NavState
from autopilot_emulator.transports import MemoryLink
from scenarios.presets import resolve
from sim_bridge.bridge import Bridge, BridgeConfig, replay
from sim_bridge.traffic import STATION_SYSID_BASE, station_sysid

SETPOINT = "SET_POSITION_TARGET_LOCAL_NED"


def _record(tmp_path: Path, scenario: str, seconds: float) -> tuple[Bridge, Path]:
    """The bridge's own stepping of ``scenario`` for ``seconds``, a ground station's link on
    the learner, every frame into a .tlog."""
    path = tmp_path / f"{scenario}.tlog"
    bridge = Bridge(BridgeConfig(scenario=scenario, urls=(), tlog=path, resolver=resolve,
                                 seed=3))
    bridge.open()
    assert bridge.loop is not None
    bridge.loop.endpoint(1).add_link(MemoryLink().vehicle, "gcs")
    for _ in range(int(round(seconds * bridge.loop.sim.physics_hz))):
        bridge.step()
    bridge.close()
    return bridge, path


def _read(path: Path) -> dict[tuple[int, int], list[Any]]:
    """Every message of the .tlog by (source sysid, source compid), read with pymavlink."""
    log = mavutil.mavlink_connection(str(path), dialect="common")
    out: dict[tuple[int, int], list[Any]] = defaultdict(list)
    while (m := log.recv_match()) is not None:
        if m.get_type() != "BAD_DATA":
            out[(m.get_srcSystem(), m.get_srcComponent())].append(m)
    return out


def test_station_sysids_are_the_pilots_own() -> None:
    assert station_sysid(2) == STATION_SYSID_BASE + 2
    with pytest.raises(ValueError, match="sysid"):
        station_sysid(STATION_SYSID_BASE + 60)  # would reach QGC's 255


def test_traffic_setpoints_in_the_bridge_tlog_and_replayed_to_zero_deviation(
        tmp_path: Path) -> None:
    bridge, path = _record(tmp_path, "open-sky-30m", 6.0)
    ss = bridge.scenario_sim
    assert ss is not None and len(ss.traffic) == 2
    log = _read(path)
    for pilot in ss.traffic:
        vs = pilot.vehicle.sysid
        sent = [m for m in log[(pilot.sysid, 190)] if m.get_type() == SETPOINT]
        # 10 Hz for 6 s; each one reached the endpoint, was handled and accepted.
        assert len(sent) == pilot.setpoints_sent == 60
        assert {m.target_system for m in sent} == {vs}
        ep = pilot.endpoint
        assert ep.handled[SETPOINT] == 60 and ep.rejected.total == 0
        assert pilot.vehicle.commander.counters.setpoints_accepted == 60
        # The switch to OFFBOARD, as a ground station sees it: the command, its ACK, the
        # vehicle's HEARTBEATs.
        modes = [m for m in log[(pilot.sysid, 190)] if m.get_type() == "COMMAND_LONG"
                 and m.command == mavlink.MAV_CMD_DO_SET_MODE]
        assert [(m.param2, m.target_system) for m in modes] == [(6.0, vs)]
        acks = [(m.command, m.result, m.target_system) for m in log[(vs, COMPID)]
                if m.get_type() == "COMMAND_ACK"]
        assert (mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_RESULT_ACCEPTED, pilot.sysid) in acks
        beats = [mavutil.interpret_px4_mode(m.base_mode, m.custom_mode)
                 for m in log[(vs, COMPID)] if m.get_type() == "HEARTBEAT"]
        assert beats[0] == "LOITER" and beats[-1] == "OFFBOARD"
        assert pilot.connected and pilot.mode is NavState.OFFBOARD and pilot.armed
        assert not pilot.landed
        lpn = [m for m in log[(vs, COMPID)] if m.get_type() == "LOCAL_POSITION_NED"]
        assert len(lpn) == 6  # 1 Hz, asked for by the pilot
    out = replay(path, resolver=resolve)
    assert out["scenario"] == "open-sky-30m" and out["sysid"] == 1
    assert out["incoming_by_sysid"][2] > 60 and out["incoming_by_sysid"][3] > 60
    assert out["position_samples_compared"] == out["position_samples"] > 12
    assert out["max_position_deviation_by_sysid_m"] == {1: 0.0, 2: 0.0, 3: 0.0}


def test_traffic_mission_upload_in_the_tlog_and_replayed(tmp_path: Path) -> None:
    bridge, path = _record(tmp_path, "patrol", 4.0)
    ss = bridge.scenario_sim
    assert ss is not None
    pilot = ss.traffic[0]
    vs = pilot.vehicle.sysid
    log = _read(path)
    sent = [m.get_type() for m in log[(pilot.sysid, 190)]]
    n = pilot.vehicle.commander.missions.count(0)
    assert n == len(pilot.spec.mission) + 2  # DO_CHANGE_SPEED, the waypoints, DO_JUMP
    assert sent.count("MISSION_COUNT") == 1 and sent.count("MISSION_ITEM_INT") == n
    answers = [m for m in log[(vs, COMPID)] if m.get_type() == "MISSION_ACK"]
    assert [(m.type, m.target_system) for m in answers] == [(mavlink.MAV_MISSION_ACCEPTED,
                                                              pilot.sysid)]
    commands = [m.command for m in log[(pilot.sysid, 190)] if m.get_type() == "COMMAND_LONG"]
    assert mavlink.MAV_CMD_DO_SET_MODE in commands
    assert pilot.vehicle.commander.nav_state is NavState.AUTO_MISSION
    assert not pilot.connected  # it let go
    out = replay(path, resolver=resolve)
    assert out["max_position_deviation_m"] == 0.0
    assert set(out["max_position_deviation_by_sysid_m"]) == {1, vs}


def test_pilot_learns_a_mode_change_from_the_heartbeat_and_switches_back() -> None:
    """Thrown out of OFFBOARD (a failsafe's LOITER, here set on the commander directly), the
    pilot sees it in the next HEARTBEAT (1 Hz) and asks for OFFBOARD again: it knows its
    vehicle only from what the link brings."""
    from sim_bridge.scenario_sim import ScenarioSim

    ss = ScenarioSim(resolve("open-sky-30m"))
    pilot = ss.traffic[0]
    cmd = pilot.vehicle.commander
    ss.run(2.02)
    assert cmd.nav_state is NavState.OFFBOARD and pilot.mode is NavState.OFFBOARD
    assert cmd.set_mode(NavState.AUTO_LOITER, ss.time_s).accepted
    ss.run(0.9)  # to t = 2.92: no HEARTBEAT since t = 2
    assert cmd.nav_state is NavState.AUTO_LOITER and pilot.mode is NavState.OFFBOARD
    ss.run(0.1)  # the HEARTBEAT of t = 3 says LOITER; the pilot's DO_SET_MODE follows it
    assert cmd.nav_state is NavState.OFFBOARD
    assert [t for t, s in cmd.mode_history if s is NavState.OFFBOARD][-1] == pytest.approx(3.0)
    assert pilot.endpoint.acks == {"MAV_RESULT_ACCEPTED": 4}  # 2 intervals, 2 mode switches
