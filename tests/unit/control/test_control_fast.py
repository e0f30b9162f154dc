"""The control core's C accelerator (ssgmt_rt/control/_fast.c) against the Python kernels it stands
beside: the PI step bit for bit, the NLMS and GRNN kernels to rounding (the Python's numpy dot, exp
and sums have an order and last bits of their own), on the inputs the controller gives them and on
awkward ones; bad arrays get errors; and without it the controller runs its Python to the same
result, to rounding."""

import math

import numpy as np
import pytest

from ssgmt_rt.control import composite, force, grnn, hysteresis, nlms
from ssgmt_rt.control.grnn import GRNN
from ssgmt_rt.control.hysteresis import PIModel, bernstein_to_monomial, pack_levels, thresholds

C = hysteresis._accel


def test_the_c_accelerator_is_built_and_used():
    """`pip install` builds it (setup.py; optional, so CI must notice when it is missing)."""
    assert C is not None, "ssgmt_rt.control._fast not built: pip install -e . again"
    assert hysteresis.pi_step is C.pi_step and hysteresis.pi_step_levels is C.pi_step_levels
    assert nlms._hybrid is C.hybrid and grnn.grnn_window is C.grnn_window
    assert force._accel is C


def _pi_model(seed, n_ops=11, order=4):
    rng = np.random.default_rng(seed)
    beta = np.sort(rng.uniform(0, 1, order + 1))
    w_h = rng.uniform(0.01, 0.3, n_ops)
    return PIModel(
        in_lo=float(rng.uniform(-1, 1)),
        in_span=float(rng.uniform(1, 5)),
        out_lo=float(rng.uniform(-5, 5)),
        out_span=float(rng.uniform(10, 90)),
        w_p=tuple(bernstein_to_monomial(beta)),
        r=tuple(thresholds(n_ops - 1)),
        w_h=tuple(w_h / w_h.sum()),
    )


def test_pi_step_and_levels_equal_the_python():
    models = [_pi_model(1), _pi_model(2, n_ops=7, order=3), _pi_model(3, n_ops=13, order=5)]
    rng = np.random.default_rng(4)
    xs = np.concatenate([rng.uniform(-3, 8, 3000), [math.nan, 0.0, 1e9, -1e9]])
    for m in models:
        za, zb = m.initial_state(), m.initial_state()
        for x in xs:
            a, b = C.pi_step(float(x), za, m.packed), hysteresis._pi_step_py(float(x), zb, m.packed)
            assert a == b or (math.isnan(a) and math.isnan(b))
            assert np.array_equal(za, zb, equal_nan=True)
    za, packed = pack_levels(models)
    zb = za.copy()
    cov = np.array([[0.1, 22.0], [0.0, 0.0], [-0.2, 40.0]])
    oa, ob = np.zeros(3), np.zeros(3)
    for k, x in enumerate(xs[:-4]):
        args = (float(x), 20.0 + k * 0.01, cov, k % 3, (k + 1) % 3, 0.37)
        a = C.pi_step_levels(args[0], args[1], za, packed, cov, oa, *args[3:])
        b = hysteresis._pi_step_levels_py(args[0], args[1], zb, packed, cov, ob, *args[3:])
        assert a == b and np.array_equal(oa, ob) and np.array_equal(za, zb)


def _filters(bias):
    rng = np.random.default_rng(5)
    g = nlms.GHatIdentifier(rng.normal(0, 0.3, 20), mu=0.05, tau=1.0, bias=bias, bias_weight=0.1)
    c = nlms.FxNLMSController(rng.normal(0, 0.3, 20), mu=0.02, tau=1.0, bias=bias, bias_weight=-0.05)
    return g, c


@pytest.mark.parametrize("bias", [False, True])
def test_nlms_kernels_equal_the_python_to_rounding(bias):
    """Ĝ's update, C's adaptation and output, and the hybrid tick that does all three, for 2000
    ticks of a signal that turns the adaptation off now and then; the two sets of filters are
    compared (to 1e-12) and made equal again each tick, so each tick is checked on its own."""
    ga, ca = _filters(bias)
    gb, cb = _filters(bias)
    rng = np.random.default_rng(6)
    close = dict(rel=1e-12, abs=1e-12)
    for k in range(2000):
        y, e, d = float(rng.normal(0, 5)), float(rng.normal(0, 1)), float(rng.normal(0, 20))
        adapt_g, adapt_c = k % 7 != 0, k % 11 != 0
        if k % 2:
            ra = C.hybrid(
                ga._x,
                ga.nlms.w,
                ga.taps,
                y,
                ga.nlms.mu,
                ga.nlms.tau,
                adapt_g,
                ca._d,
                ca._f,
                ca.nlms.w,
                ca.taps,
                ca.bias,
                ca.bias_value,
                ca.nlms.mu,
                ca.nlms.tau,
                e,
                adapt_c,
                d,
            )
            rb = nlms._hybrid_py(
                gb._x,
                gb.nlms.w,
                gb.taps,
                y,
                gb.nlms.mu,
                gb.nlms.tau,
                adapt_g,
                cb._d,
                cb._f,
                cb.nlms.w,
                cb.taps,
                cb.bias,
                cb.bias_value,
                cb.nlms.mu,
                cb.nlms.tau,
                e,
                adapt_c,
                d,
            )
            assert ra == pytest.approx(rb, **close)
        else:
            assert C.ghat_update(ga.nlms.w, ga._x, y, 0.05, 1.0, adapt_g) == pytest.approx(
                nlms._ghat_update_py(gb.nlms.w, gb._x, y, 0.05, 1.0, adapt_g), **close
            )
            fa = C.fx_adapt(ga.taps_view, ca._d, ca._f, ca.nlms.w, ca.taps, bias, 1.0, 0.02, 1.0, e, adapt_c)
            fb = nlms._fx_adapt_py(
                gb.taps_view, cb._d, cb._f, cb.nlms.w, cb.taps, bias, 1.0, 0.02, 1.0, e, adapt_c
            )
            assert fa == pytest.approx(fb, **close)
            assert C.fx_output(ca._d, ca.nlms.w, ca.taps, d) == pytest.approx(
                nlms._fx_output_py(cb._d, cb.nlms.w, cb.taps, d), **close
            )
        ga.push(float(rng.normal(0, 3)))
        gb.push(ga._x_taps[0])
        for a, b in (
            (ga.nlms.w, gb.nlms.w),
            (ca.nlms.w, cb.nlms.w),
            (ca._d, cb._d),
            (ca._f, cb._f),
            (ga._x, gb._x),
        ):
            assert a == pytest.approx(b, **close)
            b[:] = a
    w, x = np.ones(5), np.arange(5.0)
    wb = w.copy()
    C.nlms_update(w, x, 0.1, 1.0, 0.5)
    nlms._nlms_update_py(wb, x, 0.1, 1.0, 0.5)
    assert np.array_equal(w, wb) and C.dot(w, x) == nlms._dot_py(w, x)  # small integers: exact


@pytest.mark.parametrize("dims", [1, 2, 3])
def test_grnn_window_equals_the_python_to_rounding(dims):
    """Near the centres (the window), off them along the other axes (the full sum) and far away
    (the max-shifted sum), and NaN inputs; to 1e-12 of the targets' range."""
    rng = np.random.default_rng(dims)
    centres = rng.normal(0, 1, (400, dims)) * np.arange(1, dims + 1)
    net = GRNN(
        centres,
        np.sin(centres[:, 0]) + 0.1 * centres.sum(axis=1),
        0.05,
        input_names=("r", "theta", "temperature")[:dims],
    )
    args = (net._d, net._w_dim, net._half_inv2, net._w_tab, net._w_half, net._w_min_den_per_centre)
    inputs = [
        *centres[:200] + rng.normal(0, 0.01, (200, dims)),
        *rng.normal(0, 3, (100, dims)),
        *rng.normal(0, 300, (20, dims)),
        np.full(dims, math.nan),
    ]
    for x in inputs:
        net._x[:] = x
        a = C.grnn_window(net._v, *args)
        b = grnn._grnn_window_py(net._v, *args)
        assert a == pytest.approx(b, rel=1e-12, abs=1e-12) or (math.isnan(a) and math.isnan(b)), x


def test_bad_arrays_get_errors_not_memory_out_of_bounds():
    m = _pi_model(1)
    z = m.initial_state()
    with pytest.raises(ValueError, match="too short"):
        C.pi_step(0.5, z[:5], m.packed)
    with pytest.raises(TypeError, match="float64"):
        C.pi_step(0.5, z.astype(np.float32), m.packed)
    za, packed = pack_levels([m, m])
    with pytest.raises(ValueError, match="blend"):
        C.pi_step_levels(0.5, 0.0, za, packed, np.zeros((2, 2)), np.zeros(2), 0, 2, 0.5)
    with pytest.raises(ValueError, match="differ in length"):
        C.ghat_update(np.zeros(4), np.zeros(3), 1.0, 0.1, 1.0, True)
    with pytest.raises(ValueError, match="as many taps"):
        C.fx_adapt(np.zeros(3), np.zeros(4), np.zeros(4), np.zeros(4), 4, False, 1.0, 0.1, 1.0, 0.0, True)
    with pytest.raises(ValueError, match="differ in length"):
        C.fx_output(np.zeros(4), np.zeros(5), 4, 1.0)
    with pytest.raises(ValueError, match="do not match"):
        C.grnn_window(np.zeros((3, 2)), 2, 2, 1.0, np.zeros((10, 6)), 1.0, 1e-9)
    with pytest.raises(TypeError):
        C.hybrid(np.zeros(3))


def test_without_the_c_accelerator_the_controller_runs_its_python(monkeypatch):
    """The same controller, the same samples: the command and the adapted weights with the C
    kernels and with the Python ones (as on an install without a compiler) agree to 1e-9 after
    1500 closed-loop ticks."""
    from unit.control.test_control_composite import SINE, StandinPlant, identify

    models = identify()
    results = []
    for impl in ("c", "python"):
        if impl == "python":
            monkeypatch.setattr(hysteresis, "pi_step", hysteresis._pi_step_py)
            monkeypatch.setattr(hysteresis, "pi_step_levels", hysteresis._pi_step_levels_py)
            monkeypatch.setattr(composite, "pi_step_levels", hysteresis._pi_step_levels_py)
            for name in ("_dot", "_nlms_update", "_ghat_update", "_fx_adapt", "_fx_output", "_hybrid"):
                monkeypatch.setattr(nlms, name, getattr(nlms, f"{name}_py"))
            monkeypatch.setattr(grnn, "grnn_window", grnn._grnn_window_py)
            monkeypatch.setattr(force, "_accel", None)
        ctrl = composite.CompositeController(models, period_s=1e-3)
        ctrl.set_mode("hybrid")
        plant = StandinPlant()
        ctrl.set_trajectory(SINE)
        out = []
        for _ in range(1500):
            s = plant.step()
            u = ctrl.step(s, plant.t)
            plant.current = u
            out.append((float(u), float(ctrl.last_sensed_um), float(ctrl.last_error_um)))
        results.append((out, ctrl.g_hat.weights.copy(), ctrl.c.weights.copy()))
    (a, ga, ca), (b, gb, cb) = results
    assert np.array(a) == pytest.approx(np.array(b), rel=1e-9, abs=1e-9)
    assert ga == pytest.approx(gb, rel=1e-9, abs=1e-12) and ca == pytest.approx(cb, rel=1e-9, abs=1e-12)
    assert max(abs(r[0]) for r in a) > 0.1  # it drove the plant


def _load_model(seed, n_inputs=3, degree=5):
    from ssgmt_rt.control.force import LoadModel, exponents

    rng = np.random.default_rng(seed)
    n = exponents(n_inputs, degree).shape[0]
    return LoadModel(
        input_names=("r", "theta", "current", "x")[:n_inputs],
        mean=tuple(rng.uniform(-1, 1, n_inputs)),
        std=tuple(rng.uniform(0.05, 2, n_inputs)),
        degree=degree,
        force_coef=tuple(rng.normal(0, 10, n) / np.arange(1, n + 1)),
        disp_coef=tuple(rng.normal(0, 1, n) / np.arange(1, n + 1)),
        compliance_um_per_n=(0.06, 0.01),
        force_range_n=(0.0, 300.0),
    )


@pytest.mark.parametrize("shape", [(3, 5), (2, 3), (4, 4), (1, 1)])
def test_load_poly_equals_the_python_bit_for_bit(shape):
    """force.LoadModel.step in C and step_py: the same operations in the same order, so the same
    bits, inside the clamp, beyond it, and on a NaN input (which passes both, as Python's min/max)."""
    m = _load_model(sum(shape), *shape)
    rng = np.random.default_rng(7)
    mean, std = np.array(m.mean), np.array(m.std)
    xs = mean + std * rng.standard_normal((3000, shape[0])) * np.where(rng.random((3000, 1)) < 0.8, 1.0, 6.0)
    for x in map(tuple, xs.tolist()):
        assert m.step(x) == m.step_py(x)
    nan_in = (math.nan,) + tuple(m.mean[1:])
    a, b = m.step(nan_in), m.step_py(nan_in)
    assert np.array_equal(np.array(a), np.array(b), equal_nan=True)
    assert m.step is not m.step_py and C is not None


def test_load_poly_refuses_bad_arguments():
    m = _load_model(1)
    mean, inv, chain, cf, cx, zc, lo, hi, dm = m._packed
    with pytest.raises(ValueError, match="differ in length"):
        C.load_poly((0.1, 0.2), mean, inv, chain, cf, cx, zc, lo, hi, dm)
    with pytest.raises(ValueError, match="differ in length"):
        C.load_poly((0.1, 0.2, 0.3), mean, inv, chain[:-2], cf, cx, zc, lo, hi, dm)
    bad = chain.copy()
    bad[0] = 99.0
    with pytest.raises(ValueError, match="out of range"):
        C.load_poly((0.1, 0.2, 0.3), mean, inv, bad, cf, cx, zc, lo, hi, dm)
    with pytest.raises(TypeError):
        C.load_poly(5.0, mean, inv, chain, cf, cx, zc, lo, hi, dm)
