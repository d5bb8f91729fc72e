"""Shared helpers for flight tests: a sim with one F450 and a scripted client."""

from __future__ import annotations

import math

from pymavlink.dialects.v20 import common as mavlink

from autopilot_emulator.messages import CommandLong, ManualControl, NavState, PositionTarget
from scenarios.validate_flight import ScriptedClient
from sim_bridge.airframe import AirframeConfig
from sim_bridge.lockstep import LockstepSim, Vehicle

ARM = mavlink.MAV_CMD_COMPONENT_ARM_DISARM
SET_MODE = mavlink.MAV_CMD_DO_SET_MODE
TAKEOFF = mavlink.MAV_CMD_NAV_TAKEOFF
LAND = mavlink.MAV_CMD_NAV_LAND
RTL = mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH
NAN = math.nan


class Flight:
    """One vehicle in lockstep with convenience calls returning the commander's Result."""

    def __init__(self, params: dict[str, float] | None = None,
                 config: AirframeConfig | None = None, inner_loop: str = "auto",
                 battery_soc: float = 1.0) -> None:
        self.sim = LockstepSim(inner_loop=inner_loop)
        self.v: Vehicle = self.sim.add_vehicle(config, params, battery_soc=battery_soc)
        self.cmd = self.v.autopilot.commander
        self.client = ScriptedClient(self.sim, self.v)
        self.sim.run(0.2)

    @property
    def now(self) -> float:
        return self.sim.time_s

    def command(self, command: int, *params: float):
        p = tuple(params) + (0.0,) * (7 - len(params))
        return self.cmd.handle_command(CommandLong(command, p), self.now)  # type: ignore[arg-type]

    def set_mode(self, state: NavState):
        main, sub = state.value
        return self.command(SET_MODE, 1.0, float(main), float(sub))

    def setpoint(self, sp: PositionTarget):
        return self.cmd.set_position_target(sp, self.now)

    def sticks(self, x: int = 0, y: int = 0, z: int = 500, r: int = 0):
        return self.cmd.set_manual_control(ManualControl(x, y, z, r), self.now)

    def fly_sticks(self, seconds: float, x: int = 0, y: int = 0, z: int = 500, r: int = 0):
        """Stream MANUAL_CONTROL at 25 Hz (QGC's virtual joystick rate)."""
        n = int(round(seconds * 25))
        for _ in range(n):
            self.sticks(x, y, z, r)
            self.sim.run(0.04)

    def takeoff(self, alt: float = 10.0) -> None:
        assert self.command(ARM, 1.0).accepted
        assert self.command(TAKEOFF, *([NAN] * 6), self.cmd.origin.alt_m + alt).accepted
        assert self.sim.run_until(lambda: self.cmd.nav_state is NavState.AUTO_LOITER, 20.0)
        self.sim.run(3.0)

    def pos(self) -> tuple[float, float, float]:
        return self.v.airframe.read_position_velocity()[:3]

    def vel(self) -> tuple[float, float, float]:
        return self.v.airframe.read_position_velocity()[3:]
