"""Lockstep simulation of one or many vehicles on one clock.

Each vehicle is a JSBSim F450 with its own autopilot. ``LockstepSim.step()`` advances every
vehicle by one physics step: each autopilot writes its ESC commands from the state at the start
of the step, then each FDM integrates. No wall clock is read anywhere: same configuration, same
seed and same commands give the same trajectory, bit for bit.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace

from autopilot_emulator.autopilot import Autopilot
from autopilot_emulator.commander import VehicleEstimate
from autopilot_emulator.params import Parameters
from sim_bridge.airframe import AirframeConfig, F450Airframe


@dataclass
class Vehicle:
    """One drone: airframe and the autopilot that flies it."""

    sysid: int
    airframe: F450Airframe
    autopilot: Autopilot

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

    @property
    def time_s(self) -> float:
        return self.steps * self.dt

    def add_vehicle(
        self,
        config: AirframeConfig | None = None,
        params: dict[str, float] | None = None,
        sysid: int | None = None,
        airborne: bool = False,
    ) -> Vehicle:
        """Add an F450 at the configured start: on its gear, or with ``airborne`` (and
        ``start_alt_m`` > 0) already flying and holding position there."""
        if self.steps:
            raise RuntimeError("vehicles must be added before the first step")
        cfg = replace(config or AirframeConfig(), physics_hz=self.physics_hz)
        sysid = sysid if sysid is not None else len(self.vehicles) + 1
        prm = Parameters({"MAV_SYS_ID": sysid, **(params or {})})
        airframe = F450Airframe(cfg)
        ap = Autopilot(prm, self.physics_hz, self.position_hz, cfg.origin,
                       inner_loop=self.inner_loop)
        vehicle = Vehicle(sysid, airframe, ap)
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
        self.steps += 1

    def run(self, seconds: float, every_step: Callable[[], None] | None = None) -> None:
        """Advance by ``seconds`` of simulated time (rounded to whole physics steps)."""
        n = int(round(seconds * self.physics_hz))
        step = self.step
        if every_step is None:
            for _ in range(n):
                step()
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
