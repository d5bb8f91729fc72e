"""The F450 quadcopter of the jsbsim package, driven by four ESC commands.

The model is the jsbsim package's own F450 (``aircraft/F450``, DJI E305 motors with 9450
propellers: its mass, inertia, gear, propulsion and aerodynamics files, read from the installed
package). Two ways to load it:

- ``model="lean"`` (default): the package's model files, less the systems that do nothing for
  us: FlightControl.xml (the model's own pilot-input PIDs and mixer, whose output never reaches
  the motors: see below) and the IMU/baro/GPS sensor systems (noise models of sensors nobody
  reads; the autopilot's own sensors are sim_bridge.sensors). In their place one system
  declares the four ``fcs/cmdEsc*_nd`` inputs of the Effectors. Those three systems were half
  of the F450's cost per frame (16 -> 8 us on the dev machine); the flight is bit-identical (a
  test flies both). The derived folder is generated from the installed package once per
  machine (see ``lean_model_root``).
- ``model="packaged"``: the package's folder as shipped. Its FlightControl.xml is kept out of
  the loop: the Effectors system (``fcs/cmdEsc*_nd`` -> ``fcs/throttle-pos-norm[i]``) runs
  before the FlightControl channels within each frame, so a command written to
  ``fcs/cmdEsc*_nd`` before ``run()`` reaches the motors unchanged in that same frame, and the
  FCS's own mixer output, written back into ``fcs/cmdEsc*_nd`` afterwards, never does (we
  rewrite it every frame); its stability augmentation is disengaged (``fcs/ScasEngage`` = 0)
  and its pilot inputs held at zero, so its summers compute zero anyway.

``tests/test_airframe.py`` pins these facts. Motor order is PX4's quad X and JSBSim's engine
order alike: 0 front right (CCW), 1 aft left (CCW), 2 front left (CW), 3 aft right (CW).
"""

from __future__ import annotations

import ctypes
import hashlib
import math
import os
import shutil
import sys
import tempfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import jsbsim

from sim_bridge.cache import cache_dir
from sim_bridge.frames import (
    FT_TO_M,
    LBF_TO_N,
    M_TO_FT,
    GeoOrigin,
    Quat,
    Vec3,
    quat_from_euler,
    wrap_pi,
)

ESC_PROPERTIES = ("fcs/cmdEscFR_nd", "fcs/cmdEscAL_nd", "fcs/cmdEscFL_nd", "fcs/cmdEscAR_nd")
MOTOR_NAMES = ("front_right", "aft_left", "front_left", "aft_right")
REST_CG_HEIGHT_M = 0.1524
"""Height of the F450's centre of gravity above the ground when it starts on its gear (0.5 ft:
the gear contact points are 0.1524 m below the CG in Gear.xml)."""
WOW_CONTACT_MIN = 0.5
"""JSBSim's ``gear/wow`` above this: a gear contact point touches the ground (it reads 0 or
1); the airframe's and the compiled tick's one threshold."""


@dataclass(frozen=True)
class AirframeConfig:
    """How one F450 is simulated."""

    physics_hz: float = 250.0
    """Physics (and rate-loop) frequency, Hz; at least 250."""
    origin: GeoOrigin = GeoOrigin()
    """Geodetic origin of the local NED frame (on the ground)."""
    start_north_m: float = 0.0
    """Start position, north of the origin, m."""
    start_east_m: float = 0.0
    """Start position, east of the origin, m."""
    start_alt_m: float = 0.0
    """Start height of the CG above ground, m; 0 means resting on the gear."""
    start_yaw_rad: float = 0.0
    """Start heading, rad from north."""
    crash_speed_m_s: float = 3.0
    """Touchdown speed above which ground contact is a crash, m/s."""
    flip_tilt_deg: float = 100.0
    """Tilt from upright beyond which the vehicle counts as flipped, deg."""
    wind_ned_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Steady wind (the air's velocity) in NED, m/s (thesis limitation: it had none)."""
    turbulence_severity: int = 0
    """JSBSim MIL-F-8785C (Dryden) turbulence severity 0 (off) to 7; 3 light, 4 moderate, 6
    severe. Seeded by ``turbulence_seed``."""
    turbulence_seed: int = 0
    """Seed of JSBSim's turbulence generator (deterministic for the same seed)."""
    model: str = "lean"
    """``lean`` (the package's F450 less its unused FCS and sensor systems) or ``packaged``
    (the package's folder as shipped); both fly identically."""


@dataclass(frozen=True, slots=True)
class AirframeState:
    """Everything the FDM knows about one drone at one instant, SI units, NED/FRD."""

    time_s: float
    position_ned_m: Vec3
    velocity_ned_m_s: Vec3
    quaternion: Quat
    euler_rad: Vec3
    rates_frd_rad_s: Vec3
    specific_force_frd_m_s2: Vec3
    motor_commands: tuple[float, float, float, float]
    motor_rpm: tuple[float, float, float, float]
    on_ground: bool
    crashed: str | None


_LIBC = ctypes.CDLL(None)


@contextmanager
def quiet_stdio() -> Iterator[None]:
    """Silence JSBSim's loader: its C++ side prints to file descriptors 1 and 2, or, where the
    host has replaced them (pytest's capture), through Python's sys.stdout/sys.stderr."""
    sys.stdout.flush()
    sys.stderr.flush()
    saved = os.dup(1), os.dup(2)
    devnull = os.open(os.devnull, os.O_WRONLY)
    py_streams = sys.stdout, sys.stderr
    try:
        os.dup2(devnull, 1)
        os.dup2(devnull, 2)
        with open(os.devnull, "w") as sink:
            sys.stdout = sys.stderr = sink
            try:
                yield
            finally:
                sys.stdout, sys.stderr = py_streams
    finally:
        # C++ iostreams write through C stdio buffers: flush them while still silenced.
        _LIBC.fflush(None)
        os.dup2(saved[0], 1)
        os.dup2(saved[1], 2)
        for fd in (*saved, devnull):
            os.close(fd)


LEAN_DROPPED = (
    '<flight_control file="FlightControl.xml"/>',
    '<system file="SensorImu.xml"/>',
    '<system file="SensorBaro.xml"/>',
    '<system file="SensorGps.xml"/>',
)
"""The lines of the package's F450.xml the lean model leaves out."""
LEAN_ESC_SYSTEM = "CounterdroneEscInputs"
_ESC_DECLARATIONS = """<?xml version="1.0"?>
<!-- counterdrone: the four ESC commands, written by the autopilot before every frame. -->
<system name="CounterdroneEscInputs">
%s
</system>
"""
_lean_root: str | None = None


def lean_model_root() -> str:
    """JSBSim root folder holding the lean F450 (``aircraft/F450``), made once per machine.

    Derived from the installed package's F450 folder: the same files, F450.xml less the
    ``LEAN_DROPPED`` lines and with the ESC declarations in their place ahead of the Effectors.
    The folder name hashes the source files, so a jsbsim upgrade makes a new one; it is built
    in a scratch folder and renamed into place, so processes racing to build it are safe.
    Engines and systems still come from the package (set on each FDM).
    """
    global _lean_root
    if _lean_root is not None:
        return _lean_root
    src = os.path.join(jsbsim.get_default_root_dir(), "aircraft", "F450")
    digest = hashlib.sha256(jsbsim.__version__.encode())
    for name in sorted(os.listdir(src)):
        with open(os.path.join(src, name), "rb") as f:
            digest.update(name.encode() + f.read())
    cache = cache_dir()
    root = os.path.join(cache, f"counterdrone-f450-lean-{digest.hexdigest()[:16]}")
    if not os.path.isfile(os.path.join(root, "aircraft", "F450", "F450.xml")):
        scratch = tempfile.mkdtemp(prefix="counterdrone-f450-", dir=cache)
        dst = os.path.join(scratch, "aircraft", "F450")
        shutil.copytree(src, dst)
        with open(os.path.join(dst, "F450.xml")) as f:
            xml = f.read()
        for line in LEAN_DROPPED:
            if line not in xml:
                raise RuntimeError(f"the installed F450.xml has no {line!r}: cannot derive "
                                   "the lean model; use AirframeConfig(model='packaged')")
            xml = xml.replace(line, "")
        effectors = '<system file="Effectors.xml"/>'
        if effectors not in xml:
            raise RuntimeError("the installed F450.xml has no Effectors system")
        xml = xml.replace(effectors, f'<system file="{LEAN_ESC_SYSTEM}.xml"/>\n    {effectors}')
        with open(os.path.join(dst, "F450.xml"), "w") as f:
            f.write(xml)
        decl = "\n".join(f'  <property value="0.0">{p}</property>' for p in ESC_PROPERTIES)
        with open(os.path.join(dst, f"{LEAN_ESC_SYSTEM}.xml"), "w") as f:
            f.write(_ESC_DECLARATIONS % decl)
        try:
            os.rename(scratch, root)
        except OSError:  # another process got there first
            shutil.rmtree(scratch, ignore_errors=True)
    _lean_root = root
    return root


def _set_weather(fdm: jsbsim.FGFDMExec, cfg: AirframeConfig) -> None:
    """Steady wind and Dryden turbulence through JSBSim's own atmosphere model."""
    wn, we, wd = cfg.wind_ned_m_s
    if not all(math.isfinite(w) and abs(w) <= 30.0 for w in (wn, we, wd)):
        raise ValueError(f"wind_ned_m_s {cfg.wind_ned_m_s} must be finite and within 30 m/s")
    if not 0 <= cfg.turbulence_severity <= 7:
        raise ValueError(f"turbulence_severity must be 0..7, got {cfg.turbulence_severity}")
    fdm["atmosphere/wind-north-fps"] = wn * M_TO_FT
    fdm["atmosphere/wind-east-fps"] = we * M_TO_FT
    fdm["atmosphere/wind-down-fps"] = wd * M_TO_FT
    if cfg.turbulence_severity:
        fdm["simulation/randomseed"] = cfg.turbulence_seed
        fdm["atmosphere/turb-type"] = 3  # MIL-F-8785C, Dryden spectrum
        speed = math.sqrt(wn * wn + we * we) or 5.0
        fdm["atmosphere/turbulence/milspec/windspeed_at_20ft_AGL-fps"] = speed * M_TO_FT
        fdm["atmosphere/turbulence/milspec/severity"] = cfg.turbulence_severity


class F450Airframe:
    """One JSBSim F450 FDM; the only thing it obeys is ``set_motor_commands``."""

    def __init__(self, config: AirframeConfig | None = None) -> None:
        self.config = cfg = config or AirframeConfig()
        if cfg.physics_hz < 250.0:
            raise ValueError(f"physics_hz must be >= 250, got {cfg.physics_hz}")
        self.dt = 1.0 / cfg.physics_hz
        package_root = jsbsim.get_default_root_dir()
        if cfg.model == "lean":
            root = lean_model_root()
        elif cfg.model == "packaged":
            root = package_root
        else:
            raise ValueError(f"model must be 'lean' or 'packaged', got {cfg.model!r}")
        with quiet_stdio():
            fdm = jsbsim.FGFDMExec(root)
            fdm.set_debug_level(0)
            if root != package_root:
                fdm.set_engine_path(os.path.join(package_root, "engine"))
                fdm.set_systems_path(os.path.join(package_root, "systems"))
            if not fdm.load_model("F450"):
                raise RuntimeError("jsbsim could not load its F450 model")
            fdm.set_dt(self.dt)
            lat, lon, _ = cfg.origin.geodetic_from_ned(cfg.start_north_m, cfg.start_east_m, 0.0)
            fdm["ic/lat-geod-deg"] = lat
            fdm["ic/long-gc-deg"] = lon
            fdm["ic/terrain-elevation-ft"] = cfg.origin.alt_m * M_TO_FT
            fdm["ic/h-agl-ft"] = max(cfg.start_alt_m, REST_CG_HEIGHT_M) * M_TO_FT
            fdm["ic/psi-true-rad"] = cfg.start_yaw_rad
            fdm["ic/u-fps"] = fdm["ic/v-fps"] = fdm["ic/w-fps"] = 0.0
            if cfg.model == "packaged":
                # Disengage the model's own stability augmentation and zero its pilot inputs.
                for prop in ("fcs/ScasEngage", "fcs/throttle-cmd-norm", "fcs/aileron-cmd-norm",
                             "fcs/elevator-cmd-norm", "fcs/rudder-cmd-norm"):
                    fdm[prop] = 0.0
            if not fdm.run_ic():
                raise RuntimeError("jsbsim rejected the F450 initial conditions")
            _set_weather(fdm, cfg)
        self.fdm = fdm
        self._run = fdm.run
        pm = fdm.get_property_manager()

        def node(path: str) -> jsbsim.FGPropertyNode:
            found = pm.get_node(path)
            if found is None:
                raise RuntimeError(f"jsbsim F450 model has no property {path!r}")
            return found

        self._esc_nodes = [node(p) for p in ESC_PROPERTIES]
        self._esc: list[Callable[[float], Any]] = [n.set_double_value for n in self._esc_nodes]
        self.failed_motors: set[int] = set()
        """Motors that produce nothing whatever their ESC command (``fail_motor``)."""
        self.rebind = False
        """Set when the ESC writers changed: a compiled loop bound to the old ones rebinds."""
        self._get_p = node("velocities/p-rad_sec").get_double_value
        self._get_q = node("velocities/q-rad_sec").get_double_value
        self._get_r = node("velocities/r-rad_sec").get_double_value
        self._get_phi = node("attitude/phi-rad").get_double_value
        self._get_theta = node("attitude/theta-rad").get_double_value
        self._get_psi = node("attitude/psi-rad").get_double_value
        self._get_lat = node("position/lat-geod-rad").get_double_value
        self._get_lon = node("position/long-gc-rad").get_double_value
        self._get_hagl = node("position/h-agl-ft").get_double_value
        self._get_vn = node("velocities/v-north-fps").get_double_value
        self._get_ve = node("velocities/v-east-fps").get_double_value
        self._get_vd = node("velocities/v-down-fps").get_double_value
        self._get_wow = node("gear/wow").get_double_value
        self._get_f = [node(f"accelerations/a-pilot-{a}-ft_sec2").get_double_value for a in "xyz"]
        self._get_rpm = [
            node(f"propulsion/engine[{i}]/propeller-rpm").get_double_value for i in range(4)
        ]
        self._get_thrust = [
            node(f"propulsion/engine[{i}]/thrust-lbs").get_double_value for i in range(4)
        ]
        self.plane = cfg.origin.tangent_plane()
        """FDM position and velocity to local NED (``read_position_velocity``)."""
        self._ned = self.plane.ned
        self._crash_speed = cfg.crash_speed_m_s
        self._flip_cos = math.cos(math.radians(cfg.flip_tilt_deg))
        self.time_s = 0.0
        self.steps = 0
        self.motor_commands = (0.0, 0.0, 0.0, 0.0)
        self.crashed: str | None = None
        self._was_on_ground = True
        self._air_speed = 0.0

    # -- commands ---------------------------------------------------------------------------
    def set_motor_commands(self, u0: float, u1: float, u2: float, u3: float) -> None:
        """Set the four ESC commands, each in [0, 1] (motor order in the module docstring)."""
        if not (0.0 <= u0 <= 1.0 and 0.0 <= u1 <= 1.0 and 0.0 <= u2 <= 1.0
                and 0.0 <= u3 <= 1.0):  # also false for NaN
            raise ValueError(f"ESC commands {(u0, u1, u2, u3)!r} outside [0, 1]")
        self.motor_commands = (u0, u1, u2, u3)

    def step(self) -> None:
        """Advance the FDM by one physics step with the current ESC commands.

        A crashed airframe stays frozen where it crashed.
        """
        if self.crashed is not None:
            return
        esc = self._esc
        u = self.motor_commands
        esc[0](u[0])
        esc[1](u[1])
        esc[2](u[2])
        esc[3](u[3])
        self._run()
        self.steps += 1
        self.time_s = self.steps * self.dt

    def set_wind(self, north_m_s: float, east_m_s: float, down_m_s: float) -> None:
        """Change the steady wind (the air's velocity, NED, m/s) from the next frame on."""
        w = (north_m_s, east_m_s, down_m_s)
        if not all(math.isfinite(x) and abs(x) <= 30.0 for x in w):
            raise ValueError(f"wind {w} must be finite and within 30 m/s")
        fdm = self.fdm
        fdm["atmosphere/wind-north-fps"] = north_m_s * M_TO_FT
        fdm["atmosphere/wind-east-fps"] = east_m_s * M_TO_FT
        fdm["atmosphere/wind-down-fps"] = down_m_s * M_TO_FT

    def fail_motor(self, index: int, failed: bool = True) -> None:
        """Stop motor ``index`` (0-3, the module docstring's order): its ESC input then stays
        at 0 whatever is commanded (a failed ESC or motor); ``failed=False`` repairs it."""
        if index not in range(4):
            raise ValueError(f"motor index {index} outside 0-3")
        node = self._esc_nodes[index]
        if failed:
            self.failed_motors.add(index)
            stop = node.set_double_value

            def stopped(_u: float) -> bool:
                return stop(0.0)  # type: ignore[no-any-return]

            self._esc[index] = stopped
        else:
            self.failed_motors.discard(index)
            self._esc[index] = node.set_double_value
        self.rebind = True

    # -- fast readers for the control loops -------------------------------------------------
    def read_rates(self) -> Vec3:
        """Body rates (p, q, r) in FRD, rad/s."""
        return self._get_p(), self._get_q(), self._get_r()

    def read_euler(self) -> Vec3:
        """(roll, pitch, yaw), rad."""
        return self._get_phi(), self._get_theta(), self._get_psi()

    def read_position_velocity(self) -> tuple[float, float, float, float, float, float]:
        """(north, east, down) in m and (vn, ve, vd) in m/s, around the local origin."""
        return self._ned(self._get_lat(), self._get_lon(), self._get_hagl(), self._get_vn(),
                         self._get_ve(), self._get_vd())

    def on_ground(self) -> bool:
        """True while any gear contact point touches the ground."""
        return self._get_wow() > WOW_CONTACT_MIN

    def motor_rpm(self) -> tuple[float, float, float, float]:
        g = self._get_rpm
        return g[0](), g[1](), g[2](), g[3]()

    def motor_thrust_n(self) -> tuple[float, float, float, float]:
        g = self._get_thrust
        return g[0]() * LBF_TO_N, g[1]() * LBF_TO_N, g[2]() * LBF_TO_N, g[3]() * LBF_TO_N

    # -- health -----------------------------------------------------------------------------
    def check_health(self) -> str | None:
        """Detect a crash: non-finite state, hard ground impact or flip. Returns the reason.

        Called by the owner at the position-loop rate (at least 50 Hz: the impact speed is
        taken over the last two checks); once set, ``crashed`` stays set.
        """
        if self.crashed is not None:
            return self.crashed
        return self._health(self._get_phi(), self._get_theta(), self._get_psi(),
                            self._get_lat(), self._get_lon(), self._get_hagl(),
                            self._get_vn(), self._get_ve(), self._get_vd())

    def health_and_state(self) -> tuple[str | None, tuple[float, float, float, float, float,
                                                          float], Vec3]:
        """``check_health()``, ``read_position_velocity()`` and ``read_euler()`` at once, each
        FDM property read once (the autopilot's position-loop tick)."""
        phi = self._get_phi()
        theta = self._get_theta()
        psi = self._get_psi()
        lat = self._get_lat()
        lon = self._get_lon()
        hagl = self._get_hagl()
        vn = self._get_vn()
        ve = self._get_ve()
        vd = self._get_vd()
        crash = self.crashed
        if crash is None:
            crash = self._health(phi, theta, psi, lat, lon, hagl, vn, ve, vd)
        return crash, self._ned(lat, lon, hagl, vn, ve, vd), (phi, theta, psi)

    def compiled_consts(self) -> tuple[float, ...]:
        """(ft_to_m, lat0, lon0, k_north, k_east, crash_speed, flip_cos, wow_contact): what
        ``Loop.configure_offboard`` takes of the airframe for its copy of ``_health`` and
        ``read_position_velocity``."""
        return (*self.plane.compiled_consts(), self._crash_speed, self._flip_cos,
                WOW_CONTACT_MIN)

    def _health(self, phi: float, theta: float, psi: float, lat: float, lon: float,
                hagl: float, vn: float, ve: float, vd: float) -> str | None:
        # One NaN or inf anywhere in the state reaches these within a step; a sum tests all.
        total = (phi + theta + psi + self._get_p() + self._get_q() + self._get_r()
                 + lat + lon + hagl + vn + ve + vd)
        if not math.isfinite(total):
            self.crashed = "nonfinite_state"
            return self.crashed
        on_ground = self._get_wow() > WOW_CONTACT_MIN
        speed = FT_TO_M * math.sqrt(vn * vn + ve * ve + vd * vd)
        if on_ground and not self._was_on_ground:
            # The stiff gear can reverse the velocity between two checks: the impact speed is
            # the larger of now and the last airborne check.
            impact = max(speed, self._air_speed)
            if impact > self._crash_speed:
                self.crashed = f"ground_impact at {impact:.1f} m/s"
        self._air_speed = 0.0 if on_ground else speed
        self._was_on_ground = on_ground
        if self.crashed is None and math.cos(phi) * math.cos(theta) < self._flip_cos:
            self.crashed = "flip"
        return self.crashed

    def state(self) -> AirframeState:
        """A full snapshot (slower than the fast readers; for telemetry and logs)."""
        phi, theta, psi = self.read_euler()
        psi = wrap_pi(psi)
        n, e, d, vn, ve, vd = self.read_position_velocity()
        f = self._get_f
        return AirframeState(
            time_s=self.time_s,
            position_ned_m=(n, e, d),
            velocity_ned_m_s=(vn, ve, vd),
            quaternion=quat_from_euler(phi, theta, psi),
            euler_rad=(phi, theta, psi),
            rates_frd_rad_s=self.read_rates(),
            specific_force_frd_m_s2=(f[0]() * FT_TO_M, f[1]() * FT_TO_M, f[2]() * FT_TO_M),
            motor_commands=self.motor_commands,
            motor_rpm=self.motor_rpm(),
            on_ground=self.on_ground(),
            crashed=self.crashed,
        )
