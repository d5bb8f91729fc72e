"""Demonstrations from recorded flights: a bridge session's .tlog (a human at a ground station
or any MAVLink client) turned into transitions of the scenario's Counter3D environment.

The session is re-simulated exactly (the replay of ``counterdrone replay``: the recorded
incoming frames fed at their recorded simulated times, deviation 0). At every agent period
after the pilot took control (OFFBOARD or a manual mode), the observation is built as the
environment builds it, the pilot's commands during the period are classified into the
environment's discrete actions (a period without a new command keeps the one in effect, as
the autopilot does), and the reward is the environment's. A period [t_k, t_k+1) holds the
commands the endpoint handled from t_k on, up to (not at) t_k+1: one handled at t_k acts in
that period (the observation at t_k is taken before it is handled). The episode ends at the
learner's first event, inside its period as in the environment. Periods before any
classifiable command give no transition.

Classification into Counter3D's actions (0 forward, 1 yaw left, 2 yaw right, 3 down, 4 up):
SET_POSITION_TARGET_LOCAL_NED forward velocity -> forward; zero horizontal velocity with a
yaw setpoint left/right of the heading -> yaw left/right; a vertical velocity -> down/up.
MANUAL_CONTROL (a pilot station's or QGC's sticks, whatever the mode): the mean of the sticks
in effect over the period, time-weighted as the autopilot flew them (the one in effect at
the period's start included; a burst handled at one instant, such as the sticks a station
sends during its countdown at t = 0, counts as its last), the first that applies of: yaw
stick (|r| > 300) -> yaw left/right; throttle away from the stick that hovers in the mode
flown (|z - z_hover| > 150; z_hover 500 in ALTCTL/POSCTL and in STABILIZED with PX4's
default MPC_THR_CURVE 0, MPC_THR_HOVER's stick in ACRO and with curve 1) -> up/down; pitch
stick forward (x > 300) -> forward. Sticks near the centre (or roll alone, or pitch back:
Counter3D has no action for them) classify as nothing: the action in effect goes on.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from agents.replay import Transitions
from autopilot_emulator.commander import hover_throttle_stick
from autopilot_emulator.link import COMPID
from autopilot_emulator.messages import FRAME_BODY_NED, IGNORE_YAW, NavState
from autopilot_emulator.transports import MemoryLink
from scenarios.presets import resolve
from sim_bridge.bridge import SimLoop, decode_tlog, parse_scenario_tag, route_incoming
from sim_bridge.camera import depth_to_nearness
from sim_bridge.envs.core import EnvConfig
from sim_bridge.envs.observations import Percept, counter3d_observation
from sim_bridge.envs.rewards import reward_ch6
from sim_bridge.frames import wrap_pi
from sim_bridge.scenario_sim import ScenarioSim
from sim_bridge.stepping import EVENT_CHECK_STEPS


def classify_setpoint(msg: Any, yaw: float) -> int | None:
    """The Counter3D action a SET_POSITION_TARGET_LOCAL_NED commands, or None."""
    if msg.coordinate_frame == FRAME_BODY_NED and msg.vx > 0.5:
        return 0
    if abs(msg.vz) > 0.05 and math.hypot(msg.vx, msg.vy) < 0.1:
        return 3 if msg.vz > 0 else 4
    if not msg.type_mask & IGNORE_YAW and math.hypot(msg.vx, msg.vy) < 0.1:
        d = wrap_pi(msg.yaw - yaw)
        if abs(d) > math.radians(5.0):
            return 1 if d < 0 else 2
    if math.hypot(msg.vx, msg.vy) > 0.5:
        return 0
    return None


def classify_sticks(x: float, z: float, r: float, z_hover: float = 500.0) -> int | None:
    """The Counter3D action of mean MANUAL_CONTROL sticks over a period, or None; ``z_hover``
    is the throttle (0..1000) that hovers in the mode flown."""
    if abs(r) > 300:
        return 1 if r < 0 else 2
    if abs(z - z_hover) > 150:
        return 4 if z > z_hover else 3
    if x > 300:
        return 0
    return None


def tlog_demonstrations(path: str | Path, episode_id: int = -2_000_000) -> Transitions:
    """Counter3D transitions of the recorded session at ``path`` (see the module doc)."""
    decoded = decode_tlog(path)
    name, seed = None, 0
    for _, _, msg in decoded:
        if msg.get_srcSystem() == 1 and msg.get_srcComponent() == COMPID:
            tag = parse_scenario_tag(msg.text) if msg.get_type() == "STATUSTEXT" else None
            if tag is not None and name is None:
                name, seed = tag[0], tag[1] or 0
    if name is None or name == "hover":
        raise ValueError(f"{path}: not a recording of an environment scenario ({name})")
    spec = resolve(name)
    cfg = EnvConfig.from_scenario(spec, {})
    if cfg.kind != "counter3d":
        raise ValueError(f"{path}: scenario {name} is a {cfg.kind} scenario; only counter3d "
                         "sessions convert")
    ss = ScenarioSim.for_episode(spec, seed)
    loop = SimLoop(ss.sim, stepper=ss)
    # The learner's input only: the traffic pilots fly again (as they did, to the bit).
    incoming = route_incoming(decoded, {v.sysid for v in ss.vehicles},
                              {p.sysid: p.vehicle.sysid for p in ss.traffic}, 1)[1]
    link = MemoryLink()
    loop.endpoint(1).add_link(link.vehicle, "quiet")
    cmd = ss.learner.autopilot.commander
    nav = loop.endpoint(1).state  # what the telemetry reports: truth, or the estimate
    period_steps = int(round(cfg.agent_period_s * ss.sim.physics_hz))
    rows: list[tuple[Any, ...]] = []
    idx = 0
    obs = None
    window: list[tuple[int, Any]] = []  # (handled at, us; message) of the period so far
    period_start_us = 0
    stick_before: Any = None  # the MANUAL_CONTROL in effect when the period began
    yaw0 = 0.0
    in_effect: int | None = None
    k = 0
    dist_prev = 0.0
    end_us = decoded[-1][0]
    while ss.sim.time_s * 1e6 <= end_us:
        now_us = int(round(ss.sim.time_s * 1e6))
        arrived = []  # handled in this step: in effect from now on, i.e. in the next period
        while idx < len(incoming) and incoming[idx][0] <= now_us:
            link.client.write(incoming[idx][1])
            if incoming[idx][2].get_type() in ("SET_POSITION_TARGET_LOCAL_NED",
                                               "MANUAL_CONTROL"):
                arrived.append((incoming[idx][0], incoming[idx][2]))
            idx += 1
        link.client.inbox.clear()
        if ss.sim.steps == 0:
            # What arrived at t = 0 (a pilot station's countdown: the sticks and the mode
            # switch) is in effect from t = 0, as the step's own poll at t = 0 would make it.
            loop.endpoint(1).poll(0.0)
        active = cmd.nav_state is NavState.OFFBOARD or cmd.nav_state.is_manual
        boundary = ss.sim.steps % period_steps == 0
        events: list[Any] = [e for e in ss.events() if e.sysid == 1] \
            if obs is not None and ss.sim.steps % EVENT_CHECK_STEPS == 0 else []
        if boundary or events:
            new_obs, dist = _observe(ss, cfg, nav)
            if obs is not None:
                z_hover = 1000.0 * hover_throttle_stick(cmd.nav_state, cmd.params)
                action = _classify(window, yaw0, z_hover, stick_before, period_start_us,
                                   now_us)
                if action is None:
                    action = in_effect  # no new command: the autopilot flies the last one
                in_effect = action
                caught = any(e.kind == "catch" for e in events)
                if action is not None:
                    r = reward_ch6(k, dist_prev, dist, caught)
                    rows.append((obs["image"], obs["scalars"], action, r, new_obs["image"],
                                 new_obs["scalars"], bool(events), False, episode_id))
                    k += 1
                if events:
                    break  # the episode ended inside this period, as in the environment
            stick_before = next((m for _, m in reversed(window)
                                 if m.get_type() == "MANUAL_CONTROL"), stick_before)
            window = []
            period_start_us = now_us
            yaw0 = wrap_pi(ss.learner.airframe.read_euler()[2])
            obs, dist_prev = (new_obs, dist) if active else (None, dist)
        window.extend(arrived)
        loop.step()
    loop.close()
    if not rows:
        raise ValueError(f"{path}: no classifiable command periods")
    t = Transitions.allocate(len(rows), rows[0][0].shape, len(rows[0][1]))
    for i, row in enumerate(rows):
        (t.image[i], t.scalars[i], t.action[i], t.reward[i], t.next_image[i],
         t.next_scalars[i], t.terminated[i], t.truncated[i], t.episode_id[i]) = row
    return t


def _observe(ss: ScenarioSim, cfg: EnvConfig, nav: Any) -> tuple[dict[str, np.ndarray], float]:
    """The environment's observation of now (its builder, its inputs: the telemetry of the
    learner's navigation state ``nav``, float32 as sent, the ground-truth box or the detector's)
    and the true distance to the target."""
    f32 = np.float32
    n, e, d, vn, ve, vd = (float(f32(x)) for x in nav.read_position_velocity()[:6])
    yaw = float(f32(wrap_pi(nav.read_euler()[2])))
    assert ss.target is not None
    target = ss.target.airframe.read_position_velocity()[:3]
    use_detector = cfg.detection and cfg.detection_source == "detector"
    frame = ss.render(rgb=use_detector)
    if use_detector:
        from detection.model import shared_detector

        assert frame.rgb is not None
        box = shared_detector(cfg.detector or None).best_box(frame.rgb)
    else:
        box = ss.target_box(frame)  # the environments' rule: hidden targets have no box
    near = depth_to_nearness(frame.depth_m, cfg.depth_range_m)
    pos = (n, e, d)
    obs = counter3d_observation(cfg, Percept(near, box, pos, (vn, ve, vd), yaw, target,
                                             ss.world.geofence.distances(*pos)))
    truth = ss.learner.airframe.read_position_velocity()[:3]
    return obs, math.dist(truth, target)


def _classify(window: list[tuple[int, Any]], yaw0: float, z_hover: float = 500.0,
              stick_before: Any = None, start_us: int = 0, end_us: int = 0) -> int | None:
    """The period's action: the most frequent classification of its setpoints (yaw relative
    to the heading at the period's start), else of its sticks' time-weighted mean (see
    ``stick_means``)."""
    sps = [m for _, m in window if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]
    if sps:
        votes = [a for a in (classify_setpoint(m, yaw0) for m in sps) if a is not None]
        return max(set(votes), key=votes.count) if votes else None
    sticks = [(t, m) for t, m in window if m.get_type() == "MANUAL_CONTROL"]
    means = stick_means(sticks, stick_before, start_us, end_us)
    return None if means is None else classify_sticks(*means, z_hover)


def stick_means(sticks: list[tuple[int, Any]], before: Any, start_us: int, end_us: int
                ) -> tuple[float, float, float] | None:
    """Mean x, z, r of the MANUAL_CONTROL in effect over [start_us, end_us): ``before`` (the
    one handled last before the period) until the first of ``sticks`` (handled at their
    times, in order), each of them until the next; a burst handled at one time counts only
    its last. None when no stick was in effect."""
    points = ([(start_us, before)] if before is not None else []) + sticks
    if not points:
        return None
    sx = sz = sr = total = 0.0
    for (t, m), nxt in zip(points, [*points[1:], (end_us, None)], strict=True):
        w = float(max(nxt[0], start_us) - max(t, start_us))
        sx, sz, sr, total = sx + w * m.x, sz + w * m.z, sr + w * m.r, total + w
    if total <= 0.0:  # everything at the period's last instant
        m = points[-1][1]
        return float(m.x), float(m.z), float(m.r)
    return sx / total, sz / total, sr / total
