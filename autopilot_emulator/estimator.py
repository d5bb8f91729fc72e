"""The navigation estimator: what the autopilot knows of its own state, from its sensors.

An EKF2-like filter in two parts, run at the position-loop tick:

- **Prediction** at every tick (50 Hz): the IMU's delta velocity, less the estimated
  accelerometer bias, rotated to NED by the attitude estimate and with gravity added,
  integrates the nominal position and velocity (EKF2's output-predictor role). The heading
  integrates the gyro's yaw rate less its estimated bias.
- **Fusion** at each GPS sample (at least ``FUSION_HZ``): a filterpy ``KalmanFilter`` over
  nine states (NED position, NED velocity, accelerometer bias in body axes) propagates its
  covariance over the interval with the Jacobian at the current attitude (an extended
  filter: F changes with the
  attitude) and EKF2's process noises, then fuses the GPS horizontal position and 3D velocity
  that arrived since the last fusion, the mean barometric height, and (with EKF2_HGT_REF = 1)
  the GPS height. A delayed GPS sample is compared with the nominal state of its time of
  validity (kept in a ring of past states, EKF2_GPS_DELAY behind) and its correction applied
  now. Each measurement group passes an innovation gate first (test ratio =
  innovation^2 / (gate^2 * innovation variance), EKF2's definition; > 1 rejects the group).
  The heading has its own two-state filter (yaw, gyro z bias) fed by the tilt-compensated
  magnetometer heading.

Roll, pitch and the body rates are taken from the vehicle as they are (``truth`` there): the
attitude loop and the rate loop fly on the true attitude; only the heading is estimated.

Parameters come under EKF2's names from ``params.py``. ``ESTIMATOR_STATUS`` figures
(test ratios, accuracies, flags) are kept in ``status``.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np
from filterpy.kalman import KalmanFilter

from autopilot_emulator.params import Parameters
from sim_bridge.frames import GRAVITY_M_S2

TWO_PI = 2.0 * math.pi
FUSION_HZ = 5.0
"""Slowest rate of the covariance prediction and measurement fusion, Hz: a fusion runs at each
GPS sample (5-10 Hz), and without GPS at this rate for the barometer and the magnetometer.
EKF2 predicts its covariance at 100 Hz (EKF2_PREDICT_US); here the nominal state integrates
every IMU sample at the position-loop rate, and the covariance is propagated over the fusion
interval at once (exact for this linear motion model with the attitude held over it)."""
PREDICT_DT_S = 0.01
"""EKF2's prediction step (EKF2_PREDICT_US, 10 ms): EKF2_ACC_NOISE is the accelerometer noise
of one such step, so the filter's delta-velocity noise density is EKF2_ACC_NOISE *
sqrt(PREDICT_DT_S), m/s^2/sqrt(Hz), whatever rate the covariance is propagated at here."""
INIT_POS_SIGMA_M = 3.0
INIT_VEL_SIGMA_M_S = 0.5
INIT_ACC_BIAS_SIGMA_M_S2 = 0.2
INIT_YAW_SIGMA_RAD = 0.5
INIT_GYRO_BIAS_SIGMA_RAD_S = 0.01
ACC_BIAS_LIMIT_M_S2 = 0.4
"""Estimated accelerometer bias clamp per axis (EKF2_ABL_LIM default)."""


@dataclass
class EstimatorStatus:
    """What ESTIMATOR_STATUS reports, plus the counters tests and telemetry read."""

    vel_test_ratio: float = 0.0
    pos_horiz_test_ratio: float = 0.0
    pos_vert_test_ratio: float = 0.0
    mag_test_ratio: float = 0.0
    pos_horiz_accuracy_m: float = 0.0
    pos_vert_accuracy_m: float = 0.0
    gps_fused: int = 0
    gps_rejected: int = 0
    baro_fused: int = 0
    baro_rejected: int = 0
    mag_fused: int = 0
    mag_rejected: int = 0
    last_gps_fusion_s: float = -math.inf
    last_height_fusion_s: float = -math.inf
    horizontal_valid: bool = False
    vertical_valid: bool = False


class NavigationEstimator:
    """Position, velocity and heading of one vehicle from its ``SensorSuite`` readings."""

    def __init__(self, params: Parameters, tick_s: float) -> None:
        self.params = params
        self.tick_s = tick_s
        self._fuse_every = max(1, int(round(1.0 / (FUSION_HZ * tick_s))))
        self.kf = KalmanFilter(dim_x=9, dim_z=7)
        self.pos = [0.0, 0.0, 0.0]
        self.vel = [0.0, 0.0, 0.0]
        self.acc_bias = [0.0, 0.0, 0.0]
        self.yaw = 0.0
        self.gyro_bias_z = 0.0
        self._pyaw = [INIT_YAW_SIGMA_RAD ** 2, 0.0, INIT_GYRO_BIAS_SIGMA_RAD_S ** 2]
        self.initialised = False
        self.status = EstimatorStatus()
        self._ticks = 0
        self._since_fusion = 0
        self._history: deque[tuple[float, float, float, float, float, float]] = deque(maxlen=1)
        self._gps: tuple[float, tuple[float, ...], float, float] | None = None
        """(time of validity, sample, the receiver's eph and epv in m) awaiting fusion."""
        self._baro_sum = 0.0
        self._baro_n = 0
        self._mag: tuple[float, float, float] | None = None
        self._pv = params.values
        self._configure()
        params.subscribe(self._configure)
        self._fq: dict[tuple[float, float, float], tuple[np.ndarray, np.ndarray]] = {}
        self._h: dict[tuple[float, ...], tuple[np.ndarray, np.ndarray]] = {}

    # -- the tick -----------------------------------------------------------------------------
    def step(self, now: float, sensors: object, roll: float, pitch: float) -> None:
        """One position-loop tick: take the sensors' readings of this tick (a ``SensorSuite``
        after its ``sample``), integrate, and fuse when due. ``roll``/``pitch``: the attitude
        the vehicle flies on."""
        s = sensors
        gps = s.gps  # type: ignore[attr-defined]
        baro = s.baro_alt_m  # type: ignore[attr-defined]
        mag = s.mag_body_gauss  # type: ignore[attr-defined]
        if not self.initialised:
            if gps is None or baro is None or mag is None:
                return
            self._initialise(now, gps, baro, mag, roll, pitch)
        dt = self.tick_s
        cr, sr = math.cos(roll), math.sin(roll)
        cp, sp = math.cos(pitch), math.sin(pitch)
        # Heading: integrate the gyro's yaw rate (Euler kinematics), less its bias estimate.
        _, gy, gz = s.gyro  # type: ignore[attr-defined]
        yaw = self.yaw + (gy * sr + (gz - self.gyro_bias_z) * cr) / cp * dt
        if yaw > math.pi:
            yaw -= TWO_PI
        elif yaw < -math.pi:
            yaw += TWO_PI
        self.yaw = yaw
        py = self._pyaw
        p01, p11 = py[1], py[2]
        py[0] += -2.0 * dt * p01 + dt * dt * p11 + self._q_yaw
        py[1] = p01 - dt * p11
        py[2] = p11 + self._q_gyro_bias
        # Position and velocity: integrate the bias-corrected delta velocity in NED.
        cy, sy = math.cos(yaw), math.sin(yaw)
        b = self.acc_bias
        dx, dy, dz = s.dvel_body  # type: ignore[attr-defined]
        dx -= b[0] * dt
        dy -= b[1] * dt
        dz -= b[2] * dt
        spcy, spsy = sp * cy, sp * sy
        dvn = cp * cy * dx + (sr * spcy - cr * sy) * dy + (cr * spcy + sr * sy) * dz
        dve = cp * sy * dx + (sr * spsy + cr * cy) * dy + (cr * spsy - sr * cy) * dz
        dvd = -sp * dx + sr * cp * dy + cr * cp * dz + self._g_dt
        p, v = self.pos, self.vel
        half_dt = 0.5 * dt
        p0 = p[0] + (v[0] + v[0] + dvn) * half_dt
        p1 = p[1] + (v[1] + v[1] + dve) * half_dt
        p2 = p[2] + (v[2] + v[2] + dvd) * half_dt
        v0, v1, v2 = v[0] + dvn, v[1] + dve, v[2] + dvd
        p[0], p[1], p[2] = p0, p1, p2
        v[0], v[1], v[2] = v0, v1, v2
        self._history.append((p0, p1, p2, v0, v1, v2))
        # Measurements wait for the fusion step.
        if gps is not None:
            self._gps = (s.gps_time_s, gps, s.gps_eph_m, s.gps_epv_m)  # type: ignore[attr-defined]
        if baro is not None:
            self._baro_sum += baro
            self._baro_n += 1
        if mag is not None:
            self._mag = mag
        self._ticks += 1
        self._since_fusion += 1
        if gps is not None or self._since_fusion >= self._fuse_every:
            self._fuse(now, roll, pitch)
        st = self.status
        noaid = self._noaid_s
        st.horizontal_valid = now - st.last_gps_fusion_s <= noaid
        st.vertical_valid = now - st.last_height_fusion_s <= noaid

    def _configure(self, name: str = "", value: float = 0.0) -> None:
        """Per-tick constants from the parameters (again at every parameter change)."""
        prm, dt = self._pv, self.tick_s
        self._q_yaw = (prm["EKF2_GYR_NOISE"] * dt) ** 2
        self._q_gyro_bias = (prm["EKF2_GYR_B_NOISE"] * dt) ** 2
        self._noaid_s = prm["EKF2_NOAID_TOUT"] * 1e-6
        self._g_dt = GRAVITY_M_S2 * dt
        keep = int(prm["EKF2_GPS_DELAY"] * 1e-3 / dt + 0.5) + 1
        if self._history.maxlen != keep:
            self._history = deque(self._history, maxlen=keep)

    def _initialise(self, now: float, gps: tuple[float, ...], baro: float,
                    mag: tuple[float, float, float], roll: float, pitch: float) -> None:
        self.pos = [gps[0], gps[1], -baro if self.params["EKF2_HGT_REF"] == 0 else gps[2]]
        self.vel = [gps[3], gps[4], gps[5]]
        self.acc_bias = [0.0, 0.0, 0.0]
        self.yaw = _mag_heading(mag, roll, pitch)
        kf = self.kf
        kf.x = np.array(self.pos + self.vel + self.acc_bias, dtype=float)
        kf.P = np.diag([INIT_POS_SIGMA_M ** 2] * 3 + [INIT_VEL_SIGMA_M_S ** 2] * 3
                       + [INIT_ACC_BIAS_SIGMA_M_S2 ** 2] * 3)
        self.initialised = True
        self.status.last_gps_fusion_s = now
        self.status.last_height_fusion_s = now
        self._history.clear()

    # -- fusion -------------------------------------------------------------------------------
    def _fuse(self, now: float, roll: float, pitch: float) -> None:
        prm = self._pv
        T = self._since_fusion * self.tick_s
        self._since_fusion = 0
        kf = self.kf
        # Covariance prediction over T with the attitude of now: p' = v, v' = R (f - b).
        cr, sr = math.cos(roll), math.sin(roll)
        cp, sp = math.cos(pitch), math.sin(pitch)
        cy, sy = math.cos(self.yaw), math.sin(self.yaw)
        rot = np.array(((cp * cy, sr * sp * cy - cr * sy, cr * sp * cy + sr * sy),
                        (cp * sy, sr * sp * sy + cr * cy, cr * sp * sy - sr * cy),
                        (-sp, sr * cp, cr * cp)))
        F, Q = self._transition(T)
        F[0:3, 6:9] = (-0.5 * T * T) * rot
        F[3:6, 6:9] = -T * rot
        kf.F = F
        kf.Q = Q
        kf.predict()
        # The nominal state (integrated from every IMU sample) is the prior mean.
        x = kf.x
        x[0:3] = self.pos
        x[3:6] = self.vel
        x[6:9] = self.acc_bias
        P = kf.P
        rows: list[int] = []
        innov: list[float] = []
        var: list[float] = []
        st = self.status
        gps = self._gps
        self._gps = None
        use_gps_hgt = prm["EKF2_HGT_REF"] == 1
        if gps is not None:
            past = self._history[0]  # the nominal state EKF2_GPS_DELAY ago
            g = gps[1]
            gate_p2 = prm["EKF2_GPS_P_GATE"] ** 2
            gate_v2 = prm["EKF2_GPS_V_GATE"] ** 2
            # EKF2_GPS_P_NOISE is a floor under the receiver's own accuracy (EKF2's
            # gps_control: hacc clamped to [P_NOISE, NOAID_NOISE], 1.5x the floor vertically).
            floor = prm["EKF2_GPS_P_NOISE"]
            ceil = max(prm["EKF2_NOAID_NOISE"], floor)
            rp = min(max(gps[2], floor), ceil) ** 2
            rz = min(max(gps[3], 1.5 * floor), ceil) ** 2
            rvh = prm["EKF2_GPS_V_NOISE"] ** 2
            rvv = 2.25 * rvh
            yvn, yve, yvd = g[3] - past[3], g[4] - past[4], g[5] - past[5]
            ypn, ype = g[0] - past[0], g[1] - past[1]
            st.vel_test_ratio = max(yvn * yvn / (P[3, 3] + rvh), yve * yve / (P[4, 4] + rvh),
                                    yvd * yvd / (P[5, 5] + rvv)) / gate_v2
            st.pos_horiz_test_ratio = max(ypn * ypn / (P[0, 0] + rp),
                                          ype * ype / (P[1, 1] + rp)) / gate_p2
            if st.vel_test_ratio <= 1.0 and st.pos_horiz_test_ratio <= 1.0:
                rows += [0, 1, 3, 4, 5]
                innov += [ypn, ype, yvn, yve, yvd]
                var += [rp, rp, rvh, rvh, rvv]
                if use_gps_hgt:
                    yz = g[2] - past[2]
                    st.pos_vert_test_ratio = yz * yz / (gate_p2 * (P[2, 2] + rz))
                    if st.pos_vert_test_ratio <= 1.0:
                        rows.append(2)
                        innov.append(yz)
                        var.append(rz)
                        st.last_height_fusion_s = now
                st.gps_fused += 1
                st.last_gps_fusion_s = now
            else:
                st.gps_rejected += 1
        if self._baro_n and not use_gps_hgt:
            alt = self._baro_sum / self._baro_n
            rb = prm["EKF2_BARO_NOISE"] ** 2
            yz = -alt - self.pos[2]
            st.pos_vert_test_ratio = yz * yz / (prm["EKF2_BARO_GATE"] ** 2 * (P[2, 2] + rb))
            if st.pos_vert_test_ratio <= 1.0:
                rows.append(2)
                innov.append(yz)
                var.append(rb)
                st.baro_fused += 1
                st.last_height_fusion_s = now
            else:
                st.baro_rejected += 1
        self._baro_sum, self._baro_n = 0.0, 0
        if rows:
            H, R = self._selector(tuple(rows), tuple(var))
            z = H @ x + np.array(innov)
            kf.update(z, R, H)
            x = kf.x
            lim = ACC_BIAS_LIMIT_M_S2
            xs = x.tolist()
            self.pos = xs[0:3]
            self.vel = xs[3:6]
            self.acc_bias = [min(lim, max(-lim, b)) for b in xs[6:9]]
            if self._history:
                self._shift_history(xs)
        st.pos_horiz_accuracy_m = math.sqrt(max(0.0, P[0, 0] + P[1, 1]))
        st.pos_vert_accuracy_m = math.sqrt(max(0.0, P[2, 2]))
        self._fuse_heading(roll, pitch)

    def _transition(self, T: float) -> tuple[np.ndarray, np.ndarray]:
        """F (its attitude columns to be filled) and Q over an interval T, kept per T and per
        noise setting."""
        prm = self._pv
        key = (T, prm["EKF2_ACC_NOISE"], prm["EKF2_ACC_B_NOISE"])
        cached = self._fq.get(key)
        if cached is None:
            F = np.eye(9)
            F[0:3, 3:6] = np.eye(3) * T
            qc = key[1] ** 2 * PREDICT_DT_S  # velocity variance per second, as EKF2 reads it
            Q = np.zeros((9, 9))
            i3 = np.eye(3)
            Q[0:3, 0:3] = qc * T ** 3 / 3.0 * i3
            Q[0:3, 3:6] = Q[3:6, 0:3] = qc * T * T / 2.0 * i3
            Q[3:6, 3:6] = qc * T * i3
            Q[6:9, 6:9] = key[2] ** 2 * T * i3
            cached = self._fq[key] = (F, Q)
        return cached

    def _selector(self, rows: tuple[int, ...], var: tuple[float, ...]
                  ) -> tuple[np.ndarray, np.ndarray]:
        """The measurement matrix picking ``rows`` of the state and the noise matrix of
        variances ``var`` (kept per row set and variances)."""
        key = rows + var
        found = self._h.get(key)
        if found is None:
            H = np.zeros((len(rows), 9))
            H[np.arange(len(rows)), list(rows)] = 1.0
            found = self._h[key] = (H, np.diag(var))
        return found

    def _shift_history(self, x: list[float]) -> None:
        """After a correction, shift every kept past state by the correction made now, so the
        next delayed innovation is not counted twice."""
        last = self._history[-1]
        dp = [x[i] - last[i] for i in range(6)]
        self._history = deque(((h[0] + dp[0], h[1] + dp[1], h[2] + dp[2], h[3] + dp[3],
                                h[4] + dp[4], h[5] + dp[5]) for h in self._history),
                              maxlen=self._history.maxlen)

    def _fuse_heading(self, roll: float, pitch: float) -> None:
        mag = self._mag
        self._mag = None
        if mag is None:
            return
        prm = self._pv
        st = self.status
        y = _mag_heading(mag, roll, pitch) - self.yaw
        y = math.atan2(math.sin(y), math.cos(y))
        py = self._pyaw
        r = prm["EKF2_HEAD_NOISE"] ** 2
        s = py[0] + r
        st.mag_test_ratio = y * y / (prm["EKF2_HDG_GATE"] ** 2 * s)
        if st.mag_test_ratio > 1.0:
            st.mag_rejected += 1
            return
        k0, k1 = py[0] / s, py[1] / s
        yaw = self.yaw + k0 * y
        self.yaw = math.atan2(math.sin(yaw), math.cos(yaw))
        self.gyro_bias_z += k1 * y
        p00, p01, p11 = py
        py[0] = (1.0 - k0) * p00
        py[1] = (1.0 - k0) * p01
        py[2] = p11 - k1 * p01
        st.mag_fused += 1

    # -- the compiled tick (autopilot_emulator/inner_loop.c, Nav) -----------------------------
    def compiled_consts(self) -> tuple[float, ...]:
        return (self._q_yaw, self._q_gyro_bias, self._g_dt, self._noaid_s, TWO_PI,
                float(self._fuse_every), float(self._history.maxlen or 1))

    def compiled_state(self) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """(state, flat history) for the compiled tick; layout in inner_loop.c."""
        st = self.status
        state = (*self.pos, *self.vel, *self.acc_bias, self.yaw, self.gyro_bias_z, *self._pyaw,
                 self._baro_sum, float(self._baro_n), float(self._ticks),
                 float(self._since_fusion), st.last_gps_fusion_s, st.last_height_fusion_s)
        return state, tuple(x for row in self._history for x in row)

    def load_compiled(self, v: tuple[float, ...], hist: tuple[float, ...], now: float,
                      mag: tuple[float, float, float] | None) -> None:
        """Take back the state after compiled ticks up to ``now`` (``compiled_state``'s
        layout; ``mag``: the last tick's magnetometer sample, waiting for the fusion)."""
        self.pos = [v[0], v[1], v[2]]
        self.vel = [v[3], v[4], v[5]]
        self.acc_bias = [v[6], v[7], v[8]]
        self.yaw = v[9]
        self.gyro_bias_z = v[10]
        self._pyaw = [v[11], v[12], v[13]]
        self._baro_sum = v[14]
        self._baro_n = int(v[15])
        self._ticks = int(v[16])
        self._since_fusion = int(v[17])
        if mag is not None:
            self._mag = mag
        self._history.clear()
        self._history.extend(hist[i:i + 6] for i in range(0, len(hist), 6))  # type: ignore[misc]
        st = self.status
        st.horizontal_valid = now - st.last_gps_fusion_s <= self._noaid_s
        st.vertical_valid = now - st.last_height_fusion_s <= self._noaid_s

    # -- what the autopilot reads -------------------------------------------------------------
    def position_velocity(self) -> tuple[float, float, float, float, float, float]:
        p, v = self.pos, self.vel
        return p[0], p[1], p[2], v[0], v[1], v[2]


def _mag_heading(mag: tuple[float, float, float], roll: float, pitch: float) -> float:
    """Heading from the body-axes field, tilt-compensated with roll and pitch (declination 0)."""
    mx, my, mz = mag
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    xh = mx * cp + my * sr * sp + mz * cr * sp
    yh = my * cr - mz * sr
    return math.atan2(-yh, xh)
