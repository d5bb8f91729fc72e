/* The compiled inner loop's Python extension (autopilot_emulator._inner_loop): the Loop type
 * that holds one autopilot's control state, the frames run in C, and the OFFBOARD tick.
 *
 * The numerics (control cascade, mixer, sensors and estimator prediction) are in
 * inner_loop_core.c, with no Python in them; this file binds them to Python, configured from
 * the Python classes' own numbers (compiled.py), and ports the tick around them. Both backends
 * give the same commands to the last bit (tests/test_inner_loop.py flies both); the Python
 * classes stay the reference and the fallback where no C compiler or no Python headers exist;
 * autopilot_emulator/compiled.py builds this file and inner_loop_core.c into the extension.
 *
 * Besides one step at a time (step_rate, step_attitude_rate), ``advance`` runs whole frames for
 * a set of vehicles: each vehicle's loop reads its FDM state through the bound getters, writes
 * its four ESC commands through the bound setters, and then every FDM runs one frame (JSBSim's
 * own run method, called from here). Between two position-loop ticks nothing else happens in a
 * frame, so LockstepSim hands such stretches to ``advance`` and saves the Python interpreter's
 * work per frame.
 *
 * ``offboard_tick`` runs a whole position-loop tick of a vehicle flying OFFBOARD (the
 * airframe's health check, the estimate, Commander.update's OFFBOARD path and the position
 * loop, ported from airframe.py, commander.py and autopilot.py the same way) and declines,
 * changing nothing, wherever the Python tick would do anything else (a crash, a lost stream,
 * the land detector counting): the Python tick then runs. Its constants (the acceleration
 * clamp, the type_mask bits, the land detector's thresholds, the yaw lead bound, the airframe's
 * lat/lon -> NED and wow threshold) come from Python in configure_offboard; none is written
 * here.
 *
 * Every frame also adds the battery current of its ESC commands to the loop's charge counter
 * (``configure_battery``, ``battery_drawn``): the same sum, in the same order, as
 * ``sim_bridge.battery.Battery.frame`` makes on the Python path, so the charge drawn is the same
 * to the bit whichever path ran the frames. A compiled OFFBOARD tick declines (the Python tick
 * runs) once the counter reaches ``battery_limit``: the charge at which the commander's next
 * battery event is due.
 *
 * Build flags keep the arithmetic IEEE: no -ffast-math, no contraction into FMA.
 */

#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <string.h>

#include "inner_loop_core.h"

/* -- the Python type ------------------------------------------------------------------- */

#define N_GET 13 /* p, q, r, phi, theta, psi, lat, lon, hagl, vn, ve, vd, wow */
#define N_SET 4
#define NAV_CONSTS 34 /* nav_begin: SensorSuite.compiled_consts + NavigationEstimator's */
#define NAV_STATE 44

/* The commander's OFFBOARD tick (Commander.update in OFFBOARD, armed and airborne, with the
 * airframe's health check and the estimate before it), for Loop.offboard_tick. */
typedef struct {
    /* FDM units and the airframe's constants (F450Airframe.compiled_consts). */
    double ft_to_m, lat0, lon0, k_north, k_east, crash_speed, flip_cos, wow_contact;
    /* Parameters. */
    double of_loss_t, xy_vel_max, z_vel_max_up, z_vel_max_dn, yawrate_max;
    double lnd_z_vel_max, lnd_xy_vel_max, thr_hover, thr_min, dt;
    /* The commander's constants (compiled.offboard_rules). */
    double max_accel, yaw_lim, lnd_low_thr_frac, lnd_descend_vel, lnd_descend_below;
    /* The type_mask bits of x y z vx vy vz afx afy afz yaw yaw_rate (compiled.TYPE_MASK_BITS). */
    long ign[11];
    int configured;
    /* The OFFBOARD setpoint (PositionTarget). */
    int has_sp, frame_body;
    long mask;
    double sp[11]; /* x y z vx vy vz afx afy afz yaw yaw_rate */
    /* Tick state (fast_begin) and the last compiled tick's results (fast_state). */
    double offboard_time, yaw_sp, yawspeed, air_speed, thrust_sp;
    int was_on_ground;
    double est[9]; /* n e d vn ve vd roll pitch yaw */
    double last_now;
    long ticks;
    double bat_limit; /* charge counter value from which the tick is left to Python */
} Offboard;

typedef struct {
    PyObject_HEAD
    InnerLoop s;
    PositionLoop pc;
    Offboard ob;
    int att_div;
    double fixed; /* ESC command of every motor while >= 0 (off / idle); < 0: controlled */
    int frozen;   /* a crashed FDM: no run */
    /* Battery charge counter (configure_battery); off until configured. */
    int bat_on;
    double bat_c[3];    /* per motor: I(u) = u (c1 + u (c2 + u c3)), A, clamped at 0 */
    double bat_base_a;  /* current with the motors stopped (avionics), A */
    double bat_drain_a; /* > 0: fixed drain current while any motor turns (SIM_BAT_DRAIN), A */
    double bat_dt;      /* frame length, s */
    double bat_max;     /* the counter stops here (SIM_BAT_MIN_PCT), A s */
    double bat_drawn;   /* charge drawn, A s */
    PyObject *get[N_GET];
    PyObject *set[N_SET];
    PyObject *run;
    /* A vehicle on sensors (nav_begin): its sensors and estimator, and their noise block. */
    int nav_on;
    Nav nav;
    PyObject *nav_noise_obj;
    Py_buffer nav_noise;
    int nav_has_noise;
} LoopObject;

static int loop_traverse(LoopObject *self, visitproc visit, void *arg) {
    Py_VISIT(self->nav_noise_obj);
    for (int i = 0; i < N_GET; i++) Py_VISIT(self->get[i]);
    for (int i = 0; i < N_SET; i++) Py_VISIT(self->set[i]);
    Py_VISIT(self->run);
    return 0;
}

static void nav_release(LoopObject *self) {
    if (self->nav_has_noise) {
        PyBuffer_Release(&self->nav_noise);
        self->nav_has_noise = 0;
    }
    Py_CLEAR(self->nav_noise_obj);
}

static int loop_clear(LoopObject *self) {
    nav_release(self);
    for (int i = 0; i < N_GET; i++) Py_CLEAR(self->get[i]);
    for (int i = 0; i < N_SET; i++) Py_CLEAR(self->set[i]);
    Py_CLEAR(self->run);
    return 0;
}

static void loop_dealloc(LoopObject *self) {
    PyObject_GC_UnTrack(self);
    loop_clear(self);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

static int loop_init(LoopObject *self, PyObject *args, PyObject *kwds) {
    double dt;
    int att_div;
    static char *kwlist[] = {"dt", "att_div", NULL};
    if (!PyArg_ParseTupleAndKeywords(args, kwds, "di", kwlist, &dt, &att_div)) return -1;
    if (!(dt > 0.0) || att_div < 1) {
        PyErr_SetString(PyExc_ValueError, "dt must be > 0 and att_div >= 1");
        return -1;
    }
    memset(&self->s, 0, sizeof(InnerLoop));
    memset(&self->pc, 0, sizeof(PositionLoop));
    memset(&self->ob, 0, sizeof(Offboard));
    self->s.rate_dt = dt;
    self->s.q_sp[0] = 1.0;
    self->att_div = att_div;
    self->fixed = 0.0;
    self->frozen = 0;
    self->bat_on = 0;
    self->bat_drawn = 0.0;
    self->ob.bat_limit = INFINITY;
    return 0;
}

/* The battery current of one frame's ESC commands (Battery.frame_current_a), A. */
static double frame_current(const LoopObject *L, const double *u) {
    if (L->bat_drain_a > 0.0) {
        int on = u[0] > 0.0 || u[1] > 0.0 || u[2] > 0.0 || u[3] > 0.0;
        return on ? L->bat_base_a + L->bat_drain_a : L->bat_base_a;
    }
    double total = L->bat_base_a;
    for (int i = 0; i < 4; i++) {
        double x = u[i];
        double a = x * (L->bat_c[0] + x * (L->bat_c[1] + x * L->bat_c[2]));
        total = total + (a > 0.0 ? a : 0.0);
    }
    return total;
}

/* One frame's charge into the counter (Battery.frame). */
static void battery_frame(LoopObject *L, const double *u) {
    double d = L->bat_drawn + frame_current(L, u) * L->bat_dt;
    L->bat_drawn = d > L->bat_max ? L->bat_max : d;
}

static PyObject *esc_tuple(const InnerLoop *s) {
    return Py_BuildValue("(dddd)", s->esc[0], s->esc[1], s->esc[2], s->esc[3]);
}

/* The n floats of the one tuple argument of ``args`` into out. */
static int tuple_doubles(PyObject *args, Py_ssize_t n, double *out, const char *what) {
    PyObject *t;
    if (!PyArg_ParseTuple(args, "O!", &PyTuple_Type, &t)) return -1;
    if (PyTuple_GET_SIZE(t) != n) {
        PyErr_Format(PyExc_TypeError, "%s takes a tuple of %zd floats, got %zd", what, n,
                     PyTuple_GET_SIZE(t));
        return -1;
    }
    for (Py_ssize_t i = 0; i < n; i++) {
        out[i] = PyFloat_AsDouble(PyTuple_GET_ITEM(t, i));
        if (out[i] == -1.0 && PyErr_Occurred()) return -1;
    }
    return 0;
}

static PyObject *loop_configure(LoopObject *self, PyObject *args) {
    double v[30];
    if (tuple_doubles(args, 30, v, "configure") < 0) return NULL;
    InnerLoop *s = &self->s;
    for (int i = 0; i < 3; i++) {
        s->rate_kp[i] = v[i];
        s->rate_ki[i] = v[3 + i];
        s->rate_kd[i] = v[6 + i];
        s->rate_int_lim[i] = v[9 + i];
        s->att_kp[i] = v[13 + i];
        s->att_rate_lim[i] = v[17 + i];
    }
    s->rate_alpha = v[12];
    s->att_yaw_w = v[16];
    s->mdl_f = v[20];
    s->mdl_a = v[21];
    s->mdl_a2 = v[22];
    s->mdl_4f = v[23];
    s->mdl_inv2f = v[24];
    s->rate_i_fade = v[25];
    s->mix_r0 = v[26];
    s->mix_p0 = v[27];
    s->mix_r2 = v[28];
    s->mix_p2 = v[29];
    Py_RETURN_NONE;
}

static PyObject *loop_set_setpoint(LoopObject *self, PyObject *const *args, Py_ssize_t n) {
    if (n != 7) {
        PyErr_SetString(PyExc_TypeError, "set_setpoint(qw, qx, qy, qz, thrust, yawspeed, landed)");
        return NULL;
    }
    double v[6];
    for (int i = 0; i < 6; i++) {
        v[i] = PyFloat_AsDouble(args[i]);
        if (v[i] == -1.0 && PyErr_Occurred()) return NULL;
    }
    int landed = PyObject_IsTrue(args[6]);
    if (landed < 0) return NULL;
    for (int i = 0; i < 4; i++) self->s.q_sp[i] = v[i];
    self->s.thrust = v[4];
    self->s.yawspeed = v[5];
    self->s.landed = landed;
    self->s.rates_direct = 0;
    Py_RETURN_NONE;
}

/* Body-rate setpoints straight to the rate loop (the attitude step skipped), as PX4's
 * mc_rate_control takes an offboard vehicle_rates_setpoint; clamped to the rate limits. */
static PyObject *loop_set_rates(LoopObject *self, PyObject *const *args, Py_ssize_t n) {
    if (n != 5) {
        PyErr_SetString(PyExc_TypeError, "set_rates(p, q, r, thrust, landed)");
        return NULL;
    }
    double v[4];
    for (int i = 0; i < 4; i++) {
        v[i] = PyFloat_AsDouble(args[i]);
        if (v[i] == -1.0 && PyErr_Occurred()) return NULL;
    }
    int landed = PyObject_IsTrue(args[4]);
    if (landed < 0) return NULL;
    InnerLoop *s = &self->s;
    for (int i = 0; i < 3; i++) s->rates_sp[i] = clampd(v[i], s->att_rate_lim[i]);
    s->thrust = v[3];
    s->yawspeed = 0.0;
    s->landed = landed;
    s->rates_direct = 1;
    Py_RETURN_NONE;
}

static PyObject *loop_set_mode(LoopObject *self, PyObject *args) {
    double fixed;
    int frozen;
    if (!PyArg_ParseTuple(args, "dp", &fixed, &frozen)) return NULL;
    self->fixed = fixed;
    self->frozen = frozen;
    Py_RETURN_NONE;
}

static PyObject *loop_configure_position(LoopObject *self, PyObject *args) {
    double v[24];
    if (tuple_doubles(args, 24, v, "configure_position") < 0) return NULL;
    PositionLoop *c = &self->pc;
    if (!(v[22] > 0.0)) {
        PyErr_SetString(PyExc_ValueError, "position-loop dt must be > 0");
        return NULL;
    }
    for (int i = 0; i < 3; i++) {
        c->pos_p[i] = v[i];
        c->vel_p[i] = v[3 + i];
        c->vel_i[i] = v[6 + i];
        c->vel_d[i] = v[9 + i];
    }
    c->hover = v[12];
    c->thr_min = v[13];
    c->thr_max = v[14];
    c->thr_xy_marg = v[15];
    c->tilt_max = v[16];
    c->cos_tilt_max = v[17];
    c->vel_max_xy = v[18];
    c->vel_max_up = v[19];
    c->vel_max_dn = v[20];
    c->veld_alpha = v[21];
    c->dt = v[22];
    c->gravity = v[23];
    Py_RETURN_NONE;
}

static PyObject *loop_reset_position(LoopObject *self, PyObject *unused) {
    position_reset(&self->pc);
    Py_RETURN_NONE;
}

static int doubles(PyObject *const *args, Py_ssize_t n, Py_ssize_t want, double *out);
static int read_double(PyObject *getter, double *out);

/* position(n, e, d, vn, ve, vd, pos_sp x3, vel_sp x3, acc_sp x3, tilt_max, yaw, yawspeed,
 * landed) -> (qw, qx, qy, qz, thrust): the position step, its attitude setpoint taken as the
 * inner loop's (set_setpoint) in the same call. */
static PyObject *loop_position(LoopObject *self, PyObject *const *args, Py_ssize_t n) {
    double v[18];
    if (n != 19) {
        PyErr_SetString(PyExc_TypeError, "position() takes 19 arguments");
        return NULL;
    }
    if (doubles(args, 18, 18, v) < 0) return NULL;
    int landed = PyObject_IsTrue(args[18]);
    if (landed < 0) return NULL;
    PositionLoop *c = &self->pc;
    if (!(c->dt > 0.0)) {
        PyErr_SetString(PyExc_RuntimeError, "position loop not configured");
        return NULL;
    }
    position(c, v, v + 3, v + 6, v + 9, v + 12, v[15]);
    InnerLoop *s = &self->s;
    s->thrust = thrust_to_attitude(c->thr_sp, v[16], s->q_sp);
    s->yawspeed = v[17];
    s->landed = landed;
    s->rates_direct = 0;
    return Py_BuildValue("(ddddd)", s->q_sp[0], s->q_sp[1], s->q_sp[2], s->q_sp[3], s->thrust);
}

static PyObject *loop_configure_offboard(LoopObject *self, PyObject *args) {
    Offboard *o = &self->ob;
    long *b = o->ign;
    if (!PyArg_ParseTuple(args, "(dddddddd)(dddddddddd)(ddddd)(lllllllllll)", &o->ft_to_m,
                          &o->lat0, &o->lon0, &o->k_north, &o->k_east, &o->crash_speed,
                          &o->flip_cos, &o->wow_contact, &o->of_loss_t, &o->xy_vel_max,
                          &o->z_vel_max_up, &o->z_vel_max_dn, &o->yawrate_max,
                          &o->lnd_z_vel_max, &o->lnd_xy_vel_max, &o->thr_hover, &o->thr_min,
                          &o->dt, &o->max_accel, &o->yaw_lim, &o->lnd_low_thr_frac,
                          &o->lnd_descend_vel, &o->lnd_descend_below, &b[0], &b[1], &b[2],
                          &b[3], &b[4], &b[5], &b[6], &b[7], &b[8], &b[9], &b[10])) {
        o->configured = 0;
        return NULL;
    }
    o->configured = 1;
    Py_RETURN_NONE;
}

static PyObject *loop_set_offboard(LoopObject *self, PyObject *args) {
    Offboard *o = &self->ob;
    int body;
    if (!PyArg_ParseTuple(args, "lp(ddddddddddd)", &o->mask, &body, &o->sp[0], &o->sp[1],
                          &o->sp[2], &o->sp[3], &o->sp[4], &o->sp[5], &o->sp[6], &o->sp[7],
                          &o->sp[8], &o->sp[9], &o->sp[10]))
        return NULL;
    o->frame_body = body;
    o->has_sp = 1;
    Py_RETURN_NONE;
}

/* A prepared OFFBOARD tick: everything up to the position loop, nothing changed yet. */
typedef struct {
    double pos[3], vel[3], ps[3], vs[3], as[3];
    double yaw_sp, yawspeed, ysp, new_air_speed, phi, theta, yaw;
    int on_ground;
    Nav nav; /* a vehicle on sensors: its sensors and estimator after this tick */
} Prepared;

/* The airframe's health check, the estimate and Commander.update's OFFBOARD path, from the
 * FDM state now and the tick state in o: 1 with the tick in pre, 0 where the Python tick must
 * run (a crash, a lost stream, the land detector counting), -1 on a Python error. */
static int fast_prepare(LoopObject *self, double now, Prepared *pre) {
    Offboard *o = &self->ob;
    double v[N_GET];
    for (int i = 0; i < N_GET; i++)
        if (read_double(self->get[i], &v[i]) < 0) return -1;
    double p = v[0], q = v[1], r = v[2], phi = v[3], theta = v[4], psi = v[5];
    double lat = v[6], lon = v[7], hagl = v[8], fvn = v[9], fve = v[10], fvd = v[11];
    /* F450Airframe._health */
    double total = phi + theta + psi + p + q + r + lat + lon + hagl + fvn + fve + fvd;
    if (!isfinite(total)) return 0;
    int on_ground = v[12] > o->wow_contact;
    double speed = o->ft_to_m * sqrt(fvn * fvn + fve * fve + fvd * fvd);
    if (on_ground && !o->was_on_ground) {
        double impact = pmax(speed, o->air_speed);
        if (impact > o->crash_speed) return 0;
    }
    if (cos(phi) * cos(theta) < o->flip_cos) return 0;
    pre->on_ground = on_ground;
    pre->new_air_speed = on_ground ? 0.0 : speed;
    /* The estimate (read_position_velocity, wrap_pi of the heading). */
    double *pos = pre->pos, *vel = pre->vel;
    pos[0] = (lat - o->lat0) * o->k_north;
    pos[1] = (lon - o->lon0) * o->k_east;
    pos[2] = -hagl * o->ft_to_m;
    vel[0] = fvn * o->ft_to_m;
    vel[1] = fve * o->ft_to_m;
    vel[2] = fvd * o->ft_to_m;
    double yaw = wrap_pi(psi);
    if (self->nav_on) {
        /* Autopilot._outer on sensors: sample, integrate, fly on the estimate. */
        Nav *nv = &pre->nav;
        memcpy(nv, &self->nav, sizeof(Nav));
        double tpos[3] = {pos[0], pos[1], pos[2]}, tvel[3] = {vel[0], vel[1], vel[2]};
        if (!nav_tick(nv, (const double *)self->nav_noise.buf,
                      self->nav_noise.len / (Py_ssize_t)sizeof(double), now, tpos, tvel, phi,
                      theta, yaw, p, q, r))
            return 0;
        for (int i = 0; i < 3; i++) {
            pos[i] = nv->pos[i];
            vel[i] = nv->vel[i];
        }
        double true_yaw = yaw;
        yaw = nv->yaw;
        nv->yaw_err = wrap_pi(yaw - true_yaw);
    }
    pre->phi = phi;
    pre->theta = theta;
    pre->yaw = yaw;
    /* Commander._failsafes: the OFFBOARD stream; a battery event due. */
    if (now - o->offboard_time > o->of_loss_t) return 0;
    if (self->bat_drawn >= o->bat_limit) return 0;
    /* Commander._offboard_setpoint. */
    long m = o->mask;
    const long *ign = o->ign;
    const double *sp = o->sp;
    double nan = NAN;
    double *ps = pre->ps, *vs = pre->vs, *as = pre->as;
    for (int i = 0; i < 3; i++) {
        ps[i] = m & ign[i] ? nan : sp[i];
        vs[i] = m & ign[3 + i] ? nan : sp[3 + i];
        as[i] = m & ign[6 + i] ? nan : sp[6 + i];
    }
    if (o->frame_body) {
        ps[0] = ps[1] = ps[2] = nan;
        double c = cos(yaw), s = sin(yaw);
        double vn = c * vs[0] - s * vs[1], ve = s * vs[0] + c * vs[1];
        double an = c * as[0] - s * as[1], ae = s * as[0] + c * as[1];
        vs[0] = vn; vs[1] = ve;
        as[0] = an; as[1] = ae;
    }
    double vmax = o->xy_vel_max;
    double vh = sqrt(vs[0] * vs[0] + vs[1] * vs[1]);
    if (vh > vmax) {
        vs[0] = vs[0] / vh * vmax;
        vs[1] = vs[1] / vh * vmax;
    }
    if (vs[2] == vs[2]) vs[2] = pmin(pmax(vs[2], -o->z_vel_max_up), o->z_vel_max_dn);
    double amax = o->max_accel;
    for (int i = 0; i < 3; i++)
        if (as[i] == as[i]) as[i] = pmin(pmax(as[i], -amax), amax);
    double yaw_sp = o->yaw_sp, yawspeed = 0.0;
    if (!(m & ign[9])) yaw_sp = wrap_pi(sp[9]);
    if (!(m & ign[10])) {
        double ymax = o->yawrate_max;
        yawspeed = pmin(pmax(sp[10], -ymax), ymax);
        if (m & ign[9]) { /* Commander._integrate_yaw */
            double y = wrap_pi(yaw_sp + yawspeed * o->dt);
            double err = wrap_pi(y - yaw);
            if (fabs(err) > o->yaw_lim) y = wrap_pi(yaw + copysign(o->yaw_lim, err));
            yaw_sp = y;
        }
    }
    /* Commander._land_detector, airborne: still counting nothing. */
    double low_thrust = o->thr_min + (o->thr_hover - o->thr_min) * o->lnd_low_thr_frac;
    int descend = (vs[2] == vs[2] && vs[2] > o->lnd_descend_vel) ||
                  (ps[2] == ps[2] && ps[2] > pos[2] + o->lnd_descend_below);
    int ground_contact = fabs(vel[2]) < o->lnd_z_vel_max &&
                         sqrt(vel[0] * vel[0] + vel[1] * vel[1]) < o->lnd_xy_vel_max && descend;
    if (ground_contact && o->thrust_sp <= low_thrust) return 0;
    pre->yaw_sp = yaw_sp;
    pre->yawspeed = yawspeed;
    pre->ysp = yaw_sp != yaw_sp ? yaw : yaw_sp; /* Autopilot._outer's yaw setpoint */
    return 1;
}

/* The prepared tick's position loop and inner setpoint; the tick state moves on. */
static void fast_commit(LoopObject *self, const Prepared *pre, double now) {
    Offboard *o = &self->ob;
    o->last_now = now;
    PositionLoop *c = &self->pc;
    position(c, pre->pos, pre->vel, pre->ps, pre->vs, pre->as, NAN);
    InnerLoop *il = &self->s;
    il->thrust = thrust_to_attitude(c->thr_sp, pre->ysp, il->q_sp);
    il->yawspeed = pre->yawspeed;
    il->landed = 0;
    il->rates_direct = 0;
    if (self->nav_on) {
        memcpy(&self->nav, &pre->nav, sizeof(Nav));
        double e = pre->nav.yaw_err;
        if (e != 0.0) { /* autopilot._turn_yaw(q_sp, -yaw_err): frames.quat_mul(a, q) */
            double h = 0.5 * -e;
            double aw = cos(h), ax = 0.0, ay = 0.0, az = sin(h);
            double *b = il->q_sp;
            double bw = b[0], bx = b[1], by = b[2], bz = b[3];
            b[0] = aw * bw - ax * bx - ay * by - az * bz;
            b[1] = aw * bx + ax * bw + ay * bz - az * by;
            b[2] = aw * by - ax * bz + ay * bw + az * bx;
            b[3] = aw * bz + ax * by - ay * bx + az * bw;
        }
    }
    o->yaw_sp = pre->yaw_sp;
    o->yawspeed = pre->yawspeed;
    o->was_on_ground = pre->on_ground;
    o->air_speed = pre->new_air_speed;
    o->thrust_sp = il->thrust;
    for (int i = 0; i < 3; i++) {
        o->est[i] = pre->pos[i];
        o->est[3 + i] = pre->vel[i];
    }
    o->est[6] = pre->phi;
    o->est[7] = pre->theta;
    o->est[8] = pre->yaw;
    o->ticks += 1;
}

static int fast_ready(LoopObject *self) {
    Offboard *o = &self->ob;
    if (!o->configured || !o->has_sp || self->run == NULL || !(self->pc.dt > 0.0)) {
        PyErr_SetString(PyExc_RuntimeError, "fast tick: loop not configured or bound");
        return 0;
    }
    return 1;
}

/* fast_begin(offboard_time, yaw_sp, was_on_ground, air_speed, thrust_sp): the commander's
 * and airframe's tick state, from Python, before compiled ticks. */
static PyObject *loop_fast_begin(LoopObject *self, PyObject *const *args, Py_ssize_t n) {
    double a[5];
    if (doubles(args, n, 5, a) < 0) return NULL;
    Offboard *o = &self->ob;
    o->offboard_time = a[0];
    o->yaw_sp = a[1];
    o->was_on_ground = a[2] != 0.0;
    o->air_speed = a[3];
    o->thrust_sp = a[4];
    o->ticks = 0;
    Py_RETURN_NONE;
}

/* fast_state() -> (ticks, now, yaw_sp, yawspeed, was_on_ground, air_speed, thrust, qw, qx, qy,
 * qz, n, e, d, vn, ve, vd, roll, pitch, yaw): compiled ticks since fast_begin and the last
 * one's time and results, for Python to take back. */
static PyObject *loop_fast_state(LoopObject *self, PyObject *unused) {
    Offboard *o = &self->ob;
    InnerLoop *il = &self->s;
    const double *e = o->est;
    return Py_BuildValue("(ldddOddddddddddddddd)", o->ticks, o->last_now, o->yaw_sp, o->yawspeed,
                         o->was_on_ground ? Py_True : Py_False, o->air_speed, il->thrust,
                         il->q_sp[0], il->q_sp[1], il->q_sp[2], il->q_sp[3], e[0], e[1], e[2],
                         e[3], e[4], e[5], e[6], e[7], e[8]);
}

/* offboard_tick(now): one compiled tick after fast_begin; False (nothing changed) where the
 * Python tick must run, else True with fast_state() holding the results. */
static PyObject *loop_offboard_tick(LoopObject *self, PyObject *const *args, Py_ssize_t n) {
    double now;
    if (doubles(args, n, 1, &now) < 0) return NULL;
    if (!fast_ready(self)) return NULL;
    Prepared pre;
    int ok = fast_prepare(self, now, &pre);
    if (ok < 0) return NULL;
    if (!ok) Py_RETURN_FALSE;
    fast_commit(self, &pre, now);
    Py_RETURN_TRUE;
}

static PyObject *dtuple(const double *v, int n);

static int seq_doubles(PyObject *seq, Py_ssize_t n, double *out, const char *what) {
    if (!PyTuple_Check(seq) || PyTuple_GET_SIZE(seq) != n) {
        PyErr_Format(PyExc_TypeError, "%s takes a tuple of %zd floats", what, n);
        return -1;
    }
    for (Py_ssize_t i = 0; i < n; i++) {
        out[i] = PyFloat_AsDouble(PyTuple_GET_ITEM(seq, i));
        if (out[i] == -1.0 && PyErr_Occurred()) return -1;
    }
    return 0;
}

static int rows_in(PyObject *seq, double (*rows)[6], int *n, int max, const char *what) {
    if (!PyTuple_Check(seq) || PyTuple_GET_SIZE(seq) % 6 != 0 ||
        PyTuple_GET_SIZE(seq) / 6 > max) {
        PyErr_Format(PyExc_ValueError, "%s: a flat tuple of at most %d rows of 6", what, max);
        return -1;
    }
    int k = (int)(PyTuple_GET_SIZE(seq) / 6);
    for (int i = 0; i < k; i++)
        for (int j = 0; j < 6; j++) {
            rows[i][j] = PyFloat_AsDouble(PyTuple_GET_ITEM(seq, 6 * i + j));
            if (rows[i][j] == -1.0 && PyErr_Occurred()) return -1;
        }
    *n = k;
    return 0;
}

static PyObject *rows_out(double (*rows)[6], int n) {
    PyObject *t = PyTuple_New(6 * (Py_ssize_t)n);
    if (t == NULL) return NULL;
    for (int i = 0; i < n; i++)
        for (int j = 0; j < 6; j++) {
            PyObject *x = PyFloat_FromDouble(rows[i][j]);
            if (x == NULL) {
                Py_DECREF(t);
                return NULL;
            }
            PyTuple_SET_ITEM(t, 6 * i + j, x);
        }
    return t;
}

/* nav_begin(consts, state, gps_history, estimator_history, noise): the compiled ticks of a
 * vehicle on sensors start from this state (autopilot.py packs it; layout there). */
static PyObject *loop_nav_begin(LoopObject *self, PyObject *args) {
    PyObject *ct, *st, *th, *eh, *noise;
    if (!PyArg_ParseTuple(args, "OOOOO", &ct, &st, &th, &eh, &noise)) return NULL;
    double c[NAV_CONSTS], v[NAV_STATE];
    if (seq_doubles(ct, NAV_CONSTS, c, "nav_begin consts") < 0) return NULL;
    if (seq_doubles(st, NAV_STATE, v, "nav_begin state") < 0) return NULL;
    Nav *nv = &self->nav;
    int k = 0;
    nv->tick_s = c[k++]; nv->acc_sig = c[k++]; nv->gyr_sig = c[k++];
    for (int i = 0; i < 3; i++) nv->ab[i] = c[k++];
    for (int i = 0; i < 3; i++) nv->gb[i] = c[k++];
    nv->a_gps = c[k++]; nv->q_gps = c[k++]; nv->a_baro = c[k++]; nv->q_baro = c[k++];
    nv->wh = c[k++]; nv->wv = c[k++]; nv->bw = c[k++]; nv->bn = c[k++]; nv->mn = c[k++];
    for (int i = 0; i < 3; i++) nv->field[i] = c[k++];
    nv->baro_div = (long)c[k++]; nv->mag_div = (long)c[k++]; nv->gps_div = (long)c[k++];
    nv->th_max = (int)c[k++];
    nv->gravity = c[k++];
    long noise_per_tick = (long)c[k++];
    nv->q_yaw = c[k++]; nv->q_gb = c[k++]; nv->g_dt = c[k++]; nv->noaid = c[k++];
    nv->two_pi = c[k++];
    nv->fuse_every = (long)c[k++];
    nv->eh_max = (int)c[k++];
    if (nv->th_max < 1 || nv->th_max > NAV_MAXH || nv->eh_max < 1 || nv->eh_max > NAV_MAXH ||
        nv->baro_div < 1 || nv->mag_div < 1 || nv->gps_div < 1 || nv->fuse_every < 1) {
        PyErr_SetString(PyExc_ValueError, "nav_begin: history lengths or divisors out of range");
        return NULL;
    }
    if (noise_per_tick != NAV_NOISE) {
        PyErr_Format(PyExc_ValueError, "nav_begin: %ld noise draws per tick, nav_tick reads %d",
                     noise_per_tick, NAV_NOISE);
        return NULL;
    }
    k = 0;
    nv->sticks = (long)v[k++]; nv->has_prev = v[k++] != 0.0;
    for (int i = 0; i < 3; i++) nv->prev[i] = v[k++];
    for (int i = 0; i < 3; i++) nv->ge[i] = v[k++];
    nv->be = v[k++];
    nv->nk = (Py_ssize_t)v[k++];
    for (int i = 0; i < 3; i++) nv->dvb[i] = v[k++];
    for (int i = 0; i < 3; i++) nv->gyr[i] = v[k++];
    nv->baro_now = v[k++] != 0.0; nv->mag_now = v[k++] != 0.0;
    nv->baro_alt = v[k++];
    for (int i = 0; i < 3; i++) nv->mag[i] = v[k++];
    nv->n_baro = (long)v[k++]; nv->n_mag = (long)v[k++];
    for (int i = 0; i < 3; i++) nv->pos[i] = v[k++];
    for (int i = 0; i < 3; i++) nv->vel[i] = v[k++];
    for (int i = 0; i < 3; i++) nv->bias[i] = v[k++];
    nv->yaw = v[k++]; nv->gbz = v[k++];
    for (int i = 0; i < 3; i++) nv->py[i] = v[k++];
    nv->baro_sum = v[k++]; nv->baro_n = (long)v[k++];
    nv->eticks = (long)v[k++]; nv->since = (long)v[k++];
    nv->last_gps_f = v[k++]; nv->last_hgt_f = v[k++];
    nv->yaw_err = 0.0;
    if (rows_in(th, nv->th, &nv->th_n, nv->th_max, "nav_begin gps_history") < 0) return NULL;
    if (rows_in(eh, nv->eh, &nv->eh_n, nv->eh_max, "nav_begin estimator_history") < 0)
        return NULL;
    nav_release(self);
    if (PyObject_GetBuffer(noise, &self->nav_noise, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0)
        return NULL;
    if (self->nav_noise.format == NULL || strcmp(self->nav_noise.format, "d") != 0) {
        PyBuffer_Release(&self->nav_noise);
        PyErr_SetString(PyExc_TypeError, "nav_begin: noise must be a float64 buffer");
        return NULL;
    }
    self->nav_has_noise = 1;
    Py_INCREF(noise);
    self->nav_noise_obj = noise;
    self->nav_on = 1;
    Py_RETURN_NONE;
}

/* nav_state() -> (state, gps_history, estimator_history): as nav_begin takes them. */
static PyObject *loop_nav_state(LoopObject *self, PyObject *unused) {
    Nav *nv = &self->nav;
    double v[NAV_STATE];
    int k = 0;
    v[k++] = (double)nv->sticks; v[k++] = nv->has_prev;
    for (int i = 0; i < 3; i++) v[k++] = nv->prev[i];
    for (int i = 0; i < 3; i++) v[k++] = nv->ge[i];
    v[k++] = nv->be;
    v[k++] = (double)nv->nk;
    for (int i = 0; i < 3; i++) v[k++] = nv->dvb[i];
    for (int i = 0; i < 3; i++) v[k++] = nv->gyr[i];
    v[k++] = nv->baro_now; v[k++] = nv->mag_now;
    v[k++] = nv->baro_alt;
    for (int i = 0; i < 3; i++) v[k++] = nv->mag[i];
    v[k++] = (double)nv->n_baro; v[k++] = (double)nv->n_mag;
    for (int i = 0; i < 3; i++) v[k++] = nv->pos[i];
    for (int i = 0; i < 3; i++) v[k++] = nv->vel[i];
    for (int i = 0; i < 3; i++) v[k++] = nv->bias[i];
    v[k++] = nv->yaw; v[k++] = nv->gbz;
    for (int i = 0; i < 3; i++) v[k++] = nv->py[i];
    v[k++] = nv->baro_sum; v[k++] = (double)nv->baro_n;
    v[k++] = (double)nv->eticks; v[k++] = (double)nv->since;
    v[k++] = nv->last_gps_f; v[k++] = nv->last_hgt_f;
    PyObject *st = dtuple(v, NAV_STATE);
    if (st == NULL) return NULL;
    PyObject *th = rows_out(nv->th, nv->th_n);
    PyObject *eh = th == NULL ? NULL : rows_out(nv->eh, nv->eh_n);
    if (eh == NULL) {
        Py_DECREF(st);
        Py_XDECREF(th);
        return NULL;
    }
    return Py_BuildValue("(NNN)", st, th, eh);
}

/* nav_off(): the vehicle's ticks no longer sample sensors in C (its state stays with Python). */
static PyObject *loop_nav_off(LoopObject *self, PyObject *unused) {
    self->nav_on = 0;
    nav_release(self);
    Py_RETURN_NONE;
}

/* configure_battery((c1, c2, c3, base_a, drain_a, dt, max_as)): the charge counter's model. */
static PyObject *loop_configure_battery(LoopObject *self, PyObject *args) {
    double v[7];
    if (tuple_doubles(args, 7, v, "configure_battery") < 0) return NULL;
    if (!(v[5] > 0.0)) {
        PyErr_SetString(PyExc_ValueError, "configure_battery: dt must be > 0");
        return NULL;
    }
    for (int i = 0; i < 3; i++) self->bat_c[i] = v[i];
    self->bat_base_a = v[3];
    self->bat_drain_a = v[4];
    self->bat_dt = v[5];
    self->bat_max = v[6];
    self->bat_on = 1;
    Py_RETURN_NONE;
}

static PyObject *loop_reset_rate(LoopObject *self, PyObject *unused) {
    rate_reset(&self->s);
    Py_RETURN_NONE;
}

static int doubles(PyObject *const *args, Py_ssize_t n, Py_ssize_t want, double *out) {
    if (n != want) {
        PyErr_Format(PyExc_TypeError, "expected %zd floats, got %zd", want, n);
        return -1;
    }
    for (Py_ssize_t i = 0; i < n; i++) {
        out[i] = PyFloat_AsDouble(args[i]);
        if (out[i] == -1.0 && PyErr_Occurred()) return -1;
    }
    return 0;
}

static PyObject *loop_step_rate(LoopObject *self, PyObject *const *args, Py_ssize_t n) {
    double v[3];
    if (doubles(args, n, 3, v) < 0) return NULL;
    rate(&self->s, v[0], v[1], v[2]);
    mix(&self->s);
    return esc_tuple(&self->s);
}

static PyObject *loop_step_attitude_rate(LoopObject *self, PyObject *const *args,
                                         Py_ssize_t n) {
    double v[6];
    if (doubles(args, n, 6, v) < 0) return NULL;
    if (!self->s.rates_direct) attitude(&self->s, v[0], v[1], v[2]);
    rate(&self->s, v[3], v[4], v[5]);
    mix(&self->s);
    return esc_tuple(&self->s);
}

static PyObject *loop_bind(LoopObject *self, PyObject *args) {
    PyObject *getters, *setters, *run;
    if (!PyArg_ParseTuple(args, "O!O!O", &PyTuple_Type, &getters, &PyTuple_Type, &setters,
                          &run))
        return NULL;
    if (PyTuple_GET_SIZE(getters) != N_GET || PyTuple_GET_SIZE(setters) != N_SET) {
        PyErr_SetString(PyExc_ValueError,
                        "bind(getters: (p, q, r, phi, theta, psi, lat, lon, hagl, vn, ve, vd, "
                        "wow), setters: 4 ESC, run)");
        return NULL;
    }
    loop_clear(self);
    for (int i = 0; i < N_GET; i++) {
        self->get[i] = PyTuple_GET_ITEM(getters, i);
        Py_INCREF(self->get[i]);
    }
    for (int i = 0; i < N_SET; i++) {
        self->set[i] = PyTuple_GET_ITEM(setters, i);
        Py_INCREF(self->set[i]);
    }
    self->run = run;
    Py_INCREF(run);
    Py_RETURN_NONE;
}

static PyObject *dtuple(const double *v, int n) {
    PyObject *t = PyTuple_New(n);
    if (t == NULL) return NULL;
    for (int i = 0; i < n; i++) {
        PyObject *f = PyFloat_FromDouble(v[i]);
        if (f == NULL) {
            Py_DECREF(t);
            return NULL;
        }
        PyTuple_SET_ITEM(t, i, f);
    }
    return t;
}

static PyObject *btuple(const int *v) {
    return Py_BuildValue("(OOO)", v[0] ? Py_True : Py_False, v[1] ? Py_True : Py_False,
                         v[2] ? Py_True : Py_False);
}

static PyObject *loop_state(LoopObject *self, PyObject *unused) {
    InnerLoop *s = &self->s;
    PositionLoop *c = &self->pc;
    return Py_BuildValue(
        "{sNsNsNsNsNsNsNsNsNsNsdsdsOslsNsNsNsNsNsO}", "esc", dtuple(s->esc, 4), "thrusts",
        dtuple(s->thrusts, 4), "torque", dtuple(s->torque, 3), "rates_sp", dtuple(s->rates_sp, 3),
        "integral", dtuple(s->integral, 3), "accel", dtuple(s->accel, 3), "q_sp",
        dtuple(s->q_sp, 4), "rate_kp", dtuple(s->rate_kp, 3), "sat_pos", btuple(s->sat_pos),
        "sat_neg", btuple(s->sat_neg), "thrust", s->thrust, "mdl_inv2f", s->mdl_inv2f,
        "landed", s->landed ? Py_True : Py_False, "faults", s->faults,
        "vel_int", dtuple(c->vel_int, 3), "vel_dot", dtuple(c->vel_dot, 3),
        "vel_sp", dtuple(c->vel_sp, 3), "acc_sp", dtuple(c->acc_sp, 3),
        "thr_sp", dtuple(c->thr_sp, 3), "has_prev_vel", c->has_prev ? Py_True : Py_False);
}

static PyObject *loop_get_esc(LoopObject *self, void *closure) { return esc_tuple(&self->s); }
static PyObject *loop_get_faults(LoopObject *self, void *closure) {
    return PyLong_FromLong(self->s.faults);
}
static PyObject *loop_get_bat_drawn(LoopObject *self, void *closure) {
    return PyFloat_FromDouble(self->bat_drawn);
}
static int loop_set_bat_drawn(LoopObject *self, PyObject *value, void *closure) {
    double d = value == NULL ? -1.0 : PyFloat_AsDouble(value);
    if (d == -1.0 && PyErr_Occurred()) return -1;
    if (!(d >= 0.0)) {
        PyErr_SetString(PyExc_ValueError, "battery_drawn must be >= 0");
        return -1;
    }
    self->bat_drawn = d;
    return 0;
}
static PyObject *loop_get_bat_limit(LoopObject *self, void *closure) {
    return PyFloat_FromDouble(self->ob.bat_limit);
}
static int loop_set_bat_limit(LoopObject *self, PyObject *value, void *closure) {
    double d = value == NULL ? NAN : PyFloat_AsDouble(value);
    if (d == -1.0 && PyErr_Occurred()) return -1;
    if (d != d) {
        PyErr_SetString(PyExc_ValueError, "battery_limit must be a number (inf: none)");
        return -1;
    }
    self->ob.bat_limit = d;
    return 0;
}

static PyMethodDef loop_methods[] = {
    {"configure", (PyCFunction)loop_configure, METH_VARARGS,
     "configure(gains): rate kp[3] ki[3] kd[3] int_lim[3] alpha, attitude kp[3] yaw_w "
     "rate_lim[3], thrust model f a a2 4f inv2f, rate_i_fade, mixer r0 p0 r2 p2 (30 floats)"},
    {"set_setpoint", (PyCFunction)(void (*)(void))loop_set_setpoint, METH_FASTCALL,
     "set_setpoint(qw, qx, qy, qz, thrust, yawspeed, landed) from the outer loop"},
    {"set_rates", (PyCFunction)(void (*)(void))loop_set_rates, METH_FASTCALL,
     "set_rates(p, q, r, thrust, landed): body-rate setpoints, no attitude step"},
    {"set_mode", (PyCFunction)loop_set_mode, METH_VARARGS,
     "set_mode(fixed, frozen): fixed ESC command (< 0: controlled); frozen: skip run()"},
    {"reset_rate", (PyCFunction)loop_reset_rate, METH_NOARGS, "zero the rate-loop state"},
    {"configure_battery", (PyCFunction)loop_configure_battery, METH_VARARGS,
     "configure_battery((c1, c2, c3, base_a, drain_a, dt, max_as)): the per-frame charge "
     "counter (Battery.frame)"},
    {"configure_position", (PyCFunction)loop_configure_position, METH_VARARGS,
     "configure_position(gains): pos_p[3] vel_p[3] vel_i[3] vel_d[3] hover thr_min thr_max "
     "thr_xy_marg tilt_max cos_tilt_max vel_max_xy vel_max_up vel_max_dn veld_alpha dt "
     "gravity (24 floats)"},
    {"configure_offboard", (PyCFunction)loop_configure_offboard, METH_VARARGS,
     "configure_offboard((ft_to_m, lat0, lon0, k_north, k_east, crash_speed, flip_cos, "
     "wow_contact), (of_loss_t, xy_vel_max, z_vel_max_up, z_vel_max_dn, yawrate_max, "
     "lnd_z_vel_max, lnd_xy_vel_max, thr_hover, thr_min, dt), (max_accel, yaw_lim, "
     "lnd_low_thr_frac, lnd_descend_vel, lnd_descend_below), type_mask bits of (x, y, z, vx, "
     "vy, vz, afx, afy, afz, yaw, yaw_rate))"},
    {"set_offboard", (PyCFunction)loop_set_offboard, METH_VARARGS,
     "set_offboard(type_mask, body_frame, (x, y, z, vx, vy, vz, afx, afy, afz, yaw, "
     "yaw_rate)): the OFFBOARD setpoint offboard_tick flies"},
    {"fast_begin", (PyCFunction)(void (*)(void))loop_fast_begin, METH_FASTCALL,
     "fast_begin(offboard_time, yaw_sp, was_on_ground, air_speed, thrust_sp)"},
    {"fast_state", (PyCFunction)loop_fast_state, METH_NOARGS,
     "(ticks, now, yaw_sp, yawspeed, was_on_ground, air_speed, thrust, q[4], n, e, d, vn, ve, "
     "vd, roll, pitch, yaw) of the compiled ticks since fast_begin"},
    {"nav_begin", (PyCFunction)loop_nav_begin, METH_VARARGS,
     "nav_begin(consts, state, gps_history, estimator_history, noise): compiled ticks of a "
     "vehicle on sensors"},
    {"nav_state", (PyCFunction)loop_nav_state, METH_NOARGS,
     "nav_state() -> (state, gps_history, estimator_history)"},
    {"nav_off", (PyCFunction)loop_nav_off, METH_NOARGS, "stop sampling sensors in C"},
    {"offboard_tick", (PyCFunction)(void (*)(void))loop_offboard_tick, METH_FASTCALL,
     "offboard_tick(now) -> False (run the Python tick) or True (results in fast_state)"},
    {"reset_position", (PyCFunction)loop_reset_position, METH_NOARGS,
     "the position loop's PositionController.reset"},
    {"position", (PyCFunction)(void (*)(void))loop_position, METH_FASTCALL,
     "position(n, e, d, vn, ve, vd, pos_sp[3], vel_sp[3], acc_sp[3], tilt_max (NaN: none), "
     "yaw, yawspeed, landed) -> (qw, qx, qy, qz, thrust), also set as the inner setpoint"},
    {"step_rate", (PyCFunction)(void (*)(void))loop_step_rate, METH_FASTCALL,
     "step_rate(p, q, r) -> ESC commands"},
    {"step_attitude_rate", (PyCFunction)(void (*)(void))loop_step_attitude_rate,
     METH_FASTCALL, "step_attitude_rate(phi, theta, psi, p, q, r) -> ESC commands"},
    {"bind", (PyCFunction)loop_bind, METH_VARARGS,
     "bind(getters, setters, run): the FDM accessors advance() uses"},
    {"state", (PyCFunction)loop_state, METH_NOARGS, "the loop's internals as a dict"},
    {NULL, NULL, 0, NULL},
};

static PyGetSetDef loop_getset[] = {
    {"esc", (getter)loop_get_esc, NULL, "ESC commands of the last step", NULL},
    {"faults", (getter)loop_get_faults, NULL, "mixes refused for a NaN input", NULL},
    {"battery_drawn", (getter)loop_get_bat_drawn, (setter)loop_set_bat_drawn,
     "the battery charge counter, A s", NULL},
    {"battery_limit", (getter)loop_get_bat_limit, (setter)loop_set_bat_limit,
     "counter value from which compiled OFFBOARD ticks decline (inf: none)", NULL},
    {NULL, NULL, NULL, NULL, NULL},
};

static PyTypeObject LoopType = {
    PyVarObject_HEAD_INIT(NULL, 0).tp_name = "autopilot_emulator._inner_loop.Loop",
    .tp_basicsize = sizeof(LoopObject),
    .tp_flags = Py_TPFLAGS_DEFAULT | Py_TPFLAGS_HAVE_GC,
    .tp_doc = "Loop(dt, att_div): attitude + rate + mixer state of one autopilot",
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)loop_init,
    .tp_dealloc = (destructor)loop_dealloc,
    .tp_traverse = (traverseproc)loop_traverse,
    .tp_clear = (inquiry)loop_clear,
    .tp_methods = loop_methods,
    .tp_getset = loop_getset,
};

static int read_double(PyObject *getter, double *out) {
    PyObject *v = PyObject_CallNoArgs(getter);
    if (v == NULL) return -1;
    *out = PyFloat_AsDouble(v);
    Py_DECREF(v);
    return (*out == -1.0 && PyErr_Occurred()) ? -1 : 0;
}

static int check_loops(PyObject *loops) {
    Py_ssize_t n = PyTuple_GET_SIZE(loops);
    for (Py_ssize_t k = 0; k < n; k++) {
        PyObject *o = PyTuple_GET_ITEM(loops, k);
        if (!PyObject_TypeCheck(o, &LoopType) || ((LoopObject *)o)->run == NULL) {
            PyErr_SetString(PyExc_TypeError, "advance() needs bound Loop objects");
            return -1;
        }
    }
    return 0;
}

/* One frame of every loop at ``tick``: inner loops, ESC writes, then every FDM runs. */
static int run_frame(PyObject *loops, long tick) {
    Py_ssize_t n = PyTuple_GET_SIZE(loops);
    for (Py_ssize_t k = 0; k < n; k++) {
        LoopObject *L = (LoopObject *)PyTuple_GET_ITEM(loops, k);
        InnerLoop *s = &L->s;
        double u[4];
        if (L->fixed >= 0.0) {
            for (int i = 0; i < 4; i++) u[i] = L->fixed;
        } else {
            double v[6];
            int att = tick % L->att_div == 0;
            for (int i = 0; i < (att ? 6 : 3); i++)
                if (read_double(L->get[i], &v[i]) < 0) return -1;
            if (att && !s->rates_direct) attitude(s, v[3], v[4], v[5]);
            rate(s, v[0], v[1], v[2]);
            mix(s);
            for (int i = 0; i < 4; i++) u[i] = s->esc[i];
        }
        if (L->bat_on) battery_frame(L, u);
        if (L->frozen) continue;
        for (int i = 0; i < 4; i++) {
            PyObject *x = PyFloat_FromDouble(u[i]);
            if (x == NULL) return -1;
            PyObject *r = PyObject_CallOneArg(L->set[i], x);
            Py_DECREF(x);
            if (r == NULL) return -1;
            Py_DECREF(r);
        }
    }
    for (Py_ssize_t k = 0; k < n; k++) {
        LoopObject *L = (LoopObject *)PyTuple_GET_ITEM(loops, k);
        if (L->frozen) continue;
        PyObject *r = PyObject_CallNoArgs(L->run);
        if (r == NULL) return -1;
        Py_DECREF(r);
    }
    return 0;
}

/* advance(loops, frames, tick0): ``frames`` frames of every vehicle, ticks tick0.. */
static PyObject *advance(PyObject *module, PyObject *args) {
    PyObject *loops;
    long frames, tick0;
    if (!PyArg_ParseTuple(args, "O!ll", &PyTuple_Type, &loops, &frames, &tick0)) return NULL;
    if (check_loops(loops) < 0) return NULL;
    for (long f = 0; f < frames; f++)
        if (run_frame(loops, tick0 + f) < 0) return NULL;
    Py_RETURN_NONE;
}

/* advance_fast(loops, frames, tick0, steps0, dt, div) -> frames advanced: like advance, with
 * every position-loop tick (tick % div == 0) of every loop run compiled (offboard_tick at
 * time (steps0 + f) * dt); it stops before the first tick that any loop leaves to Python,
 * having changed nothing of that tick. Every loop must be controlled (not fixed or frozen)
 * and fast_begin'd. */
static PyObject *advance_fast(PyObject *module, PyObject *args) {
    PyObject *loops;
    long frames, tick0, steps0, div;
    double dt;
    if (!PyArg_ParseTuple(args, "O!llldl", &PyTuple_Type, &loops, &frames, &tick0, &steps0,
                          &dt, &div))
        return NULL;
    if (check_loops(loops) < 0) return NULL;
    if (div < 1) {
        PyErr_SetString(PyExc_ValueError, "advance_fast: div must be >= 1");
        return NULL;
    }
    Py_ssize_t n = PyTuple_GET_SIZE(loops);
    for (Py_ssize_t k = 0; k < n; k++) {
        LoopObject *L = (LoopObject *)PyTuple_GET_ITEM(loops, k);
        if (!fast_ready(L)) return NULL;
        if (L->fixed >= 0.0 || L->frozen) {
            PyErr_SetString(PyExc_ValueError, "advance_fast: a loop is not controlled");
            return NULL;
        }
    }
    Prepared stack_pre[8];
    Prepared *pre = n <= 8 ? stack_pre : PyMem_Malloc(sizeof(Prepared) * (size_t)n);
    if (pre == NULL) return PyErr_NoMemory();
    long f = 0;
    for (; f < frames; f++) {
        long tick = tick0 + f;
        if (tick % div == 0) {
            double now = (double)(steps0 + f) * dt;
            int all = 1;
            for (Py_ssize_t k = 0; k < n && all; k++) {
                int ok = fast_prepare((LoopObject *)PyTuple_GET_ITEM(loops, k), now, &pre[k]);
                if (ok < 0) {
                    f = -1;
                    break;
                }
                all = ok;
            }
            if (f < 0 || !all) break;
            for (Py_ssize_t k = 0; k < n; k++)
                fast_commit((LoopObject *)PyTuple_GET_ITEM(loops, k), &pre[k], now);
        }
        if (run_frame(loops, tick) < 0) {
            f = -1;
            break;
        }
    }
    if (pre != stack_pre) PyMem_Free(pre);
    if (f < 0) return NULL;
    return PyLong_FromLong(f);
}

static PyMethodDef module_methods[] = {
    {"advance", advance, METH_VARARGS,
     "advance(loops, frames, tick0): run whole frames of every bound loop and its FDM"},
    {"advance_fast", advance_fast, METH_VARARGS,
     "advance_fast(loops, frames, tick0, steps0, dt, div) -> frames: advance with the "
     "position-loop ticks compiled, up to the first tick left to Python"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module_def = {
    PyModuleDef_HEAD_INIT, "_inner_loop", "The autopilot's inner loop, compiled.", -1,
    module_methods,
};

PyMODINIT_FUNC PyInit__inner_loop(void) {
    if (PyType_Ready(&LoopType) < 0) return NULL;
    PyObject *m = PyModule_Create(&module_def);
    if (m == NULL) return NULL;
    Py_INCREF(&LoopType);
    if (PyModule_AddObject(m, "Loop", (PyObject *)&LoopType) < 0) {
        Py_DECREF(&LoopType);
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
