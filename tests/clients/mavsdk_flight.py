"""A MAVSDK (native binding, PyPI ``mavsdk`` >= 4) flight against a MAVLink endpoint.

    python tests/clients/mavsdk_flight.py PORT

Listens on udp 127.0.0.1:PORT (the bridge's ``udpout`` target, as MAVSDK listens on 14540
for PX4 SITL), then: connect, wait for a global position and home, arm, take off, offboard
with set_velocity_body then set_velocity_ned, read position / attitude telemetry, stop
offboard (Hold), land, wait for the disarm. Prints one JSON object with what it saw as its
last line; exits non-zero at the first failure.

Every wait is for an event or for simulated time (the vehicle's ATTITUDE time_boot_ms, its
clock), never for a wall-clock interval: a loaded machine runs the real-time bridge late and
only takes longer; the HANG_S limits fail only a vehicle that stopped answering.
"""

from __future__ import annotations

import json
import sys
import time
from typing import Any

from mavsdk import ComponentType, Configuration, Mavsdk
from mavsdk.plugins.action import Action
from mavsdk.plugins.offboard import Offboard, VelocityBodyYawspeed, VelocityNedYaw
from mavsdk.plugins.telemetry import Telemetry

HANG_S = 120.0
"""The limit of every wait here: a guard against a hang, not a speed bound."""


def wait_for(what: str, cond: Any, timeout_s: float = HANG_S) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return
        time.sleep(0.05)
    raise TimeoutError(f"timed out waiting for {what}")


class Flight:
    """A MAVSDK session with the first autopilot heard on udp 127.0.0.1:PORT; ``out`` collects
    what it saw (``modes``: each flight mode when it changed)."""

    def __init__(self, port: int) -> None:
        self.out: dict[str, Any] = {"modes": []}
        cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
        self.mav = Mavsdk(cfg)
        self.mav.add_any_connection(f"udpin://127.0.0.1:{port}")
        system = self.mav.first_autopilot(HANG_S)
        if system is None:
            raise TimeoutError("no autopilot discovered")
        self.system = system
        self.tel, self.act, self.off = Telemetry(system), Action(system), Offboard(system)

    def mode(self) -> str:
        name = str(self.tel.flight_mode().name)
        modes = self.out["modes"]
        if not modes or modes[-1] != name:
            modes.append(name)
        return name

    def alt(self) -> float:
        return float(self.tel.position().relative_altitude_m)

    def sim_s(self) -> float:
        """The vehicle's simulated time, s (the last ATTITUDE's time_boot_ms)."""
        return float(self.tel.attitude_euler().timestamp_us) / 1e6

    def fly_for(self, sim_seconds: float, every: Any = None) -> list[Any]:
        """Until ``sim_seconds`` of the vehicle's simulated time have passed (modes noted),
        with ``every()``'s values, sampled every 0.1 s of wall clock, the last one once the time
        is up."""
        out: list[Any] = []
        t_end = self.sim_s() + sim_seconds
        deadline = time.monotonic() + HANG_S + 10.0 * sim_seconds
        while True:
            done = self.sim_s() >= t_end  # read first: the last sample is from the end
            self.mode()
            if every is not None:
                out.append(every())
            if done:
                return out
            if time.monotonic() > deadline:
                raise TimeoutError(f"the vehicle's clock did not run {sim_seconds:g} s")
            time.sleep(0.1)

    def wait_position_and_home(self, timeout_s: float = HANG_S) -> None:
        tel = self.tel
        wait_for("global position and home", lambda: tel.health().is_global_position_ok
                 and tel.health().is_home_position_ok, timeout_s)
        self.mode()

    def take_off(self, altitude_m: float = 3.0) -> None:
        """Arm and take off to ``altitude_m``; returns in HOLD at that height."""
        act, out = self.act, self.out
        act.set_takeoff_altitude(altitude_m)
        out["takeoff_altitude_param_m"] = act.get_takeoff_altitude()
        act.arm()
        wait_for("armed", self.tel.armed)
        act.takeoff()
        wait_for(f"takeoff to {altitude_m:g} m",
                 lambda: self.mode() == "HOLD" and self.alt() > altitude_m - 0.5)
        out["alt_after_takeoff_m"] = self.alt()

    def fly_offboard(self) -> None:
        """OFFBOARD: 6 s of set_velocity_body (2 m/s forward, 20 deg/s yaw), then 6 s of
        set_velocity_ned (2 m/s east, yaw 90 deg), in simulated time (what 3 s of wall clock
        each gave at the tests' --speed 2 on an idle machine); leaves that last setpoint
        streaming."""
        tel, off, out = self.tel, self.off, self.out
        off.set_velocity_body(VelocityBodyYawspeed(0.0, 0.0, 0.0, 0.0))
        off.start()
        wait_for("offboard", lambda: self.mode() == "OFFBOARD")
        p0 = tel.position_velocity_ned().position
        off.set_velocity_body(VelocityBodyYawspeed(2.0, 0.0, 0.0, 20.0))
        self.fly_for(6.0)
        out["yaw_after_body_deg"] = tel.attitude_euler().yaw_deg
        off.set_velocity_ned(VelocityNedYaw(0.0, 2.0, 0.0, 90.0))
        self.fly_for(6.0)
        pv = tel.position_velocity_ned()
        out["velocity_ned_m_s"] = [pv.velocity.north_m_s, pv.velocity.east_m_s,
                                   pv.velocity.down_m_s]
        out["moved_m"] = [pv.position.north_m - p0.north_m, pv.position.east_m - p0.east_m]
        q = tel.attitude_quaternion()
        out["quaternion_norm"] = (q.w * q.w + q.x * q.x + q.y * q.y + q.z * q.z) ** 0.5
        out["yaw_after_ned_deg"] = tel.attitude_euler().yaw_deg


def main(port: int) -> int:
    f = Flight(port)
    f.wait_position_and_home()
    f.take_off(3.0)
    f.fly_offboard()
    f.off.stop()
    wait_for("hold after offboard stop", lambda: f.mode() == "HOLD")
    f.act.land()
    wait_for("landed and disarmed", lambda: (f.mode(), not f.tel.armed())[1])
    f.out["in_air_at_end"] = f.tel.in_air()
    f.out["ok"] = True
    print(json.dumps(f.out), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(int(sys.argv[1])))
