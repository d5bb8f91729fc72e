/* The autopilot's numerics in C, with no Python in them: the control cascade (position and
 * velocity control with thrust_to_attitude, attitude P, body-rate PID), the quad-X mixer, and a
 * vehicle's sensors and the estimator's prediction between two GPS samples.
 *
 * Line-for-line ports of PositionController.update with thrust_to_attitude,
 * AttitudeController.update, RateController.update (control.py), QuadXMixer.mix (mixer.py),
 * SensorSuite.sample (sim_bridge/sensors.py) and the prediction of NavigationEstimator.step
 * (estimator.py), with the same floating-point operations in the same order, so that both
 * backends give the same results to the last bit (tests/test_inner_loop.py). No constant of
 * the Python code is written here: gains, limits, gravity, the integrator fade and the mixer
 * factors arrive in the structs below from Python (inner_loop.c's configure calls, filled by
 * autopilot_emulator/compiled.py); what is left are the algorithms' own numbers (halves,
 * squares, the degenerate-vector guards of frames.py and control.py).
 *
 * inner_loop.c holds the Python bindings and the OFFBOARD tick; compiled.py builds the two
 * into one extension (build flags keep the arithmetic IEEE: no -ffast-math, no FMA).
 */

#ifndef COUNTERDRONE_INNER_LOOP_CORE_H
#define COUNTERDRONE_INNER_LOOP_CORE_H

#include <math.h>
#include <stddef.h>

#ifndef M_PI
#define M_PI 3.14159265358979323846
#endif

/* Internal to the extension: not exported from the shared library. */
#pragma GCC visibility push(hidden)

/* -- attitude, rate loop and mixer ------------------------------------------------------ */

typedef struct {
    /* Gains, set from the parameters (configure). */
    double rate_kp[3], rate_ki[3], rate_kd[3], rate_int_lim[3], rate_alpha, rate_dt;
    double att_kp[3], att_yaw_w, att_rate_lim[3];
    double mdl_f, mdl_a, mdl_a2, mdl_4f, mdl_inv2f;
    /* Constants of the Python code (configure): control.RATE_I_FADE_S_RAD, and mixer.py's roll
     * and pitch factors of motors 0 and 2 (motors 1 and 3 mirror them; yaw +1 +1 -1 -1). */
    double rate_i_fade, mix_r0, mix_p0, mix_r2, mix_p2;
    /* Setpoints, written by the outer loop. */
    double q_sp[4], thrust, yawspeed;
    int landed;
    int rates_direct; /* body rates set by the outer loop (SET_ATTITUDE_TARGET): no attitude */
    /* State. */
    double rates_sp[3];
    double integral[3], accel[3], prev[3];
    int has_prev;
    int sat_pos[3], sat_neg[3];
    double thrusts[4], torque[3];
    double esc[4];
    long faults;
} InnerLoop;

/* -- the position loop (PositionController.update, thrust_to_attitude) ---------------- */

typedef struct {
    double pos_p[3], vel_p[3], vel_i[3], vel_d[3];
    double hover, thr_min, thr_max, thr_xy_marg, tilt_max, cos_tilt_max;
    double vel_max_xy, vel_max_up, vel_max_dn, veld_alpha, dt;
    double gravity; /* control.GRAVITY_M_S2 (sim_bridge.frames), m/s^2 */
    double vel_int[3], vel_dot[3], prev_vel[3];
    int has_prev;
    double vel_sp[3], acc_sp[3], thr_sp[3];
} PositionLoop;

/* -- sensors and the estimator's prediction --------------------------------------------- */

/* A vehicle on sensors (sim_bridge.sensors.SensorSuite and the prediction half of
 * autopilot_emulator.estimator.NavigationEstimator.step, written out in the same order):
 * the compiled tick samples the sensors and integrates the nominal state on the ticks with no
 * GPS sample and no fusion due; every other tick is left to Python. */
#define NAV_MAXH 64
#define NAV_NOISE 20
typedef struct {
    /* SensorSuite constants */
    double tick_s, acc_sig, gyr_sig, ab[3], gb[3], a_gps, q_gps, a_baro, q_baro;
    double wh, wv, bw, bn, mn, field[3], gravity;
    long baro_div, mag_div, gps_div;
    int th_max;
    /* NavigationEstimator constants */
    double q_yaw, q_gb, g_dt, noaid, two_pi;
    long fuse_every;
    int eh_max;
    /* SensorSuite state */
    long sticks;
    int has_prev;
    double prev[3], ge[3], be;
    double th[NAV_MAXH][6];
    int th_n;
    ptrdiff_t nk; /* next noise draw */
    double dvb[3], gyr[3];
    int baro_now, mag_now;
    double baro_alt, mag[3];
    long n_baro, n_mag;
    /* NavigationEstimator state */
    double pos[3], vel[3], bias[3], yaw, gbz, py[3];
    double eh[NAV_MAXH][6];
    int eh_n;
    double baro_sum;
    long baro_n;
    long eticks, since;
    double last_gps_f, last_hgt_f;
    double yaw_err; /* estimated minus true heading of the last tick */
} Nav;

/* -- small helpers, Python's semantics ------------------------------------------------- */

/* Python's min(a, b) and max(a, b): the first argument unless the second compares past it. */
static inline double pmin(double a, double b) { return b < a ? b : a; }
static inline double pmax(double a, double b) { return b > a ? b : a; }

static inline double clampd(double v, double lim) {
    return v > lim ? lim : (v < -lim ? -lim : v);
}

/* Python's float a % b. */
static inline double py_mod(double a, double b) {
    double m = fmod(a, b);
    if (m != 0.0) {
        if ((b < 0.0) != (m < 0.0)) m += b;
    } else {
        m = copysign(0.0, b);
    }
    return m;
}

/* frames.wrap_pi. */
static inline double wrap_pi(double a) { return py_mod(a + M_PI, 2.0 * M_PI) - M_PI; }

/* -- the steps ------------------------------------------------------------------------- */

/* RateController.reset. */
void rate_reset(InnerLoop *s);
/* AttitudeController.update with quat_from_euler(phi, theta, psi) as the attitude: rates_sp. */
void attitude(InnerLoop *s, double phi, double theta, double psi);
/* RateController.update with the saturation flags of the last mix: torque. */
void rate(InnerLoop *s, double p, double q, double r);
/* QuadXMixer.mix of thrust and torque: thrusts, esc, the saturation flags. */
void mix(InnerLoop *s);
/* PositionController.reset. */
void position_reset(PositionLoop *c);
/* PositionController.update; tilt_max NaN for None. The thrust vector lands in thr_sp. */
void position(PositionLoop *c, const double *pos, const double *vel, const double *pos_sp,
              const double *vel_sp, const double *acc_sp, double tilt_max);
/* thrust_to_attitude: attitude quaternion q and collective thrust (returned) of thr at yaw. */
double thrust_to_attitude(const double *thr, double yaw, double *q);
/* One tick of SensorSuite.sample and NavigationEstimator.step into nv: 0 where the tick is
 * left to Python. */
int nav_tick(Nav *nv, const double *noise, ptrdiff_t noise_len, double now, const double *tpos,
             const double *tvel, double roll, double pitch, double yaw_t, double p, double q,
             double r);

#pragma GCC visibility pop

#endif
