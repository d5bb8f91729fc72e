/* The autopilot's inner loop in C: attitude P, body-rate PID and quad-X mixer.
 *
 * A line-for-line port of AttitudeController.update, RateController.update and
 * QuadXMixer.mix (control.py, mixer.py), with the same floating-point operations in the same
 * order, so that both give the same commands to the last bit (tests/test_inner_loop.py flies
 * both). The Python classes stay the reference and the fallback where no C compiler exists;
 * autopilot_emulator/compiled.py builds and binds this file.
 *
 * Build flags keep the arithmetic IEEE: no -ffast-math, no contraction into FMA.
 */

#include <math.h>

typedef struct {
    /* Gains, set from the parameters (configure). */
    double rate_kp[3], rate_ki[3], rate_kd[3], rate_int_lim[3], rate_alpha, rate_dt;
    double att_kp[3], att_yaw_w, att_rate_lim[3];
    double mdl_f, mdl_a, mdl_a2, mdl_4f, mdl_inv2f;
    /* Setpoints, written by the outer loop. */
    double q_sp[4], thrust, yawspeed;
    int landed;
    /* State. */
    double rates_sp[3];
    double integral[3], accel[3], prev[3];
    int has_prev;
    int sat_pos[3], sat_neg[3];
    double thrusts[4], torque[3];
    double esc[4];
    long faults;
} InnerLoop;

int cd_inner_loop_size(void) { return (int)sizeof(InnerLoop); }

void cd_rate_reset(InnerLoop *s) {
    for (int i = 0; i < 3; i++) {
        s->integral[i] = 0.0;
        s->accel[i] = 0.0;
    }
    s->has_prev = 0;
}

static double clampd(double v, double lim) {
    return v > lim ? lim : (v < -lim ? -lim : v);
}

/* AttitudeController.update with quat_from_euler(phi, theta, psi) as the attitude. */
static void attitude(InnerLoop *s, double phi, double theta, double psi) {
    double cr = cos(0.5 * phi), sr = sin(0.5 * phi);
    double cp = cos(0.5 * theta), sp = sin(0.5 * theta);
    double cy = cos(0.5 * psi), sy = sin(0.5 * psi);
    double w = cr * cp * cy + sr * sp * sy;
    double x = sr * cp * cy - cr * sp * sy;
    double y = cr * sp * cy + sr * cp * sy;
    double z = cr * cp * sy - sr * sp * cy;
    double dw = s->q_sp[0], dx = s->q_sp[1], dy = s->q_sp[2], dz = s->q_sp[3];
    double ax = 2.0 * (w * y + x * z);
    double ay = 2.0 * (y * z - w * x);
    double az = w * w - x * x - y * y + z * z;
    double bx = 2.0 * (dw * dy + dx * dz);
    double by = 2.0 * (dy * dz - dw * dx);
    double bz = dw * dw - dx * dx - dy * dy + dz * dz;
    double dot = ax * bx + ay * by + az * bz;
    double rw, rx, ry, rz;
    if (dot < -1.0 + 1e-6) {
        /* quat_from_two_vectors, opposite vectors: half turn about an orthogonal axis. */
        double ux, uy, uz;
        if (fabs(ax) > fabs(az)) {
            ux = -ay; uy = ax; uz = 0.0;
        } else {
            ux = 0.0; uy = -az; uz = ay;
        }
        double n = sqrt(ux * ux + uy * uy + uz * uz);
        rw = 0.0; rx = ux / n; ry = uy / n; rz = uz / n;
    } else {
        rw = 1.0 + dot;
        rx = ay * bz - az * by;
        ry = az * bx - ax * bz;
        rz = ax * by - ay * bx;
        double n = 1.0 / sqrt(rw * rw + rx * rx + ry * ry + rz * rz);
        rw *= n; rx *= n; ry *= n; rz *= n;
    }
    if (fabs(rx) > 1.0 - 1e-5 || fabs(ry) > 1.0 - 1e-5) {
        rw = dw; rx = dx; ry = dy; rz = dz;
    } else {
        double nw = rw * w - rx * x - ry * y - rz * z;
        double nx = rw * x + rx * w + ry * z - rz * y;
        double ny = rw * y - rx * z + ry * w + rz * x;
        double nz = rw * z + rx * y - ry * x + rz * w;
        rw = nw; rx = nx; ry = ny; rz = nz;
    }
    double mw = rw * dw + rx * dx + ry * dy + rz * dz;
    double mz = rw * dz - rx * dy + ry * dx - rz * dw;
    if (mw < 0.0) {
        mw = -mw; mz = -mz;
    }
    mw = mw > 1.0 ? 1.0 : mw;
    mz = mz > 1.0 ? 1.0 : (mz < -1.0 ? -1.0 : mz);
    double yw = s->att_yaw_w;
    double cw = cos(yw * acos(mw));
    double sz = sin(yw * asin(mz));
    double fw = rw * cw - rz * sz;
    double fx = rx * cw + ry * sz;
    double fy = ry * cw - rx * sz;
    double fz = rz * cw + rw * sz;
    double ew = w * fw + x * fx + y * fy + z * fz;
    double ex = w * fx - x * fw - y * fz + z * fy;
    double ey = w * fy + x * fz - y * fw - z * fx;
    double ez = w * fz - x * fy + y * fx - z * fw;
    if (ew < 0.0) {
        ex = -ex; ey = -ey; ez = -ez;
    }
    double r0 = s->att_kp[0] * 2.0 * ex;
    double r1 = s->att_kp[1] * 2.0 * ey;
    double r2 = s->att_kp[2] * 2.0 * ez;
    double ff = s->yawspeed;
    if (ff != 0.0) {
        r0 += 2.0 * (x * z - w * y) * ff;
        r1 += 2.0 * (y * z + w * x) * ff;
        r2 += az * ff;
    }
    s->rates_sp[0] = clampd(r0, s->att_rate_lim[0]);
    s->rates_sp[1] = clampd(r1, s->att_rate_lim[1]);
    s->rates_sp[2] = clampd(r2, s->att_rate_lim[2]);
}

/* RateController.update, integrating with the saturation flags of the last mix. */
static void rate(InnerLoop *s, double p, double q, double r) {
    double m[3] = {p, q, r};
    if (s->has_prev) {
        double a = s->rate_alpha;
        double k = 1.0 / s->rate_dt;
        for (int i = 0; i < 3; i++)
            s->accel[i] += a * ((m[i] - s->prev[i]) * k - s->accel[i]);
    }
    for (int i = 0; i < 3; i++) s->prev[i] = m[i];
    s->has_prev = 1;
    double e[3];
    for (int i = 0; i < 3; i++) {
        e[i] = s->rates_sp[i] - m[i];
        s->torque[i] = s->rate_kp[i] * e[i] + s->integral[i] - s->rate_kd[i] * s->accel[i];
    }
    if (s->landed) {
        for (int i = 0; i < 3; i++) s->integral[i] = 0.0;
        return;
    }
    for (int i = 0; i < 3; i++) {
        if ((e[i] > 0.0 && s->sat_pos[i]) || (e[i] < 0.0 && s->sat_neg[i])) continue;
        double k = e[i] * 0.14323945;
        double f = 1.0 - k * k;
        if (f > 0.0) {
            double v = s->integral[i] + f * s->rate_ki[i] * e[i] * s->rate_dt;
            double lim = s->rate_int_lim[i];
            s->integral[i] = (-lim < v && v < lim) ? v : (v > 0.0 ? lim : -lim);
        }
    }
}

static double thrust_to_esc(const InnerLoop *s, double t) {
    if (t <= 0.0) return 0.0;
    if (t >= 1.0) return 1.0;
    if (s->mdl_inv2f == 0.0) return t;
    return (sqrt(s->mdl_a2 + s->mdl_4f * t) - s->mdl_a) * s->mdl_inv2f;
}

/* QuadXMixer.mix (motor factors: roll -1 1 1 -1, pitch 1 -1 1 -1, yaw 1 1 -1 -1). */
static void mix(InnerLoop *s) {
    double thrust = s->thrust, roll = s->torque[0], pitch = s->torque[1], yaw = s->torque[2];
    if (!(thrust == thrust && roll == roll && pitch == pitch && yaw == yaw)) {
        s->faults += 1;
        for (int i = 0; i < 4; i++) {
            s->thrusts[i] = 0.0;
            s->esc[i] = 0.0;
        }
        return;
    }
    int sp[3] = {0, 0, 0}, sn[3] = {0, 0, 0};
    double a = roll * -1.0 + pitch * 1.0;
    double b = roll * 1.0 + pitch * 1.0;
    double aa = a >= 0.0 ? a : -a;
    double ab = b >= 0.0 ? b : -b;
    double hi = aa > ab ? aa : ab;
    int rp_sat = 0;
    if (hi > 0.5) {
        double k = 0.5 / hi;
        a *= k; b *= k; aa *= k; ab *= k;
        hi = 0.5;
        thrust = 0.5;
        rp_sat = 1;
    } else if (thrust + hi > 1.0) {
        thrust = 1.0 - hi;
        rp_sat = 1;
    } else if (thrust < hi) {
        thrust = hi;
    }
    if (rp_sat) {
        sp[0] = roll > 0.0; sp[1] = pitch > 0.0;
        sn[0] = roll < 0.0; sn[1] = pitch < 0.0;
    }
    if (yaw > 0.0) {
        double r1 = 1.0 - thrust - aa, r2 = thrust - ab;
        double room = r2 < r1 ? r2 : r1;  /* Python's min(r1, r2) */
        if (yaw > room) {
            sp[2] = 1;
            yaw = room > 0.0 ? room : 0.0;
        }
    } else if (yaw < 0.0) {
        double r1 = thrust - aa, r2 = 1.0 - thrust - ab;
        double room = r2 < r1 ? r2 : r1;  /* Python's min(r1, r2) */
        if (-yaw > room) {
            sn[2] = 1;
            yaw = room > 0.0 ? -room : 0.0;
        }
    }
    double mm[4] = {thrust + a + yaw, thrust - a + yaw, thrust + b - yaw, thrust - b - yaw};
    for (int i = 0; i < 3; i++) {
        s->sat_pos[i] = sp[i];
        s->sat_neg[i] = sn[i];
    }
    for (int i = 0; i < 4; i++) s->thrusts[i] = mm[i];
    if (s->mdl_inv2f == 0.0) {
        for (int i = 0; i < 4; i++) s->esc[i] = thrust_to_esc(s, mm[i]);
        return;
    }
    for (int i = 0; i < 4; i++) {
        double u = mm[i] > 0.0 ? (sqrt(s->mdl_a2 + s->mdl_4f * mm[i]) - s->mdl_a) * s->mdl_inv2f
                               : 0.0;
        s->esc[i] = u < 1.0 ? u : 1.0;
    }
}

/* One physics step of the inner loop; the ESC commands land in s->esc. */
void cd_step_rate(InnerLoop *s, double p, double q, double r) {
    rate(s, p, q, r);
    mix(s);
}

/* The same, with an attitude update first (an attitude-rate tick). */
void cd_step_attitude_rate(InnerLoop *s, double phi, double theta, double psi,
                           double p, double q, double r) {
    attitude(s, phi, theta, psi);
    rate(s, p, q, r);
    mix(s);
}
