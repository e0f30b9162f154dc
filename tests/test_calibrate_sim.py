"""Calibration and closed-loop tracking on the simulated rig (slow: ~1-2 min; run with -m slow).

The bars of targets.md that belong to the control core: static PI fit RRMS ≤ 1 % (forward and
inverse), dynamic (Hammerstein) model RRMS ≤ 1.5 % at 0.5-10 Hz, and, in closed loop on
self-sensing only, the 3 Hz / 20 µm sine on a 40 µm offset within RRMS and NRMSE_pp ≤ 1 %.
"""

import numpy as np
import pytest

from ssgmt_rt.calibrate import CalibrationConfig, run_calibration, sim_chamber
from ssgmt_rt.config import default_config_path, load_section, read_yaml
from ssgmt_rt.control.composite import CompositeController
from ssgmt_rt.loop import Loop, SimClock
from ssgmt_rt.metrics import tracking_metrics

pytestmark = pytest.mark.slow

PERIOD = 1e-3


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
    assert -1.0 < fr["ref_gain_db_min"] and fr["ref_gain_db_max"] < 1.0      # flat to 100 Hz
    assert 1.0 < models.sensing_delay_ticks < 4.0


def track(models, mode, ambient_c=22.0, seconds=8.0):
    rig = sim_rig(ambient_c=ambient_c)
    caps = rig.open(PERIOD)
    rig.settle_thermal()
    ctrl = CompositeController.from_models(models, PERIOD, mode=mode,
                                           rig_current_limit_a=caps.current_limit_a)
    rig.enable_output(True)
    n_settle, n = 500, int(seconds / PERIOD)
    rec = np.full((n_settle + n, 3), np.nan)
    k_now = {"k": 0}

    def tick(sample, t_s):
        if k_now["k"] == n_settle:
            ctrl.set_trajectory({"kind": "sine", "amplitude_um": 20, "frequency_hz": 3, "offset_um": 40})
        k_now["k"] += 1
        return ctrl.step(sample, t_s)

    def observe(k, t_s, sample, u, late, compute):
        rec[k] = (ctrl.last_desired_um, rig.true_displacement_m() * 1e6, ctrl.last_sensed_um)

    Loop(rig, tick, SimClock(), PERIOD, observer=observe).run(n_settle + n)
    rig.close()
    win = slice(n_settle + 3000, None)
    return tracking_metrics(rec[win, 0], rec[win, 1])


def test_hybrid_tracks_the_3hz_sine_on_self_sensing(calibration):
    models, _ = calibration
    m = track(models, "hybrid")
    assert m["rrms_pct"] <= 1.0
    assert m["nrmse_pp_pct"] <= 1.0
