"""The supervisor with an angle-indexed trajectory: refused without a spindle or when infeasible at
the spindle's speed (before motion), the reference at the spindle's angle, the spindle-synchronous
learning, and the spindle faults (stop, reversal, encoder loss) latched with their cause, the output
safe, reset only once the spindle runs again. A first-order stand-in plant with a real spindle model
(drivers.sim.spindle) behind the Rig interface."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from drivers.interface import Capabilities, Sample
from drivers.sim.spindle import SpindleModel, SpindleParams
from ssgmt_rt.control.form_error import per_revolution
from ssgmt_rt.runtime.loop import Loop, SimClock
from ssgmt_rt.runtime.supervisor import (
    ARMED,
    FAULT,
    IDLE,
    RUNNING,
    BadArgument,
    IllegalState,
    OutOfRange,
    Supervisor,
    SupervisorConfig,
)
from standins_loop import FirstOrderRig, StandinController

DT = 1e-3
OVAL = {"kind": "profile", "offset_um": 40.0, "lobes": 2, "pv_um": 20.0, "lead_in_revs": 2}


class SpindleRig(FirstOrderRig):
    """The first-order stand-in with a lathe spindle and its encoder."""

    def __init__(self, rpm: float = 600.0, **spindle):
        super().__init__()
        self.spindle = SpindleModel(SpindleParams(enabled=True, speed_rpm=rpm, **spindle))

    def capabilities(self) -> Capabilities:
        c = super().capabilities()
        return dataclasses.replace(c, has_spindle=True, spindle_counts_per_rev=self.spindle.cpr)

    def read(self) -> Sample:
        s = super().read()
        e = self.spindle.read(s.t_s, self.period_s)
        return dataclasses.replace(
            s,
            spindle_angle_rad=e.angle_rad,
            spindle_revs=e.revs,
            spindle_speed_hz=e.speed_hz,
            spindle_latch_t_s=e.latch_t_s,
        )

    def true_revs(self) -> float:
        return self.spindle.revolutions(self.t_s)


class Bench:
    def __init__(self, rig: FirstOrderRig, **cfg):
        self.rig = rig
        caps = rig.open(DT)
        self.ctrl = StandinController(DT)
        self.sup = Supervisor(
            self.ctrl,
            SupervisorConfig(**cfg),
            period_s=DT,
            current_limit_a=3.0,
            enable_output=rig.enable_output,
            spindle_counts_per_rev=caps.spindle_counts_per_rev if caps.has_spindle else 0,
        )
        self.log: list[tuple] = []
        self.loop = Loop(rig, self.sup.tick, SimClock(), DT, on_fault=self.sup.fault, observer=self._obs)

    def _obs(self, k, t, s, u, late, c):
        revs = self.rig.true_revs() if isinstance(self.rig, SpindleRig) else math.nan
        self.log.append((t, u, s.ref_displacement_m * 1e6, self.sup.desired_um(), self.sup.state, revs))

    def run(self, seconds: float) -> None:
        self.loop.run(int(round(seconds / DT)))

    def column(self, i: int, since: int = 0) -> np.ndarray:
        return np.array([row[i] for row in self.log[since:]], dtype=float if i != 4 else object)

    def start(self, traj: dict) -> int:
        self.sup.arm()
        self.run(0.3)
        self.sup.track(traj)
        return len(self.log)


def test_a_rig_without_a_spindle_refuses_angle_indexed_kinds_in_one_line():
    b = Bench(FirstOrderRig())
    b.sup.arm()
    b.run(0.1)
    with pytest.raises(BadArgument) as exc:
        b.sup.track(OVAL)
    msg = str(exc.value)
    assert "no spindle" in msg and "\n" not in msg
    assert b.sup.state == ARMED


def test_a_profile_infeasible_at_the_spindle_speed_is_refused_before_motion_naming_the_speed():
    b = Bench(SpindleRig(rpm=3000.0), max_slew_um_per_s=5000.0)
    b.sup.arm()
    b.run(0.2)
    n = len(b.log)
    with pytest.raises(OutOfRange) as exc:
        b.sup.track({**OVAL, "pv_um": 40.0})  # 40 µm PV at 100 Hz: 12 600 µm/s
    msg = str(exc.value)
    assert "feasible up to" in msg and "rpm" in msg and "slew limit 5000" in msg
    f_ok = float(msg.split("feasible up to ")[1].split(" rpm")[0])
    assert 500 < f_ok < 3000
    b.run(0.1)
    assert b.sup.state == ARMED and np.all(np.isnan(b.column(3, n)))  # nothing moved
    # at that speed the same profile is accepted
    b2 = Bench(SpindleRig(rpm=0.95 * f_ok), max_slew_um_per_s=5000.0)
    b2.start({**OVAL, "pv_um": 40.0})
    assert b2.sup.state == RUNNING


def test_the_reference_is_the_profile_at_the_true_spindle_angle():
    b = Bench(SpindleRig(rpm=1500.0, latency_s=1e-3))
    k0 = b.start(OVAL)
    b.run(1.0)
    assert b.sup.state == RUNNING
    d, revs = b.column(3, k0), b.column(5, k0)
    traj = b.sup.plan.traj
    late = slice(len(d) // 2, None)  # after the move and the lead-in
    want = traj.reference_um(revs[late])
    # 0.02° of angle on a 20 µm oval at 1 500 rpm is < 0.004 µm
    assert np.max(np.abs(d[late] - want)) < 0.005
    # and the uncompensated reading (1 ms late: 9°) would be ~3 µm off
    assert np.max(np.abs(traj.reference_um(revs[late] - 0.025) - want)) > 2.0


def _rev_pv(b: Bench, k0: int, traj) -> dict[int, float]:
    x, revs = b.column(2, k0), b.column(5, k0)
    rel = revs - (traj.rev0 + traj.lead_in_revs)
    return {r.rev: r.pv_um for r in per_revolution(rel, x * 1e-6, traj.reference_um(revs) * 1e-6)}


@pytest.mark.parametrize("learn", [True, False])
def test_spindle_synchronous_learning_halves_the_error_by_revolution_20(learn):
    """The stand-in plant lags (τ 2 ms): at 20 Hz a repeating error of several µm per revolution.
    Learned from the self-sensed position, revolution 20's is at most half of revolution 2's."""
    b = Bench(SpindleRig(rpm=600.0))
    k0 = b.start({**OVAL, "learning": {"enabled": learn, "max_um": 5.0}})
    b.run(3.5)
    traj = b.sup.plan.traj
    pv = _rev_pv(b, k0, traj)
    assert pv[2] > 1.0  # the lag's error is there to learn
    if learn:
        assert pv[20] <= 0.5 * pv[2]
        assert pv[25] <= 0.5 * pv[2]  # and it stays learned
    else:
        assert pv[20] > 0.8 * pv[2]  # without learning it does not shrink


def test_learning_needs_no_relearning_when_the_speed_changes():
    b = Bench(SpindleRig(rpm=600.0))
    k0 = b.start({**OVAL, "learning": {"enabled": True, "max_um": 5.0}, "speed_margin": 0.3})
    b.run(3.0)
    traj = b.sup.plan.traj
    before = _rev_pv(b, k0, traj)
    b.rig.spindle.set_speed_rpm(b.rig.t_s, 700.0, 0.5)  # +17 % over half a second
    k1 = len(b.log)
    b.run(1.5)
    assert b.sup.state == RUNNING
    after = _rev_pv(b, k1, traj)
    first = min(after)
    # the first whole revolution at the new speed is already close to the learned level, far
    # below the unlearned revolution 2
    assert after[first] <= 0.5 * before[2]


@pytest.mark.parametrize(
    "how, cls",
    [
        ("stop", "spindle.stopped"),
        ("reverse", "spindle.stopped"),  # a reversal passes through a stop, latched there
        ("index", "spindle.encoder"),
        ("jump", "spindle.encoder"),
    ],
)
def test_a_spindle_fault_latches_with_its_cause_goes_safe_and_reset_waits_for_the_spindle(how, cls):
    b = Bench(SpindleRig(rpm=600.0), fault_slew_a_per_s=2000.0)
    b.start(OVAL)
    b.run(1.0)
    assert b.sup.state == RUNNING
    sp = b.rig.spindle
    k0 = len(b.log)
    if how == "stop":
        sp.set_speed_rpm(b.rig.t_s, 0.0, 0.2)
    elif how == "reverse":
        sp.set_speed_rpm(b.rig.t_s, -600.0, 0.4)  # through zero at 50 rev/s²
    elif how == "index":
        sp.set_index_lost(True)
    else:
        sp.inject_count_jump(500)
    b.run(1.0)
    assert b.sup.state == FAULT
    assert b.sup.fault_cause.startswith(cls + ": ")
    states, u = b.column(4, k0), b.column(1, k0)
    k_fault = int(np.argmax(states == FAULT))
    u_at = abs(b.log[k0 + k_fault - 1][1])
    # the fast ramp: |u| / (fault_slew × period) ticks to the safe current (docs/RELIABILITY.md)
    n_safe = math.ceil(u_at / (2000.0 * DT)) + 1
    assert np.all(u[k_fault + n_safe :] == 0.0)
    if how in ("stop", "reverse"):
        with pytest.raises(IllegalState, match="still present"):
            b.sup.reset()
        sp.set_speed_rpm(b.rig.t_s, 600.0, 0.1)
        b.run(0.3)
    elif how == "index":
        sp.set_index_lost(False)
    b.sup.reset()
    assert b.sup.state == IDLE


def test_a_spindle_turning_the_wrong_way_is_refused_before_motion():
    b = Bench(SpindleRig(rpm=-600.0))
    b.sup.arm()
    b.run(0.2)
    with pytest.raises(OutOfRange, match="spindle reversed"):
        b.sup.track(OVAL)
    assert b.sup.state == ARMED
    b.sup.track({**OVAL, "direction": -1})  # a profile cut in reverse says so
    assert b.sup.state == RUNNING


def test_reset_is_refused_while_the_encoder_gives_no_angle():
    b = Bench(SpindleRig(rpm=600.0))
    b.start(OVAL)
    b.run(1.0)
    real_read = b.rig.read

    def no_angle():
        return dataclasses.replace(real_read(), spindle_angle_rad=math.nan)

    b.rig.read = no_angle
    b.run(0.05)
    assert b.sup.state == FAULT and b.sup.fault_cause.startswith("spindle.encoder: no angle")
    with pytest.raises(IllegalState):
        b.sup.reset()
    b.rig.read = real_read
    b.run(0.05)
    b.sup.reset()
    assert b.sup.state == IDLE
