"""NLMS identification of Ĝ, the FxNLMS controller C, offline FIR fits."""

import numpy as np
import pytest

from ssgmt_rt.control import nlms as nlms_mod
from ssgmt_rt.control.nlms import (
    NLMS,
    DelayLine,
    FxNLMSController,
    GHatIdentifier,
    delayed_inverse_fir,
    fir_group_delay_ticks,
    fir_response,
    fit_fir,
    hybrid_step,
    unit_impulse_inverse,
)

K = 20


def _plant(g, v):
    """y(n) = Σ_k g_k v(n − 1 − k) (the one-tick convention), v(n<0) = 0."""
    y = np.zeros(v.size)
    hist = np.zeros(g.size)
    for n in range(v.size):
        y[n] = hist @ g
        hist[1:] = hist[:-1]
        hist[0] = v[n]
    return y


def _known_fir():
    g = np.zeros(K)
    g[:5] = [0.45, 0.3, 0.15, 0.07, 0.03]  # DC gain 1, minimum phase
    return g


def test_nlms_update_rule_by_hand():
    f = NLMS([0.0, 0.0], mu=0.25, tau=1.0)
    x = np.array([1.0, 2.0])
    f.update(x, e=3.0)
    # w = 2 μ e x / (‖x‖² + τ) = 2·0.25·3·[1, 2] / 6
    assert np.allclose(f.w, [0.25, 0.5])
    with pytest.raises(ValueError, match="mu"):
        NLMS([0.0], mu=1.0, tau=1.0)
    with pytest.raises(ValueError, match="tau"):
        NLMS([0.0], mu=0.1, tau=0.0)


def test_delay_line_newest_first():
    d = DelayLine(3)
    for v in (1.0, 2.0, 3.0, 4.0):
        d.push(v)
    assert d.buf.tolist() == [4.0, 3.0, 2.0]


def test_nlms_converges_on_known_fir():
    g = _known_fir()
    rng = np.random.default_rng(1)
    v = rng.standard_normal(4000)
    y = _plant(g, v) + 1e-3 * rng.standard_normal(v.size)
    ident = GHatIdentifier(np.zeros(K), mu=0.1, tau=1e-3)
    err = []
    for n in range(v.size):
        ident.update(y[n])
        ident.push(v[n])
        err.append(ident.last_error)
    assert np.max(np.abs(ident.weights - g)) < 5e-3
    err = np.abs(err)
    assert err[-500:].mean() < 0.02 * err[:50].mean()


def test_nlms_bias_tap_learns_offset():
    g = _known_fir()
    rng = np.random.default_rng(2)
    v = rng.standard_normal(6000)
    y = _plant(g, v) + 2.5  # an operating-point offset the taps cannot explain
    with_bias = GHatIdentifier(np.zeros(K), mu=0.1, tau=1e-3, bias=True, bias_value=1.0)
    without = GHatIdentifier(np.zeros(K), mu=0.1, tau=1e-3)
    for n in range(v.size):
        for ident in (with_bias, without):
            ident.update(y[n])
            ident.push(v[n])
    assert abs(with_bias.bias_weight - 2.5) < 0.05
    assert np.max(np.abs(with_bias.weights - g)) < 0.02
    assert abs(with_bias.last_error) < 0.1 < abs(without.last_error) + 0.1


def test_offline_fir_fit_recovers_taps_and_offset():
    g = _known_fir()
    rng = np.random.default_rng(3)
    v = 40 + 5 * rng.standard_normal(3000)
    y = _plant(g, v - 40) + 40 + 0.01 * rng.standard_normal(v.size)
    fit = fit_fir(v, y, K)
    assert np.max(np.abs(fit.weights - g)) < 2e-3
    assert abs(fit.dc_gain() - 1.0) < 5e-3
    pred = fit.predict(v)
    assert np.sqrt(np.mean((pred - y)[50:] ** 2)) < 0.02
    assert fir_group_delay_ticks(g) == pytest.approx(1 + 0.3 + 0.3 + 0.21 + 0.12)


def test_fir_response_of_a_delay():
    w = np.zeros(4)
    w[1] = 1.0  # total delay 2 ticks with the 1-tick convention
    h = fir_response(w, [0.0, 100.0], 1e-3)
    assert h[0] == pytest.approx(1.0)
    assert np.angle(h[1]) == pytest.approx(-2 * np.pi * 100 * 2e-3)


def _track(ctrl, g, g_hat, d, preview, n_ticks, period=1e-3, target_delay=0.0):
    hist = np.zeros(g.size)
    errs = np.empty(n_ticks)
    for n in range(n_ticks):
        t = n * period
        y = hist @ g
        e = d(t - target_delay * period) - y
        ctrl.adapt(e, g_hat)
        u = ctrl.output(d(t + preview * period))
        hist[1:] = hist[:-1]
        hist[0] = u
        errs[n] = e
    return errs


def test_fxnlms_inverts_known_minimum_phase_system():
    g = _known_fir()
    d = lambda t: np.sin(2 * np.pi * 3 * t) + 0.4 * np.sin(2 * np.pi * 11 * t)  # noqa: E731
    preview = 3
    # start from a unit impulse with a 30 % gain error (as from a poor DC-gain estimate)
    w0 = 0.7 * unit_impulse_inverse(K, g.sum())
    ctrl = FxNLMSController(w0, mu=0.05, tau=1e-3)
    errs = _track(ctrl, g, g, d, preview, 30000)
    rms = lambda e: float(np.sqrt(np.mean(e**2)))  # noqa: E731
    untrained = _track(FxNLMSController(w0, mu=0.0, tau=1e-3), g, g, d, preview, 3000)
    assert rms(errs[-3000:]) < 0.01 * rms(untrained[-1000:])
    # C has learned G's inverse delayed by Δ: the cascade is ≈ z^-Δ over the excited band
    f = np.array([3.0, 11.0])
    cg = fir_response(ctrl.weights, f, 1e-3, delay=0) * fir_response(g, f, 1e-3)
    assert np.allclose(cg, np.exp(-2j * np.pi * f * preview * 1e-3), atol=0.02)
    # without adaptation the unit impulse leaves the error of G's lag
    frozen = FxNLMSController(unit_impulse_inverse(K, g.sum()), mu=0.0, tau=1e-3)
    assert rms(_track(frozen, g, g, d, preview, 3000)[-1000:]) > 4 * rms(errs[-3000:])


def test_fxnlms_bias_tap_removes_offset_error():
    g = _known_fir()
    d = lambda t: 0.5 + np.sin(2 * np.pi * 3 * t)  # noqa: E731
    # the plant is preceded by a static gain error and a constant shift C must absorb
    g_true = 0.9 * g

    def run(bias):
        ctrl = FxNLMSController(unit_impulse_inverse(K, 1.0), mu=0.05, tau=1e-3, bias=bias, bias_value=1.0)
        hist = np.zeros(K)
        errs = []
        for n in range(20000):
            t = n * 1e-3
            y = hist @ g_true - 0.3
            e = d(t) - y
            ctrl.adapt(e, g)
            u = ctrl.output(d(t + 3e-3))
            hist[1:] = hist[:-1]
            hist[0] = u
            errs.append(e)
        return np.array(errs)

    with_bias = run(True)
    without = run(False)
    assert abs(with_bias[-2000:].mean()) < 0.01
    assert abs(without[-2000:].mean()) > 0.05


def test_delayed_inverse_initialisation_is_close_to_converged():
    g = _known_fir()
    d = lambda t: np.sin(2 * np.pi * 3 * t) + 0.4 * np.sin(2 * np.pi * 11 * t)  # noqa: E731
    w0 = delayed_inverse_fir(g, K, 3.0, ridge=1e-6)
    frozen = FxNLMSController(w0, mu=0.0, tau=1e-3)
    errs = _track(frozen, g, g, d, 3, 3000)
    impulse = FxNLMSController(unit_impulse_inverse(K, g.sum()), mu=0.0, tau=1e-3)
    errs_imp = _track(impulse, g, g, d, 3, 3000)
    assert np.sqrt(np.mean(errs[-1000:] ** 2)) < 0.1 * np.sqrt(np.mean(errs_imp[-1000:] ** 2))


def test_fit_fir_rejects_bad_input():
    with pytest.raises(ValueError, match="samples"):
        fit_fir(np.zeros(30), np.zeros(30), 20)
    with pytest.raises(ValueError, match="finite"):
        fit_fir(np.r_[np.zeros(200), np.nan], np.zeros(201), 5)
    with pytest.raises(ValueError, match="DC gain"):
        unit_impulse_inverse(5, 0.0)


# ------------------------------------------------------------------ the compiled per-tick kernels


class _NumpyFilters:
    """Ĝ and C of one tick in plain numpy (the code before it was compiled): the reference."""

    def __init__(self, g_w, c_w, mu_g, tau_g, mu_c, tau_c, bias, bias_value):
        k = g_w.size
        self.k, self.bias, self.bias_value = k, bias, bias_value
        self.mu_g, self.tau_g, self.mu_c, self.tau_c = mu_g, tau_g, mu_c, tau_c
        n = k + (1 if bias else 0)
        self.gw = np.concatenate((g_w, [0.0])) if bias else g_w.copy()
        self.cw = np.concatenate((c_w, [0.0])) if bias else c_w.copy()
        self.gx, self.cd, self.cf = np.zeros(n), np.zeros(n), np.zeros(n)
        if bias:
            self.gx[-1] = self.cd[-1] = bias_value

    @staticmethod
    def _nlms(w, x, mu, tau, e):
        if mu:
            w += 2.0 * mu * e / (x.dot(x) + tau) * x

    def tick(self, y, adapt_g, e, adapt_c, d_preview, v):
        k = self.k
        yh = float(self.gw.dot(self.gx))
        if adapt_g:
            self._nlms(self.gw, self.gx, self.mu_g, self.tau_g, y - yh)
        f = float(self.gw[:k].dot(self.cd[:k]))
        self.cf[1:k] = self.cf[: k - 1].copy()
        self.cf[0] = f
        if self.bias:
            self.cf[-1] = self.bias_value * self.gw[:k].sum()
        if adapt_c:
            self._nlms(self.cw, self.cf, self.mu_c, self.tau_c, e)
        self.cd[1:k] = self.cd[: k - 1].copy()
        self.cd[0] = d_preview
        u = float(self.cw.dot(self.cd))
        self.gx[1:k] = self.gx[: k - 1].copy()
        self.gx[0] = v
        return yh, f, u


def _filter_inputs(n, seed):
    rng = np.random.default_rng(seed)
    return (
        rng.normal(0, 5, n),
        rng.random(n) < 0.8,
        rng.normal(0, 1, n),
        rng.random(n) < 0.8,
        rng.normal(0, 10, n),
        rng.normal(0, 10, n),
    )


@pytest.mark.parametrize("bias", [False, True])
def test_compiled_filters_equal_plain_numpy(bias):
    """Ĝ's update and push, C's adapt and output (and the bias taps) against the numpy reference, with
    adaptation switched on and off at random: the same to rounding (the dots' summation order
    differs from BLAS's)."""
    rng = np.random.default_rng(11)
    g0, c0 = _known_fir() + 0.01 * rng.standard_normal(K), 0.1 * rng.standard_normal(K)
    ref = _NumpyFilters(g0, c0, 0.05, 1.0, 0.02, 0.5, bias, 10.0)
    g = GHatIdentifier(g0, 0.05, 1.0, bias=bias, bias_value=10.0)
    c = FxNLMSController(c0, 0.02, 0.5, bias=bias, bias_value=10.0)
    for y, ag, e, ac, dp, v in zip(*_filter_inputs(3000, 12)):
        yh_ref, f_ref, u_ref = ref.tick(y, ag, e, ac, dp, v)
        yh = g.update(y, ag)
        c.adapt(e, g.taps_view, ac)
        u = c.output(dp)
        g.push(v)
        assert yh == pytest.approx(yh_ref, rel=1e-12, abs=1e-12)
        assert g.last_error == pytest.approx(y - yh_ref, rel=1e-12, abs=1e-12)
        assert c.last_filtered == pytest.approx(f_ref, rel=1e-12, abs=1e-12)
        assert u == pytest.approx(u_ref, rel=1e-12, abs=1e-12)
    assert np.allclose(g.nlms.w, ref.gw, rtol=1e-12, atol=1e-13)
    assert np.allclose(c.nlms.w, ref.cw, rtol=1e-12, atol=1e-13)
    assert np.array_equal(c._d, ref.cd) and np.allclose(c._f, ref.cf, rtol=1e-12, atol=1e-13)
    assert not np.allclose(g.nlms.w[:K], g0, rtol=0, atol=1e-3)  # (they did adapt)
    assert not np.allclose(c.weights, c0, rtol=0, atol=1e-3)


@pytest.mark.parametrize("bias", [False, True])
def test_hybrid_step_equals_the_separate_methods_bit_for_bit(bias):
    rng = np.random.default_rng(13)
    g0, c0 = _known_fir(), 0.1 * rng.standard_normal(K)
    pairs = [
        (
            GHatIdentifier(g0, 0.05, 1.0, bias=bias, bias_value=10.0),
            FxNLMSController(c0, 0.02, 0.5, bias=bias, bias_value=10.0),
        )
        for _ in range(2)
    ]
    (g1, c1), (g2, c2) = pairs
    for y, ag, e, ac, dp, v in zip(*_filter_inputs(2000, 14)):
        g1.update(y, ag)
        c1.adapt(e, g1.taps_view, ac)
        u1 = c1.output(dp)
        u2 = hybrid_step(g2, c2, y, ag, e, ac, dp)
        assert u1 == u2
        assert (g1.last_prediction, g1.last_error, c1.last_filtered) == (
            g2.last_prediction,
            g2.last_error,
            c2.last_filtered,
        )
        g1.push(v)
        g2.push(v)
    for a, b in (
        (g1.nlms.w, g2.nlms.w),
        (c1.nlms.w, c2.nlms.w),
        (c1._d, c2._d),
        (c1._f, c2._f),
        (g1._x, g2._x),
    ):
        assert np.array_equal(a, b)


def test_compiled_filters_check_lengths_and_mu_zero():
    f = NLMS(np.ones(3), mu=0.0, tau=1.0)
    f.update(np.ones(3), 5.0)
    assert f.w.tolist() == [1.0, 1.0, 1.0]  # μ = 0: no change
    with pytest.raises(ValueError, match="length"):
        f.update(np.ones(4), 1.0)
    with pytest.raises(ValueError, match="length"):
        f.predict(np.ones(2))
    c = FxNLMSController(np.zeros(K), 0.01, 1.0)
    with pytest.raises(ValueError, match="taps"):
        c.adapt(0.1, np.zeros(K - 1))
    d, f, w = np.zeros(K + 1), np.zeros(K + 1), np.zeros(K + 1)
    with pytest.raises(ValueError, match="length"):  # the kernels index without bound checks
        nlms_mod._fx_adapt(np.zeros(K), d, f, w, K, False, 1.0, 0.1, 1.0, 0.0, True)
    with pytest.raises(ValueError, match="length"):
        nlms_mod._fx_adapt(np.zeros(K), d, f[:K], w, K, True, 1.0, 0.1, 1.0, 0.0, True)
    with pytest.raises(ValueError, match="length"):
        nlms_mod._fx_output(d, w, K + 2, 0.0)
    # a strided (non-contiguous) regressor is fine, and so are integers
    f = NLMS(np.zeros(3), mu=0.25, tau=1.0)
    f.update(np.array([1.0, 9.0, 2.0, 9.0, 0.0])[::2], 3.0)
    assert np.allclose(f.w, 2 * 0.25 * 3.0 * np.array([1.0, 2.0, 0.0]) / 6.0)
    assert f.predict([1, 0, 0]) == f.w[0]
    f.update(np.array([1, 2, 0]), 3)
    assert np.allclose(f.w, 2 * 2 * 0.25 * 3.0 * np.array([1.0, 2.0, 0.0]) / 6.0)
