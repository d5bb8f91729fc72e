"""The stepping code that joins a lockstep simulation to its MAVLink endpoints, the real-time
bridge (``counterdrone bridge``) and the replay of a recorded .tlog (``counterdrone replay``).

``SimLoop.step`` is the one place the order of a step is defined, for every caller (bridge,
replay, fixture recording, tests, training): at every position-loop tick (50 Hz, the rate the
commander acts on input) each endpoint handles what arrived (``poll``); at every physics step
each sends the telemetry that is due; then the physics advances one step. Because a replay
runs the same loop, feeding each recorded incoming frame before the poll at its recorded
simulation time reproduces the flight bit for bit.

Only ``Bridge.run`` reads the wall clock (to pace the simulation, and at start for the .tlog
epoch and the signing timestamp); everything it drives runs on simulated time.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from autopilot_emulator.link import COMPID
from autopilot_emulator.mavlink_endpoint import Endpoint
from autopilot_emulator.tlog import TlogWriter, read_records
from autopilot_emulator.transports import MemoryLink, UdpTransport, profile_for_url
from sim_bridge.airframe import AirframeConfig
from sim_bridge.camera import depth_to_nearness
from sim_bridge.frames import wrap_pi
from sim_bridge.lockstep import LockstepSim
from sim_bridge.scenario import Scenario
from sim_bridge.scenario_sim import ScenarioSim
from sim_bridge.sensors import SensorProfile, sensor_profile
from sim_bridge.stepping import EVENT_CHECK_STEPS, Cadence, Timed, first_due_step
from sim_bridge.world_channel import WorldPublisher
from sim_bridge.world_channel import encode as encode_world

DEFAULT_URLS = ("udpout:127.0.0.1:14540", "udpout:127.0.0.1:14550")
"""PX4 SITL style: send to an offboard API on 14540 and a ground station on 14550."""
SIGNING_EPOCH_S = 1_420_070_400
"""MAVLink 2 signing timestamps count 10 us units from 2015-01-01T00:00:00Z."""
EVENT_GRACE_S = 0.5
"""With until_event, the bridge runs this much simulated time past the event so that its
STATUSTEXT and the final telemetry reach the clients."""
SCENARIO_TAG = "scenario: "
"""Prefix of the STATUSTEXT the bridge sends at t = 0 naming its scenario (read by replay)."""
SENSORS_TAG = "sensors: "
"""Prefix of the STATUSTEXT the bridge sends at t = 0 naming the sensor profile it was told
to fly the learner on (``--sensors``; read by replay). Absent: the scenario's own."""


# -- scenarios ----------------------------------------------------------------------------------
def _hover(seed: int, sensors: SensorProfile | None = None) -> LockstepSim:
    """One F450 on its gear at the origin (sysid 1), flying on ``sensors`` (default
    ``ideal``: the truth)."""
    sim = LockstepSim(seed=seed)
    sim.add_vehicle(AirframeConfig(), sensors=sensors)
    return sim


SCENARIOS: dict[str, Callable[[int, SensorProfile | None], LockstepSim]] = {"hover": _hover}
"""Scenarios the bridge can run; ``hover`` is always available."""


def build_scenario(name: str, seed: int = 0,
                   sensors: SensorProfile | None = None) -> LockstepSim:
    try:
        factory = SCENARIOS[name]
    except KeyError:
        raise ValueError(f"unknown scenario {name!r}; known: {', '.join(SCENARIOS)}") from None
    return factory(seed, sensors)


# -- the stepping code ----------------------------------------------------------------------------
class SimLoop:
    """A lockstep simulation with one MAVLink endpoint per vehicle."""

    def __init__(self, sim: LockstepSim, tlog: TlogWriter | None = None,
                 stepper: Any = None) -> None:
        self.sim = sim
        self.stepper = stepper if stepper is not None else sim
        """What advances one physics step: the LockstepSim, or a ScenarioSim (which first
        lets its traffic pilots stream their setpoints)."""
        own = {p.endpoint.sysid: p.endpoint for p in stepper.traffic} \
            if isinstance(stepper, ScenarioSim) else {}
        self.endpoints: list[Endpoint] = []
        """One per vehicle: a ScenarioSim's traffic endpoints (its pilots' links on them),
        new ones for the others; every one writes to ``tlog``."""
        for v in sim.vehicles:
            ep = own.get(v.sysid)
            if ep is None:
                ep = Endpoint(v.autopilot, v.airframe, tlog)
            elif tlog is not None:
                _log_to(ep, tlog)
            self.endpoints.append(ep)
        self.tlog = tlog
        self.poll_every = int(round(sim.physics_hz / sim.position_hz))
        """Physics steps per poll: the endpoints read their input at the position-loop rate,
        in the step in which the commander runs (the benchmark's figures depend on it)."""

    def endpoint(self, sysid: int = 1) -> Endpoint:
        for ep in self.endpoints:
            if ep.sysid == sysid:
                return ep
        raise KeyError(f"no vehicle with sysid {sysid}")

    def step(self) -> None:
        self.service()
        self.stepper.step()

    def service(self) -> None:
        """What a step does before the physics: at a position-loop tick each endpoint handles
        its input, then each sends the telemetry due now. Called again at the same time (the
        bridge's lockstep wait) it handles what arrived since and sends nothing twice."""
        sim = self.sim
        now = sim.time_s
        poll = sim.steps % self.poll_every == 0
        for ep in self.endpoints:
            if poll:
                ep.poll(now)
            if now >= ep.next_telemetry_s:
                ep.send_telemetry(now)

    def run(self, seconds: float, every_step: Callable[[float], None] | None = None) -> None:
        """Advance ``seconds`` of simulated time; ``every_step(now)`` runs before each step.

        Without ``every_step`` the physics runs in tight runs between events (a poll, a due
        stream), with exactly the calls ``step()`` would make: this loop runs 250 times per
        simulated second of every env step, and its Python overhead counts.
        """
        sim = self.sim
        n = int(round(seconds * sim.physics_hz))
        if every_step is None:
            self._run_events(n)
            return
        step = self.step
        dt = sim.dt
        for _ in range(n):
            every_step(sim.steps * dt)
            step()

    def _run_events(self, n: int) -> None:
        sim = self.sim
        eps = self.endpoints
        every = self.poll_every
        advance = self.stepper.advance
        dt = sim.dt
        end = sim.steps + n
        polls = Cadence(0, every)
        while sim.steps < end:
            steps = sim.steps
            now = steps * dt  # == sim.time_s
            if steps % every == 0:
                for ep in eps:
                    ep.poll(now)
            for ep in eps:
                if now >= ep.next_telemetry_s:
                    ep.send_telemetry(now)
            # Up to the next step at which step() would do anything here: a poll, or a
            # stream due (the traffic pilots and timed events are ScenarioSim.advance's).
            stop = first_due_step([polls, *(Timed(ep.next_telemetry_s) for ep in eps)],
                                  steps + 1, end, dt)
            advance(stop - steps)

    def close(self) -> None:
        for ep in self.endpoints:
            ep.close()
        if self.tlog is not None:
            self.tlog.close()


def _log_to(ep: Endpoint, tlog: TlogWriter) -> None:
    """Have an endpoint made without a tlog (a traffic pilot's) write every frame to it."""
    ep.tlog = tlog
    for link in ep.links:
        link.tlog = tlog


# -- the real-time bridge -------------------------------------------------------------------------
@dataclass
class BridgeConfig:
    """What ``counterdrone bridge`` runs."""

    scenario: str = "hover"
    """Scenario name (see SCENARIOS)."""
    speed: float = 1.0
    """Simulated seconds per wall-clock second."""
    urls: tuple[str, ...] = DEFAULT_URLS
    """MAVLink links of the learner's autopilot (sysid 1), pymavlink URL form."""
    tlog: Path | None = None
    """Write every frame in and out to this .tlog."""
    signing_key: bytes | None = None
    """32-byte MAVLink 2 signing key: when set, unsigned or badly signed frames are rejected."""
    seed: int = 0
    """Seed of the simulation's random sources (traffic, turbulence, the episode's start)."""
    resolver: Callable[[str], Scenario] | None = None
    """Turns a scenario name that is not built in into a Scenario (the CLI passes the preset
    lookup); such scenarios run with their world, traffic and events."""
    world_url: str | None = None
    """``udpout:HOST:PORT`` of the world channel (camera + other drones), or None."""
    world_hz: float = 10.0
    """World-channel frame rate in simulated time, Hz."""
    until_event: bool = False
    """Stop at the learner's first catch, collision or geofence violation (an episode)."""
    sensors: str | None = None
    """Sensor profile the learner flies on (``sim_bridge.sensors.PROFILES``: ideal, sih,
    gps, rtk); None: the scenario's (``ideal`` for the built-in ``hover``)."""
    lockstep: bool = False
    """Lockstep with the agent (PX4 SITL's lockstep with its simulator): the clock starts when
    a client's first HEARTBEAT arrives, and after each world frame (the first at t = 0) it
    stands still until the agent's answer, a SET_POSITION_TARGET_LOCAL_NED, has been handled
    (at that frame's time, as the environments apply their setpoints); until the learner's
    first event with ``until_event``. Needs the world channel."""
    lockstep_timeout_s: float = 10.0
    """Wall-clock seconds the lockstep bridge waits for the answer to a frame before it stops
    (for its first client it waits until stopped)."""


SETPOINT = "SET_POSITION_TARGET_LOCAL_NED"
"""The message that answers a world frame in lockstep."""


@dataclass
class Bridge:
    """Runs a scenario paced by the wall clock with its MAVLink links open."""

    config: BridgeConfig
    loop: SimLoop | None = None
    transports: list[UdpTransport] = field(default_factory=list)
    scenario_sim: ScenarioSim | None = None
    world: WorldPublisher | None = None
    outcome: dict[str, Any] | None = None
    """The learner's first event: kind, category, time, position (None while flying)."""
    sensors: SensorProfile | None = None
    """The profile the learner flies on (set by ``open``)."""
    awaiting: int | None = None
    """Lockstep: the learner endpoint's count of handled setpoints when the last world frame
    went out, while its answer is awaited; None when nothing is awaited."""
    lockstep_stalled: bool = False
    """Lockstep: the run stopped because no answer came within ``lockstep_timeout_s``."""

    def _build(self) -> tuple[LockstepSim, ScenarioSim | None]:
        cfg = self.config
        override = None if cfg.sensors is None else sensor_profile(cfg.sensors)
        if cfg.scenario in SCENARIOS:
            self.sensors = override or sensor_profile(None)
            return build_scenario(cfg.scenario, cfg.seed, self.sensors), None
        if cfg.resolver is None:
            raise ValueError(f"unknown scenario {cfg.scenario!r}; known: {', '.join(SCENARIOS)}")
        sc = cfg.resolver(cfg.scenario)
        if override is not None:
            sc = dataclasses.replace(sc, sensors=override)
        self.sensors = sc.sensors
        ss = ScenarioSim.for_episode(sc, cfg.seed)
        return ss.sim, ss

    def open(self) -> list[str]:
        """Build the simulation and open the sockets; returns "where to connect" lines."""
        cfg = self.config
        if not cfg.speed > 0 or not math.isfinite(cfg.speed):
            raise ValueError(f"--speed must be a positive number, got {cfg.speed}")
        for url in cfg.urls:
            UdpTransport(url)  # validate every URL before opening any socket
        if cfg.sensors is not None:
            sensor_profile(cfg.sensors)  # an unknown profile is an error before any socket
        if cfg.world_url is not None:
            self.world = WorldPublisher(cfg.world_url)
            if not cfg.world_hz > 0:
                raise ValueError(f"world_hz must be positive, got {cfg.world_hz}")
        sim, self.scenario_sim = self._build()
        tlog = None
        if cfg.tlog is not None:
            tlog = TlogWriter.create(cfg.tlog, base_us=int(time.time() * 1e6))
        self.loop = loop = SimLoop(sim, tlog, stepper=self.scenario_sim)
        ep = loop.endpoint(1)
        if cfg.signing_key is not None:
            ep.enable_signing(cfg.signing_key,
                              int((time.time() - SIGNING_EPOCH_S) * 1e5))
        lines = []
        for url in cfg.urls:
            tr = UdpTransport(url)
            tr.open()
            self.transports.append(tr)
            profile = profile_for_url(url)
            ep.add_link(tr, profile, name=f"{profile}:{tr.port}")
            if tr.listen:
                lines.append(f"{url}  ({profile} link): the bridge listens; point a client "
                             f"at udp {tr.host}:{tr.bound_port}")
            else:
                lines.append(f"{url}  ({profile} link): the bridge sends there; listen with "
                             f"MAVSDK 'udpin://0.0.0.0:{tr.port}', QGC/MAVProxy "
                             f"'udpin:0.0.0.0:{tr.port}'")
        ep.announce(f"{SCENARIO_TAG}{cfg.scenario}" + (
            f" seed={cfg.seed}" if self.scenario_sim is not None or cfg.seed else ""))
        if cfg.sensors is not None:
            ep.announce(f"{SENSORS_TAG}{cfg.sensors}")
        if cfg.lockstep:
            every = sim.physics_hz / cfg.world_hz
            if self.world is None:
                raise ValueError("lockstep needs the world channel (--world URL): its frames "
                                 "are what the agent answers")
            if abs(every - round(every)) > 1e-9 or round(every) % loop.poll_every:
                raise ValueError(f"lockstep: world_hz {cfg.world_hz:g} must divide the "
                                 f"position-loop rate {sim.position_hz:g} Hz")
        if self.world is not None:
            if self.scenario_sim is None:
                raise ValueError("the world channel needs a scenario with a world "
                                 f"(not the built-in {cfg.scenario!r})")
            self.world.open()
            lines.append(f"world channel (camera + drones): udp {self.world.host}:"
                         f"{self.world.port} at {cfg.world_hz:g} Hz, format in "
                         "sim_bridge/world_channel.py")
        return lines

    def step(self) -> None:
        """One physics step with the episode's events and world frames after it: what
        ``run`` paces, for a caller that paces the simulation itself (the pilot station)."""
        loop = self.loop
        if loop is None:
            raise RuntimeError("Bridge.open() first")
        loop.step()
        self._tick()

    def _tick(self) -> None:
        """After a physics step: world frames and episode events at their rates."""
        ss = self.scenario_sim
        if ss is None:
            return
        sim = ss.sim
        steps = sim.steps
        if self.outcome is None and steps % EVENT_CHECK_STEPS == 0:
            for ev in ss.events():
                if ev.sysid == ss.learner.sysid:
                    self.outcome = {"outcome": {"catch": "caught"}.get(ev.kind, ev.kind),
                                    "category": ev.category, "time_s": ev.time_s,
                                    "position_ned_m": list(ev.position_ned)}
                    assert self.loop is not None
                    self.loop.endpoint(1).announce(
                        f"episode: {self.outcome['outcome']} {ev.category} at "
                        f"t={ev.time_s:.2f}s")
                    break
        world = self.world
        if world is not None:
            every = max(1, int(round(sim.physics_hz / self.config.world_hz)))
            if steps % every == 0:
                self._publish(ss)

    def _publish(self, ss: ScenarioSim) -> None:
        """Send the world frame of now; in lockstep, await its answer."""
        assert self.world is not None and self.loop is not None
        self.world.send(self._world_frame(ss))
        if self.config.lockstep and not (self.config.until_event and self.outcome):
            self.awaiting = self.loop.endpoint(1).handled.get(SETPOINT, 0)

    def _answered(self) -> bool:
        """Lockstep: the awaited answer has been handled (or nothing is awaited)."""
        if self.awaiting is None:
            return True
        assert self.loop is not None
        if self.loop.endpoint(1).handled.get(SETPOINT, 0) > self.awaiting:
            self.awaiting = None
            return True
        return False

    def _world_frame(self, ss: ScenarioSim) -> bytes:
        af = ss.learner.airframe
        n, e, d = af.read_position_velocity()[:3]
        roll, pitch, yaw = af.read_euler()
        frame = ss.render(rgb=False)
        # The environment's encoding range when the scenario defines one (the agent then sees
        # exactly its training observation), else the camera's.
        rng = float(ss.scenario.extra.get("env", {}).get("depth_range_m",
                                                          ss.camera.config.max_range_m))
        near = depth_to_nearness(frame.depth_m, rng)
        roles = {t.vehicle.sysid: t.spec.role for t in ss.traffic}
        drones = [(v.sysid, roles.get(v.sysid, "random"),
                   v.airframe.read_position_velocity()[:3])
                  for v in ss.vehicles if v is not ss.learner]
        return encode_world(ss.time_s, (n, e, d, roll, pitch, wrap_pi(yaw)), rng, near, drones,
                            ss.target_box(frame))

    def run(self, should_stop: Callable[[], bool], duration_s: float | None = None) -> None:
        """Step the simulation in real time (x speed) until should_stop() or duration_s; in
        lockstep the clock stands still while an answer is awaited."""
        loop = self.loop
        if loop is None:
            raise RuntimeError("Bridge.open() first")
        sim = loop.sim
        speed = self.config.speed
        dt = sim.dt
        if self.config.lockstep and not self._wait_for_client(should_stop):
            return
        wall0 = time.monotonic()
        last_flush = wall0
        waiting_since: float | None = None
        while not should_stop():
            if not self._answered():
                loop.service()  # handle what arrived, at the frame's time
                if not self._answered():
                    now_wall = time.monotonic()
                    waiting_since = waiting_since or now_wall
                    if now_wall - waiting_since > self.config.lockstep_timeout_s:
                        self.lockstep_stalled = True
                        break
                    wall0 = now_wall - sim.time_s / speed  # the clock stands still
                    time.sleep(0.0002)
                    continue
            waiting_since = None
            target = (time.monotonic() - wall0) * speed
            if duration_s is not None:
                target = min(target, duration_s)
            steps = 0
            while sim.time_s + 0.5 * dt < target and steps < 500 and self.awaiting is None:
                self.step()
                steps += 1
            if self.outcome is not None and self.config.until_event and \
                    sim.time_s >= self.outcome["time_s"] + EVENT_GRACE_S:
                break  # the episode's STATUSTEXT has had time to reach the clients
            if duration_s is not None and sim.time_s + 0.5 * dt >= duration_s:
                break
            if steps == 0 and self.awaiting is None:
                time.sleep(min(0.002, dt / speed))
            if loop.tlog is not None and time.monotonic() - last_flush > 1.0:
                loop.tlog.flush()  # a killed bridge loses at most a second of log
                last_flush = time.monotonic()

    def _wait_for_client(self, should_stop: Callable[[], bool]) -> bool:
        """Lockstep: at t = 0, handle input until a client's HEARTBEAT, then publish the
        frame of t = 0 (after the telemetry of t = 0). False when stopped first."""
        loop = self.loop
        ss = self.scenario_sim
        assert loop is not None and ss is not None
        ep = loop.endpoint(1)
        while not ep.handled.get("HEARTBEAT"):  # as long as it takes (Ctrl-C stops)
            if should_stop():
                return False
            ep.poll(loop.sim.time_s)
            time.sleep(0.001)
        loop.service()
        self._publish(ss)
        return True

    def summary(self) -> dict[str, Any]:
        loop = self.loop
        if loop is None:
            return {}
        ep = loop.endpoint(1)
        cmd = ep.commander
        n, e, d = loop.sim.vehicles[0].airframe.read_position_velocity()[:3]
        return {
            "scenario": self.config.scenario,
            "sensors": self.sensors.name if self.sensors is not None else None,
            "sim_time_s": loop.sim.time_s,
            "rejected_total": ep.rejected.total,
            "rejected": dict(ep.rejected.counts),
            "handled": dict(ep.handled),
            "acks": dict(ep.acks),
            "mission_acks": dict(ep.mission.results),
            "mission_items": [cmd.missions.count(t) for t in (0, 1, 2)],
            "mode": cmd.nav_state.px4_name,
            "armed": cmd.armed,
            "position_ned_m": [n, e, d],
            "tlog_records": loop.tlog.records if loop.tlog is not None else 0,
            "episode": self.outcome,
            "world_frames_sent": self.world.sent if self.world is not None else 0,
            "lockstep": self.config.lockstep,
            "lockstep_stalled": self.lockstep_stalled,
        }

    def close(self) -> None:
        if self.loop is not None:
            self.loop.close()
        if self.world is not None:
            self.world.close()


# -- replay ------------------------------------------------------------------------------
def open_tlog(path: Path | str) -> tuple[list[tuple[int, bytes]], Any, int]:
    """A recorded session's records, a robust decoder for them and the first timestamp (us;
    each record's simulated time is its timestamp minus this)."""
    records = read_records(path)
    if not records:
        raise ValueError(f"{path}: empty tlog")
    decoder = mavlink.MAVLink(None)
    decoder.robust_parsing = True
    return records, decoder, records[0][0]


def parse_scenario_tag(text: str) -> tuple[str, int | None] | None:
    """(scenario, seed) of the bridge's t = 0 STATUSTEXT ``scenario: NAME [seed=N]``."""
    if not text.startswith(SCENARIO_TAG):
        return None
    name, _, seed = text[len(SCENARIO_TAG):].partition(" seed=")
    return name, int(seed) if seed else None

Decoded = list[tuple[int, bytes, Any]]
"""A recorded session's frames: (simulated time in us, frame, decoded message)."""


def decode_tlog(path: Path | str) -> Decoded:
    """Every record of a .tlog decoded, with its simulated time (us from the first)."""
    records, decoder, base_us = open_tlog(path)
    return [(t_us - base_us, frame, decoder.decode(bytearray(frame)))
            for t_us, frame in records]


def _vehicle_sysid(decoded: Decoded) -> int:
    """The sysid of the learner's autopilot: the lowest of the vehicles whose HEARTBEATs
    (compid 1, PX4) the log holds (a scenario's learner is 1, its traffic 2, 3, ...)."""
    found = {int(msg.get_srcSystem()) for _, _, msg in decoded
             if msg.get_type() == "HEARTBEAT" and msg.get_srcComponent() == COMPID
             and msg.autopilot == mavlink.MAV_AUTOPILOT_PX4}
    if not found:
        raise ValueError("tlog holds no autopilot HEARTBEAT")
    return min(found)


def route_incoming(decoded: Decoded, vehicles: set[int], stations: dict[int, int],
                   learner: int) -> dict[int, Decoded]:
    """The frames each vehicle's endpoint received, by vehicle sysid: what a traffic pilot
    sent (its sysid a key of ``stations``, which maps it to its vehicle's) went to that
    vehicle, everything else that no autopilot of ``vehicles`` sent to the ``learner``."""
    out: dict[int, Decoded] = {learner: []}
    for rec in decoded:
        msg = rec[2]
        src = int(msg.get_srcSystem())
        if msg.get_srcComponent() == COMPID and src in vehicles:
            continue  # a vehicle's own output
        out.setdefault(stations.get(src, learner), []).append(rec)
    return out


def replay(path: Path | str, scenario: str | None = None,
           resolver: Callable[[str], Scenario] | None = None) -> dict[str, Any]:
    """Re-simulate a recorded session: feed its incoming frames at their recorded times, each
    to the endpoint that received it (the learner's, or a traffic vehicle's: its pilot's
    commands, the pilots themselves silent).

    Returns the figures, including ``max_position_deviation_m`` between each recorded
    LOCAL_POSITION_NED of any vehicle and the re-simulated one at the same time (float32, as
    sent: the position the autopilot navigates on, the estimate when it flies on sensors).
    """
    decoded = decode_tlog(path)
    if not decoded:
        raise ValueError(f"{path}: empty tlog")
    sysid = _vehicle_sysid(decoded)
    found_scenario = None
    found_seed: int | None = None
    found_sensors: str | None = None
    for _, _, msg in decoded:
        if msg.get_srcSystem() == sysid and msg.get_srcComponent() == COMPID \
                and msg.get_type() == "STATUSTEXT":
            tag = parse_scenario_tag(msg.text)
            if tag is not None and found_scenario is None:
                found_scenario, found_seed = tag
            elif msg.text.startswith(SENSORS_TAG) and found_sensors is None:
                found_sensors = msg.text[len(SENSORS_TAG):]
    name = scenario or found_scenario or "hover"
    sensors = None if found_sensors is None else sensor_profile(found_sensors)
    stations: dict[int, int] = {}
    if name in SCENARIOS:
        sim = build_scenario(name, found_seed or 0, sensors)
        loop = SimLoop(sim)
    else:
        if resolver is None:
            raise ValueError(f"tlog scenario {name!r} is not built in; pass a resolver")
        sc = resolver(name)
        if sensors is not None:
            sc = dataclasses.replace(sc, sensors=sensors)
        ss = ScenarioSim.for_episode(sc, found_seed or 0, fly_traffic=False)
        sim = ss.sim
        loop = SimLoop(sim, stepper=ss)
        stations = {p.sysid: p.vehicle.sysid for p in ss.traffic}
    vehicles = {v.sysid for v in sim.vehicles}
    routed = route_incoming(decoded, vehicles, stations, sysid)
    recorded_pos: dict[tuple[int, int], list[tuple[float, float, float]]] = {}
    for _, _, msg in decoded:
        src = msg.get_srcSystem()
        if src in vehicles and msg.get_srcComponent() == COMPID \
                and msg.get_type() == "LOCAL_POSITION_NED":
            recorded_pos.setdefault((src, msg.time_boot_ms), []).append((msg.x, msg.y, msg.z))
    # One in-memory link per endpoint that received something, fed its frames in time order.
    feeds: list[tuple[Any, Decoded]] = []
    for vs, frames in routed.items():
        link = MemoryLink()
        loop.endpoint(vs).add_link(link.vehicle, "quiet")
        feeds.append((link.client, frames))
    # What LOCAL_POSITION_NED reports: the truth, or the estimate on sensors.
    nav = {ep.sysid: ep.state for ep in loop.endpoints}
    end_us = decoded[-1][0]
    next_frame = [0] * len(feeds)
    worst: dict[int, float] = {}
    compared = 0
    f32 = np.float32

    def feed_and_compare(now: float) -> None:
        nonlocal compared
        now_us = int(round(now * 1e6))
        for k, (client, frames) in enumerate(feeds):
            i = next_frame[k]
            while i < len(frames) and frames[i][0] <= now_us:
                client.write(frames[i][1])
                i += 1
            next_frame[k] = i
            client.inbox.clear()  # the replayed endpoints' answers are not needed
        ms = int(round(now * 1e3))
        for vs, state in nav.items():
            rec = recorded_pos.get((vs, ms))
            if rec is None:
                continue
            # Telemetry of this step is built from the state before it.
            n, e, d = state.read_position_velocity()[:3]
            pos = (float(f32(n)), float(f32(e)), float(f32(d)))
            for r in rec:
                worst[vs] = max(worst.get(vs, 0.0), math.dist(pos, r))
                compared += 1

    loop.run(end_us / 1e6 + sim.dt, feed_and_compare)
    loop.close()
    samples = sum(len(v) for v in recorded_pos.values())
    return {
        "tlog": str(path),
        "scenario": name,
        "sensors": found_sensors,
        "sysid": sysid,
        "records": len(decoded),
        "incoming_replayed": sum(next_frame),
        "incoming_by_sysid": {vs: len(frames) for vs, frames in routed.items()},
        "duration_s": end_us / 1e6,
        "position_samples": samples,
        "position_samples_compared": compared,
        "max_position_deviation_m": max(worst.values()) if compared else math.nan,
        "max_position_deviation_by_sysid_m": worst,
    }
