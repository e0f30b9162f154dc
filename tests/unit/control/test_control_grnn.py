"""GRNN self-sensing estimator: LOO σ selection, log-sum-exp, per-tick = whole-signal, temperature table."""

import numpy as np
import pytest

from ssgmt_rt.control.grnn import (
    GRNN,
    TemperatureTable,
    fit_grnn,
    grnn_window,
    loo_rmse,
    select_sigma,
    _sq_dists,
)


def _data(n=1500, noise=0.02, seed=0):
    rng = np.random.default_rng(seed)
    x = rng.uniform(0, 1, n)
    return x, np.sin(2 * np.pi * x) + noise * rng.standard_normal(n)


def test_loo_closed_form_matches_explicit_leave_one_out():
    x, y = _data(60)
    s = ((x - x.mean()) / x.std())[:, None]
    sigma = 0.2
    explicit = []
    for i in range(y.size):
        keep = np.arange(y.size) != i
        g = GRNN(s[keep], y[keep], sigma, mean=[0.0], std=[1.0])
        explicit.append(g.predict(s[i : i + 1])[0] - y[i])
    assert loo_rmse(_sq_dists(s), y, sigma) == pytest.approx(np.sqrt(np.mean(np.square(explicit))), rel=1e-9)


def test_loo_sigma_on_known_function():
    x, y = _data()
    s = ((x - x.mean()) / x.std())[:, None]
    search = select_sigma(s, y)
    grid = np.array(search.grid_sigma)
    errs = np.array(search.grid_rmse)
    # the refined minimum is no worse than every grid point and sits between its neighbours
    assert search.loo_rmse <= errs.min() * (1 + 1e-4)  # (the grid runs in float32)
    i = int(np.argmin(errs))
    assert grid[max(i - 1, 0)] <= search.sigma <= grid[min(i + 1, grid.size - 1)]
    # too small and too large σ are both worse (a real interior minimum)
    d2 = _sq_dists(s)
    assert loo_rmse(d2, y, search.sigma / 5) > search.loo_rmse
    assert loo_rmse(d2, y, search.sigma * 5) > search.loo_rmse
    # the LOO error approaches the noise level (0.02) on this smooth function
    assert search.loo_rmse < 0.03


def test_fit_and_predict_known_function():
    x, y = _data(5000)
    net, search = fit_grnn(x, y, max_centres=2000)
    assert net.n_centres == 2000  # capped
    xt = np.linspace(0.05, 0.95, 200)
    err = net.predict(xt) - np.sin(2 * np.pi * xt)
    assert np.sqrt(np.mean(err**2)) < 0.02
    assert search is not None and search.sigma > 0


def test_step_equals_predict_and_far_inputs_are_stable():
    rng = np.random.default_rng(4)
    x = rng.uniform(0, 1, (800, 2))
    y = x[:, 0] ** 2 + np.sin(3 * x[:, 1])
    net, _ = fit_grnn(x, y, input_names=("r", "current"))
    xt = rng.uniform(-0.2, 1.2, (300, 2))
    batch = net.predict(xt)
    buf = np.empty(2)
    one = []
    for row in xt:
        buf[:] = row
        one.append(net.step(buf))
    assert np.allclose(one, batch, rtol=0, atol=1e-9)
    # log-sum-exp: an input very far away still gives a finite answer (the nearest centre's target)
    far = np.array([1e3, 1e3])
    v = net.step(far)
    assert np.isfinite(v) and y.min() <= v <= y.max()


def test_step_evaluates_a_window_of_centres_and_equals_the_full_sum():
    """A curve in 2-D with a small σ (as the calibrated self-sensing maps): the tick evaluates only
    the centres near its input along the sorted axis, and gives the full sum's value, near the
    centres, between them, off the curve (where the window cannot be trusted and every centre is
    summed) and outside the window altogether."""
    rng = np.random.default_rng(7)
    t = np.sort(rng.uniform(0, 1, 1000))
    x = np.column_stack([t, np.sin(6 * t) + 0.01 * rng.standard_normal(t.size)])
    y = 50 * t + 3 * np.cos(9 * t)
    net = GRNN(x, y, sigma=0.01, input_names=("r", "theta"))
    s = net.standardise(x)
    half = net.WINDOW_SIGMA * net.sigma
    keys = np.sort(s[:, net._w_dim])
    in_window = np.searchsorted(keys, keys + half) - np.searchsorted(keys, keys - half)
    assert in_window.max() < 0.2 * t.size  # a window is a small part of the centres
    near = x[rng.integers(0, t.size, 300)] + 0.3 * net.sigma * net.std * rng.standard_normal((300, 2))
    off = np.column_stack([rng.uniform(0, 1, 50), rng.uniform(-3, 3, 50)])  # away from the curve
    outside = np.array([[-0.5, 0.0], [1.5, 0.0], [0.5, 40.0]])
    xt = np.vstack([near, off, outside])
    full = net.predict(xt)
    one = np.array([net.step(row) for row in xt])
    assert np.allclose(one, full, rtol=0, atol=1e-9 * np.ptp(y))
    assert np.all(np.isfinite(one))


def _numpy_step(net, x):
    """The per-tick sum of the code before it was compiled, in numpy over every centre: log-kernels
    a_i·x + b_i − ‖s(x)‖²/2σ² (the same formula), clipped at −600, max-shifted if all vanish."""
    s = net.standardise(x)
    a = net._cs / (net.std * net.sigma**2)
    b = -(a @ net.mean) - 0.5 / net.sigma**2 * np.sum(net._cs**2, axis=1)
    lk = a @ np.asarray(x, dtype=float) + b - 0.5 / net.sigma**2 * np.dot(s, s)
    w = np.exp(np.maximum(lk, -600.0))
    if w.sum() < 1e-200:
        w = np.exp(np.maximum(lk - lk.max(), -600.0))
    return float(w @ net.targets / w.sum())


@pytest.mark.parametrize("dims", [1, 2, 3])
def test_compiled_step_equals_numpy_sum_near_off_and_far(dims):
    """The compiled window kernel against the numpy full sum for 1–3 inputs: near the centres (the
    window), away from them (the full sum) and far away (the max-shifted log-sum-exp)."""
    rng = np.random.default_rng(20 + dims)
    t = np.sort(rng.uniform(0, 1, 600))
    cols = [t, np.sin(5 * t) + 0.01 * rng.standard_normal(t.size), np.cos(3 * t)][:dims]
    x = np.column_stack(cols)
    y = 40 * t + 5 * np.sin(7 * t)
    net = GRNN(x, y, sigma=0.02, input_names=("r", "theta", "current")[:dims])
    near = x[rng.integers(0, t.size, 200)] + 0.5 * net.sigma * net.std * rng.standard_normal((200, dims))
    off = rng.uniform(-2, 3, (50, dims))
    far = [np.full(dims, 1e3), np.full(dims, -1e4)] + (
        [np.r_[0.5, np.full(dims - 1, 50.0)]] if dims > 1 else []
    )
    far = np.vstack(far)
    for row in np.vstack([near, off, far]):
        v = net.step(row)
        assert v == pytest.approx(_numpy_step(net, row), rel=0, abs=1e-10 * np.ptp(y))
    for row in far:  # the nearest centre's target
        nearest = np.argmin(np.sum((net._cs - net.standardise(row)) ** 2, axis=1))
        assert net.step(row) == pytest.approx(y[nearest], abs=1e-9)
    assert np.isnan(net.step(np.r_[np.nan, x[0, 1:]]))
    assert np.isnan(net.step(np.r_[x[0, :-1], np.nan]))


def test_window_kernel_evaluates_only_the_window_and_falls_back_to_every_centre():
    """Centres outside the window are not read when the window is trusted (their targets poisoned
    with NaN leave the value as it was), and all are read when it is not (an input off the curve)."""
    rng = np.random.default_rng(8)
    t = np.sort(rng.uniform(0, 1, 1000))
    x = np.column_stack([t, np.sin(6 * t) + 0.01 * rng.standard_normal(t.size)])
    y = 50 * t + 3 * np.cos(9 * t)
    net = GRNN(x, y, sigma=0.01, input_names=("r", "theta"))
    d = net.n_inputs
    keys = net._w_tab[:, d + 3]
    args = (d, net._w_dim, net._half_inv2)
    for row in x[rng.integers(0, t.size, 50)]:
        net._x[:] = row
        key = net.standardise(row)[net._w_dim]
        lo, hi = np.searchsorted(keys, key - net._w_half), np.searchsorted(keys, key + net._w_half, "right")
        assert 0 < hi - lo < 0.2 * t.size
        poisoned = net._w_tab.copy()
        poisoned[:lo, d + 2] = np.nan
        poisoned[hi:, d + 2] = np.nan
        v = grnn_window(net._v, *args, net._w_tab, net._w_half, net._w_min_den_per_centre)
        assert grnn_window(net._v, *args, poisoned, net._w_half, net._w_min_den_per_centre) == v
        # the window opened to every centre: the full sum, the same value to ~1e-10 of the range
        full = grnn_window(net._v, *args, net._w_tab, np.inf, net._w_min_den_per_centre)
        assert full == pytest.approx(v, rel=0, abs=1e-10 * np.ptp(y))
    off = np.array([0.5, 3.0])  # away from the curve: the window is not trusted
    net._x[:] = off
    assert np.isnan(grnn_window(net._v, *args, poisoned, net._w_half, net._w_min_den_per_centre))
    assert net.step(off) == pytest.approx(net.predict(off[None, :])[0], rel=0, abs=1e-9 * np.ptp(y))


def test_window_kernel_checks_its_arrays():
    net = GRNN(
        np.column_stack([np.linspace(0, 1, 50), np.linspace(1, 0, 50)]),
        np.arange(50.0),
        0.1,
        input_names=("r", "theta"),
    )
    args = (net._half_inv2, net._w_tab, net._w_half, net._w_min_den_per_centre)
    assert np.isfinite(grnn_window(net._v, 2, net._w_dim, *args))
    for v, d, wd in ((net._v, 3, 0), (net._v, 2, 2), (net._v[:2].copy(), 2, 0), (net._v, 1, 0)):
        with pytest.raises(ValueError, match="window"):
            grnn_window(v, d, wd, *args)


def test_bad_construction_is_refused():
    with pytest.raises(ValueError, match="sigma"):
        GRNN(np.zeros((3, 1)), np.zeros(3), 0.0)
    with pytest.raises(ValueError, match="unknown GRNN input"):
        GRNN(np.arange(3.0)[:, None], np.zeros(3), 1.0, input_names=("volts",))
    with pytest.raises(ValueError, match="finite"):
        GRNN(np.array([[0.0], [np.nan]]), np.zeros(2), 1.0)


def test_roundtrip_dict():
    x, y = _data(300)
    net, _ = fit_grnn(x, y)
    again = GRNN.from_dict(net.to_dict())
    assert np.array_equal(again.predict(x[:50]), net.predict(x[:50]))


def test_temperature_table_bracket():
    tab = TemperatureTable([22.0, 40.0, 70.0], extrapolate_c=5.0)
    assert tab.bracket(22.0) == (0, 0, 0.0)
    assert tab.bracket(70.0) == (2, 2, 0.0)
    i, j, a = tab.bracket(31.0)
    assert (i, j) == (0, 1) and a == pytest.approx(0.5)
    i, j, a = tab.bracket(55.0)
    assert (i, j) == (1, 2) and a == pytest.approx(0.5)
    assert tab.bracket(40.0)[2] in (0.0, 1.0)
    # linear extrapolation along the end intervals, limited to 5 °C, then held
    i, j, a = tab.bracket(20.2)
    assert (i, j) == (0, 1) and a == pytest.approx(-0.1)
    assert tab.bracket(0.0)[2] == pytest.approx(-5.0 / 18.0)
    i, j, a = tab.bracket(73.0)
    assert (i, j) == (2, 1) and a == pytest.approx(-0.1)  # out_2 + 0.1 (out_2 - out_1)
    assert tab.bracket(float("nan")) == (0, 0, 0.0)
    assert TemperatureTable([30.0]).bracket(60.0) == (0, 0, 0.0)
    with pytest.raises(ValueError):
        TemperatureTable([40.0, 22.0])


def test_blending_reproduces_a_linear_temperature_law():
    tab = TemperatureTable([22.0, 40.0, 70.0], extrapolate_c=5.0)
    law = lambda t: 30.0 - 0.85 * (t - 22.0)  # noqa: E731   thermal shift, µm
    outs = [law(t) for t in tab.temperatures_c]
    for t in (20.0, 22.0, 25.0, 39.5, 55.0, 72.0):
        i, j, a = tab.bracket(t)
        assert outs[i] + a * (outs[j] - outs[i]) == pytest.approx(law(t))
