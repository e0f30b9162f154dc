"""`ssgmt characterize`: the paper's targets (spec/physics.md) on the simulated rig.

The experiments run once per module (``result``, ~80 s simulated); the analysis functions are also
tested on synthetic data of known answer.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from ssgmt_rt.experiments import characterize as ch
from ssgmt_rt.cli import main


@pytest.fixture(scope="module")
def result():
    return ch.characterize(None, progress=lambda msg: None)


def at(sweep, h_kam, key):
    return sweep[key][sweep["h_a_kam"].index(h_kam)]


# --------------------------------------------------------------------------- the targets
def test_sweep_displacement_13_6_to_95_6_um(result):
    sw = result["sweep_950hz"]
    assert at(sw, 17.0, "displacement_um") == pytest.approx(13.6, rel=0.05)
    assert at(sw, 100.0, "displacement_um") == pytest.approx(95.6, rel=0.05)


def test_sweep_r_345_6_to_185_7_mv_falling_monotonically(result):
    sw = result["sweep_950hz"]
    assert at(sw, 17.0, "r_mv") == pytest.approx(345.6, rel=0.05)
    assert at(sw, 100.0, "r_mv") == pytest.approx(185.7, rel=0.05)
    i0, i1 = sw["h_a_kam"].index(17.0), sw["h_a_kam"].index(100.0)
    r = np.asarray(sw["r_mv"][i0 : i1 + 1])
    x = np.asarray(sw["displacement_um"][i0 : i1 + 1])
    assert np.all(np.diff(r) < 0) and np.all(np.diff(x) > 0)
    assert sw["sensitivity_mv_per_um"] == pytest.approx(1.95, rel=0.05)


def test_r_vs_displacement_most_monotonic_at_950hz(result):
    sw = result["sweep_950hz"]
    assert sw["most_monotonic_hz"] == 950.0
    spans = sw["monotonic_span_um"]
    assert spans["950"] > max(v for f, v in spans.items() if f != "950")


def test_resonance_falls_then_rises_with_minimum_near_20kam_at_950hz(result):
    rs = result["resonance"]
    f = np.asarray(rs["f_sr_hz"])
    k = int(np.argmin(f))
    assert 15.0 <= rs["h_a_kam"][k] <= 25.0
    assert rs["min_f_sr_hz"] == pytest.approx(950.0, abs=25.0)
    assert f[0] > f[k] + 20 and f[-1] > f[k] + 100  # falls, then rises
    assert all(rs["inside_sweep"][: k + 3])


def test_45nm_staircase_resolved_by_the_laser(result):
    st = result["staircase"]
    assert st["step_nm"] == 45
    assert st["resolved"] is True
    steps = np.asarray(st["laser_step_nm"])
    assert len(steps) == ch.STAIRCASE_STEPS
    assert np.all(np.abs(steps - 45.0) < 10.0)
    assert np.all(steps > 2 * st["laser_noise_nm"])


def test_flat_response_to_100hz_at_22_40_70c(result):
    bw = result["bandwidth"]
    assert bw["temperature_c"] == [22.0, 40.0, 70.0]
    assert all(f >= 100.0 for f in bw["flat_to_hz"])
    assert all(f >= 100.0 for f in bw["sensed_flat_to_hz"])
    assert bw["dc_gain_um_per_a"][2] < bw["dc_gain_um_per_a"][0]  # weaker when hot


def test_loop_width_grows_with_frequency(result):
    lw = result["loop_width"]
    assert lw["frequency_hz"] == [0.5, 1.0, 5.0, 10.0]
    w = np.asarray(lw["width_um"])
    assert np.all(np.diff(w) > 0)
    assert w[-1] > 2 * w[0]
    assert lw["laser_width_um"][0] > 0.3  # the rod is hysteretic


def test_stroke_at_least_95um(result):
    assert result["stroke"]["displacement_um"] >= 95.0


def test_no_lockin_overload_during_the_experiments(result):
    for name in ("sweep_950hz", "resonance", "staircase", "bandwidth", "loop_width"):
        assert result[name]["lockin_overload_samples"] == 0, name


# ------------------------------------------------------------------------------ the command
def test_cli_json_is_one_object_with_the_required_keys(result, monkeypatch, capsys, tmp_path):
    monkeypatch.setattr(ch, "characterize", lambda config_path=None: result)
    assert main(["characterize", "--json", "--plot", str(tmp_path)]) == 0
    out = capsys.readouterr()
    obj = json.loads(out.out)
    assert {"h_a_kam", "displacement_um", "r_mv"} <= set(obj["sweep_950hz"])
    assert {"h_a_kam", "f_sr_hz"} <= set(obj["resonance"])
    assert {"step_nm", "laser_step_nm", "resolved"} <= set(obj["staircase"])
    assert {"temperature_c", "flat_to_hz"} <= set(obj["bandwidth"])
    assert {"frequency_hz", "width_um"} <= set(obj["loop_width"])
    assert 17.0 in obj["sweep_950hz"]["h_a_kam"] and 100.0 in obj["sweep_950hz"]["h_a_kam"]
    for name in ("fig07_resonance", "fig08_sweep", "fig09_staircase", "fig10_bandwidth", "fig12_loops"):
        png = tmp_path / f"{name}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "wrote" in out.err


def test_cli_text_report(result, monkeypatch, capsys):
    monkeypatch.setattr(ch, "characterize", lambda config_path=None: result)
    assert main(["characterize"]) == 0
    text = capsys.readouterr().out
    assert "Fig. 8" in text and "13.6 -> 95.6 um" in text and "Stroke" in text


def test_cli_bad_config_names_the_key(tmp_path, capsys):
    bad = tmp_path / "bad.yaml"
    bad.write_text("rig:\n  driver: sim\n  plant:\n    ja:\n      k_am: -4\n")
    assert main(["characterize", "--config", str(bad)]) == 2
    assert "rig.plant.ja.k_am" in capsys.readouterr().err


# --------------------------------------------------------------------- analysis functions
def test_peak_frequency_refines_a_parabola():
    f = np.arange(750.0, 1251.0, 10.0)
    r = 1.0 - ((f - 953.3) / 200.0) ** 2
    fp, inside = ch.peak_frequency(f, r)
    assert inside and fp == pytest.approx(953.3, abs=1e-6)
    assert ch.peak_frequency(f, f) == (1250.0, False)


def test_fir_fit_recovers_a_known_filter():
    rng = np.random.default_rng(0)
    h = np.r_[0.5, 0.3, 0.1, np.zeros(17)]
    u = rng.standard_normal(5000)
    y = np.convolve(u, h)[:5000]
    np.testing.assert_allclose(ch.fir_fit(u, y), h, atol=1e-5)  # detrending costs a little


def test_flat_to_hz_finds_the_first_3db_departure():
    f = np.logspace(-1, 2, 31)
    g = 1.0 / np.sqrt(1.0 + (f / 20.0) ** 2)  # -3 dB at 20 Hz
    flat = ch.flat_to_hz(f, g)
    assert 15.0 < flat <= 20.0
    assert ch.flat_to_hz(f, np.ones_like(f)) == 100.0


def test_loop_width_of_a_known_loop():
    t = np.linspace(0, 2 * math.pi, 2001)[:-1]
    i = np.cos(t)
    x = 3.0 * np.cos(t) + 0.5 * np.sin(t)  # width 2 * 0.5 at the middle
    assert ch.loop_width(i, x) == pytest.approx(1.0, rel=1e-3)
    assert ch.loop_width(i, 3.0 * i) == pytest.approx(0.0, abs=1e-9)


def test_monotonic_span():
    x = [0, 1, 2, 3, 4, 5]
    assert ch.monotonic_span(x, [5, 6, 4, 3, 2, 3]) == 3
    assert ch.monotonic_span(x, [6, 5, 4, 3, 2, 1]) == 5
