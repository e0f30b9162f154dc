"""The MFLI-like lock-in emulator: demodulation, block/whole equivalence, bandwidth, overload, settings."""

import math

import numpy as np
import pytest

from drivers.interface import DemodSettings
from drivers.sim.lockin import (
    SQRT2,
    LockInEmulator,
    LockInEmulatorParams,
    bandwidth_hz,
    demod_sos,
    demodulate_signal,
    time_constant_for_bandwidth,
)
from ssgmt_rt.config import ConfigError, load_section

FS = 20_000.0  # waveform sample rate (the plant's sub-step rate)
BLOCK = 20  # samples per 1 ms tick


def quiet(**kw):
    return LockInEmulatorParams(input_noise_v_per_rthz=0.0, **kw)


def run_blocks(li, signal_of_phase, n_blocks, block=BLOCK):
    """Feed n_blocks of the signal v = signal_of_phase(phase, k0) and collect the outputs."""
    out = []
    for b in range(n_blocks):
        ph = li.oscillator_phase(block)
        out.append(li.demodulate(signal_of_phase(ph, b * block), ph))
    return out


def test_bandwidth_formula_and_inverse():
    # f_-3dB = sqrt(2^(1/n) - 1) / (2 pi TC); first order is the plain RC corner 1/(2 pi TC)
    assert bandwidth_hz(1e-3, 1) == pytest.approx(1 / (2 * math.pi * 1e-3), rel=1e-12)
    for n in range(1, 9):
        tc = time_constant_for_bandwidth(175.0, n)
        assert bandwidth_hz(tc, n) == pytest.approx(175.0, rel=1e-12)
    # the default gives ~175 Hz at order 8 (TC ~ 2.74e-4 s)
    p = LockInEmulatorParams()
    assert p.order == 8 and p.time_constant_s == pytest.approx(2.74e-4, rel=0.01)
    assert bandwidth_hz(p.time_constant_s, p.order) == pytest.approx(175.0, rel=1e-9)
    with pytest.raises(ValueError, match="order"):
        bandwidth_hz(1e-3, 9)


@pytest.mark.parametrize("amp_v,theta_rad", [(0.2, 0.7), (0.05, -2.0), (0.3456, 3.0)])
def test_carrier_gives_amplitude_and_phase(amp_v, theta_rad):
    li = LockInEmulator(quiet(), FS, np.random.default_rng(0))
    out = run_blocks(li, lambda ph, k0: SQRT2 * amp_v * np.cos(ph + theta_rad), 50)
    x, y, r, theta, overload = out[-1]
    assert r == pytest.approx(amp_v, rel=1e-4)
    assert theta == pytest.approx(theta_rad, abs=1e-4)
    assert x == pytest.approx(amp_v * math.cos(theta_rad), abs=1e-4 * amp_v)
    assert y == pytest.approx(amp_v * math.sin(theta_rad), abs=1e-4 * amp_v)
    assert not overload
    assert li.poll() == (x, y, False)


def test_carrier_with_input_noise_and_settling():
    li = LockInEmulator(LockInEmulatorParams(), FS, np.random.default_rng(1))
    out = run_blocks(li, lambda ph, k0: SQRT2 * 0.2 * np.cos(ph + 0.3), 100)
    assert out[0][2] < 0.15  # not settled after 1 ms at 175 Hz bandwidth ...
    r = np.array([o[2] for o in out[20:]])  # ... but settled after 20 ms
    theta = np.array([o[3] for o in out[20:]])
    assert np.mean(r) == pytest.approx(0.2, rel=2e-3)
    assert np.mean(theta) == pytest.approx(0.3, abs=2e-3)
    assert np.std(r) > 0  # the noise is there


def test_loopback_of_signal_output_demodulates_to_zero_phase():
    li = LockInEmulator(quiet(excitation_v=0.5), FS, np.random.default_rng(0))
    out = run_blocks(li, lambda ph, k0: li.excitation_v(ph), 50)
    x, y, r, theta, _ = out[-1]
    assert r == pytest.approx(0.5 / SQRT2, rel=1e-4)
    assert theta == pytest.approx(0.0, abs=1e-4)


def test_harmonic_and_phase_offset():
    li = LockInEmulator(quiet(harmonic=2, phase_offset_rad=0.4), FS, np.random.default_rng(0))
    out = run_blocks(li, lambda ph, k0: SQRT2 * 0.1 * np.cos(2 * ph + 1.0), 50)
    _, _, r, theta, _ = out[-1]
    assert r == pytest.approx(0.1, rel=1e-4)
    assert theta == pytest.approx(1.0 - 0.4, abs=1e-4)  # MFLI: the shift is on the reference


def test_demodulate_signal_block_by_block_equals_whole():
    rng = np.random.default_rng(3)
    n = 3000
    v = 0.3 * rng.standard_normal(n) + 0.2 * np.cos(np.arange(n) * 0.29)
    ph = np.arange(n) * 2 * math.pi * 950 / FS
    x, y, zf = demodulate_signal(v, ph, FS, 2.7e-4, 5)
    xs, ys, zi = [], [], None
    cuts = np.sort(rng.choice(np.arange(1, n), size=60, replace=False))
    for a, b in zip(np.r_[0, cuts], np.r_[cuts, n]):
        xb, yb, zi = demodulate_signal(v[a:b], ph[a:b], FS, 2.7e-4, 5, zi=zi)
        xs.append(xb)
        ys.append(yb)
    np.testing.assert_allclose(np.concatenate(xs), x, rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.concatenate(ys), y, rtol=0, atol=1e-12)
    np.testing.assert_allclose(zi, zf, rtol=0, atol=1e-12)


@pytest.mark.parametrize("order", [1, 4, 8])
def test_emulator_filter_equals_whole_signal_reference(order):
    """The emulator's per-tick block filter (with varying block lengths, some longer than its chunk)
    gives the pure whole-signal demodulation at every block end."""
    tc = 3e-4
    li = LockInEmulator(quiet(time_constant_s=tc, order=order, rate_hz=FS), FS, np.random.default_rng(0))
    rng = np.random.default_rng(4)
    sizes = [20] * 30 + [7, 1, 33, 150, 20, 64, 65, 3] * 3
    n = sum(sizes)
    ph_all, got = [], []
    v_all = 0.2 * np.cos(np.arange(n) * 0.2981 + 0.4) + 0.05 * rng.standard_normal(n)
    k = 0
    for m in sizes:
        ph = li.oscillator_phase(m)
        ph_all.append(ph)
        x, y, *_ = li.demodulate(v_all[k : k + m], ph)
        k += m
        got.append((k - 1, x, y))
    x_ref, y_ref, _ = demodulate_signal(v_all, np.concatenate(ph_all), FS, tc, order)
    for idx, x, y in got:
        assert abs(x - x_ref[idx]) < 1e-12 and abs(y - y_ref[idx]) < 1e-12


@pytest.mark.parametrize("order", range(1, 9))
def test_measured_bandwidth_matches_formula(order):
    """An amplitude-modulated carrier, modulated at the formula's f_-3dB, comes out of the emulator
    with its modulation depth reduced to 1/sqrt(2)."""
    tc = time_constant_for_bandwidth(175.0, order)
    li = LockInEmulator(quiet(time_constant_s=tc, order=order), FS, np.random.default_rng(0))
    f3 = li.bandwidth_hz()
    amp, depth = 0.2, 0.3
    n_blocks = 1100  # 1.1 s; the first 0.1 s is discarded as settling
    dt = 1 / FS

    def am(ph, k0):
        t = (k0 + np.arange(len(ph))) * dt
        return SQRT2 * amp * (1 + depth * np.cos(2 * math.pi * f3 * t)) * np.cos(ph)

    out = run_blocks(li, am, n_blocks)
    x = np.array([o[0] for o in out])[100:]
    t_out = ((np.arange(n_blocks) + 1) * BLOCK - 1)[100:] * dt  # output = value at the block end
    basis = np.column_stack(
        [np.ones_like(t_out), np.cos(2 * math.pi * f3 * t_out), np.sin(2 * math.pi * f3 * t_out)]
    )
    coef, *_ = np.linalg.lstsq(basis, x, rcond=None)
    gain = math.hypot(coef[1], coef[2]) / (amp * depth)
    assert coef[0] == pytest.approx(amp, rel=1e-3)
    assert gain == pytest.approx(1 / SQRT2, rel=0.01)


def test_output_rate_holds_between_output_samples():
    li = LockInEmulator(quiet(rate_hz=100.0), FS, np.random.default_rng(0))
    # a slowly ramping amplitude, so every new output sample differs from the last
    out = run_blocks(li, lambda ph, k0: SQRT2 * (0.01 + 1e-5 * k0) * np.cos(ph), 60)
    r = np.array([o[2] for o in out])
    changes = np.flatnonzero(np.diff(r) != 0) + 1
    np.testing.assert_array_equal(changes, [9, 19, 29, 39, 49, 59])  # a new output every 10 ms
    assert r[8] == 0.0 and r[9] > 0  # first output sample at 10 ms


def test_overload_flag_and_clipping():
    li = LockInEmulator(quiet(input_range_v=1.0), FS, np.random.default_rng(0))
    out = run_blocks(li, lambda ph, k0: 0.9 * np.cos(ph), 40)
    assert not any(o[4] for o in out)
    r_ok = out[-1][2]
    assert r_ok == pytest.approx(0.9 / SQRT2, rel=1e-4)
    out = run_blocks(li, lambda ph, k0: 1.2 * np.cos(ph), 40)
    assert all(o[4] for o in out)
    assert out[-1][2] < 1.2 / SQRT2 * 0.97  # clipped at the range: R reads low
    assert li.poll()[2] is True
    out = run_blocks(li, lambda ph, k0: 0.5 * np.cos(ph), 1)
    assert out[-1][4] is False  # per block, not latched


def test_input_range_snaps_up_to_mfli_ranges():
    li = LockInEmulator(quiet(), FS, np.random.default_rng(0))
    for asked, got in [(0.5, 1.0), (0.2, 0.3), (1.0, 1.0), (2e-3, 3e-3), (3.0, 3.0), (0.0001, 1e-3)]:
        applied = li.configure(DemodSettings(input_range_v=asked))
        assert applied.input_range_v == got
        assert li.settings().input_range_v == got
    with pytest.raises(ConfigError) as exc:
        li.configure(DemodSettings(input_range_v=5.0))
    assert exc.value.key == "lockin.input_range_v"


def test_frequency_change_keeps_phase_continuous():
    li = LockInEmulator(quiet(), FS, np.random.default_rng(0))
    ph1 = li.oscillator_phase(20)
    w1 = 2 * math.pi * 950 / FS
    np.testing.assert_allclose(np.diff(ph1), w1, rtol=1e-12)
    li.configure(DemodSettings(frequency_hz=1200.0))
    ph2 = li.oscillator_phase(20)
    w2 = 2 * math.pi * 1200 / FS
    step = (ph2[0] - ph1[-1]) % (2 * math.pi)
    assert step == pytest.approx(w1, abs=1e-12)  # no jump: the old frequency up to the change
    np.testing.assert_allclose(np.diff(ph2), w2, rtol=1e-12)
    # and the excitation waveform itself is continuous across the change
    e = np.concatenate([li.excitation_v(ph1), li.excitation_v(ph2)])
    assert np.max(np.abs(np.diff(e))) <= 0.1 * max(w1, w2) * 1.0001


def test_phase_stays_wrapped_over_long_runs():
    li = LockInEmulator(quiet(), FS, np.random.default_rng(0))
    for _ in range(10_000):
        ph = li.oscillator_phase(20)
    assert 0 <= ph[0] < 2 * math.pi


@pytest.mark.parametrize(
    "field,value",
    [
        ("order", 0),
        ("order", 9),
        ("order", 2.5),
        ("time_constant_s", 0.0),
        ("time_constant_s", -1e-3),
        ("time_constant_s", math.nan),
        ("frequency_hz", 0.0),
        ("frequency_hz", 12_000.0),
        ("rate_hz", 0.0),
        ("rate_hz", 1e6),
        ("excitation_v", -0.1),
        ("excitation_v", 11.0),
    ],
)
def test_invalid_settings_raise_config_error_naming_the_field(field, value):
    li = LockInEmulator(quiet(), FS, np.random.default_rng(0))
    before = li.settings()
    with pytest.raises(ConfigError) as exc:
        li.configure(DemodSettings(**{field: value}))
    assert exc.value.key == f"lockin.{field}"
    assert li.settings() == before


def test_params_validated_on_load_and_construction():
    with pytest.raises(ConfigError) as exc:
        load_section(LockInEmulatorParams, {"order": 9}, "rig.lockin")
    assert exc.value.key == "rig.lockin.order"
    with pytest.raises(ConfigError) as exc:
        load_section(LockInEmulatorParams, {"time_constnt_s": 1e-3}, "rig.lockin")
    assert exc.value.key == "rig.lockin.time_constnt_s"
    with pytest.raises(ConfigError) as exc:
        LockInEmulator(LockInEmulatorParams(input_noise_v_per_rthz=-1.0), FS, np.random.default_rng(0))
    assert exc.value.key == "rig.lockin.input_noise_v_per_rthz"
    with pytest.raises(ValueError, match="sample_rate_hz"):
        LockInEmulator(LockInEmulatorParams(), 0.0, np.random.default_rng(0))


def test_input_noise_level_and_determinism():
    density = 9e-6
    n_blocks = 4000

    def zeros(ph, k0):
        return np.zeros_like(ph)

    runs = []
    for _ in range(2):
        li = LockInEmulator(
            LockInEmulatorParams(input_noise_v_per_rthz=density), FS, np.random.default_rng(42)
        )
        runs.append(np.array([o[:2] for o in run_blocks(li, zeros, n_blocks)]))
    np.testing.assert_array_equal(runs[0], runs[1])  # same seed, same numbers
    x = runs[0][50:, 0]
    # X = sqrt(2) LP(n cos): variance = sigma^2 * sum(h^2), sigma^2 = density^2 * fs/2
    tc, order = LockInEmulatorParams().time_constant_s, 8
    impulse = np.zeros(4000)
    impulse[0] = 1.0
    import scipy.signal

    h = scipy.signal.sosfilt(demod_sos(FS, tc, order), impulse)
    expected = density * math.sqrt(FS / 2) * math.sqrt(np.sum(h**2))
    assert np.std(x) == pytest.approx(expected, rel=0.1)


def test_reset_returns_to_rest():
    li = LockInEmulator(quiet(), FS, np.random.default_rng(0))
    run_blocks(li, lambda ph, k0: SQRT2 * 0.2 * np.cos(ph), 20)
    li.reset()
    assert li.poll() == (0.0, 0.0, False)
    assert li.oscillator_phase(3)[0] == 0.0
    # and the filter starts from zero again: the first block is the start-up transient, not 0.2
    ph = li.oscillator_phase(20)
    assert li.demodulate(SQRT2 * 0.2 * np.cos(ph), ph)[2] < 0.15
