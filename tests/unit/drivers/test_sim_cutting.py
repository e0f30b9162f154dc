"""The cutting process of the simulated rig (drivers/sim/cutting.py) and its hook into the rig."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from drivers.sim.cutting import MATERIALS, CuttingConfig, CuttingProcess
from drivers.sim.rig import SimRig, load_sim_config
from ssgmt_rt.config import ConfigError, load_section

DT = 5e-5


def config(**kw) -> CuttingConfig:
    return load_section(CuttingConfig, kw, "cutting")


def run(proc, seconds, x_of_t=lambda t: 0.0, n=20):
    """Forces over ``seconds`` in blocks of n sub-steps, the tool at x_of_t(block start)."""
    out = []
    for b in range(int(round(seconds / (n * DT)))):
        t0 = b * n * DT
        out.append(proc.forces_n(t0, DT, n, x_of_t(t0)))
    return np.concatenate(out)


def test_constant_and_stepped_force():
    f = run(CuttingProcess(config(engage_at_s=0.1, force_n=50.0, step_n=100.0, step_at_s=0.3)), 0.5)
    t = DT * np.arange(len(f))
    assert np.all(f[t < 0.1] == 0.0)
    assert np.all(f[(t >= 0.1) & (t < 0.3)] == 50.0)
    assert np.all(f[t >= 0.3] == 150.0)


def test_depth_force_is_specific_force_times_chip_area_and_grows_as_the_tool_pushes_in():
    cfg = config(material="steel", depth_mm=0.5, feed_mm_per_rev=0.1, radial_ratio=0.4)
    main_n = MATERIALS["steel"] * 0.5 * 0.1  # k_s a_p f: ~100 N for steel finishing
    assert 90.0 < main_n < 120.0
    proc = CuttingProcess(cfg)
    x0 = 40e-6
    assert proc.forces_n(0.0, DT, 1, x0)[0] == pytest.approx(0.4 * main_n)
    # the tool 20 µm further in: 20 µm more depth; 0.6 mm back out: out of the material
    k_n_per_m = 0.4 * MATERIALS["steel"] * 0.1 * 1e3
    assert proc.forces_n(0.0, DT, 1, x0 + 20e-6)[0] == pytest.approx(0.4 * main_n + k_n_per_m * 20e-6)
    assert proc.forces_n(0.0, DT, 1, x0 - 0.6e-3)[0] == 0.0
    alu = CuttingProcess(config(material="aluminium", depth_mm=0.5, feed_mm_per_rev=0.1))
    assert alu.forces_n(0.0, DT, 1, 0.0)[0] < 0.5 * proc.forces_n(0.0, DT, 1, x0)[0]


def test_depth_follows_the_true_tool_position_in_the_rig():
    """In the rig: the tool pushed further in (more current) cuts deeper, and the force on the
    force sensor grows by k_s f radial_ratio per metre."""
    cfg = load_sim_config()
    cut = config(material="steel", depth_mm=0.5, feed_mm_per_rev=0.1, engage_at_s=0.05)
    from dataclasses import replace

    rig = SimRig(replace(cfg, cutting=cut))
    rig.open(1e-3)
    rig.enable_output(True)

    def hold(current_a):
        xs, fs = [], []
        for k in range(400):
            rig.write(current_a)
            s = rig.read()
            if k >= 300:
                xs.append(rig.true_displacement_m())
                fs.append(s.force_n)
        return np.mean(xs), np.mean(fs)

    x_a, f_a = hold(0.5)
    x_b, f_b = hold(1.5)
    assert x_b > x_a + 10e-6
    k_cut = 0.4 * MATERIALS["steel"] * 0.1 * 1e3
    k_disc = cfg.plant.mechanics.k_disc_n_per_m
    assert (f_b - f_a) == pytest.approx((k_cut + k_disc) * (x_b - x_a), rel=0.05)


def spectrum(f, fs):
    f = f - f.mean()
    amp = np.abs(np.fft.rfft(f * np.hanning(len(f)))) / (len(f) / 4)
    return np.fft.rfftfreq(len(f), 1 / fs), amp


def test_spindle_harmonics_at_their_frequencies():
    cfg = config(
        force_n=100.0,
        spindle_hz=25.0,
        harmonics=[{"order": 2, "amplitude_rel": 0.2}, {"order": 10, "amplitude_rel": 0.05, "phase_deg": 30}],
    )
    f = run(CuttingProcess(cfg), 2.0)
    freq, amp = spectrum(f, 1 / DT)
    near = (abs(freq - 50.0) < 3) | (abs(freq - 250.0) < 3)
    assert amp[~near].max() < 0.01 * amp.max()  # nothing else
    assert amp[np.argmin(abs(freq - 50.0))] == pytest.approx(20.0, rel=0.05)
    assert amp[np.argmin(abs(freq - 250.0))] == pytest.approx(5.0, rel=0.05)
    assert f.mean() == pytest.approx(100.0, rel=1e-3)


def test_random_variation_is_seeded_with_its_rms_and_bandwidth():
    cfg = config(force_n=100.0, noise_rel=0.05, noise_bandwidth_hz=100.0, seed=3)
    a, b = run(CuttingProcess(cfg), 4.0), run(CuttingProcess(cfg), 4.0)
    assert np.array_equal(a, b)
    other = run(CuttingProcess(config(force_n=100.0, noise_rel=0.05, noise_bandwidth_hz=100.0, seed=4)), 4.0)
    assert not np.array_equal(a, other)
    assert np.std(a / 100.0) == pytest.approx(0.05, rel=0.15)
    freq, amp = spectrum(a, 1 / DT)
    low = np.mean(amp[(freq > 5) & (freq < 30)] ** 2)
    high = np.mean(amp[(freq > 1000) & (freq < 2000)] ** 2)
    assert high < low / 50  # a first-order roll-off above 100 Hz


@pytest.mark.parametrize(
    "entry, key, bound",
    [
        ({"force_n": -5.0}, "cutting.force_n", ">= 0"),
        ({"depth_mm": 11.0}, "cutting.depth_mm", "<= 10"),
        ({"feed_mm_per_rev": 0.0}, "cutting.feed_mm_per_rev", "> 0"),
        ({"material": "wood"}, "cutting.material", "must be one of"),
        ({"noise_rel": 0.9}, "cutting.noise_rel", "<= 0.5"),
        ({"harmonics": [{"order": 0}], "spindle_hz": 10.0}, "cutting.harmonics[0].order", ">= 1"),
        ({"harmonics": [{"order": 2}]}, "cutting.spindle_hz", "> 0 when harmonics"),
        ({"depth_mm": 0.5}, "cutting.material", "needs a material"),
        ({"speed": 3}, "cutting.speed", "unknown key"),
    ],
)
def test_bad_cutting_config_is_refused_naming_the_key_and_bound(entry, key, bound):
    with pytest.raises(ConfigError) as exc:
        config(**entry)
    assert exc.value.key == key and bound in str(exc.value)


def test_without_a_cutting_process_the_rig_is_unchanged():
    """A configured-but-inactive process, or one not yet engaged, leaves the rig bit for bit."""
    from dataclasses import replace

    cfg = load_sim_config()
    rigs = [
        SimRig(cfg),
        SimRig(replace(cfg, cutting=config(force_n=80.0, engage_at_s=0.2))),
        SimRig(replace(cfg, cutting=config(material="steel"))),
    ]
    reads = []
    for rig in rigs:
        rig.open(1e-3)
        rig.enable_output(True)
        out = []
        for k in range(300):
            rig.write(1.0 + 0.5 * math.sin(k / 20))
            out.append(dataclasses.astuple(rig.read()))
        reads.append(out)
    assert reads[0][:199] == reads[1][:199] and reads[0] == reads[2]
    assert reads[1][250][9] > reads[0][250][9] + 70.0  # force_n: the cut engaged at 0.2 s


def test_a_bad_cutting_section_in_a_scenario_is_one_line_naming_the_key(tmp_path):
    """As a user types it: ``ssgmt simulate`` refuses the scenario before any run."""
    import os
    import subprocess
    import sys

    bad = tmp_path / "bad.yaml"
    bad.write_text(
        "trajectory: {kind: sine, amplitude_um: 20, frequency_hz: 3, offset_um: 40}\n"
        "cutting: {material: steel, depth_mm: 12}\n"
    )
    proc = subprocess.run(
        [sys.executable, "-m", "ssgmt_rt", "simulate", str(bad)],
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, "SSGMT_CACHE_DIR": str(tmp_path)},
    )
    assert proc.returncode == 2
    assert proc.stderr.strip() == "ssgmt simulate: error: cutting.depth_mm: must be <= 10, got 12.0"


def test_the_scenario_files_parse():
    from pathlib import Path
    from ssgmt_rt.experiments.scenario import load_scenario

    root = Path(__file__).resolve().parents[3] / "config" / "scenarios"
    for name in (
        "load100_step_3hz",
        "load300_step_3hz",
        "cut_al_finish_3hz",
        "cut_steel_finish_3hz",
        "load_periodic_2x10x_3hz",
    ):
        sc = load_scenario(root / f"{name}.yaml")
        cut = load_section(CuttingConfig, sc.cutting, "cutting")
        assert cut.active and sc.trajectory["frequency_hz"] == 3 and sc.mode == "hybrid"
