"""The commander: arming, flight modes, land detection, failsafes, and the setpoint each mode
hands to the position/attitude controllers.

It takes the structures of ``autopilot_emulator.messages`` (the MAVLink endpoint decodes into
them) and answers each with a ``Result``. Time comes from the simulation clock (``now`` in
seconds) that the caller passes in; the commander never reads a wall clock.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from pymavlink.dialects.v20 import common as mavlink

from autopilot_emulator.geofence import Geofence
from autopilot_emulator.messages import (
    ACCEPTED,
    DENIED,
    FORCE_MAGIC,
    FORCE_SETPOINT,
    FRAME_BODY_NED,
    FRAME_LOCAL_NED,
    IGNORE_AX,
    IGNORE_AY,
    IGNORE_AZ,
    IGNORE_PX,
    IGNORE_PY,
    IGNORE_PZ,
    IGNORE_VX,
    IGNORE_VY,
    IGNORE_VZ,
    IGNORE_YAW,
    IGNORE_YAW_RATE,
    MAIN_AUTO,
    MAIN_MANUAL,
    MAIN_POSCTL,
    MAIN_STABILIZED,
    MANUAL_AXIS_UNUSED,
    SUB_AUTO_MISSION,
    TEMPORARILY_REJECTED,
    UNSUPPORTED,
    CommandLong,
    LandedState,
    ManualControl,
    NavState,
    PositionTarget,
    Result,
)
from autopilot_emulator.mission import RALLY, MissionStore
from autopilot_emulator.navigator import Navigator
from autopilot_emulator.params import Parameters
from autopilot_emulator.trajectory import (
    HEADING_ALONG_PATH_M,
    ORBIT_DEFAULT_VELOCITY_M_S,
    ORBIT_RADIUS_MIN_M,
    YAW_UNCHANGED,
    Limits,
    LineTrajectory,
    Orbit,
    sanitize_orbit,
    slew_yaw,
)
from sim_bridge.battery import BatteryReading
from sim_bridge.frames import (
    GRAVITY_M_S2,
    GeoOrigin,
    euler_from_quat,
    heading_to_ned,
    wrap_pi,
)

NAN = float("nan")
_isnan = math.isnan
_MANUAL_STATES = (NavState.MANUAL, NavState.STABILIZED, NavState.ALTCTL, NavState.POSCTL,
                  NavState.POSCTL_SLOW, NavState.ACRO)
"""NavState.is_manual's states, for a test by identity in the periodic update."""
_POSITION_STATES = (NavState.POSCTL, NavState.POSCTL_SLOW, NavState.ORBIT, NavState.OFFBOARD,
                    NavState.AUTO_TAKEOFF, NavState.AUTO_LOITER, NavState.AUTO_MISSION,
                    NavState.AUTO_RTL, NavState.AUTO_LAND)
"""Modes that need a horizontal position estimate (PX4's mode requirements)."""
MAX_POSITION_M = 10_000.0
"""Offboard positions beyond this distance from the origin are refused as nonsense."""
MAX_ACCEL_M_S2 = 20.0
"""Offboard acceleration feed-forward is clamped to this magnitude per axis, m/s^2 (the
emulator's bound; the compiled tick gets it from ``offboard_rules``)."""
YAW_SP_MAX_LEAD_RAD = math.radians(30.0)
"""A yaw setpoint driven by a rate (OFFBOARD yaw rate alone, the manual yaw stick) is held
within this of the heading, rad: 30 deg, the emulator's bound, so that the setpoint cannot
wind up ahead of a vehicle that turns slower than commanded."""
LAND_LOW_THRUST_FRACTION = 0.3
"""The land detector's low thrust: MPC_THR_MIN plus this fraction of MPC_THR_HOVER -
MPC_THR_MIN, dimensionless (PX4 LNDMC_LOW_T_THR default, MulticopterLandDetector)."""
LAND_DESCEND_VEL_M_S = 0.1
"""A velocity setpoint down faster than this counts as descending for the land detector, m/s
(the emulator's rule)."""
LAND_DESCEND_BELOW_M = 0.3
"""A position setpoint more than this below the estimate counts as descending for the land
detector, m (the emulator's rule)."""
LAND_TRIGGER_S = 1.0
"""Time the land detector's conditions must hold before it reports landed, s. PX4 dropped the
LNDMC_TRIG_TIME parameter: its three stages (ground contact, maybe landed, landed) take
0.35 + 0.25 + 0.3 s [land_detector/LandDetector.h]; one 1.0 s stage is kept here."""
MANTHR_MIN_SLEW_PER_S = 0.05
"""Slew rate of STABILIZED's lowest-stick thrust between 0 (landed) and MPC_MANTHR_MIN (in the
air), norm/s: PX4's 5 %/s, 1.6 s to the default 0.08 [StickToAttitudeSetpoint]."""
FORCE_ARM_NOTE = "force (21196) skips no arming check from MAVLink (PX4)"

GUIDED_COMMANDS = frozenset((
    mavlink.MAV_CMD_DO_REPOSITION, mavlink.MAV_CMD_DO_CHANGE_SPEED,
    mavlink.MAV_CMD_DO_CHANGE_ALTITUDE, mavlink.MAV_CMD_DO_ORBIT))
"""Commands handled in ``autopilot_emulator.commands`` (PX4's navigator and flight tasks)."""


def _base_mode_main_sub(base: int) -> tuple[int, int]:
    """PX4 Commander's DO_SET_MODE without MAV_MODE_FLAG_CUSTOM_MODE_ENABLED: the (main, sub)
    custom mode the base-mode flags select; (0, 0) when they select none."""
    f = mavlink
    if base & f.MAV_MODE_FLAG_AUTO_ENABLED:
        return MAIN_AUTO, SUB_AUTO_MISSION
    if base & f.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED:
        if base & f.MAV_MODE_FLAG_GUIDED_ENABLED:
            return MAIN_POSCTL, 0
        if base & f.MAV_MODE_FLAG_STABILIZE_ENABLED:
            return MAIN_STABILIZED, 0
        return MAIN_MANUAL, 0
    return 0, 0


@dataclass(frozen=True, slots=True)
class AttitudeTarget:
    """A SET_ATTITUDE_TARGET as PX4 takes it: attitude quaternion (w, x, y, z; NED to FRD),
    normalised collective thrust (0..1) and the body yaw rate feed-forward (rad/s, NaN when
    ignored)."""

    q: tuple[float, float, float, float]
    thrust: float
    yaw_rate_rad_s: float = NAN
    body_rates_rad_s: tuple[float, float, float] | None = None
    """With ATTITUDE_IGNORE: roll, pitch, yaw rates (FRD) for the rate loop; ``q`` unused."""

# In COM_OBL_RC_ACT numbering (what ``_fallback`` takes) by NAV_DLL_ACT / NAV_RCL_ACT value.
LINK_LOSS_ACTIONS = {1: 5, 2: 3, 3: 4, 5: 6, 6: 7}
# ... by GF_ACTION value: 2 Hold, 3 Return, 4 Terminate, 5 Land (0 none, 1 warning only).
GEOFENCE_ACTIONS = {2: 5, 3: 3, 4: 6, 5: 4}

# Battery warning levels (PX4 battery_status.warning; MAV_BATTERY_CHARGE_STATE is one more).
BATTERY_OK = 0
BATTERY_LOW = 1
BATTERY_CRITICAL = 2
BATTERY_EMERGENCY = 3
_BATTERY_NAMES = ("ok", "low", "critical", "emergency")

# STATUSTEXT severities.
SEV_CRITICAL = mavlink.MAV_SEVERITY_CRITICAL
SEV_WARNING = mavlink.MAV_SEVERITY_WARNING
SEV_INFO = mavlink.MAV_SEVERITY_INFO
SEV_EMERGENCY = mavlink.MAV_SEVERITY_EMERGENCY


@dataclass(slots=True)
class ControlSetpoint:
    """What the controllers are asked to do for the next position-loop period.

    ``kind`` is "off" (motors stopped), "idle" (armed on the ground, motors at idle),
    "attitude" (roll/pitch angles, yaw rate and collective thrust: MANUAL/STABILIZED, attitude
    offboard), "rates" (body rates and collective thrust straight to the rate loop: body-rate
    offboard, ACRO) or "position" (NED position / velocity / acceleration with NaN for free
    components).
    """

    kind: str = "off"
    pos: tuple[float, float, float] = (NAN, NAN, NAN)
    vel: tuple[float, float, float] = (NAN, NAN, NAN)
    acc: tuple[float, float, float] = (NAN, NAN, NAN)
    yaw: float = NAN
    yawspeed: float = 0.0
    roll: float = 0.0
    pitch: float = 0.0
    thrust: float = 0.0
    tilt_max: float | None = None
    rates: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Body rates (FRD, rad/s) of a "rates" setpoint."""


@dataclass(slots=True)
class VehicleEstimate:
    """The navigation solution the commander works from: the estimator's, or the truth of a
    vehicle flying on ``ideal`` sensors."""

    pos: tuple[float, float, float] = (0.0, 0.0, 0.0)
    vel: tuple[float, float, float] = (0.0, 0.0, 0.0)
    roll: float = 0.0
    pitch: float = 0.0
    yaw: float = 0.0
    horizontal_valid: bool = True
    """The horizontal position and velocity are aided (GPS fused within EKF2_NOAID_TOUT)."""
    vertical_valid: bool = True
    """The height is aided (baro or GPS height fused within EKF2_NOAID_TOUT)."""


@dataclass
class Home:
    north_m: float
    east_m: float
    down_m: float
    yaw_rad: float


@dataclass
class _Sticks:
    """MANUAL_CONTROL normalised: pitch, roll, yaw in [-1, 1]; throttle in [0, 1]."""

    pitch: float = 0.0
    roll: float = 0.0
    yaw: float = 0.0
    throttle: float = 0.5


@dataclass
class CommanderCounters:
    setpoints_accepted: int = 0
    setpoints_rejected: int = 0
    manual_accepted: int = 0
    manual_rejected: int = 0
    commands: dict[str, int] = field(default_factory=dict)


class Commander:
    """Arming, modes and failsafes of one vehicle."""

    def __init__(self, params: Parameters, origin: GeoOrigin | None = None) -> None:
        self.params = params
        self._pv = params.values  # live view: the periodic update reads it without a call
        self.origin = origin or GeoOrigin()
        self.armed = False
        self.nav_state = NavState.AUTO_LOITER  # PX4 without RC boots into Hold
        self.landed = True
        self.crashed: str | None = None
        self.failsafe: str | None = None
        self._descend = False
        """AUTO.LAND without a horizontal position (the position-loss failsafe)."""
        self.home: Home | None = None
        self.est = VehicleEstimate()
        self.thrust_sp = 0.0
        self.statustext: list[tuple[int, str]] = []
        self.counters = CommanderCounters()
        self.mode_history: list[tuple[float, NavState]] = [(0.0, self.nav_state)]
        self._user_mode = self.nav_state
        self._now = 0.0
        self._arm_time = 0.0
        self._took_off = False
        self._landed_timer = 0.0
        self._landed_since = 0.0
        self._ground_down = 0.0
        self._offboard_sp: PositionTarget | None = None
        self._offboard_time = -math.inf
        self._manual: _Sticks | None = None
        self._manual_time = -math.inf
        self._hold: tuple[float, float, float] | None = None
        self._hold_yaw = 0.0
        self._yaw_sp = 0.0
        self._takeoff_target_down = 0.0
        self._takeoff_alt_amsl = NAN
        """NAV_TAKEOFF's altitude (NaN: MIS_TAKEOFF_ALT above home)."""
        self._rtl_phase = ""
        self._climb_intent = False
        self._manthr_min = 0.0
        """STABILIZED thrust at the lowest stick now: 0 while landed, MPC_MANTHR_MIN in the
        air, slewed at MANTHR_MIN_SLEW_PER_S in between (PX4's _manual_throttle_minimum)."""
        self._goto: LineTrajectory | None = None
        """AUTO.LOITER flying to a reposition target (DO_REPOSITION, DO_CHANGE_ALTITUDE)."""
        self._goto_yaw = NAN
        """The reposition's yaw (NaN: along the path)."""
        self.cruise_speed_m_s = NAN
        """DO_CHANGE_SPEED / reposition ground speed in force (NaN: MPC_XY_CRUISE)."""
        self._orbit: Orbit | None = None
        self._offboard_att: AttitudeTarget | None = None
        """An attitude offboard setpoint (SET_ATTITUDE_TARGET); None: ``_offboard_sp``."""
        self.battery: BatteryReading | None = None
        """The power module's latest reading (the autopilot's position-loop tick sets it)."""
        self.battery_warning = BATTERY_OK
        """Worst battery level seen (PX4 keeps the worst: a recovering voltage does not
        clear it)."""
        self._bat_action = 0
        self._bat_why = ""
        self._bat_action_due = math.inf
        self.missions = MissionStore()
        """The mission, geofence and rally points (the MAVLink mission protocol's store)."""
        self.navigator = Navigator(params, self.missions, self.origin)
        """Flies the mission in AUTO.MISSION."""
        self.geofence = Geofence(params, self.missions, self.origin)
        self._geofence_breached = False
        self._gcs_time = -math.inf
        """Simulated time of the last GCS HEARTBEAT (-inf: no GCS seen yet)."""
        self._gcs_lost = False
        self._delayed: tuple[int, str] | None = None
        """A failsafe action waiting out COM_FAIL_ACT_T in Hold (COM_OBL_RC_ACT numbering)."""
        self._delayed_due = math.inf
        self._rtl_target: tuple[float, float] = (0.0, 0.0)
        """Where AUTO.RTL returns to: home or the closest rally point (north, east m)."""
        self._rtl_since = 0.0
        self._before_failsafe: NavState | None = None

    # -- reporting --------------------------------------------------------------------------
    def _say(self, severity: int, text: str) -> None:
        self.statustext.append((severity, text))

    def _reject(self, result: int, reason: str, severity: int = SEV_WARNING) -> Result:
        self._say(severity, reason)
        return Result(result, reason)

    @property
    def landed_state(self) -> LandedState:
        if self.landed:
            return LandedState.ON_GROUND
        if self.nav_state is NavState.AUTO_TAKEOFF:
            return LandedState.TAKEOFF
        if self.nav_state is NavState.AUTO_LAND or self._rtl_phase == "land" or (
                self.nav_state is NavState.AUTO_MISSION and self.navigator.landing):
            return LandedState.LANDING
        return LandedState.IN_AIR

    @property
    def intended_mode(self) -> NavState:
        """The mode the user asked for (CURRENT_MODE.intended_custom_mode): the mode flown,
        except while a failsafe overrides it."""
        return self._user_mode if self.failsafe is not None else self.nav_state

    @property
    def took_off(self) -> bool:
        """True once this vehicle has left the ground since arming (or spawned airborne)."""
        return self._took_off

    def offboard_stream_ok(self, now: float) -> bool:
        """A setpoint stream is present: the last setpoint is younger than COM_OF_LOSS_T."""
        return now - self._offboard_time <= self._pv["COM_OF_LOSS_T"]

    def manual_ok(self, now: float) -> bool:
        return self._manual is not None and now - self._manual_time <= self.params["COM_RC_LOSS_T"]

    # -- commands ---------------------------------------------------------------------------
    def handle_command(self, cmd: CommandLong, now: float) -> Result:
        """Execute a COMMAND_LONG; every call returns the result to ACK with."""
        self._now = now
        c = cmd.command
        p = cmd.params
        name = mavlink.enums["MAV_CMD"][c].name if c in mavlink.enums["MAV_CMD"] else str(c)
        self.counters.commands[name] = self.counters.commands.get(name, 0) + 1
        if c == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            # PX4 Commander: arming from outside always runs the arming checks (param2 21196
            # forces only a disarm, which then skips the landed check).
            force = math.isfinite(p[1]) and round(p[1]) == FORCE_MAGIC
            if p[0] == 1.0:
                return self.arm(now)
            if p[0] == 0.0:
                return self.disarm(now, force, reason="external command (forced)" if force
                                   else "external command")
            return self._reject(DENIED, f"arm/disarm: param1 {p[0]} is neither 0 nor 1")
        if c == mavlink.MAV_CMD_DO_SET_MODE:
            if not (math.isfinite(p[0]) and math.isfinite(p[1]) and math.isfinite(p[2])):
                return self._reject(DENIED, f"set mode: base/main/sub mode {p[0]}/{p[1]}/{p[2]} "
                                    "not finite")
            base = int(p[0])
            if base & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                main, sub = int(p[1]), int(p[2])
            else:
                # PX4's base-mode fallback: AUTO -> AUTO.MISSION; manual input with guided ->
                # POSCTL, with stabilize -> STABILIZED, alone -> MANUAL.
                main, sub = _base_mode_main_sub(base)
                if main == 0:
                    return self._reject(UNSUPPORTED, f"set mode: base mode {base} selects no "
                                        "mode (set MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)")
            state = NavState.from_px4(main, sub)
            if state is None or state is NavState.ORBIT:
                if main == MAIN_AUTO and sub == 0:
                    sub = SUB_AUTO_MISSION  # PX4: AUTO without a sub-mode is MISSION
                return self._reject(
                    UNSUPPORTED, f"set mode: PX4 mode {main}/{sub} not supported")
            return self.set_mode(state, now)
        if c == mavlink.MAV_CMD_NAV_TAKEOFF:
            return self.takeoff(now, altitude_amsl_m=p[6], yaw_deg=p[3])
        if c in GUIDED_COMMANDS:
            from autopilot_emulator import commands

            return commands.handle(self, cmd, now)
        if c == mavlink.MAV_CMD_NAV_LAND:
            return self.set_mode(NavState.AUTO_LAND, now)
        if c == mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            return self.set_mode(NavState.AUTO_RTL, now)
        if c == mavlink.MAV_CMD_MISSION_START:
            # param1: the first item to fly (PX4 takes it when it is in the mission).
            if self.navigator.finished:
                self.navigator.start(now)
            if math.isfinite(p[0]) and p[0] >= 0 and int(p[0]) < self.missions.count(0) \
                    and int(p[0]) != self.navigator.current_seq:
                self.navigator.set_current(int(p[0]))
            return self.set_mode(NavState.AUTO_MISSION, now)
        if c == mavlink.MAV_CMD_DO_SET_MISSION_CURRENT:
            if not (math.isfinite(p[0]) and self.navigator.set_current(int(p[0]))):
                return self._reject(DENIED, f"set mission current: no item {p[0]} in the "
                                    f"mission of {self.missions.count(0)}")
            return Result(ACCEPTED)
        return self._reject(UNSUPPORTED, f"command {name} not supported")

    def arm(self, now: float, force: bool = False) -> Result:
        """Arm; ``force`` skips the checks (PX4: only internal callers may; MAVLink's 21196
        never reaches here as a force)."""
        if self.armed:
            return Result(ACCEPTED)
        if self.crashed is not None:
            return self._reject(DENIED, f"Arming denied: vehicle crashed ({self.crashed})",
                                SEV_CRITICAL)
        if not force:
            reason = self._arming_check(now)
            if reason:
                return self._reject(TEMPORARILY_REJECTED, f"Arming denied: {reason}",
                                    SEV_CRITICAL)
        self.armed = True
        self._arm_time = now
        self._took_off = False
        self._landed_timer = 0.0
        self._ground_down = self.est.pos[2]
        if self.landed:
            self.home = Home(*self.est.pos, self.est.yaw)
        if self.nav_state is NavState.AUTO_TAKEOFF:
            # A takeoff asked for while disarmed climbs from the home set now (PX4's navigator
            # starts the takeoff when its mode runs armed).
            self._takeoff_target_down = self._takeoff_down(self._takeoff_alt_amsl)
        if self.nav_state is NavState.AUTO_MISSION:
            self.navigator.start(now)  # PX4: a mission flown to its end starts over
        self._enter(self.nav_state, now)
        self._say(SEV_INFO, "Armed by external command")
        return Result(ACCEPTED)

    def arming_check(self, now: float) -> str:
        """Why arming would be refused now ("" when it would pass): SYS_STATUS pre-arm bit."""
        return self._arming_check(now)

    def _arming_check(self, now: float) -> str:
        if not self.landed:
            return "not landed"
        tilt = math.acos(max(-1.0, min(1.0, math.cos(self.est.roll) * math.cos(self.est.pitch))))
        if tilt > math.radians(60.0):
            return f"vehicle tilted {math.degrees(tilt):.0f} deg"
        state = self.nav_state
        if state in (NavState.AUTO_LAND, NavState.AUTO_RTL):
            return f"arming not allowed in {state.px4_name}"
        if not self.est.vertical_valid:
            return "no valid height estimate"
        if state in _POSITION_STATES and not self.est.horizontal_valid:
            return "no valid global position estimate"
        if state is NavState.OFFBOARD and not self.offboard_stream_ok(now):
            return "offboard setpoints missing"
        if state is NavState.AUTO_MISSION and self.navigator.mission_error():
            return self.navigator.mission_error()
        if self._pv["GF_ACTION"] != 0 and self.geofence.active:
            home = self.est.pos  # home is set where the vehicle arms
            if self.geofence.breach(self.est.pos, home):
                return "vehicle outside geofence"  # PX4's preflight geofence check
        if state.is_manual:
            if not self.manual_ok(now):
                return "manual control lost"
            assert self._manual is not None
            limit = 0.2 if state in (NavState.MANUAL, NavState.STABILIZED, NavState.ACRO) \
                else 0.6
            if self._manual.throttle > limit:
                return f"throttle above {limit:.0%}"
        return ""

    def disarm(self, now: float, force: bool = False, reason: str = "external command") -> Result:
        if not self.armed:
            return Result(ACCEPTED)
        if not self.landed and not force:
            return self._reject(TEMPORARILY_REJECTED, "Disarming denied: not landed")
        self.armed = False
        self._landed_timer = 0.0
        self._bat_action_due = math.inf
        self._say(SEV_INFO, f"Disarmed by {reason}")
        return Result(ACCEPTED)

    def set_mode(self, state: NavState, now: float) -> Result:
        """Switch flight mode; refused when the mode's inputs are missing."""
        if state is NavState.OFFBOARD and not self.offboard_stream_ok(now):
            return self._reject(TEMPORARILY_REJECTED, "Switching to OFFBOARD denied: no "
                                "offboard setpoint stream")
        if state.is_manual and not self.manual_ok(now):
            return self._reject(TEMPORARILY_REJECTED, f"Switching to {state.px4_name} denied: "
                                "no manual control input")
        if state is NavState.AUTO_RTL and self.home is None:
            return self._reject(TEMPORARILY_REJECTED, "Return denied: no home position")
        if state in _POSITION_STATES and not self.est.horizontal_valid:
            return self._reject(TEMPORARILY_REJECTED, f"Switching to {state.px4_name} denied: "
                                "no valid position estimate")
        if state is NavState.AUTO_MISSION and self.navigator.mission_error():
            return self._reject(TEMPORARILY_REJECTED, "Switching to MISSION denied: "
                                f"{self.navigator.mission_error()}")
        if state is NavState.AUTO_TAKEOFF:
            self._takeoff_target_down = self._takeoff_down(NAN)
            self._takeoff_alt_amsl = NAN
        self.failsafe = None
        self._bat_action_due = math.inf  # PX4: the user may switch modes during the delay
        self._delayed_due = math.inf
        self._delayed = None
        if state is NavState.AUTO_MISSION and state is not self.nav_state:
            self.navigator.start(now)
        self._enter(state, now)
        self._user_mode = state
        return Result(ACCEPTED)

    def takeoff(self, now: float, altitude_amsl_m: float = NAN, yaw_deg: float = NAN) -> Result:
        """NAV_TAKEOFF: climb to altitude_amsl_m (NaN: MIS_TAKEOFF_ALT above home)."""
        if self.crashed is not None:
            return self._reject(DENIED, "Takeoff denied: vehicle crashed")
        if not math.isnan(altitude_amsl_m) and not math.isfinite(altitude_amsl_m):
            return self._reject(DENIED, "Takeoff denied: altitude is not finite")
        if not self.est.horizontal_valid:
            return self._reject(TEMPORARILY_REJECTED, "Switching to TAKEOFF denied: no valid "
                                "position estimate")
        target_down = self._takeoff_down(altitude_amsl_m)
        if target_down > self.est.pos[2] - 0.5 and self.landed:
            return self._reject(DENIED, "Takeoff denied: target altitude below 0.5 m")
        self._takeoff_target_down = target_down
        self._takeoff_alt_amsl = altitude_amsl_m
        self.failsafe = None
        self._bat_action_due = math.inf
        self._enter(NavState.AUTO_TAKEOFF, now)
        self._user_mode = NavState.AUTO_TAKEOFF
        if math.isfinite(yaw_deg):
            self._hold_yaw = math.radians(yaw_deg)
        return Result(ACCEPTED)

    def _takeoff_down(self, altitude_amsl_m: float) -> float:
        home_down = self.home.down_m if self.home else self.est.pos[2]
        if math.isnan(altitude_amsl_m):
            return home_down - self.params["MIS_TAKEOFF_ALT"]
        return self.origin.alt_m - altitude_amsl_m

    def _enter(self, state: NavState, now: float) -> None:
        if state is not self.nav_state:
            self.nav_state = state
            self.mode_history.append((now, state))
        self._descend = False
        self._goto = None
        if state is not NavState.ORBIT:
            self._orbit = None
        pos = self.est.pos
        self._hold = pos
        self._hold_yaw = self.est.yaw
        self._yaw_sp = self.est.yaw
        self._rtl_phase = "climb" if state is NavState.AUTO_RTL else ""
        self.navigator.active = state is NavState.AUTO_MISSION
        if state is NavState.AUTO_RTL:
            self._rtl_target = self._rtl_destination()
            self._rtl_since = now

    def _rtl_destination(self) -> tuple[float, float]:
        """PX4's RTL_TYPE 0: the closest of home and the rally points (north, east m)."""
        pos = self.est.pos
        best = (self.home.north_m, self.home.east_m) if self.home else (pos[0], pos[1])
        best_d = math.hypot(best[0] - pos[0], best[1] - pos[1])
        for it in self.missions.items(RALLY):
            n, e, _ = self.origin.ned_from_geodetic(it.lat_deg, it.lon_deg, 0.0)
            d = math.hypot(n - pos[0], e - pos[1])
            if d < best_d:
                best, best_d = (n, e), d
        return best

    # -- setpoints --------------------------------------------------------------------------
    def set_position_target(self, sp: PositionTarget, now: float) -> Result:
        """Store an offboard setpoint after validation; it acts while in OFFBOARD."""
        reason = self._validate_target(sp)
        if reason:
            self.counters.setpoints_rejected += 1
            return self._reject(DENIED, f"Offboard setpoint rejected: {reason}")
        self.counters.setpoints_accepted += 1
        self._offboard_sp = sp
        self._offboard_att = None
        self._offboard_time = now
        return Result(ACCEPTED)

    def set_attitude_target(self, target: AttitudeTarget, now: float) -> Result:
        """Store an attitude offboard setpoint (SET_ATTITUDE_TARGET) after validation."""
        reason = ""
        q = target.q
        rates = target.body_rates_rad_s
        if rates is not None:
            if not all(math.isfinite(v) for v in rates):
                reason = f"body rates {rates} not finite"
            q = (1.0, 0.0, 0.0, 0.0)
        elif not all(math.isfinite(v) for v in q):
            reason = f"quaternion {q} not finite"
        elif abs(math.sqrt(sum(v * v for v in q)) - 1.0) > 1e-2:
            reason = f"quaternion {q} not of unit norm"
        if reason:
            pass
        elif not (math.isfinite(target.thrust) and 0.0 <= target.thrust <= 1.0):
            reason = f"thrust {target.thrust} outside 0..1"
        elif not (_isnan(target.yaw_rate_rad_s) or math.isfinite(target.yaw_rate_rad_s)):
            reason = f"yaw rate {target.yaw_rate_rad_s}"
        if reason:
            self.counters.setpoints_rejected += 1
            return self._reject(DENIED, f"Attitude setpoint rejected: {reason}")
        self.counters.setpoints_accepted += 1
        n = math.sqrt(sum(v * v for v in q))
        self._offboard_att = AttitudeTarget((q[0] / n, q[1] / n, q[2] / n, q[3] / n),
                                            target.thrust, target.yaw_rate_rad_s, rates)
        self._offboard_sp = None
        self._offboard_time = now
        return Result(ACCEPTED)

    # -- guided flight (DO_REPOSITION, DO_CHANGE_ALTITUDE, DO_CHANGE_SPEED, DO_ORBIT) --------
    def guided_limits(self) -> Limits:
        """PX4's auto-trajectory limits now: the cruise speed in force, MPC_Z_V_AUTO_*,
        MPC_ACC_HOR, MPC_JERK_AUTO."""
        pv = self._pv
        cruise = self.cruise_speed_m_s
        if _isnan(cruise):
            cruise = pv["MPC_XY_CRUISE"]
        return Limits(min(cruise, pv["MPC_XY_VEL_MAX"]), pv["MPC_Z_V_AUTO_UP"],
                      pv["MPC_Z_V_AUTO_DN"], pv["MPC_ACC_HOR"], pv["MPC_JERK_AUTO"])

    def reposition(self, now: float, target: tuple[float, float, float], yaw_rad: float
                   ) -> None:
        """Fly to ``target`` (NED) in AUTO.LOITER, then hold there; ``yaw_rad`` NaN: face the
        path (PX4 MPC_YAW_MODE 0)."""
        if self.nav_state is not NavState.AUTO_LOITER:
            self._enter(NavState.AUTO_LOITER, now)
        start = self._goto_start()
        old = self._goto
        new = LineTrajectory(start, target, self.guided_limits())
        if old is not None and not old.done:
            # A new target while flying: keep the speed along the new line (no stop first).
            u, w = old.unit, new.unit
            new.speed_m_s = max(0.0, old.speed_m_s * (u[0] * w[0] + u[1] * w[1] + u[2] * w[2]))
        self._goto = new
        self._goto_yaw = yaw_rad
        self._hold = target

    def _goto_start(self) -> tuple[float, float, float]:
        """Where a new goto starts: the current setpoint of one under way, else the
        vehicle's position."""
        g = self._goto
        if g is not None and not g.done:
            u, s0 = g.unit, g.s_m
            return (g.start[0] + u[0] * s0, g.start[1] + u[1] * s0, g.start[2] + u[2] * s0)
        return self.est.pos

    def set_cruise_speed(self, speed_m_s: float) -> None:
        """DO_CHANGE_SPEED: the ground speed of guided flight (NaN: back to MPC_XY_CRUISE);
        a goto under way changes speed at once."""
        self.cruise_speed_m_s = speed_m_s
        if self._goto is not None:
            self._goto.limits = self.guided_limits()

    def orbit(self, now: float, radius_m: float, velocity_m_s: float, yaw_behaviour: float,
              center_ne: tuple[float, float] | None, center_down_m: float) -> Result:
        """DO_ORBIT (FlightTaskOrbit::applyCommandParameters): NaN keeps the current value
        (radius 1 m and 1 m/s before the first orbit, the centre where the vehicle is, its
        altitude); a negative radius flies counter-clockwise."""
        if self.nav_state is not NavState.ORBIT:
            res = self.set_mode(NavState.ORBIT, now)
            if not res.accepted:
                return res
        pos = self.est.pos
        o = self._orbit
        if o is None:
            o = Orbit(pos[0], pos[1], pos[2], ORBIT_RADIUS_MIN_M, ORBIT_DEFAULT_VELOCITY_M_S,
                      int(self._pv["MC_ORBIT_YAW_MOD"]), self.est.yaw)
        clockwise = o.velocity_m_s >= 0.0
        r, v = o.radius_m, abs(o.velocity_m_s)
        if not _isnan(radius_m):
            clockwise = radius_m > 0.0
            r = abs(radius_m)
        if not _isnan(velocity_m_s):
            v = abs(velocity_m_s)
        o.radius_m, o.velocity_m_s = sanitize_orbit(
            r, v if clockwise else -v, self._pv["MC_ORBIT_RAD_MAX"], self._pv["MPC_XY_VEL_MAX"])
        if not _isnan(yaw_behaviour):
            b = int(round(yaw_behaviour))
            o.yaw_behaviour = int(self._pv["MC_ORBIT_YAW_MOD"]) if b == YAW_UNCHANGED else b
        o.initial_yaw_rad = self.est.yaw
        if center_ne is not None:
            o.center_n_m, o.center_e_m = center_ne
        if not _isnan(center_down_m):
            o.center_d_m = center_down_m
        o.approach = None
        self._orbit = o
        return Result(ACCEPTED)

    def _goto_setpoint(self, dt: float) -> ControlSetpoint:
        g = self._goto
        assert g is not None
        pos, vel = g.step(dt)
        pv = self._pv
        if g.done:
            self._goto = None
            self._hold = g.end
            if not _isnan(self._goto_yaw):
                self._hold_yaw = self._goto_yaw
        est = self.est
        target_yaw = self._goto_yaw
        if _isnan(target_yaw):
            dn, de = g.end[0] - est.pos[0], g.end[1] - est.pos[1]
            target_yaw = (math.atan2(de, dn) if math.hypot(dn, de) > HEADING_ALONG_PATH_M
                          else self._hold_yaw)
        self._hold_yaw = slew_yaw(self._hold_yaw, target_yaw,
                                  math.radians(pv["MPC_YAWRAUTO_MAX"]), dt)
        if self.landed:
            return ControlSetpoint("idle")
        return ControlSetpoint("position", pos=pos, vel=vel, yaw=self._hold_yaw)

    def _orbit_setpoint(self, dt: float) -> ControlSetpoint:
        o = self._orbit
        assert o is not None
        est = self.est
        pv = self._pv
        n, e, d = est.pos
        self._climb_intent = True
        if o.approach is None and not o.on_circle(n, e, d, pv["NAV_MC_ALT_RAD"]):
            cn, ce = o.closest_circle_point(n, e)
            o.approach = LineTrajectory((n, e, d), (cn, ce, o.center_d_m), self.guided_limits())
        if o.approach is not None:
            pos, vel = o.approach.step(dt)
            end = o.approach.end
            yaw = math.atan2(end[1] - e, end[0] - n)
            if math.hypot(end[0] - n, end[1] - e) < HEADING_ALONG_PATH_M:
                yaw = self._hold_yaw
            if o.approach.done:
                o.approach = None
            self._hold_yaw = slew_yaw(self._hold_yaw, yaw, math.radians(pv["MPC_YAWRAUTO_MAX"]),
                                      dt)
            return ControlSetpoint("position", pos=pos, vel=vel, yaw=self._hold_yaw)
        vel_ne, acc_ne, yaw, yawspeed = o.circle_setpoint(n, e, est.yaw)
        if _isnan(yaw):
            yaw = self._hold_yaw
        self._hold_yaw = slew_yaw(self._hold_yaw, yaw, math.radians(pv["MPC_YAWRAUTO_MAX"]), dt)
        return ControlSetpoint("position", pos=(NAN, NAN, o.center_d_m),
                               vel=(vel_ne[0], vel_ne[1], NAN), acc=(acc_ne[0], acc_ne[1], NAN),
                               yaw=self._hold_yaw, yawspeed=yawspeed)

    @staticmethod
    def _validate_target(sp: PositionTarget) -> str:
        if sp.frame not in (FRAME_LOCAL_NED, FRAME_BODY_NED):
            return f"frame {sp.frame} not supported (LOCAL_NED=1, BODY_NED=8)"
        m = sp.type_mask
        if m & FORCE_SETPOINT:
            return "force setpoints (type_mask 0x200) not supported"
        fields = (
            (IGNORE_PX, "x", sp.x), (IGNORE_PY, "y", sp.y), (IGNORE_PZ, "z", sp.z),
            (IGNORE_VX, "vx", sp.vx), (IGNORE_VY, "vy", sp.vy), (IGNORE_VZ, "vz", sp.vz),
            (IGNORE_AX, "afx", sp.afx), (IGNORE_AY, "afy", sp.afy), (IGNORE_AZ, "afz", sp.afz),
            (IGNORE_YAW, "yaw", sp.yaw), (IGNORE_YAW_RATE, "yaw_rate", sp.yaw_rate),
        )
        used = 0
        for bit, name, value in fields:
            if not m & bit:
                used += bit <= IGNORE_AZ
                if not math.isfinite(value):
                    return f"{name} is {value}"
                if bit <= IGNORE_PZ and abs(value) > MAX_POSITION_M:
                    return f"{name} = {value:g} m beyond {MAX_POSITION_M:g} m"
        if sp.frame == FRAME_BODY_NED:
            # PX4: in BODY_NED only velocity and acceleration count; position is ignored.
            used -= sum(1 for bit in (IGNORE_PX, IGNORE_PY, IGNORE_PZ) if not m & bit)
        if used == 0:
            return "no velocity or acceleration component in use" if \
                sp.frame == FRAME_BODY_NED else \
                "no position, velocity or acceleration component in use"
        return ""

    def set_manual_control(self, mc: ManualControl, now: float) -> Result:
        """Store stick input (QGC virtual joystick, an RC via the GCS)."""
        vals = (mc.x, mc.y, mc.r)
        if any(v == MANUAL_AXIS_UNUSED for v in (*vals, mc.z)):
            self.counters.manual_rejected += 1
            return self._reject(DENIED, "MANUAL_CONTROL: all of x, y, z, r are required")
        if any(not -1000 <= v <= 1000 for v in vals) or not 0 <= mc.z <= 1000:
            self.counters.manual_rejected += 1
            return self._reject(DENIED, f"MANUAL_CONTROL out of range: x={mc.x} y={mc.y} "
                                f"z={mc.z} r={mc.r}")
        self.counters.manual_accepted += 1
        self._manual = _Sticks(mc.x / 1000.0, mc.y / 1000.0, mc.r / 1000.0, mc.z / 1000.0)
        self._manual_time = now
        return Result(ACCEPTED)

    def spawn_airborne(self, now: float, est: VehicleEstimate) -> None:
        """Start the simulation with this vehicle already flying: armed, in the air, holding
        its position in AUTO.LOITER (home below it). A simulator facility (thesis episodes
        start in flight); PX4 itself always boots on the ground."""
        self.est = est
        self.armed = True
        self.landed = False
        self._took_off = True
        self._manthr_min = self.params["MPC_MANTHR_MIN"]  # long airborne already
        self._arm_time = now
        self.home = Home(est.pos[0], est.pos[1], 0.0, est.yaw)
        self._ground_down = 0.0
        self.nav_state = NavState.AUTO_LOITER
        self._enter(NavState.AUTO_LOITER, now)

    def on_crash(self, reason: str, now: float) -> None:
        if self.crashed is None:
            self.crashed = reason
            self.armed = False
            self._say(SEV_CRITICAL, f"Crash detected: {reason}")

    # -- the periodic update ----------------------------------------------------------------
    def update(self, now: float, dt: float, est: VehicleEstimate) -> ControlSetpoint:
        """Run failsafes and the land detector; return the controllers' setpoint."""
        self._now = now
        self.est = est
        if self.crashed is not None:
            self.landed = True
            return ControlSetpoint("off")
        if not self.armed:
            # Disarmed: landed once at rest (a vehicle disarmed in the air is still falling).
            if not self.landed:
                at_rest = (abs(est.vel[2]) < self.params["LNDMC_Z_VEL_MAX"]
                           and math.hypot(est.vel[0], est.vel[1])
                           < self.params["LNDMC_XY_VEL_MAX"])
                self._landed_timer = self._landed_timer + dt if at_rest else 0.0
                if self._landed_timer >= LAND_TRIGGER_S:
                    self.landed = True
                    self._ground_down = est.pos[2]
            return ControlSetpoint("off")
        self._failsafes(now)
        lo = 0.0 if self.landed else self._pv["MPC_MANTHR_MIN"]
        step = MANTHR_MIN_SLEW_PER_S * dt
        self._manthr_min = min(max(lo, self._manthr_min - step), self._manthr_min + step)
        sp = self._mode_setpoint(now, dt)
        self._land_detector(now, dt, sp)
        if not self.armed:
            return ControlSetpoint("off")
        if self.landed and not self._climb_intent:
            return ControlSetpoint("idle")
        return sp

    def _failsafes(self, now: float) -> None:
        state = self.nav_state
        est = self.est
        if not est.horizontal_valid and state in _POSITION_STATES and not self._descend:
            # PX4: a mode that needs a position cannot go on; with sticks, Altitude mode,
            # else a descent without horizontal control (Land in the Descend variant).
            if self.manual_ok(now):
                self._fallback(1, "position estimate lost", now)
            else:
                self.failsafe = "position estimate lost"
                self._say(SEV_CRITICAL, "Failsafe: position estimate lost, descending")
                self._enter(NavState.AUTO_LAND, now)
                self._descend = True
            return
        if state is NavState.OFFBOARD:
            if now - self._offboard_time > self._pv["COM_OF_LOSS_T"]:
                self._fallback(self.params["COM_OBL_RC_ACT"], "offboard setpoints lost", now)
        elif state in _MANUAL_STATES and not self.manual_ok(now):
            action = LINK_LOSS_ACTIONS.get(int(self.params["NAV_RCL_ACT"]), 5)
            self._fallback(action, "manual control lost", now)
        if self.battery is not None:
            self._battery_failsafe(now, self.battery)
        if self._gcs_time > -math.inf:
            self._gcs_link_failsafe(now)
        if self._delayed is not None and now >= self._delayed_due:
            action, why = self._delayed
            self._delayed = None
            self._delayed_due = math.inf
            self._fallback(action, why, now)
        if self._pv["GF_ACTION"] != 0 and self.geofence.active and not self.landed:
            self._geofence_failsafe(now)

    # -- GCS link, geofence ----------------------------------------------------------------------
    def gcs_heartbeat(self, now: float) -> None:
        """A ground station's HEARTBEAT arrived (the endpoint calls this)."""
        self._gcs_time = now

    @property
    def geofence_breached(self) -> bool:
        """The vehicle is outside the geofence (SYS_STATUS clears its geofence health bit)."""
        return self._geofence_breached

    @property
    def needs_python_tick(self) -> bool:
        """Some failsafe watches every tick (a geofence, a GCS link with NAV_DLL_ACT, a
        delayed action): the compiled OFFBOARD tick, which runs none of them, must not run."""
        pv = self._pv
        return (self._delayed is not None
                or (pv["GF_ACTION"] != 0 and self.geofence.active)
                or (self._gcs_time > -math.inf and pv["NAV_DLL_ACT"] != 0))

    def _gcs_link_failsafe(self, now: float) -> None:
        """PX4's GCS connection loss: no GCS HEARTBEAT for COM_DL_LOSS_T, NAV_DLL_ACT after
        COM_FAIL_ACT_T in Hold; ignored in AUTO.LAND and on the ground; regaining the link
        cancels the action and returns to the mode flown before."""
        pv = self._pv
        lost = now - self._gcs_time > pv["COM_DL_LOSS_T"]
        if lost == self._gcs_lost:
            return
        self._gcs_lost = lost
        if not lost:
            self._say(SEV_INFO, "Data link regained")
            if self.failsafe == "GCS connection lost":
                prev = self._before_failsafe
                self.failsafe = None
                self._delayed = None
                self._delayed_due = math.inf
                if prev is not None and prev is not self.nav_state:
                    self.set_mode(prev, now)
            return
        self._say(SEV_CRITICAL, "Connection to ground station lost")
        act = int(pv["NAV_DLL_ACT"])
        if act == 0 or not self.armed or self.landed or self.nav_state is NavState.AUTO_LAND:
            return
        self._deferred_failsafe(LINK_LOSS_ACTIONS.get(act, 5), "GCS connection lost", now)

    def _deferred_failsafe(self, action: int, why: str, now: float) -> None:
        """A failsafe PX4 defers: Hold for COM_FAIL_ACT_T, then ``action`` (Terminate and
        Disarm act at once)."""
        self._before_failsafe = self.nav_state
        delay = self._pv["COM_FAIL_ACT_T"]
        if delay <= 0.0 or action in (5, 6, 7):
            self._fallback(action, why, now)
            return
        names = {3: "RTL", 4: "LAND"}
        self._delayed = (action, why)
        self._delayed_due = now + delay
        self.failsafe = why
        self._say(SEV_CRITICAL, f"Failsafe: {why}, holding, {names.get(action, 'action')} in "
                  f"{delay:g} s")
        self._enter(NavState.AUTO_LOITER, now)

    def _geofence_failsafe(self, now: float) -> None:
        """GF_ACTION at the moment the vehicle leaves the fence (PX4: not deferred); again only
        after it has been back inside. GF_ACTION 0 checks nothing."""
        home = self.home
        why = self.geofence.breach(self.est.pos, (home.north_m, home.east_m, home.down_m)
                                   if home else None)
        if not why:
            if self._geofence_breached:
                self._geofence_breached = False
                self._say(SEV_INFO, "Geofence: back inside")
            return
        if self._geofence_breached or not self.armed:
            return
        self._geofence_breached = True
        self._say(SEV_CRITICAL, f"Geofence breached: {why}")
        action = GEOFENCE_ACTIONS.get(int(self._pv["GF_ACTION"]))
        if action is not None:
            self._fallback(action, "geofence breached", now)

    # -- battery ----------------------------------------------------------------------------
    def battery_level(self, remaining: float) -> int:
        """BATTERY_OK .. BATTERY_EMERGENCY for this charge (0..1), by BAT_*_THR (PX4: the
        level is reached below its threshold)."""
        pv = self._pv
        if remaining < pv["BAT_EMERGEN_THR"]:
            return BATTERY_EMERGENCY
        if remaining < pv["BAT_CRIT_THR"]:
            return BATTERY_CRITICAL
        if remaining < pv["BAT_LOW_THR"]:
            return BATTERY_LOW
        return BATTERY_OK

    def battery_watch(self) -> float:
        """The charge (0..1) at or below which the next battery event is due: +inf while a
        failsafe action waits out COM_FAIL_ACT_T (every tick counts), -inf when no event is
        left. A compiled tick hands over to the Python tick from there."""
        if self._bat_action_due < math.inf:
            return math.inf
        pv = self._pv
        level = self.battery_warning
        if level == BATTERY_OK:
            return pv["BAT_LOW_THR"]
        if level == BATTERY_LOW:
            return pv["BAT_CRIT_THR"]
        if level == BATTERY_CRITICAL:
            return pv["BAT_EMERGEN_THR"]
        return -math.inf

    def _battery_failsafe(self, now: float, bat: BatteryReading) -> None:
        """PX4's low-battery failsafe: a STATUSTEXT at each new level; at critical and
        emergency the COM_LOW_BAT_ACT action after COM_FAIL_ACT_T in Hold."""
        level = self.battery_level(bat.remaining)
        if level > self.battery_warning:
            self.battery_warning = level
            self._battery_event(level, bat, now)
        if now >= self._bat_action_due:
            self._bat_action_due = math.inf
            self._fallback(self._bat_action, self._bat_why, now)

    def _battery_event(self, level: int, bat: BatteryReading, now: float) -> None:
        pct = bat.remaining * 100.0
        if level == BATTERY_LOW:
            self._say(SEV_WARNING, f"Low battery level! Return advised ({pct:.0f}% remaining)")
            return
        sev = SEV_CRITICAL if level == BATTERY_CRITICAL else SEV_EMERGENCY
        name = _BATTERY_NAMES[level]
        self._say(sev, f"{name.capitalize()} battery level! ({pct:.0f}% remaining, "
                  f"{bat.voltage_v:.2f} V)")
        act = int(self._pv["COM_LOW_BAT_ACT"])
        if act not in (2, 3) or self.landed:
            return  # warning only (COM_LOW_BAT_ACT 0; on the ground nothing to do)
        # In COM_OBL_RC_ACT numbering: 3 Return, 4 Land.
        action = 3 if act == 3 and level == BATTERY_CRITICAL else 4
        target = NavState.AUTO_RTL if action == 3 else NavState.AUTO_LAND
        if self.nav_state is target or (target is NavState.AUTO_LAND and self._rtl_phase == "land"):
            return  # doing it already
        why = f"battery {name}"
        delay = self._pv["COM_FAIL_ACT_T"]
        if delay <= 0.0:
            self._fallback(action, why, now)
            return
        self._bat_action = action
        self._bat_why = why
        self._bat_action_due = now + delay
        self.failsafe = why
        self._say(SEV_CRITICAL, f"Failsafe: {why}, holding, {target.px4_name} in {delay:g} s")
        self._enter(NavState.AUTO_LOITER, now)

    def _fallback(self, action: float, why: str, now: float) -> None:
        """Failsafe action in COM_OBL_RC_ACT numbering."""
        a = int(action)
        target = {0: NavState.POSCTL, 1: NavState.ALTCTL, 2: NavState.STABILIZED,
                  3: NavState.AUTO_RTL, 4: NavState.AUTO_LAND, 5: NavState.AUTO_LOITER}.get(a)
        if a == 6:
            self.disarm(now, force=True, reason=f"failsafe ({why}): terminate")
            self.failsafe = why
            return
        if a == 7:
            self.disarm(now, force=True, reason=f"failsafe ({why})")
            self.failsafe = why
            return
        if target is None:
            target = NavState.AUTO_LOITER
        if target.is_manual and not self.manual_ok(now):
            target = NavState.AUTO_LOITER
        if target is NavState.AUTO_RTL and self.home is None:
            target = NavState.AUTO_LAND
        self.failsafe = why
        self._say(SEV_CRITICAL, f"Failsafe: {why}, switching to {target.px4_name}")
        self._enter(target, now)

    def _mode_setpoint(self, now: float, dt: float) -> ControlSetpoint:
        state = self.nav_state
        est = self.est
        prm = self.params
        self._climb_intent = False
        if state is NavState.OFFBOARD:
            return self._offboard_setpoint(dt)
        if state is NavState.AUTO_LOITER:
            if self._goto is not None:
                return self._goto_setpoint(dt)
            return self._hold_setpoint()
        if state is NavState.ORBIT:
            return self._orbit_setpoint(dt)
        if state is NavState.AUTO_TAKEOFF:
            assert self._hold is not None
            target = self._takeoff_target_down
            if not self.armed:
                return ControlSetpoint("off")
            if abs(est.pos[2] - target) < prm["NAV_MC_ALT_RAD"] and not self.landed:
                self._say(SEV_INFO, "Takeoff complete, switching to LOITER")
                self._enter(NavState.AUTO_LOITER, now)
                self._hold = (self._hold[0], self._hold[1], target)
                return self._hold_setpoint()
            self._climb_intent = True
            vz = min(max((target - est.pos[2]) * prm["MPC_Z_P"], -prm["MPC_TKO_SPEED"]),
                     prm["MPC_Z_VEL_MAX_DN"])
            return ControlSetpoint("position", pos=(self._hold[0], self._hold[1], NAN),
                                   vel=(NAN, NAN, vz), yaw=self._hold_yaw)
        if state is NavState.AUTO_LAND:
            return self._land_setpoint()
        if state is NavState.AUTO_RTL:
            return self._rtl_setpoint(now)
        if state is NavState.AUTO_MISSION:
            return self._mission_setpoint(now)
        return self._manual_setpoint(dt)

    def _mission_setpoint(self, now: float) -> ControlSetpoint:
        """AUTO.MISSION: the navigator's setpoint, landing and RTL through the commander's."""
        est = self.est
        home_down = self.home.down_m if self.home else self._ground_down
        nav = self.navigator.step(now, est.pos, est.yaw, home_down, self.landed)
        if nav.kind == "rtl":
            if self.home is None:
                self._say(SEV_WARNING, "Mission: return to launch without home, landing")
                self._enter(NavState.AUTO_LAND, now)
                return self._land_setpoint()
            self._say(SEV_INFO, "Mission: returning to launch")
            self._enter(NavState.AUTO_RTL, now)
            return self._rtl_setpoint(now)
        if nav.kind == "land":
            self._hold = nav.pos
            self._hold_yaw = nav.yaw
            return self._land_setpoint()
        if not math.isnan(nav.yaw):
            self._hold_yaw = nav.yaw
        self._climb_intent = self._wants_climb(nav.pos, nav.vel)
        return ControlSetpoint("position", pos=nav.pos, vel=nav.vel, yaw=self._hold_yaw)

    def _hold_setpoint(self) -> ControlSetpoint:
        assert self._hold is not None
        if self.landed:
            return ControlSetpoint("idle")
        return ControlSetpoint("position", pos=self._hold, yaw=self._hold_yaw)

    def _land_setpoint(self) -> ControlSetpoint:
        assert self._hold is not None
        prm = self.params
        home_down = self.home.down_m if self.home else self._ground_down
        height = home_down - self.est.pos[2]
        # PX4 FlightTaskAuto: the auto descent speed above MPC_LAND_ALT1, the landing speed below.
        speed = prm["MPC_Z_V_AUTO_DN"] if height > prm["MPC_LAND_ALT1"] else prm["MPC_LAND_SPEED"]
        if self._descend:
            # No horizontal position: level attitude, descend at the landing speed.
            return ControlSetpoint("position", vel=(NAN, NAN, speed), acc=(0.0, 0.0, NAN),
                                   yaw=self._hold_yaw,
                                   tilt_max=math.radians(prm["MPC_TILTMAX_LND"]))
        return ControlSetpoint("position", pos=(self._hold[0], self._hold[1], NAN),
                               vel=(NAN, NAN, speed), yaw=self._hold_yaw,
                               tilt_max=math.radians(prm["MPC_TILTMAX_LND"]))

    def _rtl_setpoint(self, now: float) -> ControlSetpoint:
        """AUTO.RTL (PX4 RTL_TYPE 0): climb to RTL_RETURN_ALT, return to the closest of home
        and the rally points, descend to RTL_DESCEND_ALT, hover RTL_LAND_DELAY, land."""
        assert self.home is not None and self._hold is not None
        prm = self.params
        est = self.est
        home = self.home
        target_n, target_e = self._rtl_target
        return_down = min(home.down_m - prm["RTL_RETURN_ALT"], est.pos[2])
        if self._rtl_phase == "climb":
            self._hold = (self._hold[0], self._hold[1], min(self._hold[2], return_down))
            if est.pos[2] - self._hold[2] < prm["NAV_MC_ALT_RAD"]:
                self._rtl_phase = "return"
            self._climb_intent = True
            return ControlSetpoint("position", pos=self._hold, yaw=self._hold_yaw)
        if self._rtl_phase == "return":
            dn, de = target_n - est.pos[0], target_e - est.pos[1]
            dist = math.hypot(dn, de)
            if dist < prm["NAV_ACC_RAD"] and math.hypot(est.vel[0], est.vel[1]) < 0.5:
                descend_down = home.down_m - prm["RTL_DESCEND_ALT"]
                self._rtl_since = now
                if est.pos[2] < descend_down - prm["NAV_MC_ALT_RAD"]:
                    self._rtl_phase = "descend"
                    self._hold = (target_n, target_e, descend_down)
                elif prm["RTL_LAND_DELAY"] != 0.0:
                    self._rtl_phase = "loiter"
                    self._hold = (target_n, target_e, est.pos[2])
                else:
                    self._rtl_phase = "land"
                    self._hold = (target_n, target_e, est.pos[2])
            else:
                speed = min(prm["MPC_XY_CRUISE"], dist * prm["MPC_XY_P"])
                yaw = math.atan2(de, dn) if dist > 2.0 else self._hold_yaw
                self._hold_yaw = yaw
                return ControlSetpoint("position", pos=(NAN, NAN, self._hold[2]),
                                       vel=(dn / dist * speed, de / dist * speed, NAN), yaw=yaw)
        if self._rtl_phase == "descend":
            if abs(est.pos[2] - self._hold[2]) < prm["NAV_MC_ALT_RAD"]:
                self._rtl_phase = "loiter" if prm["RTL_LAND_DELAY"] != 0.0 else "land"
                self._rtl_since = now
            else:
                vz = min(max((self._hold[2] - est.pos[2]) * prm["MPC_Z_P"],
                             -prm["MPC_Z_V_AUTO_UP"]), prm["MPC_Z_V_AUTO_DN"])
                return ControlSetpoint("position", pos=(self._hold[0], self._hold[1], NAN),
                                       vel=(NAN, NAN, vz), yaw=self._hold_yaw)
        if self._rtl_phase == "loiter":
            delay = prm["RTL_LAND_DELAY"]
            if delay < 0.0 or now - self._rtl_since < delay:
                return ControlSetpoint("position", pos=self._hold, yaw=self._hold_yaw)
            self._rtl_phase = "land"
        return self._land_setpoint()

    def _offboard_setpoint(self, dt: float) -> ControlSetpoint:
        att = self._offboard_att
        if att is not None and att.body_rates_rad_s is not None:
            self._yaw_sp = self.est.yaw
            self._climb_intent = not self.landed or att.thrust > self._pv["MPC_THR_HOVER"]
            return ControlSetpoint("rates", rates=att.body_rates_rad_s, thrust=att.thrust)
        if att is not None:
            roll, pitch, yaw = euler_from_quat(att.q)
            yawspeed = 0.0 if _isnan(att.yaw_rate_rad_s) else att.yaw_rate_rad_s
            self._yaw_sp = wrap_pi(yaw)
            self._climb_intent = not self.landed or att.thrust > self._pv["MPC_THR_HOVER"]
            return ControlSetpoint("attitude", roll=roll, pitch=pitch, yaw=self._yaw_sp,
                                   yawspeed=yawspeed, thrust=att.thrust)
        sp = self._offboard_sp
        assert sp is not None
        prm = self._pv
        m = sp.type_mask
        est = self.est
        pos = (NAN if m & IGNORE_PX else sp.x, NAN if m & IGNORE_PY else sp.y,
               NAN if m & IGNORE_PZ else sp.z)
        vel = (NAN if m & IGNORE_VX else sp.vx, NAN if m & IGNORE_VY else sp.vy,
               NAN if m & IGNORE_VZ else sp.vz)
        acc = (NAN if m & IGNORE_AX else sp.afx, NAN if m & IGNORE_AY else sp.afy,
               NAN if m & IGNORE_AZ else sp.afz)
        if sp.frame == FRAME_BODY_NED:
            pos = (NAN, NAN, NAN)
            vn, ve = heading_to_ned(vel[0], vel[1], est.yaw)
            an, ae = heading_to_ned(acc[0], acc[1], est.yaw)
            vel = (vn, ve, vel[2])
            acc = (an, ae, acc[2])
        # Clamp to the PX4 limits (the controller would limit them anyway).
        vmax = prm["MPC_XY_VEL_MAX"]
        vh = math.sqrt(vel[0] * vel[0] + vel[1] * vel[1])  # as the compiled tick computes it
        if vh > vmax:
            vel = (vel[0] / vh * vmax, vel[1] / vh * vmax, vel[2])
        if not _isnan(vel[2]):
            vel = (vel[0], vel[1], min(max(vel[2], -prm["MPC_Z_VEL_MAX_UP"]),
                                       prm["MPC_Z_VEL_MAX_DN"]))
        a0, a1, a2 = acc
        acc = (a0 if a0 != a0 else min(max(a0, -MAX_ACCEL_M_S2), MAX_ACCEL_M_S2),
               a1 if a1 != a1 else min(max(a1, -MAX_ACCEL_M_S2), MAX_ACCEL_M_S2),
               a2 if a2 != a2 else min(max(a2, -MAX_ACCEL_M_S2), MAX_ACCEL_M_S2))
        yawspeed = 0.0
        if not m & IGNORE_YAW:
            self._yaw_sp = wrap_pi(sp.yaw)
        if not m & IGNORE_YAW_RATE:
            ymax = math.radians(prm["MC_YAWRATE_MAX"])
            yawspeed = min(max(sp.yaw_rate, -ymax), ymax)
            if m & IGNORE_YAW:
                self._yaw_sp = self._integrate_yaw(yawspeed, dt)
        self._climb_intent = self._wants_climb(pos, vel)
        return ControlSetpoint("position", pos=pos, vel=vel, acc=acc, yaw=self._yaw_sp,  # type: ignore[arg-type]
                               yawspeed=yawspeed)

    def _integrate_yaw(self, yawspeed: float, dt: float) -> float:
        """Yaw setpoint driven by a rate, kept within YAW_SP_MAX_LEAD_RAD of the heading."""
        yaw = wrap_pi(self._yaw_sp + yawspeed * dt)
        err = wrap_pi(yaw - self.est.yaw)
        lim = YAW_SP_MAX_LEAD_RAD
        if abs(err) > lim:
            yaw = wrap_pi(self.est.yaw + math.copysign(lim, err))
        return yaw

    def _wants_climb(self, pos: tuple[float, float, float], vel: tuple[float, float, float]
                     ) -> bool:
        if not self.landed:
            return True
        up_pos = not _isnan(pos[2]) and pos[2] < self.est.pos[2] - 0.3
        up_vel = not _isnan(vel[2]) and vel[2] < -0.2
        return up_pos or up_vel

    def _manual_setpoint(self, dt: float) -> ControlSetpoint:
        st = self._manual or _Sticks()
        prm = self.params
        est = self.est
        state = self.nav_state
        ymax = math.radians(prm["MPC_MAN_Y_MAX"])
        slow = state is NavState.POSCTL_SLOW
        if slow:
            ymax = min(ymax, math.radians(prm["MC_SLOW_DEF_YAWR"]))
        yawspeed = st.yaw * ymax
        self._yaw_sp = self._integrate_yaw(yawspeed, dt)
        tilt = math.radians(prm["MPC_MAN_TILT_MAX"])
        if state is NavState.ACRO:
            return self._acro_setpoint(st)
        if state in (NavState.MANUAL, NavState.STABILIZED):
            thrust = throttle_curve(st.throttle, int(prm["MPC_THR_CURVE"]), self._manthr_min,
                                    prm["MPC_THR_HOVER"], prm["MPC_THR_MAX"])
            self._climb_intent = st.throttle > 0.15
            return ControlSetpoint("attitude", roll=st.roll * tilt, pitch=-st.pitch * tilt,
                                   yaw=self._yaw_sp, yawspeed=yawspeed, thrust=thrust)
        # ALTCTL / POSCTL: throttle stick -> climb rate, centred = hold altitude.
        assert self._hold is not None
        dz = prm["MAN_DEADZONE"]
        stick_z = 2.0 * st.throttle - 1.0
        hold_n, hold_e, hold_d = self._hold
        if abs(stick_z) <= dz:
            vz = NAN
            if _isnan(hold_d):
                hold_d = est.pos[2]
        else:
            s = (abs(stick_z) - dz) / (1.0 - dz)
            vz = -s * prm["MPC_Z_VEL_MAX_UP"] if stick_z > 0 else s * prm["MPC_Z_VEL_MAX_DN"]
            if slow:
                vz = min(max(vz, -prm["MC_SLOW_DEF_VVEL"]), prm["MC_SLOW_DEF_VVEL"])
            hold_d = NAN
        self._climb_intent = stick_z > dz
        if state is NavState.ALTCTL:
            ax, ay = heading_to_ned(GRAVITY_M_S2 * math.tan(st.pitch * tilt),
                                    GRAVITY_M_S2 * math.tan(st.roll * tilt), est.yaw)
            self._hold = (NAN, NAN, hold_d)
            return ControlSetpoint("position", pos=(NAN, NAN, hold_d), vel=(NAN, NAN, vz),
                                   acc=(ax, ay, NAN), yaw=self._yaw_sp, yawspeed=yawspeed)
        # POSCTL: sticks -> horizontal velocity along the heading, centred = hold position.
        vmax = prm["MPC_VEL_MANUAL"]
        if state is NavState.POSCTL_SLOW:
            vmax = min(vmax, prm["MC_SLOW_DEF_HVEL"])
        sx = st.pitch if abs(st.pitch) > dz else 0.0
        sy = st.roll if abs(st.roll) > dz else 0.0
        if sx or sy:
            vn, ve = heading_to_ned(sx * vmax, sy * vmax, est.yaw)
            hold_n = hold_e = NAN
        else:
            vn = ve = NAN
            if _isnan(hold_n):
                if math.hypot(est.vel[0], est.vel[1]) < 0.3:
                    hold_n, hold_e = est.pos[0], est.pos[1]
                else:
                    vn = ve = 0.0  # brake first, then lock the position
        self._hold = (hold_n, hold_e, hold_d)
        return ControlSetpoint("position", pos=self._hold, vel=(vn, ve, vz),
                               yaw=self._yaw_sp, yawspeed=yawspeed)

    def _acro_setpoint(self, st: _Sticks) -> ControlSetpoint:
        """PX4's ACRO [mc_rate_control]: each stick through super-expo to a body rate
        (MC_ACRO_*_MAX), pitch stick forward = nose down; throttle straight to thrust."""
        prm = self.params
        e_rp, g_rp = prm["MC_ACRO_EXPO"], prm["MC_ACRO_SUPEXPO"]
        e_y, g_y = prm["MC_ACRO_EXPO_Y"], prm["MC_ACRO_SUPEXPOY"]
        rates = (superexpo(st.roll, e_rp, g_rp) * math.radians(prm["MC_ACRO_R_MAX"]),
                 superexpo(-st.pitch, e_rp, g_rp) * math.radians(prm["MC_ACRO_P_MAX"]),
                 superexpo(st.yaw, e_y, g_y) * math.radians(prm["MC_ACRO_Y_MAX"]))
        self._yaw_sp = self.est.yaw
        self._climb_intent = st.throttle > 0.15
        return ControlSetpoint("rates", rates=rates, thrust=min(st.throttle,
                                                                    prm["MPC_THR_MAX"]))

    # -- land detector ----------------------------------------------------------------------
    def _land_detector(self, now: float, dt: float, sp: ControlSetpoint) -> None:
        prm = self._pv
        est = self.est
        vz = est.vel[2]
        if self.landed:
            climbing = -vz > 0.3 or (self._ground_down - est.pos[2]) > 0.4
            if self._climb_intent and climbing:
                self.landed = False
                self._took_off = True
                self._landed_timer = 0.0
                self._say(SEV_INFO, "Takeoff detected")
            elif prm["COM_DISARM_PRFLT"] > 0 and not self._took_off and \
                    now - self._arm_time > prm["COM_DISARM_PRFLT"]:
                self.disarm(now, reason="auto-disarm: no takeoff")
            elif self._took_off and prm["COM_DISARM_LAND"] > 0 and \
                    now - self._landed_since > prm["COM_DISARM_LAND"]:
                self.disarm(now, reason="auto-disarm after landing")
            return
        hover = prm["MPC_THR_HOVER"]
        thr_min = prm["MPC_THR_MIN"]
        low_thrust = thr_min + (hover - thr_min) * LAND_LOW_THRUST_FRACTION
        if sp.kind == "attitude" or sp.kind == "rates":
            descend = sp.thrust <= low_thrust
        else:
            descend = (not _isnan(sp.vel[2]) and sp.vel[2] > LAND_DESCEND_VEL_M_S) or (
                not _isnan(sp.pos[2]) and sp.pos[2] > est.pos[2] + LAND_DESCEND_BELOW_M)
        ground_contact = (abs(vz) < prm["LNDMC_Z_VEL_MAX"]
                          and math.sqrt(est.vel[0] * est.vel[0] + est.vel[1] * est.vel[1])
                          < prm["LNDMC_XY_VEL_MAX"]
                          and descend)
        if ground_contact and self.thrust_sp <= low_thrust:
            self._landed_timer += dt
            if self._landed_timer >= LAND_TRIGGER_S:
                self.landed = True
                self._landed_since = now
                self._ground_down = est.pos[2]
                self._say(SEV_INFO, "Landing detected")
        else:
            self._landed_timer = 0.0


def expo(value: float, e: float) -> float:
    """PX4 math::expo: (1 - e) v + e v^3, v clamped to [-1, 1], e to [0, 1]."""
    v = min(max(value, -1.0), 1.0)
    e = min(max(e, 0.0), 1.0)
    return (1.0 - e) * v + e * v * v * v


def superexpo(value: float, e: float, g: float) -> float:
    """PX4 math::superexpo: expo(v, e) (1 - g) / (1 - |v| g), g clamped to [0, 0.99]."""
    v = min(max(value, -1.0), 1.0)
    g = min(max(g, 0.0), 0.99)
    return expo(v, e) * (1.0 - g) / (1.0 - abs(v) * g)


def throttle_curve(stick: float, curve: int, thr_min: float, hover: float,
                   thr_max: float) -> float:
    """PX4's STABILIZED thrust of a throttle stick (0..1, MANUAL_CONTROL z / 1000; PX4's
    -1..1 is 2 stick - 1) [mc_att_control StickToAttitudeSetpoint::throttleCurve]: MPC_THR_CURVE
    1 is linear from ``thr_min`` to ``thr_max``; 0 and 2 are piecewise linear through
    ``hover`` at the centred stick (0 through the hover thrust estimate, which here is
    MPC_THR_HOVER: this autopilot runs no estimator)."""
    s = min(max(stick, 0.0), 1.0)
    if curve == 1:
        return thr_min + s * (thr_max - thr_min)
    if s <= 0.5:
        return thr_min + 2.0 * s * (hover - thr_min)
    return hover + (2.0 * s - 1.0) * (thr_max - hover)


def hover_throttle_stick(state: NavState, params: Parameters) -> float:
    """The throttle stick (0..1, MANUAL_CONTROL z / 1000) that hovers in ``state``: centre in
    ALTCTL and POSCTL (climb-rate sticks) and in MANUAL/STABILIZED with MPC_THR_CURVE 0 or 2
    (the centred stick is MPC_THR_HOVER), MPC_THR_HOVER through the linear curve 1
    (MPC_MANTHR_MIN..MPC_THR_MAX, airborne), MPC_THR_HOVER itself in ACRO."""
    hover = params["MPC_THR_HOVER"]
    if state in (NavState.MANUAL, NavState.STABILIZED):
        if int(params["MPC_THR_CURVE"]) != 1:
            return 0.5
        lo = params["MPC_MANTHR_MIN"]
        return (hover - lo) / (params["MPC_THR_MAX"] - lo)
    if state is NavState.ACRO:
        return hover
    return 0.5
