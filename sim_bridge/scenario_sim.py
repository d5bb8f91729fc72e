"""A scenario brought to life: world, learner, traffic pilots, camera and events on one
lockstep clock. This is what the environments and the real-time bridge step.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from autopilot_emulator.mavlink_endpoint import Endpoint
from autopilot_emulator.mission import MISSION, plan_items
from sim_bridge.airframe import AirframeConfig, F450Airframe
from sim_bridge.camera import Frame, PinholeCamera, projected_box
from sim_bridge.events import Event, EventMonitor
from sim_bridge.faults import FaultInjector
from sim_bridge.frames import Quat, quat_from_euler
from sim_bridge.lockstep import LockstepSim, Vehicle
from sim_bridge.scenario import (
    DroneSpec,
    FaultSpec,
    Scenario,
    episode_variant_from_env_table,
)
from sim_bridge.stepping import first_due_step, first_timed_step
from sim_bridge.traffic import TrafficPilot
from sim_bridge.world import World


def _config(spec: DroneSpec, scenario: Scenario, seed: int, sysid: int) -> AirframeConfig:
    n, e, alt = spec.start
    w = scenario.wind
    return AirframeConfig(start_north_m=n, start_east_m=e, start_alt_m=alt,
                          start_yaw_rad=math.radians(spec.yaw_deg),
                          wind_ned_m_s=(w.north_m_s, w.east_m_s, w.down_m_s),
                          turbulence_severity=w.turbulence_severity,
                          turbulence_seed=seed * 1000 + sysid)


class EventSchedule:
    """The scenario's timed events, ``[[fault]]`` injections into the learner and ``[[gust]]``
    wind steps for every drone, each applied when the clock reaches it (stepped with the
    traffic pilots: ``update(now)`` at every step, ``due(t)`` for the stretches)."""

    def __init__(self, scenario: Scenario, injector: FaultInjector,
                 airframes: list[F450Airframe]) -> None:
        w = scenario.wind
        base = (w.north_m_s, w.east_m_s, w.down_m_s)
        events: list[tuple[float, int, Callable[[], str]]] = []
        def inject(f: FaultSpec) -> Callable[[], str]:
            return lambda: injector.inject(f.unit, f.type, f.instance)

        for i, f in enumerate(scenario.faults):
            events.append((f.at_s, i, inject(f)))

        def set_wind(add: tuple[float, float, float], what: str) -> Callable[[], str]:
            def apply() -> str:
                for af in airframes:
                    af.set_wind(base[0] + add[0], base[1] + add[1], base[2] + add[2])
                return what
            return apply

        n = len(events)
        for i, g in enumerate(scenario.gusts):
            add = (g.north_m_s, g.east_m_s, g.down_m_s)
            events.append((g.at_s, n + 2 * i, set_wind(add, f"gust {add} m/s")))
            events.append((g.at_s + g.duration_s, n + 2 * i + 1,
                           set_wind((0.0, 0.0, 0.0), "gust over")))
        events.sort(key=lambda e: (e[0], e[1]))
        self._events = events
        self.done: list[tuple[float, str]] = []
        """(time, what was done) of every event so far."""

    @property
    def pending(self) -> bool:
        return bool(self._events)

    def first_step(self, start: int, end: int, dt: float) -> int:
        """The first step in [start, end) at which an event falls due (a ``stepping``
        source)."""
        return first_timed_step(self._events[0][0] if self._events else math.inf, self.due,
                                start, end, dt)

    def due(self, t: float) -> bool:
        return bool(self._events) and t >= self._events[0][0]

    def update(self, now: float) -> None:
        while self._events and now >= self._events[0][0]:
            _, _, apply = self._events.pop(0)
            self.done.append((now, apply()))


class ScenarioSim:
    """One scenario instance; learner is sysid 1, traffic 2, 3, ... in file order. Each traffic
    vehicle has its MAVLink endpoint (``TrafficPilot.endpoint``), which its pilot flies it
    through; the learner's endpoint is its user's (the env's, the bridge's)."""

    def __init__(self, scenario: Scenario, seed: int | None = None, physics_hz: float = 250.0,
                 world: World | None = None, world_seed: int | None = None,
                 fly_traffic: bool = True) -> None:
        """``seed`` drives traffic and turbulence (default: the scenario's seed); the world
        layout is the scenario's own (its seed) unless ``world`` or ``world_seed`` is given.
        ``fly_traffic`` False: the traffic pilots stay silent and their vehicles fly what
        arrives at their endpoints (a replay feeds them their recorded commands)."""
        self.scenario = scenario
        self.seed = scenario.seed if seed is None else seed
        self.world = world if world is not None else scenario.build_world(world_seed)
        self.sim = LockstepSim(physics_hz=physics_hz, seed=self.seed)
        ls = scenario.learner
        self.learner = self.sim.add_vehicle(_config(ls, scenario, self.seed, 1), sysid=1,
                                            airborne=ls.start[2] > 0,
                                            sensors=scenario.sensors)
        if ls.mission:
            cmd = self.learner.autopilot.commander
            cmd.missions.replace(MISSION, plan_items(ls.mission, cmd.origin))
        self.fault_injector = FaultInjector(self.learner.autopilot, self.learner.airframe)
        """Applies the learner's faults: the scenario's schedule, and MAVLink's."""
        self.traffic: list[TrafficPilot] = []
        self.target: Vehicle | None = None
        rngs = np.random.default_rng(self.seed).spawn(max(1, len(scenario.drones)))
        for i, spec in enumerate(scenario.drones):
            v = self.sim.add_vehicle(_config(spec, scenario, self.seed, i + 2), sysid=i + 2,
                                     airborne=spec.start[2] > 0)
            self.traffic.append(TrafficPilot(v, spec, rngs[i], Endpoint(v.autopilot,
                                                                        v.airframe)))
            if spec.role == "target" and self.target is None:
                self.target = v
        self.camera = PinholeCamera(scenario.camera)
        self.monitor = EventMonitor(self.world)
        self.schedule = EventSchedule(scenario, self.fault_injector,
                                      [v.airframe for v in self.sim.vehicles])
        self._flying = list(self.traffic) if fly_traffic else []
        """The pilots that fly (none with ``fly_traffic`` False)."""

    @classmethod
    def for_episode(cls, scenario: Scenario, seed: int, fly_traffic: bool = True
                    ) -> ScenarioSim:
        """The scenario's episode ``seed`` as the bridge runs it: its own world, the start
        drawn by its ``[env]`` table's settings from ``seed``, traffic seeded by ``seed``
        (replay and tlog conversion rebuild a recorded session with it)."""
        world = scenario.build_world()
        spec = episode_variant_from_env_table(scenario, world, np.random.default_rng(seed))
        return cls(spec, seed=seed, world=world, fly_traffic=fly_traffic)

    @property
    def time_s(self) -> float:
        return self.sim.time_s

    @property
    def vehicles(self) -> list[Vehicle]:
        return self.sim.vehicles

    def step(self) -> None:
        now = self.sim.time_s
        for pilot in self._flying:
            pilot.update(now)
        self.schedule.update(now)
        self.sim.step()

    def advance(self, n: int, stop_after_python_tick: bool = False) -> int:
        """``n`` calls of ``step()``, to the bit: the physics runs in ``LockstepSim.advance``
        stretches between the steps at which a traffic pilot acts. Returns the steps
        advanced (fewer than ``n`` only with ``stop_after_python_tick``: see
        ``LockstepSim.advance``)."""
        sim = self.sim
        dt = sim.dt
        traffic: list[TrafficPilot | EventSchedule] = list(self._flying)
        if self.schedule.pending:
            traffic.append(self.schedule)
        done = 0
        while n > 0:
            now = sim.time_s
            for pilot in traffic:
                pilot.update(now)
            k = n
            if traffic:
                steps = sim.steps
                k = first_due_step(traffic, steps + 1, steps + n, dt) - steps
            d = sim.advance(k, stop_after_python_tick)
            n -= d
            done += d
            if d < k:
                break
        return done

    def run(self, seconds: float) -> None:
        self.advance(int(round(seconds * self.sim.physics_hz)))

    def events(self, horizon_s: float = -math.inf) -> list[Event]:
        """Every event of this instant (``EventMonitor.check``; ``horizon_s`` its)."""
        return self.monitor.check(self.sim.vehicles, self.learner, self.target,
                                  self.scenario.catch_radius_m, self.sim.time_s, self.camera,
                                  horizon_s=horizon_s)

    @staticmethod
    def pose(v: Vehicle) -> tuple[tuple[float, float, float], Quat]:
        n, e, d = v.airframe.read_position_velocity()[:3]
        return (n, e, d), quat_from_euler(*v.airframe.read_euler())

    def render(self, rgb: bool = True, camera: PinholeCamera | None = None,
               window: tuple[int, int, int, int] | None = None) -> Frame:
        """The learner's front camera with every other drone at its current pose (only the
        ``window`` (top, left, height, width) of the image when given)."""
        pos, q = self.pose(self.learner)
        others = [self.pose(v) for v in self.sim.vehicles if v is not self.learner]
        return (camera or self.camera).render(self.world, pos, q, others, rgb=rgb,
                                              window=window)

    def target_box(self, frame: Frame | None,
                   window: tuple[int, int, int, int] | None = None
                   ) -> tuple[int, int, int, int] | None:
        """The ground-truth detection: the target's projected box in the learner's camera
        image when some of the target is visible in ``frame`` (rendered now from the learner's
        pose; ``window`` the part of the image it holds, None for all), None when out of view
        or hidden behind something. The one rule of the environments, the bridge's world
        channel and the tlog demonstrations; projected from the pose the image was rendered
        from (the truth, whatever the autopilot estimates)."""
        if self.target is None:
            return None
        pos, q = self.pose(self.learner)
        target, _ = self.pose(self.target)
        box = projected_box(self.camera, target, pos, q)
        if box is None or frame is None:
            return box
        k = [v for v in self.sim.vehicles if v is not self.learner].index(self.target)
        seen: Frame | None = frame
        if window is not None:
            # Only a crop was rendered: render where the target can appear as well.
            win = self.camera.drone_window(target, pos, q)
            seen = self.render(rgb=False, window=win) if win is not None else None
        if seen is None or not (seen.drone_index == k).any():
            return None  # occluded
        return box
