"""The BP4610-like current-mode amplifier emulator: limits, compliance, slew, enable, watchdog."""

import math

import numpy as np
import pytest

from drivers.interface import Flag, RigError
from drivers.sim.amplifier import AmplifierEmulator, AmplifierParams
from ssgmt_rt.config import ConfigError, load_section

DT = 5e-5  # 20 kHz sub-steps
N = 20  # one 1 ms tick
R_COIL, L_COIL = 22.4, 0.1


def amp(**kw):
    a = AmplifierEmulator(AmplifierParams(**kw))
    a.set_output(True)
    return a


def run(a, v_in, ticks, r_ohm=1.0, l_h=0.0, t0=0.0, feed=True, v_extra=None):
    """Run ticks of N sub-steps; returns the concatenated current, voltage and per-tick flags."""
    cur, volt, flags = [], [], []
    for k in range(ticks):
        t = t0 + k * N * DT
        if feed:
            a.command(v_in, t)
        i, v, f = a.step(t, DT, N, r_ohm, l_h, v_extra)
        cur.append(i.copy())
        volt.append(v.copy())
        flags.append(f)
    return np.concatenate(cur), np.concatenate(volt), flags


def test_follows_gain_times_input_into_a_resistor():
    a = amp(gain_a_per_v=0.5)
    i, v, flags = run(a, 2.0, 3, r_ohm=10.0)
    assert i[-1] == pytest.approx(1.0, rel=1e-12)
    assert v[-1] == pytest.approx(10.0, rel=1e-12)
    assert flags[-1] == Flag.NONE


@pytest.mark.parametrize("v_in", [5.0, -5.0])
def test_clips_at_the_current_limit(v_in):
    a = amp(current_limit_a=3.0)
    i, v, flags = run(a, v_in, 3)
    assert i[-1] == pytest.approx(math.copysign(3.0, v_in), rel=1e-12)
    assert np.max(np.abs(i)) <= 3.0 + 1e-12
    assert all(Flag.AMP_CURRENT_LIMIT in f for f in flags)
    i, v, flags = run(a, math.copysign(2.5, v_in), 3)
    assert i[-1] == pytest.approx(math.copysign(2.5, v_in), rel=1e-12)
    assert Flag.AMP_CURRENT_LIMIT not in flags[-1]


def test_voltage_compliance_limits_di_dt_into_the_coil():
    """A 2 A step into R = 22.4 ohm, L = 0.1 H: the 60 V compliance binds, so by hand
    i(t) = (60/R)(1 - exp(-R t / L)) (initial di/dt = 60 V / 0.1 H = 600 A/s) until i reaches
    2 A at t* = -(L/R) ln(1 - 2 R / 60) ~ 6.13 ms; then v = R * 2 A = 44.8 V."""
    a = amp()
    i, v, flags = run(a, 2.0, 12, r_ohm=R_COIL, l_h=L_COIL)
    t = (np.arange(len(i)) + 1) * DT
    t_star = -(L_COIL / R_COIL) * math.log(1 - 2.0 * R_COIL / 60.0)
    binding = t < t_star - DT
    np.testing.assert_allclose(
        i[binding], 60 / R_COIL * (1 - np.exp(-R_COIL * t[binding] / L_COIL)), rtol=1e-9
    )
    assert np.all(v[binding] == 60.0)
    assert (i[1] - i[0]) / DT == pytest.approx(60.0 / L_COIL, rel=0.02)
    assert Flag.AMP_VOLTAGE_LIMIT in flags[0]
    settled = t > t_star + DT
    np.testing.assert_allclose(i[settled], 2.0, rtol=1e-12)
    np.testing.assert_allclose(v[settled], 2.0 * R_COIL, rtol=1e-9)
    assert flags[-1] == Flag.NONE


def test_compliance_caps_the_steady_current_into_a_large_resistance():
    a = amp()
    i, v, flags = run(a, 3.0, 3, r_ohm=30.0, l_h=0.0)  # 3 A x 30 ohm = 90 V > 60 V
    assert i[-1] == pytest.approx(2.0, rel=1e-12)
    assert v[-1] == 60.0
    assert Flag.AMP_VOLTAGE_LIMIT in flags[-1]


def test_slew_limit():
    a = amp(slew_a_per_s=1000.0)  # 0.05 A per 50 us sub-step
    i, v, flags = run(a, 2.0, 3, r_ohm=1.0)
    np.testing.assert_allclose(i[:39], 0.05 * np.arange(1, 40), rtol=1e-9)
    assert i[-1] == pytest.approx(2.0, rel=1e-12)  # reached after 40 sub-steps = 2 ms
    i, v, flags = run(a, -1.0, 2, r_ohm=1.0, t0=0.003)
    assert i[0] == pytest.approx(2.0 - 0.05, rel=1e-9)  # slews down the same way


def test_first_order_bandwidth():
    a = amp(bandwidth_hz=100.0)
    i, v, flags = run(a, 1.0, 10, r_ohm=1.0)
    t = (np.arange(len(i)) + 1) * DT
    np.testing.assert_allclose(i, 1 - np.exp(-2 * math.pi * 100.0 * t), rtol=1e-9)


def test_excitation_is_summed_into_the_input():
    a = amp()
    extra = 3.3e-3 * np.cos(np.arange(N) * 2 * math.pi * 950 * DT)
    i, v, flags = run(a, 0.5, 2, r_ohm=R_COIL, v_extra=extra)
    np.testing.assert_allclose(i[N:], 0.5 + extra, rtol=1e-12)


def test_output_disable_gives_zero():
    a = amp()
    run(a, 1.0, 2, r_ohm=R_COIL, l_h=L_COIL)
    a.set_output(False)
    assert not a.output_on()
    i, v, flags = run(a, 1.0, 2, r_ohm=R_COIL, l_h=L_COIL)
    assert np.all(i == 0) and np.all(v == 0)
    assert all(Flag.AMP_DISABLED in f for f in flags)
    a.set_output(True)
    i, v, flags = run(a, 1.0, 20, r_ohm=R_COIL, l_h=L_COIL)
    assert i[-1] == pytest.approx(1.0, rel=1e-12)
    assert Flag.AMP_DISABLED not in flags[-1]


def test_watchdog_zeroes_the_output_without_commands_and_recovers():
    a = amp(watchdog_s=0.05)
    a.command(1.0, 0.0)
    currents, flags = [], []
    for k in range(100):  # 100 ms, no further command
        i, v, f = a.step(k * N * DT, DT, N, 1.0, 0.0)
        currents.append(i[-1])
        flags.append(f)
    currents = np.array(currents)
    # ticks start at 0, 1, ..., 99 ms; the watchdog fires for sub-steps later than 50 ms
    assert np.all(currents[:50] == pytest.approx(1.0))
    assert not any(Flag.WATCHDOG_TRIPPED in f for f in flags[:50])
    assert Flag.WATCHDOG_TRIPPED in flags[50]
    assert np.all(currents[52:] == 0.0)
    assert all(Flag.WATCHDOG_TRIPPED in f for f in flags[51:])
    a.command(0.7, 0.1)  # a fresh command: back at once
    i, v, f = a.step(0.1, DT, N, 1.0, 0.0)
    assert i[-1] == pytest.approx(0.7)
    assert Flag.WATCHDOG_TRIPPED not in f


def test_watchdog_trip_decays_through_the_coil_within_compliance():
    a = amp(watchdog_s=0.01)
    i, v, f = run(a, 2.0, 10, r_ohm=R_COIL, l_h=L_COIL)
    assert i[-1] == pytest.approx(2.0)
    i, v, flags = run(a, 0.0, 10, r_ohm=R_COIL, l_h=L_COIL, t0=0.015, feed=False)
    assert np.all(np.abs(v) <= 60.0)
    assert np.all(np.diff(i) <= 0) and abs(i[-1]) < 1e-9


def test_watchdog_zero_disables():
    a = amp(watchdog_s=0.0)
    a.command(1.0, 0.0)
    for k in range(1000):
        i, v, f = a.step(k * N * DT, DT, N, 1.0, 0.0)
    assert i[-1] == pytest.approx(1.0) and f == Flag.NONE


@pytest.mark.parametrize(
    "kw,key",
    [
        ({"current_limit_a": 12.0}, "amplifier.current_limit_a"),
        ({"voltage_limit_v": 70.0}, "amplifier.voltage_limit_v"),
        ({"gain_a_per_v": -1.0}, "amplifier.gain_a_per_v"),
        ({"current_limit_a": math.nan}, "amplifier.current_limit_a"),
    ],
)
def test_configure_above_ratings_refused(kw, key):
    a = amp()
    args = dict(gain_a_per_v=1.0, current_limit_a=3.0, voltage_limit_v=60.0) | kw
    with pytest.raises(ConfigError) as exc:
        a.configure(**args)
    assert exc.value.key == key
    assert (a.gain_a_per_v, a.current_limit_a, a.voltage_limit_v) == (1.0, 3.0, 60.0)
    a.configure(gain_a_per_v=2.0, current_limit_a=10.0, voltage_limit_v=60.0)  # at the rating: fine
    assert a.current_limit_a == 10.0


def test_params_validated_on_load():
    with pytest.raises(ConfigError) as exc:
        load_section(AmplifierParams, {"current_limit_a": 20.0}, "rig.amplifier")
    assert exc.value.key == "rig.amplifier.current_limit_a"
    with pytest.raises(ConfigError) as exc:
        load_section(AmplifierParams, {"watchdog_s": -1}, "rig.amplifier")
    assert exc.value.key == "rig.amplifier.watchdog_s"
    with pytest.raises(ConfigError) as exc:
        AmplifierEmulator(AmplifierParams(voltage_limit_v=100.0))
    assert exc.value.key == "rig.amplifier.voltage_limit_v"


def test_fault_switches_off_until_cleared():
    a = amp()
    run(a, 1.0, 2)
    a.inject_fault("over-temperature")
    assert a.faults() == ["over-temperature"]
    i, v, flags = run(a, 1.0, 1)
    assert np.all(i == 0) and Flag.AMP_FAULT in flags[0]
    with pytest.raises(RigError, match="over-temperature"):
        a.set_output(True)
    a.clear_faults()
    assert a.faults() == [] and not a.output_on()
    a.set_output(True)
    i, v, flags = run(a, 1.0, 1)
    assert i[-1] == pytest.approx(1.0) and flags[0] == Flag.NONE


def test_bad_inputs_are_refused():
    a = amp()
    with pytest.raises(ValueError, match="input voltage"):
        a.command(math.nan, 0.0)
    with pytest.raises(ValueError, match="r_ohm"):
        a.step(0.0, DT, N, 0.0, 0.0)
    with pytest.raises(ValueError, match="dt_s"):
        a.step(0.0, 0.0, N, 1.0, 0.0)
    with pytest.raises(ValueError, match="v_extra"):
        a.step(0.0, DT, N, 1.0, 0.0, v_extra=np.zeros(3))
