"""Scripted pilots: the direct method (thesis Algorithm VII.1) and proportional navigation.

A pilot maps what a companion computer knows (own position/velocity/heading from telemetry,
the target's position "by external means") to an offboard setpoint; the runner sends it over
MAVLink at the pilot's decision rate. No obstacle avoidance in either (as in the thesis); the
discrete expert (a DQfD demonstrator) goes round other drones.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from autopilot_emulator.messages import PositionTarget

Vec3 = tuple[float, float, float]


@dataclass
class DirectPursuit:
    """Algorithm VII.1: fly straight at the target's position at a set speed, yaw at it."""

    speed_m_s: float = 3.0
    """Pursuit speed (thesis: a set speed; ours 3 m/s)."""
    name: str = "direct"

    def reset(self) -> None:
        pass

    def __call__(self, pos: Vec3, vel: Vec3, yaw: float, target: Vec3, dt: float
                 ) -> PositionTarget:
        d = (target[0] - pos[0], target[1] - pos[1], target[2] - pos[2])
        n = math.sqrt(d[0] ** 2 + d[1] ** 2 + d[2] ** 2)
        if n < 1e-6:
            return PositionTarget.velocity_ned(0.0, 0.0, 0.0, yaw=yaw)
        k = self.speed_m_s / n
        heading = math.atan2(d[1], d[0]) if math.hypot(d[0], d[1]) > 0.3 else yaw
        return PositionTarget.velocity_ned(d[0] * k, d[1] * k, d[2] * k, yaw=heading)


@dataclass
class ProportionalNavigation:
    """True proportional navigation: lateral acceleration N * Vc * (LOS rate x LOS), added
    to a velocity that starts along the line of sight; speed held at ``speed_m_s``."""

    speed_m_s: float = 3.0
    """Cruise speed, m/s."""
    gain: float = 3.0
    """Navigation constant N."""
    name: str = "pronav"

    def __post_init__(self) -> None:
        self._prev_target: Vec3 | None = None
        self._cmd: list[float] | None = None

    def reset(self) -> None:
        self._prev_target = None
        self._cmd = None

    def __call__(self, pos: Vec3, vel: Vec3, yaw: float, target: Vec3, dt: float
                 ) -> PositionTarget:
        r = [target[i] - pos[i] for i in range(3)]
        rn = math.sqrt(sum(x * x for x in r))
        if rn < 1e-6:
            return PositionTarget.velocity_ned(0.0, 0.0, 0.0, yaw=yaw)
        los = [x / rn for x in r]
        tvel = [0.0, 0.0, 0.0]
        if self._prev_target is not None and dt > 0:
            tvel = [(target[i] - self._prev_target[i]) / dt for i in range(3)]
        self._prev_target = target
        if self._cmd is None:
            self._cmd = [los[i] * self.speed_m_s for i in range(3)]
        cmd = self._cmd
        rel = [tvel[i] - cmd[i] for i in range(3)]  # target velocity relative to us
        # LOS rate vector: omega = (r x v_rel) / |r|^2; closing speed Vc = -r_hat . v_rel.
        om = [(r[1] * rel[2] - r[2] * rel[1]) / rn ** 2, (r[2] * rel[0] - r[0] * rel[2]) / rn ** 2,
              (r[0] * rel[1] - r[1] * rel[0]) / rn ** 2]
        vc = -sum(los[i] * rel[i] for i in range(3))
        acc = [self.gain * vc * (om[1] * los[2] - om[2] * los[1]),
               self.gain * vc * (om[2] * los[0] - om[0] * los[2]),
               self.gain * vc * (om[0] * los[1] - om[1] * los[0])]
        cmd = [cmd[i] + acc[i] * dt for i in range(3)]
        s = math.sqrt(sum(x * x for x in cmd))
        if s > 1e-6:
            cmd = [x / s * self.speed_m_s for x in cmd]
        self._cmd = cmd
        heading = math.atan2(cmd[1], cmd[0]) if math.hypot(cmd[0], cmd[1]) > 0.3 else yaw
        return PositionTarget.velocity_ned(cmd[0], cmd[1], cmd[2], yaw=heading)


PILOTS = {"direct": DirectPursuit, "pronav": ProportionalNavigation}


class DiscretePursuitExpert:
    """The direct method expressed in an environment's discrete actions, with a detour round
    other drones: a demonstrator for DQfD. Counter3D: turn towards the goal when its bearing
    is off by more than ``yaw_tolerance_deg``, climb/descend when it is more than
    ``alt_tolerance_m`` above/below, else forward. Counter2D: turn until the track angle is
    within tolerance, else forward. The goal is the target, or, while another drone stands
    within ``clearance_m`` of the line ahead to the target, a waypoint ``clearance_m`` beside
    that drone on the side the learner is already on (thesis Figure VII-10: the DRL agent
    goes round the obstacle drone the direct method flies into; ``clearance_m`` 0 turns the
    detour off). The bearing comes from the env's telemetry-based learner state (a compass);
    the other drones' positions from the simulation (what a demonstrator may know)."""

    def __init__(self, env: object, yaw_tolerance_deg: float = 15.0,
                 alt_tolerance_m: float = 0.3, clearance_m: float = 1.6) -> None:
        self.env = getattr(env, "unwrapped", env)
        self.yaw_tol = math.radians(yaw_tolerance_deg)
        self.alt_tol = alt_tolerance_m
        self.clearance = clearance_m

    def goal(self) -> tuple[float, float, float]:
        """Where the expert flies now: the target, or the detour waypoint."""
        env = self.env
        target = env.target_position()  # type: ignore[attr-defined]
        if self.clearance <= 0.0:
            return target
        ss = env.ss  # type: ignore[attr-defined]
        pos = env.state.pos  # type: ignore[attr-defined]
        others = [v.airframe.read_position_velocity()[:3] for v in ss.sim.vehicles
                  if v is not ss.learner and v is not ss.target]
        return detour_waypoint(pos, target, others, self.clearance)

    def __call__(self, obs: Mapping[str, Any]) -> int:
        env = self.env
        kind = env.config.kind  # type: ignore[attr-defined]
        state = env.state  # type: ignore[attr-defined]
        goal = self.goal()
        dn, de, dd = (goal[i] - state.pos[i] for i in range(3))
        psi = math.atan2(de, dn) - state.yaw
        psi = (psi + math.pi) % (2 * math.pi) - math.pi
        if kind == "counter3d":
            if abs(psi) > self.yaw_tol and math.hypot(dn, de) > 1.0:
                return 1 if psi < 0 else 2
            if dd < -self.alt_tol:
                return 4  # goal above: up
            if dd > self.alt_tol:
                return 3
            return 0
        if kind == "counter2d":
            if abs(psi) > self.yaw_tol:
                return 1 if psi < 0 else 2
            return 0
        raise ValueError(f"no discrete expert for env kind {kind!r}")


def detour_waypoint(pos: Vec3 | Any, target: Vec3 | Any, others: list[Any],
                    clearance_m: float) -> tuple[float, float, float]:
    """The target, or the point ``clearance_m`` beside the nearest drone of ``others`` that
    stands ahead within ``clearance_m`` of the horizontal line from ``pos`` to ``target``
    (NED metres), on the learner's side of it; at that drone's altitude, so the detour is a
    side-step, not a climb (0.25 m per step). Once that drone is behind, the target again."""
    tn, te = target[0] - pos[0], target[1] - pos[1]
    length = math.hypot(tn, te)
    if length < 1e-6:
        return (float(target[0]), float(target[1]), float(target[2]))
    un, ue = tn / length, te / length
    best: tuple[float, tuple[float, float, float]] | None = None
    for o in others:
        on, oe = o[0] - pos[0], o[1] - pos[1]
        along = on * un + oe * ue
        side = -on * ue + oe * un  # > 0: the drone is right of the line
        if not 0.0 < along < length or abs(side) >= clearance_m:
            continue
        if abs(o[2] - target[2]) > 1.5 and abs(o[2] - pos[2]) > 1.5:
            continue  # well above or below both: no obstacle on the way
        # Pass on the side the learner already is (left of the drone when it is right).
        s = -1.0 if side >= 0.0 else 1.0
        wp = (o[0] - s * ue * clearance_m * 1.25, o[1] + s * un * clearance_m * 1.25,
              float(o[2]))
        if best is None or along < best[0]:
            best = (along, (float(wp[0]), float(wp[1]), wp[2]))
    if best is None:
        return (float(target[0]), float(target[1]), float(target[2]))
    return best[1]


class NavigationGuardExpert:
    """A navigation demonstrator for DQfD (Chapter IV): a base policy's action (e.g. the
    shipped navigation agent's greedy one) unless it closes within ``clearance_m`` of a random
    drone in the next ``horizon_s``; then, of the actions that keep ``wall_clearance_m`` from
    houses, trees, poles and cars over ``wall_horizon_s``, the one that keeps the most distance
    from the drones (the base action when none does).

    Each of the five actions is judged as if repeated every second (the velocity ramps by
    ``nav_dv_m_s`` a second to the limit, as the env commands it; action 4 holds it), the
    random drones as if they kept their present velocity; sampled every 0.25 s, drone distances
    in the horizontal plane. The drones' positions and velocities come from the simulation and
    the obstacles from the world (what a demonstrator may know); the learner's state from its
    telemetry."""

    DT = 0.25

    def __init__(self, env: object, base: Any, horizon_s: float = 2.0,
                 clearance_m: float = 1.2, wall_horizon_s: float = 2.0,
                 wall_clearance_m: float = 0.7) -> None:
        """Defaults as measured on the Chapter IV presets (4 s / 2.5 m steered into houses)."""
        self.env = getattr(env, "unwrapped", env)
        if self.env.config.kind != "navigation":  # type: ignore[attr-defined]
            raise ValueError("NavigationGuardExpert flies the navigation env only")
        self.base = base
        self.horizon = horizon_s
        self.clearance = clearance_m
        self.wall_horizon = wall_horizon_s
        self.wall_clearance = wall_clearance_m

    def path(self, action: int) -> list[tuple[float, float]]:
        """The learner's horizontal positions every DT over the horizon, ``action`` repeated."""
        from sim_bridge.envs.thesis import nav_velocity_step

        env = self.env
        cfg = env.config  # type: ignore[attr-defined]
        cmd = list(env._cmd_vel)  # type: ignore[attr-defined]
        px, py = float(env.state.pos[0]), float(env.state.pos[1])  # type: ignore[attr-defined]
        out = []
        per_period = int(round(cfg.agent_period_s / self.DT))
        for k in range(int(round(self.horizon / self.DT))):
            if k % per_period == 0:  # a new agent period: the action again
                nav_velocity_step(cfg, cmd, action)
            px += cmd[0] * self.DT
            py += cmd[1] * self.DT
            out.append((px, py))
        return out

    def drones(self) -> list[tuple[float, ...]]:
        """Every other drone's NED position and velocity now."""
        ss = self.env.ss  # type: ignore[attr-defined]
        return [v.airframe.read_position_velocity() for v in ss.sim.vehicles
                if v is not ss.learner]

    def drone_distance(self, path: list[tuple[float, float]],
                       drones: list[tuple[float, ...]]) -> float:
        best = math.inf
        for k, (px, py) in enumerate(path, start=1):
            t = k * self.DT
            for d in drones:
                best = min(best, math.hypot(d[0] + d[3] * t - px, d[1] + d[4] * t - py))
        return best

    def wall_distance(self, path: list[tuple[float, float]]) -> float:
        import numpy as np

        n = int(round(self.wall_horizon / self.DT))
        down = float(self.env.state.pos[2])  # type: ignore[attr-defined]
        pts = np.array([(x, y, down) for x, y in path[:n]])
        dist, _ = self.env.world.nearest_obstacle(pts)  # type: ignore[attr-defined]
        return float(dist.min()) if len(dist) else math.inf

    def __call__(self, obs: Mapping[str, Any]) -> int:
        action = int(self.base(obs))
        drones = self.drones()
        base_path = self.path(action)
        if self.drone_distance(base_path, drones) >= self.clearance:
            return action
        paths = {a: base_path if a == action else self.path(a) for a in range(5)}
        safe = [a for a in range(5) if self.wall_distance(paths[a]) >= self.wall_clearance]
        if not safe:
            return action
        return max(safe, key=lambda a: (self.drone_distance(paths[a], drones), a == action))
