"""Fault injection (drivers/injection.py): the scenario format, the wrapper, and — through the
harness (ssgmt_rt/experiments/fault_cases.py: SimRig in FaultInjectingRig, stand-in controller,
wired by build_pipeline as in the daemon, on a SimClock) — for every fault class the tick at which the output is
safe, the latched cause and event, and that reset waits for the cause to go."""

from __future__ import annotations

import math

import pytest

from drivers.interface import Flag, Rig, RigError
from drivers.injection import FAULT_KINDS, FaultInjectingRig, parse_faults
from drivers.sim.rig import SimRig
from ssgmt_rt.config import ConfigError
from ssgmt_rt.experiments.fault_cases import DEFAULT_CASES, run_fault_case
from ssgmt_rt.runtime.fault_detection import FAULT_CLASSES, RESET_CLEARS

P = 1e-3


# -- the scenario format ---------------------------------------------------------------------------


def test_every_fault_class_has_a_kind_and_a_default_case():
    assert {cls for _, cls in FAULT_KINDS.values()} == set(FAULT_CLASSES)
    assert {c["kind"] for c in DEFAULT_CASES} == set(FAULT_KINDS)


def test_parse_faults_sorts_and_fills_defaults():
    specs = parse_faults(
        [
            {"t_s": 0.5, "kind": "stuck"},
            {"t_s": 0.1, "kind": "nonfinite", "field": "force_n", "value": "inf", "duration_s": 0.2},
        ]
    )
    assert [s.kind for s in specs] == ["nonfinite", "stuck"]
    assert specs[0].field == "force_n" and specs[0].value == "inf" and specs[0].duration_s == 0.2
    assert specs[1].field == "lockin_r_v" and specs[1].duration_s is None
    assert specs[0].active(0.1) and specs[0].active(0.2999) and not specs[0].active(0.3)


@pytest.mark.parametrize(
    "entries,message",
    [
        (
            [{"t_s": 0}, {"t_s": 1, "kind": "stuck"}, {"t_s": 2, "kind": "x"}],
            r"^faults\[0\]\.kind: is required \(known: nonfinite, ",
        ),
        (
            [{"t_s": 0, "kind": "stuck"}, {"t_s": 1, "kind": "stuck"}, {"t_s": 2, "kind": "x"}],
            r"^faults\[2\]\.kind: unknown fault 'x' \(known: nonfinite, out_of_range, stuck, ",
        ),
        ([{"t_s": -1, "kind": "stuck"}], r"^faults\[0\]\.t_s: must be >= 0"),
        ([{"kind": "stuck"}], r"^faults\[0\]\.t_s: is required"),
        ([{"t_s": 0, "kind": "stuck", "feild": "force_n"}], r"^faults\[0\]\.feild: unknown key"),
        ([{"t_s": 0, "kind": "stuck", "field": "nope"}], r"^faults\[0\]\.field: must be one of"),
        ([{"t_s": 0, "kind": "io_error", "on": "both"}], r"^faults\[0\]\.on: must be one of 'read', 'write'"),
        ([{"t_s": 0, "kind": "stall", "stall_s": 0}], r"^faults\[0\]\.stall_s: must be > 0"),
        ([{"t_s": 0, "kind": "stuck", "duration_s": 0}], r"^faults\[0\]\.duration_s: must be > 0"),
        (["stuck"], r"^faults\[0\]: must be a mapping"),
        ({"t_s": 0, "kind": "stuck"}, r"^faults: must be a list"),
    ],
)
def test_parse_faults_errors_name_the_entry(entries, message):
    with pytest.raises(ConfigError, match=message):
        parse_faults(entries)


def test_a_sim_only_kind_on_a_rig_without_the_control_is_refused():
    from tests.standins_loop import FirstOrderRig

    with pytest.raises(
        ConfigError,
        match=r"^faults\[0\]\.kind: 'preload_lost' needs a rig with "
        r"set_load_force_n",
    ):
        FaultInjectingRig(FirstOrderRig(), [{"t_s": 0, "kind": "preload_lost"}])


# -- the wrapper -------------------------------------------------------------------------------------


def test_wrapper_is_a_rig_and_delegates_sim_controls():
    inner = SimRig.from_file()
    rig = FaultInjectingRig(inner, [])
    assert isinstance(rig, Rig)
    caps = rig.open(P)
    assert caps.name == "sim"
    assert rig.amplifier is inner.amplifier  # sim-only attribute through getattr
    rig.set_ambient_c(30.0)  # sim-only method
    assert inner.plant.state.ambient_c == 30.0
    rig.enable_output(True)
    rig.write(0.5)
    s = rig.read()
    assert s.seq == 1 and rig.reads == 1 and rig.commands == [0.5]  # in force during tick 0
    rig.write(0.7)
    assert rig.commands == [0.7]
    rig.safe()
    assert rig.commands == [0.0] and not inner.amplifier.output_on()
    assert "fault_injection" in rig.status()
    rig.close()


def run_ticks(rig, n, u=1.0):
    out = []
    for _ in range(n):
        s = rig.read()
        rig.write(u)
        out.append(s)
    return out


def opened(faults):
    rig = FaultInjectingRig(SimRig.from_file(), faults)
    rig.open(P)
    rig.enable_output(True)
    return rig


def test_wrapper_plays_sample_faults_at_their_ticks_and_ends_them():
    rig = opened(
        [
            {"t_s": 0.010, "kind": "nonfinite", "duration_s": 0.003},
            {"t_s": 0.020, "kind": "lockin_unlock", "duration_s": 0.002},
            {"t_s": 0.030, "kind": "over_temperature", "rise_c": 50, "duration_s": 0.002},
        ]
    )
    ss = run_ticks(rig, 40)
    nan_ticks = [k for k, s in enumerate(ss) if math.isnan(s.lockin_r_v)]
    assert nan_ticks == [10, 11, 12]
    assert [k for k, s in enumerate(ss) if s.flags & Flag.LOCKIN_UNLOCKED] == [20, 21]
    assert ss[30].temperature_c == pytest.approx(ss[29].temperature_c + 50, abs=0.2)
    assert ss[32].temperature_c == pytest.approx(ss[29].temperature_c, abs=0.2)
    assert rig.started == {0: 10, 1: 20, 2: 30} and rig.ended == {0: 12, 1: 21, 2: 31}


def test_wrapper_stuck_freezes_the_last_value():
    rig = opened([{"t_s": 0.05, "kind": "stuck", "field": "force_n", "duration_s": 0.01}])
    ss = [rig.read() for _ in range(70)]
    for k, s in enumerate(ss):
        rig.write(1.0 + 0.2 * math.sin(k / 5))
    frozen = {s.force_n for s in ss[50:60]}
    assert frozen == {ss[49].force_n}
    assert ss[60].force_n != ss[49].force_n


def test_wrapper_io_error_and_timeout():
    rig = opened(
        [
            {"t_s": 0.005, "kind": "io_error", "duration_s": 0.002},
            {"t_s": 0.010, "kind": "io_error", "on": "write", "duration_s": 0.001},
            {"t_s": 0.015, "kind": "timeout", "duration_s": 0.003},
        ]
    )
    errors, samples = [], {}
    for k in range(20):
        try:
            samples[k] = rig.read()
            rig.write(1.0)
        except RigError as exc:
            errors.append((k, str(exc)))
    assert [k for k, _ in errors] == [5, 6, 10]
    assert "read failed" in errors[0][1] and "write failed" in errors[2][1]
    assert rig.wrapped.seq == 20  # the rig's time went on through the errors
    stale = [k for k, s in samples.items() if s.flags & Flag.STALE]
    assert stale == [15, 16, 17]
    assert samples[17].seq == samples[14].seq == 15 and samples[18].seq == 19


def test_wrapper_force_and_amplifier_faults():
    rig = opened(
        [
            {"t_s": 0.010, "kind": "preload_lost", "duration_s": 0.005},
            {"t_s": 0.030, "kind": "amp_fault", "duration_s": 0.005},
        ]
    )
    ss = run_ticks(rig, 40)
    assert ss[9].force_n > 600 and ss[12].force_n < 300
    assert ss[20].force_n > 600  # restored
    assert ss[31].flags & Flag.AMP_FAULT and ss[31].current_a == 0.0
    assert not ss[36].flags & Flag.AMP_FAULT  # cleared (output stays off until switched on)
    assert not rig.amplifier.faults()


def test_wrapper_stall_uses_the_sleep_hook_once():
    slept = []
    rig = FaultInjectingRig(
        SimRig.from_file(),
        [
            {"t_s": 0.003, "kind": "stall", "stall_s": 0.02},
            {"t_s": 0.005, "kind": "timeout", "delay_s": 0.001, "duration_s": 0.002},
        ],
        sleep=slept.append,
    )
    rig.open(P)
    run_ticks(rig, 10)
    assert slept == [0.02, 0.001, 0.001]


def test_controller_kinds_are_handed_over_not_played():
    rig = FaultInjectingRig(SimRig.from_file(), [{"t_s": 0.0, "kind": "controller_diverge"}])
    rig.open(P)
    run_ticks(rig, 3)
    assert [f.kind for f in rig.controller_faults] == ["controller_diverge"]
    assert rig.started == {}


def test_controller_faults_grow_the_live_weights_and_reset_restores_them():
    import numpy as np

    from drivers.injection import FaultInjectingController, inject_controller_faults
    from ssgmt_rt.experiments.fault_cases import WobbleController

    inner = WobbleController()
    assert inject_controller_faults(inner, [{"t_s": 0, "kind": "stuck"}]) is inner
    ctrl = inject_controller_faults(
        inner, [{"t_s": 0.002, "kind": "controller_diverge", "growth": 3.0, "duration_s": 0.002}]
    )
    assert isinstance(ctrl, FaultInjectingController) and ctrl.MODES == inner.MODES
    for k in range(6):
        ctrl.step(None, k * P)
    assert np.allclose(inner.w, inner.w0 * 9.0)  # ticks 2 and 3 only
    ctrl.reset_state()
    assert np.array_equal(inner.w, inner.w0)

    class NoWeights:
        def step(self, s, t):
            return 0.0

    with pytest.raises(
        ConfigError, match=r"^faults: controller_diverge needs a controller with weights_view"
    ):
        inject_controller_faults(NoWeights(), [{"t_s": 0, "kind": "controller_diverge"}])


# -- every class through the loop and the supervisor ----------------------------------------------------

#: the latest tick (after the first faulty sample) at which the latch is acceptable, per kind:
#: 0 for what one sample shows; the class's own window otherwise
LATCH_WITHIN = {"stuck": 50, "timeout": 2, "stall": 10, "controller_diverge": 10}


@pytest.fixture(scope="module")
def results():
    return {c["kind"]: run_fault_case(c) for c in DEFAULT_CASES if c["kind"] != "over_current"}


@pytest.mark.parametrize(
    "case", [c for c in DEFAULT_CASES if c["kind"] != "over_current"], ids=lambda c: c["kind"]
)
def test_fault_class_makes_the_output_safe_latches_and_resets_only_when_gone(case, results):
    r = results[case["kind"]]
    assert r.cause_class == r.expected_class, r.cause
    assert r.state == "fault"
    assert r.latch_offset is not None and 0 <= r.latch_offset <= LATCH_WITHIN.get(case["kind"], 0)
    # the command written in reply to the latching tick (or the next one, when the loop latched
    # it after the tick's write) is the safe one, and it stays safe
    assert r.safe_offset - r.latch_offset <= (1 if case["kind"] == "stall" else 0)
    assert all(c == r.safe_current_a for c in r.commands[r.safe_tick :])
    assert r.commands[r.inject_tick - 1] != r.safe_current_a  # it was not safe before
    assert not r.output_on_after  # the amplifier is switched off
    assert r.measured_current_a == 0.0
    assert r.event is not None and r.event["cause"] == r.cause
    if r.expected_class not in RESET_CLEARS and case.get("duration_s", 0) > 0.01:
        assert r.reset_while_present is not None
        assert r.reset_while_present.startswith("illegal_state: reset: the fault's cause is still present")
    assert r.reset_after == "idle"
    assert r.state_end == "idle"  # reset, and never back into motion by itself
    assert "running" not in r.states[r.latch_tick + 1 :]


def test_over_current_seen_by_the_current_monitor():
    r = run_fault_case(
        {"t_s": 0.2, "kind": "out_of_range", "field": "current_a", "value": 2.9, "duration_s": 0.05}
    )
    assert r.cause_class == "amp.over_current" and r.latch_offset == 0 and r.safe_offset == 0
    assert r.reset_while_present.startswith("illegal_state")
    assert r.reset_after == "idle"


def test_over_current_runaway_amplifier():
    """The amplifier ignores its command and runs to 3 A: at its 60 V compliance the coil current
    rises towards 60 V / 22.4 ohm = 2.68 A with L/R = 4.5 ms, so it passes 2.6 A ~13 ms later; the
    output switch is the safe action. The cause (a current) cannot be seen once the
    output is off, so a reset is accepted then; re-arming would show it again."""
    r = run_fault_case({"t_s": 0.2, "kind": "over_current", "duration_s": 0.05})
    assert r.cause_class == "amp.over_current" and r.state == "fault"
    assert 10 <= r.latch_offset <= 16  # 4.5 ms * ln((2.68 - 1.2) / (2.68 - 2.6))
    assert r.safe_offset == r.latch_offset and not r.output_on_after
    assert r.measured_current_a == 0.0  # the output switch opened
    assert r.reset_while_present == "ok" and r.state_end == "idle"

    drift = run_fault_case({"t_s": 0.2, "kind": "over_current", "slew_a_per_s": 20.0, "duration_s": 0.15})
    assert drift.cause_class == "amp.over_current"
    assert drift.latch_offset == pytest.approx((2.6 - 1.2) / 20.0 / P, abs=8)


def test_reliability_table_has_a_row_per_class_and_no_crash():
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[3] / "scripts" / "reliability_table.py"
    spec = importlib.util.spec_from_file_location("reliability_table", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    text = mod.build()
    for cls in FAULT_CLASSES:
        assert f"| `{cls}` | `" in text
    assert "crashed" not in text and "(expected" not in text
