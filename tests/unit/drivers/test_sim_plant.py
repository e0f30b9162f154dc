"""The physics plant and the sensing-coil phasor model of the simulated rig (drivers/sim)."""

from __future__ import annotations

import math
import re
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import scipy.signal
import scipy.special

import drivers.sim.plant as plant_mod
from drivers.sim.lockin import demodulate_signal
from drivers.sim.plant import (
    VARIED,
    Plant,
    PlantParams,
    inverse_langevin,
    ja_advance,
    ja_path,
    langevin,
    scaled_at,
    vary,
    zoh_second_order,
)
from drivers.sim.rig import load_sim_config
from drivers.sim.sensing import SensingParams, coil_phasor, eddy_factor, synthesize


@pytest.fixture(scope="module")
def params() -> PlantParams:
    return load_sim_config().plant


def triangle(h_lo, h_hi, n_cycles, points_per_leg):
    legs = []
    for _ in range(n_cycles):
        legs.append(np.linspace(h_lo, h_hi, points_per_leg))
        legs.append(np.linspace(h_hi, h_lo, points_per_leg))
    return np.concatenate(legs)


# ------------------------------------------------------------------------------ Langevin
@pytest.mark.parametrize("y", [-0.95, -0.3, -1e-5, 0.0, 1e-6, 0.2, 0.7, 0.999])
def test_inverse_langevin_inverts(y):
    assert langevin(inverse_langevin(y)) == pytest.approx(y, abs=1e-12)


@pytest.mark.parametrize("guess", [1e-6, 0.5, 50.0, 1e4, -3.0])
def test_inverse_langevin_converges_from_a_bad_warm_start(guess):
    for y in (1e-6, 0.3, 0.9, 0.999999):
        assert langevin(inverse_langevin(y, guess)) == pytest.approx(y, abs=1e-11)


def test_plant_survives_a_large_field_jump(params):
    """The output opening at 2.5 A drops the field by ~70 kA/m within a sub-step."""
    plant = Plant(params)
    for _ in range(100):
        plant.step(np.full(20, 2.5), 5e-5)
    for _ in range(20):
        plant.step(np.zeros(20), 5e-5)
    assert plant.state.h_am == pytest.approx(plant.applied_field_am(0.0), rel=1e-6)
    assert math.isfinite(plant.state.h_eq_am)


def test_inverse_langevin_rejects_saturation():
    with pytest.raises(ValueError, match=r"\|y\| < 1"):
        inverse_langevin(1.0)


# --------------------------------------------------------------------------- Jiles–Atherton
def test_ja_is_hysteretic_and_branches_differ(params):
    path = triangle(-60e3, 60e3, 2, 400)
    m, _ = ja_path(path, params)
    last = slice(len(path) // 2, None)  # second cycle
    h, mm = path[last], m[last]
    up = mm[: len(h) // 2]
    down = mm[len(h) // 2 :]
    m_up0 = np.interp(0.0, h[: len(h) // 2], up)
    m_down0 = np.interp(0.0, h[len(h) // 2 :][::-1], down[::-1])
    assert m_down0 - m_up0 > 0.02 * params.ja.ms_am  # remanence on both sides: a real loop


def test_ja_rate_independent_same_path_any_sampling(params):
    """The magnetisation depends on the field path only: 10x more points on the same path (which is
    what a faster or slower drive at a fixed plant rate amounts to) give the same magnetisation."""
    coarse = triangle(5e3, 80e3, 2, 60)
    fine = triangle(5e3, 80e3, 2, 600)
    m_c, _ = ja_path(coarse, params)
    m_f, _ = ja_path(fine, params)
    assert abs(m_c[-1] - m_f[-1]) < 1e-4 * params.ja.ms_am
    # and at the turning points
    assert abs(m_c[59] - m_f[599]) < 1e-4 * params.ja.ms_am


def test_ja_converges_as_the_field_increment_shrinks(params):
    path = triangle(10e3, 60e3, 2, 3)  # long legs: the increment sets the accuracy
    finals = []
    for step in (1000.0, 100.0, 10.0, 1.0):
        p = replace(params, ja=replace(params.ja, max_step_am=step))
        finals.append(ja_path(path, p)[0][-1])
    errors = [abs(f - finals[-1]) for f in finals[:-1]]
    assert errors[0] > errors[1] > errors[2]
    assert errors[1] < 1e-4 * params.ja.ms_am  # the configured 100 A/m is converged


def test_ja_irreversible_part_frozen_after_reversal(params):
    sc = scaled_at(params, params.thermal.t0_c)
    mi, _ = ja_advance(0.0, 40e3, 0.0, sc.ms_am, sc.a_am, sc.k_am, 100.0)
    mi_back, _ = ja_advance(40e3, 39e3, mi, sc.ms_am, sc.a_am, sc.k_am, 100.0)
    assert mi_back == mi  # a small reversal moves only the reversible part
    mi_far, _ = ja_advance(40e3, 10e3, mi, sc.ms_am, sc.a_am, sc.k_am, 100.0)
    assert mi_far < mi


def test_plant_rate_independent_through_its_substeps(params):
    """The whole plant (eddy lag off) driven through the same current cycle slowly and 8x faster
    ends in the same magnetic state (heating suppressed: it would differ with the duration)."""
    p = replace(
        params, ja=replace(params.ja, eddy_tau_s=0.0), thermal=replace(params.thermal, c_th_j_per_k=1e15)
    )
    finals = []
    for ticks in (400, 3200):
        plant = Plant(p)
        i = np.concatenate([np.linspace(0, 2.0, ticks), np.linspace(2.0, 0.5, ticks)])
        for k in range(len(i)):
            plant.step(np.full(20, i[k]), 5e-5)
        finals.append(plant.state.m_am)
    assert finals[0] == pytest.approx(finals[1], rel=1e-6)


# ------------------------------------------------------------------------------- mechanics
def test_zoh_matches_scipy_cont2discrete():
    k, c, m, dt = 2.5e7, 900.0, 0.49, 5e-5
    a = np.array([[0, 1], [-k / m, -c / m]])
    b = np.array([[0], [1 / m]])
    ad, bd, *_ = scipy.signal.cont2discrete((a, b, np.eye(2), np.zeros((2, 1))), dt, method="zoh")
    p11, p12, p21, p22, g1, g2 = zoh_second_order(k, c, m, dt)
    np.testing.assert_allclose([[p11, p12], [p21, p22]], ad, rtol=1e-10, atol=1e-14)
    np.testing.assert_allclose([g1, g2], bd[:, 0], rtol=1e-9)


def test_step_settles_to_the_static_displacement(params):
    plant = Plant(params)
    for _ in range(200):
        plant.step(np.full(20, 1.0), 5e-5)
    assert plant.displacement_m() == pytest.approx(plant.static_displacement_m(), abs=1e-10)
    x_free = params.ja.rod_length_m * plant.free_strain(plant.state.m_am)
    assert plant.displacement_m() < x_free  # the disc spring takes its share


def test_load_force_compresses_by_f_over_k(params):
    plant = Plant(params)
    plant.step(np.zeros(20), 5e-5)
    x0 = plant.static_displacement_m()
    plant.set_load_force_n(200.0)
    x1 = plant.static_displacement_m()
    assert x0 - x1 == pytest.approx(200.0 / plant.small_signal().k_t_n_per_m, rel=1e-9)
    assert plant.force_on_sensor_n() > params.mechanics.preload_n


# ----------------------------------------------------------------------------- temperature
def test_temperature_laws_at_70c(params):
    s0 = scaled_at(params, params.thermal.t0_c)
    s70 = scaled_at(params, 70.0)
    assert s70.ms_am / s0.ms_am == pytest.approx(0.95, abs=0.005)  # Ms -5 %
    assert s70.lambda_sat / s0.lambda_sat == pytest.approx(0.87, abs=0.005)  # lambda_sat -13 %
    assert s70.a_am > s0.a_am and s70.k_am < s0.k_am
    assert s70.h_bias_am / s0.h_bias_am == pytest.approx(1 - 0.0012 * 48, rel=1e-9)


def test_thermal_state_relaxes_with_rc_and_settles_to_i2r(params):
    plant = Plant(params, ambient_c=22.0)
    th, coil = params.thermal, params.coil
    tau = th.r_th_k_per_w * th.c_th_j_per_k
    t_eq = 22.0 + 1.0 * coil.resistance_ohm * th.r_th_k_per_w
    for _ in range(1000):  # 1 s at 1 A
        plant.step(np.full(20, 1.0), 5e-5)
    expect = t_eq + (22.0 - t_eq) * math.exp(-1.0 / tau)
    assert plant.state.temperature_c == pytest.approx(expect, abs=1e-9)
    plant.settle_thermal(1.0)
    assert plant.state.temperature_c == pytest.approx(t_eq)


def test_thermal_expansion_22_to_70c_is_about_minus_25um(params):
    plant = Plant(params, ambient_c=22.0)
    x22 = plant.thermal_growth_m()
    plant.set_ambient_c(70.0)
    plant.settle_thermal(0.0)
    assert plant.thermal_growth_m() - x22 == pytest.approx(-25.4e-6, abs=1e-6)


# ------------------------------------------------------------------------------- variation
def test_variation_is_seeded_and_bounded(params):
    a = vary(params, 0.1, np.random.default_rng(5))
    b = vary(params, 0.1, np.random.default_rng(5))
    c = vary(params, 0.1, np.random.default_rng(6))
    assert a == b and a != c
    for sec, name in VARIED:
        ratio = getattr(getattr(a, sec), name) / getattr(getattr(params, sec), name)
        assert 0.9 - 1e-12 <= ratio <= 1.1 + 1e-12 or (name == "c" and getattr(a, sec).c == 1.0)
    assert vary(params, 0.0, np.random.default_rng(5)) == params


# --------------------------------------------------------------------------------- sensing
@pytest.mark.parametrize("mu_r", [1.0, 4.0, 9.0, 30.0])
def test_eddy_factor_matches_bessel(mu_r):
    w, sigma, r = 2 * math.pi * 950.0, 1 / 0.6e-6, 5e-3
    z = np.sqrt(-1j * w * mu_r * 4e-7 * math.pi * sigma) * r
    ref = 2 * scipy.special.jv(1, z) / (z * scipy.special.jv(0, z))
    assert eddy_factor(w, mu_r * 4e-7 * math.pi, sigma, r) == pytest.approx(complex(ref), rel=1e-12)


def test_cached_eddy_factor_is_exact_enough():
    from drivers.sim.sensing import EddyFactorCache

    _eddy_cached = EddyFactorCache()
    w, sigma, r = 2 * math.pi * 950.0, 1 / 0.6e-6, 5e-3
    for mu_r in np.linspace(3.0, 9.0, 301):
        mu = mu_r * 4e-7 * math.pi
        assert abs(_eddy_cached(w, mu, sigma, r) / eddy_factor(w, mu, sigma, r) - 1) < 3e-7


def test_the_magnetic_state_drives_the_signal(params):
    """On the rising and falling branches the same applied field gives different R; R against
    displacement is one curve (both follow the magnetisation), so displacement is observable."""
    cfg = load_sim_config()
    hs = 100.0

    def run(h_points):
        plant = Plant(params)
        out = []
        for h in h_points:
            plant.move_quasi_static(plant.current_for_field_a(h))
            out.append(
                (plant.displacement_m(), coil_phasor(plant.small_signal(), 950.0, hs, cfg.sensing).r_v)
            )
        return np.array(out)

    up = run(np.linspace(15e3, 90e3, 76))
    down = run(np.r_[np.linspace(15e3, 90e3, 76), np.linspace(90e3, 30e3, 61)])[76:]
    r_up_at_50 = up[35, 1]  # H_a = 50 kA/m rising
    r_down_at_50 = down[40, 1]  # H_a = 50 kA/m falling
    assert abs(r_up_at_50 - r_down_at_50) > 1e-3
    order = np.argsort(up[:, 0])
    r_from_up = np.interp(down[:, 0], up[order, 0], up[order, 1])
    assert np.max(np.abs(r_from_up - down[:, 1])) < 2e-4  # < 0.2 mV: same R(x) curve


def test_phasor_without_rod_is_the_air_coil():
    from drivers.sim.plant import RodSmallSignal

    rod = RodSmallSignal(0.0, 0.0, 4e-7 * math.pi, 50e9, 3.9e7, 4.0e7, 0.49, 1000.0, 7.85e-5, 0.1, 5e-3)
    p = SensingParams(turns_gain=100.0, air_area_ratio=1.0, conductivity_s_per_m=0.0)
    ph = coil_phasor(rod, 1000.0, 50.0, p)
    flux = 4e-7 * math.pi * 2 * 7.85e-5 * 50.0  # mu0 (A_m + A_air) H_s
    assert ph.r_v == pytest.approx(2 * math.pi * 1000.0 * 100.0 * flux / math.sqrt(2), rel=1e-12)
    assert ph.theta_rad == pytest.approx(math.pi / 2)
    assert ph.x == 0


def test_synthesized_carrier_demodulates_to_the_phasor():
    fs, f = 40000.0, 950.0
    n = 40 * 200
    phase = 2 * math.pi * f / fs * np.arange(n)
    v_ph = 0.3 * np.exp(1j * 0.7)
    v = synthesize(phase, v_ph, v_ph)
    x, y, _ = demodulate_signal(v, phase, fs, 1e-3, 4)
    assert math.hypot(x[-1], y[-1]) == pytest.approx(abs(v_ph) / math.sqrt(2), rel=1e-4)
    assert math.atan2(y[-1], x[-1]) == pytest.approx(0.7, abs=1e-4)


def test_carrier_synth_equals_the_reference_synthesis():
    from drivers.sim.sensing import CarrierSynth

    synth = CarrierSynth()
    dphi = 2 * math.pi * 950.0 / 40000.0
    rng = np.random.default_rng(3)
    phase0 = 0.0
    for _ in range(5):
        v0, v1 = complex(*rng.normal(size=2)), complex(*rng.normal(size=2))
        slow = rng.normal(size=40)
        phase = phase0 + np.arange(40) * dphi
        ref = synthesize(phase, v0, v1, slow)
        np.testing.assert_allclose(synth(phase0, dphi, 40, v0, v1, slow), ref, rtol=0, atol=1e-12)
        per_pair = slow[::2]
        ref2 = synthesize(phase, v0, v1, np.repeat(per_pair, 2))
        np.testing.assert_allclose(
            synth(phase0, dphi, 40, v0, v1, per_pair, repeat=2), ref2, rtol=0, atol=1e-12
        )
        phase0 = (phase0 + 40 * dphi) % (2 * math.pi)


def test_no_prandtl_ishlinskii_in_the_plant():
    """The plant is not the controller's model: nothing in drivers/sim uses or imports the control
    core's Prandtl–Ishlinskii model."""
    src = Path(__file__).resolve().parents[3] / "drivers" / "sim"
    for path in src.glob("*.py"):
        text = path.read_text()
        assert not re.search(r"ssgmt_rt\.control|prandtl|ishlinskii|play_operator", text, re.I), path


# ------------------------------------------------------------ the C accelerator vs the Python
def test_the_c_accelerator_is_built():
    """`pip install` builds drivers/sim/_fast.c (setup.py; optional, so an install without a
    compiler still succeeds, slower): on this kind of machine it must be there."""
    assert plant_mod._fast is not None, "drivers.sim._fast not built: pip install -e . again"
    assert plant_mod.ja_advance is plant_mod._fast.ja_advance


def test_ja_advance_and_inverse_langevin_in_c_equal_the_python(params):
    """The C ja_advance and inverse Langevin: bit-identical to the Python, on paths that rise,
    fall, reverse inside an increment and start saturated, and from good and bad guesses."""
    sc = scaled_at(params, 22.0)
    rng = np.random.default_rng(7)
    m_irr, h = 0.0, 0.0
    for _ in range(300):
        h1 = float(rng.uniform(-60e3, 90e3)) if rng.random() < 0.3 else h + float(rng.normal(0, 800))
        args = (h, h1, m_irr, sc.ms_am, sc.a_am, sc.k_am, 100.0)
        got = plant_mod._fast.ja_advance(*args)
        assert got == plant_mod._ja_advance_py(*args)
        m_irr, h = got[0], h1
    for y in [*rng.uniform(-0.999999, 0.999999, 200), 0.0, 1e-9, -0.5]:
        for guess, has in ((0.0, False), (float(rng.normal(0, 5)), True), (1e-4, True)):
            assert plant_mod._fast.inverse_langevin(y, guess, has) == plant_mod._inverse_langevin_py(
                y, guess, has
            )


def test_plant_step_in_c_equals_the_python(params):
    """Plant.step's sub-steps in C: bit-identical to its Python (Plant._step_py) on blocks that take
    each of the three paths (held field, monotone and interpolated, per sub-step), across the
    temperature-law refresh, with a load."""
    plant = Plant(params, current_a=1.0)
    ref = Plant(params, current_a=1.0)
    plant.set_load_force_n(30.0), ref.set_load_force_n(30.0)
    rng = np.random.default_rng(3)
    seen = set()
    i = 1.0
    for b in range(600):
        kind = b % 4
        if kind == 0:
            cur = np.full(4, i)  # held
        elif kind == 1:
            cur = i + np.cumsum(rng.uniform(0, 0.02, 4))  # monotone, small
        elif kind == 2:
            cur = i + rng.normal(0, 0.3, 4)  # reversals: per sub-step
        else:
            cur = i + np.linspace(0, float(rng.normal(0, 2.0)), 4)  # monotone, maybe large
        cur = np.clip(cur, -3.0, 8.0)
        i = float(cur[-1])
        dt = 5e-5 if b < 500 else 2.5e-4  # and a change of sub-step
        got = plant.step(cur, dt)
        want = ref._step_py(cur.tolist(), dt)
        assert tuple(got) == tuple(want)
        assert plant.state == ref.state
        assert plant.small_signal() == ref.small_signal()
        seen.add((got.moved, got.monotone, len(set(got.m_am)) > 1))
    assert plant.state.temperature_c > 22.01  # the laws were refreshed (every 1e-3 K) on the way
    assert {(False, True, False), (True, True, True), (True, False, True)} <= seen


def test_the_c_block_refuses_arrays_it_cannot_use(params):
    """Wrong lengths or dtypes get a clear error, never memory out of bounds."""
    f = plant_mod._fast.block
    ok = (
        np.zeros(4),
        np.zeros(plant_mod._fast.P_N),
        np.zeros(plant_mod._fast.IO_N),
        np.zeros(4),
        np.zeros(4),
    )
    with pytest.raises(ValueError, match="same length"):
        f(ok[0], ok[1], ok[2], np.zeros(3), ok[4])
    with pytest.raises(ValueError, match="fixed lengths"):
        f(ok[0], np.zeros(3), *ok[2:])
    with pytest.raises(TypeError, match="float64"):
        f(np.zeros(4, dtype=np.float32), *ok[1:])
    with pytest.raises(TypeError):
        f(*ok[:4])


def test_without_the_c_accelerator_the_plant_runs_its_python(params, monkeypatch):
    """An install without a compiler (no drivers.sim._fast): the plant steps with its Python, to
    the same result."""
    with_c = Plant(params, current_a=1.0)
    currents = [np.full(4, 1.0 + 0.5 * math.sin(k / 7.0)) for k in range(50)]
    want = [tuple(with_c.step(cur, 5e-5)) for cur in currents]
    monkeypatch.setattr(plant_mod, "_fast", None)
    monkeypatch.setattr(plant_mod, "_inverse_langevin", plant_mod._inverse_langevin_py)
    without = Plant(params, current_a=1.0)
    assert not hasattr(without, "_par")
    assert [tuple(without.step(cur, 5e-5)) for cur in currents] == want
    assert with_c.state == without.state


def test_a_plant_stepped_in_c_and_in_python_in_turn_stays_the_same(params):
    """The C path and the Python path keep their cached laws apart: a plant stepped by either in
    turn (as a test or a debugging session may) gives what one stepped by the Python alone gives."""
    mixed = Plant(params, current_a=1.0)
    ref = Plant(params, current_a=1.0)
    for k in range(300):
        cur = [1.0 + 0.6 * math.sin(k / 9.0)] * 4
        dt = 5e-5 if k < 200 else 1e-4
        got = mixed.step(cur, dt) if (k // 7) % 2 else mixed._step_py(cur, dt)
        assert tuple(got) == tuple(ref._step_py(cur, dt))
    assert mixed.state == ref.state
