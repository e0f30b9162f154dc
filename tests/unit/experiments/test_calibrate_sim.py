"""A single-temperature calibration on the simulated rig and closed-loop tracking with it (slow:
~1 min; run with -m slow). The three-temperature bars and the Table 3 scenarios: test_scenarios.py.

Static PI fit RRMS ≤ 1 % (forward and inverse), dynamic (Hammerstein) model RRMS ≤ 1.5 % at
0.5-10 Hz, and, in closed loop on self-sensing only, the 3 Hz / 20 µm sine on a 40 µm offset within
RRMS and NRMSE_pp ≤ 1 %.
"""

import pytest

from ssgmt_rt.experiments.calibrate.config import CalibrationConfig
from ssgmt_rt.experiments.calibrate.runner import run_calibration, sim_chamber
from ssgmt_rt.config import default_config_path, load_section, read_yaml

pytestmark = pytest.mark.slow


def sim_rig(**overrides):
    from drivers.sim.rig import SimRig

    section = dict(read_yaml(default_config_path())["rig"])
    section.pop("driver", None)
    section.update(overrides)
    return SimRig.from_config(section, "rig")


@pytest.fixture(scope="module")
def calibration():
    rig = sim_rig()
    cfg = load_section(CalibrationConfig, {"temperatures_c": [22.0]}, "calibration")
    return run_calibration(rig, cfg, chamber=sim_chamber(rig), rig_name="sim")


def test_static_and_dynamic_model_bars(calibration):
    models, _ = calibration
    fit = models.levels[0].fit
    assert fit["static_forward"]["rrms_pct"] <= 1.0
    assert fit["static_inverse"]["rrms_pct"] <= 1.0
    for f_hz, v in fit["dynamic_model"].items():
        assert v["rrms_pct"] <= 1.5, f_hz
    fr = fit["frequency_response"]
    assert -1.0 < fr["ref_gain_db_min"] and fr["ref_gain_db_max"] < 1.0  # flat to 100 Hz
    assert 1.0 < models.sensing_delay_ticks < 4.0


def test_hybrid_tracks_the_3hz_sine_on_self_sensing(calibration):
    """One calibrated temperature (a lab's single run): the within-level temperature slopes are in
    use. Scored by `ssgmt simulate`'s code, in the tared coordinate."""
    from ssgmt_rt.experiments.scenario import load_scenario
    from ssgmt_rt.experiments.simulate import run_scenario

    models, _ = calibration
    scenario = load_scenario(default_config_path("scenarios/sine3hz_22c.yaml"))
    m, _ = run_scenario(scenario, models=models)
    assert m["state_at_end"] == "running"
    assert m["rrms_pct"] <= 1.0
    assert m["nrmse_pp_pct"] <= 1.0
