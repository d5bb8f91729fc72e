"""The machinery every thesis environment shares: a scenario on a lockstep clock, the
learner's autopilot behind a MAVLink endpoint on an in-process link, and the env as that
endpoint's MAVLink client (a companion computer).

An action becomes a SET_POSITION_TARGET_LOCAL_NED, encoded by pymavlink, carried as bytes over
the in-memory link, decoded and validated by the endpoint exactly as over UDP, and streamed at
10 Hz through the agent period (PX4 needs > 2 Hz). The learner's own position and attitude come
back as LOCAL_POSITION_NED and ATTITUDE telemetry; the target's position is known "by external
means" (thesis) and taken from the world. Nothing moves a drone but its motors.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import Any

import gymnasium as gym
import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from autopilot_emulator.commander import VehicleEstimate
from autopilot_emulator.link import STREAM_IDS
from autopilot_emulator.mavlink_client import MavClient
from autopilot_emulator.mavlink_endpoint import Endpoint
from autopilot_emulator.messages import MAIN_OFFBOARD, PositionTarget
from autopilot_emulator.transports import MemoryLink
from sim_bridge.camera import Frame
from sim_bridge.envs.observations import track_angles
from sim_bridge.events import Event
from sim_bridge.frames import quat_from_euler
from sim_bridge.scenario import EpisodeVariation, Scenario, check_placement, episode_variant
from sim_bridge.scenario_sim import ScenarioSim
from sim_bridge.stepping import EVENT_CHECK_STEPS, Cadence, first_due_step, next_multiple

SETPOINT_PERIOD_S = 0.1
"""The env streams its setpoint at 10 Hz (MAVSDK streams at 20 Hz; PX4 needs > 2 Hz)."""
OFFBOARD_PRESTREAM_S = 0.3
"""At an episode's start the hold setpoint streams this long before the switch to OFFBOARD
(PX4 refuses OFFBOARD without a setpoint stream), s."""
OFFBOARD_SETTLE_S = 0.2
"""... and this long after it, before the first observation, s (the UDP agent's start is
the same sequence, so that its flight is the env's)."""
TELEMETRY = ("LOCAL_POSITION_NED", "ATTITUDE")
"""Streams the env asks the autopilot for after each agent period (REQUEST_MESSAGE)."""


DETECTION_SOURCES = ("ground_truth", "detector")


@dataclass(frozen=True)
class EnvConfig(EpisodeVariation):
    """Settings of a thesis environment; defaults are Chapter VI Model-1's. The per-episode
    start variation (random heading, teleport, target range, moving targets, obstacle
    drones) is ``sim_bridge.scenario.EpisodeVariation``'s, inherited."""

    kind: str = "counter3d"
    """counter3d (Ch VI/VII-3D), counter2d (Ch V/VII-2D) or navigation (Ch IV)."""
    agent_period_s: float = 1.0
    """Simulated time per env step, s (thesis: one second)."""
    max_steps: int = 180
    """Time limit in steps (truncation)."""
    image_width: int = 256
    """Observation image width, px."""
    image_height: int = 144
    """Observation image height, px."""
    detection: bool = False
    """Paint the target's box white on the depth image (thesis Chapter VI Models 2-9)."""
    detection_source: str = "ground_truth"
    """Where the box comes from: ``ground_truth`` (the target's projected box, when some of
    it is visible) or ``detector`` (the trained drone detector on the camera's RGB frame, as
    the thesis' models had it; any drone it sees, best score first)."""
    detector: str = ""
    """Detector checkpoint for ``detection_source = "detector"``; empty: the shipped one
    (``detection/pretrained/drone-detector.pt``). It runs with torch's thread setting of the
    process (the trainer's ``torch_threads``)."""
    dart_circles: bool = False
    """Draw dart-board rings in the painted box (Chapter VII DRL-2D)."""
    detection_reward: float = 0.0
    """Reward added while the target is detected (Chapter VII DRL-2D: +1)."""
    attack_mode: bool = False
    """Test-time dash: forward speed x attack_speed_factor when detected and close."""
    attack_distance_m: float = 4.0
    """Distance under which attack mode dashes, m."""
    attack_speed_factor: float = 2.0
    """Forward-speed multiplier of the dash."""
    forward_speed_m_s: float = 2.0
    """Forward action speed, m/s (Ch VI: 2; Ch V: 4)."""
    yaw_left_deg: float = 30.0
    """Yaw-left action per step, deg."""
    yaw_right_deg: float = 25.0
    """Yaw-right action per step, deg (Ch VI and VII: 25; Ch V: 30)."""
    climb_speed_m_s: float = 0.25
    """Up/down action speed, m/s (Ch VI)."""
    nav_dv_m_s: float = 0.5
    """Velocity change per navigation action, m/s (Ch IV)."""
    nav_max_speed_m_s: float = 3.0
    """Navigation velocity limit per axis, m/s (ours)."""
    goal: tuple[float, float] = (60.0, 0.0)
    """Navigation goal (north, east), m (ours)."""
    goal_radius_m: float = 2.0
    """Navigation goal reached within this distance, m (ours)."""
    grid_threshold_m: float = 1.0
    """Geofence grid drawn within this distance of a wall, m (Ch VI: 1, Ch V: 4)."""
    target_noise_m: float = 0.0
    """Std-dev of Gaussian noise on the target position the agent observes, m (the thesis
    assumed it known perfectly; ours, per axis, drawn from the env's seeded generator)."""
    depth_range_m: float = 100.0
    """Depth range mapped onto the 0-255 nearness scale, m."""
    crop_height: int = 20
    """Depth crop height for Ch IV/V images, px."""
    crop_width: int = 100
    """Depth crop width for Ch IV/V images, px."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.kind not in ("counter3d", "counter2d", "navigation"):
            raise ValueError(f"unknown env kind {self.kind!r}")
        if self.detection_source not in DETECTION_SOURCES:
            raise ValueError(f"detection_source {self.detection_source!r} not one of "
                             f"{DETECTION_SOURCES}")
        if self.detection_source == "detector" and (
                self.kind == "navigation" or not (self.detection or self.detection_reward
                                                  or self.attack_mode)):
            raise ValueError("detection_source 'detector': nothing in this environment uses "
                             "a detection (set detection, detection_reward or attack_mode; "
                             "navigation has no target)")
        if self.max_steps < 1 or self.agent_period_s <= 0:
            raise ValueError("max_steps and agent_period_s must be positive")
        if self.image_width < 36 or self.image_height < 36:
            # JNN: conv 4x4/4 then 3x3/2 needs at least 36 px for one output... of size 4.
            if self.kind == "counter3d":
                raise ValueError(f"image {self.image_width}x{self.image_height} too small for "
                                 "the JNN (needs >= 36 x 36)")

    @classmethod
    def from_scenario(cls, scenario: Scenario, overrides: dict[str, Any]) -> EnvConfig:
        known = {f.name for f in fields(cls)}
        table = dict(scenario.extra.get("env", {}))
        table.update(overrides)
        unknown = set(table) - known
        if unknown:
            raise ValueError(f"{scenario.source}: env setting {sorted(unknown)[0]!r} unknown "
                             f"(known: {sorted(known)})")
        for k, v in list(table.items()):
            if isinstance(v, list):
                table[k] = tuple(v)
        return cls(**table)


@dataclass
class StepOutcome:
    outcome: str | None = None
    category: str | None = None
    innocent: bool = False
    events: list[Event] = field(default_factory=list)


class MavlinkPilotEnv(gym.Env):  # type: ignore[type-arg]
    """Base class: owns the scenario instance, the endpoint, the client and the stepping."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 1, "autoreset_mode": "NextStep"}
    quiet_stretches = True
    """Run the physics past the polls and event checks that would do nothing (False: stop at
    every one, as the reference flight of the equivalence test does)."""

    def __init__(self, scenario: Scenario, config: EnvConfig, render_mode: str | None = None
                 ) -> None:
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode {render_mode!r} not supported (rgb_array or None)")
        self.scenario = scenario
        self.config = config
        self.render_mode = render_mode
        self.world = scenario.build_world()
        self.ss: ScenarioSim | None = None
        self._frame: Frame | None = None
        self._frame_window: tuple[int, int, int, int] | None = None
        """The window of the image _frame holds; None: the whole image."""
        self.state = VehicleEstimate()
        """The learner's state as its MAVLink telemetry reports it."""
        self.steps = 0
        self.mavlink_stats = {"sent": 0, "received": 0}

    # -- episode setup --------------------------------------------------------------------
    def _episode_scenario(self, rng: np.random.Generator) -> Scenario:
        """Per-episode start randomisation (heading, teleport, target position)."""
        cfg = self.config
        return episode_variant(self.scenario, self.world, rng, cfg)

    def _start(self, seed: int) -> None:
        rng = np.random.default_rng(seed)
        scenario = self._episode_scenario(rng)
        check_placement(scenario, self.world)
        self.ss = ss = ScenarioSim(scenario, seed=seed, world=self.world)
        self.endpoint = Endpoint(ss.learner.autopilot, ss.learner.airframe,
                                 faults=ss.fault_injector)
        link = MemoryLink()
        self.endpoint.add_link(link.vehicle, profile="onboard")
        self.client = MavClient(link.client, target_system=ss.learner.sysid)
        # A companion computer asks only for what it uses: every default stream off but the
        # heartbeat; position and attitude are requested after each agent period.
        for name in self.endpoint.links[0].interval_us:
            if name != "HEARTBEAT":
                msg_id = STREAM_IDS[name]
                self.client.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, -1)
        self.steps = 0
        self._read_telemetry()
        hold = PositionTarget.position_ned(*self.state.pos, yaw=self.state.yaw)
        self._fly(hold, OFFBOARD_PRESTREAM_S)
        self.client.set_mode_px4(MAIN_OFFBOARD)
        self._fly(hold, OFFBOARD_SETTLE_S)
        acks = [m for m in self.client.recv() if m.get_type() == "COMMAND_ACK"]
        if not ss.learner.autopilot.commander.nav_state.name == "OFFBOARD":
            raise RuntimeError(f"learner refused OFFBOARD at reset: {acks}")
        self._read_telemetry()

    # -- the MAVLink path -----------------------------------------------------------------
    def _fly(self, sp: PositionTarget, seconds: float, check_events: bool = False
             ) -> StepOutcome:
        """Stream sp for ``seconds`` of simulated time; stop early on a learner event.

        The physics runs in stretches up to the next step at which something is due
        (``sim_bridge.stepping``): the setpoint stream, a poll of a link with input or with
        telemetry due, an event check the monitor's quiet bound does not answer, and, inside
        ``ScenarioSim.advance``, the traffic pilots and timed events."""
        ss = self.ss
        assert ss is not None
        sim = ss.sim
        n = int(round(seconds * sim.physics_hz))
        every_sp = int(round(SETPOINT_PERIOD_S * sim.physics_hz))
        poll_every = int(round(sim.physics_hz / sim.position_hz))
        ep = self.endpoint
        client = self.client
        monitor = ss.monitor
        origin = sim.steps  # the step of i = 0, from which the cadences count
        dt = sim.dt
        out = StepOutcome()
        i = 0
        while i < n:
            now = sim.time_s
            if i % every_sp == 0:
                client.setpoint(sp, int(now * 1000))
                self.mavlink_stats["sent"] += 1
            if i % poll_every == 0:
                ep.poll(now)
                if now >= ep.next_telemetry_s:
                    ep.send_telemetry(now)
            next_sp = min(n, next_multiple(i, every_sp))
            j = min(next_sp, next_multiple(i, poll_every))
            if check_events:
                j = min(j, next_multiple(i, EVENT_CHECK_STEPS))
            if j < next_sp and self.quiet_stretches and ep.idle():
                # Past the polls that would find the link idle and the event checks the
                # monitor's bound answers: to the first with telemetry due or the bound over.
                sources = [Cadence(origin, poll_every, ep.next_telemetry_s)]
                if check_events:
                    sources.append(Cadence(origin, EVENT_CHECK_STEPS, monitor.quiet_until(
                        sim.vehicles, ss.learner, ss.target, ss.scenario.catch_radius_m)))
                j = first_due_step(sources, origin + j, origin + next_sp, dt) - origin
            # Stops early after a position-loop tick run in Python (it may have queued
            # messages for the next poll); every other poll and event check it passes would
            # have done nothing (the link idle, no event possible yet).
            i += ss.advance(j - i, stop_after_python_tick=True)
            if check_events and i % EVENT_CHECK_STEPS == 0:
                # Look now rather than stop again before the next setpoint only for the
                # check the bound would then need (the same events: a look finds what there
                # is, the bound answers only where there is nothing).
                horizon = (origin + next_multiple(i, every_sp)) * dt
                out = self._classify(ss.events(horizon_s=horizon))
                if out.outcome is not None:
                    break
        return out

    def _read_telemetry(self) -> None:
        """REQUEST_MESSAGE for position and attitude; decode the replies."""
        ss = self.ss
        assert ss is not None
        for name in TELEMETRY:
            self.client.command(mavlink.MAV_CMD_REQUEST_MESSAGE,
                                getattr(mavlink, f"MAVLINK_MSG_ID_{name}"))
        self.endpoint.poll(ss.sim.time_s)
        st = self.state
        for m in self.client.recv():
            self.mavlink_stats["received"] += 1
            t = m.get_type()
            if t == "LOCAL_POSITION_NED":
                st.pos = (m.x, m.y, m.z)
                st.vel = (m.vx, m.vy, m.vz)
            elif t == "ATTITUDE":
                st.roll, st.pitch, st.yaw = m.roll, m.pitch, m.yaw

    def _classify(self, events: list[Event]) -> StepOutcome:
        ss = self.ss
        assert ss is not None
        mine = [e for e in events if e.sysid == ss.learner.sysid]
        out = StepOutcome(events=events)
        for ev in mine:
            if ev.kind == "catch":
                return StepOutcome("caught", None, False, events)
        for ev in mine:
            if ev.kind == "collision":
                return StepOutcome("crash", ev.category, ev.innocent, events)
            if ev.kind == "geofence":
                return StepOutcome("geofence", "geofence", False, events)
        return out

    # -- geometry helpers ------------------------------------------------------------------
    def target_position(self) -> tuple[float, float, float]:
        ss = self.ss
        assert ss is not None and ss.target is not None
        p = ss.target.airframe.read_position_velocity()[:3]
        return (p[0], p[1], p[2])

    def learner_truth(self) -> tuple[float, float, float]:
        ss = self.ss
        assert ss is not None
        p = ss.learner.airframe.read_position_velocity()[:3]
        return (p[0], p[1], p[2])

    def learner_quat(self) -> tuple[float, float, float, float]:
        st = self.state
        return quat_from_euler(st.roll, st.pitch, st.yaw)

    def track_angles(self, goal: tuple[float, float, float]) -> tuple[float, float]:
        """(psi, zeta): bearing of goal relative to heading, and its elevation angle."""
        return track_angles(self.state.pos, self.state.yaw, goal)

    def render(self) -> np.ndarray | None:  # type: ignore[override]
        if self.render_mode != "rgb_array" or self.ss is None:
            return None
        frame = self.ss.render(rgb=True)
        return frame.rgb

    def close(self) -> None:
        self.ss = None
