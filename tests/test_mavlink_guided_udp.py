"""MAVSDK's guided flight over real UDP against ``counterdrone bridge``: goto_location,
set_current_speed and do_orbit fly as asked (positions checked), attitude, body-rate and
global-position offboard start and fly; the session's tlog replays exactly."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import pytest

from sim_bridge.bridge import replay
from sim_bridge.frames import GeoOrigin
from tests.test_mavlink_udp import bridge, free_udp_port, run_client


def ned(home: dict[str, float], p: dict[str, float]) -> tuple[float, float, float]:
    """North, east of ``p`` from ``home`` and its height above home, m."""
    o = GeoOrigin(lat_deg=home["lat"], lon_deg=home["lon"], alt_m=home["amsl_m"])
    n, e, _ = o.ned_from_geodetic(p["lat"], p["lon"], home["amsl_m"])
    return n, e, p["amsl_m"] - (home["amsl_m"] - home["rel_alt_m"])


def test_mavsdk_goto_speed_orbit_attitude_and_global_offboard(tmp_path: Path) -> None:
    port = free_udp_port()
    tlog = tmp_path / "guided.tlog"
    with bridge(["--mavlink", f"udpout:127.0.0.1:{port}", "--speed", "2", "--tlog",
                 str(tlog)], tmp_path) as b:
        seen: dict[str, Any] = run_client("mavsdk_guided.py", str(port), timeout_s=240.0)
        summary = b.stop()
    assert seen["ok"]
    home = seen["home"]
    # goto_location: the point asked (20 m N, 10 m E, 8 m above home), facing east.
    target = ned(home, {**seen["goto_target"], "rel_alt_m": 0.0})
    n, e, h = ned(home, seen["after_goto"])
    assert (n, e) == pytest.approx(target[:2], abs=0.3)
    assert h == pytest.approx(8.0, abs=0.3)
    assert 4.5 < seen["goto_max_speed_m_s"] < 5.75  # MPC_XY_CRUISE 5 m/s
    assert seen["yaw_after_goto_deg"] == pytest.approx(90.0, abs=2.0)
    # set_current_speed 2 m/s, then 12 m south at that speed.
    n2, e2, h2 = ned(home, seen["after_slow_goto"])
    assert (n2, e2, h2) == pytest.approx((target[0] - 12.0, target[1], 8.0), abs=0.3)
    assert 1.8 < seen["slow_goto_max_speed_m_s"] < 2.4
    # do_orbit: radius 6 m about the centre asked, 2 m/s, at the altitude asked; MAVSDK shows
    # PX4's orbit as POSCTL (main mode 3, sub mode ORBIT).
    c = ned(home, {**seen["orbit_center"], "rel_alt_m": 0.0})
    samples = seen["orbit_samples"]
    radii = [math.hypot(ned(home, s)[0] - c[0], ned(home, s)[1] - c[1]) for s in samples]
    assert min(radii) > 5.6 and max(radii) < 6.4, radii
    assert all(abs(ned(home, s)[2] - 8.0) < 0.3 for s in samples)
    assert all(abs(s["speed_m_s"] - 2.0) < 0.3 for s in samples)
    assert seen["mode_in_orbit"] == "POSCTL"
    # Attitude offboard: -8 deg pitch at the heading held flies forward along that heading.
    att = seen["attitude_offboard"]
    assert att["pitch_deg"] == pytest.approx(-8.0, abs=1.0)
    assert abs(att["roll_deg"]) < 1.0
    assert math.remainder(att["yaw_deg"] - att["yaw_cmd_deg"], 360.0) == pytest.approx(
        0.0, abs=2.0)
    b0, b1 = ned(home, att["before"]), ned(home, att["after"])
    yaw = math.radians(att["yaw_cmd_deg"])
    dn, de = b1[0] - b0[0], b1[1] - b0[1]
    forward, right = dn * math.cos(yaw) + de * math.sin(yaw), -dn * math.sin(yaw) + de * math.cos(
        yaw)
    assert forward > 3.0 and abs(right) < 0.1 * forward
    # Body-rate offboard (set_attitude_rate): the yaw rate asked.
    assert seen["mode_in_rates"] == "OFFBOARD"
    rates = seen["yaw_rate_deg_s"]
    assert rates and all(abs(r - 20.0) < 2.0 for r in rates), rates
    # Global-position offboard: 5 m east of home, 6 m above it, yaw 0.
    g = ned(home, seen["after_global"])
    assert g == pytest.approx((0.0, 5.0, 6.0), abs=0.3)
    assert abs(seen["yaw_after_global_deg"]) < 2.0
    assert seen["mode_after_global"] == "OFFBOARD"
    assert seen["modes"][-3:] == ["OFFBOARD", "HOLD", "LAND"]
    assert summary["rejected_total"] == 0 and summary["armed"] is False
    assert set(summary["acks"]) == {"MAV_RESULT_ACCEPTED"}
    out = replay(tlog)
    assert out["position_samples_compared"] > 10
    assert out["max_position_deviation_m"] == 0.0
