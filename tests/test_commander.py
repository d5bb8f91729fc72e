"""Commander: arming refusals, every mode transition, failsafes, land detection, bad input."""

import math

import pytest

from autopilot_emulator.commander import hover_throttle_stick, throttle_curve
from autopilot_emulator.messages import (
    ACCEPTED,
    DENIED,
    FORCE_MAGIC,
    TEMPORARILY_REJECTED,
    UNSUPPORTED,
    LandedState,
    NavState,
    PositionTarget,
)
from autopilot_emulator.params import Parameters
from tests.flight_helpers import ARM, LAND, NAN, RTL, TAKEOFF, Flight


# -- arming ---------------------------------------------------------------------------------
def test_arm_and_disarm_on_the_ground():
    f = Flight()
    assert f.cmd.nav_state is NavState.AUTO_LOITER
    assert f.command(ARM, 1.0).result == ACCEPTED
    assert f.cmd.armed and f.cmd.home is not None
    assert f.command(ARM, 0.0).result == ACCEPTED
    assert not f.cmd.armed


def test_arming_refused_in_offboard_without_setpoints():
    f = Flight()
    # OFFBOARD itself is refused without a stream...
    res = f.set_mode(NavState.OFFBOARD)
    assert res.result == TEMPORARILY_REJECTED and "setpoint" in res.reason
    # ...and after the stream stops, arming in OFFBOARD is refused.
    f.setpoint(PositionTarget.velocity_ned(0, 0, 0, yaw=0.0))
    assert f.set_mode(NavState.OFFBOARD).accepted
    f.sim.run(2.0)
    res = f.command(ARM, 1.0)
    assert res.result == TEMPORARILY_REJECTED and "offboard setpoints missing" in res.reason


def test_arming_refused_in_manual_modes_without_sticks_or_with_throttle_up():
    f = Flight()
    res = f.set_mode(NavState.STABILIZED)
    assert res.result == TEMPORARILY_REJECTED and "manual control" in res.reason
    f.sticks(z=0)
    assert f.set_mode(NavState.STABILIZED).accepted
    f.sticks(z=800)
    res = f.command(ARM, 1.0)
    assert res.result == TEMPORARILY_REJECTED and "throttle" in res.reason
    f.sticks(z=0)
    assert f.command(ARM, 1.0).accepted


def test_arming_refused_in_land_mode_even_forced():
    """PX4 Commander: arming from MAVLink runs the checks whatever param2 says (21196 forces
    only a disarm)."""
    f = Flight()
    assert f.set_mode(NavState.AUTO_LAND).accepted
    res = f.command(ARM, 1.0)
    assert res.result == TEMPORARILY_REJECTED and "LAND" in res.reason
    res = f.command(ARM, 1.0, FORCE_MAGIC)
    assert res.result == TEMPORARILY_REJECTED and "LAND" in res.reason
    assert not f.cmd.armed
    assert f.set_mode(NavState.AUTO_LOITER).accepted
    assert f.command(ARM, 1.0, FORCE_MAGIC).accepted


def test_refusals_are_reported_as_statustext():
    f = Flight()
    f.set_mode(NavState.OFFBOARD)
    assert any("OFFBOARD denied" in text for _, text in f.cmd.statustext)


def test_disarm_in_air_refused_unless_forced_then_crash_reported():
    f = Flight()
    f.takeoff(10.0)
    res = f.command(ARM, 0.0)
    assert res.result == TEMPORARILY_REJECTED and "not landed" in res.reason
    assert f.cmd.armed
    assert f.command(ARM, 0.0, FORCE_MAGIC).accepted
    f.sim.run(4.0)  # free fall from 10 m: ~14 m/s at impact
    assert f.v.airframe.crashed is not None and "ground_impact" in f.v.airframe.crashed
    assert f.cmd.crashed is not None
    res = f.command(ARM, 1.0)
    assert res.result == DENIED and "crashed" in res.reason


# -- takeoff, land, auto-disarm ------------------------------------------------------------
def test_takeoff_default_altitude_then_loiter():
    f = Flight()
    assert f.command(TAKEOFF, 1.0).result == DENIED  # param7 0 m AMSL: below the ground
    assert f.command(ARM, 1.0).accepted
    assert f.command(TAKEOFF, *([NAN] * 7)).accepted  # NaN altitude: MIS_TAKEOFF_ALT
    assert f.cmd.landed_state is LandedState.ON_GROUND
    f.sim.run(1.0)
    assert f.cmd.landed_state is LandedState.TAKEOFF
    assert f.sim.run_until(lambda: f.cmd.nav_state is NavState.AUTO_LOITER, 10.0)
    f.sim.run(5.0)
    assert -f.pos()[2] == pytest.approx(2.5 + 0.15, abs=0.1)  # home is the CG at rest
    assert f.cmd.landed_state is LandedState.IN_AIR


def test_takeoff_while_disarmed_switches_mode_and_arming_takes_off():
    """PX4 Commander: NAV_TAKEOFF only asks for AUTO.TAKEOFF (mode changes are always allowed
    disarmed); it arms nothing, and arming in that mode starts the climb."""
    f = Flight()
    res = f.command(TAKEOFF, *([NAN] * 7))
    assert res.accepted and f.cmd.nav_state is NavState.AUTO_TAKEOFF
    f.sim.run(2.0)
    assert not f.cmd.armed and f.cmd.landed and -f.pos()[2] < 0.3
    assert f.command(ARM, 1.0).accepted
    assert f.sim.run_until(lambda: f.cmd.nav_state is NavState.AUTO_LOITER, 10.0)
    f.sim.run(3.0)
    assert -f.pos()[2] == pytest.approx(2.5 + 0.15, abs=0.15)


def test_land_detect_and_auto_disarm():
    f = Flight()
    f.takeoff(5.0)
    assert f.command(LAND).accepted
    assert f.cmd.landed_state is LandedState.LANDING
    assert f.sim.run_until(lambda: f.cmd.landed, 20.0)
    assert f.cmd.armed
    landed_at = f.now
    assert f.sim.run_until(lambda: not f.cmd.armed, 5.0)
    assert f.now - landed_at == pytest.approx(f.cmd.params["COM_DISARM_LAND"], abs=0.1)
    assert f.v.airframe.crashed is None
    assert f.v.airframe.motor_commands == (0.0, 0.0, 0.0, 0.0)


def test_preflight_auto_disarm_without_takeoff():
    f = Flight()
    assert f.command(ARM, 1.0).accepted
    f.sim.run(9.5)
    assert f.cmd.armed
    f.sim.run(1.0)
    assert not f.cmd.armed


def test_rtl_returns_home_and_lands():
    f = Flight({"RTL_RETURN_ALT": 12.0})
    f.takeoff(8.0)
    f.setpoint(PositionTarget.position_ned(20.0, 10.0, -8.0, yaw=0.0))
    assert f.set_mode(NavState.OFFBOARD).accepted
    f.client.fly(12.0, lambda t: PositionTarget.position_ned(20.0, 10.0, -8.0, yaw=0.0))
    assert f.command(RTL).accepted
    assert f.sim.run_until(lambda: not f.cmd.armed, 90.0)
    n, e, _ = f.pos()
    assert math.hypot(n, e) < 1.0
    assert f.v.airframe.crashed is None


# -- modes ---------------------------------------------------------------------------------
def test_every_mode_transition_in_flight():
    f = Flight()
    f.takeoff(10.0)
    visited = []

    def hold_for(seconds, state):
        # Keep the inputs each mode needs alive while it flies.
        sp = PositionTarget.position_ned(*f.pos()[:2], -10.0, yaw=0.0)
        for _ in range(int(seconds * 25)):
            f.setpoint(sp)
            f.sticks(z=500 if state is not NavState.MANUAL and state is not
                     NavState.STABILIZED else 520)
            f.sim.run(0.04)
        assert f.cmd.nav_state is state, (state, f.cmd.failsafe)
        visited.append(state)

    f.sticks()
    f.setpoint(PositionTarget.position_ned(*f.pos()[:2], -10.0, yaw=0.0))
    for state in (NavState.OFFBOARD, NavState.POSCTL, NavState.ALTCTL, NavState.STABILIZED,
                  NavState.MANUAL, NavState.POSCTL, NavState.AUTO_LOITER, NavState.OFFBOARD,
                  NavState.AUTO_TAKEOFF, NavState.AUTO_LOITER):
        assert f.set_mode(state).accepted, state
        hold_for(2.0, state if state is not NavState.AUTO_TAKEOFF else f.cmd.nav_state, )
        assert f.v.airframe.crashed is None
        assert -f.pos()[2] > 7.0  # still flying
    assert f.set_mode(NavState.AUTO_LAND).accepted
    assert f.cmd.mode_history[-1][1] is NavState.AUTO_LAND
    assert NavState.MANUAL in visited and NavState.ALTCTL in visited


@pytest.mark.parametrize("main,sub", [(4, 8), (9, 0)])  # 5 ACRO: tests/test_acro.py
def test_unsupported_modes(main, sub):
    f = Flight()
    res = f.command(176, 1.0, float(main), float(sub))
    assert res.result == UNSUPPORTED


def test_set_mode_without_custom_flag_and_unknown_command():
    f = Flight()
    assert f.command(176, 0.0, 6.0, 0.0).result == UNSUPPORTED
    assert f.command(31000, 1.0).result == UNSUPPORTED


# -- offboard ------------------------------------------------------------------------------
def _offboard(f):
    f.takeoff(10.0)
    sp = PositionTarget.velocity_ned(0.0, 0.0, 0.0, yaw=0.0)
    f.setpoint(sp)
    assert f.set_mode(NavState.OFFBOARD).accepted
    f.client.fly(2.0, lambda t: sp)


def test_offboard_loss_failsafe_hold_without_rc():
    f = Flight()
    _offboard(f)
    t_last = f.now
    f.sim.run(0.9)
    assert f.cmd.nav_state is NavState.OFFBOARD
    assert f.sim.run_until(lambda: f.cmd.nav_state is not NavState.OFFBOARD, 1.0)
    assert f.now - t_last == pytest.approx(f.cmd.params["COM_OF_LOSS_T"], abs=0.05)
    # COM_OBL_RC_ACT = 0 (Position) without manual control falls back to Hold.
    assert f.cmd.nav_state is NavState.AUTO_LOITER
    assert f.cmd.failsafe == "offboard setpoints lost"
    here = f.pos()
    f.sim.run(5.0)
    assert math.dist(here, f.pos()) < 0.3


@pytest.mark.parametrize("action,state", [(4, NavState.AUTO_LAND), (5, NavState.AUTO_LOITER),
                                          (3, NavState.AUTO_RTL)])
def test_offboard_loss_actions(action, state):
    f = Flight({"COM_OBL_RC_ACT": action})
    _offboard(f)
    f.sim.run(1.2)
    assert f.cmd.nav_state is state


def test_offboard_loss_with_manual_control_goes_to_position_mode():
    f = Flight()
    _offboard(f)
    for _ in range(40):
        f.sticks()
        f.sim.run(0.04)
    assert f.cmd.nav_state is NavState.POSCTL


def test_offboard_velocity_body_frame_follows_heading():
    f = Flight()
    _offboard(f)
    yaw = math.radians(90.0)
    f.client.fly(4.0, lambda t: PositionTarget.position_ned(*f.pos()[:2], -10.0, yaw=yaw))
    f.client.fly(4.0, lambda t: PositionTarget.velocity_body(1.5, 0.0, 0.0, yaw_rate=0.0))
    vn, ve, vd = f.vel()
    assert ve == pytest.approx(1.5, abs=0.1)  # forward is east now
    assert abs(vn) < 0.1 and abs(vd) < 0.1


def test_offboard_yaw_rate():
    f = Flight()
    _offboard(f)
    rate = math.radians(30.0)
    yaw0 = f.v.airframe.read_euler()[2]
    f.client.fly(3.0, lambda t: PositionTarget.velocity_body(0.0, 0.0, 0.0, yaw_rate=rate))
    yaw1 = f.v.airframe.read_euler()[2]
    turned = math.degrees((yaw1 - yaw0) % (2 * math.pi))
    assert 75.0 < turned < 95.0  # ~30 deg/s for 3 s, minus the spin-up


# -- bad input -----------------------------------------------------------------------------
@pytest.mark.parametrize("sp,why", [
    (PositionTarget(frame=7, type_mask=0xDF8), "frame"),
    (PositionTarget(type_mask=0x200), "force"),
    (PositionTarget(type_mask=0xDFF), "no position"),
    (PositionTarget.velocity_ned(NAN, 0.0, 0.0), "nan"),
    (PositionTarget.velocity_ned(math.inf, 0.0, 0.0), "inf"),
    (PositionTarget.position_ned(1e6, 0.0, -5.0), "beyond"),
    (PositionTarget(frame=8, type_mask=0xDF8, x=1.0), "no velocity"),
])
def test_bad_setpoints_are_rejected_with_reason_and_never_fly(sp, why):
    f = Flight()
    _offboard(f)
    good = PositionTarget.velocity_ned(0.0, 0.0, 0.0, yaw=0.0)
    before = f.pos()
    for _ in range(100):
        res = f.setpoint(sp)
        assert res.result == DENIED and res.reason
        f.setpoint(good)
        f.sim.run(0.02)
    assert why.lower() in res.reason.lower()
    assert math.dist(before, f.pos()) < 0.3
    assert f.cmd.counters.setpoints_rejected == 100


def test_excessive_velocity_is_clamped_to_px4_limit():
    f = Flight()
    _offboard(f)
    sp = PositionTarget.velocity_ned(50.0, 0.0, -30.0, yaw=0.0)
    assert f.setpoint(sp).accepted
    f.client.fly(6.0, lambda t: sp)
    vn, _, vd = f.vel()
    assert vn == pytest.approx(f.cmd.params["MPC_XY_VEL_MAX"], abs=0.8)
    assert -vd == pytest.approx(f.cmd.params["MPC_Z_VEL_MAX_UP"], abs=0.3)


@pytest.mark.parametrize("stick", [(0, 0, 1001, 0), (-1001, 0, 500, 0), (0, 0, -1, 0),
                                   (32767, 0, 500, 0)])
def test_bad_manual_control_rejected(stick):
    f = Flight()
    res = f.sticks(*stick)
    assert res.result == DENIED
    assert not f.cmd.manual_ok(f.now)


# -- manual flight -------------------------------------------------------------------------
def test_posctl_sticks_fly_forward_and_hold():
    f = Flight()
    f.takeoff(10.0)
    f.sticks()
    assert f.set_mode(NavState.POSCTL).accepted
    f.fly_sticks(4.0, x=500)  # half stick forward: 5 m/s
    assert f.vel()[0] == pytest.approx(0.5 * f.cmd.params["MPC_VEL_MANUAL"], abs=0.5)
    f.fly_sticks(4.0)
    here = f.pos()
    f.fly_sticks(4.0)
    assert math.dist(here, f.pos()) < 0.2
    assert -f.pos()[2] == pytest.approx(10.15, abs=0.5)


def test_stabilized_throttle_and_roll():
    f = Flight()
    f.sticks(z=0)
    assert f.set_mode(NavState.STABILIZED).accepted
    assert f.command(ARM, 1.0).accepted
    f.fly_sticks(3.0, z=700)  # climbs out
    assert not f.cmd.landed and -f.pos()[2] > 2.0
    f.fly_sticks(0.6, y=500, z=560)
    roll = math.degrees(f.v.airframe.read_euler()[0])
    assert roll == pytest.approx(0.5 * f.cmd.params["MPC_MAN_TILT_MAX"], abs=3.0)


def test_throttle_curve_is_px4s():
    """MPC_THR_CURVE 0 (and 2): piecewise linear MPC_MANTHR_MIN -> MPC_THR_HOVER at the
    centred stick -> MPC_THR_MAX; 1: linear from MPC_MANTHR_MIN to MPC_THR_MAX."""
    for curve in (0, 2):
        assert throttle_curve(0.0, curve, 0.08, 0.27, 1.0) == pytest.approx(0.08)
        assert throttle_curve(0.25, curve, 0.08, 0.27, 1.0) == pytest.approx(0.175)
        assert throttle_curve(0.5, curve, 0.08, 0.27, 1.0) == pytest.approx(0.27)
        assert throttle_curve(0.75, curve, 0.08, 0.27, 1.0) == pytest.approx(0.635)
        assert throttle_curve(1.0, curve, 0.08, 0.27, 1.0) == pytest.approx(1.0)
    assert throttle_curve(0.5, 1, 0.08, 0.27, 1.0) == pytest.approx(0.54)
    assert throttle_curve(0.25, 1, 0.08, 0.27, 0.9) == pytest.approx(0.285)
    p = Parameters()
    assert p["MPC_THR_CURVE"] == 0 and p["MPC_MANTHR_MIN"] == 0.08 and p["MPC_THR_MAX"] == 1.0
    assert hover_throttle_stick(NavState.STABILIZED, p) == 0.5
    p.set("MPC_THR_CURVE", 1)
    assert hover_throttle_stick(NavState.STABILIZED, p) == pytest.approx((0.27 - 0.08) / 0.92)


def _stabilized_from_hover(params=None):
    """The F450 settled at 10 m in POSCTL, then STABILIZED at the hover stick of the curve."""
    f = Flight(params)
    f.takeoff(10.0)
    f.sticks()
    assert f.set_mode(NavState.POSCTL).accepted
    f.fly_sticks(2.0)
    assert f.set_mode(NavState.STABILIZED).accepted
    return f, round(1000 * hover_throttle_stick(NavState.STABILIZED, f.cmd.params))


def test_stabilized_hovers_at_mid_stick():
    """Regression: the linear mapping put hover at 21 % stick; PX4's default curve puts
    MPC_THR_HOVER (the F450's measured hover thrust) at the centred stick."""
    f, z = _stabilized_from_hover()
    assert z == 500
    alt0 = -f.pos()[2]
    for _ in range(5):
        f.fly_sticks(1.0, z=500)
        assert f.cmd.thrust_sp == pytest.approx(f.cmd.params["MPC_THR_HOVER"])
        assert abs(-f.pos()[2] - alt0) < 0.25 and abs(f.vel()[2]) < 0.1
    f.fly_sticks(2.0, z=350)  # below the centre: descends
    assert -f.pos()[2] < alt0 - 1.0 and f.vel()[2] > 0.5
    low = -f.pos()[2]
    f.fly_sticks(3.0, z=650)  # above: climbs
    assert -f.pos()[2] > low + 1.0 and f.vel()[2] < -0.5


def test_stabilized_linear_curve_hovers_at_its_stick():
    """MPC_THR_CURVE 1: no rescale; the hover stick is where the line crosses MPC_THR_HOVER
    (the station's hello tells the page)."""
    f, z = _stabilized_from_hover({"MPC_THR_CURVE": 1})
    assert z == 207
    f.fly_sticks(0.5, z=z)
    alt0 = -f.pos()[2]
    f.fly_sticks(4.0, z=z)
    assert abs(-f.pos()[2] - alt0) < 0.3
    f.fly_sticks(2.0, z=500)  # mid stick on the line is 0.54 thrust: twice the hover's
    assert -f.pos()[2] > alt0 + 3.0


def test_manual_control_loss_triggers_rc_failsafe():
    f = Flight()
    f.takeoff(10.0)
    f.sticks()
    assert f.set_mode(NavState.POSCTL).accepted
    f.sim.run(0.6)
    assert f.cmd.nav_state is NavState.AUTO_RTL  # NAV_RCL_ACT 2: Return
    assert f.cmd.failsafe == "manual control lost"


def test_body_ned_position_fields_are_ignored_as_in_px4():
    f = Flight()
    _offboard(f)
    sp = PositionTarget(frame=8, type_mask=0x5C0, x=50.0, y=50.0, z=-50.0, vx=1.0)
    assert f.setpoint(sp).accepted
    f.client.fly(3.0, lambda t: sp)
    assert f.vel()[0] == pytest.approx(1.0, abs=0.1) and -f.pos()[2] < 11.0


@pytest.mark.parametrize("params", [(math.nan, 6.0, 0.0), (1.0, math.inf, 0.0),
                                    (1.0, 6.0, -math.inf)])
def test_set_mode_with_non_finite_params_is_denied_not_raised(params):
    """Regression: int(NaN) / int(inf) raised and the command went un-ACKed."""
    f = Flight()
    res = f.command(176, *params)
    assert res.result == DENIED and "not finite" in res.reason


def test_disarmed_in_the_air_is_not_landed_until_at_rest():
    """Regression: any disarm set landed=True, so arming mid-fall was accepted."""
    f = Flight()
    f.takeoff(20.0)
    assert f.command(ARM, 0.0, FORCE_MAGIC).accepted
    f.sim.run(0.5)
    assert not f.cmd.landed
    assert f.command(ARM, 1.0).result == TEMPORARILY_REJECTED


def test_com_disarm_land_zero_disables_auto_disarm():
    f = Flight({"COM_DISARM_LAND": 0.0})
    f.takeoff(3.0)
    assert f.command(LAND).accepted
    assert f.sim.run_until(lambda: f.cmd.landed, 20.0)
    f.sim.run(5.0)
    assert f.cmd.armed
