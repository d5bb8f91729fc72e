"""Frame and quaternion conversions round-trip (sim_bridge.frames)."""

import itertools
import math

import pytest

from sim_bridge import frames as f

ANGLES = [-3.0, -1.2, -0.3, 0.0, 0.4, 1.1, 2.9]


def _close(a, b, tol=1e-9):
    return all(abs(x - y) <= tol for x, y in zip(a, b, strict=True))


GRID = list(itertools.product(ANGLES, [-1.4, -0.5, 0.0, 0.7, 1.3], ANGLES))


@pytest.mark.parametrize("roll,pitch,yaw", GRID)
def test_euler_quaternion_round_trip(roll, pitch, yaw):
    q = f.quat_from_euler(roll, pitch, yaw)
    assert math.isclose(sum(c * c for c in q), 1.0, rel_tol=1e-12)
    r2, p2, y2 = f.euler_from_quat(q)
    assert math.isclose(f.wrap_pi(r2 - roll), 0.0, abs_tol=1e-9)
    assert math.isclose(p2, pitch, abs_tol=1e-9)
    assert math.isclose(f.wrap_pi(y2 - yaw), 0.0, abs_tol=1e-9)


def test_quaternion_rotates_body_into_world():
    # Yaw 90 deg: body forward points east.
    q = f.quat_from_euler(0.0, 0.0, math.pi / 2)
    assert _close(f.quat_rotate(q, (1.0, 0.0, 0.0)), (0.0, 1.0, 0.0))
    # Pitch up 90 deg: body forward points up (NED -z).
    q = f.quat_from_euler(0.0, math.pi / 2, 0.0)
    assert _close(f.quat_rotate(q, (1.0, 0.0, 0.0)), (0.0, 0.0, -1.0))
    # Roll right 90 deg: body right (y) points down.
    q = f.quat_from_euler(math.pi / 2, 0.0, 0.0)
    assert _close(f.quat_rotate(q, (0.0, 1.0, 0.0)), (0.0, 0.0, 1.0))


@pytest.mark.parametrize("roll,pitch,yaw", [(0.3, -0.2, 2.0), (-1.0, 0.5, -2.5), (0, 0, 0)])
def test_rotate_inverse_and_dcm(roll, pitch, yaw):
    q = f.quat_from_euler(roll, pitch, yaw)
    v = (0.3, -1.7, 2.2)
    assert _close(f.quat_rotate_inverse(q, f.quat_rotate(q, v)), v)
    bx = f.quat_rotate(q, (1.0, 0.0, 0.0))
    by = f.quat_rotate(q, (0.0, 1.0, 0.0))
    bz = f.quat_rotate(q, (0.0, 0.0, 1.0))
    assert _close(f.quat_dcm_z(q), bz)
    q2 = f.quat_from_dcm_columns(bx, by, bz)
    assert _close(f.quat_canonical(q2), f.quat_canonical(q))
    assert _close(f.quat_mul(q, f.quat_conj(q)), (1.0, 0.0, 0.0, 0.0))


@pytest.mark.parametrize("src,dst", [((0, 0, 1), (0, 0.6, 0.8)), ((1, 0, 0), (0, 1, 0)),
                                     ((0, 0, 1), (0, 0, -1)), ((0.6, 0.8, 0), (0.6, 0.8, 0))])
def test_quat_from_two_vectors_maps_src_onto_dst(src, dst):
    q = f.quat_from_two_vectors(src, dst)
    assert _close(f.quat_rotate(q, src), dst, 1e-9)


def test_heading_frame_round_trip():
    for yaw in ANGLES:
        n, e = f.heading_to_ned(2.0, -0.5, yaw)
        assert _close(f.ned_to_heading(n, e, yaw), (2.0, -0.5))
    assert _close(f.heading_to_ned(1.0, 0.0, math.pi / 2), (0.0, 1.0))


def test_ned_enu_round_trip():
    v = (1.0, 2.0, -3.0)
    assert f.ned_to_enu(v) == (2.0, 1.0, 3.0)
    assert f.enu_to_ned(f.ned_to_enu(v)) == v


def test_geodetic_round_trip_and_scale():
    o = f.GeoOrigin()
    lat, lon, alt = o.geodetic_from_ned(150.0, -70.0, -30.0)
    assert _close(o.ned_from_geodetic(lat, lon, alt), (150.0, -70.0, -30.0), 1e-6)
    assert math.isclose(alt, o.alt_m + 30.0)
    # One arc-second of latitude is about 30.9 m.
    n, _, _ = o.ned_from_geodetic(o.lat_deg + 1 / 3600, o.lon_deg, o.alt_m)
    assert 30.8 < n < 31.0


def test_wrap_pi():
    assert math.isclose(f.wrap_pi(3 * math.pi / 2), -math.pi / 2)
    assert math.isclose(f.wrap_pi(-3 * math.pi / 2), math.pi / 2)
    assert f.wrap_pi(0.5) == 0.5
