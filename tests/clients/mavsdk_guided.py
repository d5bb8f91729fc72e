"""MAVSDK's guided flight against a MAVLink endpoint: goto_location, set_current_speed,
do_orbit, attitude offboard, body-rate offboard, global-position offboard.

    python tests/clients/mavsdk_guided.py PORT

Listens on udp 127.0.0.1:PORT like ``mavsdk_flight.py``; takes off to 5 m, then flies each
plugin call and records what telemetry showed (positions as latitude/longitude/relative
altitude, speeds, modes); lands. Prints one JSON object as its last line; exits non-zero at
the first failure (a MAVSDK call that does not succeed raises).

Each leg lasts a span of simulated time (the vehicle's clock: what the same span of wall
clock at half of it gave at the test's --speed 2 on an idle machine), so a loaded machine
flies the same legs, only later; the waits' limits (HANG_S) guard a hang.
"""

from __future__ import annotations

import json
import math
import sys
from typing import Any

from mavsdk.plugins.action import OrbitYawBehavior
from mavsdk.plugins.offboard import Attitude, AttitudeRate, PositionGlobalYaw

from tests.clients.mavsdk_flight import Flight, wait_for

EARTH_M_PER_DEG = 111_195.0
"""Metres per degree of latitude (spherical earth, enough for the offsets asked here)."""


def offset(lat: float, lon: float, north_m: float, east_m: float) -> tuple[float, float]:
    return (lat + north_m / EARTH_M_PER_DEG,
            lon + east_m / (EARTH_M_PER_DEG * math.cos(math.radians(lat))))


def where(f: Flight) -> dict[str, float]:
    p = f.tel.position()
    return {"lat": p.latitude_deg, "lon": p.longitude_deg, "rel_alt_m": p.relative_altitude_m,
            "amsl_m": p.absolute_altitude_m}


def speed(f: Flight) -> float:
    v = f.tel.position_velocity_ned().velocity
    return math.hypot(v.north_m_s, v.east_m_s)


class Speeds:
    """The horizontal speed of every LOCAL_POSITION_NED MAVSDK hands on while ``on`` (a
    subscription: no sample missed, as polling on a loaded machine could miss the peak)."""

    def __init__(self, f: Flight) -> None:
        self.on = False
        self.values: list[float] = []
        f.tel.subscribe_position_velocity_ned(self._update)

    def _update(self, pv: Any, _user_data: Any = None) -> None:
        if self.on:
            self.values.append(math.hypot(pv.velocity.north_m_s, pv.velocity.east_m_s))

    def during(self, f: Flight, sim_seconds: float) -> float:
        """The top speed over ``sim_seconds`` of simulated time from now."""
        self.values, self.on = [], True
        f.fly_for(sim_seconds, lambda: self.values.append(speed(f)))
        self.on = False
        return max(self.values)


def fly_for(f: Flight, sim_seconds: float, every: Any = None) -> list[Any]:
    """``sim_seconds`` of the vehicle's simulated time (Flight.fly_for)."""
    return f.fly_for(sim_seconds, every)


def main(port: int) -> int:
    f = Flight(port)
    out = f.out
    f.wait_position_and_home()
    f.take_off(5.0)
    home = where(f)
    out["home"] = home
    # goto_location: 20 m north, 10 m east, 8 m above home, facing east.
    lat, lon = offset(home["lat"], home["lon"], 20.0, 10.0)
    amsl = home["amsl_m"] - home["rel_alt_m"] + 8.0
    f.act.goto_location(lat, lon, amsl, 90.0)
    out["goto_target"] = {"lat": lat, "lon": lon, "amsl_m": amsl}
    speeds = Speeds(f)
    out["goto_max_speed_m_s"] = speeds.during(f, 28.0)
    out["after_goto"] = where(f)
    out["yaw_after_goto_deg"] = f.tel.attitude_euler().yaw_deg
    # set_current_speed, then a second goto of 12 m south.
    f.act.set_current_speed(2.0)
    lat2, lon2 = offset(lat, lon, -12.0, 0.0)
    f.act.goto_location(lat2, lon2, amsl, 90.0)
    out["slow_goto_max_speed_m_s"] = speeds.during(f, 20.0)
    out["after_slow_goto"] = where(f)
    # do_orbit: radius 6 m around a point 6 m north of here, 2 m/s, front to centre.
    here = where(f)
    clat, clon = offset(here["lat"], here["lon"], 6.0, 0.0)
    f.act.do_orbit(6.0, 2.0, OrbitYawBehavior.HOLD_FRONT_TO_CIRCLE_CENTER, clat, clon,
                   here["amsl_m"])
    out["orbit_center"] = {"lat": clat, "lon": clon, "amsl_m": here["amsl_m"]}
    fly_for(f, 16.0)
    out["orbit_samples"] = fly_for(f, 16.0, lambda: {**where(f), "speed_m_s": speed(f)})
    out["mode_in_orbit"] = f.mode()
    f.act.hold()
    wait_for("hold after orbit", lambda: f.mode() == "HOLD")
    fly_for(f, 6.0)
    # Attitude offboard: nose down 8 deg at about hover thrust, heading kept.
    yaw = f.tel.attitude_euler().yaw_deg
    f.off.set_attitude(Attitude(0.0, 0.0, yaw, 0.27))
    f.off.start()
    wait_for("offboard (attitude)", lambda: f.mode() == "OFFBOARD")
    before = where(f)
    f.off.set_attitude(Attitude(0.0, -8.0, yaw, 0.28))
    fly_for(f, 6.0)
    e = f.tel.attitude_euler()
    out["attitude_offboard"] = {"yaw_cmd_deg": yaw, "before": before, "after": where(f),
                                "pitch_deg": e.pitch_deg, "roll_deg": e.roll_deg,
                                "yaw_deg": e.yaw_deg}
    # Body-rate offboard: 20 deg/s of yaw rate, level, about hover thrust.
    f.off.set_attitude_rate(AttitudeRate(0.0, 0.0, 20.0, 0.27))
    t_rates = f.sim_s()
    rates = fly_for(f, 4.0, lambda: (f.sim_s(), f.tel.attitude_angular_velocity_body().yaw_rad_s))
    # The second half in simulated time (the last sample is from its end).
    out["yaw_rate_deg_s"] = [math.degrees(r) for t, r in rates if t >= t_rates + 2.0]
    out["mode_in_rates"] = f.mode()
    # Global-position offboard: 5 m east of home, 6 m above it, yaw 0.
    glat, glon = offset(home["lat"], home["lon"], 0.0, 5.0)
    rel_home = PositionGlobalYaw.AltitudeType.REL_HOME
    f.off.set_position_global(PositionGlobalYaw(glat, glon, 6.0, 0.0, rel_home))
    fly_for(f, 28.0)
    out["global_target"] = {"lat": glat, "lon": glon, "rel_alt_m": 6.0}
    out["after_global"] = where(f)
    out["yaw_after_global_deg"] = f.tel.attitude_euler().yaw_deg
    out["mode_after_global"] = f.mode()
    f.off.stop()
    wait_for("hold after offboard stop", lambda: f.mode() == "HOLD")
    f.act.land()
    wait_for("landed and disarmed", lambda: (f.mode(), not f.tel.armed())[1])
    out["ok"] = True
    print(json.dumps(out), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(int(sys.argv[1])))
