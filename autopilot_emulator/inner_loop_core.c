/* The autopilot's numerics (declarations and the port's rules in inner_loop_core.h). */

#include "inner_loop_core.h"

#include <string.h>

void rate_reset(InnerLoop *s) {
    for (int i = 0; i < 3; i++) {
        s->integral[i] = 0.0;
        s->accel[i] = 0.0;
    }
    s->has_prev = 0;
}

/* AttitudeController.update with quat_from_euler(phi, theta, psi) as the attitude. */
void attitude(InnerLoop *s, double phi, double theta, double psi) {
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
void rate(InnerLoop *s, double p, double q, double r) {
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
        double k = e[i] * s->rate_i_fade;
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

/* QuadXMixer.mix (motor 1 mirrors motor 0 in roll and pitch, motor 3 mirrors motor 2; yaw
 * factors 1 1 -1 -1: the symmetry mixer.py checks at import). */
void mix(InnerLoop *s) {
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
    double a = roll * s->mix_r0 + pitch * s->mix_p0;
    double b = roll * s->mix_r2 + pitch * s->mix_p2;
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

void position_reset(PositionLoop *c) {
    for (int i = 0; i < 3; i++) {
        c->vel_int[i] = 0.0;
        c->vel_dot[i] = 0.0;
        c->vel_sp[i] = 0.0;
        c->acc_sp[i] = 0.0;
        c->thr_sp[i] = 0.0;
    }
    c->thr_sp[2] = -c->hover;
    c->has_prev = 0;
}

static double add_if_not_nan(double setpoint, double addition) {
    if (setpoint != setpoint) return addition;
    if (addition != addition) return setpoint;
    return setpoint + addition;
}

/* _constrain_xy: v + f limited to max_norm, keeping as much of v as fits. */
static void constrain_xy(double vx, double vy, double fx, double fy, double max_norm,
                         double *ox, double *oy) {
    if (fx != fx || fy != fy) fx = fy = 0.0;
    double sx = vx + fx, sy = vy + fy;
    if (sqrt(sx * sx + sy * sy) <= max_norm) {
        *ox = sx; *oy = sy;
        return;
    }
    double vn = sqrt(vx * vx + vy * vy);
    if (vn >= max_norm) {
        *ox = vx / vn * max_norm; *oy = vy / vn * max_norm;
        return;
    }
    double fn = sqrt(fx * fx + fy * fy);
    if (fn < 1e-6) {
        *ox = sx; *oy = sy;
        return;
    }
    double ux = fx / fn, uy = fy / fn;
    double b = vx * ux + vy * uy;
    double c = vn * vn - max_norm * max_norm;
    double t = -b + sqrt(b * b - c);
    *ox = vx + ux * t; *oy = vy + uy * t;
}

static void limit_tilt(double *b, double max_angle) {
    double dot = pmin(pmax(b[2], -1.0), 1.0);
    double angle = acos(dot);
    if (angle <= max_angle) return;
    double rx = b[0], ry = b[1];
    double n = sqrt(rx * rx + ry * ry);
    if (n < 1e-7) {
        rx = 1.0; ry = 0.0; n = 1.0;
    }
    double k = sin(max_angle) / n;
    b[0] = rx * k;
    b[1] = ry * k;
    b[2] = cos(max_angle);
}

/* PositionController.update; tilt_max NaN for None. The thrust vector lands in thr_sp. */
void position(PositionLoop *c, const double *pos, const double *vel, const double *pos_sp,
              const double *vel_sp, const double *acc_sp, double tilt_max) {
    double dt = c->dt;
    double vx = vel[0], vy = vel[1], vz = vel[2];
    double *vd = c->vel_dot;
    if (c->has_prev) {
        double a = c->veld_alpha;
        double k = 1.0 / dt;
        vd[0] += a * ((vx - c->prev_vel[0]) * k - vd[0]);
        vd[1] += a * ((vy - c->prev_vel[1]) * k - vd[1]);
        vd[2] += a * ((vz - c->prev_vel[2]) * k - vd[2]);
    }
    for (int i = 0; i < 3; i++) c->prev_vel[i] = vel[i];
    c->has_prev = 1;

    double px = (pos_sp[0] - pos[0]) * c->pos_p[0];
    double py = (pos_sp[1] - pos[1]) * c->pos_p[1];
    double pz = (pos_sp[2] - pos[2]) * c->pos_p[2];
    double sx = add_if_not_nan(vel_sp[0], px);
    double sy = add_if_not_nan(vel_sp[1], py);
    double sz = add_if_not_nan(vel_sp[2], pz);
    px = px != px ? 0.0 : px;
    py = py != py ? 0.0 : py;
    double vmax = c->vel_max_xy;
    if (sx * sx + sy * sy > vmax * vmax) constrain_xy(px, py, sx - px, sy - py, vmax, &sx, &sy);
    if (sz == sz) sz = sz < -c->vel_max_up ? -c->vel_max_up : pmin(sz, c->vel_max_dn);
    c->vel_sp[0] = sx; c->vel_sp[1] = sy; c->vel_sp[2] = sz;

    const double *vp = c->vel_p, *vi = c->vel_i, *vdg = c->vel_d;
    double *vint = c->vel_int;
    double ex = sx - vx, ey = sy - vy, ez = sz - vz;
    double ax = add_if_not_nan(acc_sp[0], ex * vp[0] + vint[0] - vd[0] * vdg[0]);
    double ay = add_if_not_nan(acc_sp[1], ey * vp[1] + vint[1] - vd[1] * vdg[1]);
    double az = add_if_not_nan(acc_sp[2], ez * vp[2] + vint[2] - vd[2] * vdg[2]);
    ax = ax != ax ? 0.0 : ax;
    ay = ay != ay ? 0.0 : ay;
    az = az != az ? 0.0 : az;
    c->acc_sp[0] = ax; c->acc_sp[1] = ay; c->acc_sp[2] = az;

    double hover = c->hover;
    double n = sqrt(ax * ax + ay * ay + c->gravity * c->gravity);
    double b[3] = {-ax / n, -ay / n, c->gravity / n};
    if (tilt_max == tilt_max)
        limit_tilt(b, tilt_max);
    else if (b[2] < c->cos_tilt_max)
        limit_tilt(b, c->tilt_max);
    double collective = (az * (hover / c->gravity) - hover) / b[2];
    collective = pmin(collective, -c->thr_min);
    double tx = b[0] * collective, ty = b[1] * collective, tz = b[2] * collective;

    if ((tz >= -c->thr_min && ez >= 0.0) || (tz <= -c->thr_max && ez <= 0.0)) ez = 0.0;
    double thr_xy = sqrt(tx * tx + ty * ty);
    double tmax2 = c->thr_max * c->thr_max;
    double alloc_xy = pmin(thr_xy, c->thr_xy_marg);
    tz = pmax(tz, -sqrt(tmax2 - alloc_xy * alloc_xy));
    double max_xy = sqrt(pmax(tmax2 - tz * tz, 0.0));
    if (thr_xy > max_xy) {
        double k = max_xy / thr_xy;
        tx *= k;
        ty *= k;
    }
    double kprod = c->gravity / hover;
    double ax_prod = tx * kprod, ay_prod = ty * kprod;
    if (ax * ax + ay * ay > ax_prod * ax_prod + ay_prod * ay_prod) {
        double arw = 2.0 / vp[0];
        ex -= arw * (ax - ax_prod);
        ey -= arw * (ay - ay_prod);
    }
    if (ex == ex) vint[0] += ex * vi[0] * dt;
    if (ey == ey) vint[1] += ey * vi[1] * dt;
    if (ez == ez) {
        double v = vint[2] + ez * vi[2] * dt;
        vint[2] = v > c->gravity ? c->gravity : pmax(v, -c->gravity);
    }
    c->thr_sp[0] = tx; c->thr_sp[1] = ty; c->thr_sp[2] = tz;
}

/* quat_from_dcm_columns (frames.py). */
static void quat_from_dcm_columns(const double *bx, const double *by, const double *bz,
                                  double *q) {
    double r00 = bx[0], r10 = bx[1], r20 = bx[2];
    double r01 = by[0], r11 = by[1], r21 = by[2];
    double r02 = bz[0], r12 = bz[1], r22 = bz[2];
    double tr = r00 + r11 + r22;
    double s;
    if (tr > 0.0) {
        s = 2.0 * sqrt(tr + 1.0);
        q[0] = 0.25 * s; q[1] = (r21 - r12) / s; q[2] = (r02 - r20) / s; q[3] = (r10 - r01) / s;
    } else if (r00 > r11 && r00 > r22) {
        s = 2.0 * sqrt(1.0 + r00 - r11 - r22);
        q[0] = (r21 - r12) / s; q[1] = 0.25 * s; q[2] = (r01 + r10) / s; q[3] = (r02 + r20) / s;
    } else if (r11 > r22) {
        s = 2.0 * sqrt(1.0 + r11 - r00 - r22);
        q[0] = (r02 - r20) / s; q[1] = (r01 + r10) / s; q[2] = 0.25 * s; q[3] = (r12 + r21) / s;
    } else {
        s = 2.0 * sqrt(1.0 + r22 - r00 - r11);
        q[0] = (r10 - r01) / s; q[1] = (r02 + r20) / s; q[2] = (r12 + r21) / s; q[3] = 0.25 * s;
    }
}

/* thrust_to_attitude: attitude quaternion q and collective thrust (returned) of thr at yaw. */
double thrust_to_attitude(const double *thr, double yaw, double *q) {
    double bz[3] = {-thr[0], -thr[1], -thr[2]};
    double n = sqrt(bz[0] * bz[0] + bz[1] * bz[1] + bz[2] * bz[2]);
    if (n < 1e-7) {
        bz[0] = 0.0; bz[1] = 0.0; bz[2] = 1.0; n = 1.0;
    }
    bz[0] /= n;
    bz[1] /= n;
    bz[2] /= n;
    double yc0 = -sin(yaw), yc1 = cos(yaw);
    double bx[3] = {yc1 * bz[2], -yc0 * bz[2], yc0 * bz[1] - yc1 * bz[0]};
    if (bz[2] < 0.0) {
        bx[0] = -bx[0]; bx[1] = -bx[1]; bx[2] = -bx[2];
    }
    if (fabs(bz[2]) < 1e-6) {
        bx[0] = 0.0; bx[1] = 0.0; bx[2] = 1.0;
    }
    double m = sqrt(bx[0] * bx[0] + bx[1] * bx[1] + bx[2] * bx[2]);
    bx[0] /= m;
    bx[1] /= m;
    bx[2] /= m;
    double by[3] = {bz[1] * bx[2] - bz[2] * bx[1], bz[2] * bx[0] - bz[0] * bx[2],
                    bz[0] * bx[1] - bz[1] * bx[0]};
    quat_from_dcm_columns(bx, by, bz, q);
    return sqrt(thr[0] * thr[0] + thr[1] * thr[1] + thr[2] * thr[2]);
}

static void nav_push(double (*rows)[6], int *n, int max, const double *row) {
    if (*n == max) {
        memmove(rows[0], rows[1], sizeof(double) * 6 * (size_t)(max - 1));
        *n = max - 1;
    }
    memcpy(rows[*n], row, sizeof(double) * 6);
    *n += 1;
}

/* One tick of SensorSuite.sample and NavigationEstimator.step into nv (a copy): 0 where the
 * tick is left to Python (a GPS sample, a fusion due, the noise block used up, an estimate
 * about to lose its validity). */
int nav_tick(Nav *nv, const double *noise, ptrdiff_t noise_len, double now, const double *tpos,
             const double *tvel, double roll, double pitch, double yaw_t, double p, double q,
             double r) {
    if (nv->sticks % nv->gps_div == 0) return 0;
    if (nv->since + 1 >= nv->fuse_every) return 0;
    if (nv->nk + NAV_NOISE > noise_len) return 0;
    if (!(now - nv->last_gps_f <= nv->noaid) || !(now - nv->last_hgt_f <= nv->noaid)) return 0;
    const double *w = noise + nv->nk;
    nv->nk += NAV_NOISE;
    long tick = nv->sticks;
    nv->sticks = tick + 1;
    double dt = nv->tick_s;
    double cr = cos(roll), sr = sin(roll), cp = cos(pitch), sp = sin(pitch);
    double cy = cos(yaw_t), sy = sin(yaw_t);
    double r00 = cp * cy, r01 = sr * sp * cy - cr * sy, r02 = cr * sp * cy + sr * sy;
    double r10 = cp * sy, r11 = sr * sp * sy + cr * cy, r12 = cr * sp * sy - sr * cy;
    double r20 = -sp, r21 = sr * cp, r22 = cr * cp;
    double fn, fe, fd;
    if (!nv->has_prev) {
        fn = 0.0;
        fe = 0.0;
        fd = -nv->gravity * dt;
    } else {
        fn = tvel[0] - nv->prev[0];
        fe = tvel[1] - nv->prev[1];
        fd = tvel[2] - nv->prev[2] - nv->gravity * dt;
    }
    nv->has_prev = 1;
    for (int i = 0; i < 3; i++) nv->prev[i] = tvel[i];
    double sa = nv->acc_sig * dt;
    nv->dvb[0] = r00 * fn + r10 * fe + r20 * fd + nv->ab[0] * dt + sa * w[0];
    nv->dvb[1] = r01 * fn + r11 * fe + r21 * fd + nv->ab[1] * dt + sa * w[1];
    nv->dvb[2] = r02 * fn + r12 * fe + r22 * fd + nv->ab[2] * dt + sa * w[2];
    double sg = nv->gyr_sig;
    nv->gyr[0] = p + nv->gb[0] + sg * w[3];
    nv->gyr[1] = q + nv->gb[1] + sg * w[4];
    nv->gyr[2] = r + nv->gb[2] + sg * w[5];
    nv->ge[0] = nv->a_gps * nv->ge[0] + nv->q_gps * nv->wh * w[12];
    nv->ge[1] = nv->a_gps * nv->ge[1] + nv->q_gps * nv->wh * w[13];
    nv->ge[2] = nv->a_gps * nv->ge[2] + nv->q_gps * nv->wv * w[14];
    nv->be = nv->a_baro * nv->be + nv->q_baro * nv->bw * w[15];
    double row[6] = {tpos[0], tpos[1], tpos[2], tvel[0], tvel[1], tvel[2]};
    nav_push(nv->th, &nv->th_n, nv->th_max, row);
    nv->baro_now = tick % nv->baro_div == 0;
    if (nv->baro_now) {
        nv->baro_alt = -tpos[2] + nv->be + nv->bn * w[16];
        nv->n_baro += 1;
    }
    nv->mag_now = tick % nv->mag_div == 0;
    if (nv->mag_now) {
        double bn = nv->field[0], be = nv->field[1], bd = nv->field[2], sm = nv->mn;
        nv->mag[0] = r00 * bn + r10 * be + r20 * bd + sm * w[17];
        nv->mag[1] = r01 * bn + r11 * be + r21 * bd + sm * w[18];
        nv->mag[2] = r02 * bn + r12 * be + r22 * bd + sm * w[19];
        nv->n_mag += 1;
    }
    /* NavigationEstimator.step, no GPS this tick. */
    double yaw = nv->yaw + (nv->gyr[1] * sr + (nv->gyr[2] - nv->gbz) * cr) / cp * dt;
    if (yaw > M_PI)
        yaw -= nv->two_pi;
    else if (yaw < -M_PI)
        yaw += nv->two_pi;
    nv->yaw = yaw;
    double p01 = nv->py[1], p11 = nv->py[2];
    nv->py[0] += -2.0 * dt * p01 + dt * dt * p11 + nv->q_yaw;
    nv->py[1] = p01 - dt * p11;
    nv->py[2] = p11 + nv->q_gb;
    cy = cos(yaw);
    sy = sin(yaw);
    double dx = nv->dvb[0], dy = nv->dvb[1], dz = nv->dvb[2];
    dx -= nv->bias[0] * dt;
    dy -= nv->bias[1] * dt;
    dz -= nv->bias[2] * dt;
    double spcy = sp * cy, spsy = sp * sy;
    double dvn = cp * cy * dx + (sr * spcy - cr * sy) * dy + (cr * spcy + sr * sy) * dz;
    double dve = cp * sy * dx + (sr * spsy + cr * cy) * dy + (cr * spsy - sr * cy) * dz;
    double dvd = -sp * dx + sr * cp * dy + cr * cp * dz + nv->g_dt;
    double half_dt = 0.5 * dt;
    double *ps = nv->pos, *vs = nv->vel;
    double p0 = ps[0] + (vs[0] + vs[0] + dvn) * half_dt;
    double p1 = ps[1] + (vs[1] + vs[1] + dve) * half_dt;
    double p2 = ps[2] + (vs[2] + vs[2] + dvd) * half_dt;
    double v0 = vs[0] + dvn, v1 = vs[1] + dve, v2 = vs[2] + dvd;
    ps[0] = p0; ps[1] = p1; ps[2] = p2;
    vs[0] = v0; vs[1] = v1; vs[2] = v2;
    double erow[6] = {p0, p1, p2, v0, v1, v2};
    nav_push(nv->eh, &nv->eh_n, nv->eh_max, erow);
    if (nv->baro_now) {
        nv->baro_sum += nv->baro_alt;
        nv->baro_n += 1;
    }
    nv->eticks += 1;
    nv->since += 1;
    return 1;
}
