"""The three thesis environments: Counter3D (Chapter VI / VII-3D), Counter2D (Chapter V /
VII-2D) and Navigation (Chapter IV). Each docstring is the environment's specification.

Common to all: one step = ``agent_period_s`` (1 s) of simulated flight for every drone, the
action flown by the learner's autopilot from a MAVLink setpoint (never a teleport); a crash or
geofence violation is ``terminated``, the time limit is ``truncated``. Autoreset: gymnasium's
default NextStep mode for vector envs. ``info`` carries ``outcome`` (caught, goal, crash,
geofence, timeout or None), ``crash_category``, ``sim_time``, ``position`` (learner, NED),
``target_position``, ``distance_m``, ``step``, ``step_period_s``, ``detected`` (a box was
found this step) and ``detection_source``: ``ground_truth_projection`` (the target's projected
box when some of it is visible) or ``detector`` (the trained drone detector on the RGB frame,
``detection_source = "detector"``).

Observations are built by ``sim_bridge.envs.observations`` (one builder per kind, shared with
the UDP agent and the tlog demonstrations); every image has a channel axis, (1, H, W) uint8.
``reset(options={"episode_seed": k})`` starts the episode the bridge runs with ``--seed k``.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np
from gymnasium import spaces

from autopilot_emulator.messages import (
    FRAME_LOCAL_NED,
    IGNORE_AX,
    IGNORE_AY,
    IGNORE_AZ,
    IGNORE_PX,
    IGNORE_PY,
    IGNORE_YAW_RATE,
    PositionTarget,
)
from sim_bridge.envs import observations as obs
from sim_bridge.envs import rewards
from sim_bridge.envs.core import EnvConfig, MavlinkPilotEnv, StepOutcome
from sim_bridge.frames import heading_to_ned, wrap_pi
from sim_bridge.scenario import Scenario
from sim_bridge.sensors import sensor_profile

SCALAR_LIMIT = obs.SCALAR_LIMIT
"""Bound of the scalar observations (m, m/s, rad); values are clipped into it."""


def _scenario(scenario: str | Scenario) -> Scenario:
    if isinstance(scenario, Scenario):
        return scenario
    from scenarios.presets import resolve  # presets are data shipped with the package

    return resolve(scenario)


class _ThesisEnv(MavlinkPilotEnv):
    n_actions = 0
    n_scalars = 0
    default_scenario = ""
    kind = ""

    def __init__(self, scenario: str | Scenario | None = None, render_mode: str | None = None,
                 sensors: str | None = None, **overrides: Any) -> None:
        """``sensors``: fly the learner on this profile instead of the scenario's own."""
        sc = _scenario(scenario or self.default_scenario)
        if sensors is not None:
            sc = dataclasses.replace(sc, sensors=sensor_profile(sensors))
        cfg = EnvConfig.from_scenario(sc, overrides)
        if cfg.kind != self.kind:
            raise ValueError(f"scenario {sc.name!r} is a {cfg.kind} scenario, not {self.kind}")
        super().__init__(sc, cfg, render_mode)
        self.action_space = spaces.Discrete(self.n_actions)
        self.observation_space = spaces.Dict({
            "image": spaces.Box(0, 255, (1, *self.image_shape()), np.uint8),
            "scalars": spaces.Box(-SCALAR_LIMIT, SCALAR_LIMIT, (self.n_scalars,), np.float32),
        })
        self._dist = 0.0
        self._detected = False
        self._detector: Any = None
        if cfg.detection_source == "detector":
            # The detector is a torch network: loaded only when asked for.
            from detection.model import shared_detector

            self._detector = shared_detector(cfg.detector or None)
            trained_hw = self._detector.info.get("image_hw")
            cam = sc.camera
            if trained_hw and tuple(trained_hw) != (cam.height, cam.width):
                raise ValueError(f"the detector was trained on {trained_hw[1]}x{trained_hw[0]} "
                                 f"images, the camera of {sc.name!r} is {cam.width}x"
                                 f"{cam.height}: train one on this camera's images "
                                 "(counterdrone detector dataset/train)")

    def image_shape(self) -> tuple[int, int]:
        """(H, W) of the observation image (the space's is (1, H, W): one channel)."""
        raise NotImplementedError

    # -- gymnasium API --------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        super().reset(seed=seed)
        episode_seed = int(self.np_random.integers(0, 2**31 - 1))
        if options and "episode_seed" in options:
            # The bridge's episode of that seed (``counterdrone bridge --seed``), exactly.
            episode_seed = int(options["episode_seed"])
        self._start(episode_seed)
        self._on_start()
        self._dist = self._goal_distance()
        observation = self._observe()
        return observation, self._info(StepOutcome())

    def step(self, action: Any) -> tuple[dict[str, np.ndarray], float, bool, bool,
                                         dict[str, Any]]:
        if self.ss is None:
            raise RuntimeError("step() before reset()")
        if not self.action_space.contains(action):
            raise ValueError(f"action {action!r} outside {self.action_space}")
        a = int(action)
        sp = self._setpoint(a)
        out = self._fly(sp, self.config.agent_period_s, check_events=True)
        self._read_telemetry()
        self.steps += 1
        dist = self._goal_distance()
        if out.outcome is None and self._reached():
            out.outcome = "goal"
        observation = self._observe()
        reward = self._reward(out, dist)
        self._dist = dist
        terminated = out.outcome is not None
        truncated = not terminated and self.steps >= self.config.max_steps
        if truncated:
            out.outcome = "timeout"
        return observation, float(reward), terminated, truncated, self._info(out)

    # -- pieces ---------------------------------------------------------------------------
    def _on_start(self) -> None:
        """Hook after an episode's flight started, before its first observation."""

    def _goal_distance(self) -> float:
        return math.dist(self.learner_truth(), self.target_position())

    def observed_target(self) -> tuple[float, float, float]:
        """The target position as the agent is told it (with ``target_noise_m``)."""
        t = self.target_position()
        sigma = self.config.target_noise_m
        if sigma <= 0.0:
            return t
        n = self.np_random.normal(0.0, sigma, 3)
        return (t[0] + float(n[0]), t[1] + float(n[1]), t[2] + float(n[2]))

    def _reached(self) -> bool:
        return False

    def _info(self, out: StepOutcome) -> dict[str, Any]:
        assert self.ss is not None
        return {
            "outcome": out.outcome,
            "crash_category": out.category,
            "innocent_collision": out.innocent,
            "sim_time": self.ss.time_s,
            "step": self.steps,
            "step_period_s": self.config.agent_period_s,
            "position": self.learner_truth(),
            "target_position": self.target_position(),
            "distance_m": self._goal_distance(),
            "detected": self._detected,
            "detection_source": ("detector" if self._detector is not None
                                 else "ground_truth_projection"),
        }

    def _depth(self, crop: tuple[int, int] | None = None) -> np.ndarray:
        """Nearness image of the camera: the full frame, or only its central ``crop``
        (height, width), rendered alone (the same pixels as cropping the full frame)."""
        ss = self.ss
        assert ss is not None
        window = None
        if crop is not None:
            cam = ss.camera.config
            height, width = crop
            if height > cam.height or width > cam.width:
                raise ValueError(f"crop {height}x{width} larger than image "
                                 f"{cam.height}x{cam.width}")
            window = ((cam.height - height) // 2, (cam.width - width) // 2, height, width)
        if self._detector is not None:
            # The detector needs the whole RGB frame; the crop is then cut from it (the same
            # pixels as rendering the crop alone).
            self._frame = frame = ss.render(rgb=True)
            self._frame_window = None
            near = obs.depth_to_nearness(frame.depth_m, self.config.depth_range_m)
            return near if crop is None else obs.center_crop(near, *crop)
        self._frame = frame = ss.render(rgb=False, window=window)
        self._frame_window = window
        return obs.depth_to_nearness(frame.depth_m, self.config.depth_range_m)

    def _detect_box(self) -> tuple[int, int, int, int] | None:
        """The target's box in the camera image: the detector's best box in the RGB frame
        just rendered, or (ground truth) the target's projected box when some of the target
        is visible in that frame (not hidden behind a house)."""
        ss = self.ss
        assert ss is not None
        if self._detector is not None:
            assert self._frame is not None and self._frame.rgb is not None
            box = self._detector.best_box(self._frame.rgb)
            self._detected = box is not None
            return box  # type: ignore[no-any-return]
        box = ss.target_box(self._frame, self._frame_window)
        self._detected = box is not None
        return box

    def _percept(self, nearness: np.ndarray, box: obs.Box | None,
                 target: tuple[float, float, float] | None = None) -> obs.Percept:
        """The observation builders' input: this image and box, the learner's telemetry and
        the target as observed (or ``target``)."""
        st = self.state
        return obs.Percept(nearness, box, st.pos, st.vel, st.yaw,
                           self.observed_target() if target is None else target,
                           self._wall_distances())

    def _wall_distances(self) -> tuple[float, ...]:
        return self.world.geofence.distances(*self.state.pos)

    def _setpoint(self, action: int) -> PositionTarget:
        raise NotImplementedError

    def _observe(self) -> dict[str, np.ndarray]:
        raise NotImplementedError

    def _reward(self, out: StepOutcome, dist: float) -> float:
        raise NotImplementedError


def _hold_alt_velocity(vn: float, ve: float, down: float, yaw: float) -> PositionTarget:
    """LOCAL_NED velocity north/east at a fixed altitude (position z) and yaw."""
    mask = IGNORE_PX | IGNORE_PY | IGNORE_AX | IGNORE_AY | IGNORE_AZ | IGNORE_YAW_RATE | 0x20
    return PositionTarget(FRAME_LOCAL_NED, mask, 0.0, 0.0, down, vn, ve, 0.0, yaw=yaw)


def counter3d_setpoint(cfg: EnvConfig, action: int, yaw: float, dash: bool = False
                       ) -> PositionTarget:
    """The Counter3D action table as a setpoint (shared by the env and the UDP agent)."""
    if action == 0:
        speed = cfg.forward_speed_m_s * (cfg.attack_speed_factor if dash else 1.0)
        return PositionTarget.velocity_body(speed, 0.0, 0.0, yaw_rate=0.0)
    if action == 1:
        return PositionTarget.velocity_ned(0.0, 0.0, 0.0,
                                           yaw=wrap_pi(yaw - math.radians(cfg.yaw_left_deg)))
    if action == 2:
        return PositionTarget.velocity_ned(0.0, 0.0, 0.0,
                                           yaw=wrap_pi(yaw + math.radians(cfg.yaw_right_deg)))
    if action in (3, 4):
        vz = cfg.climb_speed_m_s if action == 3 else -cfg.climb_speed_m_s
        return PositionTarget.velocity_ned(0.0, 0.0, vz, yaw=yaw)
    raise ValueError(f"Counter3D action {action!r} not in 0..4")


class Counter3DEnv(_ThesisEnv):
    """Counter a drone in 3D (thesis Chapter VI; Chapter VII DRL-3D).

    Actions (Discrete 5), each flown for one agent period through the autopilot:

    | # | action | setpoint |
    |---|---|---|
    | 0 | forward | BODY_NED velocity ``forward_speed_m_s`` (2 m/s), yaw rate 0 |
    | 1 | yaw left | hover, yaw setpoint heading - ``yaw_left_deg`` (30 deg) |
    | 2 | yaw right | hover, yaw setpoint heading + ``yaw_right_deg`` (25 deg) |
    | 3 | down | LOCAL_NED velocity +z ``climb_speed_m_s`` (0.25 m/s) |
    | 4 | up | LOCAL_NED velocity -z 0.25 m/s |

    Observation ``Dict``:
    - ``image``: uint8 (1, H, W) nearness of the front depth camera (255 near, 0 at
      ``depth_range_m`` or sky); 256 x 144 without detection, 84 x 84 with ``detection``
      (then a box is painted white: with ``detection_source`` ``ground_truth`` the target's
      projected box when some of it is visible, with ``detector`` the detector's best box on
      the 256 x 144 RGB frame, whichever drone it is, a false alarm included). ``detected``
      (info, the ``detection_reward``, the attack dash) means such a box was painted.
      A white grid when within
      ``grid_threshold_m`` (1 m) of a wall, white bands on top / at the bottom near the
      ceiling / the ground.
    - ``scalars``: float32 [dx, dy, dz, dt]: target minus learner position (NED, m), and the
      Euclidean distance (m); clipped to +-1000.

    Reward: +100 on catch; otherwise -k - delta_distance with k = 1, 2, 3, 4 for steps
    0-49, 50-99, 100-149, 150+ (delta > 0 when moving away). No crash penalty; minimum return
    about -420 over the 180-step limit. Chapter VII adds ``detection_reward``.

    Start: learner hovering at the scenario start (random heading / teleport when set), in
    OFFBOARD; target hovering (or random-walking) ``target_x_range`` ahead.
    Termination: catch (centre distance <= catch radius), collision (any category, ground
    included), geofence. Truncation: ``max_steps`` (180).
    """

    n_actions = 5
    n_scalars = 4
    default_scenario = "thesis/ch6-model1"
    kind = "counter3d"

    def image_shape(self) -> tuple[int, int]:
        return (self.config.image_height, self.config.image_width)

    def _setpoint(self, action: int) -> PositionTarget:
        cfg = self.config
        dash = cfg.attack_mode and self._detected and self._dist < cfg.attack_distance_m
        return counter3d_setpoint(cfg, action, self.state.yaw, dash)

    def _observe(self) -> dict[str, np.ndarray]:
        return obs.counter3d_observation(self.config,
                                         self._percept(self._depth(), self._detect_box()))

    def _reward(self, out: StepOutcome, dist: float) -> float:
        r = rewards.reward_ch6(self.steps - 1, self._dist, dist, out.outcome == "caught")
        if self._detected and out.outcome != "caught":
            r += self.config.detection_reward
        return r


class Counter2DEnv(_ThesisEnv):
    """Counter a drone in 2D at fixed altitude (thesis Chapter V; Chapter VII DRL-2D).

    Actions (Discrete 3), flown at the start altitude (position z held):

    | # | action | setpoint |
    |---|---|---|
    | 0 | forward | LOCAL_NED velocity ``forward_speed_m_s`` (4 m/s) along the heading |
    | 1 | yaw left | hover, yaw - ``yaw_left_deg`` (30 deg per 1 s step = 30 deg/s) |
    | 2 | yaw right | hover, yaw + ``yaw_right_deg`` (30 deg; Chapter VII: 25) |

    Observation ``Dict``:
    - ``image``: uint8 (1, 30, 100): bottom 20 rows the central 20 x 100 crop of the 256 x 144
      nearness image; top 10 rows white but for a 3 x 10 black bar whose column is linear in
      the track angle (column 0 at -180 deg, 48-49 at 0, 97 at +180). Within
      ``grid_threshold_m`` (4 m) of a wall a white grid, thicker when closer. With
      ``detection`` the box of ``detection_source`` (as Counter3D's) is painted on the depth
      part before it is cropped (dart circles in Ch VII).
    - ``scalars``: float32 [vx, vy, dx, dy, dt, psi, zeta, dg_xmin, dg_xmax, dg_ymin,
      dg_ymax]: learner velocity (m/s), target offset and distance (m), track angle psi
      (bearing to target minus heading, rad, [-pi, pi]), elevation angle zeta (rad), distances
      to the four geofence walls (m).

    Reward: +100 catch; -100 collision or geofence; otherwise -1 + (reduction of distance) +
    track bonus ``1 - |psi| / pi`` (+ ``detection_reward`` when detected, Chapter VII).
    Start: learner hovering at the scenario start with random heading when set; target and
    random drone random-walking in their regions (<= 1 m per step).
    Termination: catch, collision, geofence. Truncation: ``max_steps``.
    """

    n_actions = 3
    n_scalars = 11
    default_scenario = "thesis/ch5-baseline"
    kind = "counter2d"

    def image_shape(self) -> tuple[int, int]:
        return (self.config.crop_height + 10, self.config.crop_width)

    def _setpoint(self, action: int) -> PositionTarget:
        cfg = self.config
        yaw = self.state.yaw
        alt_down = -self.scenario.learner.start[2]
        if action == 0:
            speed = cfg.forward_speed_m_s
            if cfg.attack_mode and self._detected and self._dist < cfg.attack_distance_m:
                speed *= cfg.attack_speed_factor
            vn, ve = heading_to_ned(speed, 0.0, yaw)
            return _hold_alt_velocity(vn, ve, alt_down, yaw)
        delta = -cfg.yaw_left_deg if action == 1 else cfg.yaw_right_deg
        return _hold_alt_velocity(0.0, 0.0, alt_down, wrap_pi(yaw + math.radians(delta)))

    def _observe(self) -> dict[str, np.ndarray]:
        cfg = self.config
        if cfg.detection:
            near = self._depth()
        else:
            # Only the crop is rendered; the detection flag still comes from the full view.
            near = self._depth((cfg.crop_height, cfg.crop_width))
        return obs.counter2d_observation(cfg, self._percept(near, self._detect_box()))

    def _reward(self, out: StepOutcome, dist: float) -> float:
        psi, _ = self.track_angles(self.target_position())
        return rewards.reward_ch5(self._dist, dist, psi, out.outcome, self._detected,
                                  self.config.detection_reward)


def nav_velocity_step(cfg: EnvConfig, cmd: list[float], action: int) -> None:
    """Navigation action ``action`` on the commanded velocity ``cmd`` [vx, vy] (in place):
    +-``nav_dv_m_s`` on one axis, each limited to +-``nav_max_speed_m_s``; 4 keeps it."""
    axis, sign = {0: (0, 1.0), 1: (0, -1.0), 2: (1, 1.0), 3: (1, -1.0)}.get(action, (0, 0.0))
    lim = cfg.nav_max_speed_m_s
    cmd[axis] = min(max(cmd[axis] + sign * cfg.nav_dv_m_s, -lim), lim)


class NavigationEnv(_ThesisEnv):
    """Navigation and obstacle avoidance to a goal (thesis Chapter IV).

    Actions (Discrete 5) change the commanded velocity (LOCAL_NED, fixed altitude and
    heading), flown for one agent period:

    | # | action |
    |---|---|
    | 0 | vx + ``nav_dv_m_s`` (0.5 m/s) |
    | 1 | vx - 0.5 m/s |
    | 2 | vy + 0.5 m/s |
    | 3 | vy - 0.5 m/s |
    | 4 | keep the current velocity |

    (each component limited to +-``nav_max_speed_m_s``).

    Observation ``Dict``:
    - ``image``: uint8 (1, 20, 100), the central crop of the 256 x 144 nearness image.
    - ``scalars``: float32 [vx, vy, dx, dy, dt, dg_xmin, dg_xmax, dg_ymin, dg_ymax, yaw_rel]:
      commanded velocity (m/s), goal offset and distance (m), geofence distances (m), heading
      relative to the scenario's start heading (rad; thesis: "yaw angle relative to the
      initial orientation", facing +x): the episode's random heading with ``random_heading``,
      else 0 (the heading is held).

    Reward: +100 goal (within ``goal_radius_m``); -100 collision or geofence; -10 for an
    innocent collision (a random drone hits the learner from outside its camera view);
    otherwise -1 + reduction of the distance to the goal.
    Start: learner hovering at the scenario start facing +x (random heading when set);
    random drones walking along the road (in the presets: one neighbourhood for 0, 1 and 2
    drones, the goal clear of obstacles).
    Termination: goal, any collision, geofence. Truncation: ``max_steps``.
    """

    n_actions = 5
    n_scalars = 10
    default_scenario = "thesis/ch4-nav-1drones"
    kind = "navigation"

    def image_shape(self) -> tuple[int, int]:
        return (self.config.crop_height, self.config.crop_width)

    def _on_start(self) -> None:
        self._cmd_vel = [0.0, 0.0]
        self._yaw0 = self.state.yaw

    def target_position(self) -> tuple[float, float, float]:
        g = self.config.goal
        return (g[0], g[1], -self.scenario.learner.start[2])

    def _reached(self) -> bool:
        p = self.learner_truth()
        g = self.config.goal
        return math.hypot(p[0] - g[0], p[1] - g[1]) <= self.config.goal_radius_m

    def _goal_distance(self) -> float:
        p = self.learner_truth()
        g = self.config.goal
        return math.hypot(p[0] - g[0], p[1] - g[1])

    def _setpoint(self, action: int) -> PositionTarget:
        cfg = self.config
        nav_velocity_step(cfg, self._cmd_vel, action)
        return _hold_alt_velocity(self._cmd_vel[0], self._cmd_vel[1],
                                  -self.scenario.learner.start[2], self._yaw0)

    def _observe(self) -> dict[str, np.ndarray]:
        cfg = self.config
        crop = self._depth((cfg.crop_height, cfg.crop_width))
        return obs.navigation_observation(cfg, self._percept(crop, None,
                                                             self.target_position()),
                                          (self._cmd_vel[0], self._cmd_vel[1]),
                                          math.radians(self.scenario.learner.yaw_deg))

    def _reward(self, out: StepOutcome, dist: float) -> float:
        return rewards.reward_ch4(self._dist, dist, out.outcome, out.innocent)

    def _info(self, out: StepOutcome) -> dict[str, Any]:
        info = super()._info(out)
        info["goal"] = self.config.goal
        return info


__all__ = ["Counter2DEnv", "Counter3DEnv", "NavigationEnv", "counter3d_setpoint",
           "nav_velocity_step"]
