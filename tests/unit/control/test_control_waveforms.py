"""The calibration's excitation waveforms and the band-limited noise the supervisor also uses."""

from types import SimpleNamespace as NS

import numpy as np
import pytest

from ssgmt_rt.control.waveforms import band_limited_noise, quasi_static_waveform, ramp_to, static_waveform

PERIOD = 1e-3


def test_band_limited_noise_has_its_rms_and_no_power_outside_the_band():
    x = band_limited_noise(20_000, PERIOD, 0.1, 20.0, 3.0, np.random.default_rng(0))
    assert x.std() == pytest.approx(3.0)
    power = np.abs(np.fft.rfft(x)) ** 2
    f = np.fft.rfftfreq(x.size, PERIOD)
    assert power[(f < 0.1) | (f > 20.0)].sum() < 1e-12 * power.sum()
    same = band_limited_noise(20_000, PERIOD, 0.1, 20.0, 3.0, np.random.default_rng(0))
    assert np.array_equal(x, same)  # the seed decides it (calibrations repeat)


def test_quasi_static_programme_stays_in_the_range_and_returns_to_the_bottom():
    q = NS(
        current_min_a=-0.45,
        current_max_a=2.65,
        frequency_hz=0.2,
        major_loops=2,
        minor_centres=[0.3, 0.6],
        minor_amplitudes=[0.25, 0.12],
        minor_frequency_hz=0.5,
        minor_loops=2,
    )
    w = quasi_static_waveform(q, PERIOD, current_max_a=2.0)  # the probe's cap wins
    assert w[0] == pytest.approx(-0.45) and w[-1] == pytest.approx(-0.45)
    assert w.min() >= -0.45 - 1e-12 and w.max() == pytest.approx(2.0, abs=1e-6)
    assert np.max(np.abs(np.diff(w))) < 0.01  # no jumps between the loops


def test_static_programme_and_ramp():
    s = NS(current_min_a=0.4, current_max_a=2.0, frequency_hz=0.1, periods=2)
    w = static_waveform(s, PERIOD)
    assert w.size == 20_000 and w[0] == pytest.approx(0.4) and w.max() == pytest.approx(2.0, abs=1e-6)
    r = ramp_to(1.0, -0.5, PERIOD)
    assert r.size == 500 and (r[0], r[-1]) == (1.0, -0.5)
    assert ramp_to(0.0, 1.0, 1.0).size == 2  # at least two ticks
