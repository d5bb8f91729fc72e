"""Flight validation: the F450 flown through its MAVLink endpoint, as an offboard client.

The manoeuvres follow thesis section III.2 (AirSim's quadrotor was trusted after flying the
same commands in simulation and reality: a circle of 10 m radius and a square of 5 m side,
compared by symmetric Hausdorff distance, 1.47 m and 0.65 m) plus the step responses a PX4
tuning session looks at. Every command and setpoint is an encoded MAVLink message
(COMMAND_LONG, SET_POSITION_TARGET_LOCAL_NED) over an in-memory link to the vehicle's
``Endpoint``; the client never calls the commander or touches the FDM state. The figures
measure the truth (the airframe: the flight's real response); the telemetry the vehicle
sends (LOCAL_POSITION_NED, GPS_RAW_INT) is compared with it over the hover.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from autopilot_emulator.mavlink_client import MavClient
from autopilot_emulator.mavlink_endpoint import Endpoint
from autopilot_emulator.messages import PositionTarget
from autopilot_emulator.transports import MemoryLink
from sim_bridge.airframe import AirframeConfig, F450Airframe
from sim_bridge.frames import wrap_pi
from sim_bridge.lockstep import LockstepSim, Vehicle

SETPOINT_HZ = 50.0
"""Offboard setpoint stream rate of the validation client, Hz."""


# -- metrics ------------------------------------------------------------------------------
def step_metrics(t: np.ndarray, y: np.ndarray, y0: float, y1: float, band: float
                 ) -> dict[str, float]:
    """Rise time (10-90 %), overshoot and settling time of a step from y0 to y1 at t[0].

    ``band`` is the settling band half-width in the units of y. Overshoot is returned both in
    percent of the step and in the units of y.
    """
    amp = y1 - y0
    if amp == 0.0:
        raise ValueError("step of zero amplitude")
    frac = (y - y0) / amp
    t_rel = t - t[0]
    i10 = int(np.argmax(frac >= 0.1))
    i90 = int(np.argmax(frac >= 0.9))
    if frac[i90] < 0.9:
        rise = math.inf
    else:
        rise = float(t_rel[i90] - t_rel[i10])
    peak = float(np.max(frac))
    overshoot = max(0.0, peak - 1.0)
    outside = np.nonzero(np.abs(y - y1) > band)[0]
    if len(outside) == 0:
        settle = 0.0
    elif outside[-1] == len(y) - 1:
        settle = math.inf
    else:
        settle = float(t_rel[outside[-1] + 1])
    return {
        "rise_s": rise,
        "overshoot_pct": 100.0 * overshoot,
        "overshoot": overshoot * abs(amp),
        "settle_s": settle,
    }


def hausdorff(a: np.ndarray, b: np.ndarray) -> float:
    """Symmetric Hausdorff distance between point sets a (N x d) and b (M x d)."""
    def directed(p: np.ndarray, q: np.ndarray) -> float:
        worst = 0.0
        for start in range(0, len(p), 512):
            chunk = p[start:start + 512]
            d2 = ((chunk[:, None, :] - q[None, :, :]) ** 2).sum(axis=2)
            worst = max(worst, float(np.sqrt(d2.min(axis=1)).max()))
        return worst
    return max(directed(a, b), directed(b, a))


def circle_path(center: tuple[float, float], radius: float, n: int = 2000) -> np.ndarray:
    ang = np.linspace(0.0, 2.0 * math.pi, n, endpoint=False)
    return np.stack([center[0] + radius * np.cos(ang), center[1] + radius * np.sin(ang)], axis=1)


def polyline_path(corners: list[tuple[float, float]], spacing: float = 0.01) -> np.ndarray:
    pts = []
    for (x0, y0), (x1, y1) in zip(corners[:-1], corners[1:], strict=True):
        n = max(2, int(math.hypot(x1 - x0, y1 - y0) / spacing))
        s = np.linspace(0.0, 1.0, n, endpoint=False)
        pts.append(np.stack([x0 + (x1 - x0) * s, y0 + (y1 - y0) * s], axis=1))
    pts.append(np.array([corners[-1]]))
    return np.concatenate(pts)


# -- the scripted client ------------------------------------------------------------------
@dataclass
class Trace:
    """Samples of one manoeuvre at the setpoint rate."""

    t: list[float] = field(default_factory=list)
    pos: list[tuple[float, float, float]] = field(default_factory=list)
    vel: list[tuple[float, float, float]] = field(default_factory=list)
    yaw: list[float] = field(default_factory=list)
    sp: list[tuple[float, ...]] = field(default_factory=list)

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        return (np.array(self.t), np.array(self.pos), np.array(self.vel), np.array(self.yaw))


@dataclass
class EstimateLog:
    """What the vehicle reported during one stretch, beside the truth at each report."""

    pos_err_m: list[float] = field(default_factory=list)
    """|LOCAL_POSITION_NED position - true position| (3D, m), one per LOCAL_POSITION_NED."""
    eph_m: list[float] = field(default_factory=list)
    """GPS_RAW_INT h_acc / 1000 (its eph field carries HDOP), m, one per GPS_RAW_INT."""
    test_ratio: list[float] = field(default_factory=list)
    """The largest innovation test ratio (velocity, horizontal and vertical position) of
    each ESTIMATOR_STATUS; > 1 means a measurement was rejected."""


class ScriptedClient:
    """Drives one vehicle as an offboard companion computer would, with the sim's clock.

    Every command and setpoint is an encoded MAVLink message over an in-memory link to the
    vehicle's ``Endpoint`` (onboard profile); every COMMAND_LONG must come back ACCEPTED.
    Setpoints are streamed at SETPOINT_HZ and the endpoint is polled (and its due telemetry
    sent) at the position-loop rate, both counted from the start of each ``fly``; a command
    is polled at once (the in-process link has no latency), so it acts at the moment it is
    sent, as a direct call would.
    """

    def __init__(self, sim: LockstepSim, vehicle: Vehicle) -> None:
        self.sim = sim
        self.v = vehicle
        self.endpoint = Endpoint(vehicle.autopilot, vehicle.airframe)
        self.mem = MemoryLink()
        self.endpoint.add_link(self.mem.vehicle, profile="onboard")
        self.mav = MavClient(self.mem.client, target_system=vehicle.sysid)
        self._every = int(round(sim.physics_hz / SETPOINT_HZ))
        self._poll_every = int(round(sim.physics_hz / sim.position_hz))
        self._log: EstimateLog | None = None
        self.heartbeat: Any = None
        """The last HEARTBEAT received."""
        self.gps_h_acc_mm_sent: list[int] = []
        """h_acc (the receiver's horizontal accuracy) of every GPS_RAW_INT received, mm."""

    def _receive(self) -> list[Any]:
        """Decode what arrived; log the estimate against truth at this instant."""
        msgs = self.mav.recv()
        log = self._log
        for m in msgs:
            kind = m.get_type()
            if kind == "LOCAL_POSITION_NED":
                if log is not None:
                    pn, pe, pd = self.v.airframe.read_position_velocity()[:3]
                    log.pos_err_m.append(math.sqrt((m.x - pn) ** 2 + (m.y - pe) ** 2
                                                   + (m.z - pd) ** 2))
            elif kind == "GPS_RAW_INT":
                self.gps_h_acc_mm_sent.append(m.h_acc)
                if log is not None:
                    log.eph_m.append(m.h_acc / 1000.0)
            elif kind == "ESTIMATOR_STATUS":
                if log is not None:
                    log.test_ratio.append(max(m.vel_ratio, m.pos_horiz_ratio, m.pos_vert_ratio))
            elif kind == "HEARTBEAT":
                self.heartbeat = m
        return msgs

    def command(self, command: int, *params: float) -> Any:
        """Send COMMAND_LONG, let the endpoint handle it now; raise unless ACCEPTED."""
        name = mavlink.enums["MAV_CMD"][command].name if command in mavlink.enums["MAV_CMD"] \
            else str(command)
        self.mav.command(command, *params)
        self.endpoint.poll(self.sim.time_s)
        msgs = self._receive()
        acks = [m for m in msgs if m.get_type() == "COMMAND_ACK" and m.command == command]
        if not acks:
            raise RuntimeError(f"{name}: no COMMAND_ACK")
        result = acks[-1].result
        if result != mavlink.MAV_RESULT_ACCEPTED:
            res_name = mavlink.enums["MAV_RESULT"][result].name
            said = [m.text for m in msgs if m.get_type() == "STATUSTEXT"]
            raise RuntimeError(f"{name} refused: {res_name}" + (f" ({'; '.join(said)})"
                                                                if said else ""))
        return msgs

    def mode(self) -> tuple[bool, str]:
        """(armed, PX4 mode name) from a HEARTBEAT asked for now (REQUEST_MESSAGE)."""
        self.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_HEARTBEAT)
        hb = self.heartbeat
        armed = bool(hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
        return armed, mavutil.interpret_px4_mode(hb.base_mode, hb.custom_mode)

    def fly(self, seconds: float, setpoint: Callable[[float], PositionTarget] | None = None,
            trace: Trace | None = None, sp_values: Callable[[float], tuple[float, ...]]
            | None = None, estimates: EstimateLog | None = None) -> None:
        """Run for ``seconds``; stream setpoint(t_rel) at SETPOINT_HZ and record a trace (and
        the telemetry against truth into ``estimates``)."""
        sim, af, ep, mav = self.sim, self.v.airframe, self.endpoint, self.mav
        n = int(round(seconds * sim.physics_hz))
        t0 = sim.time_s
        self._log = estimates
        rejected0 = ep.rejected.counts.get("bad_setpoint", 0)
        for i in range(n):
            now = sim.time_s
            if i % self._every == 0:
                t_rel = now - t0
                if setpoint is not None:
                    mav.setpoint(setpoint(t_rel), int(now * 1000))
                if trace is not None:
                    pn, pe, pd, vn, ve, vd = af.read_position_velocity()
                    trace.t.append(t_rel)
                    trace.pos.append((pn, pe, pd))
                    trace.vel.append((vn, ve, vd))
                    trace.yaw.append(wrap_pi(af.read_euler()[2]))
                    if sp_values is not None:
                        trace.sp.append(sp_values(t_rel))
            if i % self._poll_every == 0:
                ep.poll(now)
                if now >= ep.next_telemetry_s:
                    ep.send_telemetry(now)
                self._receive()
                if ep.rejected.counts.get("bad_setpoint", 0) != rejected0:
                    raise RuntimeError(f"setpoint refused at t={now:.3f} s")
            sim.step()
        self._log = None
        crash = self.v.airframe.crashed
        if crash:
            raise RuntimeError(f"vehicle crashed during validation: {crash}")

    def position(self) -> tuple[float, float, float]:
        return self.v.airframe.read_position_velocity()[:3]


class _TrapezoidEdge:
    """Straight-line setpoints from p0 to p1 with a trapezoidal speed profile."""

    def __init__(self, p0: tuple[float, float], p1: tuple[float, float], accel: float,
                 speed: float, alt: float) -> None:
        self.p0 = p0
        self.length = math.hypot(p1[0] - p0[0], p1[1] - p0[1])
        self.ux = (p1[0] - p0[0]) / self.length
        self.uy = (p1[1] - p0[1]) / self.length
        self.a = accel
        self.v = min(speed, math.sqrt(accel * self.length))
        self.t_acc = self.v / accel
        self.t_cruise = (self.length - self.v * self.t_acc) / self.v
        self.duration = 2.0 * self.t_acc + self.t_cruise
        self.alt = alt

    def profile(self, t: float) -> tuple[float, float, float]:
        """(distance, speed, acceleration) along the edge at time t."""
        a, v, ta, tc = self.a, self.v, self.t_acc, self.t_cruise
        if t <= 0.0:
            return 0.0, 0.0, 0.0
        if t < ta:
            return 0.5 * a * t * t, a * t, a
        if t < ta + tc:
            return 0.5 * a * ta * ta + v * (t - ta), v, 0.0
        if t < self.duration:
            td = self.duration - t
            return self.length - 0.5 * a * td * td, a * td, -a
        return self.length, 0.0, 0.0

    def xy(self, t: float) -> tuple[float, float]:
        s = self.profile(t)[0]
        return self.p0[0] + self.ux * s, self.p0[1] + self.uy * s

    def setpoint(self, t: float) -> PositionTarget:
        s, v, a = self.profile(t)
        ux, uy = self.ux, self.uy
        return PositionTarget.position_ned(
            self.p0[0] + ux * s, self.p0[1] + uy * s, -self.alt, yaw=0.0,
            velocity=(ux * v, uy * v, 0.0), accel=(ux * a, uy * a, 0.0))


def _fdm_only_rtf(seconds: float, esc: float) -> float:
    """Real-time factor of the bare FDM with fixed ESC commands (the ceiling)."""
    af = F450Airframe(AirframeConfig(start_alt_m=50.0))
    af.set_motor_commands(esc, esc, esc, esc)
    n = int(round(seconds / af.dt))
    t = time.perf_counter()
    for _ in range(n):
        af.step()
    return seconds / (time.perf_counter() - t)


def _autopilot_rtf(seconds: float) -> float:
    """Real-time factor of one F450 with its autopilot holding a hover (no client)."""
    sim = LockstepSim()
    cfg = AirframeConfig()
    v = sim.add_vehicle(cfg)
    client = ScriptedClient(sim, v)
    client.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
    client.command(mavlink.MAV_CMD_NAV_TAKEOFF, *([math.nan] * 6), cfg.origin.alt_m + 10)
    sim.run(8.0)
    t = time.perf_counter()
    sim.run(seconds)
    return seconds / (time.perf_counter() - t)


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(x))))


@dataclass
class Validation:
    """One validation flight: its figures and the client that flew it."""

    figures: dict[str, object]
    client: ScriptedClient
    hover_estimates: EstimateLog
    """The telemetry logged over the OFFBOARD position-hold hover."""


def validate_flight(plot_dir: Path | None = None,
                    wind_ned_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0),
                    turbulence_severity: int = 0, seed: int = 0, sensors: str = "ideal",
                    hover_s: float = 30.0) -> dict[str, object]:
    """Fly every manoeuvre; return the figures (and write plots when asked).

    With wind and turbulence (JSBSim's atmosphere) the same manoeuvres measure disturbance
    rejection; the acceptance bounds are stated for still air. ``sensors`` is the vehicle's
    sensor profile (``LockstepSim.add_vehicle``); ``hover_s`` the length of the OFFBOARD
    position-hold hover the hover figures come from, s (> 0).
    """
    return fly_validation(plot_dir, wind_ned_m_s, turbulence_severity, seed, sensors,
                          hover_s).figures


def fly_validation(plot_dir: Path | None = None,
                   wind_ned_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0),
                   turbulence_severity: int = 0, seed: int = 0, sensors: str = "ideal",
                   hover_s: float = 30.0) -> Validation:
    """``validate_flight``, also returning the client (its endpoint's counters, telemetry)."""
    if not (math.isfinite(hover_s) and hover_s > 0.0):
        raise ValueError(f"hover_s must be > 0 s, got {hover_s}")
    wall0 = time.perf_counter()
    sim = LockstepSim(seed=seed)
    cfg = AirframeConfig(wind_ned_m_s=wind_ned_m_s, turbulence_severity=turbulence_severity,
                         turbulence_seed=seed)
    v = sim.add_vehicle(cfg, sensors=sensors)
    c = ScriptedClient(sim, v)
    origin_alt = cfg.origin.alt_m  # the field's altitude AMSL, known to the operator
    alt = 10.0
    out: dict[str, object] = {"fdm": "jsbsim:F450", "physics_hz": sim.physics_hz,
                              "position_hz": sim.position_hz,
                              "wind_ned_m_s": list(wind_ned_m_s),
                              "turbulence_severity": turbulence_severity,
                              "sensors": sensors}
    plots: dict[str, tuple[Trace, str]] = {}

    # Takeoff to 10 m, then OFFBOARD position hold (30 s by default).
    c.fly(0.5)
    c.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
    c.command(mavlink.MAV_CMD_NAV_TAKEOFF, *([math.nan] * 6), origin_alt + alt)
    takeoff = Trace()
    c.fly(15.0, trace=takeoff)
    _, mode = c.mode()
    if mode != "LOITER":
        raise RuntimeError(f"takeoff did not finish: {mode}")
    hold = PositionTarget.position_ned(0.0, 0.0, -alt, yaw=0.0)
    c.fly(1.0, lambda t: hold)
    c.command(mavlink.MAV_CMD_DO_SET_MODE, 1.0, 6.0, 0.0)
    c.fly(5.0, lambda t: hold)
    hover = Trace()
    est = EstimateLog()
    c.fly(hover_s, lambda t: hold, hover, estimates=est)
    _, pos, _, _ = hover.arrays()
    out["hover_alt_err_max_m"] = float(np.max(np.abs(pos[:, 2] + alt)))
    out["hover_drift_max_m"] = float(np.max(np.hypot(pos[:, 0] - pos[0, 0], pos[:, 1] - pos[0, 1])))
    out["hover_esc_mean"] = float(np.mean(v.airframe.motor_commands))
    horiz = np.hypot(pos[:, 0] - hold.x, pos[:, 1] - hold.y)
    true_alt = -pos[:, 2]
    out["hover_alt_p2p_m"] = float(np.max(true_alt) - np.min(true_alt))
    out["hover_horiz_rms_m"] = _rms(horiz)
    out["hover_horiz_max_m"] = float(np.max(horiz))
    out["hover_vert_rms_m"] = _rms(true_alt - alt)
    if not est.pos_err_m or not est.eph_m:
        raise RuntimeError(f"no LOCAL_POSITION_NED / GPS_RAW_INT in the {hover_s:g} s hover "
                           f"({len(est.pos_err_m)} / {len(est.eph_m)} received)")
    out["estimate_pos_err_rms_m"] = _rms(np.array(est.pos_err_m))
    out["reported_eph_m"] = math.fsum(est.eph_m) / len(est.eph_m)
    out["innovation_test_ratio_max"] = max(est.test_ratio, default=0.0)
    plots["hover"] = (hover, "alt")

    # Forward velocity step 0 -> 2 m/s (LOCAL_NED velocity, yaw 0 = north = forward).
    vstep = PositionTarget.velocity_ned(2.0, 0.0, 0.0, yaw=0.0)
    trace = Trace()
    c.fly(8.0, lambda t: vstep, trace, lambda t: (2.0,))
    t, pos, vel, _ = trace.arrays()
    m = step_metrics(t, vel[:, 0], 0.0, 2.0, band=0.05 * 2.0)
    out["vel_step_rise_s"] = m["rise_s"]
    out["vel_step_overshoot_pct"] = m["overshoot_pct"]
    out["vel_step_settle_s"] = m["settle_s"]
    plots["vel_step"] = (trace, "vn")
    here = c.position()
    stop = PositionTarget.velocity_ned(0.0, 0.0, 0.0, yaw=0.0)
    c.fly(4.0, lambda t: stop)
    here = c.position()
    hold = PositionTarget.position_ned(here[0], here[1], -alt, yaw=0.0)
    c.fly(4.0, lambda t: hold)

    # Climb step: 1 m/s up.
    climb = PositionTarget.velocity_ned(0.0, 0.0, -1.0, yaw=0.0)
    trace = Trace()
    c.fly(4.0, lambda t: climb, trace, lambda t: (1.0,))
    t, pos, vel, _ = trace.arrays()
    m = step_metrics(t, -vel[:, 2], 0.0, 1.0, band=0.05)
    out["climb_step_rise_s"] = m["rise_s"]
    out["climb_step_overshoot_pct"] = m["overshoot_pct"]
    out["climb_step_settle_s"] = m["settle_s"]
    plots["climb_step"] = (trace, "climb")
    c.fly(3.0, lambda t: stop)
    here = c.position()
    hold = PositionTarget.position_ned(here[0], here[1], -alt, yaw=0.0)
    c.fly(5.0, lambda t: hold)

    # Yaw step: 30 deg with position held.
    here = c.position()
    yaw_target = math.radians(30.0)
    ystep = PositionTarget.position_ned(here[0], here[1], here[2], yaw=yaw_target)
    trace = Trace()
    c.fly(5.0, lambda t: ystep, trace, lambda t: (30.0,))
    t, _, _, yaw = trace.arrays()
    yaw_deg = np.degrees(np.unwrap(yaw))
    m = step_metrics(t, yaw_deg, float(yaw_deg[0]), 30.0, band=2.0)
    out["yaw_step_rise_s"] = m["rise_s"]
    out["yaw_step_settle_s"] = m["settle_s"]
    out["yaw_step_overshoot_deg"] = m["overshoot"]
    plots["yaw_step"] = (trace, "yaw")
    hold0 = PositionTarget.position_ned(here[0], here[1], -alt, yaw=0.0)
    c.fly(4.0, lambda t: hold0)

    # Circle of 10 m radius at 2 m/s: position + velocity + acceleration feed-forward.
    radius, speed = 10.0, 2.0
    here = c.position()
    center = (here[0] - radius, here[1])
    omega = speed / radius

    def circle_sp(t: float) -> PositionTarget:
        a = omega * t
        ca, sa = math.cos(a), math.sin(a)
        return PositionTarget.position_ned(
            center[0] + radius * ca, center[1] + radius * sa, -alt, yaw=0.0,
            velocity=(-speed * sa, speed * ca, 0.0),
            accel=(-speed * omega * ca, -speed * omega * sa, 0.0))

    lap = 2.0 * math.pi / omega
    c.fly(2.0, lambda t: circle_sp(0.0))
    trace = Trace()
    c.fly(lap * 1.05, circle_sp, trace,
          lambda t: (circle_sp(t).x, circle_sp(t).y))
    _, pos, _, _ = trace.arrays()
    out["circle_hausdorff_m"] = hausdorff(pos[:, :2], circle_path(center, radius))
    out["circle_alt_err_max_m"] = float(np.max(np.abs(pos[:, 2] + alt)))
    plots["circle"] = (trace, "xy")
    c.fly(4.0, lambda t: circle_sp(lap * 1.05))

    # Square of 5 m side: each edge flown as a trapezoidal profile (1 m/s^2, 2 m/s) of
    # position + velocity + acceleration setpoints, stopping 1 s at each corner.
    here = c.position()
    side = 5.0
    corners = [(here[0], here[1]), (here[0] + side, here[1]),
               (here[0] + side, here[1] + side), (here[0], here[1] + side), (here[0], here[1])]
    trace = Trace()
    for (x0, y0), (x1, y1) in zip(corners[:-1], corners[1:], strict=True):
        edge = _TrapezoidEdge((x0, y0), (x1, y1), accel=1.0, speed=2.0, alt=alt)
        c.fly(edge.duration + 1.0, edge.setpoint, trace, edge.xy)
    _, pos, _, _ = trace.arrays()
    out["square_hausdorff_m"] = hausdorff(pos[:, :2], polyline_path(corners))
    plots["square"] = (trace, "xy")

    # Land and auto-disarm.
    c.command(mavlink.MAV_CMD_NAV_LAND)
    landing = Trace()
    armed = True
    for _ in range(60):
        c.fly(1.0, trace=landing)
        armed, _ = c.mode()
        if not armed:
            break
    out["landed_and_disarmed"] = not armed
    out["sim_time_s"] = sim.time_s
    out["validation_wall_s"] = time.perf_counter() - wall0

    # Throughput: the same physics with and without the autopilot, measured back to back.
    rtf_ap = _autopilot_rtf(20.0)
    rtf_fdm = _fdm_only_rtf(20.0, float(out["hover_esc_mean"]))  # type: ignore[arg-type]
    out["realtime_factor"] = rtf_ap
    out["fdm_only_realtime_factor"] = rtf_fdm
    out["realtime_ratio_to_fdm_only"] = rtf_ap / rtf_fdm

    if plot_dir is not None:
        _plot(plot_dir, plots, out)
    return Validation(out, c, est)


def _plot(plot_dir: Path, plots: dict[str, tuple[Trace, str]], out: dict[str, object]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plot_dir.mkdir(parents=True, exist_ok=True)
    for name, (trace, kind) in plots.items():
        t, pos, vel, yaw = trace.arrays()
        fig, ax = plt.subplots(figsize=(7, 4.5))
        if kind == "xy":
            sp = np.array(trace.sp)
            ax.plot(sp[:, 1], sp[:, 0], "k--", lw=1, label="setpoint")
            ax.plot(pos[:, 1], pos[:, 0], "C0", lw=1.5, label="flown")
            if name == "circle":
                ref = circle_path(_circle_center(sp), 10.0)
                ax.plot(ref[:, 1], ref[:, 0], "C2:", lw=1, label="reference circle")
            ax.set_xlabel("east [m]")
            ax.set_ylabel("north [m]")
            ax.set_aspect("equal")
            ax.set_title(f"{name}: Hausdorff {out[name + '_hausdorff_m']:.3f} m")
        else:
            series = {"alt": (-pos[:, 2], "altitude [m]"),
                      "vn": (vel[:, 0], "north velocity [m/s]"),
                      "climb": (-vel[:, 2], "climb rate [m/s]"),
                      "yaw": (np.degrees(np.unwrap(yaw)), "yaw [deg]")}[kind]
            ax.plot(t, series[0], "C0", label="response")
            if trace.sp:
                ax.plot(t, np.array(trace.sp)[:, 0], "k--", label="setpoint")
            ax.set_xlabel("time [s]")
            ax.set_ylabel(series[1])
            ax.set_title(name)
        ax.grid(True, alpha=0.3)
        ax.legend()
        fig.tight_layout()
        fig.savefig(plot_dir / f"{name}.png", dpi=110)
        plt.close(fig)


def _circle_center(sp: np.ndarray) -> tuple[float, float]:
    north = float((sp[:, 0].max() + sp[:, 0].min()) / 2)
    east = float((sp[:, 1].max() + sp[:, 1].min()) / 2)
    return north, east


RESPONSE_ACCEPTANCE: dict[str, tuple[str, float]] = {
    "hover_alt_err_max_m": ("<=", 0.2),
    "hover_drift_max_m": ("<=", 0.3),
    "vel_step_rise_s": ("<=", 1.5),
    "vel_step_overshoot_pct": ("<=", 15.0),
    "vel_step_settle_s": ("<=", 3.0),
    "climb_step_rise_s": ("<=", 1.5),
    "yaw_step_settle_s": ("<=", 2.0),
    "yaw_step_overshoot_deg": ("<=", 5.0),
    "circle_hausdorff_m": ("<=", 1.0),
    "square_hausdorff_m": ("<=", 0.65),
}
"""The flight-core acceptance bounds on the flight itself (simulated time: the tests assert
these)."""
SPEED_ACCEPTANCE: dict[str, tuple[str, float]] = {
    "realtime_factor": (">=", 100.0),
    "realtime_ratio_to_fdm_only": (">=", 0.4),
}
"""The flight core's throughput bounds (wall clock: reported by `validate-flight`, never a
test's pass or fail, since they depend on the machine's load)."""
ACCEPTANCE = {**RESPONSE_ACCEPTANCE, **SPEED_ACCEPTANCE}
"""The flight-core acceptance bounds (issue: flight core), the table `validate-flight` prints."""


def check(out: dict[str, object],
          bounds: dict[str, tuple[str, float]] | None = None) -> dict[str, bool]:
    """Which acceptance bounds (default: all of ACCEPTANCE) the figures meet."""
    res = {}
    for key, (op, bound) in (ACCEPTANCE if bounds is None else bounds).items():
        value = float(out[key])  # type: ignore[arg-type]
        res[key] = value <= bound if op == "<=" else value >= bound
    return res


def format_table(out: dict[str, object]) -> str:
    ok = check(out)
    lines = [f"{'figure':32s} {'value':>10s}  bound", "-" * 56]
    for key, value in out.items():
        if isinstance(value, float):
            bound = ACCEPTANCE.get(key)
            mark = ""
            if bound:
                mark = f"  {bound[0]} {bound[1]:g}  {'ok' if ok[key] else 'FAIL'}"
            lines.append(f"{key:32s} {value:10.3f}{mark}")
        elif not isinstance(value, list):
            lines.append(f"{key:32s} {value!s:>10s}")
    return "\n".join(lines)
