"""The simulated rig's fast paths give what the plain forms give: the lock-in's fused linear-block
demodulation against forming the block and demodulating it, the rig's block against the synthesized
sensing-coil waveform, the amplifier's list form against its array form, chunked noise draws
against one draw per use."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

import drivers.sim.lockin as lockinmod
import drivers.sim.rig as rigmod
from drivers.interface import DemodSettings
from drivers.sim.amplifier import AmplifierEmulator, AmplifierParams
from drivers.sim.lockin import LockInEmulator, LockInEmulatorParams
from drivers.sim.rig import SimRig, load_sim_config
from drivers.sim.sensing import flux_per_turn, synthesize
from drivers.sim.sensors import ForceSensor, Laser, SensorParams

FS = 40_000.0
N = 40


def carrier_and_steps(n: int, dphi: float, ov: int) -> np.ndarray:
    """Waveforms like the rig's: an interpolated carrier (4 columns) and one column per sub-step."""
    k = np.arange(n)
    f = np.arange(1, n + 1) / n
    c, s = np.cos(k * dphi), np.sin(k * dphi)
    return np.column_stack([c, -s, f * c, -f * s, np.repeat(np.eye(n // ov), ov, axis=0)])


@pytest.mark.parametrize(
    "params",
    [
        LockInEmulatorParams(),  # rig defaults, noise on
        LockInEmulatorParams(harmonic=2, phase_offset_rad=0.4, rate_hz=950.0, order=3),
        LockInEmulatorParams(input_noise_v_per_rthz=0.0, rate_hz=300.0),  # output held between samples
    ],
    ids=["default", "harmonic-offset-rate950", "quiet-rate300"],
)
@pytest.mark.parametrize("impl", ["c", "python"])
def test_demodulate_linear_equals_demodulating_the_formed_block(params, impl, monkeypatch):
    """In C (drivers/sim/_fast.c) where built, and in Python."""
    if impl == "python":
        monkeypatch.setattr(lockinmod, "_fast", None)
    else:
        assert lockinmod._fast is not None
    fast = LockInEmulator(params, FS, np.random.default_rng(5))
    ref = LockInEmulator(params, FS, np.random.default_rng(5))
    rng = np.random.default_rng(1)
    worst = 0.0
    for blk in range(1200):
        if blk == 600:  # settings change mid-run: new frequency, time constant and order
            for li in (fast, ref):
                li.configure(replace(li.settings(), frequency_hz=1100.0, time_constant_s=2e-4, order=4))
        f_hz = fast.settings().frequency_hz
        w = carrier_and_steps(N, 2 * math.pi * f_hz / FS, 2)
        v0, v1 = 0.3 * np.exp(0.3j), 0.3 * np.exp(1j * (0.3 + 1e-3 * blk))
        rot = np.exp(1j * fast.next_phase_rad())
        a, b = v0 * rot, (v1 - v0) * rot
        slow = 0.02 * rng.standard_normal(N // 2)
        if blk % 300 == 7:
            slow *= 100.0  # over the 1 V range: overload, clipped
        coef = np.concatenate([[a.real, a.imag, b.real, b.imag], slow])
        bound = max(abs(v0), abs(v1)) + np.abs(slow).max()
        if blk % 97 == 3:  # the plain path now and then: the filter state must carry over
            out = fast.demodulate(w @ coef, fast.oscillator_phase(N))
        else:
            out = fast.demodulate_linear(w, ("test", N, f_hz), coef, bound)
        want = ref.demodulate(w @ coef, ref.oscillator_phase(N))
        assert out[4] == want[4]
        assert fast.next_phase_rad() == ref.next_phase_rad()
        worst = max(worst, abs(out[0] - want[0]), abs(out[1] - want[1]), abs(out[2] - want[2]))
    assert worst < 1e-13
    assert any(ref.demodulate(np.zeros(N), ref.oscillator_phase(N))[:2])  # outputs were not all 0


def test_the_output_index_in_c_equals_the_python(monkeypatch):
    """Which sample of a block the demodulator reports (or none): C and Python agree everywhere,
    for output rates that divide the sample rate and ones that do not."""
    li = LockInEmulator(LockInEmulatorParams(rate_hz=950.0), FS, np.random.default_rng(0))
    cases = []
    for q in (950.0 / FS, 1000.0 / FS, 5000.0 / FS, 1.0, 0.3, 1 / 3):
        for n0 in range(0, 3000, 7):
            for n in (1, 4, 8, 40):
                li._out_per_sample, li._n_since_rate = q, n0
                cases.append(li._output_index(n))
    monkeypatch.setattr(lockinmod, "_fast", None)
    k = 0
    for q in (950.0 / FS, 1000.0 / FS, 5000.0 / FS, 1.0, 0.3, 1 / 3):
        for n0 in range(0, 3000, 7):
            for n in (1, 4, 8, 40):
                li._out_per_sample, li._n_since_rate = q, n0
                assert li._output_index(n) == cases[k], (q, n0, n)
                k += 1
    assert None in cases and any(c is not None and c > 0 for c in cases)


def test_demodulate_linear_overload_and_bad_blocks_are_checked_on_the_block():
    li = LockInEmulator(LockInEmulatorParams(), FS, np.random.default_rng(0))
    w = carrier_and_steps(N, 2 * math.pi * 950.0 / FS, 2)
    coef = np.zeros(w.shape[1])
    coef[0] = 1.3  # a 1.3 V carrier on the 1 V range
    assert li.demodulate_linear(w, "k", coef, 1.3)[4] is True
    coef[0] = 0.5
    assert li.demodulate_linear(w, "k", coef, 0.5)[4] is False
    coef[5] = math.nan
    with pytest.raises(ValueError, match="NaN"):
        li.demodulate_linear(w, "k", coef, math.nan)


def test_lockin_noise_is_the_same_draws_as_one_draw_per_block():
    params = LockInEmulatorParams()
    li = LockInEmulator(replace(params, order=1, time_constant_s=1e-9), FS, np.random.default_rng(9))
    rng = np.random.default_rng(9)
    sigma = params.input_noise_v_per_rthz * math.sqrt(FS / 2)
    for _ in range(300):  # an all-pass-like filter: X tracks the last noisy sample's mixing
        ph = li.oscillator_phase(N)
        x = li.demodulate(np.zeros(N), ph)[0]
        noise = sigma * rng.standard_normal(N)
        assert x == pytest.approx(math.sqrt(2) * noise[-1] * math.cos(ph[-1]), rel=1e-6, abs=1e-12)


def test_rig_block_is_the_synthesized_sensing_waveform(monkeypatch):
    """The rig hands the lock-in ``waveforms @ coef``: it must be the carrier of the interpolated
    phasor plus N_cs G dPhi/dt of each sub-step (sensing.synthesize, sensing.flux_per_turn), and
    the overload bound must hold."""
    cfg = load_sim_config()
    cfg = replace(cfg, sensing=replace(cfg.sensing, drive_coupling=0.3, noise_v_per_rthz=2e-7))
    rig = SimRig(cfg)
    rig.open(1e-3)
    rig.enable_output(True)
    got: dict = {}
    real_phasor, real_step, li = rigmod.coil_phasor, rig.plant.step_block, rig.lockin
    real_demod = li.demodulate_linear

    def phasor(*a, **k):
        got["ph"] = real_phasor(*a, **k)
        return got["ph"]

    def step(i, dt):
        got["res"] = real_step(i, dt)
        return got["res"]

    def demod(w, key, coef, bound):
        got["block"] = (w @ coef, li.next_phase_rad(), bound)
        return real_demod(w, key, coef, bound)

    monkeypatch.setattr(rigmod, "coil_phasor", phasor)
    rig.plant.step_block = step
    li.demodulate_linear = demod
    sens, area = cfg.sensing, rig.plant.small_signal().area_m2
    ov, n = cfg.waveform_oversample, 20
    dphi = 2 * math.pi * li.settings().frequency_hz / rig.waveform_hz
    st = rig.plant.state
    flux_prev = flux_per_turn(st.h_am, st.m_am, area, sens.air_area_ratio)
    v_prev = 0j
    t = np.arange(400) * 1e-3
    currents = 0.6 + 0.4 * np.sin(2 * math.pi * 20 * t) + 0.3 * (t > 0.3)  # turns and a step
    for k, c in enumerate(currents):
        if k == 200:  # a chamber jump: M moves at a held field before the next block
            rig.set_ambient_c(45.0)
            rig.settle_thermal()
        rig.write(float(c))
        rig.read()
        v_block, phase0, bound = got["block"]
        res, ph = got["res"], got["ph"]
        flux = flux_per_turn(np.array(res.h_am), np.array(res.m_am), area, sens.air_area_ratio)
        emf = sens.turns_gain * sens.drive_coupling * cfg.plant_hz * np.diff(np.r_[flux_prev, flux])
        want = synthesize(phase0 + np.arange(n * ov) * dphi, v_prev, ph.v, np.repeat(emf, ov))
        noise = v_block - want  # what is left is the coil noise
        sigma = sens.noise_v_per_rthz * math.sqrt(rig.waveform_hz / 2)
        assert np.max(np.abs(noise)) < 6 * sigma
        assert np.max(np.abs(v_block)) <= bound
        flux_prev, v_prev = flux[-1], ph.v
    assert np.std(noise) == pytest.approx(sigma, rel=0.5)


def reference_amplifier_block(amp, t_s, dt, n, r, l, extra):
    """The amplifier's documented per-sub-step rule, written out plainly: watchdog, current limit,
    first-order bandwidth, slew limit, exact R-L compliance. Returns (i, v, i_end)."""
    p = amp.params
    a = math.exp(-r * dt / l)
    g = (1.0 - a) / r
    alpha = -math.expm1(-2.0 * math.pi * p.bandwidth_hz * dt)
    i, out_i, out_v = amp.current_a, [], []
    for k in range(n):
        if p.watchdog_s > 0 and t_s + k * dt - amp._last_cmd_t > p.watchdog_s:
            target = 0.0
        else:
            target = amp.gain_a_per_v * (amp.input_v + (extra[k] if extra is not None else 0.0))
            target = min(max(target, -amp.current_limit_a), amp.current_limit_a)
        di = min(max((target - i) * alpha, -p.slew_a_per_s * dt), p.slew_a_per_s * dt)
        want, free = i + di, a * i
        hi, lo = free + g * amp.voltage_limit_v, free - g * amp.voltage_limit_v
        if want > hi:
            want, v = hi, amp.voltage_limit_v
        elif want < lo:
            want, v = lo, -amp.voltage_limit_v
        else:
            v = (want - free) / g
        i = want
        out_i.append(i)
        out_v.append(v)
    return out_i, out_v


@pytest.mark.parametrize("impl", ["c", "python"])
def test_amplifier_blocks_are_the_per_substep_rule_exactly(impl, monkeypatch):
    """step_values (with its no-limit shortcut) and step give exactly the plain per-sub-step rule:
    ramps of either sign, through zero, at the limits, slewing, in compliance, watchdog; in C
    (drivers/sim/_fast.c) where built, and in Python."""
    import drivers.sim.amplifier as ampmod

    if impl == "python":
        monkeypatch.setattr(ampmod, "_fast", None)
    else:
        assert ampmod._fast is not None
    rng = np.random.default_rng(11)
    fast = AmplifierEmulator(AmplifierParams(watchdog_s=0.0103))
    arr = AmplifierEmulator(AmplifierParams(watchdog_s=0.0103))
    for x in (fast, arr):
        x.set_output(True)
    dt, n, t = 5e-5, 20, 0.0
    shape = 1.0 - np.arange(1, n + 1) / n
    v_from = 0.0
    for k in range(3000):
        phase = k // 100
        if phase % 7 != 6:  # every 7th stretch: no commands (watchdog)
            v = [
                0.8 + 0.4 * math.sin(k * 0.02),
                0.01 * math.sin(k * 0.3),
                2.95,
                -2.0,
                rng.uniform(-3.5, 3.5),
                1e-3 * k % 0.5,
            ][phase % 6]
            for x in (fast, arr):
                x.command(v, t)
        dv = v_from - fast.input_v
        extra = (shape * dv).tolist() if k % 4 else None
        v_from = fast.input_v
        want_i, want_v = reference_amplifier_block(fast, t, dt, n, 22.4, 0.1, extra)
        if k % 2:  # the same ramp, described by its fractions
            il, v_end, fl = fast.step_values(
                t, dt, n, 22.4, 0.1, ramp=(shape if k % 4 == 1 else shape.tolist(), dv)
            )
        else:
            il, v_end, fl = fast.step_values(t, dt, n, 22.4, 0.1, extra)
        ia, va, fa = arr.step(t, dt, n, 22.4, 0.1, None if extra is None else np.array(extra))
        assert list(il) == want_i and v_end == want_v[-1] and fast.current_a == want_i[-1]
        assert type(fast.current_a) is float
        assert ia.tolist() == want_i and va.tolist() == want_v and fl == fa
        t += n * dt


def test_sensor_noise_is_the_same_draws_as_one_draw_per_reading():
    params = SensorParams()
    laser = Laser(params, np.random.default_rng(3))
    force = ForceSensor(params, np.random.default_rng(4))
    r3, r4 = np.random.default_rng(3), np.random.default_rng(4)
    for k in range(3000):
        x = 1e-7 * k
        assert laser.measure(x) == x + params.laser_noise_m * float(r3.standard_normal())
        assert force.measure(600.0) == 600.0 + params.force_noise_n * float(r4.standard_normal())


def test_lockin_reconfigured_mid_run_keeps_the_rig_on_the_fused_path():
    """A rig whose lock-in changes frequency mid-run (characterisation does) reads the same as the
    plain path: the fused matrices follow the settings."""
    cfg = load_sim_config()
    rigs = [SimRig(cfg), SimRig(cfg)]
    for r in rigs:
        r.open(1e-3)
        r.enable_output(True)
    plain = rigs[1].lockin

    def demod(w, key, coef, bound):
        return plain.demodulate(w @ coef, plain.oscillator_phase(w.shape[0]))

    plain.demodulate_linear = demod
    for k in range(300):
        if k == 150:
            for r in rigs:
                r.lockin.configure(replace(r.lockin.settings(), frequency_hz=1250.0, time_constant_s=3e-4))
        out = []
        for r in rigs:
            r.write(0.5 + 0.1 * math.sin(k * 0.05))
            out.append(r.read())
        assert out[0].lockin_x_v == pytest.approx(out[1].lockin_x_v, abs=1e-13)
        assert out[0].lockin_y_v == pytest.approx(out[1].lockin_y_v, abs=1e-13)
        assert out[0].ref_displacement_m == out[1].ref_displacement_m
    assert isinstance(rigs[0].lockin.settings(), DemodSettings)


def test_the_c_fused_block_refuses_arrays_that_do_not_fit():
    """Shapes that do not fit (w shorter than state + coef + noise, a matrix of the wrong width)
    get a clear error, never memory out of bounds."""
    f = lockinmod._fast.fused_block
    g, w, res, coef, xi = np.zeros((18, 30)), np.zeros(30), np.zeros(18), np.zeros(6), np.zeros(8)
    assert f(g, w, res, coef, xi, 16, 0.1, 8, 0.01, 1.0, 0.0, True)[0] == pytest.approx(0.18)
    for bad in (
        (g, w[:29], res, coef, xi),
        (np.zeros((18, 29)), w, res, coef, xi),
        (g, w, res, coef, np.zeros(9)),
        (g, w, res[:17], coef, xi),
        (g.astype(np.float32), w, res, coef, xi),
    ):
        with pytest.raises((ValueError, TypeError)):
            f(*bad, 16, 0.1, 8, 0.01, 1.0, 0.0, True)


def test_the_c_amplifier_block_refuses_arrays_that_do_not_fit():
    f = lockinmod._fast.amp_block
    scalars = (0.1, 0.9, 1e-3, 1.0, 0.01, 3.0, 60.0, 1.0, 0.5, 0.0, None, 0.0, 5e-5, 0.0, 0.0)
    assert f(np.zeros(4), np.zeros(4), np.zeros(4), 1, *scalars)[2] == 0
    for bad in (
        (np.zeros(4), np.zeros(3), np.zeros(4), 1),
        (np.zeros(4), None, np.zeros(3), 1),
        (np.zeros(4), None, None, 2),
        (np.zeros(0), None, None, 0),
        (np.zeros(4), None, np.zeros(4), 7),
    ):
        with pytest.raises(ValueError):
            f(*bad, *scalars)


def test_the_c_coil_coefficients_are_the_python_bit_for_bit():
    """``_fast.coil_coef`` fills the rig's sensing-coil coefficients and the overload bound exactly
    as ``_coil_coef_py``: monotone and turning blocks, ties, flat blocks, signed zeros."""
    rng = np.random.default_rng(3)
    cases = []
    for n in (1, 2, 20, 40):
        for kind in range(5):
            hs = np.cumsum(rng.normal(0, 50, n)) + 1e3
            ms = np.cumsum(rng.normal(0, 1e3, n)) + 4e5
            if kind == 1:  # ties
                hs, ms = np.round(hs, -2), np.round(ms, -4)
            elif kind == 2:  # flat
                hs, ms = np.full(n, 7.0), np.full(n, -3.0)
            elif kind == 3:  # zeros of both signs
                hs, ms = np.where(rng.random(n) < 0.5, 0.0, -0.0), np.zeros(n)
            cases.append((hs, ms))
    for hs, ms in cases:
        for monotone in (True, False):
            for h_prev, m_prev in ((float(hs[0]) - 5.0, float(ms[0]) + 9.0), (0.0, -0.0), (1e9, -1e9)):
                args = (1.5, -2.25, 3e-3, -4e-4, h_prev, m_prev, 2.5e-3, 1.7e-4, monotone, 0.125)
                c_coef, py_coef = np.full(6 + 2 * len(hs) + 3, 9.0), np.full(6 + 2 * len(hs) + 3, 9.0)
                got = rigmod._fast.coil_coef(c_coef, hs, ms, *args)
                want = rigmod._coil_coef_py(py_coef, hs.tolist(), ms.tolist(), *args)
                assert got.hex() == want.hex()
                assert c_coef.tobytes() == py_coef.tobytes()


def test_the_c_coil_coefficients_refuse_arrays_that_do_not_fit():
    f = rigmod._fast.coil_coef
    args = (0.0,) * 8 + (True, 0.0)
    assert f(np.zeros(10), np.zeros(2), np.zeros(2), *args) == 0.0
    for coef, hs, ms in (
        (np.zeros(9), np.zeros(2), np.zeros(2)),
        (np.zeros(10), np.zeros(2), np.zeros(3)),
        (np.zeros(10), np.zeros(0), np.zeros(0)),
        (np.zeros(10), np.zeros(2, np.float32), np.zeros(2)),
    ):
        with pytest.raises((ValueError, TypeError)):
            f(coef, hs, ms, *args)


def test_the_rig_reads_the_same_with_and_without_the_c_coil_coefficients(monkeypatch):
    """A run with a cutting load and a chamber jump: every Sample field the same bit for bit."""

    def run():
        cfg = load_sim_config()
        cfg = replace(cfg, sensing=replace(cfg.sensing, drive_coupling=0.3))
        rig = SimRig(cfg)
        rig.open(1e-3)
        rig.enable_output(True)
        out = []
        for k in range(300):
            if k == 150:
                rig.set_ambient_c(45.0)
                rig.settle_thermal()
                rig.set_load_force_n(20.0)
            rig.write(0.6 + 0.4 * math.sin(2 * math.pi * 20 * k * 1e-3))
            s = rig.read()
            out.append([getattr(s, f) for f in s.__slots__] + [rig.true_displacement_m()])
        return out

    fast = run()
    monkeypatch.setattr(rigmod, "_fast", None)
    assert repr(run()) == repr(fast)
