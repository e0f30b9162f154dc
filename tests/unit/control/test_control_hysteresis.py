"""Play operators and the polynomial-input PI model: known sequences, identification, monotonicity."""

import math

import numpy as np
import pytest

from ssgmt_rt.control.hysteresis import (
    PIModel,
    bernstein_to_monomial,
    fit_pi,
    pack_levels,
    pi_step_levels,
    play,
    play_step,
    rrms_pct,
    thresholds,
)


def test_play_operator_known_sequence():
    # threshold 1, state starts at 0: z(0) = max(0.5 - 1, min(0.5, 0)) = 0
    x = [0.5, 2.0, 3.0, 2.5, 1.0, 1.5, 4.0, 0.0]
    z, zf = play(x, [1.0])
    # hand-computed: z = clip(z_prev, x - 1, x)
    expected = [0.0, 1.0, 2.0, 2.0, 1.0, 1.0, 3.0, 0.0]
    assert z[:, 0].tolist() == expected
    assert zf.tolist() == [0.0]


def test_play_zero_threshold_is_identity_and_negative_start():
    x = np.array([-1.0, 2.0, -3.0, 0.5])
    z, _ = play(x, [0.0, 0.5])
    assert np.array_equal(z[:, 0], x)
    # z(0) = max(-1 - 0.5, min(-1, 0)) = -1 (the spec's initial condition)
    assert z[0, 1] == -1.0
    assert z[1, 1] == 1.5  # rising: x - r
    assert z[2, 1] == -3.0  # falling below the state: follows x


def test_play_blockwise_equals_whole_signal():
    rng = np.random.default_rng(0)
    x = np.cumsum(rng.standard_normal(300))
    r = thresholds(6) * 5
    z_all, zf_all = play(x, r)
    z1, zf1 = play(x[:137], r)
    z2, zf2 = play(x[137:], r, zf1)
    assert np.array_equal(np.vstack((z1, z2)), z_all)
    assert np.array_equal(zf2, zf_all)
    z = [0.0] * r.size
    rows = []
    for v in x:
        play_step(v, r, z)
        rows.append(list(z))
    assert np.array_equal(np.array(rows), z_all)


def test_play_rejects_negative_threshold():
    with pytest.raises(ValueError, match="thresholds"):
        play([1.0, 2.0], [-0.1])


def test_bernstein_conversion_matches_definition():
    beta = [0.0, 0.2, 0.7, 1.0]
    w = bernstein_to_monomial(beta)
    x = np.linspace(0, 1, 11)
    b = sum(bk * math.comb(3, k) * x**k * (1 - x) ** (3 - k) for k, bk in enumerate(beta))
    assert np.allclose(np.polynomial.polynomial.polyval(x, w), b)


def _known_model():
    beta = [0.0, 0.15, 0.45, 0.8, 1.0]
    return PIModel(
        in_lo=0.4,
        in_span=1.6,
        out_lo=10.0,
        out_span=80.0,
        w_p=tuple(bernstein_to_monomial(beta)),
        r=tuple(thresholds(10)),
        w_h=(0.5, 0.2, 0.1, 0.08, 0.05, 0.04, 0.03, 0.02, 0.01, 0.01, 0.01),
    )


def _excitation(t):
    # 0.1 Hz sine between 0.4 and 2 A with a slow amplitude modulation: major and minor loops
    return 1.2 + 0.8 * np.sin(2 * np.pi * 0.1 * t) * (0.6 + 0.4 * np.cos(2 * np.pi * 0.037 * t))


def test_step_equals_evaluate():
    model = _known_model()
    u = _excitation(np.arange(0, 30, 0.01))
    y, zf = model.evaluate(u)
    z = model.initial_state()
    ys = np.array([model.step(v, z) for v in u])
    assert np.allclose(ys, y, rtol=0, atol=1e-12)
    assert np.allclose(z, zf, atol=1e-15)


def _plain_float_step(model, x, z):
    """The per-tick step as it was before it was compiled (plain Python floats): the reference."""
    lo, inv, w_rev, p0, p1, s0, s1, r, w_out, c_out = model._fast
    xn = (x - lo) * inv
    if xn < 0.0:
        p = p0 + s0 * xn
    elif xn > 1.0:
        p = p1 + s1 * (xn - 1.0)
    else:
        p = 0.0
        for w in w_rev:
            p = p * xn + w
    acc = c_out
    for i, (zi, ri, wi) in enumerate(zip(z, r, w_out)):
        if p < zi:
            zi = p
        q = p - ri
        if q > zi:
            zi = q
        z[i] = zi
        acc += wi * zi
    return acc


def test_compiled_step_equals_plain_float_step_and_evaluate_beyond_the_range():
    """The compiled step, bit for bit the plain-float arithmetic, also outside the fitted input range
    (the polynomial's linear extrapolation on both sides) and through a NaN input."""
    model = _known_model()  # input range 0.4 .. 2.0
    rng = np.random.default_rng(5)
    u = np.concatenate(
        (_excitation(np.arange(0, 10, 0.01)), rng.uniform(-1.0, 3.5, 3000), [1.0, math.nan, 1.5, 0.0, 2.5])
    )
    assert (u < 0.4).sum() > 100 and (u > 2.0).sum() > 100
    z = model.initial_state()
    assert isinstance(z, np.ndarray) and z.dtype == np.float64 and z.shape == (model.n_operators,)
    z_ref = [0.0] * model.n_operators
    ys = []
    for v in u:
        y = model.step(v, z)
        y_ref = _plain_float_step(model, float(v), z_ref)
        assert y == y_ref or (math.isnan(y) and math.isnan(y_ref))
        assert z.tolist() == z_ref
        ys.append(y)
    ok = np.arange(u.size) < u.size - 5  # the whole-signal reference without the NaN
    y_all, zf = model.evaluate(u[ok])
    assert np.allclose(np.array(ys)[ok], y_all, rtol=0, atol=1e-12)


def test_step_levels_equals_each_model_stepped_with_its_covariate_and_blend():
    """Several models of different sizes (padded rows) in one call: each level's output is its own
    step plus its covariate term, the return value the blend of two of them."""
    rng = np.random.default_rng(6)
    models = [
        _known_model(),
        PIModel(
            in_lo=5.0,
            in_span=80.0,
            out_lo=-0.2,
            out_span=2.5,
            w_p=(0.0, 0.7, 0.3),
            r=tuple(thresholds(4)),
            w_h=(0.6, 0.2, 0.1, 0.05, 0.05),
            c=0.01,
        ),
        PIModel(
            in_lo=0.0, in_span=1.0, out_lo=1.0, out_span=-3.0, w_p=(0.1, 0.9), r=(0.0, 0.5), w_h=(0.8, 0.2)
        ),
    ]
    z, packed = pack_levels(models)
    assert z.shape == (3, 11) and packed.shape[0] == 3
    cov = np.array([[0.0, 0.0], [-0.02, 25.0], [0.5, 30.0]])
    out = np.zeros(3)
    refs = [m.initial_state() for m in models]
    for n, x in enumerate(np.concatenate((rng.uniform(-1.0, 3.0, 500), rng.uniform(0.0, 100.0, 500)))):
        q = 20.0 + 0.01 * n
        bi, bj, alpha = n % 3, (n + 1) % 3, rng.uniform(-0.5, 1.5)
        blend = pi_step_levels(x, q, z, packed, cov, out, bi, bj, alpha)
        expect = [m.step(x, zr) + cov[k, 0] * (q - cov[k, 1]) for k, (m, zr) in enumerate(zip(models, refs))]
        assert out.tolist() == expect
        assert blend == expect[bi] + alpha * (expect[bj] - expect[bi])
        for k, m in enumerate(models):
            assert z[k, : m.n_operators].tolist() == refs[k].tolist()


def test_pi_kernels_check_their_arrays():
    """A state or a table too small for the model is refused (the kernels index without bound checks)."""
    model = _known_model()
    with pytest.raises(ValueError, match="too short"):
        model.step(1.0, np.zeros(model.n_operators - 1))
    z, packed = pack_levels([model, model])
    out, cov = np.zeros(2), np.zeros((2, 2))
    pi_step_levels(1.0, 0.0, z, packed, cov, out, 0, 1, 0.5)
    for bad in (
        (z[:1], packed, cov, out, 0, 1),
        (z, packed, cov, out, 0, 2),
        (z, packed, cov, out, -1, 0),
        (z, packed, cov[:, :1].copy(), out, 0, 1),
        (z, packed, cov, out[:1], 0, 0),
    ):
        with pytest.raises(ValueError, match="levels"):
            pi_step_levels(1.0, 0.0, *bad[:4], bad[4], bad[5], 0.5)


def test_fit_recovers_known_model():
    true = _known_model()
    t = np.arange(0, 40, 0.01)
    u = _excitation(t)
    fit = fit_pi(u, true(u))
    assert fit.rrms_pct < 0.1
    assert fit.model.is_monotone()
    # validated on a different input (not the fitted one): a chirp-like sweep of the range
    tv = np.arange(0, 30, 0.01)
    uv = 1.2 + 0.75 * np.sin(2 * np.pi * (0.05 * tv + 0.004 * tv**2))
    assert rrms_pct(true(uv), fit.model(uv)) < 0.2
    # the polynomial shape is recovered (normalised input is the same: same input range)
    assert np.allclose(fit.model.w_p, true.w_p, atol=0.1)


def test_inverse_identified_from_data_compensates():
    true = _known_model()
    t = np.arange(0, 40, 0.01)
    u = _excitation(t)
    y = true(u)
    inv = fit_pi(y, u).model  # displacement in, current out
    assert inv.is_monotone()
    # drive the true hysteresis through the inverse: the output follows the demand. Both start
    # with a sweep of the whole range (PI operators remember their start state until wiped out).
    tv = np.arange(0, 30, 0.01)
    warm = 50 + 40 * np.sin(2 * np.pi * 0.2 * tv[:1000])
    d = np.concatenate(
        (warm, 50 + 30 * np.sin(2 * np.pi * 0.2 * tv) * (0.7 + 0.3 * np.sin(2 * np.pi * 0.05 * tv)))
    )
    y_comp = true(inv(d))
    steady = np.arange(d.size) >= 1000
    assert rrms_pct(d[steady], y_comp[steady]) < 1.5
    # without compensation (a straight line through the data) it is much worse
    a, b = np.polyfit(y, u, 1)
    y_lin = true(a * d + b)
    assert rrms_pct(d[steady], y_lin[steady]) > 3 * rrms_pct(d[steady], y_comp[steady])


def test_monotone_even_on_noisy_data():
    true = _known_model()
    rng = np.random.default_rng(3)
    t = np.arange(0, 40, 0.01)
    u = _excitation(t)
    y = true(u) + rng.standard_normal(u.size) * 2.0  # heavy noise
    inv = fit_pi(y, u).model
    assert np.all(inv.cumulative_weights() > 0)
    assert inv.is_monotone()
    # a monotone map: a rising input never gives a falling output
    ramp = np.linspace(y.min() - 5, y.max() + 5, 2000)
    out = inv(ramp)
    assert np.all(np.diff(out) >= -1e-12)


def test_fit_rejects_bad_data():
    with pytest.raises(ValueError, match="samples"):
        fit_pi(np.arange(10.0), np.arange(10.0))
    x = np.linspace(0, 1, 500)
    with pytest.raises(ValueError, match="finite"):
        fit_pi(x, np.where(x > 0.5, np.nan, x))
    with pytest.raises(ValueError, match="vary"):
        fit_pi(x, np.ones_like(x))


def test_model_roundtrip_dict():
    m = _known_model()
    m2 = PIModel.from_dict(m.to_dict())
    u = _excitation(np.arange(0, 10, 0.01))
    assert np.array_equal(m(u), m2(u))


def test_fit_with_temperature_covariate():
    true = _known_model()
    t = np.arange(0, 40, 0.01)
    u = _excitation(t)
    temp = 25.0 + 2.0 * t / t[-1]  # a slow thermal drift during the record
    y = true(u) - 0.53 * (temp - 25.0)  # thermal expansion, µm/K
    fit = fit_pi(u, y, cov=temp)
    assert fit.model.cov_weights[0] == pytest.approx(-0.53, abs=0.06)
    assert fit.rrms_pct < 0.1
    # evaluated at another temperature the covariate term shifts the output ...
    y_hot = fit.model(u, cov=np.full(u.size, 30.0))
    y_ref = fit.model(u)  # at the reference (mean) temperature
    assert np.allclose(y_hot - y_ref, -0.53 * (30.0 - fit.model.cov_ref[0]), atol=0.2)
    # ... which a model without the covariate cannot do (it fits the drift into its memory instead)
    plain = fit_pi(u, y).model
    truth_hot = true(u) - 0.53 * (30.0 - 25.0)
    late = t > 10
    assert rrms_pct(truth_hot[late], y_hot[late]) < 1.0
    assert rrms_pct(truth_hot[late], plain(u)[late]) > 3 * rrms_pct(truth_hot[late], y_hot[late])
