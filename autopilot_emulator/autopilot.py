"""One autopilot instance: commander + control cascade + mixer, scheduled like PX4.

``Autopilot.step(io)`` runs once per physics step, before the airframe advances: every
``physics_hz / position_hz`` steps the commander and position/velocity controller run on the
latest navigation data; every ``physics_hz / attitude_hz`` steps the attitude controller; every
step the rate controller and the mixer, and the four ESC commands are written. The defaults
(250 / 125 / 50 Hz) keep PX4's ordering of loop rates (rate 400, attitude ~250, position ~100
Hz on a Pixhawk) at the rates a 250 Hz physics step affords in Python; profiling showed the
attitude step is the costliest part of the inner loop. Nothing here knows JSBSim: ``io`` is
any object with the ``VehicleIO`` methods.

The inner loop (attitude, rate, mixer) runs in one of two backends with bit-identical results:
``compiled`` (``inner_loop.c``, a CPython extension built on first use) or ``python`` (the
reference classes in control.py and mixer.py). ``inner_loop="auto"`` takes the compiled one
where a C compiler works and otherwise warns once and runs Python; the environment variable
``COUNTERDRONE_INNER_LOOP`` (``compiled`` / ``python``) overrides ``auto``. On the compiled
backend the position controller runs in C too, and once ``enable_fast_tick`` binds an airframe,
so does the whole position-loop tick of a vehicle flying OFFBOARD (``fast_begin``/``fast_end``
around the loop's compiled ticks); any tick that would do more than that path covers runs here
in Python, and both give the same flight to the bit (tests/test_inner_loop.py).
"""

from __future__ import annotations

import math
from typing import Any, Protocol

from autopilot_emulator import compiled
from autopilot_emulator.commander import Commander, VehicleEstimate
from autopilot_emulator.control import (
    AttitudeController,
    PositionController,
    RateController,
    thrust_to_attitude,
)
from autopilot_emulator.estimator import NavigationEstimator
from autopilot_emulator.messages import FRAME_BODY_NED, NavState, PositionTarget
from autopilot_emulator.mixer import QuadXMixer
from autopilot_emulator.params import Parameters
from sim_bridge import native
from sim_bridge.battery import BatteryReading
from sim_bridge.frames import (
    GeoOrigin,
    Quat,
    Vec3,
    quat_from_euler,
    quat_mul,
    wrap_pi,
)

INNER_LOOPS = ("auto", "compiled", "python")

NAN = float("nan")
ARMED_IDLE_ESC = 0.055
"""ESC command of armed, spinning-but-idle motors on the ground (PX4 DSHOT_MIN default)."""


class VehicleIO(Protocol):
    """What the autopilot reads from and writes to its vehicle."""

    time_s: float

    def read_rates(self) -> Vec3: ...
    def read_euler(self) -> Vec3: ...
    def read_position_velocity(self) -> tuple[float, float, float, float, float, float]: ...
    def set_motor_commands(self, u0: float, u1: float, u2: float, u3: float) -> None: ...
    def check_health(self) -> str | None: ...
    def health_and_state(self) -> tuple[str | None, tuple[float, float, float, float, float,
                                                          float], Vec3]: ...


class PowerModule(Protocol):
    """The vehicle's battery as the autopilot's power module sees it."""

    @property
    def drawn_as(self) -> float:
        """Charge drawn so far, A s (the counter compiled frames keep)."""

    failed: bool
    """A battery fault reads the pack empty (``sim_bridge.battery.PowerModule``)."""

    def read(self) -> BatteryReading: ...
    def drawn_at(self, remaining: float) -> float: ...


class Autopilot:
    """PX4-style multicopter autopilot for one vehicle."""

    def __init__(
        self,
        params: Parameters | None = None,
        physics_hz: float = 250.0,
        position_hz: float = 50.0,
        origin: GeoOrigin | None = None,
        attitude_hz: float = 125.0,
        inner_loop: str = "auto",
    ) -> None:
        div = physics_hz / position_hz
        if position_hz < 50.0 or abs(div - round(div)) > 1e-9:
            raise ValueError(
                f"position_hz must be >= 50 and divide physics_hz ({physics_hz}), got "
                f"{position_hz}")
        att_div = physics_hz / attitude_hz
        if attitude_hz < position_hz or abs(att_div - round(att_div)) > 1e-9:
            raise ValueError(
                f"attitude_hz ({attitude_hz}) must divide physics_hz ({physics_hz}) and be at "
                f"least position_hz ({position_hz})")
        self._att_div = int(round(att_div))
        self.params = params or Parameters()
        self.physics_dt = 1.0 / physics_hz
        self.position_dt = 1.0 / position_hz
        self._div = int(round(div))
        self.commander = Commander(self.params, origin)
        self.pos_ctrl = PositionController(self.params, self.position_dt)
        self.att_ctrl = AttitudeController(self.params)
        self.rate_ctrl = RateController(self.params, self.physics_dt)
        self.mixer = QuadXMixer(self.params["THR_MDL_FAC"])
        self.params.subscribe(self._on_param)
        self._tick = 0
        self.q_sp: Quat = (1.0, 0.0, 0.0, 0.0)
        self.thrust = 0.0
        self.yawspeed = 0.0
        self.rates_sp: Vec3 = (0.0, 0.0, 0.0)
        self.torque: Vec3 = (0.0, 0.0, 0.0)
        self._fixed_esc: float | None = 0.0
        self.inner_loop = _choose_inner_loop(inner_loop)
        """The backend in use: ``compiled`` or ``python``."""
        self._c = (compiled.new_loop(self.physics_dt, self._att_div, self._gains(),
                                     compiled.position_gains(self.pos_ctrl))
                   if self.inner_loop == "compiled" else None)
        """The compiled loop (``_inner_loop.Loop``), None on the Python backend."""
        self._fast_io: Any = None
        """The airframe whose OFFBOARD ticks the compiled loop runs (``enable_fast_tick``)."""
        self._fast_sp: PositionTarget | None = None
        self._rates_direct = False
        """Body rates from the outer loop (a "rates" setpoint): the attitude step skipped."""
        self.last_setpoint: Any = None
        """The commander's setpoint of the last Python position-loop tick (telemetry)."""
        self.sensors: Any = None
        """The vehicle's ``SensorSuite`` (``attach_sensors``); None: it flies on truth."""
        self.estimator: NavigationEstimator | None = None
        """The navigation estimator fed by ``sensors``; None on truth."""

    def attach_sensors(self, sensors: Any) -> None:
        """Fly on ``sensors`` (a ``sim_bridge.sensors.SensorSuite`` sampled at the position-loop
        rate) through the navigation estimator instead of on the vehicle's true state: the
        commander, the position loop and the telemetry then read the estimate. On the compiled
        backend its OFFBOARD ticks without a GPS sample, a fusion or a sensor fault run in C
        (``_nav_begin``); the others run in Python."""
        if abs(sensors.tick_s - self.position_dt) > 1e-12:
            raise ValueError(f"sensors sampled every {sensors.tick_s} s, the position loop runs "
                             f"every {self.position_dt} s")
        self.sensors = sensors
        self.estimator = NavigationEstimator(self.params, self.position_dt)
        self._fast_sp = None

    def navigation_source(self, truth: Any) -> Any:
        """What telemetry reads as the vehicle's state: ``truth`` (the airframe) on truth,
        else the estimate (``EstimatedState``)."""
        return truth if self.estimator is None else EstimatedState(self, truth)

        self._power: PowerModule | None = None

    def attach_power_module(self, power: PowerModule) -> None:
        """Read the battery through ``power``: the commander gets its reading at every
        Python position-loop tick (its low-battery failsafes), telemetry on request."""
        self._power = power

    @property
    def power_module(self) -> PowerModule | None:
        """The power module the autopilot reads its battery through (None without one)."""
        return self._power

    def read_power(self) -> BatteryReading | None:
        """The power module's reading now; None without one."""
        return self._power.read() if self._power is not None else None

    def _battery_limit(self) -> float:
        """The charge counter value from which a compiled tick declines (inf: never)."""
        power = self._power
        if power is None:
            return math.inf
        if power.failed:
            return -math.inf  # a faulted gauge: every tick in Python, which reads it
        watch = self.commander.battery_watch()
        if watch == math.inf:
            return -math.inf
        if watch == -math.inf:
            return math.inf
        return power.drawn_at(watch)

    def _on_param(self, name: str, value: float) -> None:
        self.pos_ctrl.configure(self.params)
        self.att_ctrl.configure(self.params)
        self.rate_ctrl.configure(self.params)
        self.mixer.set_thrust_model(self.params["THR_MDL_FAC"])
        if self._c is not None:
            self._c.configure(self._gains())
            self._c.configure_position(compiled.position_gains(self.pos_ctrl))
            if self._fast_io is not None:
                self._configure_offboard()

    def enable_fast_tick(self, airframe: Any) -> None:
        """Let the compiled loop run the OFFBOARD position-loop ticks of ``airframe`` (an
        ``F450Airframe`` whose FDM getters the loop is bound to): health check, estimate,
        the commander's OFFBOARD update and the position loop in one C call, the same
        arithmetic as the Python path (``tests/test_inner_loop.py``). Any tick that would do
        more (a crash, a lost stream, landing) runs in Python."""
        if self._c is None:
            raise RuntimeError("the fast tick needs the compiled inner loop")
        self._fast_io = airframe
        self._fast_sp = None
        self._configure_offboard()

    def disable_fast_tick(self) -> None:
        """Every position-loop tick in Python again."""
        self._fast_io = None
        self._fast_sp = None

    def _configure_offboard(self) -> None:
        af, p = self._fast_io, self.params
        assert self._c is not None
        self._c.configure_offboard(
            af.compiled_consts(),
            (p["COM_OF_LOSS_T"], p["MPC_XY_VEL_MAX"], p["MPC_Z_VEL_MAX_UP"],
             p["MPC_Z_VEL_MAX_DN"], math.radians(p["MC_YAWRATE_MAX"]), p["LNDMC_Z_VEL_MAX"],
             p["LNDMC_XY_VEL_MAX"], p["MPC_THR_HOVER"], p["MPC_THR_MIN"], self.position_dt),
            compiled.offboard_rules(), compiled.TYPE_MASK_BITS)

    def _gains(self) -> tuple[float, ...]:
        return compiled.gains(self.rate_ctrl, self.att_ctrl, self.mixer)

    @property
    def mixer_faults(self) -> int:
        """Mixes refused for a NaN input (motors stopped), either backend."""
        return self._c.faults if self._c is not None else self.mixer.faults  # type: ignore[no-any-return]

    def step(self, io: VehicleIO) -> None:
        """One physics-rate control step: write the ESC commands for the coming step."""
        tick = self._tick
        self._tick = tick + 1
        if tick % self._div == 0:
            self._outer(io)
        fixed = self._fixed_esc
        if fixed is not None:
            io.set_motor_commands(fixed, fixed, fixed, fixed)
            return
        c = self._c
        if c is not None:
            if tick % self._att_div == 0:
                e = c.step_attitude_rate(*io.read_euler(), *io.read_rates())
            else:
                e = c.step_rate(*io.read_rates())
            io.set_motor_commands(*e)
            return
        if tick % self._att_div == 0 and not self._rates_direct:
            phi, theta, psi = io.read_euler()
            q = quat_from_euler(phi, theta, psi)
            self.rates_sp = self.att_ctrl.update(q, self.q_sp, self.yawspeed)
        rsp = self.rates_sp
        mixer = self.mixer
        self.torque = tq = self.rate_ctrl.update(
            io.read_rates(), rsp, mixer.sat_pos, mixer.sat_neg, self.commander.landed)
        io.set_motor_commands(*mixer.mix(self.thrust, tq[0], tq[1], tq[2]))

    def begin_tick(self, io: VehicleIO) -> bool:
        """The outer step now (a position-loop tick is due), for a caller that runs the inner
        loop of the coming frames itself (``LockstepSim.advance``) and then calls
        ``end_frames``; True when it ran compiled, or (a vehicle on sensors, whose ticks are
        all Python) when it changed nothing a poller must see: no mode, arming, landed,
        crash or failsafe change and no STATUSTEXT queued, as a compiled tick would."""
        if self.estimator is None:
            return self._outer(io)
        cmd = self.commander
        before = (cmd.nav_state, cmd.armed, cmd.landed, cmd.crashed, cmd.failsafe,
                  len(cmd.statustext), self._fixed_esc)
        self._outer(io)
        return before == (cmd.nav_state, cmd.armed, cmd.landed, cmd.crashed, cmd.failsafe,
                          len(cmd.statustext), self._fixed_esc)

    def end_frames(self, frames: int) -> None:
        self._tick += frames

    @property
    def frames_to_outer(self) -> int:
        """Frames from now up to (not including) the next outer step after this one."""
        return self._div - self._tick % self._div

    def _outer(self, io: VehicleIO) -> bool:
        """Position-rate step: health, commander, position/velocity control. True when the
        compiled OFFBOARD tick ran it."""
        cmd = self.commander
        now = io.time_s
        if io is self._fast_io and self._fast_tick(now):
            return True
        if self._power is not None:
            cmd.battery = self._power.read()
        crash, (n, e, d, vn, ve, vd), (roll, pitch, yaw) = io.health_and_state()
        if crash is not None:
            cmd.on_crash(crash, now)
        yaw = wrap_pi(yaw)
        ekf = self.estimator
        yaw_err = 0.0
        if ekf is None:
            est = VehicleEstimate((n, e, d), (vn, ve, vd), roll, pitch, yaw)
        else:
            self.sensors.sample(now, (n, e, d), (vn, ve, vd), (roll, pitch, yaw),
                                io.read_rates())
            ekf.step(now, self.sensors, roll, pitch)
            st = ekf.status
            true_yaw = yaw
            n, e, d, vn, ve, vd = ekf.position_velocity()
            yaw = ekf.yaw
            # The attitude loop holds the attitude it believes: the true attitude, turned by
            # the heading error (its setpoints below are turned back by it).
            yaw_err = wrap_pi(yaw - true_yaw)
            est = VehicleEstimate((n, e, d), (vn, ve, vd), roll, pitch, yaw,
                                  st.horizontal_valid and ekf.initialised,
                                  st.vertical_valid and ekf.initialised)
        sp = cmd.update(now, self.position_dt, est)
        self.last_setpoint = sp
        kind = sp.kind
        if kind == "off" or kind == "idle":
            self._fixed_esc = 0.0 if kind == "off" else ARMED_IDLE_ESC
            self.pos_ctrl.reset()
            self.rate_ctrl.reset()
            self.thrust = cmd.thrust_sp = 0.0
            if self._c is not None:
                self._c.reset_rate()
                self._c.reset_position()
            return False
        self._fixed_esc = None
        yaw_sp = yaw if math.isnan(sp.yaw) else sp.yaw
        self.yawspeed = sp.yawspeed
        c = self._c
        self._rates_direct = kind == "rates"
        if kind == "rates":
            lim = self.att_ctrl.rate_lim
            r = sp.rates
            self.rates_sp = (min(max(r[0], -lim[0]), lim[0]), min(max(r[1], -lim[1]), lim[1]),
                             min(max(r[2], -lim[2]), lim[2]))
            self.thrust = sp.thrust
            self.yawspeed = 0.0
            if c is not None:
                c.set_rates(r[0], r[1], r[2], self.thrust, cmd.landed)
        elif kind == "attitude":
            self.q_sp = qs = quat_from_euler(sp.roll, sp.pitch, yaw_sp - yaw_err)
            self.thrust = sp.thrust
            if c is not None:
                c.set_setpoint(qs[0], qs[1], qs[2], qs[3], self.thrust, self.yawspeed,
                               cmd.landed)
        elif c is not None:
            # Position loop, thrust to attitude and the inner setpoint in one C call.
            p, v, a = sp.pos, sp.vel, sp.acc
            tilt = sp.tilt_max
            q0, q1, q2, q3, self.thrust = c.position(
                n, e, d, vn, ve, vd, p[0], p[1], p[2], v[0], v[1], v[2], a[0], a[1], a[2],
                NAN if tilt is None else tilt, yaw_sp, self.yawspeed, cmd.landed)
            self.q_sp = (q0, q1, q2, q3)
            if yaw_err != 0.0:
                self.q_sp = q0, q1, q2, q3 = _turn_yaw(self.q_sp, -yaw_err)
                c.set_setpoint(q0, q1, q2, q3, self.thrust, self.yawspeed, cmd.landed)
        else:
            thr = self.pos_ctrl.update((n, e, d), (vn, ve, vd), sp.pos, sp.vel, sp.acc,
                                       sp.tilt_max)
            self.q_sp, self.thrust = thrust_to_attitude(thr, yaw_sp)
            if yaw_err != 0.0:
                self.q_sp = _turn_yaw(self.q_sp, -yaw_err)
        cmd.thrust_sp = self.thrust
        return False

    def fast_begin(self) -> bool:
        """Ready the compiled loop to run this vehicle's OFFBOARD ticks (``advance_fast`` or
        one ``offboard_tick``): True when the vehicle is in the state those ticks cover
        (armed, airborne, OFFBOARD with a setpoint, nothing crashed), with its commander's
        and airframe's tick state handed over; False: its ticks run in Python."""
        af = self._fast_io
        cmd = self.commander
        if (af is None or self._fixed_esc is not None
                or cmd.nav_state is not NavState.OFFBOARD or not cmd.armed or cmd.landed
                or cmd.crashed is not None or af.crashed is not None
                or cmd.needs_python_tick):
            return False  # (fixed ESC: off or idle since the last tick, till the next)
        if self.estimator is not None and not self._nav_begin():
            return False
        sp = cmd._offboard_sp
        if sp is None:
            return False
        c = self._c
        assert c is not None
        if sp is not self._fast_sp:
            c.set_offboard(sp.type_mask, sp.frame == FRAME_BODY_NED,
                           (sp.x, sp.y, sp.z, sp.vx, sp.vy, sp.vz, sp.afx, sp.afy, sp.afz,
                            sp.yaw, sp.yaw_rate))
            self._fast_sp = sp
        c.fast_begin(cmd._offboard_time, cmd._yaw_sp, af._was_on_ground, af._air_speed,
                     cmd.thrust_sp)
        power = self._power
        if power is not None:
            c.battery_drawn = power.drawn_as
            c.battery_limit = self._battery_limit()
        return True

    def fast_end(self) -> int:
        """Take back the state of the compiled ticks run since ``fast_begin`` (the last one's
        results, as the Python tick leaves them); returns how many ran."""
        c = self._c
        assert c is not None
        (ticks, now, yaw_sp, yawspeed, on_ground, air_speed, thrust, q0, q1, q2, q3,
         n, e, d, vn, ve, vd, roll, pitch, yaw) = c.fast_state()
        if not ticks:
            return 0
        if self.estimator is not None:
            self._nav_end(now)
        cmd = self.commander
        af = self._fast_io
        cmd._yaw_sp = yaw_sp
        self.yawspeed = yawspeed
        af._was_on_ground = on_ground
        af._air_speed = air_speed
        cmd._now = now
        cmd.est = VehicleEstimate((n, e, d), (vn, ve, vd), roll, pitch, yaw)
        cmd._climb_intent = True
        cmd._landed_timer = 0.0
        self.thrust = cmd.thrust_sp = thrust
        self.q_sp = (q0, q1, q2, q3)
        self._fixed_esc = None
        self._rates_direct = False
        return int(ticks)

    def _nav_begin(self) -> bool:
        """Hand a vehicle on sensors to the compiled tick (``Nav`` in inner_loop.c): its
        sensors and the estimator's prediction run there on the ticks without a GPS sample
        or a fusion; False where it cannot (a sensor fault, the estimator not started)."""
        s, ekf, c = self.sensors, self.estimator, self._c
        assert ekf is not None and c is not None
        if not ekf.initialised or not s.compiled_ok:
            return False
        s.compiled_noise()
        sstate, shist = s.compiled_state()
        estate, ehist = ekf.compiled_state()
        c.nav_begin(s.compiled_consts() + ekf.compiled_consts(), sstate + estate, shist, ehist,
                    s._noise_arr)
        return True

    def _nav_end(self, now: float) -> None:
        """Take back the sensors' and the estimator's state after compiled ticks."""
        s, ekf, c = self.sensors, self.estimator, self._c
        assert ekf is not None and c is not None
        state, shist, ehist = c.nav_state()
        mag_before = s.samples["mag"]
        s.load_compiled(state[:24], shist)
        ekf.load_compiled(state[24:], ehist, now,
                          s.last_mag_gauss if s.samples["mag"] != mag_before else None)

    def _fast_tick(self, now: float) -> bool:
        """This tick compiled; False where it is left to Python."""
        if not self.fast_begin():
            return False
        assert self._c is not None
        if not self._c.offboard_tick(now):
            return False
        self.fast_end()
        return True

    @property
    def fixed_esc(self) -> float | None:
        """The ESC command every motor gets while off or idle; None while controlled."""
        return self._fixed_esc


def _turn_yaw(q: Quat, angle: float) -> Quat:
    """``q`` turned by ``angle`` about the NED down axis (applied on the world side)."""
    h = 0.5 * angle
    return quat_mul((math.cos(h), 0.0, 0.0, math.sin(h)), q)


class EstimatedState:
    """The vehicle's state as its autopilot knows it, read like an airframe (telemetry):
    position and velocity from the estimator, heading estimated, roll, pitch and body rates
    as the attitude loop flies on them."""

    def __init__(self, autopilot: Autopilot, truth: Any) -> None:
        self.autopilot = autopilot
        self.truth = truth

    def read_rates(self) -> Vec3:
        return self.truth.read_rates()  # type: ignore[no-any-return]

    def read_euler(self) -> Vec3:
        roll, pitch, _ = self.truth.read_euler()
        ekf = self.autopilot.estimator
        assert ekf is not None
        return roll, pitch, ekf.yaw

    def read_position_velocity(self) -> tuple[float, float, float, float, float, float]:
        ekf = self.autopilot.estimator
        assert ekf is not None
        return ekf.position_velocity()


def _choose_inner_loop(choice: str) -> str:
    """Resolve ``auto`` (and the environment override) to an available backend."""
    return native.choose_backend(
        choice, INNER_LOOPS, "inner_loop", "COUNTERDRONE_INNER_LOOP", compiled.available,
        compiled.unavailable_reason, "compiled inner loop",
        "running the Python reference, several times slower")
