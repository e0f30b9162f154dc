"""The accuracy bars of targets.md on the simulated rig, through `ssgmt simulate`'s code.

Slow (``-m slow``, CI runs them): one calibration of the nominal unit at 22, 40, 70 °C per session
(a temporary cache), reused by every scenario; the ±10 % spread unit's own calibration. Bars: every
Table 3 row (sine 2 and 3 Hz, sweep 0.1–5 Hz; 22, 40, 70 °C) in hybrid mode within RRMS ≤ 1 % and
NRMSE_pp ≤ 1 %; between calibrated temperatures and on the spread unit RRMS ≤ 2 %; static PI fits
≤ 1 % and the dynamic model ≤ 1.5 % at 0.5–10 Hz at every temperature.

Default run: ``ssgmt simulate`` as a user types it (a subprocess, ``--json``) on a config whose
``calibration:`` section shortens the experiments.
"""

import json
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from ssgmt_rt.config import default_config_path, read_yaml
from ssgmt_rt.experiments.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[2]
SCENARIOS = ROOT / "config" / "scenarios"
TABLE3 = [
    "sine2hz_22c",
    "sine2hz_40c",
    "sine2hz_70c",
    "sine3hz_22c",
    "sine3hz_40c",
    "sine3hz_70c",
    "sweep_22c",
    "sweep_40c",
    "sweep_70c",
]
REPORT_KEYS = {
    "rms_um",
    "rrms_pct",
    "nrmse_pp_pct",
    "max_abs_err_um",
    "sensed_rms_err_um",
    "sensed_rms_err_aligned_um",
    "mode",
    "temperature_c",
    "duration_s",
    "sim_speed_x",
}


def _calibrate(tmp_path_factory, seed, variation):
    from ssgmt_rt.experiments.simulate import auto_calibration

    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("SSGMT_CACHE_DIR", str(tmp_path_factory.mktemp("cal")))
        path = default_config_path("sim.yaml")
        models, _, cached = auto_calibration(read_yaml(path), path, seed=seed, variation=variation)
    assert not cached
    return models


@pytest.fixture(scope="session")
def nominal_models(tmp_path_factory):
    return _calibrate(tmp_path_factory, seed=1, variation=0.0)


def simulate(name, models):
    from ssgmt_rt.experiments.simulate import run_scenario

    scenario = load_scenario(SCENARIOS / f"{name}.yaml")
    report, _ = run_scenario(scenario, models=models)
    assert report["state_at_end"] == "running", report.get("fault")
    return report


@pytest.mark.slow
def test_calibration_bars_at_every_temperature(nominal_models):
    models = nominal_models
    assert [round(lv.ambient_c) for lv in models.levels] == [22, 40, 70]
    for lv in models.levels:
        fit, t = lv.fit, lv.ambient_c
        assert fit["static_forward"]["rrms_pct"] <= 1.0, t
        assert fit["static_inverse"]["rrms_pct"] <= 1.0, t
        dyn = fit["dynamic_model"]
        assert sorted(float(f) for f in dyn) == [0.5, 1.0, 5.0, 10.0]
        for f_hz, v in dyn.items():
            assert v["rrms_pct"] <= 1.5, (t, f_hz)
        fr = fit["frequency_response"]
        assert -1.0 < fr["ref_gain_db_min"] and fr["ref_gain_db_max"] < 1.0, t  # flat to 100 Hz
        # the tare: zeroed at the rest state at the start and the end; the rod warmed in between and
        # its rest position moved with it (thermal expansion plus the magnetic part, ≈ −0.6 µm/°C)
        tare = fit["tare"]
        assert tare["end"]["temperature_c"] > tare["temperature_c"] + 0.3, t
        assert -0.9 < tare["zero_slope_um_per_c"] < -0.3, t
    zeros = [lv.fit["tare"]["ref_zero_um"] for lv in models.levels]
    assert zeros[0] > zeros[1] > zeros[2] and zeros[0] - zeros[2] > 20  # ≈ −25 µm from 22 to 70 °C
    assert 1.0 < models.sensing_delay_ticks < 4.0


@pytest.mark.slow
@pytest.mark.parametrize("name", TABLE3)
def test_table3_row_in_hybrid_mode(name, nominal_models):
    r = simulate(name, nominal_models)
    assert r["mode"] == "hybrid"
    assert r["rrms_pct"] <= 1.0, r
    assert r["nrmse_pp_pct"] <= 1.0, r
    # the self-sensing, apart from its calibrated lag, is far better than the tracking bar
    assert r["sensed_rms_err_aligned_um"] < 0.5 * r["sensed_rms_err_um"]


@pytest.mark.slow
def test_between_calibrated_temperatures(nominal_models):
    r = simulate("sine3hz_31c_between", nominal_models)
    assert r["temperature_c"] == 31
    assert r["rrms_pct"] <= 2.0, r


@pytest.mark.slow
def test_unit_with_ten_percent_spread(tmp_path_factory):
    scenario = load_scenario(SCENARIOS / "sine3hz_22c_spread10.yaml")
    assert scenario.rig.variation == pytest.approx(0.1)
    models = _calibrate(tmp_path_factory, seed=scenario.rig.seed, variation=scenario.rig.variation)
    r = simulate("sine3hz_22c_spread10", models)
    assert r["rrms_pct"] <= 2.0, r


# ------------------------------------------------------------------------------ the default run
QUICK_CALIBRATION = {
    "temperatures_c": [22.0],
    "settle_s": 0.2,
    "max_centres": 400,
    "quasi_static": {
        "frequency_hz": 0.5,
        "major_loops": 1,
        "minor_centres": [0.3, 0.6],
        "minor_amplitudes": [0.2],
        "minor_frequency_hz": 1.0,
        "minor_loops": 1,
    },
    "static": {"frequency_hz": 0.5, "periods": 1},
    "frequency_response": {"duration_s": 4.0, "sensing_duration_s": 4.0},
    "validation": {"frequencies_hz": [1.0, 5.0], "min_duration_s": 1.0},
}


def _ssgmt():
    exe = shutil.which("ssgmt")
    return [exe] if exe else [sys.executable, "-m", "ssgmt_rt"]


def test_ssgmt_simulate_as_a_user_types_it(tmp_path):
    config = read_yaml(default_config_path("sim.yaml"))
    config["calibration"] = QUICK_CALIBRATION
    cfg = tmp_path / "quick.yaml"
    cfg.write_text(yaml.safe_dump(config))
    scen = tmp_path / "short.yaml"
    scen.write_text(
        "rig: {temperature_c: 22, seed: 3, variation: 0.0}\nloop_hz: 1000\nmode: hybrid\n"
        "calibration: auto\n"
        "trajectory: {kind: sine, amplitude_um: 20, frequency_hz: 3, offset_um: 40}\n"
        "duration_s: 4\nscore_after_s: 2\n"
    )
    env = {**os.environ, "SSGMT_CACHE_DIR": str(tmp_path / "cache")}
    p = subprocess.run(
        _ssgmt() + ["simulate", str(scen), "--config", str(cfg), "--json"],
        capture_output=True,
        text=True,
        env=env,
        timeout=600,
        cwd=tmp_path,
    )
    assert p.returncode == 0, p.stderr[-2000:]
    report = json.loads(p.stdout)
    assert REPORT_KEYS <= set(report)
    assert report["mode"] == "hybrid" and report["temperature_c"] == 22 and report["duration_s"] == 4
    assert report["calibration"]["cached"] is False and Path(report["calibration"]["path"]).exists()
    assert report["state_at_end"] == "running"
    assert math.isfinite(report["rrms_pct"]) and report["rrms_pct"] < 5.0
    assert report["nrmse_pp_pct"] < 5.0 and report["max_abs_err_um"] < 5.0
    # the self-sensing lags the truth by ~2 ticks: aligned, its error is smaller
    assert report["sensed_rms_err_aligned_um"] < report["sensed_rms_err_um"]
    assert report["sim_speed_x"] > 0
    # scored in the tared coordinate: the truth's zero is the rest position at 22 °C
    tare = report["tare"]
    assert tare["rest"]["current_a"] == -0.45 and np.isfinite(tare["zero_um"])
    assert "progress" not in p.stdout and "simulate:" in p.stderr  # progress on stderr only
