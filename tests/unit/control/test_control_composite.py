"""The composite controller against a small stand-in plant (known PI hysteresis → FIR → delayed,
nonlinear 'lock-in' reading), with models identified from the plant's own data the way the
calibration does it. The stand-in is not the simulated rig: it checks the control law, the modes,
the limits and the API, fast."""

import functools
import math

import numpy as np
import pytest

from drivers.interface import Flag, Sample
from ssgmt_rt.config import ConfigError
from ssgmt_rt.control.composite import CompositeController, SensorError
from ssgmt_rt.control.grnn import fit_grnn
from ssgmt_rt.control.hysteresis import PIModel, bernstein_to_monomial, fit_pi, thresholds
from ssgmt_rt.control.nlms import fit_fir
from ssgmt_rt.control.params import ControlModels, LevelModels, load_models, save_models

PERIOD = 1e-3
G_TRUE = np.array([0.55, 0.35, 0.1])  # taps ↔ 1, 2, 3 ticks of delay (DC gain 1)
SENSE_DELAY = 2  # ticks the 'lock-in' lags the displacement


def true_hysteresis(gain=1.0):
    beta = [0.0, 0.2, 0.5, 0.8, 1.0]
    return PIModel(
        in_lo=-0.5,
        in_span=3.0,
        out_lo=5.0,
        out_span=85.0 * gain,
        w_p=tuple(bernstein_to_monomial(beta)),
        r=tuple(thresholds(10)),
        w_h=(0.55, 0.15, 0.08, 0.06, 0.05, 0.04, 0.03, 0.02, 0.01, 0.005, 0.005),
    )


class StandinPlant:
    """current → PI hysteresis → FIR → displacement; R = f(displacement SENSE_DELAY ticks ago)."""

    def __init__(self, gain=1.0, offset_um=0.0, temperature_c=25.0):
        self.h = true_hysteresis(gain)
        self.z = self.h.initial_state()
        self.v_hist = np.zeros(G_TRUE.size)
        self.y_hist = [0.0] * (SENSE_DELAY + 1)
        self.offset = offset_um
        self.temperature_c = temperature_c
        self.y = 0.0
        self.t = 0.0
        self.seq = 0
        self.current = 0.0

    @staticmethod
    def r_of(y_um):
        return 0.36 - 1.9e-3 * y_um - 4e-6 * y_um**2

    def step(self):
        """Advance one period with the last current; return the sample of the period just ended."""
        v = self.h.step(self.current, self.z)
        self.v_hist[1:] = self.v_hist[:-1]
        self.v_hist[0] = v
        self.y = float(self.v_hist @ G_TRUE) + self.offset
        self.y_hist = [self.y] + self.y_hist[:-1]
        self.t += PERIOD
        self.seq += 1
        r = self.r_of(self.y_hist[SENSE_DELAY])
        return Sample(
            t_s=self.t,
            seq=self.seq,
            lockin_x_v=r,
            lockin_y_v=0.0,
            lockin_r_v=r,
            lockin_theta_rad=0.0,
            current_a=self.current,
            temperature_c=self.temperature_c,
            ref_displacement_m=self.y * 1e-6,
        )


def identify(plant_factory=StandinPlant):
    """Models from the stand-in's data: quasi-static sweeps (PI fits, GRNN) and random demand (FIR).
    Identified once per plant factory in a test process and shared (the data are the same each
    time: seconds of fitting that five test modules need; the models are frozen and a controller
    copies what it adapts. Not a deep copy: the GRNN's per-tick buffers are views of each other)."""
    return _identified(plant_factory)


@functools.lru_cache(maxsize=None)
def _identified(plant_factory):
    plant = plant_factory()
    t = np.arange(0, 30, PERIOD)
    cur = 1.0 - 1.4 * np.cos(2 * np.pi * 0.2 * t) * (0.65 + 0.35 * np.cos(2 * np.pi * 0.05 * t))
    ys, rs = [], []
    for c in cur:
        s = plant.step()
        plant.current = c
        ys.append(s.ref_displacement_m * 1e6)
        rs.append(s.lockin_r_v)
    ys, rs = np.array(ys), np.array(rs)
    applied = np.concatenate(([cur[0]], cur[:-1]))
    fwd = fit_pi(applied, ys, input_unit="a", output_unit="um").model
    inv = fit_pi(ys, applied, input_unit="um", output_unit="a").model
    # the 'lock-in' lags: train the network against the displacement SENSE_DELAY ticks earlier
    net, _ = fit_grnn(rs[SENSE_DELAY:], ys[:-SENSE_DELAY], input_names=("r",), max_centres=1500)
    rng = np.random.default_rng(0)
    demand = 40 + 3 * rng.standard_normal(8000)
    demand = np.convolve(demand, np.ones(5) / 5, mode="same")
    _, z = inv.evaluate(ys)
    i_fr, _ = inv.evaluate(demand, z0=z)
    sensed = []
    for c in i_fr:
        s = plant.step()
        plant.current = c
        sensed.append(net.step(np.array([s.lockin_r_v])))
    g = fit_fir(demand, np.array(sensed), 20, ridge=1e-3, ridge_growth=1.5, skip=200)
    level = LevelModels(temperature_c=25.0, forward=fwd, inverse=inv, sensor=net, ambient_c=25.0)
    line = np.polyfit(applied, ys, 1)
    return ControlModels(
        levels=(level,),
        g_fir=g.weights,
        period_s=PERIOD,
        sensing_delay_ticks=float(SENSE_DELAY),
        open_loop=(float(line[1]), float(line[0])),
        current_range_a=(float(cur.min()), float(cur.max())),
        displacement_range_um=(float(ys.min()), float(ys.max())),
        provenance={"rig": "stand-in"},
    )


@pytest.fixture(scope="module")
def models():
    return identify()


def run(ctrl, plant, traj, seconds, *, start_s=None, hook=None):
    """Closed loop for ``seconds``; returns arrays (desired at the sample instant, true, sensed, current)."""
    ctrl.set_trajectory(traj, start_s)
    n = int(round(seconds / PERIOD))
    out = np.empty((n, 4))
    for k in range(n):
        s = plant.step()
        if hook is not None:
            s = hook(k, s) or s
        t_s = plant.t
        u = ctrl.step(s, t_s)
        plant.current = u
        out[k] = (ctrl.last_desired_um, plant.y, ctrl.last_sensed_um, u)
    return out


SINE = {"kind": "sine", "amplitude_um": 20, "frequency_hz": 3, "offset_um": 40}


def rrms(out, skip_s=3.0):
    k = int(skip_s / PERIOD)
    e = out[k:, 0] - out[k:, 1]
    return 100 * np.sqrt(np.mean(e**2)) / np.sqrt(np.mean(out[k:, 0] ** 2))


def settle(ctrl, plant, um=40.0, seconds=1.0):
    run(ctrl, plant, {"kind": "hold", "value_um": um}, seconds)


def test_feedforward_and_hybrid_track_the_standin(models):
    results = {}
    for mode in ("open_loop", "feedforward", "hybrid", "hybrid_feedback"):
        plant = StandinPlant()
        ctrl = CompositeController.from_models(models, PERIOD, mode=mode)
        settle(ctrl, plant)
        results[mode] = rrms(run(ctrl, plant, SINE, 8.0))
    assert results["feedforward"] < 1.5
    assert results["hybrid"] < 1.0
    assert results["hybrid_feedback"] < 1.0
    # the straight-line open loop cannot undo the hysteresis
    assert results["open_loop"] > 3 * results["feedforward"]


def test_hybrid_adapts_to_a_plant_that_changed(models):
    """A unit 8 % stronger and 1.5 µm longer than the one calibrated: only adaptation recovers."""
    out = {}
    for mode in ("feedforward", "hybrid"):
        plant = StandinPlant(gain=1.08, offset_um=1.5)
        ctrl = CompositeController.from_models(models, PERIOD, mode=mode, mu_c=0.02)
        c0 = np.array(ctrl.weights()["c"])
        settle(ctrl, plant)
        rec = run(ctrl, plant, SINE, 12.0)
        out[mode] = rrms(rec, skip_s=8.0)
        w = ctrl.weights()
        if mode == "hybrid":
            assert w["c_bias"] < -0.1  # the bias tap took (part of) the offset
            assert np.max(np.abs(np.array(w["c"]) - c0)) > 1e-3  # and C moved
        else:
            assert w["c_bias"] == 0.0 and np.array_equal(w["c"], c0)  # feedforward adapts nothing
    assert out["hybrid"] < 0.5 * out["feedforward"]


def test_never_reads_the_reference_sensor(models):
    a = CompositeController.from_models(models, PERIOD)
    b = CompositeController.from_models(models, PERIOD)
    plant = StandinPlant()
    a.set_trajectory(SINE)
    b.set_trajectory(SINE)
    for k in range(500):
        s = plant.step()
        s2 = s.copy()
        s2.ref_displacement_m = 1.0 if k % 2 else math.nan  # nonsense: must not matter
        u1 = a.step(s, plant.t)
        u2 = b.step(s2, plant.t)
        assert u1 == u2
        plant.current = u1


def test_current_limits_and_slew(models):
    plant = StandinPlant()
    ctrl = CompositeController.from_models(
        models, PERIOD, mode="feedforward", current_max_a=1.0, slew_a_per_s=50.0
    )
    settle(ctrl, plant, 20.0)
    rec = run(ctrl, plant, {"kind": "step", "initial_um": 20, "final_um": 70, "at_s": 0.1}, 1.0)
    cur = rec[:, 3]
    assert cur.max() <= 1.0 + 1e-12
    assert np.max(np.abs(np.diff(cur))) <= 50.0 * PERIOD + 1e-12
    assert ctrl.last_saturated


def test_stroke_limit_clamps_the_desired_value(models):
    plant = StandinPlant()
    ctrl = CompositeController.from_models(models, PERIOD, mode="feedforward", stroke_max_um=50.0)
    with pytest.raises(ConfigError, match="stroke"):
        ctrl.set_trajectory(SINE)  # 20..60 µm does not fit 50 µm: refused
    settle(ctrl, plant, 45.0)
    assert ctrl.last_desired_um == pytest.approx(45.0)
    ctrl.set_params(stroke_max_um=44.0)
    rec = run(ctrl, plant, {"kind": "hold", "value_um": 44.0}, 0.2)
    assert np.all(rec[:, 0] <= 44.0)


def test_set_params_validates_and_changes_nothing_on_error(models):
    ctrl = CompositeController.from_models(models, PERIOD)
    before = ctrl.params()
    with pytest.raises(ConfigError) as exc:
        ctrl.set_params(mu_c=1.5)
    assert exc.value.key == "control.mu_c"
    with pytest.raises(ConfigError) as exc:
        ctrl.set_params(gain=3)
    assert exc.value.key == "control.gain" and "unknown key" in str(exc.value)
    with pytest.raises(ConfigError, match="current_max_a"):
        ctrl.set_params(current_min_a=2.0, current_max_a=1.0)
    assert ctrl.params() == before
    out = ctrl.set_params(mu_c=0.02, kp=0.3)
    assert out["mu_c"] == 0.02 and out["kp"] == 0.3 and ctrl.c.nlms.mu == 0.02
    with pytest.raises(ConfigError, match="mode"):
        ctrl.set_mode("turbo")


def test_trajectory_mapping_errors_name_the_key(models):
    ctrl = CompositeController.from_models(models, PERIOD)
    with pytest.raises(ConfigError) as exc:
        ctrl.set_trajectory({"kind": "sine", "amplitude_um": 20})
    assert exc.value.key == "trajectory.frequency_hz"


def test_bad_samples_hold_then_raise(models):
    plant = StandinPlant()
    ctrl = CompositeController.from_models(models, PERIOD, max_bad_samples=3)
    settle(ctrl, plant, seconds=0.2)
    last = ctrl.last_current_a
    s = plant.step()
    s.lockin_r_v = math.nan
    assert ctrl.step(s, plant.t) == last  # held
    s2 = plant.step()
    s2.flags = Flag.LOCKIN_OVERLOAD
    assert ctrl.step(s2, plant.t) == last
    s3 = plant.step()
    s3.lockin_r_v = math.inf
    with pytest.raises(SensorError, match="lockin_r_v"):
        ctrl.step(s3, plant.t)


def test_manual_current_in_open_loop(models):
    plant = StandinPlant()
    ctrl = CompositeController.from_models(
        models, PERIOD, mode="open_loop", manual_current_a=0.7, slew_a_per_s=1e6
    )
    rec = run(ctrl, plant, {"kind": "hold", "value_um": 30}, 0.1)
    assert np.all(rec[:, 3] == 0.7)


def test_parameter_file_round_trip_gives_the_same_controller(models, tmp_path):
    path = save_models(models, tmp_path / "cal.npz")
    again = load_models(path)
    outs = []
    for m in (models, again):
        plant = StandinPlant()
        ctrl = CompositeController.from_models(m, PERIOD)
        outs.append(run(ctrl, plant, SINE, 1.0))
    assert np.array_equal(outs[0], outs[1])


def test_period_mismatch_is_refused(models):
    with pytest.raises(ConfigError, match="re-calibrate"):
        CompositeController.from_models(models, 2e-3)


def test_reset_state_restores_the_calibrated_filters(models):
    plant = StandinPlant(gain=1.1)
    ctrl = CompositeController.from_models(models, PERIOD)
    g0, c0 = ctrl.weights()["g"], ctrl.weights()["c"]
    run(ctrl, plant, SINE, 2.0)
    assert ctrl.weights()["c"] != c0
    ctrl.reset_state()
    assert ctrl.weights()["g"] == g0 and ctrl.weights()["c"] == c0


def test_per_tick_path_allocates_no_arrays(models):
    """Steady-state ticks allocate no numpy buffers (a 1000-centre GRNN temporary alone is 8 kB)."""
    import tracemalloc

    plant = StandinPlant()
    ctrl = CompositeController.from_models(models, PERIOD, mode="hybrid_feedback")
    ctrl.set_trajectory(SINE)
    samples = [plant.step() for _ in range(64)]
    for k in range(200):
        ctrl.step(samples[k % 64], k * PERIOD)
    tracemalloc.start()
    try:
        tracemalloc.reset_peak()
        for k in range(200, 500):
            ctrl.step(samples[k % 64], k * PERIOD)
        current, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 4096, peak


# ------------------------------------------------------------------ the compiled per-tick path


def _levels_models(models, n_levels):
    """``models`` with its inverse given a temperature covariate (one level) or spread over
    ``n_levels`` calibrated temperatures with different inverses."""
    import dataclasses

    lv = models.levels[0]
    if n_levels == 1:
        inv = dataclasses.replace(lv.inverse, cov_weights=(0.004,), cov_ref=(25.0,))
        return dataclasses.replace(models, levels=(dataclasses.replace(lv, inverse=inv),))
    levels = tuple(
        dataclasses.replace(
            lv,
            temperature_c=t,
            inverse=dataclasses.replace(
                lv.inverse,
                out_lo=lv.inverse.out_lo + 0.03 * k,
                w_h=tuple(w * (1 + 0.02 * k) for w in lv.inverse.w_h),
            ),
        )
        for k, t in enumerate((22.0, 30.0, 45.0)[:n_levels])
    )
    return dataclasses.replace(models, levels=levels)


def _run_fixed(ctrl, mode_plan, n=3000):
    """Closed loop on the stand-in with the thermocouple swept over and beyond the levels and the mode
    switched on the way; every tick's telemetry."""
    plant = StandinPlant()
    ctrl.set_trajectory(SINE)
    rows = []
    for k in range(n):
        if k in mode_plan:
            ctrl.set_mode(mode_plan[k])
        plant.temperature_c = 33.0 + 18.0 * math.sin(2 * math.pi * k / n)
        u = ctrl.step(plant.step(), plant.t)
        plant.current = u
        rows.append(
            (u, ctrl.last_sensed_um, ctrl.last_ff_um, ctrl.g_hat.last_prediction, ctrl.c.last_filtered)
        )
    return np.array(rows), ctrl.weights()


@pytest.mark.parametrize("n_levels", [1, 3])
def test_fused_kernels_equal_the_per_object_methods(models, monkeypatch, n_levels):
    """The controller's two fused kernel calls (hybrid_step: Ĝ update + C adapt + C output;
    pi_step_levels: every level's H⁻¹ + covariate + blend) give, bit for bit, what the per-object
    methods give in the order the controller used them before (each PIModel.step on its own state)."""
    import ssgmt_rt.control.composite as composite

    m = _levels_models(models, n_levels)
    plan = {0: "hybrid", 900: "hybrid_feedback", 1600: "feedforward", 2100: "hybrid"}
    fused, w_fused = _run_fixed(CompositeController.from_models(m, PERIOD), plan)

    ctrl = CompositeController.from_models(m, PERIOD)

    def hybrid(g, c, y, adapt_g, e, adapt_c, d_preview):
        g.update(y, adapt=adapt_g)
        c.adapt(e, g.taps_view, adapt=adapt_c)
        return c.output(d_preview)

    def levels(x, *_):
        # the pre-fusion loop, from the controller's own attributes (not the kernel's arguments)
        single = len(ctrl._inverse) == 1
        outs = []
        for k, model in enumerate(ctrl._inverse):
            gk, rk = (
                (model.cov_weights[0], model.cov_ref[0]) if (model.n_covariates and single) else (0.0, 0.0)
            )
            outs.append(model.step(x, ctrl._inv_state[k]) + gk * (ctrl.last_temperature_c - rk))
        bi, bj = ctrl._bracket
        return outs[bi] + ctrl._alpha * (outs[bj] - outs[bi])

    monkeypatch.setattr(composite, "hybrid_step", hybrid)
    monkeypatch.setattr(composite, "pi_step_levels", levels)
    ref, w_ref = _run_fixed(ctrl, plan)
    assert np.array_equal(fused, ref)
    assert w_fused == w_ref
    assert np.ptp(fused[:, 0]) > 0.5  # (a real run: the current moved)
