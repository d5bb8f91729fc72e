"""Quad-X control allocation with PX4-style saturation handling.

Normalised inputs: collective thrust in [0, 1], torques roll / pitch / yaw in [-1, 1]. Each
motor's thrust is ``T + roll * R_i + pitch * P_i + yaw * Y_i`` with the factors below (motor
order of PX4's quad X, which is JSBSim's F450 engine order), then mapped to an ESC command
through the inverse of the thrust model ``t = (1 - f) u + f u^2`` (PX4 THR_MDL_FAC).

Saturation (PX4 legacy multirotor mixer): roll and pitch come first; if they push a motor out
of [0, 1] the collective is shifted to make room and, failing that, roll/pitch are scaled
down; yaw then gets only the headroom that remains. The mixer reports per-axis saturation so
the rate controller can stop integrating in the saturated direction.
"""

from __future__ import annotations

import math

# Geometry factors (front right, aft left, front left, aft right): +roll = right side down,
# +pitch = nose up, +yaw = nose right (CCW propellers push the body clockwise).
ROLL_FACTORS = (-1.0, 1.0, 1.0, -1.0)
PITCH_FACTORS = (1.0, -1.0, 1.0, -1.0)
YAW_FACTORS = (1.0, 1.0, -1.0, -1.0)


def allocation_matrix() -> list[list[float]]:
    """Rows thrust, roll, pitch, yaw -> the four motors: the one effectiveness matrix."""
    return [
        [1.0, 1.0, 1.0, 1.0],
        list(ROLL_FACTORS),
        list(PITCH_FACTORS),
        list(YAW_FACTORS),
    ]


def unmix(m: tuple[float, float, float, float]) -> tuple[float, float, float, float]:
    """Motor thrusts -> (thrust, roll, pitch, yaw); the exact inverse of the unsaturated mix."""
    cols = allocation_matrix()
    return (
        sum(cols[0][i] * m[i] for i in range(4)) / 4.0,
        sum(cols[1][i] * m[i] for i in range(4)) / 4.0,
        sum(cols[2][i] * m[i] for i in range(4)) / 4.0,
        sum(cols[3][i] * m[i] for i in range(4)) / 4.0,
    )


_NO_SAT = (False, False, False)

# The fast mix below relies on the quad-X symmetry of the tables.
_R0, _R1, _R2, _R3 = ROLL_FACTORS
_P0, _P1, _P2, _P3 = PITCH_FACTORS
if not ((_R1, _P1) == (-_R0, -_P0) and (_R3, _P3) == (-_R2, -_P2)
        and YAW_FACTORS == (1.0, 1.0, -1.0, -1.0)):
    raise ImportError("QuadXMixer.mix assumes mirrored quad-X factor tables")


class QuadXMixer:
    """Allocates (thrust, roll, pitch, yaw) to four ESC commands."""

    def __init__(self, thr_mdl_fac: float = 0.0) -> None:
        self.set_thrust_model(thr_mdl_fac)
        # Saturation flags of the last mix: +/- direction per axis (roll, pitch, yaw).
        self.sat_pos: tuple[bool, bool, bool] = _NO_SAT
        self.sat_neg: tuple[bool, bool, bool] = _NO_SAT
        self.thrusts = (0.0, 0.0, 0.0, 0.0)
        self.faults = 0
        """Mixes refused for a NaN input (motors stopped)."""

    def set_thrust_model(self, thr_mdl_fac: float) -> None:
        if not 0.0 <= thr_mdl_fac <= 1.0:
            raise ValueError(f"THR_MDL_FAC must be in [0, 1], got {thr_mdl_fac}")
        self.f = thr_mdl_fac
        a = 1.0 - thr_mdl_fac
        self._a = a
        self._a2 = a * a
        self._4f = 4.0 * thr_mdl_fac
        self._inv2f = 0.5 / thr_mdl_fac if thr_mdl_fac >= 1e-6 else 0.0

    def thrust_to_esc(self, t: float) -> float:
        """ESC command that gives normalised thrust t under the thrust model."""
        if t <= 0.0:
            return 0.0
        if t >= 1.0:
            return 1.0
        if self._inv2f == 0.0:
            return t
        return (math.sqrt(self._a2 + self._4f * t) - self._a) * self._inv2f

    def esc_to_thrust(self, u: float) -> float:
        """Normalised thrust of ESC command u under the thrust model."""
        return (1.0 - self.f) * u + self.f * u * u

    def mix(
        self, thrust: float, roll: float, pitch: float, yaw: float
    ) -> tuple[float, float, float, float]:
        """Return the four ESC commands in [0, 1].

        Written for the quad-X symmetry of the factor tables (checked at import): motor 1 is
        motor 0 mirrored in roll and pitch, motor 3 is motor 2 mirrored, so the roll/pitch
        parts are +-a and +-b; this runs every physics step.
        """
        if not (thrust == thrust and roll == roll and pitch == pitch and yaw == yaw):
            # A NaN control input (the state went non-finite before the health check saw
            # it): stop the motors, deliberately and visibly, rather than let NaN through.
            self.faults += 1
            self.thrusts = (0.0, 0.0, 0.0, 0.0)
            return 0.0, 0.0, 0.0, 0.0
        sat_pos = sat_neg = _NO_SAT
        a = roll * _R0 + pitch * _P0  # motor 0; motor 1 gets -a
        b = roll * _R2 + pitch * _P2  # motor 2; motor 3 gets -b
        aa = a if a >= 0.0 else -a
        ab = b if b >= 0.0 else -b
        hi = aa if aa > ab else ab  # the roll/pitch parts span [-hi, hi]
        if hi > 0.5:
            # Roll/pitch alone exceed the motor range: scale them into it, centre the thrust.
            k = 0.5 / hi
            a *= k
            b *= k
            aa *= k
            ab *= k
            hi = 0.5
            thrust = 0.5
            sat_pos, sat_neg = _rp_flags(roll, pitch)
        elif thrust + hi > 1.0:
            thrust = 1.0 - hi
            sat_pos, sat_neg = _rp_flags(roll, pitch)
        elif thrust < hi:
            thrust = hi
        # Yaw gets the remaining headroom: motors 0 and 1 move with +yaw, 2 and 3 against it.
        if yaw > 0.0:
            room = min(1.0 - thrust - aa, thrust - ab)
            if yaw > room:
                sat_pos = (sat_pos[0], sat_pos[1], True)
                yaw = room if room > 0.0 else 0.0
        elif yaw < 0.0:
            room = min(thrust - aa, 1.0 - thrust - ab)
            if -yaw > room:
                sat_neg = (sat_neg[0], sat_neg[1], True)
                yaw = -room if room > 0.0 else 0.0
        m0 = thrust + a + yaw
        m1 = thrust - a + yaw
        m2 = thrust + b - yaw
        m3 = thrust - b - yaw
        self.sat_pos = sat_pos
        self.sat_neg = sat_neg
        self.thrusts = (m0, m1, m2, m3)
        if self._inv2f == 0.0:
            e = self.thrust_to_esc
            return e(m0), e(m1), e(m2), e(m3)
        # thrust_to_esc inlined (runs every physics step); m_i are in [0, 1] here up to
        # rounding, which the clamps catch.
        a, a2, f4, k = self._a, self._a2, self._4f, self._inv2f
        sqrt = math.sqrt
        u0 = (sqrt(a2 + f4 * m0) - a) * k if m0 > 0.0 else 0.0
        u1 = (sqrt(a2 + f4 * m1) - a) * k if m1 > 0.0 else 0.0
        u2 = (sqrt(a2 + f4 * m2) - a) * k if m2 > 0.0 else 0.0
        u3 = (sqrt(a2 + f4 * m3) - a) * k if m3 > 0.0 else 0.0
        return (u0 if u0 < 1.0 else 1.0, u1 if u1 < 1.0 else 1.0, u2 if u2 < 1.0 else 1.0,
                u3 if u3 < 1.0 else 1.0)


def _rp_flags(roll: float, pitch: float) -> tuple[tuple[bool, bool, bool], tuple[bool, bool, bool]]:
    """Saturation flags (positive, negative) of roll and pitch pushed against the limits."""
    return (roll > 0.0, pitch > 0.0, False), (roll < 0.0, pitch < 0.0, False)
