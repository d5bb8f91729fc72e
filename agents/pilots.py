"""Scripted pilots: the direct method (thesis Algorithm VII.1) and proportional navigation.

A pilot maps what a companion computer knows (own position/velocity/heading from telemetry,
the target's position "by external means") to an offboard setpoint; the runner sends it over
MAVLink at the pilot's decision rate. No obstacle avoidance in either (as in the thesis).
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
    """The direct method expressed in an environment's discrete actions: a demonstrator for
    DQfD. Counter3D: turn towards the target when its bearing is off by more than
    ``yaw_tolerance_deg``, climb/descend when it is more than ``alt_tolerance_m`` above/below,
    else forward. Counter2D: turn until the track angle is within tolerance, else forward.
    It reads the bearing from the env's telemetry-based learner state (a compass)."""

    def __init__(self, env: object, yaw_tolerance_deg: float = 15.0,
                 alt_tolerance_m: float = 0.3) -> None:
        self.env = getattr(env, "unwrapped", env)
        self.yaw_tol = math.radians(yaw_tolerance_deg)
        self.alt_tol = alt_tolerance_m

    def __call__(self, obs: Mapping[str, Any]) -> int:
        env = self.env
        kind = env.config.kind  # type: ignore[attr-defined]
        state = env.state  # type: ignore[attr-defined]
        target = env.target_position()  # type: ignore[attr-defined]
        dn, de, dd = (target[i] - state.pos[i] for i in range(3))
        psi = math.atan2(de, dn) - state.yaw
        psi = (psi + math.pi) % (2 * math.pi) - math.pi
        if kind == "counter3d":
            if abs(psi) > self.yaw_tol and math.hypot(dn, de) > 1.0:
                return 1 if psi < 0 else 2
            if dd < -self.alt_tol:
                return 4  # target above: up
            if dd > self.alt_tol:
                return 3
            return 0
        if kind == "counter2d":
            if abs(psi) > self.yaw_tol:
                return 1 if psi < 0 else 2
            return 0
        raise ValueError(f"no discrete expert for env kind {kind!r}")
