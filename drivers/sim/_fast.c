/* The simulated rig's per-tick numerics in C: the same IEEE double arithmetic, in the same
 * order, as the Python they stand in for (drivers/sim/plant.py: ja_advance, the Langevin
 * functions, the block of sub-steps of Plant.step; drivers/sim/lockin.py: the linear block's
 * output index, oscillator and output phasor; drivers/sim/amplifier.py: the block;
 * drivers/sim/rig.py: the sensing-coil block's coefficients), so the same results bit for bit (tests run both);
 * the lock-in's matrix-vector product sums in index order, where numpy's BLAS did not (equal to
 * rounding). Built by `pip install` (setup.py, optional: without a
 * compiler the plant runs its Python code, only slower). Built with -ffp-contract=off and without
 * fast-math: no fused multiply-add, no reassociation. The GIL stays held (the loop's thread must not
 * hand it to another thread in the middle of a tick).
 *
 * Pure: no I/O, no clock, no state of its own; everything goes in and out through the arguments.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>

/* ------------------------------------------------------------------------------ Langevin */
static double langevin(double x)
{
    if (-1e-3 < x && x < 1e-3)
        return x / 3.0 - x * x * x / 45.0;
    return 1.0 / tanh(x) - 1.0 / x;
}

static double inverse_langevin(double y, double guess, int has_guess)
{
    if (y == 0.0)
        return 0.0;
    double sign = y > 0.0 ? 1.0 : -1.0;
    y = fabs(y);
    double x = (has_guess && guess * sign > 0.0) ? fabs(guess) : y * (3.0 - y * y) / (1.0 - y * y);
    double lo = 0.0, hi = INFINITY;
    for (int it = 0; it < 200; it++) {
        double f, slope;
        if (-1e-3 < x && x < 1e-3) {
            f = (x / 3.0 - x * x * x / 45.0) - y;
            slope = 1.0 / 3.0 - x * x / 15.0;
        } else {
            f = (1.0 / tanh(x) - 1.0 / x) - y;
            if (x > 350.0 || x < -350.0) {
                slope = 1.0 / (x * x);
            } else {
                double sh = sinh(x);
                slope = 1.0 / (x * x) - 1.0 / (sh * sh);
            }
        }
        if (f > 0.0)
            hi = x;
        else if (f < 0.0)
            lo = x;
        else
            break;
        double x_new = x - f / slope;
        if (!(lo < x_new && x_new < hi))
            x_new = hi < INFINITY ? 0.5 * (lo + hi) : 2.0 * x + 1.0;
        if (fabs(x_new - x) <= 1e-10 * (1.0 + x)) {
            x = x_new;
            break;
        }
        x = x_new;
    }
    return sign * x;
}

/* ------------------------------------------------------------------------ Jiles–Atherton */
static double relax(double y0, double u0, double u1, double ds, double k, double decay)
{
    if (ds <= 0.0)
        return y0;
    double gk = (u1 - u0) / ds * k;
    return u1 - gk + (y0 - u0 + gk) * decay;
}

static void ja_advance(double h0, double h1, double m_irr, double ms, double a, double k,
                       double max_step, double *m_irr_out, double *m_an_out)
{
    double dh = h1 - h0;
    if (dh == 0.0) {
        *m_irr_out = m_irr;
        *m_an_out = ms * langevin(h1 / a);
        return;
    }
    /* Python's int() of a positive float: truncation */
    double nf = floor(fabs(dh) / max_step) + 1.0;
    long long n = (long long)nf;
    double step = dh / nf;
    double delta = dh > 0 ? 1.0 : -1.0;
    double ds = fabs(step);
    double decay = exp(-ds / k);
    double h = h0;
    double u0 = ms * langevin(h / a);
    for (long long j = 0; j < n; j++) {
        h += step;
        double x = h / a;
        double u1 = ms * ((-1e-3 < x && x < 1e-3) ? (x / 3.0 - x * x * x / 45.0)
                                                  : (1.0 / tanh(x) - 1.0 / x));
        if (delta * (u0 - m_irr) > 0.0) {
            double gk = (u1 - u0) / ds * k;
            m_irr = u1 - gk + (m_irr - u0 + gk) * decay;
        } else if (delta * (u1 - m_irr) > 0.0) {
            double ds_r = ds * (u1 - m_irr) / (u1 - u0);
            m_irr = relax(m_irr, m_irr, u1, ds_r, k, exp(-ds_r / k));
        }
        u0 = u1;
    }
    *m_irr_out = m_irr;
    *m_an_out = u0;
}

/* Under a load: solve H_e = h + alpha M(H_e), M Jiles–Atherton from (h_ja, m_irr) along the
 * effective field; bracketed Newton, bisection outside the bracket (plant.py: _ja_effective_py). */
#define H_E_TOL_AM 1e-7

static void ja_effective(double h, double alpha, double h_ja, double m_irr, double m_guess,
                         double ms, double a, double k, double c, double max_step,
                         double *x_out, double *mi_out, double *man_out)
{
    double span = alpha > 0.0 ? alpha * ms : -alpha * ms;
    double lo = h - span, hi = h + span;
    double x = h + alpha * m_guess;
    if (!(lo <= x && x <= hi))
        x = h;
    double c1 = 1.0 - c;
    double mi = m_irr, man = 0.0;
    for (int it = 0; it < 200; it++) {
        ja_advance(h_ja, x, m_irr, ms, a, k, max_step, &mi, &man);
        double g = x - h - alpha * (c * man + c1 * mi);
        if (g > 0.0)
            hi = x;
        else if (g < 0.0)
            lo = x;
        else
            break;
        double xa = x / a, lp;
        if (-1e-3 < xa && xa < 1e-3) {
            lp = 1.0 / 3.0 - xa * xa / 15.0;
        } else if (xa > 350.0 || xa < -350.0) {
            lp = 1.0 / (xa * xa);
        } else {
            double sh = sinh(xa);
            lp = 1.0 / (xa * xa) - 1.0 / (sh * sh);
        }
        double dmi = (x - h_ja) * (man - mi) > 0.0 ? (man - mi) / k : 0.0;
        double gp = 1.0 - alpha * (c * ms * lp / a + c1 * dmi);
        double x_new = gp > 0.0 ? x - g / gp : 0.5 * (lo + hi);
        if (!(lo < x_new && x_new < hi))
            x_new = 0.5 * (lo + hi);
        double dx = x_new - x;
        if (-H_E_TOL_AM <= dx && dx <= H_E_TOL_AM)
            break;
        x = x_new;
    }
    *x_out = x;
    *mi_out = mi;
    *man_out = man;
}

/* ------------------------------------------------------------------- the block of sub-steps */
/* Indices: the same as drivers/sim/plant.py's _IO_* and _P_* (checked there at import). */
enum { IO_H, IO_H_JA, IO_M_IRR, IO_M, IO_X, IO_V, IO_X_SUM, IO_I2_SUM, IO_MOVED, IO_MONOTONE,
       IO_T, IO_H_EQ, IO_REFRESH, IO_SMALL_NEW, IO_GROWTH, IO_ALPHA, IO_SMALL,
       IO_N = IO_SMALL + 11 };
enum { P_LAG, P_HB, P_GAIN_H, P_C, P_MAX_STEP, P_MS, P_A, P_K, P_P11, P_P12, P_P21, P_P22, P_G1,
       P_G2, P_DRIVE, P_LOAD, P_EPS, P_INTERP, P_AMBIENT, P_R_COIL, P_R_TH, P_TH_DECAY, P_T_LAWS,
       P_EXPANSION, P_T0, P_H_D, P_D_MAX, P_MU_T_H, P_MU_T_EXTRA, P_INV_E_B, P_AREA, P_L_M, P_R_M,
       P_K_DISC, P_M_EFF, P_Q_M, P_MU0, P_ALPHA_PER_N, P_F_MIN, P_SMALL_ALPHA, P_DEN_MIN,
       P_N };

/* one sub-step of the mechanics, the exact ZOH: [x, v] <- P [x, v] + g u (both from the old x, v) */
static inline void mech_step(double *x, double *v, double *x_sum, double u, const double *zoh)
{
    double xn = zoh[0] * *x + zoh[1] * *v + zoh[4] * u;
    *v = zoh[2] * *x + zoh[3] * *v + zoh[5] * u;
    *x = xn;
    *x_sum += xn;
}

static void block(const double *cur, Py_ssize_t n, const double *par, double *io, double *hs,
                  double *ms_out, const double *loads)
{
    double lag = par[P_LAG];
    double lag1 = 1.0 - lag;
    double hb = par[P_HB], gain_h = par[P_GAIN_H], c = par[P_C], max_step = par[P_MAX_STEP];
    double ms = par[P_MS], a = par[P_A], k = par[P_K];
    double eps = par[P_EPS], interp = par[P_INTERP];
    double h0 = io[IO_H], h = h0;
    double h_ja = io[IO_H_JA], m_irr = io[IO_M_IRR], m0 = io[IO_M];

    /* field path: eddy lag of the applied field; monotone: never both a rise and a fall between
     * consecutive points of [h0, *hs] */
    double i2_sum = 0.0;
    int rise = 0, fall = 0;
    double h_last = h0;
    for (Py_ssize_t j = 0; j < n; j++) {
        double i = cur[j];
        i2_sum += i * i;
        h = lag * h + lag1 * (hb + gain_h * i);
        hs[j] = h;
        if (h > h_last)
            rise = 1;
        else if (h < h_last)
            fall = 1;
        h_last = h;
    }
    int monotone = !(rise && fall);

    const double *zoh = par + P_P11;                   /* p11, p12, p21, p22, g1, g2 */
    double drive = par[P_DRIVE], load = par[P_LOAD];
    double x = io[IO_X], v = io[IO_V];
    double x_sum = 0.0;
    double span = h - h0;
    int moved;
    double alpha_end = 0.0;
    if (loads != NULL) {
        /* under a load: the effective field H_e = H + alpha_s M, solved at every sub-step */
        double m = m0;
        double alpha_per_n = par[P_ALPHA_PER_N], f_min = par[P_F_MIN];
        moved = h != h0;
        if (monotone) {
            for (Py_ssize_t j = 0; j < n; j++)
                if (loads[j] != loads[0]) {
                    monotone = 0;
                    break;
                }
        }
        for (Py_ssize_t j = 0; j < n; j++) {
            double hj = hs[j], f = loads[j];
            double al = alpha_per_n * (f > f_min ? f : f_min);
            if (al == 0.0) {
                if (hj - h_ja > eps || h_ja - hj > eps) {
                    double m_an;
                    ja_advance(h_ja, hj, m_irr, ms, a, k, max_step, &m_irr, &m_an);
                    m = c * m_an + (1.0 - c) * m_irr;
                    h_ja = hj;
                    moved = 1;
                }
            } else {
                double he, mi, man;
                ja_effective(hj, al, h_ja, m_irr, m, ms, a, k, c, max_step, &he, &mi, &man);
                if (he - h_ja > eps || h_ja - he > eps) {
                    m_irr = mi;
                    m = c * man + (1.0 - c) * mi;
                    h_ja = he;
                    moved = 1;
                }
            }
            ms_out[j] = m;
            double u = drive * m * m - f;
            mech_step(&x, &v, &x_sum, u, zoh);
            alpha_end = al;
        }
    } else if (monotone && -eps <= h - h_ja && h - h_ja <= eps) {
        moved = h != h0;                               /* the field did not move (enough) */
        double u = drive * m0 * m0 - load;
        for (Py_ssize_t j = 0; j < n; j++) {
            ms_out[j] = m0;
            mech_step(&x, &v, &x_sum, u, zoh);
        }
    } else if (monotone && -interp <= span && span <= interp) {
        double m_an;
        ja_advance(h_ja, h, m_irr, ms, a, k, max_step, &m_irr, &m_an);
        double m1 = c * m_an + (1.0 - c) * m_irr;
        h_ja = h;
        double slope = span != 0.0 ? (m1 - m0) / span : 0.0;
        for (Py_ssize_t j = 0; j < n; j++) {
            double m = m0 + slope * (hs[j] - h0);
            ms_out[j] = m;
            double u = drive * m * m - load;
            mech_step(&x, &v, &x_sum, u, zoh);
        }
        ms_out[n - 1] = m1;
        moved = 1;
    } else {
        double m = m0;
        for (Py_ssize_t j = 0; j < n; j++) {
            double hj = hs[j];
            if (hj - h_ja > eps || h_ja - hj > eps) {
                double m_an;
                ja_advance(h_ja, hj, m_irr, ms, a, k, max_step, &m_irr, &m_an);
                m = c * m_an + (1.0 - c) * m_irr;
                h_ja = hj;
            }
            ms_out[j] = m;
            double u = drive * m * m - load;
            mech_step(&x, &v, &x_sum, u, zoh);
        }
        moved = 1;
    }
    io[IO_H] = h;
    io[IO_H_JA] = h_ja;
    io[IO_M_IRR] = m_irr;
    io[IO_M] = ms_out[n - 1];
    io[IO_X] = x;
    io[IO_V] = v;
    io[IO_X_SUM] = x_sum;
    io[IO_I2_SUM] = i2_sum;
    io[IO_MOVED] = moved ? 1.0 : 0.0;
    io[IO_MONOTONE] = monotone ? 1.0 : 0.0;

    /* Plant._end_block: the thermal state (exact for the block's mean heating power); if the
     * temperature moved more than 1e-3 K from the laws' the caller refreshes them (IO_REFRESH),
     * else after a move the state field a L^-1(M/Ms) and the small-signal laws at it (IO_SMALL..:
     * RodSmallSignal's fields in order) */
    double t_c = io[IO_T];
    io[IO_GROWTH] = par[P_EXPANSION] * (t_c - par[P_T0]);
    double t_eq = par[P_AMBIENT] + (i2_sum / (double)n) * par[P_R_COIL] * par[P_R_TH];
    t_c = t_eq + (t_c - t_eq) * par[P_TH_DECAY];
    io[IO_T] = t_c;
    io[IO_REFRESH] = fabs(t_c - par[P_T_LAWS]) > 1e-3 ? 1.0 : 0.0;
    io[IO_SMALL_NEW] = 0.0;
    io[IO_ALPHA] = alpha_end;
    if (io[IO_REFRESH] == 0.0 && (moved || alpha_end != par[P_SMALL_ALPHA])) {
        double y = io[IO_M] / ms;
        if (y > 1.0 - 1e-12)
            y = 1.0 - 1e-12;
        else if (y < -1.0 + 1e-12)
            y = -1.0 + 1e-12;
        double h_eq = io[IO_H_EQ];
        h_eq = a * inverse_langevin(y, h_eq / a, h_eq != 0.0);
        io[IO_H_EQ] = h_eq;
        /* _small_signal_law */
        double q = h_eq / par[P_H_D];
        double d = par[P_D_MAX] * q * exp(1.0 - (q >= 0.0 ? q : -q));
        double r = h_eq / par[P_MU_T_H];
        double mu_t;
        if (alpha_end == 0.0) {
            mu_t = par[P_MU0] * (1.0 + par[P_MU_T_EXTRA] / (1.0 + r * r));
        } else {
            /* under a load: chi / (1 - alpha_s chi) */
            double chi = par[P_MU_T_EXTRA] / (1.0 + r * r);
            double den = 1.0 - alpha_end * chi;
            double s = 1.0 / (den > par[P_DEN_MIN] ? den : par[P_DEN_MIN]);
            d = d * s;
            mu_t = par[P_MU0] * (1.0 + s * chi);
        }
        double e_h = 1.0 / (par[P_INV_E_B] + d * d / mu_t);
        double k_m = e_h * par[P_AREA] / par[P_L_M];
        double k_t = k_m + par[P_K_DISC];
        double c_m = sqrt(k_t * par[P_M_EFF]) / par[P_Q_M];
        double *sm = io + IO_SMALL;
        sm[0] = h_eq;
        sm[1] = d;
        sm[2] = mu_t;
        sm[3] = e_h;
        sm[4] = k_m;
        sm[5] = k_t;
        sm[6] = par[P_M_EFF];
        sm[7] = c_m;
        sm[8] = par[P_AREA];
        sm[9] = par[P_L_M];
        sm[10] = par[P_R_M];
        io[IO_SMALL_NEW] = 1.0;
    }
}

/* ------------------------------------------------------------- the lock-in's linear block */
/* Python's float % for a positive divisor (Objects/floatobject.c float_rem) */
static double py_fmod_pos(double vx, double wx)
{
    double mod = fmod(vx, wx);
    if (mod) {
        if ((wx < 0) != (mod < 0))
            mod += wx;
    } else {
        mod = copysign(0.0, wx);
    }
    return mod;
}

/* LockInEmulator.demodulate_linear's fused block (drivers/sim/lockin.py): the coefficients and
 * the noise draws into the input vector w = [state, coef, xi], res = g @ w (rows in index order),
 * the new filter state back into w, the oscillator advanced; the output sample's phasor turned
 * back by the block's reference phase, as Python's complex arithmetic does it. */
static void fused_block(const double *g, Py_ssize_t rows, Py_ssize_t cols, double *w,
                        double *res, const double *coef, Py_ssize_t p, const double *xi,
                        Py_ssize_t m, Py_ssize_t o2)
{
    for (Py_ssize_t j = 0; j < p; j++)
        w[o2 + j] = coef[j];
    for (Py_ssize_t j = 0; j < m; j++)
        w[o2 + p + j] = xi[j];
    for (Py_ssize_t r = 0; r < rows; r++) {
        const double *row = g + r * cols;
        double acc = 0.0;
        for (Py_ssize_t c = 0; c < cols; c++)
            acc += row[c] * w[c];
        res[r] = acc;
    }
    for (Py_ssize_t j = 0; j < o2; j++)
        w[j] = res[j];
}

/* ------------------------------------------------------------------- the power amplifier */
/* AmplifierEmulator._advance's loop (drivers/sim/amplifier.py), output on and no fault: the
 * target of each sub-step (the input, its ramp or its extra voltage, zeroed where the watchdog
 * has run out), the bandwidth, slew, current and compliance limits, the exact R-L response. The
 * Python's fast path (nothing binds) gives the loop's values exactly, so the loop alone here.
 * Returns the flag bits: 1 current limit, 2 voltage limit, 4 watchdog tripped. */
enum { EXTRA_NONE = 0, EXTRA_RAMP = 1, EXTRA_VOLTS = 2 };

static int amp_block(double *i_out, double *v_out, Py_ssize_t n, const double *extra, int mode,
                     double dv, double a, double g, double alpha, double max_di, double ilim,
                     double vlim, double gain, double v_in, double wd, double last, int has_last,
                     double t_s, double dt_s, double *i_io, double *v_io)
{
    double gv = g * vlim;
    double i = *i_io, v = *v_io;
    int hit_i = 0, hit_v = 0, tripped = 0;
    int watch = wd > 0 && has_last && t_s + (double)(n - 1) * dt_s - last > wd;
    for (Py_ssize_t k = 0; k < n; k++) {
        double target;
        if (mode == EXTRA_RAMP)
            target = gain * (v_in + extra[k] * dv);
        else if (mode == EXTRA_VOLTS)
            target = gain * (v_in + extra[k]);
        else
            target = gain * v_in;
        if (watch && t_s + (double)k * dt_s - last > wd) {
            target = 0.0;
            tripped = 1;
        }
        if (target > ilim) {
            target = ilim;
            hit_i = 1;
        } else if (target < -ilim) {
            target = -ilim;
            hit_i = 1;
        }
        double di = alpha == 1.0 ? target - i : (target - i) * alpha;
        if (di > max_di)
            di = max_di;
        else if (di < -max_di)
            di = -max_di;
        double want = i + di;
        double free = a * i;
        if (want > free + gv) {
            want = free + gv;
            v = vlim;
            hit_v = 1;
        } else if (want < free - gv) {
            want = free - gv;
            v = -vlim;
            hit_v = 1;
        } else {
            v = (want - free) / g;
        }
        i = want;
        i_out[k] = i;
        if (v_out != NULL)
            v_out[k] = v;
    }
    *i_io = i;
    *v_io = v;
    return (hit_i ? 1 : 0) | (hit_v ? 2 : 0) | (tripped ? 4 : 0);
}

/* ------------------------------------------------------------------ the rig's coil block */
/* SimRig.read's sensing-coil coefficients (drivers/sim/rig.py, _coil_coef_py): coef = [a_re,
 * a_im, b_re, b_im, h_prev, hs..., m_prev, ms...]; returns bound + emf_h h_span + emf_m m_span,
 * the spans as the Python takes them (max/min replace on > / <, as Python's max and min). */
static double coil_coef(double *coef, const double *hs, const double *ms, Py_ssize_t n,
                        const double *abab, double h_prev, double m_prev, double emf_h,
                        double emf_m, int monotone, double bound)
{
    coef[0] = abab[0];
    coef[1] = abab[1];
    coef[2] = abab[2];
    coef[3] = abab[3];
    coef[4] = h_prev;
    coef[5 + n] = m_prev;
    for (Py_ssize_t j = 0; j < n; j++) {
        coef[5 + j] = hs[j];
        coef[6 + n + j] = ms[j];
    }
    double h_span, m_span;
    if (monotone) {
        h_span = fabs(hs[0] - h_prev) + fabs(hs[n - 1] - hs[0]);
        m_span = fabs(ms[0] - m_prev) + fabs(ms[n - 1] - ms[0]);
    } else {
        double h_hi = hs[0], h_lo = hs[0], m_hi = ms[0], m_lo = ms[0];
        for (Py_ssize_t j = 1; j < n; j++) {
            if (hs[j] > h_hi)
                h_hi = hs[j];
            if (hs[j] < h_lo)
                h_lo = hs[j];
            if (ms[j] > m_hi)
                m_hi = ms[j];
            if (ms[j] < m_lo)
                m_lo = ms[j];
        }
        h_span = (h_hi > h_prev ? h_hi : h_prev) - (h_lo < h_prev ? h_lo : h_prev);
        m_span = (m_hi > m_prev ? m_hi : m_prev) - (m_lo < m_prev ? m_lo : m_prev);
    }
    return bound + (emf_h * h_span + emf_m * m_span);
}

/* ---------------------------------------------------------------------------- Python glue */
static int get_f8(PyObject *obj, Py_buffer *view, int writable, const char *name)
{
    if (PyObject_GetBuffer(obj, view, (writable ? PyBUF_WRITABLE : 0) | PyBUF_FORMAT | PyBUF_ND
                           | PyBUF_C_CONTIGUOUS) < 0)
        return -1;
    if (view->itemsize != 8 || view->format == NULL || strcmp(view->format, "d") != 0
        || view->ndim != 1) {
        PyErr_Format(PyExc_TypeError, "%s: a contiguous 1-d float64 array is needed", name);
        PyBuffer_Release(view);
        return -1;
    }
    return 0;
}

static PyObject *py_block(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    static const char *names[6] = {"current_a", "par", "io", "hs", "ms", "load_n"};
    Py_buffer v[6];
    int got = 0;
    PyObject *ret = NULL;
    if (nargs != 5 && nargs != 6) {
        PyErr_SetString(PyExc_TypeError, "block(current_a, par, io, hs, ms[, load_n]): 5 or 6 "
                                         "arguments");
        return NULL;
    }
    int want = (nargs == 6 && args[5] != Py_None) ? 6 : 5;
    for (; got < want; got++)
        if (get_f8(args[got], &v[got], got >= 2 && got < 5, names[got]) < 0)
            goto done;
    Py_ssize_t n = v[0].shape[0];
    if (n < 1 || v[3].shape[0] != n || v[4].shape[0] != n || v[1].shape[0] != P_N
        || v[2].shape[0] != IO_N || (want == 6 && v[5].shape[0] != n)) {
        PyErr_SetString(PyExc_ValueError, "block: current_a, hs, ms (and load_n) need the same "
                                          "length >= 1, par and io their fixed lengths");
        goto done;
    }
    block((const double *)v[0].buf, n, (const double *)v[1].buf, (double *)v[2].buf,
          (double *)v[3].buf, (double *)v[4].buf, want == 6 ? (const double *)v[5].buf : NULL);
    ret = Py_NewRef(Py_None);
done:
    for (int j = 0; j < got; j++)
        PyBuffer_Release(&v[j]);
    return ret;
}

static PyObject *py_fused_block(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    /* fused_block(g, w, res, coef, xi or None, o2, phase0, n, wdt, h, off, want_out)
     *   -> (phase1, out_re, out_im)  (out_* 0.0 unless want_out) */
    if (nargs != 12) {
        PyErr_SetString(PyExc_TypeError, "fused_block(g, w, res, coef, xi, o2, phase0, n, wdt, h, "
                                         "off, want_out): 12 arguments");
        return NULL;
    }
    Py_buffer gv, wv, rv, cv, xv;
    int have_x = args[4] != Py_None;
    PyObject *ret = NULL;
    if (PyObject_GetBuffer(args[0], &gv, PyBUF_FORMAT | PyBUF_ND | PyBUF_C_CONTIGUOUS) < 0)
        return NULL;
    if (get_f8(args[1], &wv, 1, "w") < 0)
        goto g_done;
    if (get_f8(args[2], &rv, 1, "res") < 0)
        goto w_done;
    if (get_f8(args[3], &cv, 0, "coef") < 0)
        goto r_done;
    if (have_x && get_f8(args[4], &xv, 0, "xi") < 0)
        goto c_done;
    Py_ssize_t o2 = PyLong_AsSsize_t(args[5]);
    double phase0 = PyFloat_AsDouble(args[6]);
    Py_ssize_t n = PyLong_AsSsize_t(args[7]);
    double wdt = PyFloat_AsDouble(args[8]), h = PyFloat_AsDouble(args[9]);
    double off = PyFloat_AsDouble(args[10]);
    int want = PyObject_IsTrue(args[11]);
    if (PyErr_Occurred())
        goto x_done;
    Py_ssize_t m = have_x ? xv.shape[0] : 0, p = cv.shape[0];
    if (gv.itemsize != 8 || gv.format == NULL || strcmp(gv.format, "d") != 0 || gv.ndim != 2
        || gv.shape[1] != wv.shape[0] || gv.shape[0] != rv.shape[0] || o2 < 0
        || o2 + p + m != wv.shape[0] || rv.shape[0] < o2 + (want ? 2 : 0)) {
        PyErr_SetString(PyExc_ValueError, "fused_block: g must be a C-contiguous float64 "
                        "(len(res), len(w)) matrix with len(w) = o2 + len(coef) + len(xi) and "
                        "len(res) >= o2 (+ 2 for the output)");
        goto x_done;
    }
    const double *r = (const double *)rv.buf;
    fused_block((const double *)gv.buf, gv.shape[0], gv.shape[1], (double *)wv.buf,
                (double *)rv.buf, (const double *)cv.buf, p, have_x ? (const double *)xv.buf : NULL,
                m, o2);
    double phase1 = py_fmod_pos(phase0 + (double)n * wdt, 2.0 * M_PI);
    double out_re = 0.0, out_im = 0.0;
    if (want) {
        /* complex(r[o2], r[o2 + 1]) * cmath.exp(1j * (h * phase0 + off)) */
        double t = h * phase0 + off;
        double c = cos(t), s = sin(t);
        double a = r[o2], b = r[o2 + 1];
        out_re = a * c - b * s;
        out_im = a * s + b * c;
    }
    ret = Py_BuildValue("(ddd)", phase1, out_re, out_im);
x_done:
    if (have_x)
        PyBuffer_Release(&xv);
c_done:
    PyBuffer_Release(&cv);
r_done:
    PyBuffer_Release(&rv);
w_done:
    PyBuffer_Release(&wv);
g_done:
    PyBuffer_Release(&gv);
    return ret;
}

static PyObject *py_output_index(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    /* output_index(n0, n, q) -> k_last or -1: LockInEmulator._output_index */
    if (nargs != 3) {
        PyErr_SetString(PyExc_TypeError, "output_index(n0, n, q): 3 arguments");
        return NULL;
    }
    long long n0 = PyLong_AsLongLong(args[0]), n = PyLong_AsLongLong(args[1]);
    double q = PyFloat_AsDouble(args[2]);
    if (PyErr_Occurred())
        return NULL;
    double m_end = floor((double)(n0 + n) * q + 1e-9);
    if (m_end > floor((double)n0 * q + 1e-9)) {
        long long k_last = (long long)ceil(m_end / q - 1e-9) - 1 - n0;
        if (k_last < 0)
            k_last = 0;
        if (k_last > n - 1)
            k_last = n - 1;
        return PyLong_FromLongLong(k_last);
    }
    return PyLong_FromLong(-1);
}

static PyObject *py_amp_block(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    /* amp_block(i_out, v_out or None, extra or None, mode, dv, a, g, alpha, max_di, ilim, vlim,
     *           gain, v_in, wd, last or None, t_s, dt_s, i0, v0) -> (i_end, v_end, flag_bits) */
    if (nargs != 19) {
        PyErr_SetString(PyExc_TypeError, "amp_block: 19 arguments");
        return NULL;
    }
    Py_buffer iv, vv, ev;
    int have_v = args[1] != Py_None, have_e = args[2] != Py_None;
    PyObject *ret = NULL;
    if (get_f8(args[0], &iv, 1, "i_out") < 0)
        return NULL;
    if (have_v && get_f8(args[1], &vv, 1, "v_out") < 0)
        goto i_done;
    if (have_e && get_f8(args[2], &ev, 0, "extra") < 0)
        goto v_done;
    long mode = PyLong_AsLong(args[3]);
    double d[10];                      /* dv, a, g, alpha, max_di, ilim, vlim, gain, v_in, wd */
    for (int j = 0; j < 10; j++)
        d[j] = PyFloat_AsDouble(args[4 + j]);
    int has_last = args[14] != Py_None;
    double last = has_last ? PyFloat_AsDouble(args[14]) : 0.0;
    double t_s = PyFloat_AsDouble(args[15]), dt_s = PyFloat_AsDouble(args[16]);
    double i0 = PyFloat_AsDouble(args[17]), v0 = PyFloat_AsDouble(args[18]);
    if (PyErr_Occurred())
        goto e_done;
    Py_ssize_t n = iv.shape[0];
    if (n < 1 || (have_v && vv.shape[0] != n) || (mode != EXTRA_NONE && (!have_e || ev.shape[0] != n))
        || mode < 0 || mode > 2) {
        PyErr_SetString(PyExc_ValueError, "amp_block: i_out (and v_out, extra) need the same "
                                          "length >= 1; mode 0, 1 or 2 (1, 2 with extra)");
        goto e_done;
    }
    int bits = amp_block((double *)iv.buf, have_v ? (double *)vv.buf : NULL, n,
                         have_e ? (const double *)ev.buf : NULL, (int)mode, d[0], d[1], d[2], d[3],
                         d[4], d[5], d[6], d[7], d[8], d[9], last, has_last, t_s, dt_s,
                         &i0, &v0);
    ret = Py_BuildValue("(ddi)", i0, v0, bits);
e_done:
    if (have_e)
        PyBuffer_Release(&ev);
v_done:
    if (have_v)
        PyBuffer_Release(&vv);
i_done:
    PyBuffer_Release(&iv);
    return ret;
}

static int get_doubles(PyObject *const *args, Py_ssize_t nargs, Py_ssize_t want, double *out,
                       const char *sig)
{
    if (nargs != want) {
        PyErr_Format(PyExc_TypeError, "%s", sig);
        return -1;
    }
    for (Py_ssize_t j = 0; j < want; j++) {
        out[j] = PyFloat_AsDouble(args[j]);
        if (out[j] == -1.0 && PyErr_Occurred())
            return -1;
    }
    return 0;
}

static PyObject *py_ja_advance(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    double d[7], m_irr, m_an;
    if (get_doubles(args, nargs, 7, d, "ja_advance(h0, h1, m_irr, ms, a, k, max_step)") < 0)
        return NULL;
    ja_advance(d[0], d[1], d[2], d[3], d[4], d[5], d[6], &m_irr, &m_an);
    return Py_BuildValue("(dd)", m_irr, m_an);
}

static PyObject *py_ja_effective(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    double d[10], x, mi, man;
    if (get_doubles(args, nargs, 10, d, "ja_effective(h, alpha, h_ja, m_irr, m_guess, ms, a, k, c, "
                                        "max_step)") < 0)
        return NULL;
    ja_effective(d[0], d[1], d[2], d[3], d[4], d[5], d[6], d[7], d[8], d[9], &x, &mi, &man);
    return Py_BuildValue("(ddd)", x, mi, man);
}

static PyObject *py_inverse_langevin(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    double d[3];
    if (get_doubles(args, nargs, 3, d, "inverse_langevin(y, guess, has_guess)") < 0)
        return NULL;
    return PyFloat_FromDouble(inverse_langevin(d[0], d[1], d[2] != 0.0));
}

static PyObject *py_langevin(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    double d[1];
    if (get_doubles(args, nargs, 1, d, "langevin(x)") < 0)
        return NULL;
    return PyFloat_FromDouble(langevin(d[0]));
}

static PyObject *py_coil_coef(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    /* coil_coef(coef, hs, ms, a_re, a_im, b_re, b_im, h_prev, m_prev, emf_h, emf_m, monotone,
     *           bound) -> bound */
    if (nargs != 13) {
        PyErr_SetString(PyExc_TypeError, "coil_coef(coef, hs, ms, a_re, a_im, b_re, b_im, h_prev, "
                                         "m_prev, emf_h, emf_m, monotone, bound): 13 arguments");
        return NULL;
    }
    double d[10];
    for (int j = 0; j < 10; j++) {
        if (j == 8)
            continue;
        d[j] = PyFloat_AsDouble(args[3 + j]);
        if (d[j] == -1.0 && PyErr_Occurred())
            return NULL;
    }
    int monotone = PyObject_IsTrue(args[11]);
    if (monotone < 0)
        return NULL;
    Py_buffer cv, hv, mv;
    PyObject *ret = NULL;
    if (get_f8(args[0], &cv, 1, "coef") < 0)
        return NULL;
    if (get_f8(args[1], &hv, 0, "hs") < 0)
        goto c_done;
    if (get_f8(args[2], &mv, 0, "ms") < 0)
        goto h_done;
    Py_ssize_t n = hv.shape[0];
    if (n < 1 || mv.shape[0] != n || cv.shape[0] < 6 + 2 * n) {
        PyErr_SetString(PyExc_ValueError, "coil_coef: hs and ms need the same length n >= 1 and "
                                          "coef at least 6 + 2 n");
        goto m_done;
    }
    ret = PyFloat_FromDouble(coil_coef((double *)cv.buf, (const double *)hv.buf,
                                       (const double *)mv.buf, n, d, d[4], d[5], d[6], d[7],
                                       monotone, d[9]));
m_done:
    PyBuffer_Release(&mv);
h_done:
    PyBuffer_Release(&hv);
c_done:
    PyBuffer_Release(&cv);
    return ret;
}

static PyMethodDef methods[] = {
    {"block", (PyCFunction)(void (*)(void))py_block, METH_FASTCALL,
     "block(current_a, par, io, hs, ms): the sub-steps of Plant.step (see plant.py)."},
    {"ja_advance", (PyCFunction)(void (*)(void))py_ja_advance, METH_FASTCALL,
     "ja_advance(h0, h1, m_irr, ms, a, k, max_step) -> (m_irr, m_an)"},
    {"ja_effective", (PyCFunction)(void (*)(void))py_ja_effective, METH_FASTCALL,
     "ja_effective(h, alpha, h_ja, m_irr, m_guess, ms, a, k, c, max_step) -> (h_e, m_irr, m_an)"},
    {"inverse_langevin", (PyCFunction)(void (*)(void))py_inverse_langevin, METH_FASTCALL,
     "inverse_langevin(y, guess, has_guess) -> x with L(x) = y, for |y| < 1 (not checked)"},
    {"langevin", (PyCFunction)(void (*)(void))py_langevin, METH_FASTCALL, "langevin(x) -> L(x)"},
    {"fused_block", (PyCFunction)(void (*)(void))py_fused_block, METH_FASTCALL,
     "fused_block(g, w, res, coef, xi, o2, phase0, n, wdt, h, off, want_out) -> (phase1, re, im):"
     " the lock-in's linear block (see lockin.py)."},
    {"amp_block", (PyCFunction)(void (*)(void))py_amp_block, METH_FASTCALL,
     "amp_block(i_out, v_out, extra, mode, dv, a, g, alpha, max_di, ilim, vlim, gain, v_in, wd, "
     "last, t_s, dt_s, i0, v0) -> (i_end, v_end, flag_bits): the amplifier's block (amplifier.py)."},
    {"output_index", (PyCFunction)(void (*)(void))py_output_index, METH_FASTCALL,
     "output_index(n0, n, q) -> the block's output sample or -1 (see lockin.py)."},
    {"coil_coef", (PyCFunction)(void (*)(void))py_coil_coef, METH_FASTCALL,
     "coil_coef(coef, hs, ms, a_re, a_im, b_re, b_im, h_prev, m_prev, emf_h, emf_m, monotone, "
     "bound) -> bound: the rig's sensing-coil coefficients (see rig.py)."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_fast",
    "The simulated plant's per-block numerics in C (see drivers/sim/plant.py).", -1, methods,
};

PyMODINIT_FUNC PyInit__fast(void)
{
    PyObject *m = PyModule_Create(&module);
    if (m == NULL)
        return NULL;
    if (PyModule_AddIntConstant(m, "IO_N", IO_N) < 0 || PyModule_AddIntConstant(m, "P_N", P_N) < 0
        || PyModule_AddObject(m, "H_E_TOL_AM", PyFloat_FromDouble(H_E_TOL_AM)) < 0) {
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
