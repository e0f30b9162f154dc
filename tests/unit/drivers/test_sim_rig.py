"""SimRig: the composed simulated rig behind drivers.interface.Rig."""

from __future__ import annotations

import math
from dataclasses import astuple, replace

import numpy as np
import pytest

from drivers.interface import DemodSettings, Flag, Rig, RigError
from drivers.registry import rig_from_config
from drivers.sim.rig import SimRig, SimRigConfig, load_sim_config
from ssgmt_rt.config import ConfigError, default_config_path, read_yaml


@pytest.fixture(scope="module")
def cfg() -> SimRigConfig:
    return load_sim_config()


def opened(cfg, **over) -> SimRig:
    rig = SimRig(replace(cfg, **over))
    rig.open(1e-3)
    rig.enable_output(True)
    return rig


def run(rig, currents):
    out = []
    for c in currents:
        rig.write(float(c))
        out.append(rig.read())
    return out


def test_registry_builds_the_sim_rig_from_the_default_config():
    rig = rig_from_config(read_yaml(default_config_path())["rig"])
    assert isinstance(rig, SimRig) and isinstance(rig, Rig)
    caps = rig.open(1e-3)
    assert caps.simulated and caps.has_reference_displacement and caps.period_s == 1e-3
    assert caps.lockin_frequency_hz == 950.0


def test_read_advances_exactly_one_period(cfg):
    rig = SimRig(cfg)
    rig.open(5e-4)
    rig.enable_output(True)
    s = run(rig, [0.0] * 10)
    assert [x.seq for x in s] == list(range(1, 11))
    assert s[-1].t_s == pytest.approx(10 * 5e-4)
    assert rig.time_s == pytest.approx(5e-3)


@pytest.mark.parametrize("period", [5e-5, 0.02, 1.234e-3, float("nan")])
def test_open_rejects_bad_periods(cfg, period):
    with pytest.raises(ValueError, match="period_s"):
        SimRig(cfg).open(period)


def test_read_before_open_and_after_close_raise(cfg):
    rig = SimRig(cfg)
    with pytest.raises(RigError, match="before open"):
        rig.read()
    rig.open(1e-3)
    rig.close()
    rig.close()  # idempotent
    with pytest.raises(RigError):
        rig.read()


def test_write_converts_amperes_to_amplifier_volts(cfg):
    rig = opened(cfg, amplifier=replace(cfg.amplifier, gain_a_per_v=2.0))
    rig.write(1.0)
    assert rig.amplifier.input_v == 0.5
    s = run(rig, [1.0] * 5)[-1]
    assert s.current_a == pytest.approx(1.0)
    assert s.amp_voltage_v == pytest.approx(1.0 * cfg.plant.coil.resistance_ohm, rel=1e-6)
    with pytest.raises(ValueError, match="finite"):
        rig.write(float("nan"))


def test_same_seed_same_run_bit_for_bit(cfg):
    cmds = 0.5 + 0.3 * np.sin(np.linspace(0, 6, 400))
    a = [astuple(s) for s in run(opened(cfg, seed=7), cmds)]
    b = [astuple(s) for s in run(opened(cfg, seed=7), cmds)]
    c = [astuple(s) for s in run(opened(cfg, seed=8), cmds)]
    assert a == b
    assert a != c


def test_variation_draws_a_different_unit_per_seed(cfg):
    nominal = SimRig(cfg).plant.params
    u1 = SimRig(replace(cfg, variation=0.1, seed=1)).plant.params
    u1b = SimRig(replace(cfg, variation=0.1, seed=1)).plant.params
    u2 = SimRig(replace(cfg, variation=0.1, seed=2)).plant.params
    assert u1 == u1b and u1 != u2 and u1 != nominal
    assert 0.9 <= u1.ja.ms_am / nominal.ja.ms_am <= 1.1


def test_lockin_reads_the_sensing_coil_at_the_operating_point(cfg):
    s = run(opened(cfg), [0.0] * 100)[-1]
    assert 0.25 < s.lockin_r_v < 0.45  # hundreds of mV, as in the paper
    assert s.lockin_r_v == pytest.approx(math.hypot(s.lockin_x_v, s.lockin_y_v))
    assert s.flags == Flag.NONE


def test_output_off_means_no_excitation_and_no_current(cfg):
    rig = SimRig(cfg)
    rig.open(1e-3)  # output stays off after open
    s = run(rig, [1.0] * 50)[-1]
    assert s.flags & Flag.AMP_DISABLED
    assert s.current_a == 0.0
    assert s.lockin_r_v < 1e-3  # noise only


def test_watchdog_zeroes_the_output_without_fresh_commands(cfg):
    rig = opened(cfg)
    run(rig, [1.0] * 20)
    flags = Flag.NONE
    for _ in range(int(cfg.amplifier.watchdog_s / 1e-3) + 20):
        s = rig.read()  # no write
        flags |= s.flags
    assert flags & Flag.WATCHDOG_TRIPPED
    assert abs(s.current_a) < 1e-3


@pytest.mark.parametrize("coupling, overload", [(1.0, True), (0.01, False)])
def test_drive_induced_voltage_reaches_the_lockin(cfg, coupling, overload):
    """A 2 A step induces ~20 V in an uncompensated sensing coil (over the 1 V input range); the
    default compensated coil passes 1 % of it."""
    rig = opened(cfg, sensing=replace(cfg.sensing, drive_coupling=coupling))
    run(rig, [0.0] * 20)
    flags = Flag.NONE
    for s in run(rig, [2.0] * 5):
        flags |= s.flags
    assert bool(flags & Flag.LOCKIN_OVERLOAD) is overload


def test_ambient_and_settle_thermal(cfg):
    rig = opened(cfg)
    x22 = run(rig, [0.0] * 50)[-1]
    rig.set_ambient_c(70.0)
    rig.settle_thermal()
    s = run(rig, [0.0] * 50)[-1]
    assert s.temperature_c == pytest.approx(70.0, abs=0.06)
    assert rig.temperature_c() == pytest.approx(70.0)
    assert s.ref_displacement_m < x22.ref_displacement_m - 15e-6  # thermal contraction
    with pytest.raises(ValueError, match="ambient_c"):
        rig.set_ambient_c(500.0)


def test_load_force_reaches_the_force_sensor_and_the_tool(cfg):
    rig = opened(cfg)
    s0 = run(rig, [0.5] * 100)
    x0 = rig.true_displacement_m()
    rig.set_load_force_n(300.0)
    s1 = run(rig, [0.5] * 100)
    assert rig.true_displacement_m() < x0 - 5e-6
    f0 = np.mean([s.force_n for s in s0[-50:]])
    f1 = np.mean([s.force_n for s in s1[-50:]])
    k_disc = cfg.plant.mechanics.k_disc_n_per_m
    assert f1 - f0 == pytest.approx(300.0 + k_disc * (rig.true_displacement_m() - x0), abs=0.5)


def test_true_displacement_has_no_carrier_and_laser_has_noise(cfg):
    rig = opened(cfg)
    run(rig, [0.3] * 200)
    true, laser = [], []
    for s in run(rig, [0.3] * 300):
        true.append(rig.true_displacement_m())
        laser.append(s.ref_displacement_m)
    assert np.std(true) < 1e-10
    assert 5e-9 < np.std(laser) < 30e-9
    assert np.mean(laser) == pytest.approx(np.mean(true), abs=3e-9)


def test_lockin_frequency_needs_twenty_samples_per_period(cfg):
    rig = opened(cfg, waveform_oversample=1)  # 20 kSa/s: 1250 Hz has only 16
    rig.lockin.configure(replace(rig.lockin.settings(), frequency_hz=1250.0))
    with pytest.raises(RigError, match="20 waveform samples"):
        rig.read()


@pytest.mark.parametrize(
    "key, value, expect",
    [
        ("plant", {"ja": {"k_am": -1.0}}, "rig.plant.ja.k_am"),
        ("plant", {"ja": {"kk": 1.0}}, "rig.plant.ja.kk"),
        ("lockin", {"order": 9}, "rig.lockin.order"),
        ("sensing", {"drive_coupling": 2.0}, "rig.sensing.drive_coupling"),
        ("amplifier", {"current_limit_a": 20.0}, "rig.amplifier"),
        ("variation", 0.7, "rig.variation"),
        ("plant_hz", "fast", "rig.plant_hz"),
    ],
)
def test_config_errors_name_the_key(key, value, expect):
    section = dict(read_yaml(default_config_path())["rig"])
    section.pop("driver")
    if isinstance(value, dict):
        sub = dict(section.get(key, {}))
        for k, v in value.items():
            sub[k] = {**sub.get(k, {}), **v} if isinstance(v, dict) else v
        section[key] = sub
    else:
        section[key] = value
    with pytest.raises(ConfigError) as err:
        SimRig.from_config(section, "rig")
    assert err.value.key.startswith(expect), err.value


def test_default_config_file_is_complete_and_valid():
    """Every parameter lives in config/sim.yaml: each field of the config tree is spelled out."""
    import dataclasses

    data = read_yaml(default_config_path())["rig"]

    def walk(obj, mapping, prefix):
        for f in dataclasses.fields(obj):
            assert f.name in mapping, f"{prefix}.{f.name} missing from config/sim.yaml"
            value = getattr(obj, f.name)
            if dataclasses.is_dataclass(value):
                walk(value, mapping[f.name], f"{prefix}.{f.name}")

    cfg = load_sim_config()
    walk(cfg, data, "rig")
    assert cfg == SimRig.from_config({k: v for k, v in data.items() if k != "driver"}).config


def test_lockin_frequency_sweep_through_the_emulator(cfg):
    """The experiments retune the oscillator through rig.lockin; R follows the resonance."""
    rig = opened(cfg)
    run(rig, [0.0] * 50)
    r = {}
    for f in (750.0, 950.0, 1250.0):
        rig.lockin.configure(replace(rig.lockin.settings(), frequency_hz=f))
        r[f] = np.mean([s.lockin_r_v for s in run(rig, [0.0] * 30)[-10:]])
    assert r[950.0] > r[750.0] and r[950.0] > r[1250.0]
    assert isinstance(rig.lockin.settings(), DemodSettings)
