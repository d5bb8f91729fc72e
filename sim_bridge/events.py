"""Collisions, geofence, ground impact and catch detection.

Checked on the vehicles' true states (the world's, not an autopilot's estimate):

- drone vs static mesh: distance from the CG to the nearest collidable surface below the
  F450 radius (``DRONE_RADIUS_M``), category of that surface (house, tree, car, pole, cable);
- drone vs drone: centre distance below twice the radius, category ``drone``; it is
  *innocent* for the learner when the other drone was outside the learner's camera view;
- ground: the airframe's crash detector (hard impact, flip) or touching the ground while
  the scenario expects flight, category ``ground``;
- geofence: beyond any of the six walls, category ``geofence``;
- catch: the learner's centre within ``catch_radius_m`` of the target's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sim_bridge.camera import PinholeCamera
from sim_bridge.frames import quat_from_euler
from sim_bridge.lockstep import Vehicle
from sim_bridge.world import DRONE_RADIUS_M, World


@dataclass(frozen=True)
class Event:
    """Something that ends or marks an episode."""

    kind: str
    """collision, geofence, catch."""
    category: str
    """house, tree, car, pole, cable, drone, ground, geofence, or target (for a catch)."""
    sysid: int
    """The drone it happened to."""
    position_ned: tuple[float, float, float]
    time_s: float
    other_sysid: int | None = None
    innocent: bool = False
    """A drone collision the learner could not see coming (other drone outside its view)."""
    detail: str = ""


MAX_ACCEL_M_S2 = 80.0
"""Upper bound on any drone's acceleration, used to skip obstacle-distance queries while a
drone provably cannot have reached an obstacle since the last query. The F450's four motors
at full command give 54.5 N (39 m/s^2 on 1.4 kg, less with airspeed); with gravity that is
under 49 m/s^2, and the bound doubles it for drag and gusts."""


def reach_time_s(gap_m: float, speed_m_s: float, accel_m_s2: float = MAX_ACCEL_M_S2) -> float:
    """Shortest time in which a body at ``speed_m_s`` accelerating at most ``accel_m_s2`` can
    cover ``gap_m``: the positive root of v t + a t^2 / 2 = gap."""
    if gap_m <= 0.0:
        return 0.0
    return 2.0 * gap_m / (speed_m_s + math.sqrt(speed_m_s * speed_m_s + 2.0 * accel_m_s2 * gap_m))


GROUND_MARGIN_M = 1.0
"""The F450's gear cannot touch the ground while its CG is higher than this (the contact
points are 0.22 m from the CG in Gear.xml; the margin covers any attitude)."""


class EventMonitor:
    """Checks events, skipping what provably cannot have happened.

    Per drone it remembers until when no static obstacle can be within reach (``reach_time_s``
    of the gap at the last look, with the speed then); a look measures the gap to the nearest
    obstacle's bounding box, and only a drone within reach of a box gets the exact mesh
    query. After a check with no event it also bounds the time
    before *any* event can occur (the nearest obstacle, geofence wall, ground margin, other
    drone and catch radius, each covered at the speeds then plus the acceleration bound) and
    answers checks before then with no events, unless an airframe reports a crash.
    """

    def __init__(self, world: World) -> None:
        self.world = world
        self._safe_until: dict[int, float] = {}
        self._quiet_until = -math.inf
        self._quiet_key: tuple[object, ...] = ()
        """What the bound was computed for (drones, learner, target, catch radius)."""
        self.queries = 0
        """Exact mesh queries."""
        self.looks = 0
        """Checks that measured the gap to the obstacles (bounding boxes, then maybe mesh)."""
        self.skipped = 0
        """Checks answered by the bound alone."""

    def check(self, vehicles: list[Vehicle], learner: Vehicle, target: Vehicle | None,
              catch_radius_m: float, now: float, camera: PinholeCamera | None = None,
              expect_flight: bool = True, horizon_s: float = -math.inf) -> list[Event]:
        """All events of this instant, learner's first. ``horizon_s``: the caller's next
        check will not come before then, so where the bound ends sooner this one looks (and
        bounds afresh from now, measuring again every drone known clear of the obstacles only
        till before then) instead of answering from the bound: the same events, a bound that
        lasts."""
        key = _quiet_key(vehicles, learner, target, catch_radius_m)
        if (now < self._quiet_until and horizon_s <= self._quiet_until
                and key == self._quiet_key
                and all(v.airframe.crashed is None for v in vehicles)):
            self.skipped += 1
            return []
        world = self.world
        events: list[Event] = []
        pos = {}
        speed = {}
        for v in vehicles:
            n, e, d, vn, ve, vd = v.airframe.read_position_velocity()
            pos[v.sysid] = (n, e, d)
            speed[v.sysid] = math.sqrt(vn * vn + ve * ve + vd * vd)
        lp = pos[learner.sysid]
        if target is not None and math.dist(lp, pos[target.sysid]) <= catch_radius_m:
            events.append(Event("catch", "target", learner.sysid, lp, now, target.sysid))
        # Measured again: the drones no longer known clear of every obstacle, and (for a
        # caller that checks next at horizon_s) those known clear only till before then.
        until = max(now, horizon_s)
        due = [v for v in vehicles if until >= self._safe_until.get(v.sysid, -math.inf)]
        if due:
            self.looks += 1
            # The bounding boxes first: the mesh is queried only for a drone near one.
            bound = world.obstacle_distance_lower_bound(np.array([pos[v.sysid] for v in due]))
            near = []
            for v, b in zip(due, bound, strict=True):
                if b < DRONE_RADIUS_M:
                    near.append(v)
                else:
                    self._safe_until[v.sysid] = now + reach_time_s(
                        float(b) - DRONE_RADIUS_M, speed[v.sysid])
            if near:
                self.queries += 1
                dist, cats = world.nearest_obstacle(np.array([pos[v.sysid] for v in near]))
                for v, d, c in zip(near, dist, cats, strict=True):
                    if d < DRONE_RADIUS_M:
                        events.append(Event("collision", c, v.sysid, pos[v.sysid], now,
                                            detail=f"{d:.2f} m"))
                    else:
                        self._safe_until[v.sysid] = now + reach_time_s(
                            float(d) - DRONE_RADIUS_M, speed[v.sysid])
        for v in vehicles:
            p = pos[v.sysid]
            crash = v.airframe.crashed
            if crash is not None:
                events.append(Event("collision", "ground", v.sysid, p, now, detail=crash))
            elif expect_flight and v.airframe.on_ground() and v.autopilot.commander.took_off:
                events.append(Event("collision", "ground", v.sysid, p, now,
                                    detail="ground contact"))
            wall = world.geofence.violation(*p)
            if wall is not None:
                events.append(Event("geofence", "geofence", v.sysid, p, now, detail=wall))
        for i, a in enumerate(vehicles):
            for b in vehicles[i + 1:]:
                if math.dist(pos[a.sysid], pos[b.sysid]) >= 2.0 * DRONE_RADIUS_M:
                    continue
                if target is not None and {a.sysid, b.sysid} == {learner.sysid, target.sysid}:
                    continue  # touching the target is the catch
                for me, other in ((a, b), (b, a)):
                    innocent = False
                    if me is learner and camera is not None:
                        roll, pitch, yaw = learner.airframe.read_euler()
                        innocent = not camera.in_view(pos[other.sysid], lp,
                                                      quat_from_euler(roll, pitch, yaw))
                    events.append(Event("collision", "drone", me.sysid, pos[me.sysid], now,
                                        other.sysid, innocent))
        events.sort(key=lambda ev: ev.sysid != learner.sysid)
        self._quiet_key = key
        self._quiet_until = (-math.inf if events else
                             self._quiet_time(vehicles, learner, target, catch_radius_m, now,
                                              pos, speed))
        return events

    def quiet_until(self, vehicles: list[Vehicle], learner: Vehicle, target: Vehicle | None,
                    catch_radius_m: float) -> float:
        """The time before which ``check`` with these arguments answers [] without looking
        (-inf when it must look now)."""
        key = _quiet_key(vehicles, learner, target, catch_radius_m)
        if key != self._quiet_key or any(v.airframe.crashed is not None for v in vehicles):
            return -math.inf
        return self._quiet_until

    def _quiet_time(self, vehicles: list[Vehicle], learner: Vehicle, target: Vehicle | None,
                    catch_radius_m: float, now: float,
                    pos: dict[int, tuple[float, float, float]], speed: dict[int, float]
                    ) -> float:
        """The time before which no event can occur, from the states of this instant."""
        fence = self.world.geofence
        quiet = math.inf
        for v in vehicles:
            p = pos[v.sysid]
            walls = fence.distances(*p)
            gap = min(walls[:4])
            gap = min(gap, walls[5], -p[2] - GROUND_MARGIN_M)
            if fence.floor_alt_m > 0.0:
                gap = min(gap, walls[4])
            quiet = min(quiet, self._safe_until.get(v.sysid, now),
                        now + reach_time_s(gap, speed[v.sysid]))
        for i, a in enumerate(vehicles):
            for b in vehicles[i + 1:]:
                pair = {a.sysid, b.sysid}
                edge = (catch_radius_m if target is not None
                        and pair == {learner.sysid, target.sysid} else 2.0 * DRONE_RADIUS_M)
                gap = math.dist(pos[a.sysid], pos[b.sysid]) - edge
                quiet = min(quiet, now + reach_time_s(gap, speed[a.sysid] + speed[b.sysid],
                                                      2.0 * MAX_ACCEL_M_S2))
        return quiet


def _quiet_key(vehicles: list[Vehicle], learner: Vehicle, target: Vehicle | None,
               catch_radius_m: float) -> tuple[object, ...]:
    """What a no-event bound was computed for."""
    return (tuple(v.sysid for v in vehicles), learner.sysid,
            None if target is None else target.sysid, catch_radius_m)
