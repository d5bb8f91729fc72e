"""validate-flight as a MAVLink client: its commands and setpoints reach the commander only
through the endpoint, the hover figures, and its options.

A short hover (HOVER_S) keeps the flights here to a few seconds of wall time each; the full
validation flight is asserted against RESPONSE_ACCEPTANCE in test_flight_response.py.
"""

import json
import math
import sys
from collections.abc import Callable
from typing import Any

import pytest
from pymavlink.dialects.v20 import common as mavlink

from autopilot_emulator.commander import Commander
from scenarios.cli import main
from scenarios.validate_flight import ScriptedClient, Validation, fly_validation
from sim_bridge.lockstep import LockstepSim

HOVER_S = 2.0
HOVER_KEYS = ("hover_alt_p2p_m", "hover_horiz_rms_m", "hover_horiz_max_m", "hover_vert_rms_m",
              "estimate_pos_err_rms_m", "reported_eph_m")
TIMING_KEYS = ("validation_wall_s", "realtime_factor", "fdm_only_realtime_factor",
               "realtime_ratio_to_fdm_only")


@pytest.fixture(scope="module")
def flown() -> tuple[Validation, dict[str, list[str]]]:
    """One short validation flight, with the callers of the commander's entry points."""
    callers: dict[str, list[str]] = {"handle_command": [], "set_position_target": []}
    originals = {name: getattr(Commander, name) for name in callers}

    def spy(name: str) -> Callable[..., Any]:
        def wrapper(self: Commander, *args: Any, **kwargs: Any) -> Any:
            callers[name].append(sys._getframe(1).f_code.co_qualname)
            return originals[name](self, *args, **kwargs)
        return wrapper

    with pytest.MonkeyPatch.context() as mp:
        for name in callers:
            mp.setattr(Commander, name, spy(name))
        val = fly_validation(hover_s=HOVER_S)
    return val, callers


def test_commands_and_setpoints_reach_the_commander_only_over_mavlink(flown):
    val, callers = flown
    ep = val.client.endpoint
    assert set(callers["handle_command"]) == {"CommandProtocol._command"}
    assert set(callers["set_position_target"]) == {"SetpointReceiver.on_position_target"}
    n_sp = ep.handled["SET_POSITION_TARGET_LOCAL_NED"]
    # Every setpoint decoded by the endpoint reached the commander, and was accepted.
    assert n_sp == len(callers["set_position_target"]) == \
        val.client.v.commander.counters.setpoints_accepted
    # 50 Hz over the offboard part of the flight: at least hold, hover and the manoeuvres.
    assert n_sp > 50 * (1.0 + 5.0 + HOVER_S + 8.0 + 4.0 + 4.0 + 4.0 + 3.0 + 5.0 + 5.0 + 4.0)
    # Arm, takeoff, OFFBOARD, land, and the HEARTBEAT requests of the mode checks; all ACKed
    # ACCEPTED (the client raises on anything else).
    n_cmd = ep.handled["COMMAND_LONG"]
    # Arm, takeoff, OFFBOARD, land here, arm and takeoff of the throughput flight (its own
    # client); REQUEST_MESSAGE is the endpoint's own.
    assert len(callers["handle_command"]) == 4 + 2
    assert n_cmd >= 4 + 2
    assert ep.acks == {"MAV_RESULT_ACCEPTED": n_cmd}
    assert ep.rejected.total == 0


def test_hover_figures_on_ideal_sensors(flown):
    val, _ = flown
    out = val.figures
    assert out["sensors"] == "ideal"
    for key in HOVER_KEYS:
        assert math.isfinite(out[key]) and out[key] >= 0.0, key
    # Truth-fed telemetry: LOCAL_POSITION_NED is the truth up to its float32 rounding.
    assert out["estimate_pos_err_rms_m"] < 1e-6
    # eph: the receiver accuracy GPS_RAW_INT carried (h_acc, mm), every message of the hover:
    # 1 cm on truth.
    est = val.hover_estimates
    assert out["reported_eph_m"] == 0.01
    assert set(val.client.gps_h_acc_mm_sent) == {10}
    # Samples at the onboard-profile rates: LOCAL_POSITION_NED 30 Hz, GPS_RAW_INT 5 Hz.
    assert abs(len(est.pos_err_m) - 30 * HOVER_S) <= 2
    assert abs(len(est.eph_m) - 5 * HOVER_S) <= 1
    # A settled position hold, and figures consistent with each other.
    assert out["hover_horiz_rms_m"] <= out["hover_horiz_max_m"] < 0.05
    assert out["hover_vert_rms_m"] <= out["hover_alt_err_max_m"] < 0.05
    assert out["hover_alt_p2p_m"] <= 2.0 * out["hover_alt_err_max_m"]
    assert out["landed_and_disarmed"] is True


def test_same_seed_same_figures(flown):
    val, _ = flown
    again = fly_validation(hover_s=HOVER_S).figures
    for key, value in val.figures.items():
        if key not in TIMING_KEYS:
            assert again[key] == value, key


def test_refused_command_names_command_and_result():
    sim = LockstepSim()
    c = ScriptedClient(sim, sim.add_vehicle())
    with pytest.raises(RuntimeError, match="MAV_CMD_NAV_RETURN_TO_LAUNCH refused: "
                       "MAV_RESULT_TEMPORARILY_REJECTED"):
        c.command(mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH)  # no home before the first arming


@pytest.mark.parametrize("hover_s", [0.0, -1.0, math.nan])
def test_hover_s_must_be_positive(hover_s):
    with pytest.raises(ValueError, match="hover_s must be > 0"):
        fly_validation(hover_s=hover_s)


def test_cli_hover_s_zero_is_an_error():
    with pytest.raises(SystemExit, match="validate-flight: hover_s must be > 0 s, got 0.0"):
        main(["validate-flight", "--hover-s", "0"])


def test_unknown_sensor_profile_is_an_error():
    with pytest.raises(ValueError, match="unknown profile 'bogus'"):
        LockstepSim().add_vehicle(sensors="bogus")
    with pytest.raises(SystemExit,
                       match="validate-flight: sensors.profile: unknown profile 'bogus'"):
        main(["validate-flight", "--sensors", "bogus"])


def test_cli_json_has_the_hover_keys(capsys):
    assert main(["validate-flight", "--json", "--hover-s", "1", "--sensors", "ideal"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["sensors"] == "ideal"
    for key in HOVER_KEYS:
        assert isinstance(out[key], float), key
    assert out["reported_eph_m"] == 0.01


def test_gps_profile_figures_tell_the_estimate_from_the_truth():
    out = fly_validation(hover_s=5.0, sensors="gps").figures
    assert out["sensors"] == "gps"
    # The vehicle reports what its estimator knows: decimetres off the truth, the receiver's
    # accuracy (its error RMS) as eph, every innovation inside its gate.
    assert 0.05 < out["estimate_pos_err_rms_m"] < 2.0
    assert out["reported_eph_m"] == pytest.approx(0.64)
    assert 0.0 < out["innovation_test_ratio_max"] < 1.0
    assert out["landed_and_disarmed"] is True


def test_sih_profile_hovers_and_manoeuvres_as_px4_sih_does():
    """The sih acceptance of the sensors issue: PX4 SIH's sensors (PX4 main, 2026) with the
    EKF2 tuning the sih airframe sets (sim_bridge.sensors.ESTIMATOR_TUNING) hover within a
    few centimetres and keep every manoeuvre inside its truth-era bound."""
    from scenarios.validate_flight import RESPONSE_ACCEPTANCE, check

    out = fly_validation(sensors="sih").figures
    assert 0.03 <= out["hover_alt_p2p_m"] <= 0.15
    assert 0.02 <= out["hover_horiz_rms_m"] <= 0.15
    assert out["estimate_pos_err_rms_m"] < 0.1
    assert 0.0 < out["innovation_test_ratio_max"] < 1.0
    # The flight's bounds only: the speed bounds (SPEED_ACCEPTANCE) depend on the machine's
    # load (one loaded run measured realtime_ratio_to_fdm_only 0.36 < 0.4).
    ok = check(out, RESPONSE_ACCEPTANCE)
    assert set(ok) == set(RESPONSE_ACCEPTANCE)
    assert all(ok.values()), {k: out[k] for k, good in ok.items() if not good}
