"""Motion checks nothing can bypass: every trajectory kind is refused before motion when it leaves
the stroke or is steeper than the slew limit (short ones and aliasing frequencies too), and at run
time the desired value the supervisor hands the controller is held to the limits, a trajectory that
breaks them latching ``trajectory.limit``.

The supervisor is ticked in-process on the loop's grid (what it hands a recording controller is
checked), and a daemon process on the simulated rig (tests/daemon_harness.py) refuses the examples
over the real protocol and the CLI."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from daemon_harness import Running, nodeid, record, sim_config
from drivers.interface import Sample
from ssgmt_rt.control.trajectory import MultiSine, Trajectory, trajectory_from_config
from ssgmt_rt.runtime.fault_detection import fault_class
from ssgmt_rt.runtime.supervisor import ARMED, FAULT, IDLE, RUNNING, OutOfRange, Supervisor, SupervisorConfig
from ssgmt_rt.service.client import DaemonError

SECTION = "hostile: motion checks"
SLEW = 20000.0
SAMPLE = Sample(lockin_r_v=0.25, current_a=1.0)


class Recorder:
    """A controller that records the desired value it is handed at each tick (and a preview)."""

    MODES = ("hybrid",)

    def __init__(self, sensed_um: float = 40.0):
        self.sensed_um = sensed_um
        self.plan = None
        self.handed: list[tuple[float, float]] = []
        self.previews: list[float] = []

    def sense_um(self, sample):
        return self.sensed_um

    def set_mode(self, name):
        pass

    def set_trajectory(self, traj, start_s=None):
        self.plan = traj

    def set_params(self, **kw):
        return {}

    def step(self, sample, t_s):
        self.handed.append((t_s, self.plan.value_um(t_s)))
        self.previews.append(self.plan.value_um(t_s + 0.0025))
        return 1.0


class Rig:
    """Supervisor + recorder ticked on the loop's grid t = k T (no clock, no rig)."""

    def __init__(self, period_s=1e-3, stroke_max_um=72.0, sensed_um=40.0, move_speed_um_per_s=400.0):
        self.T = period_s
        self.ctrl = Recorder(sensed_um)
        self.events = []
        self.sup = Supervisor(
            self.ctrl,
            SupervisorConfig(
                stroke_min_um=0.0,
                stroke_max_um=stroke_max_um,
                max_slew_um_per_s=SLEW,
                move_speed_um_per_s=move_speed_um_per_s,
                bias_current_a=1.0,
            ),
            period_s=period_s,
            current_limit_a=3.0,
            on_event=lambda k, d: self.events.append((k, d)),
        )
        self.k = 0
        self.currents = []
        self.sup.arm()
        self.run(3)

    def run(self, n):
        for _ in range(n):
            self.currents.append(self.sup.tick(SAMPLE, self.k * self.T))
            self.k += 1

    def steps(self):
        d = np.array([v for _, v in self.ctrl.handed])
        return np.abs(np.diff(d)) if d.size > 1 else np.zeros(0)


def step_bound(T):
    return SLEW * T * (1 + 1e-8) + 1e-8  # limit x tick period (rounding of k T and the values)


# -- the examples of the issue, and variants: refused before anything moves -------------------------

EXAMPLES = [
    # a ramp shorter than the old check's window: 30 um in one tick
    (
        "ramp 40 -> 70 um in 0.1 ms",
        {"kind": "ramp", "start_um": 40, "end_um": 70, "duration_s": 1e-4},
        "trajectory (ramp) slews at 300000 um/s, above the limit 20000 um/s",
    ),
    (
        "samples 0,40 / 0.0001,70",
        {"kind": "samples", "t_s": [0, 1e-4], "d_um": [40, 70]},
        "trajectory (samples) slews at 300000 um/s, above the limit 20000 um/s",
    ),
    # frequencies that alias on a grid of T/4 (and on the tick grid)
    (
        "45 um sine at 4000 Hz",
        {"kind": "sine", "amplitude_um": 45, "frequency_hz": 4000, "offset_um": 40},
        "trajectory (sine) spans -5..85 um, beyond the stroke [0, 72] um",
    ),
    (
        "30 um sine at 4001 Hz",
        {"kind": "sine", "amplitude_um": 30, "frequency_hz": 4001, "offset_um": 40},
        "trajectory (sine) slews at 754171 um/s, above the limit 20000 um/s",
    ),
    # variants: a ramp inside a hold, a triangle, a multisine and a sweep on aliasing frequencies
    (
        "ramp at_s 0.5, 20 um in 0.5 ms",
        {"kind": "ramp", "start_um": 30, "end_um": 50, "duration_s": 5e-4, "at_s": 0.5},
        "trajectory (ramp) slews at 40000 um/s, above the limit 20000 um/s",
    ),
    (
        "triangle 20 um at 1000 Hz",
        {"kind": "triangle", "amplitude_um": 20, "frequency_hz": 1000, "offset_um": 40},
        "trajectory (triangle) slews at 80000 um/s, above the limit 20000 um/s",
    ),
    (
        "multisine 1000 + 2000 Hz",
        {"kind": "multisine", "amplitudes_um": [20, 20], "frequencies_hz": [1000, 2000], "offset_um": 40},
        "trajectory (multisine) spans 0..80 um (the worst case: offset_um ± Σ|amplitudes_um|), beyond the "
        "stroke [0, 72] um",
    ),
    (
        "multisine 2 x 4 um at 1000 Hz",
        {"kind": "multisine", "amplitudes_um": [4, 4], "frequencies_hz": [1000, 1000], "offset_um": 40},
        "trajectory (multisine) slews at 50265.5 um/s (the worst case: Σ 2π frequencies_hz × "
        "|amplitudes_um|), above the limit 20000 um/s",
    ),
    (
        "sweep 1 -> 4000 Hz",
        {"kind": "sweep", "amplitude_um": 5, "f0_hz": 1, "f1_hz": 4000, "offset_um": 40, "duration_s": 0.002},
        "trajectory (sweep) slews at 125664 um/s, above the limit 20000 um/s",
    ),
    (
        "samples: a 25 um spike of 0.2 ms inside a slow file",
        {"kind": "samples", "t_s": [0, 0.5, 0.5002, 0.5004, 1.0], "d_um": [40, 41, 66, 41, 40]},
        "trajectory (samples) slews at 125000 um/s, above the limit 20000 um/s",
    ),
    (
        "step beyond the stroke",
        {"kind": "step", "initial_um": 40, "final_um": 80, "at_s": 0.1},
        "trajectory (step) spans 40..80 um, beyond the stroke [0, 72] um",
    ),
]


@pytest.mark.parametrize("name,spec,message", EXAMPLES, ids=[e[0] for e in EXAMPLES])
def test_the_examples_are_refused_with_the_argument_and_the_bound(name, spec, message):
    r = Rig()
    with pytest.raises(OutOfRange) as exc:
        r.sup.track(spec)
    assert str(exc.value).startswith(message), str(exc.value)
    assert r.sup.state == ARMED and r.sup.plan is None and r.sup.fault_cause is None
    r.run(5)
    assert r.ctrl.handed == []  # nothing was ever handed on


def test_a_samples_file_shorter_than_a_tick_is_refused(tmp_path):
    f = tmp_path / "jump.csv"
    f.write_text("0,40\n0.0001,70\n")
    traj = trajectory_from_config({"kind": "samples", "file": str(f)})
    r = Rig()
    with pytest.raises(
        OutOfRange,
        match=r"^trajectory \(samples\) slews at 300000 um/s, above the limit "
        r"20000 um/s \(supervisor.max_slew_um_per_s: 20 um per 1 ms tick\)",
    ):
        r.sup.track(traj)
    assert r.sup.state == ARMED


def test_the_check_costs_terms_not_terms_times_a_grid():
    """The analytic kinds are bounded from their parameters: the check evaluates nothing."""
    calls = []

    class Counted(MultiSine):
        def value_um(self, t_s):
            calls.append(1)
            return super().value_um(t_s)

        def values_um(self, t_s):
            calls.append(len(np.ravel(t_s)))
            return super().values_um(t_s)

    r = Rig()
    traj = Counted([0.1] * 64, [2.0 + k for k in range(64)], offset_um=40.0)  # endless, 64 terms
    r.sup.track(traj)
    assert sum(calls) <= 2  # the move's end point (value_um(0)), no 120 s grid
    assert r.sup.state == RUNNING


# -- the property: whatever is accepted hands the controller a limited desired value per tick -------

ALIASING_HZ = [
    250.0,
    500.0,
    999.0,
    1000.0,
    1001.0,
    2000.0,
    2500.0,
    3999.0,
    4000.0,
    4001.0,
    8000.0,
    10000.0,
    1e4 / 3,
]
freq = st.one_of(st.floats(0.01, 12000.0), st.sampled_from(ALIASING_HZ))
amp = st.one_of(st.floats(-40.0, 40.0), st.floats(-3.0, 3.0), st.floats(-0.5, 0.5))
pos = st.floats(-5.0, 80.0)
dur = st.one_of(st.floats(1e-6, 0.3), st.floats(1e-6, 2e-3))

SPEC = st.one_of(
    st.builds(lambda v: {"kind": "hold", "value_um": v}, pos),
    st.builds(
        lambda a, b, t: {"kind": "step", "initial_um": a, "final_um": b, "at_s": t},
        pos,
        pos,
        st.floats(0.0, 0.2),
    ),
    st.builds(
        lambda a, s, d, n: {"kind": "staircase", "start_um": a, "step_um": s, "dwell_s": d, "n_steps": n},
        pos,
        st.floats(-30.0, 30.0),
        st.floats(1e-4, 0.05),
        st.integers(1, 6),
    ),
    st.builds(
        lambda a, b, d, t: {"kind": "ramp", "start_um": a, "end_um": b, "duration_s": d, "at_s": t},
        pos,
        pos,
        dur,
        st.floats(0.0, 0.1),
    ),
    st.builds(
        lambda a, f, o, p: {
            "kind": "sine",
            "amplitude_um": a,
            "frequency_hz": f,
            "offset_um": o,
            "phase_rad": p,
        },
        amp,
        freq,
        pos,
        st.floats(-7.0, 7.0),
    ),
    st.builds(
        lambda a, f0, f1, o, d, m: {
            "kind": "sweep",
            "amplitude_um": a,
            "f0_hz": f0,
            "f1_hz": f1,
            "offset_um": o,
            "duration_s": d,
            "method": m,
        },
        amp,
        freq,
        freq,
        pos,
        dur,
        st.sampled_from(["linear", "log"]),
    ),
    st.builds(
        lambda a, f, o: {"kind": "triangle", "amplitude_um": a, "frequency_hz": f, "offset_um": o},
        amp,
        freq,
        pos,
    ),
    st.builds(
        lambda terms, o: {
            "kind": "multisine",
            "amplitudes_um": [t[0] for t in terms],
            "frequencies_hz": [t[1] for t in terms],
            "phases_rad": [t[2] for t in terms],
            "offset_um": o,
        },
        st.lists(st.tuples(amp, freq, st.floats(-7.0, 7.0)), min_size=1, max_size=4),
        pos,
    ),
    st.builds(
        lambda pts: {
            "kind": "samples",
            "t_s": list(np.cumsum([p[0] for p in pts]) - pts[0][0]),
            "d_um": [p[1] for p in pts],
        },
        st.lists(
            st.tuples(st.one_of(st.floats(1e-6, 1e-3), st.floats(1e-3, 0.05)), pos), min_size=2, max_size=25
        ),
    ),
)


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(spec=SPEC, period_s=st.sampled_from([1e-3, 2.5e-4, 1e-4]), sensed_um=st.floats(0.0, 72.0))
def test_no_accepted_trajectory_steps_above_the_slew_limit_or_leaves_the_stroke(spec, period_s, sensed_um):
    r = Rig(period_s=period_s, sensed_um=sensed_um, move_speed_um_per_s=SLEW)
    try:
        r.sup.track(spec)
    except OutOfRange:
        event(f"refused {spec['kind']}")
        return
    event(f"accepted {spec['kind']}")
    plan = r.sup.plan
    span_s = plan.span_s if math.isfinite(plan.span_s) else 0.3
    r.run(min(int(span_s / period_s) + 60, 800))
    assert r.sup.state == RUNNING, (r.sup.fault_cause, spec)  # an accepted one never breaks
    d = np.array([v for _, v in r.ctrl.handed])
    assert np.all((d >= -1e-6) & (d <= 72.0 + 1e-6)), spec
    assert np.all(r.steps() <= step_bound(period_s)), (float(r.steps().max()), spec)
    assert np.all((np.array(r.ctrl.previews) >= -1e-6) & (np.array(r.ctrl.previews) <= 72.0 + 1e-6))
    if plan.continuous:
        # the guard never engages on a legal trajectory: the controller gets it unchanged
        assert all(v == plan.raw_um(t) for t, v in r.ctrl.handed), spec


def test_step_and_staircase_edges_are_followed_at_the_slew_limit(request):
    r = Rig(move_speed_um_per_s=SLEW)
    r.sup.track({"kind": "step", "initial_um": 40, "final_um": 70, "at_s": 0.01})
    r.run(40)
    d = np.array([v for _, v in r.ctrl.handed])
    assert r.sup.state == RUNNING
    assert np.max(r.steps()) == pytest.approx(20.0)  # 20 um per 1 ms tick, not 30 at once
    assert list(d[np.flatnonzero(np.diff(d)) + 1]) == [pytest.approx(60.0), 70.0]
    r2 = Rig(move_speed_um_per_s=SLEW)
    r2.sup.track({"kind": "staircase", "start_um": 10, "step_um": 25, "dwell_s": 0.005, "n_steps": 2})
    r2.run(40)
    assert r2.sup.state == RUNNING and np.max(r2.steps()) <= step_bound(1e-3)
    assert r2.ctrl.handed[-1][1] == pytest.approx(60.0)
    record(
        SECTION,
        "a step of 30 um and a staircase of 25 um steps (jumps by intent)",
        nodeid(request),
        "accepted; the desired value handed on ramps at the slew limit, at most 20 um per 1 ms tick, "
        "no fault",
    )


# -- the run-time guard: trajectories that lie about their bounds ------------------------------------


class Liar(Trajectory):
    """Promises 30..50 um and 100 um/s (its analytic bounds), then does ``lie(t)`` from t = 0.05 s."""

    kind = "liar"
    analytic = True

    def __init__(self, lie):
        super().__init__({"kind": "liar"})
        self.lie = lie

    def value_um(self, t_s):
        return 40.0 + 5.0 * math.sin(t_s) if t_s < 0.05 else self.lie(t_s)

    def range_um(self, horizon_s):
        return 30.0, 50.0

    def max_slew_um_per_s(self, horizon_s):
        return 100.0

    @property
    def duration_s(self):
        return 1.0


def _nan(t):
    return math.nan


LIES = [
    ("jumps 30 um in a tick", lambda t: 70.0 if t < 0.06 else 40.0, "steps +29.7"),
    ("creeps out of the stroke", lambda t: 40.0 + 1000.0 * (t - 0.05), "beyond the stroke [0, 72] um"),
    ("not finite", _nan, "not finite"),
]


@pytest.mark.parametrize("name,lie,detail", LIES, ids=[x[0] for x in LIES])
def test_a_lying_trajectory_is_held_to_the_limits_and_latches_a_fault(name, lie, detail, request):
    r = Rig(stroke_max_um=72.0)
    r.sup.track(Liar(lie))  # its promises pass the check
    r.run(120)
    assert r.sup.state == FAULT
    cause = r.sup.fault_cause
    assert fault_class(cause) == "trajectory.limit" and detail in cause, cause
    assert any(k == "fault" and e["cause"] == cause for k, e in r.events)
    d = np.array([v for _, v in r.ctrl.handed])
    assert np.all(np.isfinite(d)) and np.all((d >= 0.0) & (d <= 72.0 + 1e-6))
    assert np.all(r.steps() <= step_bound(1e-3))
    u = np.array(r.currents[-60:])
    assert u[-1] == 0.0  # the output went to the safe current (ramped)
    r.sup.reset()  # the cause went with the trajectory
    assert r.sup.state == IDLE
    record(
        SECTION,
        f"a trajectory that passes the check then {name}",
        nodeid(request),
        f"fault `{cause}`; the controller was handed at most {float(r.steps().max()):.3g} um "
        f"per tick, within [0, 72] um; output ramped to 0 A; reset → idle",
    )


class DuckLiar:
    """Not a control-core Trajectory (sampled by the check): honest until told to lie."""

    duration_s = 1.0

    def __init__(self):
        self.lying = False

    def value_um(self, t_s):
        return 61.0 if self.lying else 40.0


def test_an_object_that_changes_after_the_check_is_caught_at_run_time():
    r = Rig()
    liar = DuckLiar()
    r.sup.track(liar)
    r.run(10)
    assert r.sup.state == RUNNING
    liar.lying = True
    r.run(3)
    assert r.sup.state == FAULT and r.sup.fault_cause.startswith("trajectory.limit: ")
    assert "steps +21 um" in r.sup.fault_cause
    assert max(v for _, v in r.ctrl.handed) == 40.0  # the jump was never handed on


# -- over the real protocol ---------------------------------------------------------------------------


@pytest.fixture(scope="module")
def daemon(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("hostile_motion")
    cfg = sim_config(tmp)
    cfg["supervisor"]["stroke_max_um"] = 72
    d = Running(tmp, config=cfg)
    yield d
    d.stop()


def test_the_examples_are_refused_over_the_protocol_and_nothing_moves(daemon, tmp_path, request):
    c = daemon.client
    c.arm()
    daemon.wait_state("armed")
    seen = []
    with c.subscribe(["event"]) as sub:
        time.sleep(0.1)
        for name, spec, message in EXAMPLES[:4]:
            with pytest.raises(DaemonError) as exc:
                c.track(spec)
            assert exc.value.code == "out_of_range" and message in exc.value.message, exc.value.message
            seen.append(exc.value.message)
        f = tmp_path / "jump.csv"
        f.write_text("0,40\n0.0001,70\n")
        r = daemon.cli("track", "samples", "--file", str(f), check=False)
        assert r.returncode == 2 and "slews at 300000 um/s, above the limit 20000 um/s" in r.stderr, r.stderr
        st_ = c.status()
        msgs = []
        end = time.monotonic() + 0.3
        while time.monotonic() < end:
            m = sub.next(0.05)
            if m is not None:
                msgs.append(m)
    assert (
        st_["state"] == "armed" and st_["supervisor"]["fault"] is None and st_["supervisor"]["plan"] is None
    )
    kinds = {(e["kind"], e.get("new")) for e in msgs if e["topic"] == "event"}
    assert ("state", "running") not in kinds and not any(k == "fault" for k, _ in kinds)
    # the same path takes a legal trajectory (the refusals were not a broken path)
    c.track({"kind": "sine", "amplitude_um": 5, "frequency_hz": 2, "offset_um": 40})
    assert c.status()["state"] == "running"
    c.disarm()
    daemon.wait_state("idle")
    record(
        SECTION,
        "trajectories that bypassed the pre-motion checks: a 0.1 ms ramp, a 0.1 ms samples "
        "file, sines at 4000 / 4001 Hz (aliasing)",
        nodeid(request),
        f"all 5 refused out_of_range naming the bound (e.g. `{seen[0]}`; `{seen[2]}`); no fault, "
        f"never running; status answers; a legal sine then runs",
    )
