"""The angle estimator (ssgmt_rt/control/spindle.py) on the simulated spindle's encoder readings."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drivers.sim.spindle import SpindleModel, SpindleParams
from ssgmt_rt.config import ConfigError, load_section
from ssgmt_rt.control.spindle import AngleEstimator, AngleEstimatorParams, speed_cause

P = 1e-3
TWO_PI = 2.0 * math.pi


def run(ticks: int, est: AngleEstimator | None = None, preview: int = 4, skip: int = 100, **spindle):
    """Feed ``ticks`` readings; the worst error (degrees) of the predicted angle at the sample's own
    time and the next ``preview - 1`` ticks against the true angle, after ``skip`` ticks."""
    m = SpindleModel(SpindleParams(enabled=True, **spindle), np.random.default_rng(4))
    est = AngleEstimator(AngleEstimatorParams(counts_per_rev=m.cpr)) if est is None else est
    worst, raw = 0.0, 0.0
    for k in range(1, ticks + 1):
        t = k * P
        r = m.read(t, P)
        est.update(r.latch_t_s, r.angle_rad, r.revs)
        if k > skip:
            pred = est.predict_ticks(t, P, preview)
            true = TWO_PI * np.array([m.revolutions(t + j * P) for j in range(preview)])
            worst = max(worst, float(np.abs(pred - true).max()))
            raw = max(raw, abs(((m.angle_rad(t) - r.angle_rad) + math.pi) % TWO_PI - math.pi))
    return math.degrees(worst), math.degrees(raw), est, m


def test_the_issues_bar_at_1500_rpm_16384_counts_1_ms_latency():
    worst, raw, est, _ = run(1500, speed_rpm=1500.0, counts_per_rev=16384, latency_s=1e-3)
    assert raw > 8.9  # uncompensated: 25 rev/s x 1 ms = 9 degrees behind
    assert worst < 0.02  # predicted, at this tick and the next three
    assert est.speed_hz == pytest.approx(25.0, rel=2e-4)
    assert est.check() is None


@pytest.mark.parametrize(
    "spindle, bound_deg",
    [
        ({"speed_rpm": 1234.567, "latency_s": 2e-3}, 0.02),  # a speed off the count grid
        ({"speed_rpm": 1500.0, "wobble_fraction": 0.02, "wobble_hz": 0.5}, 0.03),
        ({"speed_rpm": 1425.0, "ramp_to_rpm": 1575.0, "ramp_start_s": 0.3, "ramp_duration_s": 1.0}, 0.05),
        ({"speed_rpm": -600.0}, 0.02),  # reverse, with direction -1
    ],
)
def test_prediction_through_speed_changes(spindle, bound_deg):
    direction = -1 if spindle["speed_rpm"] < 0 else 1
    est = AngleEstimator(AngleEstimatorParams(direction=direction))
    worst, _, est, _ = run(1600, est, **spindle)
    assert worst < bound_deg
    assert est.check() is None


def test_unwrap_follows_many_revolutions_and_matches_the_index_count():
    _, _, est, m = run(2000, speed_rpm=3000.0)  # 100 revolutions
    t = 2000 * P
    assert est.revolutions(t) == pytest.approx(m.revolutions(t), abs=1e-5)
    assert math.floor(est.revolutions(t - 1e-3)) == m.last.revs


def test_a_stopped_spindle_is_a_cause():
    m = SpindleModel(SpindleParams(enabled=True, speed_rpm=600.0), None)
    est = AngleEstimator()
    causes = []
    for k in range(1, 800):
        if k == 200:
            m.set_speed_rpm(k * P, 0.0, ramp_s=0.2)
        r = m.read(k * P, P)
        est.update(r.latch_t_s, r.angle_rad, r.revs)
        causes.append(est.check())
    assert causes[150] is None
    assert causes[-1].startswith("spindle stopped: speed") and "min_speed_hz 0.5" in causes[-1]
    assert est.fault is None  # not an encoder fault: clears when it runs again


def test_a_reversed_spindle_is_a_cause():
    _, _, est, _ = run(200, speed_rpm=-900.0)
    assert est.check().startswith("spindle reversed: speed -15 rev/s, expected forward")


def test_a_count_jump_is_an_encoder_fault_that_stays_latched():
    m = SpindleModel(SpindleParams(enabled=True, speed_rpm=1500.0), None)
    est = AngleEstimator()
    for k in range(1, 101):
        r = m.read(k * P, P)
        est.update(r.latch_t_s, r.angle_rad, r.revs)
    assert est.check() is None
    m.inject_count_jump(-200)
    for k in range(101, 111):
        r = m.read(k * P, P)
        est.update(r.latch_t_s, r.angle_rad, r.revs)
    assert est.fault.startswith("spindle encoder: reading -200 counts from the prediction")
    assert est.check() == est.fault
    est.reset()
    assert est.fault is None


def test_a_lost_index_is_an_encoder_fault_after_the_timeout():
    m = SpindleModel(SpindleParams(enabled=True, speed_rpm=1500.0), None)
    est = AngleEstimator(AngleEstimatorParams(index_timeout_revs=1.5))
    for k in range(1, 61):
        r = m.read(k * P, P)
        est.update(r.latch_t_s, r.angle_rad, r.revs)
    m.set_index_lost(True)
    seen = []
    for k in range(61, 200):
        r = m.read(k * P, P)
        est.update(r.latch_t_s, r.angle_rad, r.revs)
        seen.append(est.fault)
    first = next(i for i, f in enumerate(seen) if f is not None)
    # the last index pulse was at 1 revolution (40 ms); 1.5 revolutions more is 100 ms at 25 rev/s
    assert 95 <= 61 + first <= 105
    assert seen[first].startswith("spindle encoder: no index pulse for 1.5")


def test_no_angle_is_an_encoder_fault():
    est = AngleEstimator()
    assert math.isnan(est.update(0.001, math.nan, 0))
    assert est.check().startswith("spindle encoder: no angle")


def test_an_index_count_that_jumps_is_an_encoder_fault():
    m = SpindleModel(SpindleParams(enabled=True, speed_rpm=600.0), None)
    est = AngleEstimator()
    for k in range(1, 60):
        r = m.read(k * P, P)
        est.update(r.latch_t_s, r.angle_rad, r.revs + (5 if k > 50 else 0))
    assert est.fault == "spindle encoder: index count jumped from 0 to 5"


def test_not_ready_before_a_full_window():
    est = AngleEstimator(AngleEstimatorParams(window=32))
    for k in range(1, 10):
        est.update(k * P, (k * 0.1) % TWO_PI, 0)
    assert est.check() == "spindle: angle estimate not ready (9 of window 32 readings)"


def test_speed_cause_helper():
    assert speed_cause(25.0, 0.5) is None
    assert speed_cause(0.1, 0.5).startswith("spindle stopped")
    assert speed_cause(-3.0, 0.5, 1).startswith("spindle reversed")
    assert speed_cause(-3.0, 0.5, -1) is None
    assert speed_cause(math.nan, 0.5).startswith("spindle: speed not available")


def test_params_are_validated_naming_the_key():
    with pytest.raises(ConfigError, match=r"spindle.window: must be >= order \+ 2 = 4, got 3"):
        load_section(AngleEstimatorParams, {"window": 3, "order": 2}, "spindle")
    with pytest.raises(ConfigError, match=r"spindle.order: must be one of 1, 2, got 3"):
        load_section(AngleEstimatorParams, {"order": 3}, "spindle")
