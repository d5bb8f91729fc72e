"""Control-law pieces: the fast attitude controller equals its reference; thrust geometry."""

import math
import random

import pytest

from autopilot_emulator.control import (
    GRAVITY_M_S2,
    AttitudeController,
    PositionController,
    RateController,
    limit_tilt,
    thrust_to_attitude,
)
from autopilot_emulator.params import Parameters
from sim_bridge import frames as f

NAN = float("nan")


def _random_quat(rng):
    return f.quat_from_euler(rng.uniform(-1.2, 1.2), rng.uniform(-1.2, 1.2),
                             rng.uniform(-math.pi, math.pi))


def test_fast_attitude_controller_equals_reference():
    ctrl = AttitudeController(Parameters())
    rng = random.Random(7)
    for _ in range(2000):
        q, qd = _random_quat(rng), _random_quat(rng)
        ff = rng.choice([0.0, rng.uniform(-1, 1)])
        fast = ctrl.update(q, qd, ff)
        ref = ctrl.update_reference(q, qd, ff)
        assert fast == pytest.approx(ref, abs=1e-9)


def test_attitude_error_sign_and_yaw_weight():
    prm = Parameters()
    ctrl = AttitudeController(prm)
    level = f.quat_from_euler(0, 0, 0)
    rates = ctrl.update(level, f.quat_from_euler(0.1, 0.0, 0.0), 0.0)
    assert rates[0] == pytest.approx(prm["MC_ROLL_P"] * 0.1, rel=0.01)
    assert abs(rates[1]) < 1e-9 and abs(rates[2]) < 1e-9
    rates = ctrl.update(level, f.quat_from_euler(0.0, 0.0, 0.2), 0.0)
    # Yaw error scaled by the yaw weight and its gain compensated: net gain is MC_YAW_P.
    assert rates[2] == pytest.approx(prm["MC_YAW_P"] * 0.2, rel=0.02)


def test_attitude_rates_are_limited():
    prm = Parameters()
    ctrl = AttitudeController(prm)
    rates = ctrl.update(f.quat_from_euler(0, 0, 0), f.quat_from_euler(1.5, 0, 0), 0.0)
    assert rates[0] == pytest.approx(math.radians(prm["MC_ROLLRATE_MAX"]))


@pytest.mark.parametrize("thr,yaw", [((0.0, 0.0, -0.3), 0.0), ((0.1, -0.05, -0.3), 0.7),
                                     ((-0.2, 0.1, -0.5), -2.0)])
def test_thrust_to_attitude_geometry(thr, yaw):
    q, mag = thrust_to_attitude(thr, yaw)
    assert mag == pytest.approx(math.sqrt(sum(t * t for t in thr)))
    bz = f.quat_dcm_z(q)
    assert bz == pytest.approx(tuple(-t / mag for t in thr), abs=1e-9)
    # Heading of the body x axis projected on the ground equals the yaw setpoint.
    bx = f.quat_rotate(q, (1.0, 0.0, 0.0))
    assert f.wrap_pi(math.atan2(bx[1], bx[0]) - yaw) == pytest.approx(0.0, abs=1e-9)


def test_limit_tilt():
    v = limit_tilt((math.sin(1.0), 0.0, math.cos(1.0)), math.radians(45))
    assert math.acos(v[2]) == pytest.approx(math.radians(45))
    assert v[0] > 0 and v[1] == 0.0
    assert limit_tilt((0.0, 0.0, 1.0), 0.5) == (0.0, 0.0, 1.0)


def test_position_controller_hover_and_nan_semantics():
    prm = Parameters()
    pc = PositionController(prm, 0.02)
    thr = pc.update((0, 0, -10), (0, 0, 0), (0, 0, -10), (NAN,) * 3, (NAN,) * 3)
    assert thr == pytest.approx((0.0, 0.0, -prm["MPC_THR_HOVER"]), abs=1e-12)
    # Velocity only in x, acceleration only in y: both reach the thrust vector.
    pc.reset()
    thr = pc.update((0, 0, -10), (0, 0, 0), (NAN, NAN, -10), (1.0, NAN, NAN), (NAN, 2.0, NAN))
    hover = prm["MPC_THR_HOVER"]
    assert thr[0] == pytest.approx(prm["MPC_XY_VEL_P_ACC"] * 1.0 * hover / GRAVITY_M_S2,
                                   rel=0.05)
    assert thr[1] == pytest.approx(2.0 * hover / GRAVITY_M_S2, rel=0.05)


def test_position_controller_tilt_and_velocity_limits():
    prm = Parameters()
    pc = PositionController(prm, 0.02)
    thr = pc.update((0, 0, -10), (0, 0, 0), (1000.0, 0, -10), (NAN,) * 3, (NAN,) * 3)
    tilt = math.atan2(math.hypot(thr[0], thr[1]), -thr[2])
    assert tilt == pytest.approx(math.radians(prm["MPC_TILTMAX_AIR"]), abs=1e-6)
    assert math.hypot(*pc.vel_sp[:2]) == pytest.approx(prm["MPC_XY_VEL_MAX"])


def test_rate_controller_integrator_limits_and_landed_reset():
    prm = Parameters()
    rc = RateController(prm, 1 / 250)
    none = (False, False, False)
    for _ in range(5000):
        rc.update((0.0, 0.0, 0.0), (1.0, 0.0, 0.0), none, none, landed=False)
    assert rc.integral[0] == pytest.approx(prm["MC_RR_INT_LIM"])
    # Saturated in the positive roll direction: integration stops.
    rc.reset()
    rc.update((0.0, 0.0, 0.0), (1.0, 0.0, 0.0), (True, False, False), none, landed=False)
    assert rc.integral[0] == 0.0
    rc.update((0.0, 0.0, 0.0), (1.0, 0.0, 0.0), none, none, landed=True)
    assert rc.integral == [0.0, 0.0, 0.0]
