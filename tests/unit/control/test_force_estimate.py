"""Self-sensing of the load (control/force.py, experiments/calibrate_load.py) on a loaded stand-in:
the load compresses the tool (x = x_free − c F), R reads the *free* displacement (blind to the
load, as the sim rig's R is near 45 kA/m) and θ moves with the load. The load model is fitted
with the calibration's own code on the stand-in's record and the closed loop holds the true
position under a load step only with it."""

from dataclasses import replace

import numpy as np
import pytest

from drivers.interface import Sample
from ssgmt_rt.config import ConfigError
from ssgmt_rt.control.composite import CompositeController
from ssgmt_rt.control.force import LoadModel
from ssgmt_rt.control.params import attach_load_models, load_models, save_models
from ssgmt_rt.experiments.calibrate_load import LoadCalCfg, fit_load_model, load_schedule, demand_um

from .test_control_composite import PERIOD, SENSE_DELAY, SINE, StandinPlant, identify

COMPLIANCE_UM_PER_N = 0.06
THETA_RAD_PER_N = 2e-4
PRELOAD_N, K_DISC_N_PER_UM = 630.0, 1.0


class LoadedStandin(StandinPlant):
    def __init__(self, **kw):
        super().__init__(**kw)
        self.load_n = 0.0
        self.f_hist = [0.0] * (SENSE_DELAY + 1)
        self.free_hist = [0.0] * (SENSE_DELAY + 1)

    def step(self):
        s = super().step()
        free = self.y
        self.y = free - COMPLIANCE_UM_PER_N * self.load_n
        self.f_hist = [self.load_n] + self.f_hist[:-1]
        self.free_hist = [free] + self.free_hist[:-1]
        r = self.r_of(self.free_hist[SENSE_DELAY])
        return Sample(
            t_s=s.t_s,
            seq=s.seq,
            lockin_x_v=r,
            lockin_y_v=0.0,
            lockin_r_v=r,
            lockin_theta_rad=THETA_RAD_PER_N * self.f_hist[SENSE_DELAY],
            current_a=s.current_a,
            temperature_c=s.temperature_c,
            force_n=PRELOAD_N + K_DISC_N_PER_UM * self.y + self.load_n,
            ref_displacement_m=self.y * 1e-6,
        )


CFG = LoadCalCfg(unloaded_s=4.0, loaded_s=30.0, max_load_n=300.0, degree=3, demand_noise_um=1.0)


def record(level, cfg=CFG):
    """The load experiment's record on the stand-in (its schedule, its demand through H⁻¹)."""
    rng = np.random.default_rng(cfg.seed)
    loads = load_schedule(cfg, PERIOD, rng)
    cmd = level.inverse(demand_um(cfg, loads.size, PERIOD, rng) + cfg.demand_um_per_n * loads)
    plant = LoadedStandin()
    names = ("current_a", "lockin_r_v", "lockin_theta_rad", "temperature_c", "force_n", "ref_displacement_m")
    data = {k: np.empty(loads.size) for k in names}
    for k in range(loads.size):
        plant.load_n = loads[k]
        s = plant.step()
        plant.current = cmd[k]
        for name in names:
            data[name][k] = getattr(s, name)
    data["command_a"] = np.asarray(cmd)
    data["load_cmd_n"] = loads
    return data


@pytest.fixture(scope="module")
def loaded_models():
    models = identify()
    level = models.levels[0]
    lm = fit_load_model(record(level), level, CFG, PERIOD, SENSE_DELAY)
    return models, attach_load_models(models, [(level.temperature_c, lm)]), lm


def test_fit_recovers_force_compliance_and_the_force_cell_zero(loaded_models):
    _, _, lm = loaded_models
    assert lm.input_names == ("r", "theta", "current")
    assert lm.fit["force_rms_err_n"] < 2.0
    c0, c1 = lm.compliance_um_per_n
    assert c0 + 0.5 * c1 == pytest.approx(COMPLIANCE_UM_PER_N, rel=0.15)
    f0, k = lm.force_zero
    assert f0 == pytest.approx(PRELOAD_N, abs=1.0) and k == pytest.approx(K_DISC_N_PER_UM, rel=0.02)
    # a held load of 150 N read back from one sample's inputs
    f, _ = lm.step((0.3, THETA_RAD_PER_N * 150.0, 0.8))
    assert f == pytest.approx(150.0, abs=5.0)


def run_step(models, load_n, **params):
    plant = LoadedStandin()
    ctrl = CompositeController.from_models(models, PERIOD, mode="hybrid", **params)
    ctrl.set_trajectory({"kind": "hold", "value_um": 40.0})
    for _ in range(1000):
        u = ctrl.step(plant.step(), plant.t)
        plant.current = u
    ctrl.set_trajectory(SINE)
    err, fest = [], []
    for k in range(6000):
        plant.load_n = load_n if k >= 3000 else 0.0
        s = plant.step()
        u = ctrl.step(s, plant.t)
        plant.current = u
        err.append(ctrl.last_desired_um - plant.y)
        fest.append(ctrl.last_force_n)
    return np.array(err), np.array(fest)


def test_the_loop_holds_the_true_position_under_a_load_step_only_with_the_load_model(loaded_models):
    models, with_load, _ = loaded_models
    e_on, f_on = run_step(with_load, 100.0)
    e_off, _ = run_step(with_load, 100.0, load_compensation=False)
    e_none, _ = run_step(models, 100.0)
    settled = slice(3300, 6000)
    rms = lambda e: float(np.sqrt(np.mean(e[settled] ** 2)))  # noqa: E731
    # without the load model the loop holds the free displacement: off by c F = 6 µm
    assert rms(e_off) > 4.0 and rms(e_none) > 4.0
    assert rms(e_on) < 1.0
    assert np.mean(f_on[settled]) == pytest.approx(100.0, abs=5.0)
    # back within 0.5 µm of the demand at most 20 ms after the step (stand-in: no noise)
    assert np.all(np.abs(e_on[3020:3100]) < 0.5 + np.abs(e_on[2900:2980]).max())


def test_force_in_loop_uses_the_force_cell_and_needs_a_load_model(loaded_models):
    models, with_load, _ = loaded_models
    e, _ = run_step(with_load, 100.0, force_in_loop=True)
    assert float(np.sqrt(np.mean(e[3300:] ** 2))) < 1.0
    with pytest.raises(ConfigError) as exc:
        CompositeController.from_models(models, PERIOD, force_in_loop=True)
    assert exc.value.key == "control.force_in_loop"


def test_parameter_file_keeps_the_load_model_and_old_files_still_load(loaded_models, tmp_path):
    models, with_load, lm = loaded_models
    save_models(with_load, tmp_path / "loaded.npz")
    back = load_models(tmp_path / "loaded.npz").levels[0].load
    assert back == replace(lm)
    f1, dx1 = back.step((0.3, 0.02, 0.8))
    f0, dx0 = lm.step((0.3, 0.02, 0.8))
    assert (f1, dx1) == (f0, dx0)
    save_models(models, tmp_path / "old.npz")  # a file without a load calibration
    assert load_models(tmp_path / "old.npz").levels[0].load is None


def test_attach_refuses_a_load_model_far_from_every_level(loaded_models):
    models, _, lm = loaded_models
    with pytest.raises(ValueError, match="no level within"):
        attach_load_models(models, [(60.0, lm)])


def test_load_model_refuses_inconsistent_coefficients():
    with pytest.raises(ValueError, match="force_coef needs"):
        LoadModel(
            input_names=("r", "current"),
            mean=(0.0, 0.0),
            std=(1.0, 1.0),
            degree=2,
            force_coef=(0.0,) * 3,
            disp_coef=(0.0,) * 6,
        )


def test_bad_load_calibration_settings_name_the_key():
    from ssgmt_rt.config import load_section

    with pytest.raises(ConfigError) as exc:
        load_section(LoadCalCfg, {"extra_inputs": ["theta", "spin"]}, "calibration.load")
    assert exc.value.key == "calibration.load.extra_inputs[1]"
    with pytest.raises(ConfigError) as exc:
        load_section(LoadCalCfg, {"max_load_n": -5}, "calibration.load")
    assert exc.value.key == "calibration.load.max_load_n"


def test_per_tick_step_equals_the_vectorised_prediction(loaded_models):
    _, _, lm = loaded_models
    rng = np.random.default_rng(1)
    x = np.array(lm.mean) + np.array(lm.std) * rng.standard_normal((100, 3)) * 3.0  # some beyond the clamp
    f, dx = lm.predict(x)
    ticks = np.array([lm.step(tuple(row)) for row in x])
    assert np.allclose(ticks[:, 0], f, rtol=0, atol=1e-9) and np.allclose(ticks[:, 1], dx, rtol=0, atol=1e-9)


def run_load(models, load_of, n=8000, **params):
    """The loop on the loaded stand-in under ``load_of(k)`` (N) from tick 3000 of the sine."""
    plant = LoadedStandin()
    ctrl = CompositeController.from_models(models, PERIOD, mode="hybrid", **params)
    ctrl.set_trajectory({"kind": "hold", "value_um": 40.0})
    for _ in range(1000):
        plant.current = ctrl.step(plant.step(), plant.t)
    ctrl.set_trajectory(SINE)
    err, fest, load = [], [], []
    for k in range(n):
        plant.load_n = load_of(k) if k >= 3000 else 0.0
        plant.current = ctrl.step(plant.step(), plant.t)
        err.append(ctrl.last_desired_um - plant.y)
        fest.append(ctrl.last_force_n)
        load.append(plant.load_n)
    return np.array(err), np.array(fest), np.array(load), ctrl


def test_the_load_canceller_learns_a_periodic_load_the_compliance_alone_lags(loaded_models):
    """100 N with 20 N at 50 Hz: through the compliance alone the 50 Hz part arrives a few ticks
    late (the lock-in's lag, the estimate's filter); the canceller (FxNLMS on F̂'s fast part)
    learns the lead and the gain, and the rejection holds."""
    _, with_load, _ = loaded_models
    periodic = lambda k: 100.0 + 20.0 * np.sin(2 * np.pi * 50.0 * k * PERIOD)  # noqa: E731
    e_on, _, _, ctrl = run_load(with_load, periodic)
    e_off, _, _, _ = run_load(with_load, periodic, force_cancel=False)
    late = slice(6000, 8000)
    rms = lambda e: float(np.sqrt(np.mean(e[late] ** 2)))  # noqa: E731
    assert rms(e_off) > 0.3  # 1.2 µm of 50 Hz yield, a few ticks late: most of it stays
    assert rms(e_on) < 0.5 * rms(e_off)
    assert np.abs(ctrl.fc.weights).sum() > 0.0


def test_a_load_step_does_not_pass_through_the_canceller(loaded_models):
    """A step is the compliance's (the canceller's slow part jumps with it): after weights learned
    on a periodic load, a 100 N step still settles, and its estimate reads the step."""
    _, with_load, _ = loaded_models
    load = lambda k: (100.0 if k >= 6000 else 50.0) + 10.0 * np.sin(2 * np.pi * 50.0 * k * PERIOD)  # noqa: E731
    e, fest, applied, _ = run_load(with_load, load, n=9000)
    settled = slice(6300, 9000)
    assert float(np.sqrt(np.mean(e[settled] ** 2))) < 0.5
    assert np.mean(fest[settled]) == pytest.approx(100.0, abs=5.0)
    assert np.max(np.abs(e[6030:6300])) < 1.5


def test_the_load_models_current_lags_as_the_lock_in_and_the_loop_feeds_it_so(loaded_models):
    """R and θ show the rod SENSE_DELAY ticks late; the fit pairs them with the current of then
    (force.delayed), the file keeps that lag, and the controller's per-tick ring feeds the model
    the same delayed current."""
    from ssgmt_rt.control.force import delayed

    models, _, lm0 = loaded_models
    assert lm0.current_delay_ticks == 0.0  # LoadCalCfg.current_lag off by default
    level = models.levels[0]
    lm = fit_load_model(record(level), level, replace(CFG, current_lag=True), PERIOD, SENSE_DELAY)
    assert lm.current_delay_ticks == pytest.approx(SENSE_DELAY)
    assert LoadModel.from_dict(lm.to_dict()).current_delay_ticks == lm.current_delay_ticks
    v = np.array([0.0, 1.0, 3.0, 6.0])
    assert delayed(v, 1.25).tolist() == [0.0, 0.0, 0.75, 2.5]
    currents = 0.5 + 0.3 * np.sin(np.arange(50) * 0.7)
    for model in (lm, replace(lm, current_delay_ticks=1.25)):
        ctrl = CompositeController.from_models(
            attach_load_models(models, [(models.levels[0].temperature_c, model)]), PERIOD, mode="hybrid"
        )
        seen = []

        class Recording:
            compliance = model.compliance

            def step(self, x, seen=seen, model=model):
                seen.append(x[2])
                return model.step(x)

        ctrl._loads = [Recording()]
        ctrl.set_trajectory({"kind": "hold", "value_um": 40.0})
        plant = LoadedStandin()
        for c in currents:
            ctrl.step(replace(plant.step(), current_a=float(c)), plant.t)
        assert np.allclose(seen, delayed(currents, model.current_delay_ticks), rtol=0, atol=1e-15)


def test_the_force_measurement_passes_a_periodic_load_and_settles_on_a_step(loaded_models):
    """last_force_n, the load as a measurement: slow (the estimate's noise) but its line enhancer
    passes the predictable periodic part; with the enhancer off, a 50 Hz part is lost."""
    _, with_load, _ = loaded_models
    periodic = lambda k: 100.0 + 20.0 * np.sin(2 * np.pi * 50.0 * k * PERIOD)  # noqa: E731
    late = slice(6000, 8000)

    def err(**kw):
        _, fest, load, _ = run_load(with_load, periodic, **kw)
        lag = np.roll(load, SENSE_DELAY)
        return float(np.sqrt(np.mean((fest - lag)[late] ** 2)))

    with_ale, without = err(), err(mu_ale=0.0)
    assert without > 10.0  # 20 N at 50 Hz through a 40 ms filter: ~14 N RMS lost
    assert with_ale < 0.5 * without
    step = lambda k: 100.0  # noqa: E731
    _, fest, _, _ = run_load(with_load, step, n=4000)
    assert np.max(np.abs(fest[3150:4000] - 100.0)) < 5.0  # settled 150 ms after the step


def test_the_canceller_starts_again_when_its_output_passes_its_bound(loaded_models):
    """force_cancel_limit_um: an output beyond it is not a load's (an estimate moving with the loop's
    own current can make the canceller chase itself): the weights go back to zero, the output is
    bounded and the loop holds."""
    _, with_load, _ = loaded_models
    periodic = lambda k: 100.0 + 20.0 * np.sin(2 * np.pi * 50.0 * k * PERIOD)  # noqa: E731
    plant = LoadedStandin()
    ctrl = CompositeController.from_models(with_load, PERIOD, mode="hybrid", force_cancel_limit_um=0.3)
    ctrl.set_trajectory(SINE)
    outs = []
    for k in range(6000):
        plant.load_n = periodic(k) if k >= 1000 else 0.0
        plant.current = ctrl.step(plant.step(), plant.t)
        outs.append(ctrl.last_force_cancel_um)
    assert ctrl.cancel_resets > 0
    assert max(abs(v) for v in outs) <= 0.3
    assert abs(ctrl.last_desired_um - plant.y) < 3.0
