"""The autopilot's parameters: PX4 names, PX4 units, defaults tuned for the JSBSim F450.

One table is the single source of every controller and commander constant. Each entry says its
unit and where its default comes from:

- "PX4" : the PX4-Autopilot default (module yaml / params.c, v1.14-v1.15), kept unchanged.
- "F450": tuned for the JSBSim F450 (1.4 kg, Ixx = Iyy = 0.019 kg m^2, four DJI E305 / 9450
  with about 4:1 thrust to weight, 42 ms thrust time constant) against the step-response
  bounds that ``counterdrone validate-flight`` measures; the note says what was measured.

``Parameters`` is what the MAVLink PARAM protocol serves: names are at most 16 characters,
INT32 values travel bytewise in the float field.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from types import MappingProxyType

FLOAT = "FLOAT"
INT32 = "INT32"


@dataclass(frozen=True)
class ParamSpec:
    """One parameter: name, type, default, bounds, unit and the origin of the default."""

    name: str
    kind: str
    default: float
    min: float
    max: float
    unit: str
    source: str


def _f(name: str, default: float, lo: float, hi: float, unit: str, source: str) -> ParamSpec:
    return ParamSpec(name, FLOAT, default, lo, hi, unit, source)


def _i(name: str, default: int, lo: int, hi: int, unit: str, source: str) -> ParamSpec:
    return ParamSpec(name, INT32, float(default), float(lo), float(hi), unit, source)


PARAM_SPECS: tuple[ParamSpec, ...] = (
    # Position and velocity control [mc_pos_control_params.c].
    _f("MPC_XY_P", 0.95, 0.0, 2.0, "1/s", "PX4"),
    _f("MPC_Z_P", 1.0, 0.0, 1.5, "1/s", "PX4"),
    _f(
        "MPC_XY_VEL_P_ACC", 3.0, 1.2, 5.0, "1/s",
        "F450: PX4's 1.8 with I 0.4 overshoots a 2 m/s step by 9 % and leaves the 5 % band "
        "only after 5.7 s (integrator tail); 3.0 (D 0.3) keeps PX4's I: 4 % and 1.0 s",
    ),
    _f("MPC_XY_VEL_I_ACC", 0.4, 0.0, 60.0, "1/s^2", "PX4"),
    _f("MPC_XY_VEL_D_ACC", 0.3, 0.1, 2.0, "-", "F450: with MPC_XY_VEL_P_ACC 3.0 (PX4 0.2)"),
    _f("MPC_Z_VEL_P_ACC", 4.0, 2.0, 15.0, "1/s", "PX4"),
    _f("MPC_Z_VEL_I_ACC", 2.0, 0.2, 3.0, "1/s^2", "PX4"),
    _f("MPC_Z_VEL_D_ACC", 0.0, 0.0, 2.0, "-", "PX4"),
    _f("MPC_VELD_LP", 5.0, 0.0, 10.0, "Hz", "PX4: velocity-derivative low-pass cutoff"),
    _f(
        "MPC_THR_HOVER", 0.27, 0.1, 0.8, "norm",
        "F450: collective thrust (after THR_MDL_FAC) that holds the 1.4 kg F450 at 10 m: "
        "ESC 0.416 in a settled hover, i.e. 0.4 * 0.416 + 0.6 * 0.416^2 = 0.270",
    ),
    _f("MPC_THR_MIN", 0.12, 0.05, 0.5, "norm", "PX4"),
    _f("MPC_THR_MAX", 1.0, 0.0, 1.0, "norm", "PX4"),
    _f("MPC_THR_XY_MARG", 0.3, 0.0, 0.5, "norm", "PX4"),
    _f("MPC_MANTHR_MIN", 0.08, 0.0, 1.0, "norm",
       "PX4: STABILIZED thrust at the lowest throttle stick once airborne (0 while landed, "
       "slewed at 0.05/s in between)"),
    _i("MPC_THR_CURVE", 0, 0, 2, "enum",
       "PX4 [multicopter_stabilized_mode_params]: STABILIZED throttle stick to thrust; 0 "
       "rescale to the hover thrust estimate (centred stick = hover), 1 no rescale (linear "
       "MPC_MANTHR_MIN..MPC_THR_MAX), 2 rescale to MPC_THR_HOVER. No hover thrust estimator "
       "runs here: 0 rescales to MPC_THR_HOVER, the F450's measured hover thrust, as 2 does"),
    _f("MPC_TILTMAX_AIR", 45.0, 20.0, 89.0, "deg", "PX4"),
    _f("MPC_TILTMAX_LND", 12.0, 0.0, 89.0, "deg", "PX4: tilt limit while landing"),
    _f("MPC_MAN_TILT_MAX", 35.0, 0.0, 90.0, "deg", "PX4"),
    _f("MPC_MAN_Y_MAX", 150.0, 0.0, 400.0, "deg/s", "PX4"),
    _f("MPC_XY_VEL_MAX", 12.0, 0.0, 20.0, "m/s", "PX4"),
    _f("MPC_VEL_MANUAL", 10.0, 3.0, 20.0, "m/s", "PX4"),
    _f("MPC_XY_CRUISE", 5.0, 3.0, 20.0, "m/s", "PX4"),
    _f("MPC_Z_VEL_MAX_UP", 3.0, 0.5, 8.0, "m/s", "PX4"),
    _f("MPC_Z_VEL_MAX_DN", 1.5, 0.5, 4.0, "m/s", "PX4"),
    _f("MPC_TKO_SPEED", 1.5, 1.0, 5.0, "m/s", "PX4"),
    _f("MPC_LAND_SPEED", 0.7, 0.6, 4.0, "m/s", "PX4"),
    _f("MPC_LAND_ALT1", 10.0, 0.0, 122.0, "m", "PX4: below it AUTO.LAND slows to MPC_LAND_SPEED"),
    _f("MAN_DEADZONE", 0.1, 0.0, 1.0, "norm",
       "PX4 [manual_control]: stick deadzone for hold (replaced MPC_HOLD_DZ)"),
    # Auto (guided) trajectories [mc_pos_control multicopter_autonomous_params]: reposition,
    # change altitude, orbit approach; trajectory.py.
    _f("MPC_Z_V_AUTO_UP", 3.0, 0.5, 8.0, "m/s", "PX4: climb speed of auto modes"),
    _f("MPC_Z_V_AUTO_DN", 1.5, 0.5, 4.0, "m/s", "PX4: descent speed of auto modes"),
    _f("MPC_ACC_HOR", 3.0, 2.0, 15.0, "m/s^2", "PX4: horizontal acceleration of auto modes"),
    _f("MPC_JERK_AUTO", 4.0, 1.0, 80.0, "m/s^3", "PX4: jerk limit of auto modes"),
    _f("MPC_YAWRAUTO_MAX", 45.0, 0.0, 360.0, "deg/s", "PX4: yaw rate of auto modes"),
    _f("MC_ORBIT_RAD_MAX", 1000.0, 1.0, 10000.0, "m", "PX4 [flight_task_orbit_params]"),
    _i("MC_ORBIT_YAW_MOD", 0, 0, 4, "enum",
       "PX4: 0 front to centre, 1 initial heading, 2 uncontrolled, 3 tangent, 4 RC"),
    # Position slow mode [mc_pos_control multicopter_position_mode_params].
    _f("MC_SLOW_DEF_HVEL", 3.0, 0.1, 20.0, "m/s", "PX4: POSCTL_SLOW horizontal speed"),
    _f("MC_SLOW_DEF_VVEL", 1.0, 0.1, 20.0, "m/s", "PX4: POSCTL_SLOW vertical speed"),
    _f("MC_SLOW_DEF_YAWR", 45.0, 1.0, 180.0, "deg/s", "PX4: POSCTL_SLOW yaw rate"),
    # Attitude control [mc_att_control_params.c].
    _f(
        "MC_ROLL_P", 6.5, 0.0, 12.0, "1/s",
        "PX4 v1.15's default (the version AUTOPILOT_VERSION reports); PX4 main's yaml has 4.0 "
        "since 2025. Kept: at 4.0 the velocity step settles in 2.14 s instead of 0.92 s and "
        "the shipped ch6-model1 policy, trained at 6.5, times out in 1 of 5 evaluation episodes",
    ),
    _f("MC_PITCH_P", 6.5, 0.0, 12.0, "1/s", "PX4 v1.15 (main: 4.0); as MC_ROLL_P"),
    _f("MC_YAW_P", 2.8, 0.0, 5.0, "1/s", "PX4"),
    _f("MC_YAW_WEIGHT", 0.4, 0.0, 1.0, "-", "PX4"),
    _f("MC_ROLLRATE_MAX", 220.0, 0.0, 1800.0, "deg/s", "PX4"),
    _f("MC_PITCHRATE_MAX", 220.0, 0.0, 1800.0, "deg/s", "PX4"),
    _f("MC_YAWRATE_MAX", 200.0, 0.0, 1800.0, "deg/s", "PX4"),
    # ACRO: sticks to body rates [mc_rate_control_params.c]: rate = superexpo(stick) * max.
    _f("MC_ACRO_R_MAX", 720.0, 0.0, 1800.0, "deg/s", "PX4"),
    _f("MC_ACRO_P_MAX", 720.0, 0.0, 1800.0, "deg/s", "PX4"),
    _f("MC_ACRO_Y_MAX", 540.0, 0.0, 1800.0, "deg/s", "PX4"),
    _f("MC_ACRO_EXPO", 0.69, 0.0, 1.0, "-", "PX4: roll/pitch expo"),
    _f("MC_ACRO_EXPO_Y", 0.69, 0.0, 1.0, "-", "PX4: yaw expo"),
    _f("MC_ACRO_SUPEXPO", 0.7, 0.0, 0.95, "-", "PX4: roll/pitch super-expo"),
    _f("MC_ACRO_SUPEXPOY", 0.7, 0.0, 0.95, "-", "PX4: yaw super-expo"),
    # Rate control [mc_rate_control_params.c]; output is normalised torque for the mixer.
    _f(
        "MC_ROLLRATE_P", 0.05, 0.01, 0.5, "norm/(rad/s)",
        "F450: PX4's 0.15 is for ~2:1 airframes; the F450's ~480 rad/s^2 per unit of roll "
        "command with 42 ms motor lag rings at 0.15, 0.05 gives a damped rate loop",
    ),
    _f("MC_ROLLRATE_I", 0.1, 0.0, 1.0, "norm/rad", "F450: PX4 0.2 scaled with P"),
    _f("MC_ROLLRATE_D", 0.001, 0.0, 0.01, "norm/(rad/s^2)", "F450: PX4 0.003 scaled with P"),
    _f("MC_RR_INT_LIM", 0.3, 0.0, 1.0, "norm", "PX4"),
    _f("MC_PITCHRATE_P", 0.05, 0.01, 0.6, "norm/(rad/s)", "F450: as MC_ROLLRATE_P"),
    _f("MC_PITCHRATE_I", 0.1, 0.0, 1.0, "norm/rad", "F450: as MC_ROLLRATE_I"),
    _f("MC_PITCHRATE_D", 0.001, 0.0, 0.01, "norm/(rad/s^2)", "F450: as MC_ROLLRATE_D"),
    _f("MC_PR_INT_LIM", 0.3, 0.0, 1.0, "norm", "PX4"),
    _f(
        "MC_YAWRATE_P", 0.2, 0.0, 0.6, "norm/(rad/s)",
        "PX4; the F450's yaw authority (~80 rad/s^2 per unit) makes it a damped loop",
    ),
    _f("MC_YAWRATE_I", 0.1, 0.0, 0.6, "norm/rad", "PX4"),
    _f("MC_YAWRATE_D", 0.0, 0.0, 0.01, "norm/(rad/s^2)", "PX4"),
    _f("MC_YR_INT_LIM", 0.3, 0.0, 1.0, "norm", "PX4"),
    _f("IMU_DGYRO_CUTOFF", 20.0, 0.0, 1000.0, "Hz", "PX4: gyro-derivative low-pass for rate D"),
    # Control allocation.
    _f(
        "THR_MDL_FAC", 0.6, 0.0, 1.0, "-",
        "F450: thrust = (1-f) u + f u^2 fits the JSBSim E305/9450 static thrust over u in "
        "[0.2, 0.8] (probe: 3.7 N at 0.2, 19.4 N at 0.5, 40.5 N at 0.8, 55.5 N at 1.0 for four)",
    ),
    # Navigation estimator [ekf2_params.c / module.yaml]; see estimator.py.
    _f("EKF2_GPS_P_NOISE", 0.5, 0.01, 10.0, "m", "PX4: GPS position noise (floor; eph above)"),
    _f("EKF2_NOAID_NOISE", 10.0, 0.5, 50.0, "m",
       "PX4: position noise without aiding; the ceiling on the GPS position noise"),
    _f("EKF2_GPS_V_NOISE", 0.3, 0.01, 5.0, "m/s", "PX4: GPS velocity noise"),
    _f("EKF2_GPS_P_GATE", 5.0, 1.0, 10.0, "SD", "PX4: GPS position innovation gate"),
    _f("EKF2_GPS_V_GATE", 5.0, 1.0, 10.0, "SD", "PX4: GPS velocity innovation gate"),
    _f("EKF2_GPS_DELAY", 110.0, 0.0, 300.0, "ms", "PX4: GPS delay the estimator compensates"),
    _f("EKF2_BARO_NOISE", 3.5, 0.01, 15.0, "m", "PX4: barometric height noise"),
    _f("EKF2_BARO_GATE", 5.0, 1.0, 10.0, "SD", "PX4: barometric height innovation gate"),
    _f("EKF2_ACC_NOISE", 0.35, 0.01, 1.0, "m/s^2", "PX4: accelerometer process noise"),
    _f("EKF2_ACC_B_NOISE", 0.003, 0.0, 0.01, "m/s^3", "PX4: accelerometer bias process noise"),
    _f("EKF2_GYR_NOISE", 0.015, 0.0001, 0.1, "rad/s", "PX4: gyro process noise"),
    _f("EKF2_GYR_B_NOISE", 0.001, 0.0, 0.01, "rad/s^2", "PX4: gyro bias process noise"),
    _f("EKF2_HEAD_NOISE", 0.3, 0.01, 1.0, "rad", "PX4: magnetic heading noise"),
    _f("EKF2_HDG_GATE", 2.6, 1.0, 10.0, "SD", "PX4: heading innovation gate"),
    _i("EKF2_HGT_REF", 0, 0, 1, "enum", "PX4 (v1.14 numbering): 0 baro, 1 GPS"),
    _i("EKF2_NOAID_TOUT", 5000000, 500000, 10000000, "us",
       "PX4: horizontal position stays valid this long without GPS fusion"),
    # Commander and failsafes [commander_params.c, navigator_params.c].
    _f("MIS_TAKEOFF_ALT", 2.5, 0.0, 200.0, "m", "PX4"),
    _f("COM_OF_LOSS_T", 1.0, 0.0, 60.0, "s", "PX4"),
    _i("COM_OBL_RC_ACT", 0, 0, 7, "enum", "PX4: 0 Position, 1 Altitude, 2 Manual, 3 Return, "
       "4 Land, 5 Hold, 6 Terminate, 7 Disarm"),
    _f("COM_RC_LOSS_T", 0.5, 0.0, 35.0, "s", "PX4"),
    _i("NAV_RCL_ACT", 2, 0, 6, "enum", "PX4: 1 Hold, 2 Return, 3 Land, 5 Terminate, 6 Disarm"),
    _f("COM_DISARM_LAND", 2.0, -1.0, 20.0, "s", "PX4"),
    _f("COM_DISARM_PRFLT", 10.0, -1.0, 20.0, "s", "PX4"),
    _f("LNDMC_Z_VEL_MAX", 0.25, 0.0, 5.0, "m/s", "PX4"),
    _f("LNDMC_XY_VEL_MAX", 1.5, 0.0, 5.0, "m/s", "PX4"),
    _f("NAV_MC_ALT_RAD", 0.8, 0.05, 200.0, "m",
       "PX4: altitude acceptance radius (takeoff done, RTL climb done, on the orbit, a mission "
       "waypoint reached)"),
    _f("RTL_RETURN_ALT", 30.0, 0.0, 150.0, "m",
       "PX4 rc.mc_defaults (multicopters; the module's default is 60 m)"),
    _f("NAV_ACC_RAD", 2.0, 0.05, 200.0, "m",
       "PX4 rc.mc_defaults (multicopters; the navigator module's own default is 10 m): a "
       "waypoint without its own radius (item param2) is reached within this; RTL starts its "
       "descent within this of home"),
    _f("MIS_YAW_TMT", 10.0, -1.0, 60.0, "s",
       "PX4: a waypoint's heading is waited for at most this long (-1 forever, 0 not at all)"),
    _f("MIS_YAW_ERR", 12.0, 0.0, 90.0, "deg",
       "PX4: heading error within which a waypoint's heading counts as reached"),
    _f("RTL_DESCEND_ALT", 10.0, 2.0, 1000.0, "m",
       "PX4 rc.mc_defaults (module default 30): RTL descends to this height above home before "
       "RTL_LAND_DELAY and the landing"),
    _f("RTL_LAND_DELAY", 0.0, -1.0, 300.0, "s",
       "PX4: RTL hovers this long at RTL_DESCEND_ALT before landing (-1: hover until told)"),
    # Data-link loss [commander_params.c, navigator datalinkloss].
    _i("NAV_DLL_ACT", 0, 0, 6, "enum",
       "PX4: GCS link loss action: 0 Disabled, 1 Hold, 2 Return, 3 Land, 5 Terminate, "
       "6 Disarm (4 is not in PX4's enum: refused)"),
    _f("COM_DL_LOSS_T", 10.0, 5.0, 300.0, "s",
       "PX4: the GCS link counts as lost this long after its last HEARTBEAT"),
    # Geofence [navigator geofence_params.yaml].
    _i("GF_ACTION", 2, 0, 5, "enum",
       "PX4: breach action: 0 None, 1 Warning, 2 Hold, 3 Return, 4 Terminate, 5 Land"),
    _f("GF_MAX_HOR_DIST", 0.0, 0.0, 10000.0, "m",
       "PX4: horizontal distance from home that breaches the geofence (0: disabled)"),
    _f("GF_MAX_VER_DIST", 0.0, 0.0, 10000.0, "m",
       "PX4: height above home that breaches the geofence (0: disabled)"),
    # Battery [lib/battery module.yaml, commander_params.c] and its SITL simulation
    # [battery_simulator_params.c]; the simulated pack is sim_bridge/battery.py.
    _i("BAT1_N_CELLS", 4, 1, 16, "-",
       "F450: 4S, the pack the JSBSim E305 motor model's 14.63 V supply stands for "
       "(PX4 default 0: unset)"),
    _f("BAT1_CAPACITY", 5000.0, 1.0, 100000.0, "mAh",
       "F450: a 4S 5000 mAh LiPo, the usual F450 pack (about 0.5 kg of the 1.4 kg take-off "
       "mass; the model draws 12.6 A in hover: 20 min to BAT_LOW_THR, 24 min to empty); "
       "PX4 default -1 (unknown)"),
    _f("BAT1_V_CHARGED", 4.05, 3.0, 5.0, "V", "PX4: full cell, open circuit"),
    _f("BAT1_V_EMPTY", 3.6, 2.5, 4.5, "V",
       "PX4 (lib/battery module.yaml; 3.5 in the older battery_params.c): empty cell"),
    _f("BAT1_R_INTERNAL", 0.005, 0.0, 0.2, "ohm",
       "ours: per cell, a 5000 mAh 40C LiPo (20 mOhm for the 4S pack); PX4's default -1 "
       "(estimate it online) is not emulated"),
    _f("BAT_LOW_THR", 0.15, 0.12, 0.5, "norm", "PX4: warning below this charge"),
    _f("BAT_CRIT_THR", 0.07, 0.05, 0.25, "norm", "PX4: COM_LOW_BAT_ACT below this charge"),
    _f("BAT_EMERGEN_THR", 0.05, 0.03, 0.1, "norm", "PX4: land below this (actions 2, 3)"),
    _i("COM_LOW_BAT_ACT", 0, 0, 3, "enum",
       "PX4: 0 Warning, 2 Land at critical, 3 Return at critical and Land at emergency "
       "(1 is not in PX4's enum: refused)"),
    _f("COM_FAIL_ACT_T", 5.0, 0.0, 25.0, "s",
       "PX4: hold this long before a failsafe's action (the battery and GCS-link-loss "
       "failsafes; PX4's mode fallbacks (offboard, manual control, position loss) and the "
       "geofence breach cannot be deferred and act at once)"),
    _f("SIM_BAT_DRAIN", 0.0, 0.0, 86400.0, "s",
       "PX4 SITL 60 (full to empty in that time, while any motor turns); ours 0: the current "
       "from the motors' load model"),
    _f("SIM_BAT_MIN_PCT", 0.0, 0.0, 100.0, "%",
       "PX4 SITL 50 (the drain stops there); ours 0: drain to empty"),
    _i("MAV_SYS_ID", 1, 1, 250, "-", "PX4"),
    _i("MAV_COMP_ID", 1, 1, 250, "-", "PX4"),
    _i("MAV_TYPE", 2, 0, 22, "enum", "PX4: 2 quadrotor"),
    _i("SYS_FAILURE_EN", 0, 0, 1, "bool",
       "PX4: 1 lets MAV_CMD_INJECT_FAILURE act (else it is answered DENIED)"),
    _i("SYS_AUTOSTART", 4001, 0, 9999999, "-", "PX4: generic quad X airframe id"),
)

SPECS_BY_NAME: dict[str, ParamSpec] = {spec.name: spec for spec in PARAM_SPECS}
if len(SPECS_BY_NAME) != len(PARAM_SPECS):  # one source per constant: a name twice is a bug
    _names = [spec.name for spec in PARAM_SPECS]
    raise RuntimeError("parameters defined twice: "
                       + ", ".join(sorted({n for n in _names if _names.count(n) > 1})))

REFUSED_VALUES: dict[str, tuple[float, ...]] = {"COM_LOW_BAT_ACT": (1.0,),
                                                "NAV_DLL_ACT": (4.0,)}
"""Values inside a parameter's bounds that PX4's enum leaves out."""


def relation_error(values: Mapping[str, float]) -> str:
    """Why these values do not hold together ("" when they do): the battery thresholds must
    fall (low > critical > emergency, PX4's documented order) and a full cell must read above
    an empty one."""
    low, crit, emerg = values["BAT_LOW_THR"], values["BAT_CRIT_THR"], values["BAT_EMERGEN_THR"]
    if not low > crit > emerg:
        return (f"battery thresholds must fall: BAT_LOW_THR {low:g} > BAT_CRIT_THR {crit:g} > "
                f"BAT_EMERGEN_THR {emerg:g}")
    if not values["BAT1_V_EMPTY"] < values["BAT1_V_CHARGED"]:
        return (f"BAT1_V_EMPTY {values['BAT1_V_EMPTY']:g} V must be below BAT1_V_CHARGED "
                f"{values['BAT1_V_CHARGED']:g} V")
    return ""


class ParameterError(ValueError):
    """A parameter name or value the autopilot does not accept."""


class Parameters:
    """The live parameter set of one autopilot, validated against PARAM_SPECS.

    Controllers read values through attribute-free ``params[name]`` lookups when they
    (re)configure, never in the hot loop; a listener is told of every change.
    """

    def __init__(self, overrides: dict[str, float] | None = None) -> None:
        self._values: dict[str, float] = {s.name: s.default for s in PARAM_SPECS}
        self._view = MappingProxyType(self._values)
        self._listeners: list[Callable[[str, float], None]] = []
        for name, value in (overrides or {}).items():
            self.set(name, value, check_relations=False)
        why = relation_error(self._values)
        if why:
            raise ParameterError(why)

    def __getitem__(self, name: str) -> float:
        try:
            return self._values[name]
        except KeyError:
            raise ParameterError(f"unknown parameter {name!r}") from None

    @property
    def values(self) -> Mapping[str, float]:
        """The live values by name, read-only (a view: later sets show through); for loops
        that read parameters at every tick without a method call per lookup."""
        return self._view

    def __contains__(self, name: object) -> bool:
        return name in self._values

    def __iter__(self) -> Iterator[str]:
        return iter(self._values)

    def __len__(self) -> int:
        return len(self._values)

    def names(self) -> list[str]:
        """Parameter names in their fixed index order (the PARAM protocol's param_index)."""
        return list(self._values)

    def spec(self, name: str) -> ParamSpec:
        try:
            return SPECS_BY_NAME[name]
        except KeyError:
            raise ParameterError(f"unknown parameter {name!r}") from None

    def set(self, name: str, value: float, check_relations: bool = True) -> float:
        """Set a parameter; returns the stored value. Raises ParameterError when refused
        (``check_relations`` False: the constructor checks them once all overrides are in)."""
        spec = self.spec(name)
        value = float(value)
        if not math.isfinite(value):
            raise ParameterError(f"{name}: value {value} is not finite")
        if spec.kind == INT32:
            if value != int(value):
                raise ParameterError(f"{name}: INT32 parameter given non-integer {value}")
        if value < spec.min or value > spec.max:
            raise ParameterError(
                f"{name}: {value:g} outside [{spec.min:g}, {spec.max:g}] {spec.unit}"
            )
        if value in REFUSED_VALUES.get(name, ()):
            raise ParameterError(f"{name}: {value:g} is not a valid value")
        if check_relations:
            why = relation_error({**self._values, name: value})
            if why:
                raise ParameterError(f"{name}: {value:g} refused: {why}")
        self._values[name] = value
        for listener in self._listeners:
            listener(name, value)
        return value

    def subscribe(self, listener: Callable[[str, float], None]) -> None:
        """Call listener(name, value) after every successful set."""
        self._listeners.append(listener)
