"""The fault-case harness: each injected fault (drivers.injection) run under the supervisor and
the fault monitor on the simulated rig, as the daemon wires them (runtime.pipeline.build_pipeline),
to show when the fault latched, when the command reached safe, and how ``reset`` fared.

It is what tests/unit/drivers/test_fault_injection.py and scripts/reliability_table.py
(docs/RELIABILITY.md) run.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping

import numpy as np

from drivers.injection import FAULT_KINDS, FaultInjectingRig, FaultSpec, inject_controller_faults, parse_fault
from drivers.interface import Rig, Sample
from drivers.sim.rig import SimRig
from ssgmt_rt.runtime.fault_detection import RESET_CLEARS, FaultConfig, fault_class
from ssgmt_rt.runtime.loop import SimClock, TickFn
from ssgmt_rt.runtime.pipeline import build_pipeline
from ssgmt_rt.runtime.supervisor import FAULT, Request, SupervisorError


class WobbleController:
    """A stand-in controller (mock level, not the composite): bias + a sine, so the command moves
    (what the stuck-signal check needs), with a weight vector it exposes like the composite
    controller (``weights_view()``, live) for FaultInjectingController to make grow."""

    MODES = ("wobble",)

    def __init__(self, bias_a: float = 1.2, amplitude_a: float = 0.1, frequency_hz: float = 5.0):
        self.bias_a, self.amplitude_a, self.frequency_hz = bias_a, amplitude_a, frequency_hz
        self.mode = "wobble"
        self.w0 = np.array([1.0, 0.5, 0.25])
        self.w = self.w0.copy()
        self.last_current_a = math.nan
        self.traj = None

    def set_trajectory(self, traj, start_s: float | None = None) -> None:
        self.traj = traj

    def set_mode(self, name: str) -> None:
        self.mode = name

    def set_params(self, **kw) -> dict:
        if kw:
            raise KeyError(f"unknown parameter {sorted(kw)[0]!r} (the stand-in has none)")
        return {}

    def params(self) -> dict:
        return {}

    def weights_view(self) -> tuple[np.ndarray]:
        return (self.w,)

    def reset_state(self) -> None:
        self.w[:] = self.w0

    def step(self, sample: Sample, t_s: float) -> float:
        u = self.bias_a + self.amplitude_a * math.sin(2 * math.pi * self.frequency_hz * t_s)
        self.last_current_a = u
        return u


#: the cases of docs/RELIABILITY.md: one per fault kind, starting at 0.2 s (running since 0.1 s)
DEFAULT_CASES: tuple[dict, ...] = (
    {"t_s": 0.2, "kind": "nonfinite", "duration_s": 0.05},
    {"t_s": 0.2, "kind": "out_of_range", "duration_s": 0.05},
    {"t_s": 0.2, "kind": "stuck", "duration_s": 0.1},
    {"t_s": 0.2, "kind": "lockin_overload", "duration_s": 0.05},
    {"t_s": 0.2, "kind": "lockin_unlock", "duration_s": 0.05},
    {"t_s": 0.2, "kind": "io_error", "duration_s": 0.005},
    {"t_s": 0.2, "kind": "timeout", "duration_s": 0.05},
    {"t_s": 0.2, "kind": "over_current", "duration_s": 0.05},
    {"t_s": 0.2, "kind": "amp_fault", "duration_s": 0.05},
    {"t_s": 0.2, "kind": "over_temperature", "duration_s": 0.05},
    {"t_s": 0.2, "kind": "preload_lost", "duration_s": 0.05},
    {"t_s": 0.2, "kind": "force_overload", "duration_s": 0.05},
    {"t_s": 0.2, "kind": "stall", "stall_s": 0.02},
    {"t_s": 0.2, "kind": "controller_diverge", "duration_s": 0.05},
)


@dataclass
class CaseResult:
    """What :func:`run_fault_case` observed. Ticks are loop ticks; offsets count from
    ``inject_tick``, the first tick whose read the fault acted on (``+0``: the same tick)."""

    spec: FaultSpec
    expected_class: str
    inject_tick: int
    latch_tick: int | None  # the tick after which the supervisor was in fault
    safe_tick: int | None  # first tick >= inject whose command in force was the safe one
    state: str  # supervisor state right after the latch
    cause: str | None  # the latched cause
    event: dict | None  # the "fault" event the supervisor published
    output_on_after: bool  # the supervisor's amplifier switch after its first tick in fault
    measured_current_a: float  # the amplifier's output current 5 ticks after the latch
    reset_while_present: str | None  # how a reset fared while the cause was there ("ok" or the
    # error); None: not tried (no duration, or reset clears it)
    reset_after: str | None  # the state after a reset once the cause was gone (or the error)
    state_end: str  # the state at the end of the run
    safe_current_a: float = 0.0
    commands: list[float] = field(default_factory=list, repr=False)
    states: list[str] = field(default_factory=list, repr=False)

    @property
    def latch_offset(self) -> int | None:
        return None if self.latch_tick is None else self.latch_tick - self.inject_tick

    @property
    def safe_offset(self) -> int | None:
        return None if self.safe_tick is None else self.safe_tick - self.inject_tick

    @property
    def cause_class(self) -> str:
        return fault_class(self.cause or "")


def run_fault_case(
    fault: Mapping[str, Any] | FaultSpec,
    *,
    period_s: float = 1e-3,
    setpoint_at_s: float = 0.1,
    setpoint_um: float = 45.0,
    post_s: float = 0.1,
    rig_factory: Callable[[], Rig] | None = None,
    monitor_config: Any = None,
    supervisor_config: Any = None,
    try_reset: bool = True,
) -> CaseResult:
    """Run one fault on the simulated rig under the supervisor and report what happened.

    Timeline: arm at 0 (bias ramp), ``setpoint(setpoint_um)`` at ``setpoint_at_s`` (running; the
    stand-in controller's command wobbles ±0.1 A at 5 Hz around 1.2 A), the fault at its ``t_s``.
    Five ticks after the latch a ``reset`` is submitted if the fault is still there (it must be
    refused); 20 ticks after the fault's end (or the latch) another (accepted once the cause is
    gone); then ``post_s`` more. One ``Loop.run`` call does it all (actions are scheduled from the
    tick function, in the loop's thread, as the daemon's commands are), so a stall is followed by
    the overdue ticks run back to back, as in the daemon.
    """
    spec = parse_fault(fault, "fault")
    expected = FAULT_KINDS[spec.kind][1]
    clock = SimClock()
    inner = rig_factory() if rig_factory is not None else SimRig.from_file()
    rig = FaultInjectingRig(inner, [spec], sleep=lambda s: clock.sleep_until(clock.now_s() + s))
    caps = rig.open(period_s)
    events: list[tuple[str, dict]] = []
    case = _Case(
        spec,
        expected,
        period_s,
        setpoint_at_s,
        setpoint_um,
        post_s,
        try_reset,
        getattr(inner, "amplifier", None),
    )
    pipe = build_pipeline(
        rig,
        inject_controller_faults(WobbleController(), [spec]),
        caps,
        period_s=period_s,
        supervisor_config=supervisor_config,
        fault_config=monitor_config or FaultConfig(),
        clock=clock,
        on_event=lambda k, d: events.append((k, d)),
        wrap_tick=case.wrap,
        on_loop_fault=case.loop_fault,
    )
    case.sup, case.loop = pipe.supervisor, pipe.loop
    pipe.supervisor.arm()
    pipe.loop.run(case.n_total)
    rig.close()
    return case.result(
        rig.commands, caps.safe_current_a, next((d for kind, d in events if kind == "fault"), None)
    )


class _Case:
    """run_fault_case's bookkeeping around the pipeline's tick: the setpoint, the latch, the
    measured current and the two resets, each at its tick."""

    def __init__(
        self,
        spec: FaultSpec,
        expected: str,
        period_s: float,
        setpoint_at_s: float,
        setpoint_um: float,
        post_s: float,
        try_reset: bool,
        amp: Any,
    ):
        self.spec, self.expected, self.period_s = spec, expected, period_s
        self.setpoint_um, self.try_reset, self.amp = setpoint_um, try_reset, amp
        self.inject_tick = self.ticks(spec.t_s)
        self.end_tick = self.ticks(spec.t_s + spec.duration_s) if spec.duration_s is not None else None
        self.early_ok = try_reset and expected not in RESET_CLEARS and self.end_tick is not None
        self.setpoint_tick = self.ticks(setpoint_at_s)
        self.n_total = self.ticks(max(spec.t_s + (spec.duration_s or 0.0), spec.t_s + 0.1) + 0.03 + post_s)
        self.latch: int | None = None
        self.late_tick: int | None = None
        self.early: Request | None = None
        self.late: Request | None = None
        self.measured = math.nan
        self.state: str | None = None
        self.cause: str | None = None
        self.output_on: bool | None = None
        self.states: dict[int, str] = {}
        self.sup: Any = None  # set once the pipeline is built
        self.loop: Any = None

    def ticks(self, t_s: float) -> int:
        return int(math.ceil(t_s / self.period_s - 1e-9))

    def on_latch(self, k: int, in_tick: bool) -> None:
        sup = self.sup
        self.latch = k
        self.state, self.cause = sup.state, sup.fault_cause
        if in_tick:
            self.output_on = sup.output_on
        self.late_tick = max(self.end_tick if self.end_tick is not None else 0, k + 6) + 20

    def wrap(self, monitored: TickFn) -> TickFn:
        """The pipeline's tick with the case's actions before it and its records after it."""

        def tick(sample: Sample, t_s: float) -> float:
            sup = self.sup
            k = int(round(t_s / self.period_s))
            if k == self.setpoint_tick:
                sup.setpoint(self.setpoint_um)
            u = monitored(sample, t_s)
            self.states[k] = sup.state
            self.after_tick(k)
            return u

        return tick

    def after_tick(self, k: int) -> None:
        sup = self.sup
        if self.latch is None:
            if sup.state == FAULT:
                self.on_latch(k, True)
            return
        if self.output_on is None:  # latched by the loop: the first tick after it
            self.output_on = sup.output_on
        if k == self.latch + 5:
            if self.amp is not None:
                self.measured = float(self.amp.current_a)
            if self.early_ok and self.end_tick is not None and k < self.end_tick:
                self.early = sup.submit("reset")
        elif k == self.late_tick and self.try_reset and sup.state == FAULT:
            self.late = sup.submit("reset")

    def loop_fault(self, message: str) -> None:
        """After the pipeline latched a fault the loop saw (a rig error, missed deadlines)."""
        if self.latch is None and self.sup.state == FAULT:
            self.on_latch(self.loop.tick_index, False)

    def result(self, commands: list[float], safe: float, event: dict | None) -> CaseResult:
        sup = self.sup
        late = _outcome(self.late)
        if late == "ok" and self.late_tick is not None:
            late = self.states.get(self.late_tick + 1, sup.state)
        safe_tick = next((k for k in range(self.inject_tick, len(commands)) if commands[k] == safe), None)
        return CaseResult(
            spec=self.spec,
            expected_class=self.expected,
            inject_tick=self.inject_tick,
            latch_tick=self.latch,
            safe_tick=safe_tick,
            state=self.state or sup.state,
            cause=self.cause,
            event=event,
            output_on_after=bool(self.output_on),
            measured_current_a=self.measured,
            reset_while_present=_outcome(self.early),
            reset_after=late,
            state_end=sup.state,
            safe_current_a=safe,
            commands=list(commands),
            states=[self.states.get(k, "") for k in range(len(commands))],
        )


def _outcome(req: Request | None) -> str | None:
    """How a submitted reset fared: "ok", the refusal ("code: message"), or "not applied"."""
    if req is None:
        return None
    try:
        req.wait(0)
    except SupervisorError as exc:
        return f"{exc.code}: {exc}"
    except TimeoutError:
        return "not applied"
    return "ok"
