"""Fault classes of issue 6 in a real daemon process (``ssgmt run`` on the simulated rig, the stand-in
PI controller): each fault is injected with the test-only ``debug_fault`` command (gated by
``daemon.allow_debug``) while the tool is running, and the test reads what a user would — the
``state`` telemetry (the command written each tick), the ``fault`` event and ``status`` — to assert
the safe output within the tick, the latched cause, that ``reset`` waits for the cause to go, and
that the daemon never goes back into motion by itself.

Every class is also run through the shared harness (tests/unit/drivers/test_fault_injection.py); here a subset
runs in the default suite and the rest under ``-m slow``. ``controller.diverged`` needs a
controller with live weights: its daemon runs the composite controller
(ssgmt_rt.control.composite) on a small synthetic parameter file (tests/standins_models.py, written
with ``ssgmt_rt.control.params.save_models``; no calibration), and ``controller_diverge`` (the
drivers.injection kind, played by DebugFaultRig on the loop's thread) multiplies its live Ĝ and C
taps by 10⁶ after the step of the injection tick. ``reset`` restores the calibration's weights
(the controller's ``reset_state``), so it is accepted at once; the test asserts that the weights
after it are exactly the calibrated start and that the re-armed controller runs without a fault.
"""

from __future__ import annotations

import math
import time
from typing import Callable

import numpy as np
import pytest

from daemon_harness import Running, collect, nodeid, record, state_rows
from ssgmt_rt.service.client import DaemonError
from ssgmt_rt.runtime.fault_detection import fault_class

#: kind → (expected class, the entry's parameters, tolerated ticks from the first faulty read to
#: the latch: 0 where one sample shows it, the class's window otherwise)
CASES = {
    "nonfinite": ("sensor.nonfinite", {"duration_s": 0.3}, 0),
    "lockin_overload": ("lockin.overload", {"duration_s": 0.3}, 0),
    "io_error": ("rig.io_error", {"duration_s": 0.01}, 0),
    "over_temperature": ("thermal.over_temperature", {"duration_s": 0.3}, 0),
    "preload_lost": ("force.preload_lost", {"duration_s": 0.3}, 0),
    "amp_fault": ("amp.fault", {"duration_s": 0.3}, 0),
    # the module's daemon latches after loop.max_consecutive_misses = 1000 misses in a row
    "stall": ("loop.deadline_misses", {"stall_s": 1.3}, 1000),
    # -m slow
    "out_of_range": ("sensor.range", {"duration_s": 0.3}, 0),
    "lockin_unlock": ("lockin.unlocked", {"duration_s": 0.3}, 0),
    "timeout": ("rig.stale", {"duration_s": 0.3}, 2),
    "over_current": ("amp.over_current", {"duration_s": 0.3}, 16),
    "force_overload": ("force.overload", {"duration_s": 0.3}, 0),
    "stuck": ("sensor.stuck", {"duration_s": 0.3}, 60),
}
DEFAULT = (
    "nonfinite",
    "lockin_overload",
    "io_error",
    "over_temperature",
    "preload_lost",
    "amp_fault",
    "stall",
)


@pytest.fixture(scope="module")
def daemon(tmp_path_factory):
    d = Running(tmp_path_factory.mktemp("faults"))
    yield d
    d.stop()


def to_idle(d: Running) -> None:
    c = d.client
    st = c.status()
    if st["state"] == "fault":
        end = time.monotonic() + 5
        while True:
            try:
                c.reset()
                break
            except DaemonError:
                if time.monotonic() > end:
                    raise
                time.sleep(0.05)
    elif st["state"] in ("armed", "running"):
        c.disarm()
    d.wait_state("idle")


#: controller.diverged on the composite daemon: weights × 1e6 after the injection tick's step (the
#: monitor sees them at the next tick, +1); 50 ms long, so it has ended before the test re-arms
DIVERGE = ("controller.diverged", {"growth": 1e6, "duration_s": 0.05}, 1)


def run_case(
    d: Running,
    kind: str,
    request,
    *,
    case: tuple | None = None,
    at_fault: Callable[[], str] | None = None,
    after_reset: Callable[[], str] | None = None,
) -> dict:
    """Inject ``kind`` (``case``: its CASES entry, by default CASES[kind]) while running, assert and
    record what the user sees. ``at_fault()`` runs while the fault is latched (before any reset),
    ``after_reset()`` once the daemon is idle again; each may assert and returns a note for the
    record."""
    expected, params, window = case or CASES[kind]
    c = d.client
    to_idle(d)
    c.arm()
    if kind == "stuck":  # the stuck check needs a command that moves (a frozen R while it does)
        c.track({"kind": "sine", "amplitude_um": 5, "frequency_hz": 5, "offset_um": 45})
    else:
        c.setpoint(45)
    time.sleep(0.4)
    st0 = c.status()
    assert st0["state"] == "running"
    io_errors0 = st0["loop"]["io_errors"]
    with c.subscribe(["state", "event"]) as sub:
        time.sleep(0.2)  # the subscription is joined
        res = c.call("debug_fault", fault={"kind": kind, **params}, timeout_s=10)
        inject = res["starts_at_tick"]

        def seen_enough(msgs):
            rows = [m for m in msgs if m["topic"] == "state"]
            faulted = any(e["kind"] == "fault" for e in msgs if e["topic"] == "event")
            return faulted and rows and rows[-1]["tick0"] > inject + window + 60

        msgs = collect(sub, seen_enough, timeout_s=10.0)
    rows = state_rows(msgs)
    cols, enums = rows["cols"], rows["enums"]
    tick = cols["tick"].astype(np.int64)
    states = np.array([enums["state"][int(s)] for s in cols["state"]])
    cur = cols["current_a"]
    events = [m for m in msgs if m["topic"] == "event" and m["kind"] == "fault"]
    assert events, f"no fault event for {kind}"
    cause = events[0]["cause"]
    assert fault_class(cause) == expected, cause
    # before the fault the tool was driven; from the latch on the command is the safe 0 A
    before = tick < inject
    assert before.any() and np.all(states[before] == "running") and np.all(cur[before] > 0.2)
    fault_rows = np.flatnonzero(states == "fault")
    latch_tick = int(tick[fault_rows[0]])  # the first tick whose row shows the fault
    # ticks whose read failed have no telemetry row: the Loop made the rig safe (rig.safe()) and
    # latched the fault (on_fault) in that very tick
    missing = sorted(set(range(inject, latch_tick + 1)) - set(tick.tolist()))
    st = c.status()
    if missing:
        assert missing[0] == inject and expected == "rig.io_error", missing
        assert st["loop"]["io_errors"] - io_errors0 == len(missing)
    first = inject if missing else latch_tick
    assert 0 <= first - inject <= window + 1, (inject, latch_tick)
    # the command written in the latching tick is already the safe 0 A, and it stays there
    assert np.all(cur[tick >= latch_tick] == 0.0)
    assert np.all(states[tick >= latch_tick] == "fault")
    # the amplifier's output: switched off in that tick, its measured current is 0 A 5 ticks on
    # (not visible while the rig repeats a stale sample: rig.stale)
    meas = cols["current_meas_a"]
    later = np.flatnonzero(tick >= latch_tick + 5)
    if expected != "rig.stale":
        assert later.size and np.all(meas[later] == 0.0), meas[tick >= latch_tick][:10]
    latch_tick = safe_tick = first
    assert st["state"] == "fault" and st["fault"] == cause and st["output_on"] is False
    fault_note = at_fault() if at_fault is not None else ""
    # reset while the cause is still there is refused (for faults that last)
    refused = None
    if params.get("duration_s", 0) >= 0.2 and expected != "amp.over_current":
        with pytest.raises(DaemonError) as ei:
            c.reset()
        assert ei.value.code == "illegal_state" and "still present" in ei.value.message
        refused = ei.value.message
    # once it has gone, reset → idle, and the daemon stays idle (no motion by itself)
    end = time.monotonic() + 5
    while c.status()["debug_faults"]["active"] and time.monotonic() < end:
        time.sleep(0.02)
    time.sleep(0.05)
    c.reset()
    time.sleep(0.3)
    st = c.status()
    assert st["state"] == "idle" and st["fault"] is None and st["output_on"] is False
    reset_note = after_reset() if after_reset is not None else ""
    obs = (
        f"+{latch_tick - inject}: fault latched and command 0 A in that tick"
        + (f" (rig.safe() by the loop in each of the {len(missing)} failed reads)" if missing else "")
        + (
            "; amplifier off"
            if expected == "rig.stale"
            else "; amplifier off, measured current 0 A 5 ticks later"
        )
        + f"; event/status: {cause}"
        + (f"; {fault_note}" if fault_note else "")
        + "; reset "
        + ("refused while present, " if refused else "")
        + "accepted after → idle"
        + (f"; {reset_note}" if reset_note else "")
    )
    record(
        "daemon fault",
        expected,
        nodeid(request),
        obs,
        kind=kind,
        inject_tick=inject,
        latch_offset=latch_tick - inject,
        safe_offset=safe_tick - inject,
        cause=cause,
    )
    return {"latch": latch_tick - inject, "safe": safe_tick - inject, "cause": cause}


@pytest.mark.parametrize("kind", DEFAULT)
def test_fault_in_the_daemon_makes_the_output_safe_and_latches(daemon, kind, request):
    run_case(daemon, kind, request)


@pytest.mark.slow
@pytest.mark.parametrize("kind", [k for k in CASES if k not in DEFAULT])
def test_more_faults_in_the_daemon(daemon, kind, request):
    run_case(daemon, kind, request)


# -- controller.diverged: the composite controller's live weights -----------------------------------


def next_weights(d: Running, timeout_s: float = 5.0) -> dict:
    """The first ``model`` telemetry message after this call (taken after anything the loop has
    already applied): the controller's weights (``g``, ``c`` taps, biases) as numpy arrays."""
    with d.client.subscribe(["model"]) as sub:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            m = sub.next(0.2)
            if m is not None and m["topic"] == "model":
                return {k: np.asarray(v, dtype=float) for k, v in m["weights"].items()}
    raise AssertionError("no model telemetry")


def weight_norm(w: dict) -> float:
    return max(float(np.linalg.norm(w["g"])), float(np.linalg.norm(w["c"])))


@pytest.fixture(scope="module")
def composite_daemon(tmp_path_factory):
    from ssgmt_rt.control.params import save_models
    from standins_models import tiny_models

    tmp = tmp_path_factory.mktemp("diverge")
    models = tmp / "tiny.npz"
    save_models(tiny_models(), models)
    # the composite controller (no controller_factory) on the file; weights published at 20 Hz
    d = Running(tmp, models=str(models), controller_factory="", model_hz=20.0)
    d.calibrated_weights = next_weights(d)  # idle, never run: the calibration's start
    yield d
    d.stop()


def test_controller_diverged_in_the_daemon_with_live_weights(composite_daemon, request):
    from ssgmt_rt.runtime.fault_detection import FaultConfig

    d = composite_daemon
    c = d.client
    start = d.calibrated_weights
    assert c.status()["models"]["source"] == "config"
    limit = FaultConfig().max_weight_norm  # the daemon's faults section is the default
    assert weight_norm(start) < limit
    seen = {}

    def at_fault() -> str:
        w = next_weights(d)  # latched: the bad weights are still there
        seen["norm"] = weight_norm(w)
        assert seen["norm"] > limit
        assert c.status()["state"] == "fault"
        return f"weights norm {seen['norm']:.3g} (limit {limit:g}) while latched"

    def after_reset() -> str:
        # reset restored the calibration's weights (reset_state): nothing of the diverged ones
        w = next_weights(d)
        for k in start:
            assert np.array_equal(w[k], start[k]), k
        time.sleep(0.3)
        st = c.status()
        assert st["state"] == "idle" and not st["output_on"]  # no motion by itself
        # the controller put back in charge by `arm` is the restored one: it runs, no new fault
        c.arm()
        c.setpoint(45)
        time.sleep(0.5)
        st = c.status()
        assert st["state"] == "running" and st["fault"] is None, st["fault"]
        assert weight_norm(next_weights(d)) < limit
        c.disarm()
        d.wait_state("idle")
        return "reset_state restored the calibration's weights exactly; re-armed, it runs with no fault"

    out = run_case(d, "controller_diverge", request, case=DIVERGE, at_fault=at_fault, after_reset=after_reset)
    assert out["latch"] == 1 and out["safe"] == 1


def test_debug_fault_is_refused_with_bad_entries_and_unless_enabled(daemon, tmp_path):
    c = daemon.client
    for fault, needle in (
        ({"kind": "meteor"}, "fault.kind: unknown fault 'meteor'"),
        ({"kind": "nonfinite", "field": "x"}, "fault.field: must be one of"),
        ({"kind": "nonfinite", "t_s": 3}, "give delay_s"),
        ({"kind": "stall", "stall_s": math.inf}, "must be finite"),
    ):
        with pytest.raises(DaemonError) as ei:
            c.call("debug_fault", fault=fault)
        assert ei.value.code == "bad_argument" and needle in ei.value.message, ei.value.message
    assert c.status()["debug_faults"]["injected"] >= 0
    # a daemon without allow_debug has no fault wrapper and refuses the command
    from ssgmt_rt.service.daemon import Daemon
    from ssgmt_rt.service.protocol import encode_request, unpackb
    from standins_loop import FirstOrderRig, StandinController

    d = Daemon(
        {"daemon": {"runtime_dir": str(tmp_path)}}, rig=FirstOrderRig(), controller=StandinController()
    )
    assert d.debug_rig is None and isinstance(d.rig, FirstOrderRig)
    msg = unpackb(d.handle([b"", encode_request("debug_fault", {"fault": {"kind": "stall"}}, 1)])[-1])
    assert msg["error"]["code"] == "not_supported" and "allow_debug" in msg["error"]["message"]


def test_the_fault_monitor_checks_the_controller_that_load_models_swapped_in():
    """monitored_tick reads supervisor.controller each tick: after a swap the new controller's
    weights are the ones checked (a diverged replacement is caught at once)."""
    from drivers.interface import Flag, Sample
    from ssgmt_rt.runtime.fault_detection import FaultMonitor, monitored_tick
    from ssgmt_rt.runtime.supervisor import Supervisor

    class Ctrl:
        MODES = ("hybrid",)
        mode = "hybrid"

        def __init__(self, w):
            self.w = np.array(w, dtype=float)

        def weights_view(self):
            return (self.w,)

        def set_mode(self, name):
            pass

        def step(self, s, t):
            return 0.0

    sup = Supervisor(Ctrl([1.0, 0.5]), period_s=1e-3)
    tick = monitored_tick(sup, FaultMonitor(period_s=1e-3))
    s = Sample(
        t_s=0.0,
        seq=1,
        lockin_x_v=0.1,
        lockin_y_v=0.2,
        lockin_r_v=0.25,
        lockin_theta_rad=1.0,
        current_a=0.0,
        temperature_c=22.0,
        force_n=700.0,
        flags=Flag.AMP_DISABLED,
    )
    tick(s, 0.0)
    assert sup.state == "idle"
    sup.load_models(Ctrl([1e6, 0.0]))  # idle: the swap is allowed
    s.seq = 2
    tick(s, 1e-3)
    assert sup.state == "fault" and sup.fault_cause.startswith("controller.diverged: ")


def test_a_second_controller_injection_replaces_a_finished_wrapper_instead_of_stacking():
    """DebugFaultRig.inject: a controller entry whose wrapper from an earlier, finished entry is still
    in place unwraps it first (load/save of models look through one wrapper only); one that is
    still playing stays wrapped."""
    from drivers.injection import FaultInjectingController
    from ssgmt_rt.control.composite import CompositeController
    from ssgmt_rt.service.debug_commands import DebugFaultRig
    from standins_loop import FirstOrderRig
    from standins_models import tiny_models

    class Sup:
        controller = CompositeController.from_config(tiny_models(), {}, 1e-3)

    base = Sup.controller
    rig = DebugFaultRig(FirstOrderRig())
    rig.open(1e-3)
    entry = {"kind": "controller_diverge", "duration_s": 0.05, "growth": 2.0}
    rig.inject(entry, tick=0, supervisor=Sup)
    first = Sup.controller
    assert isinstance(first, FaultInjectingController) and first.wrapped is base
    rig.inject(entry, tick=20, supervisor=Sup)  # the first entry (0-50 ms) still plays
    assert Sup.controller.wrapped is first
    rig.inject(entry, tick=200, supervisor=Sup)  # both over: one wrapper around the base
    assert isinstance(Sup.controller, FaultInjectingController) and Sup.controller.wrapped is base
