"""The simulated spindle and its encoder (drivers/sim/spindle.py, ``rig.spindle``)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drivers.interface import RigError
from drivers.sim.rig import SimRig
from drivers.sim.spindle import SpindleModel, SpindleParams
from ssgmt_rt.config import ConfigError, default_config_path, load_section, read_yaml

P = 1e-3
TWO_PI = 2.0 * math.pi


def rig_with(**spindle) -> SimRig:
    section = {k: v for k, v in read_yaml(default_config_path())["rig"].items() if k != "driver"}
    section["spindle"] = {**section["spindle"], "enabled": True, **spindle}
    rig = SimRig.from_config(section)
    rig.open(P)
    return rig


def model(**kw) -> SpindleModel:
    return SpindleModel(SpindleParams(enabled=True, **kw), np.random.default_rng(3))


def test_angle_is_the_true_angle_at_the_latch_floored_to_a_count():
    m = model(speed_rpm=1500.0, counts_per_rev=4096, latency_s=1e-3)
    q = TWO_PI / 4096
    for k in range(1, 200):
        t = k * P
        r = m.read(t, P)
        true = m.angle_rad(t - 1e-3)
        err = (true - r.angle_rad) % TWO_PI
        assert 0.0 <= err < q + 1e-12  # floor quantisation: 0 .. 1 count behind
        assert r.latch_t_s == pytest.approx(t - 1e-3)
        assert r.angle_rad / q == pytest.approx(round(r.angle_rad / q), abs=1e-9)


def test_latency_shifts_the_angle_by_speed_times_latency():
    early, late = model(speed_rpm=600.0, latency_s=0.0), model(speed_rpm=600.0, latency_s=2e-3)
    a = early.read(0.5, P).angle_rad
    b = late.read(0.5, P).angle_rad
    assert (a - b) % TWO_PI == pytest.approx(TWO_PI * 10.0 * 2e-3, abs=2 * TWO_PI / 16384)


def test_index_counts_whole_revolutions_forward_and_reverse():
    m = model(speed_rpm=3000.0)  # 50 rev/s: 0.05 rev per tick
    revs = [m.read(k * P, P).revs for k in range(1, 101)]
    assert revs[-1] == math.floor(m.revolutions(0.1 - 1e-3)) == 4
    assert all(b - a in (0, 1) for a, b in zip(revs, revs[1:]))
    back = model(speed_rpm=-3000.0)
    rev_back = [back.read(k * P, P).revs for k in range(1, 101)]
    assert rev_back[-1] == -5 and all(b - a in (0, -1) for a, b in zip(rev_back, rev_back[1:]))


def test_speed_is_the_count_difference_over_a_period():
    m = model(speed_rpm=1500.0, counts_per_rev=16384)
    speeds = [m.read(k * P, P).speed_hz for k in range(1, 51)]
    quantum = 1.0 / (16384 * P)  # one count per period
    assert all(abs(s - 25.0) <= quantum + 1e-9 for s in speeds)
    assert np.mean(speeds) == pytest.approx(25.0, abs=quantum / 10)


def test_ramp_reaches_its_speed_and_the_angle_is_the_integral():
    m = model(speed_rpm=600.0, ramp_to_rpm=1200.0, ramp_start_s=0.1, ramp_duration_s=0.2)
    assert m.speed_hz(0.05) == pytest.approx(10.0)
    assert m.speed_hz(0.2) == pytest.approx(15.0)
    assert m.speed_hz(0.5) == pytest.approx(20.0)
    # 10 rev/s for 0.1 s, the mean 15 rev/s for 0.2 s, 20 rev/s after
    assert m.revolutions(0.3) == pytest.approx(1.0 + 3.0, abs=1e-12)
    assert m.revolutions(0.4) == pytest.approx(6.0, abs=1e-12)


def test_wobble_is_seeded_bounded_and_integrated_exactly():
    p = SpindleParams(enabled=True, speed_rpm=1500.0, wobble_fraction=0.03, wobble_hz=2.0)
    a, b = SpindleModel(p, np.random.default_rng(1)), SpindleModel(p, np.random.default_rng(1))
    c = SpindleModel(p, np.random.default_rng(2))
    t = np.linspace(0.0, 1.0, 201)
    sa = np.array([a.speed_hz(x) for x in t])
    assert np.array_equal(sa, [b.speed_hz(x) for x in t])
    assert not np.array_equal(sa, [c.speed_hz(x) for x in t])
    assert sa.max() == pytest.approx(25.0 * 1.03, rel=2e-3) and sa.min() == pytest.approx(
        25.0 * 0.97, rel=2e-3
    )
    # the closed-form angle against a fine trapezoid of the speed
    tt = np.linspace(0.0, 0.7, 70001)
    v = np.array([a.speed_hz(x) for x in tt])
    assert a.revolutions(0.7) == pytest.approx(np.trapezoid(v, tt), abs=1e-7)


def test_set_speed_stops_the_spindle_and_the_angle_stays_continuous():
    m = model(speed_rpm=1200.0)
    r_before = m.revolutions(0.5)
    m.set_speed_rpm(0.5, 0.0, ramp_s=0.1)
    assert m.revolutions(0.5) == pytest.approx(r_before, abs=1e-12)
    assert m.speed_hz(0.55) == pytest.approx(10.0)
    assert m.speed_hz(0.7) == 0.0
    assert m.revolutions(1.0) == pytest.approx(r_before + 1.0, abs=1e-12)  # 20 -> 0 rev/s in 0.1 s
    with pytest.raises(ValueError, match="rpm must be within"):
        m.set_speed_rpm(1.0, 1e6)


def test_encoder_faults_a_count_jump_and_a_lost_index():
    m = model(speed_rpm=1500.0)
    a = m.read(0.010, P)
    m.inject_count_jump(100)
    b = m.read(0.011, P)
    step = (b.angle_rad - a.angle_rad) % TWO_PI
    assert step == pytest.approx(TWO_PI * (0.025 + 100 / 16384), abs=2 * TWO_PI / 16384)
    m.set_index_lost(True)
    revs = {m.read(k * P, P).revs for k in range(12, 200)}
    assert revs == {b.revs}  # no index pulse counted any more


def test_the_rig_carries_the_spindle_and_its_controls():
    rig = rig_with(speed_rpm=1500.0, latency_s=0.5e-3)
    caps = rig.capabilities()
    assert caps.has_spindle and caps.spindle_counts_per_rev == 16384
    for _ in range(40):
        s = rig.read()
    true = (rig.true_spindle_revolutions(s.spindle_latch_t_s) % 1.0) * TWO_PI
    assert (true - s.spindle_angle_rad) % TWO_PI < TWO_PI / 16384 + 1e-12
    assert s.t_s - s.spindle_latch_t_s == pytest.approx(0.5e-3)
    rig.set_spindle_speed_rpm(0.0)
    for _ in range(5):
        s = rig.read()
    assert s.spindle_speed_hz == 0.0
    rig.spindle_encoder_fault(index_lost=True, jump_counts=7)


def test_without_a_spindle_the_fields_are_nan_and_the_controls_say_so():
    rig = SimRig.from_file()
    caps = rig.open(P)
    assert not caps.has_spindle and caps.spindle_counts_per_rev == 0
    s = rig.read()
    assert math.isnan(s.spindle_angle_rad) and math.isnan(s.spindle_speed_hz) and s.spindle_revs == 0
    with pytest.raises(RigError, match="rig.spindle.enabled"):
        rig.set_spindle_speed_rpm(100.0)


def test_the_spindle_leaves_the_plant_bit_for_bit():
    plain, spun = SimRig.from_file(), rig_with(speed_rpm=900.0, wobble_fraction=0.02)
    plain.open(P)
    for rig in (plain, spun):
        rig.enable_output(True)
    for k in range(30):
        for rig in (plain, spun):
            rig.write(0.5 + 0.01 * k)
        a, b = plain.read(), spun.read()
        assert (a.lockin_r_v, a.current_a, a.ref_displacement_m) == (
            b.lockin_r_v,
            b.current_a,
            b.ref_displacement_m,
        )


@pytest.mark.parametrize(
    "key, value, expect",
    [
        ("speed_rpm", 20000.0, "rig.spindle.speed_rpm: must be <= 12000"),
        ("counts_per_rev", 2, "rig.spindle.counts_per_rev: must be >= 4"),
        ("latency_s", -1e-3, "rig.spindle.latency_s: must be >= 0"),
        ("wobble_fraction", 0.5, "rig.spindle.wobble_fraction: must be <= 0.1"),
        ("ramp_to_rpm", "fast", "rig.spindle.ramp_to_rpm: must be a number"),
        ("speed_rmp", 100.0, "rig.spindle.speed_rmp: unknown key"),
    ],
)
def test_bad_spindle_config_names_the_key_and_the_bound(key, value, expect):
    with pytest.raises(ConfigError) as err:
        load_section(SpindleParams, {"enabled": True, key: value}, "rig.spindle")
    assert str(err.value).startswith(expect)


def test_a_ramp_at_zero_with_no_duration_is_refused():
    with pytest.raises(ConfigError, match="rig.spindle.ramp_duration_s: must be > 0"):
        load_section(SpindleParams, {"ramp_to_rpm": 600.0, "ramp_duration_s": 0.0}, "rig.spindle")
