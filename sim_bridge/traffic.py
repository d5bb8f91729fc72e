"""Traffic drones: the target and the random drones, each an F450 flown by its own autopilot.

A ``TrafficPilot`` is a scripted MAVLink client of one vehicle, exactly as the learner's pilots
are: it talks to the vehicle's ``Endpoint`` over an in-memory link (the same encoded frames as
over UDP) under its own system id (``station_sysid``), so every command it gives is
validated, counted and, in the bridge, written to the .tlog beside the learner's, and a replay
of that .tlog flies the traffic from it. It never calls the commander or touches the FDM.
Behaviours (thesis Chapters IV-VII):

- ``hover``: hold the start position;
- ``random_walk``: every decision period move the target point by at most ``step_m`` in a
  random horizontal direction, kept inside ``region`` (thesis: up to 1 m per step);
- ``constant_altitude``: cruise at ``speed_m_s`` at the start altitude, bouncing off the
  ``region`` edges;
- ``path``: fly the waypoints at ``speed_m_s``, looping;
- ``mission``: a patrol route flown by the drone's own navigator: its waypoints become a
  mission (a DO_CHANGE_SPEED to ``speed_m_s``, NAV_WAYPOINTs at the heights above home, a
  DO_JUMP back to the first unless ``mission_loop`` is false) uploaded with the MAVLink
  mission protocol, and the pilot switches it to AUTO.MISSION (arming it first when it starts
  on the ground). Then it disconnects: the flight is the navigator's.

The streaming behaviours send a SET_POSITION_TARGET_LOCAL_NED every
TRAFFIC_SETPOINT_PERIOD_S and, while the vehicle is armed, in the air and (as its HEARTBEAT
or the COMMAND_ACK of its last mode change says) not in OFFBOARD, a DO_SET_MODE to OFFBOARD.
The pilot knows its vehicle only from what the link brings: HEARTBEAT (armed, mode),
EXTENDED_SYS_STATE (landed) and LOCAL_POSITION_NED at 1 Hz, and the acknowledgements.

The pilot runs its link in step with the simulation: at each of its updates it sends the
telemetry that is due, reads what arrived, sends its messages and has the endpoint handle them
at once (the in-process link has no latency: a setpoint acts at the step it is sent, as the
env's do). Randomness comes from the generator passed in (the scenario seed), never a global
one.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from autopilot_emulator.link import COMPID
from autopilot_emulator.mavlink_client import GCS_SYSID, MavClient
from autopilot_emulator.mavlink_endpoint import Endpoint
from autopilot_emulator.messages import (
    FRAME_LOCAL_NED,
    MAIN_AUTO,
    MAIN_OFFBOARD,
    SUB_AUTO_MISSION,
    LandedState,
    NavState,
    PositionTarget,
)
from autopilot_emulator.mission import MISSION, plan_items
from autopilot_emulator.transports import MemoryEnd, MemoryLink
from sim_bridge.lockstep import Vehicle
from sim_bridge.scenario import DroneSpec
from sim_bridge.stepping import first_timed_step

TRAFFIC_SETPOINT_PERIOD_S = 0.1
"""Setpoint stream period of a traffic pilot (10 Hz, above PX4's 2 Hz minimum)."""
TRAFFIC_STATUS_INTERVAL_US = 1_000_000
"""Interval a traffic pilot asks for EXTENDED_SYS_STATE and LOCAL_POSITION_NED at (1 Hz, the
HEARTBEAT's rate), us."""
STATUS_STREAMS = (mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
                  mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED)
"""What a traffic pilot's link streams besides the HEARTBEAT (its profile is ``quiet``)."""
_POSITION_MASK = PositionTarget.position_ned(0.0, 0.0, 0.0, yaw=0.0,
                                             velocity=(0.0, 0.0, 0.0)).type_mask
"""The type_mask of a traffic setpoint: position, velocity feed-forward and yaw."""
STATION_SYSID_BASE = 100
"""A traffic pilot's MAVLink system id is this plus its vehicle's (vehicle 2: 102), distinct
from every vehicle's and from a ground station's (QGC: 255)."""


def station_sysid(vehicle_sysid: int) -> int:
    """The system id the pilot of traffic vehicle ``vehicle_sysid`` sends from."""
    sysid = STATION_SYSID_BASE + vehicle_sysid
    if not 0 < vehicle_sysid < STATION_SYSID_BASE or sysid >= GCS_SYSID:
        raise ValueError(f"traffic vehicle sysid {vehicle_sysid}: its pilot's sysid {sysid} "
                         f"must lie in {STATION_SYSID_BASE + 1}..{GCS_SYSID - 1}")
    return sysid


class TrafficPilot:
    """Flies one traffic vehicle by its scenario behaviour, through ``endpoint``."""

    def __init__(self, vehicle: Vehicle, spec: DroneSpec, rng: np.random.Generator,
                 endpoint: Endpoint, decision_period_s: float = 1.0) -> None:
        if endpoint.sysid != vehicle.sysid:
            raise ValueError(f"endpoint of sysid {endpoint.sysid} for vehicle {vehicle.sysid}")
        self.vehicle = vehicle
        self.spec = spec
        self.rng = rng
        self.endpoint = endpoint
        self.sysid = station_sysid(vehicle.sysid)
        """The system id this pilot sends from."""
        self.client: MavClient | None = None
        """The pilot's MAVLink client; None until its first update connects it."""
        self._end: MemoryEnd | None = None
        self.decision_period_s = decision_period_s
        n, e, alt = spec.start
        self.target = [n, e, -alt]
        self.yaw = math.radians(spec.yaw_deg)
        self.velocity = (0.0, 0.0, 0.0)
        course = math.radians(spec.heading_deg)
        self._course = (math.cos(course), math.sin(course))
        self._next_decision = 0.0
        self._next_setpoint = 0.0
        self._waypoint = 1
        self.setpoints_sent = 0
        self.armed = False
        """The vehicle armed, as its last HEARTBEAT said."""
        self.mode: NavState | None = None
        """Its flight mode, as its last HEARTBEAT or mode-change ACK said (None: not heard)."""
        self.landed = True
        """On the ground, as its last EXTENDED_SYS_STATE said."""
        self.position_ned: tuple[float, float, float] | None = None
        """Its position, as its last LOCAL_POSITION_NED said (m)."""
        self._mode_asked: NavState | None = None
        self._rejected0 = 0

    @property
    def connected(self) -> bool:
        """The pilot's link is open (from its first update; a mission's pilot lets go once
        the mission flies)."""
        return self._end is not None and not self._end.closed

    def first_step(self, start: int, end: int, dt: float) -> int:
        """The first step in [start, end) at which ``update`` acts (a ``stepping`` source)."""
        return first_timed_step(self._next_setpoint, self.due, start, end, dt)

    def due(self, now: float) -> bool:
        """Whether ``update(now)`` would act (stream a setpoint); False: it returns at once."""
        return now + 1e-9 >= self._next_setpoint

    def update(self, now: float) -> None:
        """Call every physics step (or more often than TRAFFIC_SETPOINT_PERIOD_S)."""
        if not self.due(now):
            return
        if self.client is None:
            self._connect(now)
        client = self.client
        assert client is not None
        ep = self.endpoint
        if now >= ep.next_telemetry_s:
            ep.send_telemetry(now)
        if self._end is not None and self._end.pending():
            self._receive()
        if self.spec.behaviour == "mission":
            self._start_mission(now)
            return
        self._next_setpoint = now + TRAFFIC_SETPOINT_PERIOD_S
        dt = TRAFFIC_SETPOINT_PERIOD_S
        spec = self.spec
        if spec.behaviour == "random_walk" and now + 1e-9 >= self._next_decision:
            self._next_decision = now + self.decision_period_s
            self._random_step()
        elif spec.behaviour == "constant_altitude":
            self._cruise(dt)
        elif spec.behaviour == "path":
            self._follow(dt)
        # PositionTarget.position_ned(*target, yaw, velocity), encoded without the object.
        target, v = self.target, self.velocity
        client.send(client.codec.set_position_target_local_ned_encode(
            int(now * 1000), self.vehicle.sysid, COMPID, FRAME_LOCAL_NED, _POSITION_MASK,
            target[0], target[1], target[2], v[0], v[1], v[2], 0.0, 0.0, 0.0, self.yaw, 0.0))
        self.setpoints_sent += 1
        if self.mode is not NavState.OFFBOARD and self.armed and not self.landed:
            self._mode_asked = NavState.OFFBOARD
            client.set_mode_px4(MAIN_OFFBOARD)
        ep.poll(now)
        if ep.rejected.counts.get("bad_setpoint", 0) != self._rejected0:
            raise RuntimeError(f"traffic drone {self.vehicle.sysid}: setpoint refused at "
                               f"t={now:.3f} s")

    # -- the link ---------------------------------------------------------------------------
    def _connect(self, now: float) -> None:
        """Open the pilot's link (profile ``quiet``: only the HEARTBEAT streams) and ask for
        the status streams it watches."""
        ep = self.endpoint
        link = MemoryLink()
        ep.add_link(link.vehicle, "quiet", name=f"traffic pilot {self.sysid}")
        self._end = link.client
        self.client = MavClient(link.client, target_system=self.vehicle.sysid,
                                sysid=self.sysid)
        for msg_id in STATUS_STREAMS:
            self._command(now, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id,
                          TRAFFIC_STATUS_INTERVAL_US)
        self._rejected0 = ep.rejected.counts.get("bad_setpoint", 0)

    def _receive(self) -> list[Any]:
        """Decode what arrived; what it says of the vehicle updates the pilot's picture."""
        client = self.client
        assert client is not None
        msgs = client.recv()
        client.received.clear()  # the pilot keeps its picture, not the messages
        for m in msgs:
            kind = m.get_type()
            if kind == "HEARTBEAT":
                if m.get_srcSystem() == self.vehicle.sysid:
                    self.armed = bool(m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
                    self.mode = NavState.from_custom_mode(m.custom_mode)
            elif kind == "EXTENDED_SYS_STATE":
                self.landed = m.landed_state == LandedState.ON_GROUND
            elif kind == "LOCAL_POSITION_NED":
                self.position_ned = (m.x, m.y, m.z)
            elif kind == "COMMAND_ACK" and m.command == mavlink.MAV_CMD_DO_SET_MODE:
                if m.result == mavlink.MAV_RESULT_ACCEPTED and self._mode_asked is not None:
                    self.mode = self._mode_asked
                self._mode_asked = None
        return msgs

    def _command(self, now: float, command: int, *params: float) -> None:
        """COMMAND_LONG, handled at once; raise unless it comes back ACCEPTED."""
        assert self.client is not None
        self.client.command(command, *params)
        self.endpoint.poll(now)
        msgs = self._receive()
        acks = [m.result for m in msgs if m.get_type() == "COMMAND_ACK" and m.command == command]
        if acks != [mavlink.MAV_RESULT_ACCEPTED]:
            said = "; ".join(m.text for m in msgs if m.get_type() == "STATUSTEXT")
            name = mavlink.enums["MAV_CMD"][command].name
            raise RuntimeError(f"traffic drone {self.vehicle.sysid}: {name} answered {acks}"
                               + (f" ({said})" if said else ""))

    def _start_mission(self, now: float) -> None:
        """Upload the patrol route, arm if on the ground, enter AUTO.MISSION, disconnect;
        then nothing more is due."""
        client = self.client
        assert client is not None
        spec = self.spec
        vs = self.vehicle.sysid
        items = plan_items(spec.mission, self.vehicle.airframe.config.origin,
                           speed_m_s=spec.speed_m_s, loop=spec.mission_loop)
        codec = client.codec
        client.send(codec.mission_count_encode(vs, COMPID, len(items), MISSION))
        result = None
        for _ in range(len(items) + 1):
            self.endpoint.poll(now)
            for m in self._receive():
                kind = m.get_type()
                if kind == "MISSION_REQUEST_INT" and 0 <= m.seq < len(items):
                    it = items[m.seq]
                    client.send(codec.mission_item_int_encode(
                        vs, COMPID, it.seq, it.frame, it.command, it.current, it.autocontinue,
                        it.param1, it.param2, it.param3, it.param4, it.x, it.y, it.z,
                        it.mission_type))
                elif kind == "MISSION_ACK":
                    result = m.type
            if result is not None:
                break
        if result != mavlink.MAV_MISSION_ACCEPTED:
            raise RuntimeError(f"traffic drone {vs}: mission upload answered {result}")
        if not self.armed:
            self._command(now, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
        self._command(now, mavlink.MAV_CMD_DO_SET_MODE,
                      mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, MAIN_AUTO, SUB_AUTO_MISSION)
        assert self._end is not None
        self._end.close()  # the navigator flies it from here
        self._next_setpoint = math.inf

    def _random_step(self) -> None:
        assert self.spec.region is not None
        (x0, x1), (y0, y1) = self.spec.region
        r = self.spec.step_m * math.sqrt(self.rng.uniform())
        a = self.rng.uniform(-math.pi, math.pi)
        self.target[0] = min(max(self.target[0] + r * math.cos(a), x0), x1)
        self.target[1] = min(max(self.target[1] + r * math.sin(a), y0), y1)

    def _cruise(self, dt: float) -> None:
        assert self.spec.region is not None
        (x0, x1), (y0, y1) = self.spec.region
        cx, cy = self._course
        nx = self.target[0] + cx * self.spec.speed_m_s * dt
        ny = self.target[1] + cy * self.spec.speed_m_s * dt
        if not x0 <= nx <= x1:
            cx = -cx
        if not y0 <= ny <= y1:
            cy = -cy
        self._course = (cx, cy)
        self.target[0] = min(max(self.target[0] + cx * self.spec.speed_m_s * dt, x0), x1)
        self.target[1] = min(max(self.target[1] + cy * self.spec.speed_m_s * dt, y0), y1)
        v = self.spec.speed_m_s
        self.velocity = (cx * v, cy * v, 0.0)

    def _follow(self, dt: float) -> None:
        path = self.spec.path
        goal = path[self._waypoint]
        gn, ge, gd = goal[0], goal[1], -goal[2]
        d = [gn - self.target[0], ge - self.target[1], gd - self.target[2]]
        dist = math.sqrt(sum(x * x for x in d))
        step = self.spec.speed_m_s * dt
        if dist <= step:
            self.target = [gn, ge, gd]
            self._waypoint = (self._waypoint + 1) % len(path)
            self.velocity = (0.0, 0.0, 0.0)
            return
        u = [x / dist for x in d]
        self.target = [self.target[i] + u[i] * step for i in range(3)]
        v = self.spec.speed_m_s
        self.velocity = (u[0] * v, u[1] * v, u[2] * v)
