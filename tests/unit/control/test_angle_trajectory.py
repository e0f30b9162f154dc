"""The angle-indexed trajectory kinds: built from configuration (bad keys named in one line),
periodic in the spindle angle, the table exact at its nodes, the surface following the feed, the
reference predicted at future ticks from the encoder readings, checked against the speed before
motion, and the repetitive learner's bounds."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from drivers.sim.spindle import SpindleModel, SpindleParams
from ssgmt_rt.config import ConfigError
from ssgmt_rt.control.angle_trajectory import SpindleError, spindle_fault_cause
from ssgmt_rt.control.repetitive import RepetitiveLearner, RepetitiveParams
from ssgmt_rt.control.trajectory import KINDS, trajectory_from_config

OVAL = {"kind": "profile", "offset_um": 40.0, "lobes": 2, "pv_um": 20.0}
LIMITS = {"counts_per_rev": 16384, "stroke_um": (0.0, 90.0), "slew_limit_um_per_s": 5000.0, "period_s": 1e-3}


def test_the_kinds_are_listed_with_the_others():
    assert {"profile", "profile_table", "surface"} <= set(KINDS)


@pytest.mark.parametrize(
    "spec, key, words",
    [
        ({"kind": "profile", "lobes": 2, "pv_um": 20}, "trajectory.offset_um", "required"),
        ({**OVAL, "lobes": 0}, "trajectory.lobes", ">= 1"),
        ({**OVAL, "harmonics": [[2, 10, 0]]}, "trajectory.harmonics", "not both"),
        ({"kind": "profile", "offset_um": 40, "harmonics": [[2, 10]]}, "trajectory.harmonics[0]", "order"),
        ({**OVAL, "lead_in_revs": 0.1}, "trajectory.lead_in_revs", ">= 0.5"),
        ({**OVAL, "learning": {"gain": 3}}, "trajectory.learning", "<= 1"),
        ({**OVAL, "speed": 3}, "trajectory.speed", "unknown key"),
        (
            {"kind": "profile_table", "offset_um": 40, "angles_deg": [0, 90, 80], "depths_um": [0, 1, 2]},
            "trajectory",
            "increase strictly",
        ),
        (
            {
                "kind": "surface",
                "offset_um": 40,
                "angles_deg": [0, 120, 240],
                "z_mm": [0, 1],
                "depths_um": [[0, 1, 2]],
            },
            "trajectory",
            "rows",
        ),
        (
            {"kind": "profile", "offset_um": 40, "file": "/nonexistent/oval.yaml"},
            "trajectory.file",
            "no such file",
        ),
    ],
)
def test_bad_keys_are_named_in_one_line(spec, key, words):
    with pytest.raises(ConfigError) as exc:
        trajectory_from_config(spec, "trajectory")
    assert exc.value.key == key and words in exc.value.reason and "\n" not in str(exc.value)


def test_a_file_holds_the_keys(tmp_path):
    f = tmp_path / "cam.yaml"
    f.write_text("offset_um: 30\nlobes: 3\npv_um: 12\n")
    t = trajectory_from_config({"kind": "profile", "file": "cam.yaml"}, base_dir=tmp_path)
    rev = np.linspace(0, 1, 7)
    assert np.allclose(t.reference_um(rev), 30 + 6 * np.cos(3 * 2 * np.pi * rev))


def test_profiles_are_periodic_and_the_table_exact_at_its_nodes():
    ang = [0, 45, 100, 200, 300]
    dep = [0.0, 5.0, -3.0, 2.0, 1.0]
    t = trajectory_from_config(
        {"kind": "profile_table", "offset_um": 40, "angles_deg": ang, "depths_um": dep}
    )
    mid = 0.5 * (t._lo_um + t._hi_um)
    assert np.allclose(t.reference_um(np.array(ang) / 360.0), 40 + np.array(dep) - mid, atol=1e-9)
    r = np.linspace(0, 1, 101)
    assert np.allclose(t.reference_um(r), t.reference_um(r + 3.0), atol=1e-9)
    o = trajectory_from_config(OVAL)
    assert np.allclose(o.reference_um(r), o.reference_um(r + 7.0))
    assert np.isclose(np.ptp(o.reference_um(r)), 20.0)


def test_the_surface_follows_the_feed():
    spec = {
        "kind": "surface",
        "offset_um": 40,
        "angles_deg": [0, 90, 180, 270],
        "z_mm": [0.0, 1.0],
        "depths_um": [[0, 0, 0, 0], [4, -4, 4, -4]],
        "feed_um_per_rev": 100.0,
    }
    t = trajectory_from_config(spec)
    t.rev0 = 0.0
    # after 5 revolutions z = 0.5 mm: half way between the rows at angle 0
    assert np.isclose(t.reference_um(np.array([5.0]))[0] - t.reference_um(np.array([0.0]))[0], 2.0)


def test_refused_before_motion_when_too_fast_naming_the_speed_and_accepted_below():
    t = trajectory_from_config({**OVAL, "pv_um": 40.0})
    with pytest.raises(SpindleError) as exc:
        t.prepare(50.0, **LIMITS)
    msg = str(exc.value)
    rpm = float(msg.split("feasible up to ")[1].split(" rpm")[0])
    assert "3300 rpm" in msg and 500 < rpm < 3000
    t.prepare(0.99 * rpm / 60.0, **LIMITS)
    assert t.max_slew_um_per_s(1.0) <= 5000.0
    with pytest.raises(SpindleError, match="stroke"):
        trajectory_from_config({**OVAL, "offset_um": 85.0}).prepare(10.0, **LIMITS)
    with pytest.raises(SpindleError, match="stopped"):
        trajectory_from_config(OVAL).prepare(0.0, **LIMITS)


def _feed(traj, model, t_s, period_s=1e-3):
    e = model.read(t_s, period_s)
    s = SimpleNamespace(
        t_s=t_s,
        spindle_angle_rad=e.angle_rad,
        spindle_revs=e.revs,
        spindle_speed_hz=e.speed_hz,
        spindle_latch_t_s=e.latch_t_s,
    )
    return traj.feed(t_s, s)


def test_the_reference_at_future_ticks_is_the_profile_at_the_true_angle_then():
    model = SpindleModel(SpindleParams(enabled=True, speed_rpm=1500.0, latency_s=1e-3, wobble_fraction=0.02))
    t = trajectory_from_config(OVAL)
    t.prepare(25.0, **LIMITS)
    t.bind(0.0)
    for k in range(1, 600):
        assert _feed(t, model, k * 1e-3) is None
    now = 599e-3
    for ahead in (0.0, 2e-3, -2e-3):  # now, the preview, the sensing delay
        want = t.offset_um + t._depth_um(np.asarray(model.revolutions(now + ahead)))
        assert abs(t.value_um(now + ahead) - float(want)) < 0.005  # µm: 0.02° on this oval
    assert np.isclose(t.values_um(np.array([now]))[0], t.value_um(now))


def test_causes_are_spindle_classes():
    assert spindle_fault_cause("spindle stopped: speed 0 rev/s").startswith("spindle.stopped: ")
    assert spindle_fault_cause("spindle reversed: x").startswith("spindle.reversed: ")
    assert spindle_fault_cause("spindle encoder: no index").startswith("spindle.encoder: ")


def test_the_learner_holds_its_bounds_and_learns_a_repeating_error():
    lr = RepetitiveLearner(RepetitiveParams(max_um=1.0, harmonics=8), max_slope_um_per_rad=2.0)
    f, dt = 10.0, 1e-3
    for k in range(20000):  # a 5 µm error at 3 per revolution: far above the bounds
        th = 2 * math.pi * f * k * dt
        lr.update(th, 5.0 * math.cos(3 * th), f, dt)
    amp = lr.amplitudes_um()
    assert amp.sum() <= 1.0 + 1e-9 and (np.arange(1, 9) * amp).sum() <= 2.0 + 1e-9
    th = np.linspace(0, 2 * np.pi, 50)
    assert np.allclose(lr.correction_um(th), [lr.correction_at(x) for x in th])
    lr2 = RepetitiveLearner(RepetitiveParams(max_um=2.0), max_slope_um_per_rad=100.0)
    e = 0.0
    for k in range(20000):  # the error it sees is what it has not corrected yet: it converges
        th = 2 * math.pi * f * k * dt
        e = 0.5 * math.sin(2 * th) - lr2.correction_at(th)
        lr2.update(th, e, f, dt)
    assert abs(e) < 0.01
