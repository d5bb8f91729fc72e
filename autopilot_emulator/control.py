"""The multicopter control cascade, after PX4's mc_pos_control, mc_att_control, mc_rate_control.

position P -> velocity PID (anti-windup, derivative on measurement) -> acceleration ->
thrust vector (tilt limit, hover-thrust scaling) -> attitude quaternion -> quaternion attitude
P (roll/pitch before yaw) -> body-rate PID -> normalised torque for the mixer.

NaN in a setpoint component means "not controlled at this level", exactly as in PX4's
``PositionControl``: a NaN position leaves that axis to the velocity setpoint, a NaN velocity
to the acceleration setpoint. Plain floats throughout: these run at 50-250 Hz in Python.
"""

from __future__ import annotations

import math

from autopilot_emulator.params import Parameters
from sim_bridge.frames import (
    GRAVITY_M_S2,
    Quat,
    Vec3,
    quat_canonical,
    quat_conj,
    quat_dcm_z,
    quat_from_dcm_columns,
    quat_from_two_vectors,
    quat_mul,
    quat_rotate_inverse,
)

RATE_I_FADE_S_RAD = 0.14323945
"""1 / (400 deg/s), s/rad: the rate integrator's gain fades as 1 - (error * this)^2 and stops
beyond 400 deg/s of error (PX4 RateControl::updateIntegral)."""


def _lowpass_alpha(cutoff_hz: float, dt: float) -> float:
    """First-order low-pass coefficient; 1 (no filtering) for a cutoff of 0."""
    if cutoff_hz <= 0.0:
        return 1.0
    rc = 1.0 / (2.0 * math.pi * cutoff_hz)
    return dt / (rc + dt)


class RateController:
    """Body-rate PID with derivative on the measured angular acceleration.

    Integration stops on an axis whose mixer output saturated in the direction the error
    pushes, and while landed the integrators are held at zero (PX4 behaviour).
    """

    def __init__(self, params: Parameters, dt: float) -> None:
        self.dt = dt
        self.configure(params)
        self.reset()

    def configure(self, params: Parameters) -> None:
        self.kp = (params["MC_ROLLRATE_P"], params["MC_PITCHRATE_P"], params["MC_YAWRATE_P"])
        self.ki = (params["MC_ROLLRATE_I"], params["MC_PITCHRATE_I"], params["MC_YAWRATE_I"])
        self.kd = (params["MC_ROLLRATE_D"], params["MC_PITCHRATE_D"], params["MC_YAWRATE_D"])
        self.int_lim = (params["MC_RR_INT_LIM"], params["MC_PR_INT_LIM"], params["MC_YR_INT_LIM"])
        self.alpha = _lowpass_alpha(params["IMU_DGYRO_CUTOFF"], self.dt)

    def reset(self) -> None:
        self.integral = [0.0, 0.0, 0.0]
        self.accel = [0.0, 0.0, 0.0]
        self.prev: Vec3 | None = None

    def update(
        self,
        rates: Vec3,
        rates_sp: Vec3,
        sat_pos: tuple[bool, bool, bool],
        sat_neg: tuple[bool, bool, bool],
        landed: bool,
    ) -> Vec3:
        """Return the normalised torque (roll, pitch, yaw). Unrolled: runs every step."""
        p, q, r = rates
        prev = self.prev
        acc = self.accel
        if prev is not None:
            a = self.alpha
            k = 1.0 / self.dt
            acc[0] += a * ((p - prev[0]) * k - acc[0])
            acc[1] += a * ((q - prev[1]) * k - acc[1])
            acc[2] += a * ((r - prev[2]) * k - acc[2])
        self.prev = rates
        kp, kd, integ = self.kp, self.kd, self.integral
        e0 = rates_sp[0] - p
        e1 = rates_sp[1] - q
        e2 = rates_sp[2] - r
        out = (
            kp[0] * e0 + integ[0] - kd[0] * acc[0],
            kp[1] * e1 + integ[1] - kd[1] * acc[1],
            kp[2] * e2 + integ[2] - kd[2] * acc[2],
        )
        if landed:
            integ[0] = integ[1] = integ[2] = 0.0
            return out
        # Integrate unless saturated in the error's direction; PX4 integrates less for large
        # errors (factor 1 - (err / 400 deg/s)^2).
        ki, lim, dt = self.ki, self.int_lim, self.dt
        fade = RATE_I_FADE_S_RAD
        if not ((e0 > 0.0 and sat_pos[0]) or (e0 < 0.0 and sat_neg[0])):
            k = e0 * fade
            f = 1.0 - k * k
            if f > 0.0:
                v = integ[0] + f * ki[0] * e0 * dt
                integ[0] = v if -lim[0] < v < lim[0] else (lim[0] if v > 0.0 else -lim[0])
        if not ((e1 > 0.0 and sat_pos[1]) or (e1 < 0.0 and sat_neg[1])):
            k = e1 * fade
            f = 1.0 - k * k
            if f > 0.0:
                v = integ[1] + f * ki[1] * e1 * dt
                integ[1] = v if -lim[1] < v < lim[1] else (lim[1] if v > 0.0 else -lim[1])
        if not ((e2 > 0.0 and sat_pos[2]) or (e2 < 0.0 and sat_neg[2])):
            k = e2 * fade
            f = 1.0 - k * k
            if f > 0.0:
                v = integ[2] + f * ki[2] * e2 * dt
                integ[2] = v if -lim[2] < v < lim[2] else (lim[2] if v > 0.0 else -lim[2])
        return out


class AttitudeController:
    """Quaternion attitude P controller; reduced (roll/pitch) attitude first, then yaw."""

    def __init__(self, params: Parameters) -> None:
        self.configure(params)

    def configure(self, params: Parameters) -> None:
        self.yaw_w = min(max(params["MC_YAW_WEIGHT"], 0.0), 1.0)
        kyaw = params["MC_YAW_P"]
        if self.yaw_w > 1e-4:
            kyaw /= self.yaw_w  # compensates the yaw-weight rescaling of the error
        self.kp = (params["MC_ROLL_P"], params["MC_PITCH_P"], kyaw)
        self.rate_lim = (
            math.radians(params["MC_ROLLRATE_MAX"]),
            math.radians(params["MC_PITCHRATE_MAX"]),
            math.radians(params["MC_YAWRATE_MAX"]),
        )

    def update(self, q: Quat, qd: Quat, yawspeed_ff: float) -> Vec3:
        """Body-rate setpoint (rad/s) that turns attitude q towards qd.

        PX4 AttitudeControl::update, written out in scalars: this runs every physics step,
        and the quaternion products as function calls cost twice the arithmetic.
        ``tests/test_control.py`` checks it against the same algorithm built from
        ``sim_bridge.frames`` functions.
        """
        w, x, y, z = q
        dw, dx, dy, dz = qd
        # Body z axes (third DCM column) of the attitude and of the setpoint.
        ax = 2.0 * (w * y + x * z)
        ay = 2.0 * (y * z - w * x)
        az = w * w - x * x - y * y + z * z
        bx = 2.0 * (dw * dy + dx * dz)
        by = 2.0 * (dy * dz - dw * dx)
        bz = dw * dw - dx * dx - dy * dy + dz * dz
        # Shortest rotation a -> b.
        dot = ax * bx + ay * by + az * bz
        if dot < -1.0 + 1e-6:
            rw, rx, ry, rz = quat_from_two_vectors((ax, ay, az), (bx, by, bz))
        else:
            rw = 1.0 + dot
            rx = ay * bz - az * by
            ry = az * bx - ax * bz
            rz = ax * by - ay * bx
            n = 1.0 / math.sqrt(rw * rw + rx * rx + ry * ry + rz * rz)
            rw *= n
            rx *= n
            ry *= n
            rz *= n
        if abs(rx) > 1.0 - 1e-5 or abs(ry) > 1.0 - 1e-5:
            # Roll/pitch error close to 180 deg: the reduced attitude is ill defined.
            rw, rx, ry, rz = dw, dx, dy, dz
        else:
            # qd_red = r * q
            rw, rx, ry, rz = (
                rw * w - rx * x - ry * y - rz * z,
                rw * x + rx * w + ry * z - rz * y,
                rw * y - rx * z + ry * w + rz * x,
                rw * z + rx * y - ry * x + rz * w,
            )
        # q_mix = conj(qd_red) * qd, canonical; only its w and z are needed.
        mw = rw * dw + rx * dx + ry * dy + rz * dz
        mz = rw * dz - rx * dy + ry * dx - rz * dw
        if mw < 0.0:
            mw, mz = -mw, -mz
        mw = 1.0 if mw > 1.0 else mw
        mz = 1.0 if mz > 1.0 else (-1.0 if mz < -1.0 else mz)
        yw = self.yaw_w
        cw = math.cos(yw * math.acos(mw))
        sz = math.sin(yw * math.asin(mz))
        # qd_full = qd_red * (cw, 0, 0, sz)
        fw = rw * cw - rz * sz
        fx = rx * cw + ry * sz
        fy = ry * cw - rx * sz
        fz = rz * cw + rw * sz
        # qe = conj(q) * qd_full, canonical.
        ew = w * fw + x * fx + y * fy + z * fz
        ex = w * fx - x * fw - y * fz + z * fy
        ey = w * fy + x * fz - y * fw - z * fx
        ez = w * fz - x * fy + y * fx - z * fw
        if ew < 0.0:
            ex, ey, ez = -ex, -ey, -ez
        kp = self.kp
        r0 = kp[0] * 2.0 * ex
        r1 = kp[1] * 2.0 * ey
        r2 = kp[2] * 2.0 * ez
        if yawspeed_ff != 0.0:
            # Feed-forward the yaw rate about the world z axis, expressed in the body frame
            # (third row of the DCM).
            r0 += 2.0 * (x * z - w * y) * yawspeed_ff
            r1 += 2.0 * (y * z + w * x) * yawspeed_ff
            r2 += az * yawspeed_ff
        lim = self.rate_lim
        l0, l1, l2 = lim
        return (
            l0 if r0 > l0 else (-l0 if r0 < -l0 else r0),
            l1 if r1 > l1 else (-l1 if r1 < -l1 else r1),
            l2 if r2 > l2 else (-l2 if r2 < -l2 else r2),
        )

    def update_reference(self, q: Quat, qd: Quat, yawspeed_ff: float) -> Vec3:
        """The same control law composed from ``sim_bridge.frames`` (slow; for tests)."""
        e_z = quat_dcm_z(q)
        e_z_d = quat_dcm_z(qd)
        qd_red = quat_from_two_vectors(e_z, e_z_d)
        if abs(qd_red[1]) > 1.0 - 1e-5 or abs(qd_red[2]) > 1.0 - 1e-5:
            qd_red = qd
        else:
            qd_red = quat_mul(qd_red, q)
        q_mix = quat_canonical(quat_mul(quat_conj(qd_red), qd))
        w = min(max(q_mix[0], -1.0), 1.0)
        z = min(max(q_mix[3], -1.0), 1.0)
        yw = self.yaw_w
        qd_full = quat_mul(
            qd_red, (math.cos(yw * math.acos(w)), 0.0, 0.0, math.sin(yw * math.asin(z))))
        qe = quat_canonical(quat_mul(quat_conj(q), qd_full))
        kp = self.kp
        rates = [kp[i] * 2.0 * qe[i + 1] for i in range(3)]
        zb = quat_rotate_inverse(q, (0.0, 0.0, 1.0))
        lim = self.rate_lim
        return tuple(  # type: ignore[return-value]
            min(max(rates[i] + zb[i] * yawspeed_ff, -lim[i]), lim[i]) for i in range(3))


def limit_tilt(body_z: Vec3, max_angle: float) -> Vec3:
    """Limit the angle between unit vector body_z and the world up (0, 0, 1) (NED: -z up)."""
    dot = min(max(body_z[2], -1.0), 1.0)
    angle = math.acos(dot)
    if angle <= max_angle:
        return body_z
    rx, ry = body_z[0], body_z[1]
    n = math.sqrt(rx * rx + ry * ry)
    if n < 1e-7:
        rx, ry, n = 1.0, 0.0, 1.0
    s = math.sin(max_angle) / n
    return rx * s, ry * s, math.cos(max_angle)


def thrust_to_attitude(thr: Vec3, yaw: float) -> tuple[Quat, float]:
    """Attitude quaternion and collective thrust (>= 0) realising thrust vector thr at yaw."""
    bz0, bz1, bz2 = -thr[0], -thr[1], -thr[2]
    n = math.sqrt(bz0 * bz0 + bz1 * bz1 + bz2 * bz2)
    if n < 1e-7:
        bz0, bz1, bz2, n = 0.0, 0.0, 1.0, 1.0
    bz0 /= n
    bz1 /= n
    bz2 /= n
    yc0, yc1 = -math.sin(yaw), math.cos(yaw)
    # body_x = y_C x body_z
    bx0 = yc1 * bz2
    bx1 = -yc0 * bz2
    bx2 = yc0 * bz1 - yc1 * bz0
    if bz2 < 0.0:
        bx0, bx1, bx2 = -bx0, -bx1, -bx2
    if abs(bz2) < 1e-6:
        bx0, bx1, bx2 = 0.0, 0.0, 1.0
    m = math.sqrt(bx0 * bx0 + bx1 * bx1 + bx2 * bx2)
    bx0 /= m
    bx1 /= m
    bx2 /= m
    by0 = bz1 * bx2 - bz2 * bx1
    by1 = bz2 * bx0 - bz0 * bx2
    by2 = bz0 * bx1 - bz1 * bx0
    q = quat_from_dcm_columns((bx0, bx1, bx2), (by0, by1, by2), (bz0, bz1, bz2))
    return q, math.sqrt(thr[0] * thr[0] + thr[1] * thr[1] + thr[2] * thr[2])


class PositionController:
    """PX4 PositionControl: position P, velocity PID, acceleration to thrust vector.

    ``x != x`` is this module's NaN test in the position loop: a comparison is several times
    cheaper than a call to ``math.isnan``.
    """

    def __init__(self, params: Parameters, dt: float) -> None:
        self.dt = dt
        self.configure(params)
        self.reset()

    def configure(self, params: Parameters) -> None:
        self.pos_p = (params["MPC_XY_P"], params["MPC_XY_P"], params["MPC_Z_P"])
        self.vel_p = (params["MPC_XY_VEL_P_ACC"], params["MPC_XY_VEL_P_ACC"],
                      params["MPC_Z_VEL_P_ACC"])
        self.vel_i = (params["MPC_XY_VEL_I_ACC"], params["MPC_XY_VEL_I_ACC"],
                      params["MPC_Z_VEL_I_ACC"])
        self.vel_d = (params["MPC_XY_VEL_D_ACC"], params["MPC_XY_VEL_D_ACC"],
                      params["MPC_Z_VEL_D_ACC"])
        self.hover = params["MPC_THR_HOVER"]
        self.thr_min = params["MPC_THR_MIN"]
        self.thr_max = params["MPC_THR_MAX"]
        self.thr_xy_marg = params["MPC_THR_XY_MARG"]
        self.tilt_max = math.radians(params["MPC_TILTMAX_AIR"])
        self.cos_tilt_max = math.cos(self.tilt_max)
        self.vel_max_xy = params["MPC_XY_VEL_MAX"]
        self.vel_max_up = params["MPC_Z_VEL_MAX_UP"]
        self.vel_max_dn = params["MPC_Z_VEL_MAX_DN"]
        self.veld_alpha = _lowpass_alpha(params["MPC_VELD_LP"], self.dt)

    def reset(self) -> None:
        self.vel_int = [0.0, 0.0, 0.0]
        self.vel_dot = [0.0, 0.0, 0.0]
        self.prev_vel: Vec3 | None = None
        self.vel_sp: Vec3 = (0.0, 0.0, 0.0)
        self.acc_sp: Vec3 = (0.0, 0.0, 0.0)
        self.thr_sp: Vec3 = (0.0, 0.0, -self.hover)

    def update(
        self,
        pos: Vec3,
        vel: Vec3,
        pos_sp: Vec3,
        vel_sp: Vec3,
        acc_sp: Vec3,
        tilt_max: float | None = None,
    ) -> Vec3:
        """Normalised thrust vector in NED (z negative = up) for the given setpoints."""
        dt = self.dt
        vx, vy, vz = vel
        # Velocity derivative on measurement, low-passed (MPC_VELD_LP).
        vd = self.vel_dot
        prev = self.prev_vel
        if prev is not None:
            a = self.veld_alpha
            k = 1.0 / dt
            vd[0] += a * ((vx - prev[0]) * k - vd[0])
            vd[1] += a * ((vy - prev[1]) * k - vd[1])
            vd[2] += a * ((vz - prev[2]) * k - vd[2])
        self.prev_vel = vel

        # Position P, added to the velocity feed-forward where both exist.
        pp = self.pos_p
        px = (pos_sp[0] - pos[0]) * pp[0]
        py = (pos_sp[1] - pos[1]) * pp[1]
        pz = (pos_sp[2] - pos[2]) * pp[2]
        sx = _add_if_not_nan(vel_sp[0], px)
        sy = _add_if_not_nan(vel_sp[1], py)
        sz = _add_if_not_nan(vel_sp[2], pz)
        px = 0.0 if px != px else px
        py = 0.0 if py != py else py
        # Horizontal limit, prioritising the position correction over the feed-forward.
        vmax = self.vel_max_xy
        if sx * sx + sy * sy > vmax * vmax:  # false for NaN: then nothing to limit
            sx, sy = _constrain_xy(px, py, sx - px, sy - py, vmax)
        if sz == sz:
            sz = -self.vel_max_up if sz < -self.vel_max_up else min(sz, self.vel_max_dn)
        self.vel_sp = (sx, sy, sz)

        # Velocity PID.
        vp, vi, vdg, vint = self.vel_p, self.vel_i, self.vel_d, self.vel_int
        ex = sx - vx
        ey = sy - vy
        ez = sz - vz
        ax = _add_if_not_nan(acc_sp[0], ex * vp[0] + vint[0] - vd[0] * vdg[0])
        ay = _add_if_not_nan(acc_sp[1], ey * vp[1] + vint[1] - vd[1] * vdg[1])
        az = _add_if_not_nan(acc_sp[2], ez * vp[2] + vint[2] - vd[2] * vdg[2])
        # An axis with no setpoint at any level holds zero acceleration.
        ax = 0.0 if ax != ax else ax
        ay = 0.0 if ay != ay else ay
        az = 0.0 if az != az else az
        self.acc_sp = (ax, ay, az)

        # Acceleration -> thrust vector.
        hover = self.hover
        n = math.sqrt(ax * ax + ay * ay + GRAVITY_M_S2 * GRAVITY_M_S2)
        bx, by, bz = -ax / n, -ay / n, GRAVITY_M_S2 / n
        if tilt_max is not None:
            bx, by, bz = limit_tilt((bx, by, bz), tilt_max)
        elif bz < self.cos_tilt_max:
            bx, by, bz = limit_tilt((bx, by, bz), self.tilt_max)
        collective = (az * (hover / GRAVITY_M_S2) - hover) / bz
        collective = min(collective, -self.thr_min)
        tx, ty, tz = bx * collective, by * collective, bz * collective

        # Vertical anti-windup: stop integrating into a saturated thrust.
        if (tz >= -self.thr_min and ez >= 0.0) or (tz <= -self.thr_max and ez <= 0.0):
            ez = 0.0
        # Prioritise vertical thrust, keeping a horizontal margin.
        thr_xy = math.sqrt(tx * tx + ty * ty)
        tmax2 = self.thr_max * self.thr_max
        alloc_xy = min(thr_xy, self.thr_xy_marg)
        tz = max(tz, -math.sqrt(tmax2 - alloc_xy * alloc_xy))
        max_xy = math.sqrt(max(tmax2 - tz * tz, 0.0))
        if thr_xy > max_xy:
            k = max_xy / thr_xy
            tx *= k
            ty *= k
        # Tracking anti-windup horizontally.
        kprod = GRAVITY_M_S2 / hover
        ax_prod, ay_prod = tx * kprod, ty * kprod
        if ax * ax + ay * ay > ax_prod * ax_prod + ay_prod * ay_prod:
            arw = 2.0 / vp[0]
            ex -= arw * (ax - ax_prod)
            ey -= arw * (ay - ay_prod)
        if ex == ex:
            vint[0] += ex * vi[0] * dt
        if ey == ey:
            vint[1] += ey * vi[1] * dt
        if ez == ez:
            v = vint[2] + ez * vi[2] * dt
            vint[2] = GRAVITY_M_S2 if v > GRAVITY_M_S2 else max(v, -GRAVITY_M_S2)
        self.thr_sp = (tx, ty, tz)
        return self.thr_sp


def _add_if_not_nan(setpoint: float, addition: float) -> float:
    """PX4 ControlMath::addIfNotNan: setpoint + addition, NaN meaning absent on either side."""
    if setpoint != setpoint:
        return addition
    if addition != addition:
        return setpoint
    return setpoint + addition


def _constrain_xy(
    vx: float, vy: float, fx: float, fy: float, max_norm: float
) -> tuple[float, float]:
    """PX4 ControlMath::constrainXY: v + f limited to max_norm, keeping as much of v as fits."""
    if fx != fx or fy != fy:
        fx = fy = 0.0
    sx, sy = vx + fx, vy + fy
    # Norms by sqrt of the sum of squares (not math.hypot): the C port computes the same.
    if math.sqrt(sx * sx + sy * sy) <= max_norm:
        return sx, sy
    vn = math.sqrt(vx * vx + vy * vy)
    if vn >= max_norm:
        return vx / vn * max_norm, vy / vn * max_norm
    fn = math.sqrt(fx * fx + fy * fy)
    if fn < 1e-6:
        return sx, sy
    # Largest s with |v + s f| = max_norm.
    ux, uy = fx / fn, fy / fn
    b = vx * ux + vy * uy
    c = vn * vn - max_norm * max_norm
    s = -b + math.sqrt(b * b - c)
    return vx + ux * s, vy + uy * s
