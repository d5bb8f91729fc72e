"""MAVSDK's Mission and Geofence plugins (native binding, PyPI ``mavsdk`` >= 4) against a
MAVLink endpoint.

    python tests/clients/mavsdk_mission.py PORT mission
    python tests/clients/mavsdk_mission.py PORT geofence

``mission``: upload a 4-waypoint mission (a 20 m x 20 m square at 5 m, 4 m/s, the last item a
LAND), download it back, arm, start it, record every progress report until the mission is
finished, wait for the landing and the disarm.

``geofence``: set GF_ACTION (Param plugin) to Return, upload an inclusion polygon (a 30 m
square around home), take off, fly offboard east at 3 m/s out of it and record the modes
(the breach action: RTL), the landing back at home and the disarm.

Prints one JSON object with what it saw as its last line; exits non-zero at the first failure.
"""

from __future__ import annotations

import json
import math
import sys
from typing import Any

from mavsdk.plugins.geofence import FenceType, Geofence, GeofenceData, Point, Polygon
from mavsdk.plugins.mission import Mission, MissionItem, MissionPlan
from mavsdk.plugins.offboard import VelocityNedYaw
from mavsdk.plugins.param import Param

sys.path.insert(0, str(__import__("pathlib").Path(__file__).resolve().parent))
from mavsdk_flight import Flight, wait_for  # noqa: E402

EARTH_M_PER_DEG = 111_320.0
"""Metres per degree of latitude near the SITL home (good to 0.5 % for offsets of metres)."""
SQUARE_M = [(0.0, 0.0), (20.0, 0.0), (20.0, 20.0), (0.0, 20.0)]
"""The mission's corners, north/east metres from home."""


def offset(lat: float, lon: float, north_m: float, east_m: float) -> tuple[float, float]:
    return (lat + north_m / EARTH_M_PER_DEG,
            lon + east_m / (EARTH_M_PER_DEG * math.cos(math.radians(lat))))


def home(f: Flight) -> tuple[float, float]:
    h = f.tel.home()
    return h.latitude_deg, h.longitude_deg


def ned(f: Flight) -> list[float]:
    p = f.tel.position_velocity_ned().position
    return [p.north_m, p.east_m, p.down_m]


def fly_mission(f: Flight, out: dict[str, Any]) -> None:
    f.tel.set_rate_position_velocity_ned(25.0)  # the GCS link's 1 Hz is too coarse here
    lat0, lon0 = home(f)
    items = []
    for i, (n, e) in enumerate(SQUARE_M):
        lat, lon = offset(lat0, lon0, n, e)
        action = MissionItem.VehicleAction.LAND if i == len(SQUARE_M) - 1 else \
            MissionItem.VehicleAction.NONE
        items.append(MissionItem(lat, lon, 5.0, 4.0, True, acceptance_radius_m=1.0,
                                 vehicle_action=action))
    mission = Mission(f.system)
    mission.upload_mission(MissionPlan(items))
    back = mission.download_mission()
    out["downloaded"] = [[round(it.latitude_deg, 7), round(it.longitude_deg, 7),
                          round(it.relative_altitude_m, 2)] for it in back.mission_items]
    out["uploaded"] = [[round(it.latitude_deg, 7), round(it.longitude_deg, 7),
                        round(it.relative_altitude_m, 2)] for it in items]
    progress: list[list[int]] = []
    mission.subscribe_mission_progress(
        lambda p, _ud: progress.append([p.current, p.total]))
    f.act.arm()
    wait_for("armed", f.tel.armed)
    mission.start_mission()
    corners: list[list[float]] = []
    seen = {-1}

    def track() -> bool:
        f.mode()
        if progress and progress[-1][0] not in seen and progress[-1][0] > 0:
            seen.add(progress[-1][0])
            corners.append(ned(f))  # where the vehicle was when the next item became current
        return bool(mission.is_mission_finished())

    wait_for("mission finished", track)
    out["finished_position_ned_m"] = ned(f)
    wait_for("landed and disarmed", lambda: (f.mode(), not f.tel.armed())[1])
    out["progress"] = progress
    out["corners_ned_m"] = corners
    out["final_position_ned_m"] = ned(f)
    out["in_air_at_end"] = f.tel.in_air()


def fly_geofence(f: Flight, out: dict[str, Any]) -> None:
    f.tel.set_rate_position_velocity_ned(25.0)
    param = Param(f.system)
    param.set_param_int("GF_ACTION", 3)  # Return
    param.set_param_float("RTL_RETURN_ALT", 5.0)  # a short return: climb to 5 m only
    out["gf_action"] = param.get_param_int("GF_ACTION")
    lat0, lon0 = home(f)
    corners = [offset(lat0, lon0, n, e) for n, e in
               ((-15.0, -15.0), (15.0, -15.0), (15.0, 15.0), (-15.0, 15.0))]
    fence = Geofence(f.system)
    fence.upload_geofence(GeofenceData(
        [Polygon([Point(la, lo) for la, lo in corners], FenceType.INCLUSION)], []))
    f.take_off(3.0)
    f.off.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 90.0))
    f.off.start()
    wait_for("offboard", lambda: f.mode() == "OFFBOARD")
    f.off.set_velocity_ned(VelocityNedYaw(0.0, 3.0, 0.0, 90.0))
    east_max = [0.0]

    def breached() -> bool:
        east_max[0] = max(east_max[0], ned(f)[1])
        return f.mode() == "RETURN_TO_LAUNCH"

    wait_for("the breach action", breached)
    out["east_at_breach_m"] = ned(f)[1]
    # (offboard.stop() would switch to Hold: the plugin's stream goes on, RTL ignores it)
    wait_for("landed and disarmed", lambda: (f.mode(), not f.tel.armed())[1])
    out["east_max_m"] = max(east_max[0], ned(f)[1])
    out["final_position_ned_m"] = ned(f)


def main(port: int, what: str) -> int:
    f = Flight(port)
    f.wait_position_and_home()
    if what == "mission":
        fly_mission(f, f.out)
    else:
        fly_geofence(f, f.out)
    f.out["ok"] = True
    print(json.dumps(f.out), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(int(sys.argv[1]), sys.argv[2]))
