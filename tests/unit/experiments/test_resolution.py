"""`ssgmt resolution`: self-sensing on a 45 nm open-loop staircase (paper Fig. 9, targets.md bar
"max error ≤ 10 nm with static lock-in settings").

The analysis functions are tested on synthetic data of known answer. On the simulated rig the
experiment runs once per module with static lock-in settings (4 steps, ~110 s simulated, ~10 s
wall) and once with the tracking filter (everything else equal): the bar holds for the first and
fails for the second, so the test has teeth. The paper's full 10-step staircase, and more seeds,
are ``slow``.
"""

from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np
import pytest
import scipy.integrate
import scipy.signal
import yaml

from drivers.sim.lockin import demod_sos
from drivers.sim.rig import SimRig
from ssgmt_rt.cli import main
from ssgmt_rt.config import ConfigError, default_config_path
from ssgmt_rt.experiments.resolution import (
    ResolutionConfig,
    enbw_hz,
    fit_local_polynomial,
    load_config,
    lockin_filter,
    plateau_stats,
    run_resolution,
    score_staircase,
    zero_field_current,
)

#: The rig's tracking filter (config/sim.yaml: 8th order, -3 dB at 175 Hz).
TRACKING = {"time_constant_s": 0.000273606, "order": 8}
#: The default-run variant: 4 steps (the full protocol has 10), 10 s averaged each (15), a 40 s
#: calibration (60 s).
SHORT = {"steps": 4, "average_s": 10.0, "calibration_cycles": 4}


# ------------------------------------------------------------------------------ pure analysis
@pytest.mark.parametrize("order", [1, 4, 8])
def test_enbw_is_the_integral_of_the_filter_power_gain(order):
    tc = 0.1
    f = np.linspace(0.0, 2000.0 / tc, 2_000_001)
    gain2 = (1.0 + (2 * np.pi * f * tc) ** 2) ** (-order)
    assert enbw_hz(tc, order) == pytest.approx(scipy.integrate.trapezoid(gain2, f), rel=1e-3)
    assert enbw_hz(0.1, 1) == pytest.approx(2.5)  # 1/(4 TC)


def test_lockin_filter_is_the_demodulator_filter_and_starts_at_rest():
    dt, tc, order = 1e-3, 0.05, 4
    rng = np.random.default_rng(0)
    x = 3.0 + np.cumsum(rng.standard_normal(3000))
    ref = scipy.signal.sosfilt(demod_sos(1.0 / dt, tc, order), x - x[0]) + x[0]
    np.testing.assert_allclose(lockin_filter(x, dt, tc, order), ref, rtol=0, atol=1e-9)
    np.testing.assert_allclose(lockin_filter(np.full(500, 7.0), dt, tc, order), 7.0)
    # a step settles as an order-n cascade: 1 % left after ~10 TC at order 4
    step = lockin_filter(np.r_[0.0, np.ones(2000)], dt, tc, order)
    assert 0.98 < step[round(10 * tc / dt)] < 0.995
    with pytest.raises(ValueError, match="order"):
        lockin_filter(x, dt, tc, 9)


def test_zero_field_current_is_the_mean_of_the_branch_minima():
    i0, coercive = -0.82, 0.02
    rng = np.random.default_rng(1)
    fall = np.linspace(0.0, -1.6, 4000)
    rise = fall[::-1]
    x_fall = 3e-4 * (fall - (i0 - coercive)) ** 2 + 10e-9 * rng.standard_normal(fall.size)
    x_rise = 3e-4 * (rise - (i0 + coercive)) ** 2 + 10e-9 * rng.standard_normal(rise.size)
    mean, f, r = zero_field_current(fall, x_fall, rise, x_rise, window_a=0.1)
    assert f == pytest.approx(i0 - coercive, abs=2e-3)
    assert r == pytest.approx(i0 + coercive, abs=2e-3)
    assert mean == pytest.approx(i0, abs=1e-3)
    # a sweep that never reaches zero field has no minimum inside: refused, not guessed
    with pytest.raises(ValueError):
        zero_field_current(fall[:1000], x_fall[:1000], rise[-1000:], x_rise[-1000:])


def test_fit_local_polynomial_recovers_a_known_map():
    rng = np.random.default_rng(2)
    u = np.column_stack([0.3 + 1e-4 * rng.standard_normal(5000), 0.15 + 5e-5 * rng.standard_normal(5000)])
    s = (u - u.mean(0)) / u.std(0)
    y = 1e-6 + 2e-8 * s[:, 0] - 3e-8 * s[:, 1] + 5e-9 * s[:, 0] ** 2
    quad = fit_local_polynomial(u, y, 2, ("x", "y"))
    np.testing.assert_allclose(quad.predict(u), y, atol=1e-15)
    np.testing.assert_allclose(quad.gradient(), [2e-8 / u[:, 0].std(), -3e-8 / u[:, 1].std()], rtol=1e-6)
    lin = fit_local_polynomial(u, y, 1, ("x", "y"))
    assert np.std(lin.predict(u) - y) > 1e-9  # the curvature is not linear
    with pytest.raises(ValueError, match="does not vary"):
        fit_local_polynomial(np.column_stack([u[:, 0], np.ones(5000)]), y)
    with pytest.raises(ValueError, match="finite"):
        fit_local_polynomial(np.r_[u[:-1, 0], np.nan], y)


def test_plateau_standard_error_counts_correlated_samples():
    rng = np.random.default_rng(3)
    white = rng.standard_normal(20000)
    st = plateau_stats(white, batches=20)
    assert st["std"] == pytest.approx(1.0, rel=0.03)
    assert 0.6 < st["se"] / (1.0 / math.sqrt(white.size)) < 1.5
    # low-passed (as the lock-in output is): far fewer independent samples than std/sqrt(N) says
    slow = lockin_filter(white, 1e-3, 0.1, 4)
    st = plateau_stats(slow, batches=20)
    assert st["se"] > 3.0 * st["std"] / math.sqrt(slow.size)


def _levels(n=6, step=45e-9, sensed_noise=2e-9, offsets=None, sensed_step=None, seed=4):
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n):
        true = 18e-6 + k * step
        s_true = 18e-6 + k * (step if sensed_step is None else sensed_step)
        off = 0.0 if offsets is None else offsets[k]
        out.append(
            {
                "laser_m": true + 10e-9 * rng.standard_normal(5000),
                "sensed_m": s_true + off + sensed_noise * rng.standard_normal(5000),
                "true_m": np.full(5000, true),
            }
        )
    return out


def test_score_staircase_passes_a_clean_staircase_and_fails_each_fault():
    kw = {"step_nm": 45.0, "resolve_snr": 3.0, "max_error_nm": 10.0}
    good = score_staircase(_levels(), **kw)
    assert good["summary"]["passes"] and good["summary"]["all_resolved"]
    assert good["summary"]["max_abs_err_nm"] < 1.0
    assert [s["laser_nm"] for s in good["steps"]] == pytest.approx([45.0] * 5, abs=1.0)
    assert good["plateaus"][0]["laser_nm"] == 0.0
    # one level 12 nm off: the bar fails, every step still resolved
    off = score_staircase(_levels(offsets=[0, 0, 12e-9, 0, 0, 0]), **kw)
    assert not off["summary"]["passes"] and off["summary"]["all_resolved"]
    assert off["summary"]["max_abs_err_nm"] == pytest.approx(12.0, abs=0.5)
    # a trace as noisy as the tracking filter's: the plateau means are fine, the steps are not
    # visible in the self-sensed signal
    noisy = score_staircase(_levels(sensed_noise=30e-9), **kw)
    assert noisy["summary"]["max_abs_err_nm"] < 10.0
    assert noisy["summary"]["resolved_steps"] == 0 and not noisy["summary"]["passes"]
    # self-sensed steps of 20 nm for 45 nm laser steps: not a faithful reading of the step
    small = score_staircase(_levels(sensed_step=20e-9), **kw)
    assert not small["summary"]["all_resolved"]
    with pytest.raises(ValueError):
        score_staircase(_levels(n=1), **kw)


# ------------------------------------------------------------------------------- configuration
def test_config_errors_name_the_key():
    with pytest.raises(ConfigError, match=r"resolution\.colour"):
        load_config({"colour": 1})
    with pytest.raises(ConfigError, match=r"resolution\.settle_s"):
        load_config({"lockin": {"time_constant_s": 1.0}, "settle_s": 2.0})
    with pytest.raises(ConfigError, match=r"resolution\.inputs"):
        load_config({"inputs": "theta"})
    with pytest.raises(ConfigError, match=r"resolution\.lockin\.order"):
        load_config({"lockin": {"order": 9}})
    with pytest.raises(ConfigError, match=r"resolution\.degree"):
        load_config({"degree": 3})
    assert load_config(None) == ResolutionConfig()


class _NoLaserRig(SimRig):
    def capabilities(self):
        return replace(super().capabilities(), has_reference_displacement=False)


def test_needs_a_laser_and_a_lockin():
    rig = _NoLaserRig(SimRig.from_file().config)
    rig.open(1e-3)
    with pytest.raises(ConfigError, match="reference displacement"):
        run_resolution(rig)
    rig = SimRig.from_file()
    rig.open(1e-3)
    rig.lockin = None
    with pytest.raises(ConfigError, match="rig.lockin"):
        run_resolution(rig)


# ------------------------------------------------------------------------ on the simulated rig
def _open_rig(seed=1):
    rig = SimRig.from_file(seed=seed)
    rig.open(1e-3)
    rig.enable_output(True)
    rig.settle_thermal()
    return rig


@pytest.fixture(scope="module")
def static_run():
    rig = _open_rig()
    before = rig.lockin.settings()
    result = run_resolution(rig, load_config(SHORT))
    return result, rig, before


@pytest.fixture(scope="module")
def tracking_run(static_run):
    """Everything as in static_run (same unit, same operating current) but the tracking filter."""
    rig = _open_rig()
    cfg = load_config(
        {**SHORT, "lockin": TRACKING, "operating_current_a": static_run[0]["operating_point"]["current_a"]}
    )
    return run_resolution(rig, cfg)


def test_static_settings_meet_the_10_nm_bar_and_resolve_every_step(static_run):
    res = static_run[0]
    sm = res["summary"]
    assert res["lockin"]["time_constant_s"] == 0.1 and res["lockin"]["order"] == 4
    assert sm["levels"] == 5 and sm["steps"] == 4
    assert sm["max_abs_err_nm"] <= 10.0, res["staircase"]["plateaus"]
    assert sm["all_resolved"], res["staircase"]["steps"]
    assert sm["passes"]
    # against the simulated truth too (the laser itself has 10 nm RMS noise, averaged out)
    assert sm["max_abs_err_true_nm"] <= 10.0
    # the steps are what was asked: 45 nm by the laser, sized from the measured gain
    for s in res["staircase"]["steps"]:
        assert s["laser_nm"] == pytest.approx(45.0, abs=5.0)
        assert s["true_nm"] == pytest.approx(45.0, abs=5.0)
        assert s["snr"] >= 3.0


def test_tracking_filter_fails_the_same_test(tracking_run, static_run):
    sm = tracking_run["summary"]
    assert not sm["passes"]
    assert sm["resolved_steps"] < sm["steps"]
    # the self-sensed trace is several times noisier than with the static filter
    assert sm["sensed_noise_nm"] > 3.0 * static_run[0]["summary"]["sensed_noise_nm"]
    # and the calibration map fitted on such noisy inputs is compressed: the bar fails as well
    assert sm["max_abs_err_nm"] > 10.0


def test_operating_point_found_from_the_laser_is_20_kam(static_run):
    res, rig, _ = static_run
    op = res["operating_point"]
    assert op["found_by"].startswith("zero-field search")
    # checked against the plant (the experiment never reads it): within 60 A/m of 20 kA/m
    assert op["current_a"] == pytest.approx(rig.plant.current_for_field_a(20e3), abs=2e-3)
    assert op["zero_field_current_a"] == pytest.approx(rig.plant.current_for_field_a(0.0), abs=2e-3)
    f, r = op["branch_minima_a"]
    assert f < op["zero_field_current_a"] < r  # falling minimum at -Hc, rising at +Hc


def test_calibration_uses_x_and_y_and_beats_r_alone(static_run):
    res = static_run[0]
    cal = res["calibration"]
    assert cal["inputs"] == ["x", "y"] and cal["degree"] == 2
    # the phase moves with the displacement too: |dZ/dx| above dR/dx
    assert cal["sensitivity_uv_per_nm"] > 1.2 * cal["r_sensitivity_uv_per_nm"]
    assert cal["span_nm"] > res["summary"]["steps"] * 45.0
    # the laser delayed as the lock-in output is: the residual is the input noise (~9 nm RMS at
    # this filter), with no gap between the rising and falling sweeps (without the matched
    # filter: ~33 nm RMS and a ~50 nm gap)
    assert cal["residual_rms_nm"] < 12.0
    assert abs(cal["branch_offset_nm"]) < 6.0
    r_only = [a for a in res["alternatives"] if a["inputs"] == ["r"] and a["degree"] == 2][0]
    assert r_only["sensed_noise_nm"] > res["summary"]["sensed_noise_nm"]


def test_rig_left_as_found(static_run):
    res, rig, before = static_run
    assert rig.lockin.settings() == before
    assert rig.amplifier.current_a == pytest.approx(0.0, abs=1e-3)
    assert res["simulated_s"] > 0 and res["rig"] == "sim"


def _config_file(tmp_path, section):
    data = yaml.safe_load(default_config_path().read_text())
    data["resolution"] = section
    path = tmp_path / "res.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def test_cli_json_and_plot(tmp_path, capsys):
    # a tiny protocol: the command's plumbing, not the bar
    path = _config_file(
        tmp_path,
        {
            "operating_current_a": -0.137,
            "steps": 1,
            "average_s": 0.5,
            "calibration_cycles": 1,
            "calibration_period_s": 2.0,
        },
    )
    png = tmp_path / "stair.png"
    assert main(["resolution", "--config", str(path), "--json", "-q", "--plot", str(png)]) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out["summary"]) >= {
        "max_abs_err_nm",
        "rms_err_nm",
        "max_abs_err_true_nm",
        "all_resolved",
        "passes",
    }
    assert len(out["staircase"]["plateaus"]) == 2 and "trace" not in out
    assert out["config"]["steps"] == 1
    assert png.stat().st_size > 10_000


def test_cli_text_report(tmp_path, capsys):
    path = _config_file(
        tmp_path,
        {
            "operating_current_a": -0.137,
            "steps": 1,
            "average_s": 0.5,
            "calibration_cycles": 1,
            "calibration_period_s": 2.0,
        },
    )
    assert main(["resolution", "--config", str(path), "-q"]) == 0
    text = capsys.readouterr().out
    assert "sensed vs laser: max |err|" in text and "steps resolved" in text


@pytest.mark.parametrize(
    "section, key",
    [
        ({"stepz": 3}, "resolution.stepz"),
        ([1, 2], "resolution: must be a mapping"),
        ({"lockin": {"order": 0}}, "resolution.lockin.order"),
    ],
)
def test_cli_bad_config_is_one_line_naming_the_key(tmp_path, capsys, section, key):
    path = _config_file(tmp_path, section)
    assert main(["resolution", "--config", str(path)]) == 2
    err = capsys.readouterr().err
    assert key in err and "Traceback" not in err and len(err.strip().splitlines()) == 1


# ------------------------------------------------------------------------------------ slow
@pytest.mark.slow
@pytest.mark.parametrize("seed", [1, 2, 3])
def test_paper_staircase_10_steps(seed):
    """The full protocol (10 steps of 45 nm, 10 s averaged each): ~170 s simulated per seed."""
    rig = _open_rig(seed)
    res = run_resolution(rig, ResolutionConfig())
    sm = res["summary"]
    assert sm["steps"] == 10
    assert sm["passes"], (sm, [p["error_nm"] for p in res["staircase"]["plateaus"]])
    assert sm["max_abs_err_true_nm"] <= 10.0
