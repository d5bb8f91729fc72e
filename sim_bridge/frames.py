"""Every frame and rotation conversion of the project, in one module.

Conventions: world frame NED (x north, y east, z down), body frame FRD (x forward, y right,
z down). Quaternions are Hamilton, scalar first, ``(w, x, y, z)``, and rotate body vectors into
the world frame (``v_ned = q * v_frd * q^-1``), as PX4's ``matrix::Quatf`` does. Euler angles
are the yaw-pitch-roll (3-2-1) sequence, radians.

Plain float tuples rather than numpy arrays: these run inside the 250 Hz control loop, where a
three-element numpy call costs several times the arithmetic it does.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

Quat = tuple[float, float, float, float]
Vec3 = tuple[float, float, float]

# WGS-84 ellipsoid [NIMA TR8350.2].
WGS84_A_M = 6378137.0
WGS84_F = 1.0 / 298.257223563
WGS84_E2 = WGS84_F * (2.0 - WGS84_F)
FT_TO_M = 0.3048
M_TO_FT = 1.0 / FT_TO_M
LBF_TO_N = 4.4482216152605
GRAVITY_M_S2 = 9.80665
"""Standard gravity, m/s^2 [CGPM 1901; PX4 CONSTANTS_ONE_G]: the controllers', the sensors'
and the estimator's one value (the compiled loop is configured with it)."""


def quat_from_euler(roll: float, pitch: float, yaw: float) -> Quat:
    """Quaternion of the 3-2-1 rotation (yaw, then pitch, then roll), thesis Equation III.2."""
    cr, sr = math.cos(0.5 * roll), math.sin(0.5 * roll)
    cp, sp = math.cos(0.5 * pitch), math.sin(0.5 * pitch)
    cy, sy = math.cos(0.5 * yaw), math.sin(0.5 * yaw)
    return (
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    )


def euler_from_quat(q: Quat) -> Vec3:
    """(roll, pitch, yaw) of a unit quaternion; pitch clamped at +-90 deg."""
    w, x, y, z = q
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    s = 2.0 * (w * y - z * x)
    pitch = math.copysign(0.5 * math.pi, s) if abs(s) >= 1.0 else math.asin(s)
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return roll, pitch, yaw


def quat_mul(a: Quat, b: Quat) -> Quat:
    """Hamilton product a * b."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )


def quat_conj(q: Quat) -> Quat:
    """Inverse of a unit quaternion."""
    return (q[0], -q[1], -q[2], -q[3])


def quat_normalize(q: Quat) -> Quat:
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    return (q[0] / n, q[1] / n, q[2] / n, q[3] / n)


def quat_canonical(q: Quat) -> Quat:
    """The same rotation with a non-negative scalar part (the shorter way round)."""
    return q if q[0] >= 0.0 else (-q[0], -q[1], -q[2], -q[3])


def quat_rotate(q: Quat, v: Vec3) -> Vec3:
    """Rotate v by q: a body (FRD) vector into the world (NED) frame."""
    w, x, y, z = q
    vx, vy, vz = v
    # t = 2 * cross(q_vec, v); v' = v + w t + cross(q_vec, t)
    tx = 2.0 * (y * vz - z * vy)
    ty = 2.0 * (z * vx - x * vz)
    tz = 2.0 * (x * vy - y * vx)
    return (
        vx + w * tx + (y * tz - z * ty),
        vy + w * ty + (z * tx - x * tz),
        vz + w * tz + (x * ty - y * tx),
    )


def quat_rotate_inverse(q: Quat, v: Vec3) -> Vec3:
    """Rotate v by q^-1: a world (NED) vector into the body (FRD) frame."""
    return quat_rotate(quat_conj(q), v)


def quat_dcm_z(q: Quat) -> Vec3:
    """The body z axis expressed in the world frame (third column of the rotation matrix)."""
    w, x, y, z = q
    return (2.0 * (w * y + x * z), 2.0 * (y * z - w * x), w * w - x * x - y * y + z * z)


def quat_from_two_vectors(src: Vec3, dst: Vec3) -> Quat:
    """Shortest rotation taking unit vector src onto unit vector dst (PX4 ``Quatf(src, dst)``)."""
    cx = src[1] * dst[2] - src[2] * dst[1]
    cy = src[2] * dst[0] - src[0] * dst[2]
    cz = src[0] * dst[1] - src[1] * dst[0]
    d = src[0] * dst[0] + src[1] * dst[1] + src[2] * dst[2]
    if d < -1.0 + 1e-6:
        # Opposite vectors: half turn about any axis orthogonal to src.
        if abs(src[0]) > abs(src[2]):
            ax, ay, az = -src[1], src[0], 0.0
        else:
            ax, ay, az = 0.0, -src[2], src[1]
        n = math.sqrt(ax * ax + ay * ay + az * az)
        return (0.0, ax / n, ay / n, az / n)
    w = 1.0 + d
    n = math.sqrt(w * w + cx * cx + cy * cy + cz * cz)
    return (w / n, cx / n, cy / n, cz / n)


def quat_from_dcm_columns(bx: Vec3, by: Vec3, bz: Vec3) -> Quat:
    """Quaternion of the rotation matrix whose columns are the body axes in the world frame."""
    r00, r10, r20 = bx
    r01, r11, r21 = by
    r02, r12, r22 = bz
    tr = r00 + r11 + r22
    if tr > 0.0:
        s = 2.0 * math.sqrt(tr + 1.0)
        return (0.25 * s, (r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s)
    if r00 > r11 and r00 > r22:
        s = 2.0 * math.sqrt(1.0 + r00 - r11 - r22)
        return ((r21 - r12) / s, 0.25 * s, (r01 + r10) / s, (r02 + r20) / s)
    if r11 > r22:
        s = 2.0 * math.sqrt(1.0 + r11 - r00 - r22)
        return ((r02 - r20) / s, (r01 + r10) / s, 0.25 * s, (r12 + r21) / s)
    s = 2.0 * math.sqrt(1.0 + r22 - r00 - r11)
    return ((r10 - r01) / s, (r02 + r20) / s, (r12 + r21) / s, 0.25 * s)


def wrap_pi(angle: float) -> float:
    """Angle wrapped into [-pi, pi)."""
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


def heading_to_ned(forward: float, right: float, yaw: float) -> tuple[float, float]:
    """Horizontal vector given along the heading (forward, right) into (north, east).

    This is PX4's BODY_NED (MAV_FRAME_BODY_NED) velocity: rotated by yaw only.
    """
    c, s = math.cos(yaw), math.sin(yaw)
    return c * forward - s * right, s * forward + c * right


def ned_to_heading(north: float, east: float, yaw: float) -> tuple[float, float]:
    """(north, east) into (forward, right) along the heading; inverse of heading_to_ned."""
    c, s = math.cos(yaw), math.sin(yaw)
    return c * north + s * east, -s * north + c * east


def ned_to_enu(v: Vec3) -> Vec3:
    """NED vector into ENU (ROS, open3d scenes): (east, north, up)."""
    return (v[1], v[0], -v[2])


def enu_to_ned(v: Vec3) -> Vec3:
    """ENU vector into NED; inverse of ned_to_enu."""
    return (v[1], v[0], -v[2])


@dataclass(frozen=True, slots=True)
class FdmTangentPlane:
    """JSBSim's position and velocity (geodetic latitude and longitude in rad, height above
    ground in ft, NED velocity in ft/s) in the local NED frame of an origin (flat earth, the
    origin's radii of curvature): the one conversion the airframe makes and the compiled
    OFFBOARD tick (inner_loop.c, configured with ``compiled_consts``) repeats."""

    lat0_rad: float
    """Latitude of the origin, rad."""
    lon0_rad: float
    """Longitude of the origin, rad."""
    north_m_per_rad: float
    """Metres north per radian of latitude (meridian radius of curvature)."""
    east_m_per_rad: float
    """Metres east per radian of longitude (prime-vertical radius times cos latitude)."""

    def ned(self, lat_rad: float, lon_rad: float, hagl_ft: float, vn_fps: float,
            ve_fps: float, vd_fps: float) -> tuple[float, float, float, float, float, float]:
        """(north, east, down) in m and (vn, ve, vd) in m/s."""
        return ((lat_rad - self.lat0_rad) * self.north_m_per_rad,
                (lon_rad - self.lon0_rad) * self.east_m_per_rad,
                -hagl_ft * FT_TO_M, vn_fps * FT_TO_M, ve_fps * FT_TO_M, vd_fps * FT_TO_M)

    def compiled_consts(self) -> tuple[float, float, float, float, float]:
        """(ft_to_m, lat0, lon0, k_north, k_east) as ``Loop.configure_offboard`` takes them."""
        return (FT_TO_M, self.lat0_rad, self.lon0_rad, self.north_m_per_rad,
                self.east_m_per_rad)


@dataclass(frozen=True)
class GeoOrigin:
    """The geodetic point at which the local NED frame has its origin (on the ground surface)."""

    lat_deg: float = 47.397742
    """Latitude, degrees (default: PX4 SITL's Zurich home)."""
    lon_deg: float = 8.545594
    """Longitude, degrees."""
    alt_m: float = 488.0
    """Ground altitude above mean sea level, metres."""

    def radii_m(self) -> tuple[float, float]:
        """Meridian and prime-vertical radii of curvature at the origin, metres."""
        s = math.sin(math.radians(self.lat_deg))
        d = 1.0 - WGS84_E2 * s * s
        r_n = WGS84_A_M / math.sqrt(d)
        r_m = r_n * (1.0 - WGS84_E2) / d
        return r_m, r_n

    def ned_from_geodetic(self, lat_deg: float, lon_deg: float, alt_m: float) -> Vec3:
        """Local tangent-plane NED of a geodetic point (flat earth around the origin)."""
        r_m, r_n = self.radii_m()
        north = math.radians(lat_deg - self.lat_deg) * r_m
        east = math.radians(lon_deg - self.lon_deg) * r_n * math.cos(math.radians(self.lat_deg))
        return north, east, self.alt_m - alt_m

    def tangent_plane(self) -> FdmTangentPlane:
        """The FDM's geodetic state to this origin's local NED frame (``FdmTangentPlane``)."""
        r_m, r_n = self.radii_m()
        lat0 = math.radians(self.lat_deg)
        return FdmTangentPlane(lat0, math.radians(self.lon_deg), r_m, r_n * math.cos(lat0))

    def geodetic_from_ned(self, north: float, east: float, down: float) -> Vec3:
        """(lat_deg, lon_deg, alt_m) of a local NED point; inverse of ned_from_geodetic."""
        r_m, r_n = self.radii_m()
        lat = self.lat_deg + math.degrees(north / r_m)
        lon = self.lon_deg + math.degrees(east / (r_n * math.cos(math.radians(self.lat_deg))))
        return lat, lon, self.alt_m - down
