"""Lockstep stepping: one clock for many vehicles, deterministic trajectories."""

import math

from autopilot_emulator.messages import CommandLong, NavState, PositionTarget
from sim_bridge.airframe import AirframeConfig
from sim_bridge.lockstep import LockstepSim
from tests.flight_helpers import ARM, SET_MODE, TAKEOFF

NAN = math.nan


def _fly(seed: int) -> list[tuple[float, ...]]:
    sim = LockstepSim(seed=seed)
    a = sim.add_vehicle()
    b = sim.add_vehicle(AirframeConfig(start_north_m=5.0, start_yaw_rad=1.0))
    for v in (a, b):
        c = v.autopilot.commander
        assert c.handle_command(CommandLong(ARM, (1.0,) + (0.0,) * 6), sim.time_s).accepted
        assert c.handle_command(CommandLong(TAKEOFF, (NAN,) * 6 + (c.origin.alt_m + 6,)),
                                sim.time_s).accepted
    sim.run(10.0)
    ca = a.autopilot.commander
    track = []
    for i in range(500):
        if i % 5 == 0:
            ca.set_position_target(
                PositionTarget.velocity_ned(math.sin(i / 50), 1.0, -0.2, yaw=0.3), sim.time_s)
        if i == 5:
            ca.handle_command(CommandLong(SET_MODE, (1.0, 6.0) + (0.0,) * 5), sim.time_s)
        sim.step()
        track.append(a.airframe.read_position_velocity() + b.airframe.read_position_velocity())
    assert ca.nav_state is NavState.OFFBOARD
    return track


def test_same_seed_same_commands_identical_trajectory():
    assert _fly(1) == _fly(1)  # bit for bit


def test_one_clock_for_all_vehicles():
    sim = LockstepSim()
    vs = [sim.add_vehicle(AirframeConfig(start_east_m=3.0 * i)) for i in range(3)]
    sim.run(1.0)
    assert sim.steps == 250
    assert all(v.airframe.time_s == sim.time_s == 1.0 for v in vs)
    assert [v.sysid for v in vs] == [1, 2, 3]
    assert [v.autopilot.params["MAV_SYS_ID"] for v in vs] == [1, 2, 3]


def test_vehicles_fly_independently():
    sim = LockstepSim()
    a, b = sim.add_vehicle(), sim.add_vehicle(AirframeConfig(start_north_m=10.0))
    c = a.autopilot.commander
    c.handle_command(CommandLong(ARM, (1.0,) + (0.0,) * 6), sim.time_s)
    c.handle_command(CommandLong(TAKEOFF, (NAN,) * 7), sim.time_s)
    sim.run(8.0)
    assert -a.airframe.read_position_velocity()[2] > 2.0
    assert b.airframe.on_ground() and not b.autopilot.commander.armed
