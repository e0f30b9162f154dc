/* The control law's per-tick numerics in C: H⁻¹ of every level (hysteresis.py: pi_step,
 * pi_step_levels), NLMS Ĝ and FxNLMS C (nlms.py: _dot, _nlms_update, _ghat_update, _fx_adapt,
 * _fx_output, _hybrid), the GRNN window (grnn.py: grnn_window) and the load model's polynomial
 * (force.py: LoadModel.step, bit for bit). Each does what the Python
 * function of the same name does (the reference, and what runs where this is not built), one
 * element at a time in index order: the PI step bit for bit, the NLMS and GRNN kernels to rounding
 * (the Python uses numpy's dot, exp and sums, whose order and last bits are their own;
 * tests/unit/control/test_control_fast.py runs both). Built by `pip install` (setup.py; optional). -ffp-contract=off, no fast-math. The GIL
 * stays held. Pure: no I/O, no clock, no state of its own.
 *
 * Every array's length is checked against what the call needs (a ValueError, never a write past an
 * end), as the Python does.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>

/* ---------------------------------------------------------------------------- arrays */
typedef struct {
    Py_buffer view;
    int held;
} Arr;

static int arr_get(PyObject *obj, Arr *a, int ndim, int writable, const char *name)
{
    a->held = 0;
    if (PyObject_GetBuffer(obj, &a->view, (writable ? PyBUF_WRITABLE : 0) | PyBUF_FORMAT | PyBUF_ND
                           | PyBUF_C_CONTIGUOUS) < 0)
        return -1;
    a->held = 1;
    if (a->view.itemsize != 8 || a->view.format == NULL || strcmp(a->view.format, "d") != 0
        || a->view.ndim != ndim) {
        PyErr_Format(PyExc_TypeError, "%s: a C-contiguous %d-d float64 array is needed", name, ndim);
        return -1;
    }
    return 0;
}

static void arr_release(Arr *a, int n)
{
    for (int j = 0; j < n; j++)
        if (a[j].held) {
            PyBuffer_Release(&a[j].view);
            a[j].held = 0;
        }
}

#define LEN(a) ((a).view.shape[0])
#define D(a) ((double *)(a).view.buf)

static int get_d(PyObject *o, double *out)
{
    *out = PyFloat_AsDouble(o);
    return (*out == -1.0 && PyErr_Occurred()) ? -1 : 0;
}

static int get_n(PyObject *o, Py_ssize_t *out)
{
    *out = PyLong_AsSsize_t(o);
    return (*out == -1 && PyErr_Occurred()) ? -1 : 0;
}

static int get_b(PyObject *o, int *out)
{
    *out = PyObject_IsTrue(o);
    return *out < 0 ? -1 : 0;
}

static int nargs_is(Py_ssize_t nargs, Py_ssize_t want, const char *sig)
{
    if (nargs != want) {
        PyErr_Format(PyExc_TypeError, "%s: %zd arguments, got %zd", sig, want, nargs);
        return 0;
    }
    return 1;
}

/* ------------------------------------------------------------------------------- H⁻¹ */
enum { P_LO, P_INV, P_P0, P_P1, P_S0, P_S1, P_C, P_NPOLY, P_NOPS, P_HEADER };

/* pi_step on raw pointers; -1 (and a ValueError) if the lengths do not fit */
static int pi_step(double x, double *z, Py_ssize_t nz, const double *packed, Py_ssize_t np_,
                   double *out)
{
    if (np_ < P_HEADER) {
        PyErr_SetString(PyExc_ValueError, "PI step: the packed parameters are too short for the model");
        return -1;
    }
    Py_ssize_t npoly = (Py_ssize_t)packed[P_NPOLY], nops = (Py_ssize_t)packed[P_NOPS];
    if (npoly < 0 || nops < 0 || nz < nops || np_ < P_HEADER + npoly + 2 * nops) {
        PyErr_SetString(PyExc_ValueError,
                        "PI step: the state or the packed parameters are too short for the model");
        return -1;
    }
    double xn = (x - packed[P_LO]) * packed[P_INV];
    double p;
    if (xn < 0.0) {
        p = packed[P_P0] + packed[P_S0] * xn;
    } else if (xn > 1.0) {
        p = packed[P_P1] + packed[P_S1] * (xn - 1.0);
    } else {
        p = 0.0;
        for (Py_ssize_t j = P_HEADER; j < P_HEADER + npoly; j++)   /* Horner */
            p = p * xn + packed[j];
    }
    double acc = packed[P_C];
    Py_ssize_t r0 = P_HEADER + npoly, w0 = r0 + nops;
    for (Py_ssize_t i = 0; i < nops; i++) {
        double zi = z[i];
        if (p < zi)
            zi = p;
        double q = p - packed[r0 + i];
        if (q > zi)
            zi = q;
        z[i] = zi;
        acc += packed[w0 + i] * zi;
    }
    *out = acc;
    return 0;
}

static PyObject *py_pi_step(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    /* pi_step(x, z, packed) -> y */
    Arr a[2];
    double x, y;
    PyObject *ret = NULL;
    a[0].held = a[1].held = 0;
    if (!nargs_is(nargs, 3, "pi_step(x, z, packed)") || get_d(args[0], &x) < 0
        || arr_get(args[1], &a[0], 1, 1, "z") < 0 || arr_get(args[2], &a[1], 1, 0, "packed") < 0)
        goto done;
    if (pi_step(x, D(a[0]), LEN(a[0]), D(a[1]), LEN(a[1]), &y) == 0)
        ret = PyFloat_FromDouble(y);
done:
    arr_release(a, 2);
    return ret;
}

static PyObject *py_pi_step_levels(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    /* pi_step_levels(x, q, z (L, nz), packed (L, np), cov (L, 2), out (L), bi, bj, alpha) -> blend */
    Arr a[4];
    double x, q, alpha;
    Py_ssize_t bi, bj;
    PyObject *ret = NULL;
    for (int j = 0; j < 4; j++)
        a[j].held = 0;
    if (!nargs_is(nargs, 9, "pi_step_levels(x, q, z, packed, cov, out, bi, bj, alpha)")
        || get_d(args[0], &x) < 0 || get_d(args[1], &q) < 0
        || arr_get(args[2], &a[0], 2, 1, "z") < 0 || arr_get(args[3], &a[1], 2, 0, "packed") < 0
        || arr_get(args[4], &a[2], 2, 0, "cov") < 0 || arr_get(args[5], &a[3], 1, 1, "out") < 0
        || get_n(args[6], &bi) < 0 || get_n(args[7], &bj) < 0 || get_d(args[8], &alpha) < 0)
        goto done;
    Py_ssize_t n = LEN(a[0]);
    if (LEN(a[1]) != n || LEN(a[2]) != n || a[2].view.shape[1] != 2 || LEN(a[3]) != n
        || !(0 <= bi && bi < n && 0 <= bj && bj < n)) {
        PyErr_SetString(PyExc_ValueError,
                        "PI levels: the arrays' rows or the blend's indices do not match the levels");
        goto done;
    }
    Py_ssize_t nz = a[0].view.shape[1], np_ = a[1].view.shape[1];
    double *z = D(a[0]), *out = D(a[3]);
    const double *packed = D(a[1]), *cov = D(a[2]);
    for (Py_ssize_t k = 0; k < n; k++) {
        double y;
        if (pi_step(x, z + k * nz, nz, packed + k * np_, np_, &y) < 0)
            goto done;
        out[k] = y + cov[2 * k] * (q - cov[2 * k + 1]);
    }
    ret = PyFloat_FromDouble(out[bi] + alpha * (out[bj] - out[bi]));
done:
    arr_release(a, 4);
    return ret;
}

/* ------------------------------------------------------------------------------ NLMS */
static double dot(const double *a, const double *b, Py_ssize_t n)
{
    double acc = 0.0;
    for (Py_ssize_t k = 0; k < n; k++)
        acc += a[k] * b[k];
    return acc;
}

static void nlms_update(double *w, const double *x, Py_ssize_t n, double mu, double tau, double e)
{
    if (mu == 0.0)
        return;
    double g = 2.0 * mu * e / (dot(x, x, n) + tau);
    for (Py_ssize_t k = 0; k < n; k++)
        w[k] = w[k] + x[k] * g;
}

static int fx_adapt(const double *g_taps, Py_ssize_t ng, double *d, double *f, double *w,
                    Py_ssize_t nw, Py_ssize_t nd, Py_ssize_t nf, Py_ssize_t taps, int bias,
                    double bias_value, double mu, double tau, double e, int adapt, double *fv_out)
{
    if (ng != taps) {
        PyErr_SetString(PyExc_ValueError, "FxNLMS: Ĝ must have as many taps as C");
        return -1;
    }
    if (nd != nw || nf != nw || nw != taps + (bias ? 1 : 0) || taps < 1) {
        PyErr_SetString(PyExc_ValueError,
                        "FxNLMS: the regressors, the weights and the taps differ in length");
        return -1;
    }
    double fv = dot(g_taps, d, taps);
    for (Py_ssize_t k = taps - 1; k > 0; k--)
        f[k] = f[k - 1];
    f[0] = fv;
    if (bias) {
        double sg = 0.0;
        for (Py_ssize_t k = 0; k < taps; k++)
            sg += g_taps[k];
        f[taps] = bias_value * sg;
    }
    if (adapt)
        nlms_update(w, f, nw, mu, tau, e);
    *fv_out = fv;
    return 0;
}

static int fx_output(double *d, const double *w, Py_ssize_t nd, Py_ssize_t nw, Py_ssize_t taps,
                     double d_preview, double *u_out)
{
    if (nd != nw || !(0 < taps && taps <= nd)) {
        PyErr_SetString(PyExc_ValueError,
                        "FxNLMS: the regressor, the weights and the taps differ in length");
        return -1;
    }
    for (Py_ssize_t k = taps - 1; k > 0; k--)
        d[k] = d[k - 1];
    d[0] = d_preview;
    *u_out = dot(w, d, nd);
    return 0;
}

static int length_mismatch(void)
{
    PyErr_SetString(PyExc_ValueError, "NLMS: the regressor and the weights differ in length");
    return -1;
}

static PyObject *py_dot(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    Arr a[2];
    PyObject *ret = NULL;
    a[0].held = a[1].held = 0;
    if (!nargs_is(nargs, 2, "_dot(a, b)") || arr_get(args[0], &a[0], 1, 0, "a") < 0
        || arr_get(args[1], &a[1], 1, 0, "b") < 0)
        goto done;
    if (LEN(a[0]) != LEN(a[1])) {
        length_mismatch();
        goto done;
    }
    ret = PyFloat_FromDouble(dot(D(a[0]), D(a[1]), LEN(a[0])));
done:
    arr_release(a, 2);
    return ret;
}

static PyObject *py_nlms_update(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    /* _nlms_update(w, x, mu, tau, e) */
    Arr a[2];
    double mu, tau, e;
    PyObject *ret = NULL;
    a[0].held = a[1].held = 0;
    if (!nargs_is(nargs, 5, "_nlms_update(w, x, mu, tau, e)")
        || arr_get(args[0], &a[0], 1, 1, "w") < 0 || arr_get(args[1], &a[1], 1, 0, "x") < 0
        || get_d(args[2], &mu) < 0 || get_d(args[3], &tau) < 0 || get_d(args[4], &e) < 0)
        goto done;
    if (LEN(a[0]) != LEN(a[1])) {
        length_mismatch();
        goto done;
    }
    nlms_update(D(a[0]), D(a[1]), LEN(a[0]), mu, tau, e);
    ret = Py_NewRef(Py_None);
done:
    arr_release(a, 2);
    return ret;
}

static PyObject *py_ghat_update(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    /* _ghat_update(w, x, y, mu, tau, adapt) -> (yh, e) */
    Arr a[2];
    double y, mu, tau;
    int adapt;
    PyObject *ret = NULL;
    a[0].held = a[1].held = 0;
    if (!nargs_is(nargs, 6, "_ghat_update(w, x, y, mu, tau, adapt)")
        || arr_get(args[0], &a[0], 1, 1, "w") < 0 || arr_get(args[1], &a[1], 1, 0, "x") < 0
        || get_d(args[2], &y) < 0 || get_d(args[3], &mu) < 0 || get_d(args[4], &tau) < 0
        || get_b(args[5], &adapt) < 0)
        goto done;
    if (LEN(a[0]) != LEN(a[1])) {
        length_mismatch();
        goto done;
    }
    double yh = dot(D(a[0]), D(a[1]), LEN(a[0]));
    double e = y - yh;
    if (adapt)
        nlms_update(D(a[0]), D(a[1]), LEN(a[0]), mu, tau, e);
    ret = Py_BuildValue("(dd)", yh, e);
done:
    arr_release(a, 2);
    return ret;
}

static PyObject *py_fx_adapt(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    /* _fx_adapt(g_taps, d, f, w, taps, bias, bias_value, mu, tau, e, adapt) -> f */
    Arr a[4];
    Py_ssize_t taps;
    int bias, adapt;
    double bias_value, mu, tau, e, fv;
    PyObject *ret = NULL;
    for (int j = 0; j < 4; j++)
        a[j].held = 0;
    if (!nargs_is(nargs, 11, "_fx_adapt(g_taps, d, f, w, taps, bias, bias_value, mu, tau, e, adapt)")
        || arr_get(args[0], &a[0], 1, 0, "g_taps") < 0 || arr_get(args[1], &a[1], 1, 1, "d") < 0
        || arr_get(args[2], &a[2], 1, 1, "f") < 0 || arr_get(args[3], &a[3], 1, 1, "w") < 0
        || get_n(args[4], &taps) < 0 || get_b(args[5], &bias) < 0 || get_d(args[6], &bias_value) < 0
        || get_d(args[7], &mu) < 0 || get_d(args[8], &tau) < 0 || get_d(args[9], &e) < 0
        || get_b(args[10], &adapt) < 0)
        goto done;
    if (fx_adapt(D(a[0]), LEN(a[0]), D(a[1]), D(a[2]), D(a[3]), LEN(a[3]), LEN(a[1]), LEN(a[2]),
                 taps, bias, bias_value, mu, tau, e, adapt, &fv) == 0)
        ret = PyFloat_FromDouble(fv);
done:
    arr_release(a, 4);
    return ret;
}

static PyObject *py_fx_output(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    /* _fx_output(d, w, taps, d_preview) -> u */
    Arr a[2];
    Py_ssize_t taps;
    double d_preview, u;
    PyObject *ret = NULL;
    a[0].held = a[1].held = 0;
    if (!nargs_is(nargs, 4, "_fx_output(d, w, taps, d_preview)")
        || arr_get(args[0], &a[0], 1, 1, "d") < 0 || arr_get(args[1], &a[1], 1, 0, "w") < 0
        || get_n(args[2], &taps) < 0 || get_d(args[3], &d_preview) < 0)
        goto done;
    if (fx_output(D(a[0]), D(a[1]), LEN(a[0]), LEN(a[1]), taps, d_preview, &u) == 0)
        ret = PyFloat_FromDouble(u);
done:
    arr_release(a, 2);
    return ret;
}

static PyObject *py_hybrid(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    /* _hybrid(gx, gw, g_taps, y, mu_g, tau_g, adapt_g, cd, cf, cw, c_taps, bias, bias_value,
     *         mu_c, tau_c, e, adapt_c, d_preview) -> (yh, eg, fv, u) */
    Arr a[5];
    Py_ssize_t g_taps, c_taps;
    double y, mu_g, tau_g, bias_value, mu_c, tau_c, e, d_preview, fv, u;
    int adapt_g, bias, adapt_c;
    PyObject *ret = NULL;
    for (int j = 0; j < 5; j++)
        a[j].held = 0;
    if (!nargs_is(nargs, 18, "_hybrid(gx, gw, g_taps, y, mu_g, tau_g, adapt_g, cd, cf, cw, c_taps, "
                             "bias, bias_value, mu_c, tau_c, e, adapt_c, d_preview)")
        || arr_get(args[0], &a[0], 1, 0, "gx") < 0 || arr_get(args[1], &a[1], 1, 1, "gw") < 0
        || get_n(args[2], &g_taps) < 0 || get_d(args[3], &y) < 0 || get_d(args[4], &mu_g) < 0
        || get_d(args[5], &tau_g) < 0 || get_b(args[6], &adapt_g) < 0
        || arr_get(args[7], &a[2], 1, 1, "cd") < 0 || arr_get(args[8], &a[3], 1, 1, "cf") < 0
        || arr_get(args[9], &a[4], 1, 1, "cw") < 0 || get_n(args[10], &c_taps) < 0
        || get_b(args[11], &bias) < 0 || get_d(args[12], &bias_value) < 0
        || get_d(args[13], &mu_c) < 0 || get_d(args[14], &tau_c) < 0 || get_d(args[15], &e) < 0
        || get_b(args[16], &adapt_c) < 0 || get_d(args[17], &d_preview) < 0)
        goto done;
    Py_ssize_t ng = LEN(a[1]);
    if (LEN(a[0]) != ng) {
        length_mismatch();
        goto done;
    }
    double *gw = D(a[1]);
    double yh = dot(gw, D(a[0]), ng);
    double eg = y - yh;
    if (adapt_g)
        nlms_update(gw, D(a[0]), ng, mu_g, tau_g, eg);
    /* gw[:g_taps]: Python's slice clamps to the length */
    Py_ssize_t gt = g_taps < 0 ? 0 : (g_taps > ng ? ng : g_taps);
    if (fx_adapt(gw, gt, D(a[2]), D(a[3]), D(a[4]), LEN(a[4]), LEN(a[2]), LEN(a[3]), c_taps, bias,
                 bias_value, mu_c, tau_c, e, adapt_c, &fv) < 0)
        goto done;
    if (fx_output(D(a[2]), D(a[4]), LEN(a[2]), LEN(a[4]), c_taps, d_preview, &u) < 0)
        goto done;
    ret = Py_BuildValue("(dddd)", yh, eg, fv, u);
done:
    arr_release(a, 5);
    return ret;
}

/* ------------------------------------------------------------------------------ GRNN */
#define CLIP (-600.0)

static double log_kernel(const double *tab, Py_ssize_t cols, Py_ssize_t i, const double *x,
                         Py_ssize_t d, double q_last)
{
    const double *row = tab + i * cols;
    double lk = 0.0;
    for (Py_ssize_t k = 0; k < d; k++)
        lk += row[k] * x[k];
    lk += row[d];
    lk += row[d + 1] * q_last;
    return lk;
}

static void kernel_sums(const double *tab, Py_ssize_t cols, Py_ssize_t lo, Py_ssize_t hi,
                        const double *x, Py_ssize_t d, double q_last, double shift, double e_clip,
                        double *num_out, double *den_out)
{
    double num = 0.0, den = 0.0;
    for (Py_ssize_t i = lo; i < hi; i++) {
        double lk = log_kernel(tab, cols, i, x, d, q_last) - shift;
        double w = lk <= CLIP ? e_clip : exp(lk);
        num += w * tab[i * cols + d + 2];
        den += w;
    }
    *num_out = num;
    *den_out = den;
}

static PyObject *py_grnn_window(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    /* grnn_window(v (3, d), d, wd, half_inv2, tab (N, d + 4), half, min_den_per_centre) -> y */
    Arr a[2];
    Py_ssize_t d, wd;
    double half_inv2, half, min_den;
    PyObject *ret = NULL;
    a[0].held = a[1].held = 0;
    if (!nargs_is(nargs, 7, "grnn_window(v, d, wd, half_inv2, tab, half, min_den_per_centre)")
        || arr_get(args[0], &a[0], 2, 0, "v") < 0 || get_n(args[1], &d) < 0
        || get_n(args[2], &wd) < 0 || get_d(args[3], &half_inv2) < 0
        || arr_get(args[4], &a[1], 2, 0, "tab") < 0 || get_d(args[5], &half) < 0
        || get_d(args[6], &min_den) < 0)
        goto done;
    Py_ssize_t n = LEN(a[1]), cols = a[1].view.shape[1];
    if (LEN(a[0]) != 3 || a[0].view.shape[1] != d || cols != d + 4 || !(0 <= wd && wd < d) || n < 1) {
        PyErr_SetString(PyExc_ValueError,
                        "GRNN window: the input rows or the table do not match the inputs");
        goto done;
    }
    const double *v = D(a[0]), *tab = D(a[1]);
    const double *x = v, *mean = v + d, *inv_std = v + 2 * d;
    double e_clip = exp(CLIP);
    double ss = 0.0, key = 0.0;
    for (Py_ssize_t k = 0; k < d; k++) {
        double sk = (x[k] - mean[k]) * inv_std[k];
        if (k == wd)
            key = sk;
        ss += sk * sk;
    }
    double q_last = -half_inv2 * ss;
    double x_lo = key - half;
    Py_ssize_t lo = 0, hi = n;
    while (lo < hi) {                        /* bisect_left */
        Py_ssize_t mid = (lo + hi) / 2;
        if (tab[mid * cols + d + 3] < x_lo)
            lo = mid + 1;
        else
            hi = mid;
    }
    double x_hi = key + half;
    Py_ssize_t b = lo;
    hi = n;
    while (b < hi) {                         /* bisect_right from lo */
        Py_ssize_t mid = (b + hi) / 2;
        if (x_hi < tab[mid * cols + d + 3])
            hi = mid;
        else
            b = mid + 1;
    }
    Py_ssize_t m = hi - lo;
    double num, den;
    if (m) {
        kernel_sums(tab, cols, lo, hi, x, d, q_last, 0.0, e_clip, &num, &den);
        if (den >= (double)m * min_den) {
            ret = PyFloat_FromDouble(num / den);
            goto done;
        }
    }
    kernel_sums(tab, cols, 0, n, x, d, q_last, 0.0, e_clip, &num, &den);
    if (den < 1e-200) {                      /* no centre within reach: shift by the exact max */
        double top = -INFINITY;
        for (Py_ssize_t i = 0; i < n; i++) {
            double lk = log_kernel(tab, cols, i, x, d, q_last);
            if (lk != lk) {                  /* NaN propagates, as in numpy's max */
                top = lk;
                break;
            }
            if (lk > top)
                top = lk;
        }
        kernel_sums(tab, cols, 0, n, x, d, q_last, top, e_clip, &num, &den);
    }
    ret = PyFloat_FromDouble(num / den);
done:
    arr_release(a, 2);
    return ret;
}


/* ------------------------------------------------------------------------ the load model */
#define LOAD_MAX_TERMS 256
#define LOAD_MAX_INPUTS 16

/* force.LoadModel.step: z = clamp((x - mean) inv_std, ±zc); t[0] = 1, t[j + 1] = t[chain[2j]]
 * z[chain[2j + 1]] (the chain's indices held as float64); f = Σ t cf, dx = Σ t cx in index order,
 * bounded to [f_lo, f_hi] and ±dx_max. Bit for bit the Python's (the same operations in order). */
static PyObject *py_load_poly(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    Arr a[5];
    PyObject *ret = NULL, *seq = NULL;
    double z[LOAD_MAX_INPUTS], t[LOAD_MAX_TERMS];
    double zc, f_lo, f_hi, dm;
    for (int j = 0; j < 5; j++)
        a[j].held = 0;
    if (!nargs_is(nargs, 10, "load_poly(x, mean, inv_std, chain, cf, cx, zc, f_lo, f_hi, dx_max)"))
        goto done;
    if (arr_get(args[1], &a[0], 1, 0, "mean") < 0 || arr_get(args[2], &a[1], 1, 0, "inv_std") < 0
        || arr_get(args[3], &a[2], 1, 0, "chain") < 0 || arr_get(args[4], &a[3], 1, 0, "cf") < 0
        || arr_get(args[5], &a[4], 1, 0, "cx") < 0 || get_d(args[6], &zc) < 0 || get_d(args[7], &f_lo) < 0
        || get_d(args[8], &f_hi) < 0 || get_d(args[9], &dm) < 0)
        goto done;
    seq = PySequence_Fast(args[0], "load_poly: x must be a sequence of floats");
    if (seq == NULL)
        goto done;
    Py_ssize_t n = PySequence_Fast_GET_SIZE(seq), nt = LEN(a[3]);
    if (n > LOAD_MAX_INPUTS || LEN(a[0]) != n || LEN(a[1]) != n || nt > LOAD_MAX_TERMS || nt < 1
        || LEN(a[4]) != nt || LEN(a[2]) != 2 * (nt - 1)) {
        PyErr_SetString(PyExc_ValueError, "load_poly: the inputs, means, coefficients and chain differ in length");
        goto done;
    }
    PyObject **items = PySequence_Fast_ITEMS(seq);
    const double *mean = D(a[0]), *is = D(a[1]), *ch = D(a[2]), *cf = D(a[3]), *cx = D(a[4]);
    for (Py_ssize_t k = 0; k < n; k++) {
        double v;
        if (get_d(items[k], &v) < 0)
            goto done;
        v = (v - mean[k]) * is[k];
        v = (-zc > v) ? -zc : v; /* max(v, -zc) then min(v, zc), as Python's (NaN passes) */
        z[k] = (zc < v) ? zc : v;
    }
    t[0] = 1.0;
    for (Py_ssize_t j = 1; j < nt; j++) {
        Py_ssize_t p = (Py_ssize_t)ch[2 * (j - 1)], v = (Py_ssize_t)ch[2 * (j - 1) + 1];
        if (p < 0 || p >= j || v < 0 || v >= n) {
            PyErr_SetString(PyExc_ValueError, "load_poly: the chain's indices are out of range");
            goto done;
        }
        t[j] = t[p] * z[v];
    }
    double f = 0.0, dx = 0.0;
    for (Py_ssize_t j = 0; j < nt; j++)
        f += t[j] * cf[j];
    for (Py_ssize_t j = 0; j < nt; j++)
        dx += t[j] * cx[j];
    f = f < f_lo ? f_lo : (f > f_hi ? f_hi : f);
    dx = dx < -dm ? -dm : (dx > dm ? dm : dx);
    ret = Py_BuildValue("(dd)", f, dx);
done:
    Py_XDECREF(seq);
    arr_release(a, 5);
    return ret;
}

/* --------------------------------------------------------------------------- the module */
#define FAST(name, doc) {#name, (PyCFunction)(void (*)(void))py_##name, METH_FASTCALL, doc}

static PyMethodDef methods[] = {
    FAST(pi_step, "pi_step(x, z, packed) -> y: hysteresis.pi_step"),
    FAST(pi_step_levels, "pi_step_levels(x, q, z, packed, cov, out, bi, bj, alpha) -> blend: "
                         "hysteresis.pi_step_levels"),
    FAST(dot, "_dot(a, b): nlms._dot"),
    FAST(nlms_update, "_nlms_update(w, x, mu, tau, e): nlms._nlms_update"),
    FAST(ghat_update, "_ghat_update(w, x, y, mu, tau, adapt) -> (yh, e): nlms._ghat_update"),
    FAST(fx_adapt, "_fx_adapt(g_taps, d, f, w, taps, bias, bias_value, mu, tau, e, adapt) -> f: "
                   "nlms._fx_adapt"),
    FAST(fx_output, "_fx_output(d, w, taps, d_preview) -> u: nlms._fx_output"),
    FAST(hybrid, "_hybrid(...) -> (yh, eg, fv, u): nlms._hybrid"),
    FAST(grnn_window, "grnn_window(v, d, wd, half_inv2, tab, half, min_den_per_centre) -> y: "
                      "grnn.grnn_window"),
    FAST(load_poly, "load_poly(x, mean, inv_std, chain, cf, cx, zc, f_lo, f_hi, dx_max) -> (f, dx): "
                    "force.LoadModel.step"),
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_fast",
    "The control law's per-tick numerics in C (see ssgmt_rt/control: hysteresis, nlms, grnn).", -1,
    methods,
};

PyMODINIT_FUNC PyInit__fast(void)
{
    return PyModule_Create(&module);
}
