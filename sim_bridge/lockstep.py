"""Lockstep simulation of one or many vehicles on one clock.

Each vehicle is a JSBSim F450 with its own autopilot. ``LockstepSim.step()`` advances every
vehicle by one physics step: each autopilot writes its ESC commands from the state at the start
of the step, then each FDM integrates. No wall clock is read anywhere: same configuration, same
seed and same commands give the same trajectory, bit for bit.

``advance(n)`` is ``n`` calls of ``step()`` with the same result to the bit, faster: with the
compiled inner loop, the outer steps run in Python at their ticks and every stretch of frames
between them runs in C (inner loops, ESC writes, JSBSim) in one call.

Each vehicle carries a battery (``sim_bridge.battery``) that every frame drains by the current
of that frame's ESC commands: ``step()`` adds it in Python after the FDMs ran, a C stretch in
its frame loop, in the same order with the same arithmetic, so the charge drawn is the same to
the bit whichever path advanced the frames (the C counter starts from the battery's value and
is read back after every stretch).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from autopilot_emulator import compiled
from autopilot_emulator.autopilot import Autopilot
from autopilot_emulator.commander import VehicleEstimate
from autopilot_emulator.params import Parameters
from sim_bridge.airframe import AirframeConfig, F450Airframe
from sim_bridge.battery import Battery, BatteryConfig, PowerModule
from sim_bridge.sensors import SensorProfile, SensorSuite, estimator_tuning, sensor_profile
from sim_bridge.stepping import Cadence, first_due_step


@dataclass
class Vehicle:
    """One drone: airframe, battery and the autopilot that flies it."""

    sysid: int
    airframe: F450Airframe
    autopilot: Autopilot
    battery: Battery

    @property
    def commander(self):  # noqa: ANN201 - convenience accessor
        return self.autopilot.commander


class LockstepSim:
    """Vehicles stepped together at one physics rate."""

    def __init__(self, physics_hz: float = 250.0, position_hz: float = 50.0,
                 seed: int = 0, inner_loop: str = "auto") -> None:
        self.physics_hz = physics_hz
        self.inner_loop = inner_loop
        """Autopilot inner-loop backend of the vehicles (``Autopilot``'s ``inner_loop``)."""
        self.position_hz = position_hz
        self.dt = 1.0 / physics_hz
        self.seed = seed
        """Seed of this simulation; random sources (traffic, turbulence) derive from it."""
        self.vehicles: list[Vehicle] = []
        self.steps = 0
        self._loops: tuple | None = None  # type: ignore[type-arg]
        self._fast: bool | None = None
        self._fast_ticks = True

    @property
    def fast_ticks(self) -> bool:
        """With the compiled loop, OFFBOARD position-loop ticks run in C too
        (``Autopilot.enable_fast_tick``); False keeps them in Python (the reference)."""
        return self._fast_ticks

    @fast_ticks.setter
    def fast_ticks(self, on: bool) -> None:
        self._fast_ticks = bool(on)
        for v in self.vehicles:
            v.autopilot.disable_fast_tick()
        self._fast = None  # advance() binds anew

    @property
    def time_s(self) -> float:
        return self.steps * self.dt

    def add_vehicle(
        self,
        config: AirframeConfig | None = None,
        params: dict[str, float] | None = None,
        sysid: int | None = None,
        airborne: bool = False,
        battery_soc: float = 1.0,
        sensors: str | SensorProfile | dict[str, Any] | None = None,
    ) -> Vehicle:
        """Add an F450 at the configured start: on its gear, or with ``airborne`` (and
        ``start_alt_m`` > 0) already flying and holding position there. Its battery is the
        pack the BAT1_* and SIM_BAT_* parameters describe, charged to ``battery_soc`` (0..1;
        a simulator facility, like ``airborne``). ``sensors``: the profile its autopilot
        flies on (``sim_bridge.sensors.sensor_profile``; default ``ideal``, the truth), seeded
        from this simulation's seed and the sysid."""
        if self.steps:
            raise RuntimeError("vehicles must be added before the first step")
        cfg = replace(config or AirframeConfig(), physics_hz=self.physics_hz)
        sysid = sysid if sysid is not None else len(self.vehicles) + 1
        profile = sensor_profile(sensors)
        prm = Parameters({"MAV_SYS_ID": sysid, **estimator_tuning(profile), **(params or {})})
        battery = Battery(BatteryConfig.from_params(prm.values, battery_soc), self.dt)
        airframe = F450Airframe(cfg)
        ap = Autopilot(prm, self.physics_hz, self.position_hz, cfg.origin,
                       inner_loop=self.inner_loop)
        if not profile.truth:
            seed = int(np.random.SeedSequence([self.seed, sysid, 0x5E4]).generate_state(1)[0])
            ap.attach_sensors(SensorSuite(profile, ap.position_dt, seed))
        ap.attach_power_module(PowerModule(battery, airframe))
        if ap._c is not None:
            ap._c.configure_battery(battery.counter_config())
        vehicle = Vehicle(sysid, airframe, ap, battery)
        self._fast = None  # advance() binds the vehicles anew
        if airborne:
            if cfg.start_alt_m <= 0.0:
                raise ValueError("an airborne start needs start_alt_m > 0")
            ap.commander.spawn_airborne(0.0, VehicleEstimate(
                (cfg.start_north_m, cfg.start_east_m, -cfg.start_alt_m), (0.0, 0.0, 0.0),
                0.0, 0.0, cfg.start_yaw_rad))
        self.vehicles.append(vehicle)
        return vehicle

    def step(self) -> None:
        """Advance every vehicle by one physics step."""
        for v in self.vehicles:
            v.autopilot.step(v.airframe)
        for v in self.vehicles:
            v.airframe.step()
        for v in self.vehicles:
            v.battery.frame(v.airframe.motor_commands)
        self.steps += 1

    def _bind(self) -> bool:
        """Whether ``advance`` can run frames in C: every autopilot on the compiled loop."""
        if self._fast is not None and any(v.airframe.rebind for v in self.vehicles):
            self._fast = None  # a motor failed: bind the new ESC writers
        if self._fast is None:
            for v in self.vehicles:
                v.airframe.rebind = False
            loops = [v.autopilot._c for v in self.vehicles]
            self._fast = bool(loops) and all(c is not None for c in loops)
            if self._fast:
                for v in self.vehicles:
                    af = v.airframe
                    v.autopilot._c.bind(  # type: ignore[union-attr]
                        (af._get_p, af._get_q, af._get_r, af._get_phi, af._get_theta,
                         af._get_psi, af._get_lat, af._get_lon, af._get_hagl, af._get_vn,
                         af._get_ve, af._get_vd, af._get_wow), tuple(af._esc), af._run)
                    if self._fast_ticks:
                        v.autopilot.enable_fast_tick(af)
                self._loops = tuple(loops)
        return self._fast

    def advance(self, n: int, stop_after_python_tick: bool = False) -> int:
        """Advance ``n`` physics steps: exactly ``n`` calls of ``step()``. Returns the steps
        advanced: ``n``, or with ``stop_after_python_tick`` fewer when a position-loop tick
        ran in Python: the call then ends one step after it, for a caller that polls its link
        or checks events after such a tick (it may have queued messages, crashed, landed)."""
        if not self._bind():
            ap0 = self.vehicles[0].autopilot if self.vehicles else None
            for k in range(n):
                tick = ap0 is not None and ap0._tick % ap0._div == 0
                self.step()
                if tick and stop_after_python_tick:
                    return k + 1
            return n
        vehicles = self.vehicles
        loops = self._loops
        module = compiled.load()
        assert module is not None
        c_advance = module.advance
        done = 0
        while n > 0:
            if self._fast_ticks and all(v.autopilot.fast_begin() for v in vehicles):
                for v in vehicles:
                    c = v.autopilot._c
                    c.set_mode(-1.0, False)  # type: ignore[union-attr]
                    c.battery_drawn = v.battery.drawn_as  # type: ignore[union-attr]
                k = module.advance_fast(loops, n, self.steps, self.steps, self.dt,
                                        vehicles[0].autopilot._div)
                for v in vehicles:
                    v.autopilot.fast_end()
                self._close_stretch(k)
                n -= k
                done += k
                if n == 0:
                    break
            python_tick = False
            ticks = []
            for v in vehicles:
                ap = v.autopilot
                af = v.airframe
                if ap._tick % ap._div == 0:
                    python_tick |= not ap.begin_tick(af)
                ticks.append(Cadence(self.steps + ap.frames_to_outer, ap._div))
                fixed = ap.fixed_esc
                ap._c.set_mode(-1.0 if fixed is None else fixed,  # type: ignore[union-attr]
                               af.crashed is not None)
                ap._c.battery_drawn = v.battery.drawn_as  # type: ignore[union-attr]
            # The stretch runs up to the next position-loop tick of any vehicle (each one's
            # ticks a due source, as links and events are to the env and the bridge).
            k = 1 if python_tick and stop_after_python_tick else \
                first_due_step(ticks, self.steps + 1, self.steps + n, self.dt) - self.steps
            c_advance(loops, k, self.steps)
            self._close_stretch(k)
            n -= k
            done += k
            if python_tick and stop_after_python_tick:
                break
        return done

    def _close_stretch(self, k: int) -> None:
        """The bookkeeping after ``k`` frames run in C: tick counters, the ESC commands each
        airframe last got, the airframes' (not frozen) and the simulation's step counts."""
        for v in self.vehicles:
            ap = v.autopilot
            af = v.airframe
            ap.end_frames(k)
            fixed = ap.fixed_esc
            af.motor_commands = (ap._c.esc if fixed is None  # type: ignore[union-attr]
                                 else (fixed, fixed, fixed, fixed))
            v.battery.drawn_as = ap._c.battery_drawn  # type: ignore[union-attr]
            if af.crashed is None:
                af.steps += k
                af.time_s = af.steps * af.dt
        self.steps += k

    def run(self, seconds: float, every_step: Callable[[], None] | None = None) -> None:
        """Advance by ``seconds`` of simulated time (rounded to whole physics steps)."""
        n = int(round(seconds * self.physics_hz))
        step = self.step
        if every_step is None:
            self.advance(n)
        else:
            for _ in range(n):
                every_step()
                step()

    def run_until(self, condition: Callable[[], bool], timeout_s: float) -> bool:
        """Step until condition() holds (checked every step) or timeout; returns condition."""
        n = int(round(timeout_s * self.physics_hz))
        for _ in range(n):
            if condition():
                return True
            self.step()
        return condition()
