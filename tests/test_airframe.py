"""The JSBSim F450: our ESC commands are the only control input; state out in SI/NED/FRD."""

import math
import subprocess
import sys

import pytest

from sim_bridge.airframe import ESC_PROPERTIES, REST_CG_HEIGHT_M, AirframeConfig, F450Airframe
from sim_bridge.frames import GeoOrigin

FCS_MIXER_OUTPUTS = ("fcs/cmdFR_nd", "fcs/cmdAL_nd", "fcs/cmdFL_nd", "fcs/cmdAR_nd")


def test_esc_commands_reach_the_motors_unchanged_and_fcs_mixer_stays_out():
    """The FCS-bypass proof: every frame, throttle-pos-norm[i] equals our command exactly,
    while the model's own FCS mixer contributes nothing, even with the vehicle rotating."""
    af = F450Airframe(AirframeConfig(start_alt_m=30.0, model="packaged"))
    fdm = af.fdm
    assert fdm["fcs/ScasEngage"] == 0.0
    for k in range(400):
        # Asymmetric, time-varying commands: the body rolls, pitches and yaws.
        u = (0.45 + 0.05 * math.sin(0.05 * k), 0.40, 0.43 + 0.04 * math.cos(0.07 * k), 0.41)
        af.set_motor_commands(*u)
        af.step()
        for i in range(4):
            assert fdm[f"fcs/throttle-pos-norm[{i}]"] == u[i]
        for prop in FCS_MIXER_OUTPUTS:
            assert fdm[prop] == 0.0
    p, q, r = af.read_rates()
    assert max(abs(p), abs(q), abs(r)) > 0.1  # it really was rotating


def test_fcs_rewrites_the_esc_property_so_we_must_write_every_frame():
    """Pins the JSBSim quirk the airframe relies on: after run() the FCS summer has written
    its own (zero) value back into fcs/cmdEsc*_nd."""
    af = F450Airframe(AirframeConfig(start_alt_m=30.0, model="packaged"))
    af.set_motor_commands(0.5, 0.5, 0.5, 0.5)
    af.step()
    assert [af.fdm[p] for p in ESC_PROPERTIES] == [0.0] * 4


def _fly_pattern(af: F450Airframe, frames: int) -> list[tuple[float, ...]]:
    """Asymmetric, time-varying commands (the body rolls, pitches and yaws); full states."""
    out = []
    for k in range(frames):
        af.set_motor_commands(0.45 + 0.05 * math.sin(0.05 * k), 0.40,
                              0.43 + 0.04 * math.cos(0.07 * k), 0.41)
        af.step()
        s = af.state()
        out.append((*s.position_ned_m, *s.velocity_ned_m_s, *s.euler_rad, *s.rates_frd_rad_s,
                    *s.specific_force_frd_m_s2, *s.motor_rpm))
    return out


def test_lean_model_flies_bit_identically_to_the_packaged_one():
    """Dropping the model's FlightControl and sensor systems changes nothing in the flight:
    same commands, same state to the last bit, tumbling in the air for 6 s and taking off
    from and settling back onto the gear."""
    cfgs = [AirframeConfig(start_alt_m=30.0, model=m) for m in ("packaged", "lean")]
    packaged, lean = (_fly_pattern(F450Airframe(c), 1500) for c in cfgs)
    assert packaged == lean
    assert max(abs(v) for v in packaged[-1][9:12]) > 0.1  # it really was rotating
    runs = []
    for model in ("packaged", "lean"):
        af = F450Airframe(AirframeConfig(model=model))
        states = []
        for k in range(1500):
            u = 0.5 if k < 300 else 0.38
            af.set_motor_commands(u, u, u, u)
            af.step()
            states.append(af.state())
        runs.append(states)
    assert runs[0] == runs[1]
    assert min(s.position_ned_m[2] for s in runs[0]) < -1.0  # it took off
    assert any(s.on_ground for s in runs[0][600:])  # and came back down


def test_lean_model_has_no_fcs_and_keeps_our_commands():
    af = F450Airframe(AirframeConfig(start_alt_m=30.0))
    assert af.config.model == "lean"
    pm = af.fdm.get_property_manager()
    assert pm.get_node("fcs/ScasEngage") is None
    assert pm.get_node("sensor/imu/gyroZ_rps") is None
    af.set_motor_commands(0.5, 0.25, 0.5, 0.25)
    af.step()
    assert [af.fdm[p] for p in ESC_PROPERTIES] == [0.5, 0.25, 0.5, 0.25]
    assert [af.fdm[f"fcs/throttle-pos-norm[{i}]"] for i in range(4)] == [0.5, 0.25, 0.5, 0.25]


def test_unknown_model_refused():
    with pytest.raises(ValueError, match="model"):
        F450Airframe(AirframeConfig(model="f450"))


def test_motor_order_and_rpm():
    af = F450Airframe(AirframeConfig(start_alt_m=30.0))
    for _ in range(100):
        af.set_motor_commands(0.6, 0.3, 0.45, 0.2)
        af.step()
    rpm = af.motor_rpm()
    assert rpm[0] > rpm[2] > rpm[1] > rpm[3] > 0.0
    thrust = af.motor_thrust_n()
    assert thrust[0] > thrust[2] > thrust[1] > thrust[3] > 0.0


def test_initial_state_on_gear_at_configured_origin():
    origin = GeoOrigin(lat_deg=44.0, lon_deg=-93.0, alt_m=285.0)
    af = F450Airframe(AirframeConfig(origin=origin, start_north_m=12.0, start_east_m=-7.0,
                                     start_yaw_rad=math.radians(40.0)))
    for _ in range(250):
        af.step()
    s = af.state()
    assert s.on_ground and s.crashed is None
    assert s.position_ned_m[0] == pytest.approx(12.0, abs=0.01)
    assert s.position_ned_m[1] == pytest.approx(-7.0, abs=0.01)
    assert -REST_CG_HEIGHT_M - 0.01 < s.position_ned_m[2] < -REST_CG_HEIGHT_M + 0.01
    assert math.degrees(s.euler_rad[2]) == pytest.approx(40.0, abs=0.1)
    assert sum(c * c for c in s.quaternion) == pytest.approx(1.0)
    # At rest the accelerometer reads one g upwards in FRD.
    assert s.specific_force_frd_m_s2[2] == pytest.approx(-9.81, abs=0.05)
    assert s.motor_rpm == (0.0, 0.0, 0.0, 0.0)


def test_velocity_is_ned_and_consistent_with_position():
    af = F450Airframe(AirframeConfig(start_alt_m=50.0))
    for _ in range(250):  # free fall for 1 s, motors off
        af.step()
    n, e, d, vn, ve, vd = af.read_position_velocity()
    assert vd == pytest.approx(9.8, abs=0.3)
    assert d == pytest.approx(-50.0 + 4.9, abs=0.2)


@pytest.mark.parametrize("bad", [float("nan"), -0.1, 1.01, float("inf")])
def test_out_of_range_esc_command_is_refused(bad):
    af = F450Airframe()
    with pytest.raises(ValueError):
        af.set_motor_commands(0.4, bad, 0.4, 0.4)
    assert af.motor_commands == (0.0, 0.0, 0.0, 0.0)


def test_physics_rate_below_250_refused():
    with pytest.raises(ValueError):
        F450Airframe(AirframeConfig(physics_hz=200.0))


def test_hard_ground_impact_is_a_crash_and_freezes_the_airframe():
    af = F450Airframe(AirframeConfig(start_alt_m=20.0))
    for _ in range(250 * 4):
        af.step()
        if af.check_health():
            break
    assert af.crashed is not None and af.crashed.startswith("ground_impact")
    frozen = af.read_position_velocity()
    af.step()
    assert af.read_position_velocity() == frozen


def test_flip_is_a_crash():
    af = F450Airframe(AirframeConfig(start_alt_m=30.0))
    af.set_motor_commands(0.9, 0.1, 0.1, 0.9)  # strong roll torque
    for _ in range(250):
        af.step()
        if af.check_health():
            break
    assert af.crashed == "flip"


def test_jsbsim_console_chatter_is_silenced():
    code = ("from sim_bridge.airframe import F450Airframe\n"
            "af = F450Airframe()\n"
            "af.step()\n"
            "print('done')\n")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True)
    assert res.stdout == "done\n"
    assert res.stderr == ""
