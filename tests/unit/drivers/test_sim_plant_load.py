"""The simulated rod under a load: the stress change from the calibrated preload enters the
magnetisation (drivers/sim/plant.py, docs/SIM-RIG.md), so the sensing coil sees a cutting load."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

import drivers.sim.plant as plant_mod
from drivers.sim.plant import Plant
from drivers.sim.rig import SimRig, load_sim_config

AREA_M2 = math.pi * 5e-3**2


@pytest.fixture(scope="module")
def cfg():
    return load_sim_config()


def with_gain(cfg, gain):
    return replace(cfg, plant=replace(cfg.plant, stress=replace(cfg.plant.stress, villari_gain=gain)))


def strain_curve(params, load_n, fields_am):
    """Quasi-static magnetostriction (ppm) along a rising field from the demagnetised rod under a
    held load, as a maker measures strain against field at a prestress."""
    plant = Plant(params)
    plant.set_load_force_n(load_n)
    out = []
    for h in fields_am:
        plant.move_quasi_static(plant.current_for_field_a(h))
        out.append(plant.free_strain(plant.state.m_am) * 1e6)
    return np.array(out)


def test_strain_against_field_at_several_prestresses_has_the_published_shape(cfg):
    """Terfenol-D makers' curves at rising prestress: less strain at low field, the steep region
    and saturation pushed to higher fields, the curves closing up towards saturation."""
    fields = np.linspace(0.0, 200e3, 81)
    loads = (0.0, 300.0, 600.0)  # + 0, 3.8, 7.6 MPa on the calibrated ~8 MPa
    curves = [strain_curve(cfg.plant, f, fields) for f in loads]
    i15, i30 = np.searchsorted(fields, 15e3), np.searchsorted(fields, 30e3)
    for lo, hi in zip(curves, curves[1:]):
        assert hi[i15] < 0.9 * lo[i15] and hi[i30] < 0.9 * lo[i30]
        assert np.all(hi[1:] < lo[1:])
    ref_top = curves[0][-1]

    def field_for(curve, frac):
        return float(np.interp(frac * ref_top, curve, fields))

    for frac in (0.3, 0.5, 0.8):  # the field to reach a strain rises with the prestress
        got = [field_for(c, frac) for c in curves]
        assert got[0] + 2e3 < got[1] < got[2] - 2e3, (frac, got)
    gaps = [curves[0][k] - curves[2][k] for k in (i30, -1)]
    assert gaps[1] < 0.5 * gaps[0]  # the curves close up towards saturation


def test_magnetisation_at_constant_field_falls_with_compression(cfg):
    """Villari: compression lowers M at a held field, a pull (down to the lost preload) raises it."""
    plant = Plant(cfg.plant)
    plant.move_quasi_static(plant.current_for_field_a(40e3))
    i = plant.state.h_am
    m = {}
    for load in (0.0, -300.0, 100.0, 200.0, 300.0):
        plant.set_load_force_n(load)
        plant.move_quasi_static(plant.current_for_field_a(i))
        m[load] = plant.state.m_am
    assert m[-300.0] > m[0.0] > m[100.0] > m[200.0] > m[300.0]
    assert (m[0.0] - m[300.0]) / m[0.0] > 0.03
    # a load-blind rod (the plant before this model) does not move
    blind = Plant(with_gain(cfg, 0.0).plant)
    blind.move_quasi_static(blind.current_for_field_a(40e3))
    m0 = blind.state.m_am
    blind.set_load_force_n(300.0)
    blind.move_quasi_static(blind.current_for_field_a(40e3))
    assert blind.state.m_am == pytest.approx(m0, rel=1e-12)


def lockin_r_step(cfg, h_am, load_n):
    """Mean lock-in R (V) before and after a load step at a held coil current, and R's noise."""
    rig = SimRig(cfg)
    rig.open(1e-3)
    rig.enable_output(True)
    i_a = rig.plant.current_for_field_a(h_am)

    def r_v(ticks):
        out = []
        for _ in range(ticks):
            rig.write(i_a)  # every tick: the amplifier's watchdog
            out.append(rig.read().lockin_r_v)
        return np.array(out[-200:])

    before = r_v(500)
    assert abs(rig.plant.state.h_am - h_am) < 500.0
    rig.set_load_force_n(load_n)
    after = r_v(500)
    return before.mean(), after.mean(), before.std()


@pytest.mark.parametrize("h_am", [24e3, 30e3])
def test_the_lock_in_r_moves_with_a_100n_load_step(cfg, h_am):
    """The sensing coil sees the load; on the load-blind rod it did not."""
    r0, r1, noise = lockin_r_step(cfg, h_am, 100.0)
    assert abs(r1 - r0) > 0.5e-3 and abs(r1 - r0) > 20 * noise, (r0, r1, noise)
    b0, b1, bnoise = lockin_r_step(with_gain(cfg, 0.0), h_am, 100.0)
    assert abs(b1 - b0) < 4 * bnoise / math.sqrt(50)


def run_blocks(plant, blocks, with_loads):
    out = []
    for cur, loads in blocks:
        out.append(tuple(plant.step(cur, 5e-5, loads if with_loads else None)))
    return out


def test_without_a_load_the_plant_is_bit_identical_whatever_the_stress_law(cfg):
    """Zero load: the unloaded paths, whatever the Villari gain and whether loads are passed as
    zeros per sub-step or not at all."""
    rng = np.random.default_rng(4)
    blocks = [(1.0 + 0.8 * math.sin(k / 11.0) + rng.normal(0, 0.05, 20), np.zeros(20)) for k in range(300)]
    ref = Plant(with_gain(cfg, 0.0).plant, current_a=1.0)
    want = run_blocks(ref, blocks, False)
    for gain, with_loads in ((1.0, False), (1.0, True), (2.5, True)):
        plant = Plant(with_gain(cfg, gain).plant, current_a=1.0)
        assert run_blocks(plant, blocks, with_loads) == want
        assert plant.state == ref.state and plant.small_signal() == ref.small_signal()


def test_the_load_compresses_and_releases_through_the_magnetisation(cfg):
    """A held 100 N load: the tool yields more than the elastic F/k_t (the magnetisation falls
    with the stress); the load released, the rod returns to within its hysteresis."""
    plant = Plant(cfg.plant, current_a=0.7)
    for _ in range(200):
        plant.step(np.full(20, 0.7), 5e-5)
    x0, m0 = plant.displacement_m(), plant.state.m_am
    k_t = plant.small_signal().k_t_n_per_m
    plant.set_load_force_n(100.0)
    for _ in range(200):
        plant.step(np.full(20, 0.7), 5e-5)
    assert plant.state.m_am < m0
    assert x0 - plant.displacement_m() > 1.2 * 100.0 / k_t
    assert plant.force_on_sensor_n() == pytest.approx(
        cfg.plant.mechanics.preload_n + cfg.plant.mechanics.k_disc_n_per_m * plant.state.x_m + 100.0
    )
    plant.set_load_force_n(0.0)
    for _ in range(200):
        plant.step(np.full(20, 0.7), 5e-5)
    assert plant.small_signal() == plant._small_signal_at(plant.state.h_eq_am)  # unloaded laws again
    assert abs(plant.displacement_m() - x0) < 0.5 * (100.0 / k_t)


def test_ja_effective_in_c_equals_the_python(cfg):
    sc = plant_mod.scaled_at(cfg.plant, 22.0)
    rng = np.random.default_rng(11)
    m_irr, h_ja, m = 0.0, 0.0, 0.0
    for _ in range(400):
        h = float(rng.uniform(-20e3, 120e3)) if rng.random() < 0.2 else h_ja + float(rng.normal(0, 900))
        alpha = float(rng.uniform(-0.12, 0.05))
        args = (h, alpha, h_ja, m_irr, m, sc.ms_am, sc.a_am, sc.k_am, cfg.plant.ja.c, 100.0)
        got = plant_mod._fast.ja_effective(*args)
        assert got == plant_mod._ja_effective_py(*args)
        x, mi, man = got
        m_model = cfg.plant.ja.c * man + (1 - cfg.plant.ja.c) * mi
        assert abs(x - h - alpha * m_model) < 1e-3  # the fixed point H_e = H + alpha M
        h_ja, m_irr, m = x, mi, m_model


def test_plant_step_under_varying_loads_in_c_equals_the_python(cfg, monkeypatch):
    """The loaded path of the C block against Plant._step_py with every helper in Python: loads
    varying within blocks, held loads stepped and released, a pull beyond the preload."""
    plant = Plant(cfg.plant, current_a=1.0)
    ref = Plant(cfg.plant, current_a=1.0)
    monkeypatch.setattr(plant_mod, "ja_advance", plant_mod._ja_advance_py)
    monkeypatch.setattr(plant_mod, "_ja_effective", plant_mod._ja_effective_py)
    rng = np.random.default_rng(8)
    i = 1.0
    for b in range(400):
        cur = np.clip(i + np.cumsum(rng.normal(0, 0.05, 4)), -2.0, 6.0)
        i = float(cur[-1])
        kind = b % 5
        loads = None
        if kind == 0:
            loads = 80.0 + 40.0 * np.sin(np.arange(4) + b) + rng.normal(0, 5, 4)  # cutting-like
        elif kind == 1:
            load = float(rng.choice([0.0, 100.0, 300.0, -900.0, 1500.0]))
            plant.set_load_force_n(load)
            ref.set_load_force_n(load)
        elif kind == 2:
            loads = np.zeros(4)
        got = plant.step(cur, 5e-5, loads)
        want = ref._step_py(cur.tolist(), 5e-5, None if loads is None else loads.tolist())
        assert tuple(got) == tuple(want)
        assert plant.state == ref.state and plant.small_signal() == ref.small_signal()
        assert plant.force_on_sensor_n() == ref.force_on_sensor_n()
        assert all(math.isfinite(v) for v in got.m_am)
