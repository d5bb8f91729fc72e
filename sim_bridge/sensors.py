"""The vehicle's sensors: IMU (accelerometer, gyroscope), barometer, magnetometer and GPS,
sampled from the FDM's truth with noise, bias, wander, delay and injected faults.

A ``SensorProfile`` says how good the sensors are; ``PROFILES`` holds the named ones and
``PROFILE_FIELDS`` documents every field with its unit. ``SensorSuite`` samples one vehicle's
sensors once per position-loop tick (the estimator's prediction rate): the IMU every tick as the
delta velocity and mean rate over the tick (what PX4's sensors module hands EKF2), the
barometer, magnetometer and GPS at their own rates, decimated on the tick grid. Every random
number comes from one seeded generator, drawn in fixed-size blocks whatever the sensors use, so
the same seed and the same flight give the same samples bit for bit.

``ideal`` is not a sensor: it marks a vehicle that flies on truth (the autopilot then keeps its
truth path, bit-identical to a simulator without sensors).

Error models, per axis:
- white noise: a noise density N (unit/sqrt(Hz)) becomes sigma = N / sqrt(T) for a sample that
  averages over T seconds (the IMU over a tick); sensors that report a single reading (baro,
  GPS) take a per-sample sigma directly;
- turn-on bias: drawn once at start, sigma given;
- wander: a first-order Gauss-Markov process x' = -x / tau + w with stationary sigma and time
  constant tau, stepped every tick (GPS position, barometer altitude);
- delay: the GPS reports the truth of ``gps_delay_s`` ago (rounded to the tick).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, fields, replace
from typing import Any

import numpy as np

from sim_bridge.frames import GRAVITY_M_S2

EARTH_FIELD_NED_GAUSS = (0.216, 0.0, 0.424)
"""Earth's magnetic field at PX4 SITL's home (Zurich, WMM: 21.6 uT north, 42.4 uT down,
declination ~3 deg taken as 0: the estimator assumes the same field)."""
PA_PER_M = 11.6
"""Pressure change per metre of height near 500 m AMSL (rho g = 1.18 kg/m^3 * 9.81), Pa/m:
turns a pressure noise in Pa into metres."""


@dataclass(frozen=True)
class SensorProfile:
    """How good one vehicle's sensors are (units in the field names; see PROFILE_FIELDS)."""

    name: str = "custom"
    accel_noise_density: float = 0.0
    accel_bias_sigma_m_s2: float = 0.0
    gyro_noise_density: float = 0.0
    gyro_bias_sigma_rad_s: float = 0.0
    baro_hz: float = 50.0
    baro_noise_m: float = 0.0
    baro_wander_m: float = 0.0
    baro_wander_tau_s: float = 100.0
    mag_hz: float = 50.0
    mag_noise_gauss: float = 0.0
    gps_hz: float = 5.0
    gps_delay_s: float = 0.0
    gps_noise_h_m: float = 0.0
    gps_noise_v_m: float = 0.0
    gps_wander_h_m: float = 0.0
    gps_wander_v_m: float = 0.0
    gps_wander_tau_s: float = 100.0
    gps_vel_noise_h_m_s: float = 0.0
    gps_vel_noise_v_m_s: float = 0.0
    gps_satellites: int = 12
    truth: bool = False

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name in ("name", "truth"):
                continue
            if not isinstance(v, int | float) or isinstance(v, bool) or not math.isfinite(v):
                raise ValueError(f"sensors.{f.name}: {v!r} is not a finite number")
            if v < 0:
                raise ValueError(f"sensors.{f.name}: {v} is negative")
        for key in ("baro_hz", "mag_hz", "gps_hz", "baro_wander_tau_s", "gps_wander_tau_s"):
            if getattr(self, key) <= 0:
                raise ValueError(f"sensors.{key}: must be > 0, got {getattr(self, key)}")
        if self.gps_delay_s > 1.0:
            raise ValueError(f"sensors.gps_delay_s: {self.gps_delay_s} s is beyond 1 s")

    @property
    def gps_eph_m(self) -> float:
        """Horizontal accuracy the receiver reports: the RMS of its horizontal position error
        (both axes, wander and white noise together), floored at 1 cm."""
        return max(0.01, math.sqrt(2.0 * (self.gps_wander_h_m ** 2 + self.gps_noise_h_m ** 2)))

    @property
    def gps_epv_m(self) -> float:
        """Vertical accuracy the receiver reports (RMS of its vertical error), >= 1 cm."""
        return max(0.01, math.sqrt(self.gps_wander_v_m ** 2 + self.gps_noise_v_m ** 2))


PROFILE_FIELDS: dict[str, str] = {
    "accel_noise_density": "accelerometer white noise, m/s^2/sqrt(Hz), per axis",
    "accel_bias_sigma_m_s2": "accelerometer turn-on bias sigma, m/s^2, per axis",
    "gyro_noise_density": "gyroscope white noise, rad/s/sqrt(Hz), per axis",
    "gyro_bias_sigma_rad_s": "gyroscope turn-on bias sigma, rad/s, per axis",
    "baro_hz": "barometer rate, Hz",
    "baro_noise_m": "barometer white noise per sample, m",
    "baro_wander_m": "barometer drift (Gauss-Markov) stationary sigma, m",
    "baro_wander_tau_s": "barometer drift time constant, s",
    "mag_hz": "magnetometer rate, Hz",
    "mag_noise_gauss": "magnetometer white noise per sample, gauss, per axis",
    "gps_hz": "GPS rate, Hz",
    "gps_delay_s": "GPS measurement delay, s (rounded to the position-loop period)",
    "gps_noise_h_m": "GPS horizontal white noise per sample, m, per axis",
    "gps_noise_v_m": "GPS vertical white noise per sample, m",
    "gps_wander_h_m": "GPS horizontal wander (Gauss-Markov) stationary sigma, m, per axis",
    "gps_wander_v_m": "GPS vertical wander stationary sigma, m",
    "gps_wander_tau_s": "GPS wander time constant, s",
    "gps_vel_noise_h_m_s": "GPS velocity white noise, m/s, per horizontal axis",
    "gps_vel_noise_v_m_s": "GPS vertical velocity white noise, m/s",
    "gps_satellites": "satellites the receiver reports",
}

# Where each profile's numbers come from:
# - sih: PX4 SIH as of PX4 main, 2026 (src/modules/simulation/simulator_sih for the IMU,
#   sensor_gps_sim and sensor_baro_sim for GPS and baro): IMU white noise accel sigma
#   (0.5, 1.7, 1.4) m/s^2 and gyro (0.14, 0.07, 0.03) rad/s per sample at its 250 Hz loop, the
#   largest axis kept (density = sigma / sqrt(250 Hz)); GPS 8 Hz (here every 6th 50 Hz tick,
#   8.3 Hz), no delay (the SIH airframe sets SENS_GNSS0_DELAY 0), a Gauss-Markov position error
#   x' = 0.76 x + 0.016 w per sample (down 1.5x): stationary sigma 0.0246 m N/E, 0.0369 m down,
#   time constant 0.456 s; velocity error 0.54 x + 0.02 w per sample (down 1.2x): sigma
#   0.0238 / 0.0285 m/s with a 0.2 s time constant, taken here as white per sample; baro 1 Pa
#   RMS at 20 Hz; mag 50 Hz. (PX4 v1.14 SIH had 0.2 m / 0.5 m white GPS noise at 10 Hz.)
# - gps: a consumer u-blox M8/M9-class receiver on a small quadcopter: horizontal error RMS
#   ~0.64 m (0.45 m per axis), vertical ~1.0 m, wandering with a 100 s time constant, 5 Hz,
#   120 ms delay (PX4 Gazebo: 5 Hz, 120 ms; EKF2_GPS_DELAY 110 ms); IMU noise densities of
#   PX4 Gazebo classic's IMU plugin (gyro 8.7e-4 rad/s/sqrt(Hz), accel 6.37e-3
#   m/s^2/sqrt(Hz), turn-on bias sigmas 8.7e-3 rad/s and 0.196 m/s^2 there, taken at 1/4:
#   0.002 rad/s, 0.05 m/s^2: a calibrated IMU); baro 50 Hz 1 Pa with 0.2 m drift; mag 100
#   Hz (sampled here at the 50 Hz tick).
# - rtk: an RTK fix, 1-3 cm: 1 cm horizontal wander per axis, 2 cm vertical, 10 Hz, 100 ms
#   delay; IMU, baro and mag as ``gps``.
PROFILES: dict[str, SensorProfile] = {
    "ideal": SensorProfile(name="ideal", truth=True),
    "sih": SensorProfile(
        name="sih", accel_noise_density=1.7 / math.sqrt(250.0),
        gyro_noise_density=0.14 / math.sqrt(250.0), baro_hz=20.0,
        baro_noise_m=1.0 / PA_PER_M, mag_hz=50.0, mag_noise_gauss=0.001, gps_hz=8.0,
        gps_delay_s=0.0, gps_wander_h_m=0.0246, gps_wander_v_m=0.0369, gps_wander_tau_s=0.456,
        gps_vel_noise_h_m_s=0.0238, gps_vel_noise_v_m_s=0.0285, gps_satellites=10),
    "gps": SensorProfile(
        name="gps", accel_noise_density=6.37e-3, accel_bias_sigma_m_s2=0.05,
        gyro_noise_density=8.7e-4, gyro_bias_sigma_rad_s=0.002, baro_hz=50.0,
        baro_noise_m=1.0 / PA_PER_M, baro_wander_m=0.2, baro_wander_tau_s=100.0, mag_hz=100.0,
        mag_noise_gauss=0.002, gps_hz=5.0, gps_delay_s=0.12, gps_noise_h_m=0.05,
        gps_noise_v_m=0.1, gps_wander_h_m=0.45, gps_wander_v_m=1.0, gps_wander_tau_s=100.0,
        gps_vel_noise_h_m_s=0.05, gps_vel_noise_v_m_s=0.08, gps_satellites=12),
    "rtk": SensorProfile(
        name="rtk", accel_noise_density=6.37e-3, accel_bias_sigma_m_s2=0.05,
        gyro_noise_density=8.7e-4, gyro_bias_sigma_rad_s=0.002, baro_hz=50.0,
        baro_noise_m=1.0 / PA_PER_M, baro_wander_m=0.2, baro_wander_tau_s=100.0, mag_hz=100.0,
        mag_noise_gauss=0.002, gps_hz=10.0, gps_delay_s=0.1, gps_noise_h_m=0.005,
        gps_noise_v_m=0.01, gps_wander_h_m=0.01, gps_wander_v_m=0.02, gps_wander_tau_s=100.0,
        gps_vel_noise_h_m_s=0.01, gps_vel_noise_v_m_s=0.02, gps_satellites=24),
}


ESTIMATOR_TUNING: dict[str, dict[str, float]] = {
    "sih": {"EKF2_ACC_NOISE": 1.0, "EKF2_GPS_P_NOISE": 0.05, "EKF2_GPS_V_NOISE": 0.05,
            "EKF2_BARO_NOISE": 0.1, "EKF2_GPS_DELAY": 0.0},
    "rtk": {"EKF2_GPS_P_NOISE": 0.2, "EKF2_GPS_V_NOISE": 0.2, "EKF2_HGT_REF": 1.0,
            "EKF2_GPS_DELAY": 100.0},
}
"""EKF2 parameters a vehicle with each profile's sensors starts with, where PX4's defaults do
not suit them (as a PX4 airframe file's ``param set-default`` lines do); a scenario's or a
ground station's parameters override them. ``sih``: SIH's accelerometer noise (1.7 m/s^2 per
250 Hz sample, 0.108 m/s^2/sqrt(Hz)) is above what PX4's default EKF2_ACC_NOISE (0.35 per
10 ms prediction step, 0.035 m/s^2/sqrt(Hz)) describes, so the filter is set to its maximum,
1.0 (0.1 m/s^2/sqrt(Hz)); SIH's GPS (2.5 cm) and baro (1 Pa, 8 cm) are far better than the
defaults' 0.5 m, 0.3 m/s and 3.5 m, so the noises are set to them; SIH's GPS has no delay. With
PX4's defaults the sih hover wanders 0.27 m RMS (docs/results.md). ``rtk``: what RTK users of
PX4 set (e.g. the CTU-MRS PX4 RTK knowledge base: EKF2_GPS_P_NOISE and EKF2_GPS_V_NOISE 0.2,
EKF2_HGT_REF 1 to fly on GPS height) and the receiver's 100 ms delay. ``gps`` flies on PX4's
defaults. Profiles derived from a named one (``sih+custom``) take its tuning."""


def estimator_tuning(profile: SensorProfile) -> dict[str, float]:
    """The EKF2 parameters a vehicle flying on ``profile`` starts with (ESTIMATOR_TUNING)."""
    return dict(ESTIMATOR_TUNING.get(profile.name.split("+", 1)[0], {}))

def sensor_profile(spec: str | SensorProfile | dict[str, Any] | None) -> SensorProfile:
    """A profile from its name, a profile, or a table ``{"profile": NAME, field: value...}``
    (a scenario's ``[sensors]``): unknown names and fields are errors naming the key."""
    if spec is None:
        return PROFILES["ideal"]
    if isinstance(spec, SensorProfile):
        return spec
    if isinstance(spec, str):
        spec = {"profile": spec}
    table = dict(spec)
    name = table.pop("profile", "ideal")
    if name not in PROFILES:
        raise ValueError(f"sensors.profile: unknown profile {name!r} "
                         f"(known: {', '.join(PROFILES)})")
    base = PROFILES[name]
    for key in table:
        if key not in PROFILE_FIELDS:
            raise ValueError(f"sensors.{key}: unknown field (known: profile, "
                             f"{', '.join(PROFILE_FIELDS)})")
    if not table:
        return base
    if base.truth:
        raise ValueError("sensors: the ideal profile flies on truth and takes no overrides; "
                         "start from sih, gps or rtk")
    return replace(base, name=f"{name}+custom", **table)


# -- faults -----------------------------------------------------------------------------------
FAULT_UNITS = ("gps", "baro", "mag", "accel", "gyro")
"""Sensor units a fault can be injected into (the motors and the battery are elsewhere)."""
FAULT_TYPES = ("ok", "off", "stuck", "garbage", "wrong", "slow", "delayed", "intermittent")
"""PX4's FAILURE_TYPE names, in its enum order (0 ok ... 7 intermittent)."""
SUPPORTED_FAULTS = {
    "gps": ("ok", "off", "stuck", "garbage", "wrong", "intermittent"),
    "baro": ("ok", "off", "stuck", "garbage", "wrong", "intermittent"),
    "mag": ("ok", "off", "stuck", "garbage", "wrong", "intermittent"),
    "accel": ("ok", "stuck", "garbage"),
    "gyro": ("ok", "stuck", "garbage"),
}
"""What each unit models: ``off`` no samples, ``stuck`` the last sample repeated, ``garbage``
random values, ``wrong`` a constant offset (GPS 50 m north, baro 20 m, mag 90 deg of heading),
``intermittent`` every other second off."""

_NOISE_PER_TICK = 20
_BLOCK_TICKS = 256


class SensorSuite:
    """One vehicle's sensors, sampled at each position-loop tick from truth.

    After ``sample``, the attributes hold the tick's readings: ``dvel_body`` (delta velocity
    over the tick, FRD, m/s), ``gyro`` (mean body rate over the tick, rad/s), and when a new
    sample arrived this tick ``baro_alt_m`` / ``mag_body_gauss`` / ``gps`` (else None).
    ``gps`` is ``(n, e, d, vn, ve, vd)`` in the local NED frame of the vehicle's origin; its
    time of validity is ``gps_time_s`` (the delay behind the sample's arrival).
    """

    def __init__(self, profile: SensorProfile, tick_s: float, seed: int) -> None:
        if profile.truth:
            raise ValueError("the ideal profile has no sensors to sample")
        self.profile = p = profile
        self.tick_s = tick_s
        self._rng = np.random.default_rng(seed)
        self._noise: list[float] = []
        self._noise_arr = np.zeros(0)
        """The current noise block as float64 (the compiled tick reads it)."""
        self._k = 0
        sqrt_t = math.sqrt(tick_s)
        self._acc_sig = p.accel_noise_density / sqrt_t
        self._gyr_sig = p.gyro_noise_density / sqrt_t
        b = self._rng.standard_normal(6).tolist()
        self.accel_bias = tuple(p.accel_bias_sigma_m_s2 * x for x in b[:3])
        self.gyro_bias = tuple(p.gyro_bias_sigma_rad_s * x for x in b[3:])
        self._baro_div = max(1, int(round(1.0 / (p.baro_hz * tick_s))))
        self._mag_div = max(1, int(round(1.0 / (p.mag_hz * tick_s))))
        self._gps_div = max(1, int(round(1.0 / (p.gps_hz * tick_s))))
        self.gps_delay_ticks = int(round(p.gps_delay_s / tick_s))
        self.gps_delay_s = self.gps_delay_ticks * tick_s
        self._a_gps = math.exp(-tick_s / p.gps_wander_tau_s)
        self._a_baro = math.exp(-tick_s / p.baro_wander_tau_s)
        self._q_gps = math.sqrt(1.0 - self._a_gps ** 2)
        self._q_baro = math.sqrt(1.0 - self._a_baro ** 2)
        w = self._rng.standard_normal(4).tolist()
        self._gps_err = [p.gps_wander_h_m * w[0], p.gps_wander_h_m * w[1],
                         p.gps_wander_v_m * w[2]]
        self._baro_err = p.baro_wander_m * w[3]
        self._history: deque[tuple[float, ...]] = deque(maxlen=self.gps_delay_ticks + 1)
        self._prev_vel: tuple[float, float, float] | None = None
        self.ticks = 0
        self.faults: dict[str, str] = {u: "ok" for u in FAULT_UNITS}
        self._last: dict[str, Any] = {}
        self.dvel_body: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self.gyro: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self.baro_alt_m: float | None = None
        self.mag_body_gauss: tuple[float, float, float] | None = None
        self.gps: tuple[float, float, float, float, float, float] | None = None
        self.gps_time_s = 0.0
        self.gps_eph_m = p.gps_eph_m
        """The horizontal accuracy the receiver reports with each sample, m."""
        self.gps_epv_m = p.gps_epv_m
        """The vertical accuracy the receiver reports with each sample, m."""
        self.last_gps: tuple[float, float, float, float, float, float] | None = None
        """The latest GPS sample delivered (for GPS_RAW_INT); None before the first."""
        self.last_baro_alt_m: float | None = None
        self.last_mag_gauss: tuple[float, float, float] | None = None
        self.samples = {"gps": 0, "baro": 0, "mag": 0}

    # -- faults -----------------------------------------------------------------------------
    def inject(self, unit: str, kind: str) -> None:
        """Set a unit's fault (``ok`` clears it); ValueError naming what is unsupported."""
        if unit not in SUPPORTED_FAULTS:
            raise ValueError(f"fault unit {unit!r} is not a sensor here (sensors: "
                             f"{', '.join(SUPPORTED_FAULTS)})")
        if kind not in SUPPORTED_FAULTS[unit]:
            raise ValueError(f"fault {kind!r} is not modelled for {unit} (modelled: "
                             f"{', '.join(SUPPORTED_FAULTS[unit])})")
        self.faults[unit] = kind
        if kind == "stuck":
            self._last.pop(unit, None)  # the next sample is the one that sticks

    def _faulted(self, unit: str, value: Any, garbage: Any, wrong: Any, now: float) -> Any:
        """The sample a faulted unit delivers (None: no sample)."""
        kind = self.faults[unit]
        if kind == "ok":
            return value
        if kind == "off" or (kind == "intermittent" and int(now) % 2 == 1):
            return None
        if kind == "intermittent":
            return value
        if kind == "stuck":
            return self._last.setdefault(unit, value)
        if kind == "garbage":
            return garbage
        return wrong  # "wrong"

    # -- the compiled tick (autopilot_emulator/inner_loop.c, Nav) ---------------------------
    @property
    def compiled_ok(self) -> bool:
        """Whether the compiled tick can sample these sensors now (no fault set)."""
        return all(kind == "ok" for kind in self.faults.values())

    def compiled_noise(self) -> None:
        """Draw the next noise block if the current one cannot serve another tick: the one
        place blocks are drawn, for ``_draw`` and before compiled ticks (which read
        ``_noise_arr`` and decline at its end)."""
        if self._k + _NOISE_PER_TICK > len(self._noise):
            self._noise_arr = self._rng.standard_normal(_NOISE_PER_TICK * _BLOCK_TICKS)
            self._noise = self._noise_arr.tolist()
            self._k = 0

    def compiled_consts(self) -> tuple[float, ...]:
        p = self.profile
        return (self.tick_s, self._acc_sig, self._gyr_sig, *self.accel_bias, *self.gyro_bias,
                self._a_gps, self._q_gps, self._a_baro, self._q_baro, p.gps_wander_h_m,
                p.gps_wander_v_m, p.baro_wander_m, p.baro_noise_m, p.mag_noise_gauss,
                *EARTH_FIELD_NED_GAUSS, float(self._baro_div), float(self._mag_div),
                float(self._gps_div), float(self.gps_delay_ticks + 1), GRAVITY_M_S2,
                float(_NOISE_PER_TICK))

    def compiled_state(self) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """(state, flat GPS history) for the compiled tick; layout in inner_loop.c."""
        prev = self._prev_vel
        baro = self.baro_alt_m
        mag = self.mag_body_gauss
        state = (float(self.ticks), float(prev is not None), *(prev or (0.0, 0.0, 0.0)),
                 *self._gps_err, self._baro_err, float(self._k), *self.dvel_body, *self.gyro,
                 float(baro is not None), float(mag is not None),
                 baro if baro is not None else 0.0, *(mag or (0.0, 0.0, 0.0)),
                 float(self.samples["baro"]), float(self.samples["mag"]))
        hist = tuple(x for row in self._history for x in row)
        return state, hist

    def load_compiled(self, v: tuple[float, ...], hist: tuple[float, ...]) -> None:
        """Take back the state after compiled ticks (``compiled_state``'s layout)."""
        self.ticks = int(v[0])
        self._prev_vel = (v[2], v[3], v[4]) if v[1] else None
        self._gps_err = [v[5], v[6], v[7]]
        self._baro_err = v[8]
        self._k = int(v[9])
        self.dvel_body = (v[10], v[11], v[12])
        self.gyro = (v[13], v[14], v[15])
        self.baro_alt_m = v[18] if v[16] else None
        self.mag_body_gauss = (v[19], v[20], v[21]) if v[17] else None
        if int(v[22]) != self.samples["baro"]:  # the compiled ticks sampled it: the latest
            self.last_baro_alt_m = v[18]
        if int(v[23]) != self.samples["mag"]:
            self.last_mag_gauss = (v[19], v[20], v[21])
        self.samples["baro"] = int(v[22])
        self.samples["mag"] = int(v[23])
        self.gps = None
        self._history.clear()
        self._history.extend(hist[i:i + 6] for i in range(0, len(hist), 6))  # type: ignore[misc]

    # -- sampling ---------------------------------------------------------------------------
    def _draw(self) -> list[float]:
        self.compiled_noise()
        k = self._k
        self._k = k + _NOISE_PER_TICK
        return self._noise[k:k + _NOISE_PER_TICK]

    def sample(self, now: float, pos: tuple[float, float, float],
               vel: tuple[float, float, float], euler: tuple[float, float, float],
               rates: tuple[float, float, float]) -> None:
        """Sample every sensor for the tick ending at ``now`` from the truth at ``now``."""
        p = self.profile
        w = self._draw()
        tick = self.ticks
        self.ticks = tick + 1
        dt = self.tick_s
        roll, pitch, yaw = euler
        cr, sr = math.cos(roll), math.sin(roll)
        cp, sp = math.cos(pitch), math.sin(pitch)
        cy, sy = math.cos(yaw), math.sin(yaw)
        # Body-to-NED rotation R (ZYX); NED->body is R^T.
        r00, r01, r02 = cp * cy, sr * sp * cy - cr * sy, cr * sp * cy + sr * sy
        r10, r11, r12 = cp * sy, sr * sp * sy + cr * cy, cr * sp * sy - sr * cy
        r20, r21, r22 = -sp, sr * cp, cr * cp
        # IMU: delta velocity of the specific force over the tick (the mean acceleration from
        # the truth velocities at both ends, less gravity), in body axes, biased and noisy.
        prev = self._prev_vel
        self._prev_vel = vel
        if prev is None:
            fn, fe, fd = 0.0, 0.0, -GRAVITY_M_S2 * dt
        else:
            fn, fe, fd = vel[0] - prev[0], vel[1] - prev[1], vel[2] - prev[2] - GRAVITY_M_S2 * dt
        ab, sa = self.accel_bias, self._acc_sig * dt
        dvb = (r00 * fn + r10 * fe + r20 * fd + ab[0] * dt + sa * w[0],
               r01 * fn + r11 * fe + r21 * fd + ab[1] * dt + sa * w[1],
               r02 * fn + r12 * fe + r22 * fd + ab[2] * dt + sa * w[2])
        gb, sg = self.gyro_bias, self._gyr_sig
        gyr = (rates[0] + gb[0] + sg * w[3], rates[1] + gb[1] + sg * w[4],
               rates[2] + gb[2] + sg * w[5])
        if self.faults["accel"] != "ok":
            dvb = self._faulted("accel", dvb, (30.0 * w[6] * dt, 30.0 * w[7] * dt,
                                               30.0 * w[8] * dt), dvb, now)
        if self.faults["gyro"] != "ok":
            gyr = self._faulted("gyro", gyr, (5.0 * w[9], 5.0 * w[10], 5.0 * w[11]), gyr, now)
        self.dvel_body = dvb
        self.gyro = gyr
        # Wander processes step every tick, whatever the sensors' rates.
        ag, qg = self._a_gps, self._q_gps
        ge = self._gps_err
        ge[0] = ag * ge[0] + qg * p.gps_wander_h_m * w[12]
        ge[1] = ag * ge[1] + qg * p.gps_wander_h_m * w[13]
        ge[2] = ag * ge[2] + qg * p.gps_wander_v_m * w[14]
        self._baro_err = self._a_baro * self._baro_err + self._q_baro * p.baro_wander_m * w[15]
        self._history.append((pos[0], pos[1], pos[2], vel[0], vel[1], vel[2]))
        # Barometer.
        self.baro_alt_m = None
        if tick % self._baro_div == 0:
            alt = -pos[2] + self._baro_err + p.baro_noise_m * w[16]
            if self.faults["baro"] != "ok":
                alt = self._faulted("baro", alt, 500.0 * w[17], alt + 20.0, now)
            if alt is not None:
                self.baro_alt_m = self.last_baro_alt_m = alt
                self.samples["baro"] += 1
        # Magnetometer: the earth field in body axes.
        self.mag_body_gauss = None
        if tick % self._mag_div == 0:
            bn, be, bd = EARTH_FIELD_NED_GAUSS
            sm = p.mag_noise_gauss
            m = (r00 * bn + r10 * be + r20 * bd + sm * w[17],
                 r01 * bn + r11 * be + r21 * bd + sm * w[18],
                 r02 * bn + r12 * be + r22 * bd + sm * w[19])
            if self.faults["mag"] != "ok":
                # wrong: the field turned 90 deg about the body z axis
                m = self._faulted("mag", m, (w[6], w[7], w[8]), (m[1], -m[0], m[2]), now)
            if m is not None:
                self.mag_body_gauss = self.last_mag_gauss = m
                self.samples["mag"] += 1
        # GPS: the truth of gps_delay ago, wandering and noisy.
        self.gps = None
        if tick % self._gps_div == 0:
            h = self._history[0]
            nh, nv = p.gps_noise_h_m, p.gps_noise_v_m
            vh, vv = p.gps_vel_noise_h_m_s, p.gps_vel_noise_v_m_s
            g = (h[0] + ge[0] + nh * w[6], h[1] + ge[1] + nh * w[7], h[2] + ge[2] + nv * w[8],
                 h[3] + vh * w[9], h[4] + vh * w[10], h[5] + vv * w[11])
            if self.faults["gps"] != "ok":
                g = self._faulted("gps", g, (g[0] + 300.0 * w[12], g[1] + 300.0 * w[13],
                                             g[2] + 100.0 * w[14], 20.0 * w[15], 20.0 * w[16],
                                             5.0 * w[17]),
                                  (g[0] + 50.0,) + g[1:], now)
            if g is not None:
                self.gps = self.last_gps = g
                self.gps_time_s = now - self.gps_delay_s
                self.samples["gps"] += 1
