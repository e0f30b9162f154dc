"""The state machine: transitions, refusals that name the allowed states, slew-limited moves within
the stroke, latched faults, the thread-safe command hand-off, supervised experiments."""

import math
import threading

import numpy as np
import pytest

from drivers.interface import Flag
from ssgmt_rt.config import ConfigError, load_section
from ssgmt_rt.runtime.loop import Loop, SimClock
from ssgmt_rt.runtime.plans import Plan
from ssgmt_rt.runtime.supervisor import (
    ARMED,
    EXPERIMENT,
    FAULT,
    IDLE,
    OFF,
    RUNNING,
    BadArgument,
    IllegalState,
    OutOfRange,
    Supervisor,
    SupervisorConfig,
)
from standins_loop import FirstOrderRig, SineTrajectory, StandinController

DT = 1e-3


class Bench:
    """Supervisor + stand-in controller + stand-in rig, closed by a Loop in simulated time."""

    def __init__(self, **cfg):
        self.rig = FirstOrderRig()
        self.rig.open(DT)
        self.ctrl = StandinController(DT)
        self.events = []
        self.experiments = []
        self.sup = Supervisor(
            self.ctrl,
            SupervisorConfig(**cfg),
            period_s=DT,
            safe_current_a=0.0,
            current_limit_a=3.0,
            enable_output=self.rig.enable_output,
            on_event=lambda k, d: self.events.append((k, d)),
            on_experiment_done=lambda n, r, m: self.experiments.append((n, r, m)),
        )
        self.log = []
        self.loop = Loop(
            self.rig,
            self.sup.tick,
            SimClock(),
            DT,
            on_fault=self.sup.fault,
            observer=lambda k, t, s, u, late, c: self.log.append(
                (t, u, s.ref_displacement_m * 1e6, self.sup.desired_um(), self.sup.state)
            ),
        )

    def run(self, seconds):
        self.loop.run(int(round(seconds / DT)))

    def column(self, i, since=0):
        return np.array([row[i] for row in self.log[since:]])


def test_starts_idle_with_safe_output_and_amplifier_off():
    b = Bench()
    b.run(0.05)
    assert b.sup.state == IDLE and not b.rig.on
    assert set(b.rig.writes) == {0.0}


def test_commands_in_the_wrong_state_name_the_states_that_allow_them():
    b = Bench()
    with pytest.raises(IllegalState, match="setpoint is allowed in state armed, running; the state is idle"):
        b.sup.setpoint(40.0)
    with pytest.raises(IllegalState, match="reset is allowed in state fault"):
        b.sup.reset()
    b.sup.arm()
    with pytest.raises(IllegalState, match="arm is allowed in state idle; the state is armed"):
        b.sup.arm()
    assert b.sup.state == ARMED


def test_arm_ramps_to_the_bias_current_at_the_configured_slew():
    b = Bench(bias_current_a=1.0, current_slew_a_per_s=20.0)
    b.sup.arm()
    assert b.rig.on and b.rig.enables == [True]
    b.run(0.1)
    u = np.array(b.rig.writes)
    assert np.max(np.diff(u)) <= 20.0 * DT + 1e-12  # never faster than the slew
    assert u[10] == pytest.approx(11 * 20.0 * DT)
    assert u[-1] == pytest.approx(1.0)  # reached the bias point (50 ms)


def test_setpoint_beyond_the_stroke_is_refused_and_nothing_moves():
    b = Bench(stroke_min_um=5.0, stroke_max_um=80.0)
    b.sup.arm()
    b.run(0.1)
    with pytest.raises(OutOfRange, match=r"setpoint 120 um is beyond the stroke \[5, 80\] um"):
        b.sup.setpoint(120)
    with pytest.raises(BadArgument, match="must be a number"):
        b.sup.setpoint("forty")
    with pytest.raises(BadArgument, match="finite"):
        b.sup.setpoint(math.nan)
    assert b.sup.state == ARMED and b.sup.plan is None


def test_setpoint_is_a_smooth_slew_limited_move_from_where_the_tool_is():
    b = Bench(move_speed_um_per_s=200.0, bias_current_a=1.0)
    b.sup.arm()
    b.run(0.3)
    here = b.ctrl.sense_um(b.rig.read())
    n0 = len(b.log)
    res = b.sup.setpoint(60.0)
    assert b.sup.state == RUNNING
    assert res["from_um"] == pytest.approx(here, abs=0.5)
    assert res["move_s"] == pytest.approx(math.pi / 2 * abs(60 - res["from_um"]) / 200.0)
    b.run(0.5)
    d = b.column(3, n0)
    assert np.max(np.abs(np.diff(d))) / DT <= 200.0 * 1.001  # peak speed = move speed
    assert d[0] == pytest.approx(res["from_um"], abs=0.3)  # no step at the start
    assert d[-1] == pytest.approx(60.0)
    assert b.column(2)[-1] == pytest.approx(60.0, abs=0.5)  # the plant got there


def test_track_validates_then_follows_the_trajectory_after_a_move():
    b = Bench(move_speed_um_per_s=500.0)
    b.sup.arm()
    b.run(0.1)
    with pytest.raises(OutOfRange, match="beyond the stroke"):
        b.sup.track(SineTrajectory(amplitude_um=60, offset_um=50))
    with pytest.raises(OutOfRange, match="slews at"):
        b.sup.track(SineTrajectory(amplitude_um=20, frequency_hz=500, offset_um=40))
    assert b.sup.state == ARMED
    traj = SineTrajectory(amplitude_um=20, frequency_hz=3, offset_um=40, duration_s=1.0)
    res = b.sup.track(traj)
    start = res["starts_at_s"]
    n0 = len(b.log)
    b.run(1.5)
    t, d = b.column(0, n0), b.column(3, n0)
    inside = (t >= start) & (t < start + 1.0)
    expect = np.array([traj.value_um(x - start) for x in t[inside]])
    assert np.allclose(d[inside], expect, atol=1e-9)
    assert d[-1] == pytest.approx(traj.value_um(1.0))  # holds the last value
    assert b.sup.state == RUNNING


def test_stop_returns_to_the_rest_point_then_holds_the_bias_and_disarm_goes_safe():
    b = Bench(bias_current_a=1.0, move_speed_um_per_s=400.0)
    b.sup.arm()
    b.run(0.2)
    b.sup.setpoint(70.0)
    b.run(0.4)
    rest = b.sup.rest_um
    res = b.sup.stop()
    assert res["to_um"] == pytest.approx(rest) and b.sup.state == RUNNING
    b.run(res["move_s"] + 0.01)
    assert b.sup.state == ARMED
    b.run(0.2)
    assert b.rig.writes[-1] == pytest.approx(1.0)
    b.sup.disarm()
    assert b.sup.state == IDLE
    b.run(0.2)
    assert b.rig.writes[-1] == 0.0 and not b.rig.on and b.rig.enables == [True, False]
    kinds = [d["new"] for k, d in b.events if k == "state"]
    assert kinds == [ARMED, RUNNING, ARMED, IDLE]


def test_amplifier_fault_latches_goes_safe_and_reset_needs_the_cause_gone():
    b = Bench(bias_current_a=1.0, fault_slew_a_per_s=500.0)
    b.sup.arm()
    b.run(0.1)
    b.sup.setpoint(50.0)
    b.run(0.2)
    b.rig.extra_flags = Flag.AMP_FAULT
    b.run(0.001)
    assert b.sup.state == FAULT and b.sup.fault_cause == "amplifier fault"
    b.run(0.01)  # 2 A / 500 A/s = 4 ms to safe
    assert b.rig.writes[-1] == 0.0 and not b.rig.on
    with pytest.raises(IllegalState, match="still present"):
        b.sup.reset()
    with pytest.raises(IllegalState, match="arm is allowed in state idle; the state is fault"):
        b.sup.arm()
    b.rig.extra_flags = Flag.NONE
    b.run(0.01)
    assert b.sup.state == FAULT  # latched: the cause going away is not enough
    b.sup.reset()
    b.run(0.1)
    assert b.sup.state == IDLE and set(b.rig.writes[-50:]) == {0.0}  # no motion by itself
    assert ("fault", {"cause": "amplifier fault", "t_s": pytest.approx(0.3, abs=0.002)}) in b.events


def test_a_tripped_watchdog_counts_only_in_samples_with_the_output_on():
    """After a host crash the target may still be tripped (lab rig: latched until REARM, which the
    first write after arming sends): the sample of the tick that applies `arm` was read with the
    output off (AMP_DISABLED) and must not fault; a trip seen with the output on does."""
    b = Bench(bias_current_a=1.0)
    b.rig.extra_flags = Flag.WATCHDOG_TRIPPED  # tripped, output off (AMP_DISABLED)
    b.run(0.01)
    req = b.sup.submit("arm")  # applied in the next tick: its sample
    b.run(0.001)  # was read before the output came on
    req.wait(0)
    assert b.sup.state == ARMED and b.rig.on
    b.rig.extra_flags = Flag.NONE  # the REARM: the target is live
    b.run(0.05)
    assert b.sup.state == ARMED
    b.rig.extra_flags = Flag.WATCHDOG_TRIPPED  # a trip with the output on
    b.run(0.001)
    assert b.sup.state == FAULT and b.sup.fault_cause == "amplifier watchdog tripped"


@pytest.mark.parametrize(
    "how,cause", [("raise", "controller error"), ("nan", "not finite"), ("sensor", "lockin_r_v")]
)
def test_controller_and_sensor_failures_latch_a_fault(how, cause):
    b = Bench()
    b.sup.arm()
    b.run(0.05)
    b.sup.setpoint(40.0)
    b.run(0.05)
    if how == "raise":
        b.ctrl.raise_next = True
    elif how == "nan":
        b.ctrl.output_override = math.nan
    else:
        b.rig.nan_r = True
    b.run(0.002)
    assert b.sup.state == FAULT and cause in b.sup.fault_cause
    assert all(math.isfinite(u) for u in b.rig.writes)


def test_missed_deadlines_from_the_loop_fault_the_supervisor():
    b = Bench()
    b.sup.arm()
    b.run(0.05)
    clock = b.loop.clock
    orig = b.sup.tick

    def slow_tick(s, t):
        clock.sleep_until(clock.now_s() + 2e-3)
        return orig(s, t)

    b.loop.tick_fn = slow_tick
    b.loop.max_consecutive_misses = 5
    b.run(0.01)
    assert b.sup.state == FAULT and "consecutive deadline misses" in b.sup.fault_cause


def test_submit_from_another_thread_is_applied_at_the_next_tick():
    b = Bench()
    req = b.sup.submit("arm")
    assert b.sup.state == IDLE and not req.done
    b.run(0.001)
    assert req.wait(1.0)["state"] == ARMED
    bad = b.sup.submit("setpoint", um=40.0)
    b.sup.submit("disarm")
    with pytest.raises(OutOfRange):
        b.sup.submit("setpoint", um=1e4)  # stateless checks fail in the caller
    b.run(0.001)
    assert bad.wait(1.0)["state"] == RUNNING and b.sup.state == IDLE
    late = b.sup.submit("stop")
    b.run(0.001)
    with pytest.raises(IllegalState, match="stop is allowed in state running, experiment"):
        late.wait(1.0)


def test_commands_from_a_thread_while_the_loop_runs():
    b = Bench()
    stop = threading.Event()
    th = threading.Thread(target=b.loop.run, kwargs={"stop_event": stop})
    th.start()
    try:
        assert b.sup.submit("arm").wait(2.0)["state"] == ARMED
        assert b.sup.submit("setpoint", um=30.0).wait(2.0)["state"] == RUNNING
        assert b.sup.submit("mode", name="hybrid_feedback").wait(2.0) == {"mode": "hybrid_feedback"}
        with pytest.raises(BadArgument, match="unknown mode"):
            b.sup.submit("mode", name="warp")
        with pytest.raises(BadArgument, match="unknown parameter"):
            b.sup.submit("set_params", params={"kd": 1.0}).wait(2.0)
    finally:
        stop.set()
        th.join(5)
    assert b.ctrl.mode == "hybrid_feedback"


def test_identify_is_a_supervised_run_with_a_record():
    b = Bench(bias_current_a=1.0)
    with pytest.raises(IllegalState, match="identify is allowed in state armed"):
        b.sup.identify(duration_s=0.2)
    b.sup.arm()
    b.run(0.1)
    with pytest.raises(OutOfRange, match="outside the allowed"):
        b.sup.identify(duration_s=0.2, rms_a=2.0)
    with pytest.raises(BadArgument, match="unknown argument 'speed'"):
        b.sup.identify(duration_s=0.2, speed=3)
    b.sup.identify(duration_s=0.2, rms_a=0.1, seed=3)
    assert b.sup.state == EXPERIMENT
    b.run(0.25)
    assert b.sup.state == ARMED
    ((name, rec, meta),) = b.experiments
    assert name == "identify" and len(rec["t_s"]) == 200
    assert np.all(np.isfinite(rec["current_a"])) and np.std(rec["current_a"]) == pytest.approx(0.1, rel=0.3)
    assert np.allclose(rec["current_meas_a"][1:], rec["current_a"][:-1])  # the rig got each command
    assert meta["seed"] == 3


def test_shutdown_ramps_to_safe_then_finishes():
    b = Bench(bias_current_a=1.0, current_slew_a_per_s=20.0)
    b.sup.arm()
    b.run(0.1)
    b.sup.setpoint(50.0)
    b.run(0.1)
    b.sup.shutdown()
    assert b.sup.state == OFF and not b.sup.finished
    with pytest.raises(IllegalState):
        b.sup.arm()
    b.run(0.2)
    assert b.sup.finished and not b.rig.on and b.rig.writes[-1] == 0.0
    u = np.array(b.rig.writes[-200:])
    assert np.max(np.abs(np.diff(u))) <= 20.0 * DT + 1e-9  # ramped, not dropped


def test_plan_vectorised_equals_scalar():
    p = Plan(1.0, 10.0, 40.0, 300.0, SineTrajectory(duration_s=0.5), "t")
    t = np.linspace(0.5, 2.0, 3001)
    assert np.allclose(p.values_um(t), [p.value_um(x) for x in t])


def test_config_errors_name_the_key():
    with pytest.raises(ConfigError, match=r"supervisor\.stroke_max_um: must be > stroke_min_um"):
        load_section(SupervisorConfig, {"stroke_min_um": 50, "stroke_max_um": 10}, "supervisor")
    with pytest.raises(ConfigError, match=r"supervisor\.bias_current_a: must be within"):
        load_section(SupervisorConfig, {"bias_current_a": 4.0}, "supervisor")
    with pytest.raises(ConfigError, match=r"supervisor\.move_speed: unknown key"):
        load_section(SupervisorConfig, {"move_speed": 4.0}, "supervisor")


def test_track_accepts_a_mapping_and_names_bad_keys():
    b = Bench()
    b.sup.arm()
    b.run(0.05)
    with pytest.raises(BadArgument, match="trajectory.frequency_hz"):
        b.sup.track({"kind": "sine", "amplitude_um": 5, "offset_um": 40})
    res = b.sup.track({"kind": "sine", "amplitude_um": 5, "frequency_hz": 2, "offset_um": 40})
    assert b.sup.state == RUNNING and b.sup.plan.label == "track sine" and res["duration_s"] is None


def test_a_move_cannot_start_outside_the_stroke():
    b = Bench(bias_current_a=2.4, stroke_max_um=80.0)  # 2.4 A holds the stand-in at 96 um
    b.sup.arm()
    b.run(0.3)
    with pytest.raises(OutOfRange, match=r"the tool is at 9\d(\.\d+)? um, outside the stroke \[0, 80\]"):
        b.sup.setpoint(40.0)
    assert b.sup.state == ARMED


def test_bias_point_from_the_controller_or_the_middle_of_the_window():
    from ssgmt_rt.runtime.controller import suggest_bias_current_a

    class WithModels(StandinController):
        class models:
            open_loop = (10.0, 40.0)  # d = 10 + 40 i

        class limits:
            min_um, max_um = 10.0, 90.0

    assert suggest_bias_current_a(WithModels()) == pytest.approx(1.0)
    assert Supervisor(WithModels(), period_s=DT).bias_current_a == pytest.approx(1.0)
    assert Supervisor(
        StandinController(), SupervisorConfig(current_min_a=0.0, current_max_a=2.0), period_s=DT
    ).bias_current_a == pytest.approx(1.0)
