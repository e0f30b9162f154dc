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
