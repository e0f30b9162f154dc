"""Adaptive FIR filters: NLMS identification of Ĝ and the filtered-reference NLMS controller C.

Spec control.md §2–3, "2μ" convention throughout::

    w(n + 1) = w(n) + 2 μ e(n) x⃗(n) / (‖x⃗(n)‖² + τ)          0 < μ < 1 is stable

Tick convention (the same one :func:`fit_fir` uses, so an offline fit initialises the online filter):
a command v(n) computed at tick n acts during the *next* period, so the sample y(n) read at tick n
depends on v(n − 1), v(n − 2), …. Tap k of a Ĝ weight vector therefore multiplies v(n − 1 − k)
(``delay = 1`` below); Ĝ(z) = z⁻¹ Σ_k w_k z⁻ᵏ.

Operating point: trajectories ride on an offset of tens of µm. The filters work on deviations from
an operating point (the caller subtracts it) and optionally carry a *bias tap*, a regressor entry
held at ``bias_value`` so the filter can also learn a constant (a DC offset the static inverse
misses, e.g. thermal expansion between calibrated temperatures).

Per-tick methods use only preallocated numpy buffers and in-place operations: each is one call of a
kernel (in C where built: ``_fast.c``, the same arithmetic), and :func:`hybrid_step` does a tick's Ĝ update, C adaptation and C
output in one call. The kernels' dot products and sums run in index order (numpy's ``dot`` went
through BLAS, whose summation order differs: results agree to rounding, ~1e-16 relative).
"""

from __future__ import annotations

import math

from typing import Any

import numpy as np


_accel: Any
try:  # the C accelerator (setup.py; ssgmt_rt/control/_fast.c), else the Python below
    from ssgmt_rt.control import _fast as _accel
except ImportError:
    _accel = None

__all__ = [
    "fractional_delay",
    "DelayLine",
    "NLMS",
    "GHatIdentifier",
    "FxNLMSController",
    "hybrid_step",
    "FirFit",
    "fit_fir",
    "fir_response",
    "fir_group_delay_ticks",
    "delayed_inverse_fir",
    "unit_impulse_inverse",
]


# ------------------------------------------------------------------------------------------------
# Per-tick kernels: in C where built (ssgmt_rt/control/_fast.c, the same arithmetic), else these
# ------------------------------------------------------------------------------------------------


def _dot_py(a, b):
    """Σ a_k b_k (equal lengths checked by the callers). numpy's dot, whose BLAS sums in an order
    of its own: the C (index order) and this agree to rounding, not bit for bit."""
    return float(a.dot(b))


_dot = _accel.dot if _accel is not None else _dot_py


def _nlms_update_py(w, x, mu, tau, e):
    """w ← w + x · 2 μ e / (‖x‖² + τ) (nothing when μ = 0)."""
    n = w.shape[0]
    if x.shape[0] != n:
        raise ValueError("NLMS: the regressor and the weights differ in length")
    if mu == 0.0:
        return
    g = 2.0 * mu * e / (_dot(x, x) + tau)
    w += x * g  # w[k] + x[k] g, element by element


_nlms_update = _accel.nlms_update if _accel is not None else _nlms_update_py


def _ghat_update_py(w, x, y, mu, tau, adapt):
    """Ĝ's tick: ŷ = wᵀx, e = y − ŷ, NLMS on e if ``adapt``; returns (ŷ, e)."""
    if x.shape[0] != w.shape[0]:
        raise ValueError("NLMS: the regressor and the weights differ in length")
    yh = _dot(w, x)
    e = y - yh
    if adapt:
        _nlms_update(w, x, mu, tau, e)
    return yh, e


_ghat_update = _accel.ghat_update if _accel is not None else _ghat_update_py


def _fx_adapt_py(g_taps, d, f, w, taps, bias, bias_value, mu, tau, e, adapt):
    """C's adaptation: f = ĝᵀ d⃗(n − 1) pushed into f⃗ (bias entry: bias_value · Σ ĝ), NLMS of w on e
    with regressor f⃗ if ``adapt``; returns f."""
    if g_taps.shape[0] != taps:
        raise ValueError("FxNLMS: Ĝ must have as many taps as C")
    if d.shape[0] != w.shape[0] or f.shape[0] != w.shape[0] or w.shape[0] != taps + (1 if bias else 0):
        raise ValueError("FxNLMS: the regressors, the weights and the taps differ in length")
    fv = _dot(g_taps, d[:taps])
    f[1:taps] = f[: taps - 1].copy()
    f[0] = fv
    if bias:
        f[taps] = bias_value * float(g_taps.sum())
    if adapt:
        _nlms_update(w, f, mu, tau, e)
    return fv


_fx_adapt = _accel.fx_adapt if _accel is not None else _fx_adapt_py


def _fx_output_py(d, w, taps, d_preview):
    """Push d(n + Δ) into d⃗ and return wᵀ d⃗ (the bias entry included)."""
    if d.shape[0] != w.shape[0] or not 0 < taps <= d.shape[0]:
        raise ValueError("FxNLMS: the regressor, the weights and the taps differ in length")
    d[1:taps] = d[: taps - 1].copy()
    d[0] = d_preview
    return _dot(w, d)


_fx_output = _accel.fx_output if _accel is not None else _fx_output_py


def _hybrid_py(
    gx,
    gw,
    g_taps,
    y,
    mu_g,
    tau_g,
    adapt_g,
    cd,
    cf,
    cw,
    c_taps,
    bias,
    bias_value,
    mu_c,
    tau_c,
    e,
    adapt_c,
    d_preview,
):
    """:func:`hybrid_step`'s kernel: the three kernels above in their per-tick order."""
    yh, eg = _ghat_update(gw, gx, y, mu_g, tau_g, adapt_g)
    fv = _fx_adapt(gw[:g_taps], cd, cf, cw, c_taps, bias, bias_value, mu_c, tau_c, e, adapt_c)
    u = _fx_output(cd, cw, c_taps, d_preview)
    return yh, eg, fv, u


_hybrid = _accel.hybrid if _accel is not None else _hybrid_py


class DelayLine:
    """A newest-first regressor [x(n), x(n − 1), …, x(n − K + 1)] in a preallocated array."""

    __slots__ = ("buf",)

    def __init__(self, n: int, fill: float = 0.0):
        if n < 1:
            raise ValueError(f"delay line length must be >= 1, got {n}")
        self.buf = np.full(n, float(fill))

    def push(self, x: float) -> None:
        b = self.buf
        b[1:] = b[:-1]
        b[0] = x

    def fill(self, x: float) -> None:
        self.buf.fill(x)

    def shift(self, delta: float) -> None:
        """Add ``delta`` to every stored value (re-basing when the operating point moves)."""
        self.buf += delta


class NLMS:
    """Normalised LMS on an explicit regressor: ``predict(x)``, ``update(x, e)``.

    ``weights``: initial weights (copied); ``mu``: step size (2μ convention, 0 ≤ μ < 1);
    ``tau``: regularisation of the normalisation (units of x²).
    """

    __slots__ = ("w", "mu", "tau")

    def __init__(self, weights, mu: float, tau: float):
        self.w = np.array(weights, dtype=float).ravel()
        self.set_step(mu, tau)

    def set_step(self, mu: float, tau: float) -> None:
        if not (0.0 <= mu < 1.0):
            raise ValueError(f"NLMS step size mu must be in [0, 1), got {mu}")
        if not (tau > 0.0 and math.isfinite(tau)):
            raise ValueError(f"NLMS regularisation tau must be > 0, got {tau}")
        self.mu = float(mu)
        self.tau = float(tau)

    def predict(self, x: np.ndarray) -> float:
        x = np.ascontiguousarray(x, dtype=float)  # (not per tick: Ĝ and C call the kernels directly)
        if x.shape != self.w.shape:
            raise ValueError("NLMS: the regressor and the weights differ in length")
        return _dot(self.w, x)

    def update(self, x: np.ndarray, e: float) -> None:
        _nlms_update(self.w, np.ascontiguousarray(x, dtype=float), self.mu, self.tau, e)


class GHatIdentifier:
    """Online identification of Ĝ: ŷ(n) = w_gᵀ [v(n−1) … v(n−K)] (+ bias), NLMS on y(n) − ŷ(n).

    Per tick: :meth:`update` with the measured (deviation) output y(n), *then* :meth:`push` the new
    input v(n). ``weights`` are the K FIR taps (e.g. from :func:`fit_fir`); ``bias`` adds a bias tap
    whose weight starts at ``bias_weight``.
    """

    def __init__(
        self,
        weights,
        mu: float = 0.05,
        tau: float = 1.0,
        *,
        bias: bool = False,
        bias_value: float = 1.0,
        bias_weight: float = 0.0,
    ):
        w = np.asarray(weights, dtype=float).ravel()
        self.taps = w.size
        self.bias = bool(bias)
        n = self.taps + (1 if bias else 0)
        self._x = np.zeros(n)
        self._x_taps = self._x[: self.taps]  # a view: the regressor proper
        # the shift of push(), as views made once (the arrays are never reassigned)
        self._x_shift = (self._x_taps[1:], self._x_taps[:-1])
        if bias:
            self._x[-1] = bias_value
        init = np.concatenate((w, [bias_weight])) if bias else w
        self.nlms = NLMS(init, mu, tau)
        #: the FIR taps: a live view of the NLMS weights (updated in place, never reassigned)
        self.taps_view = self.nlms.w[: self.taps]
        self.last_prediction = 0.0
        self.last_error = 0.0

    @property
    def weights(self) -> np.ndarray:
        """The FIR taps (a view, without the bias weight)."""
        return self.taps_view

    @property
    def bias_weight(self) -> float:
        return float(self.nlms.w[-1]) if self.bias else 0.0

    def dc_gain(self) -> float:
        return float(self.weights.sum())

    def update(self, y: float, adapt: bool = True) -> float:
        """Predict y(n) from the stored inputs, adapt on the error; returns ŷ(n)."""
        nlms = self.nlms
        yh, e = _ghat_update(nlms.w, self._x, y, nlms.mu, nlms.tau, adapt)
        self.last_prediction = yh
        self.last_error = e
        return yh

    def push(self, v: float) -> None:
        later, earlier = self._x_shift
        later[...] = earlier  # x[1:] = x[:-1]
        self._x_taps[0] = v

    def reset_inputs(self, v: float = 0.0) -> None:
        self._x_taps.fill(v)

    def shift_inputs(self, delta: float) -> None:
        self._x_taps += delta


class FxNLMSController:
    """The adaptive FIR controller C, filtered-reference NLMS with preview (spec §3).

    u_ff(n) = w_cᵀ d⃗(n) (+ bias), d⃗(n) = [d(n+Δ), …, d(n+Δ−K+1)]: the caller passes the
    *previewed* desired value d(n + Δ) to :meth:`output`. The filtered reference
    f(n) = ŵ_gᵀ d⃗(n − 1) (Ĝ's one-tick convention, see the module docstring) is formed in
    :meth:`adapt` with the Ĝ weights of the current tick, and w_c follows
    w_c ← w_c + 2 μ_c e(n) f⃗(n) / (‖f⃗(n)‖² + τ_c), e(n) = target(n) − y(n).

    Per tick: :meth:`adapt` (with this tick's error and Ĝ taps), *then* :meth:`output`.
    """

    def __init__(
        self,
        weights,
        mu: float = 0.01,
        tau: float = 1.0,
        *,
        bias: bool = False,
        bias_value: float = 1.0,
        bias_weight: float = 0.0,
    ):
        w = np.asarray(weights, dtype=float).ravel()
        self.taps = w.size
        self.bias = bool(bias)
        self.bias_value = float(bias_value)
        n = self.taps + (1 if bias else 0)
        self._d = np.zeros(n)  # regressor of the output (d⃗ [, bias])
        self._d_taps = self._d[: self.taps]
        self._f = np.zeros(n)  # filtered regressor (f⃗ [, bias through Ĝ])
        self._f_taps = self._f[: self.taps]
        if bias:
            self._d[-1] = bias_value
        init = np.concatenate((w, [bias_weight])) if bias else w
        self.nlms = NLMS(init, mu, tau)
        #: the FIR taps: a live view of the NLMS weights (updated in place, never reassigned)
        self.taps_view = self.nlms.w[: self.taps]
        self.last_filtered = 0.0

    @property
    def weights(self) -> np.ndarray:
        return self.taps_view

    @property
    def bias_weight(self) -> float:
        return float(self.nlms.w[-1]) if self.bias else 0.0

    def adapt(self, e: float, g_weights: np.ndarray, adapt: bool = True) -> None:
        """Form f(n) with Ĝ's current taps and update w_c on the tracking error e(n).

        ``g_weights`` must have as many taps as C (K for both, as in the paper).
        """
        nlms = self.nlms
        self.last_filtered = _fx_adapt(
            g_weights,
            self._d,
            self._f,
            nlms.w,
            self.taps,
            self.bias,
            self.bias_value,
            nlms.mu,
            nlms.tau,
            e,
            adapt,
        )

    def output(self, d_preview: float) -> float:
        """Push d(n + Δ) and return u_ff(n) = w_cᵀ d⃗(n) (+ bias)."""
        return _fx_output(self._d, self.nlms.w, self.taps, d_preview)

    def reset_inputs(self, d: float = 0.0) -> None:
        self._d_taps.fill(d)
        self._f_taps.fill(0.0)

    def shift_inputs(self, delta: float) -> None:
        self._d_taps += delta


def hybrid_step(
    g: GHatIdentifier, c: FxNLMSController, y: float, adapt_g: bool, e: float, adapt_c: bool, d_preview: float
) -> float:
    """A hybrid tick's adaptive filters in one kernel call, the same as (and equal, bit for bit, to)::

    g.update(y, adapt_g); c.adapt(e, g.taps_view, adapt_c); return c.output(d_preview)
    """
    gn, cn = g.nlms, c.nlms
    yh, eg, f, u = _hybrid(
        g._x,
        gn.w,
        g.taps,
        y,
        gn.mu,
        gn.tau,
        adapt_g,
        c._d,
        c._f,
        cn.w,
        c.taps,
        c.bias,
        c.bias_value,
        cn.mu,
        cn.tau,
        e,
        adapt_c,
        d_preview,
    )
    g.last_prediction = yh
    g.last_error = eg
    c.last_filtered = f
    return u


# ------------------------------------------------------------------------------------------------
# Offline tools (not per tick)
# ------------------------------------------------------------------------------------------------


class FirFit:
    """Result of :func:`fit_fir`: taps, offsets and fit errors."""

    def __init__(self, weights, delay, u_mean, y_mean, bias, rrms_pct, rms, n):
        self.weights = np.asarray(weights, dtype=float)
        self.delay = int(delay)
        self.u_mean = float(u_mean)
        self.y_mean = float(y_mean)
        self.bias = float(bias)
        self.rrms_pct = float(rrms_pct)
        self.rms = float(rms)
        self.n_samples = int(n)

    def dc_gain(self) -> float:
        return float(self.weights.sum())

    def predict(self, u) -> np.ndarray:
        """y ≈ y_mean + bias + Σ_k w_k (u(n − delay − k) − u_mean); the first samples see u(0)."""
        u = np.asarray(u, dtype=float) - self.u_mean
        k = self.weights.size
        pad = np.concatenate((np.full(self.delay + k - 1, u[0]), u))
        y = np.convolve(pad, self.weights, mode="valid")[: u.size]
        return self.y_mean + self.bias + y


def fit_fir(
    u,
    y,
    taps: int = 20,
    *,
    delay: int = 1,
    ridge: float = 0.0,
    ridge_growth: float = 1.0,
    skip: int | None = None,
) -> FirFit:
    """Least-squares K-tap FIR from input ``u`` to output ``y`` (tick convention: tap k ↔ u(n−delay−k)).

    Means are removed first (the operating point) and a constant is fitted beside the taps.
    ``ridge``: Tikhonov weight relative to the regressor's energy (0 = plain least squares);
    ``ridge_growth``: the penalty of tap k is scaled by ``ridge_growth**k`` (> 1: a decaying impulse
    response is preferred, the usual prior when a band-limited input leaves late taps undetermined).
    ``skip``: samples to leave out at the start (default taps + delay, the start-up transient).
    """
    u = np.asarray(u, dtype=float).ravel()
    y = np.asarray(y, dtype=float).ravel()
    if u.size != y.size:
        raise ValueError(f"input has {u.size} samples, output {y.size}")
    if taps < 1 or delay < 0:
        raise ValueError(f"need taps >= 1 and delay >= 0, got {taps}, {delay}")
    skip = taps + delay if skip is None else int(skip)
    if u.size - skip < 4 * taps:
        raise ValueError(f"too few samples ({u.size}) for a {taps}-tap fit")
    if not (np.all(np.isfinite(u)) and np.all(np.isfinite(y))):
        raise ValueError("input and output must be finite")
    u_mean, y_mean = float(u.mean()), float(y.mean())
    uc = u - u_mean
    pad = np.concatenate((np.full(delay + taps - 1, uc[0]), uc))
    n = u.size
    a_mat = np.empty((n, taps + 1))
    for k in range(taps):
        start = taps - 1 - k
        a_mat[:, k] = pad[start : start + n]
    a_mat[:, taps] = 1.0
    a_fit = a_mat[skip:]
    y_fit = (y - y_mean)[skip:]
    if ridge > 0:
        lam = ridge * float(np.mean(np.sum(a_fit[:, :taps] ** 2, axis=1)))
        reg = np.zeros((taps, taps + 1))
        reg[:, :taps] = np.sqrt(lam) * np.diag(float(ridge_growth) ** np.arange(taps))
        a_fit = np.vstack((a_fit, reg))
        y_fit = np.concatenate((y_fit, np.zeros(taps)))
    sol, *_ = np.linalg.lstsq(a_fit, y_fit, rcond=None)
    y_hat = a_mat @ sol + y_mean
    e = (y - y_hat)[skip:]
    rms = float(np.sqrt(np.mean(e * e)))
    yy = y[skip:]
    return FirFit(
        sol[:taps], delay, u_mean, y_mean, sol[taps], 100 * rms / np.sqrt(np.mean(yy * yy)), rms, n - skip
    )


def fir_response(weights, freqs_hz, period_s: float, delay: int = 1) -> np.ndarray:
    """Complex frequency response of z^-delay Σ_k w_k z^-k at ``freqs_hz``."""
    w = np.asarray(weights, dtype=float)
    k = np.arange(w.size) + delay
    zk = np.exp(-2j * np.pi * np.outer(np.asarray(freqs_hz, dtype=float), k) * period_s)
    return zk @ w


def fir_group_delay_ticks(weights, delay: int = 1) -> float:
    """Low-frequency group delay Σ (k + delay) w_k / Σ w_k, in ticks."""
    w = np.asarray(weights, dtype=float)
    s = w.sum()
    if abs(s) < 1e-12:
        raise ValueError("FIR has zero DC gain: no group delay")
    return float(np.dot(np.arange(w.size) + delay, w) / s)


def unit_impulse_inverse(taps: int, dc_gain: float, at: int = 0) -> np.ndarray:
    """C initial weights: a unit impulse at tap ``at`` over Ĝ's DC gain (spec §3)."""
    if not (0 <= at < taps):
        raise ValueError(f"impulse tap {at} outside 0..{taps - 1}")
    if abs(dc_gain) < 1e-9:
        raise ValueError("DC gain is zero: cannot invert")
    w = np.zeros(taps)
    w[at] = 1.0 / dc_gain
    return w


def delayed_inverse_fir(
    g_weights,
    taps: int,
    total_delay_ticks: float,
    *,
    period_s: float = 1e-3,
    band_hz: float = 100.0,
    g_delay: int = 1,
    ridge: float = 1e-3,
    n_freq: int = 400,
) -> np.ndarray:
    """Least-squares delayed inverse: C with Ĝ(ω) C(ω) ≈ e^{−jω D T} over 0..band_hz.

    With preview Δ the controller is fed d(n + Δ); if y is to equal d delayed by D_s (the sensing
    chain's delay), then ``total_delay_ticks`` = Δ + D_s (fractional allowed). This is a better start
    for the FxNLMS C than a unit impulse: C starts near Widrow's delayed inverse.
    ``ridge`` penalises ‖c‖² relative to the fit's scale, keeping the inverse tame where |Ĝ| is small.
    """
    f = np.linspace(0.0, band_hz, n_freq)
    g = fir_response(g_weights, f, period_s, g_delay)
    k = np.arange(taps)
    basis = np.exp(-2j * np.pi * np.outer(f, k) * period_s)  # C(ω) = basis @ c
    a_c = g[:, None] * basis
    target = np.exp(-2j * np.pi * f * total_delay_ticks * period_s)
    a_mat = np.vstack((a_c.real, a_c.imag))
    b = np.concatenate((target.real, target.imag))
    lam = ridge * float(np.mean(np.abs(g) ** 2)) * n_freq
    a_mat = np.vstack((a_mat, np.sqrt(lam) * np.eye(taps)))
    b = np.concatenate((b, np.zeros(taps)))
    sol, *_ = np.linalg.lstsq(a_mat, b, rcond=None)
    return sol


def fractional_delay(
    reference, delayed, *, max_ticks: float = 10.0, step: float = 0.05
) -> tuple[float, float]:
    """The delay D (ticks, fractional) and gain b minimising ‖delayed(n) − a − b·reference(n − D)‖.

    ``reference(n − D)`` is linearly interpolated (fine for signals well below the Nyquist rate).
    A grid over [0, max_ticks] then a parabola through the best three points. Returns (D, b).
    """
    r = np.asarray(reference, dtype=float)
    d = np.asarray(delayed, dtype=float)
    if r.size != d.size or r.size < 10:
        raise ValueError("need two records of equal length (>= 10 samples)")
    n = np.arange(r.size, dtype=float)
    lo = int(math.ceil(max_ticks)) + 1

    def cost(dl):
        shifted = np.interp(n - dl, n, r)[lo:]
        a_mat = np.column_stack((np.ones(shifted.size), shifted))
        sol, res, *_ = np.linalg.lstsq(a_mat, d[lo:], rcond=None)
        e = d[lo:] - a_mat @ sol
        return float(np.dot(e, e)), float(sol[1])

    grid = np.arange(0.0, max_ticks + step / 2, step)
    costs = np.array([cost(g)[0] for g in grid])
    i = int(np.argmin(costs))
    best = grid[i]
    if 0 < i < grid.size - 1:
        c0, c1, c2 = costs[i - 1], costs[i], costs[i + 1]
        den = c0 - 2 * c1 + c2
        if den > 0:
            best = grid[i] + 0.5 * step * (c0 - c2) / den
    return float(best), cost(best)[1]
