"""MAVProxy (PyPI ``MAVProxy``) loads a QGC waypoint file and flies it in AUTO (PX4's mission).

    python tests/clients/mavproxy_mission.py PORT STATE_DIR

Writes ``square.waypoints`` (QGC WPL 110: NAV_TAKEOFF to 5 m, three NAV_WAYPOINTs of a 12 m
square, NAV_LAND at the fourth corner, heights above home) into STATE_DIR, then drives
MAVProxy's console like a person: ``wp load square.waypoints``, ``wp list`` (downloads it
back), ``arm throttle`` and the mode change to AUTO, then waits for the mission's waypoints, the
landing and the disarm.

MAVProxy 1.8 cannot name PX4's mission mode: ``mode AUTO`` answers "Unknown mode" (pymavlink's
px4_map has no AUTO) and ``mode MISSION`` breaks inside MAVProxy (the px4_map tuple reaches
command_long_send, as for ``mode TAKEOFF``). So after trying ``mode AUTO`` the client sends the
command that mode change is, ``long DO_SET_MODE 1 4 4`` (custom mode, main AUTO, sub MISSION),
as QGC's mode menu does. Prints one JSON object as last line.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from mavproxy_flight import VEHICLE_HEARD_US, Console  # noqa: E402

from sim_bridge.frames import GeoOrigin  # noqa: E402

ORIGIN = GeoOrigin()
CORNERS_M = [(0.0, 0.0), (12.0, 0.0), (12.0, 12.0), (0.0, 12.0)]
"""North/east of the square's corners from home, m."""
HEIGHT_M = 5.0


def write_plan(path: Path) -> list[tuple[float, float]]:
    """The QGC WPL 110 file; returns the corners' (lat, lon)."""
    lines = ["QGC WPL 110"]
    latlon = []
    for n, e in CORNERS_M:
        lat, lon, _ = ORIGIN.geodetic_from_ned(n, e, 0.0)
        latlon.append((lat, lon))
    # seq current frame command p1 p2 p3 p4 x y z autocontinue (frame 3: height above home)
    rows = [(22, *latlon[0]), (16, *latlon[1]), (16, *latlon[2]), (21, *latlon[3])]
    for seq, (cmd, lat, lon) in enumerate(rows):
        z = 0.0 if cmd == 21 else HEIGHT_M
        lines.append(f"{seq}\t{int(seq == 0)}\t3\t{cmd}\t0\t0\t0\t0\t{lat:.8f}\t{lon:.8f}\t"
                     f"{z:.2f}\t1")
    path.write_text("\n".join(lines) + "\n")
    return latlon


def main(port: int, state_dir: Path) -> int:
    plan = state_dir / "square.waypoints"
    write_plan(plan)
    con = Console(port, state_dir)
    seen: dict[str, str] = {}
    t0 = time.monotonic()
    try:
        seen["vehicle"] = con.expect("Detected vehicle 1:1")
        seen["mode"] = con.expect("Mode LOITER")
        seen["heard_us"] = con.expect_seen(VEHICLE_HEARD_US)
        con.send(f"wp load {plan}")
        seen["loaded"] = con.expect("Sent all 4 waypoints")
        seen["upload_ack"] = con.expect("Got MISSION_ACK: TYPE_MISSION: ACCEPTED")
        con.send("wp list")
        seen["listed"] = con.expect("Saved 4 waypoints")
        con.send("arm throttle")
        seen["armed"] = con.expect("ARMED")
        con.send("mode AUTO")
        seen["mode_auto"] = con.expect("Unknown mode")
        con.send("long DO_SET_MODE 1 4 4")
        seen["mode_ack"] = con.expect("DO_SET_MODE: ACCEPTED")
        seen["mission_mode"] = con.expect("MISSION>")
        seen["waypoint_3"] = con.expect("waypoint 3")
        seen["landed"] = con.expect("Landing detected")
        seen["disarmed"] = con.expect("DISARMED")
    finally:
        con.close()
    listed = [line for line in con.transcript
              if line.split(" ", 1)[0] in ("16", "21", "22") and "p1=" in line]
    print(json.dumps({"ok": True, "seen": seen, "listed": listed,
                      "wall_s": round(time.monotonic() - t0, 1)}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(int(sys.argv[1]), Path(sys.argv[2])))
