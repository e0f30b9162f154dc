"""The one place the per-tick pipeline is wired: rig → fault monitor → supervisor (→ controller) →
rig, measured by the Loop, with an optional observer after each write.

The daemon, ``ssgmt simulate``, calibration's supervised runs, the fault-case harness and
``bench/bench_tick.py`` all build their loop with :func:`build_pipeline`, so a change to the tick is
made once and a benchmark measures the pipeline the daemon runs.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

from drivers.interface import Capabilities, Rig
from ssgmt_rt.runtime.controller import Controller
from ssgmt_rt.runtime.fault_detection import FaultConfig, FaultMonitor, loop_cause, monitored_tick
from ssgmt_rt.runtime.loop import Clock, Loop, LoopConfig, Observer, TickFn, loop_from_config
from ssgmt_rt.runtime.supervisor import Supervisor, SupervisorConfig

#: wraps the monitored tick (a harness adds its own bookkeeping around the same tick)
TickWrapper = Callable[[TickFn], TickFn]


@dataclass
class Pipeline:
    """What :func:`build_pipeline` wired; ``loop.run(n)`` / ``loop.run_forever()`` drive it."""

    rig: Rig
    capabilities: Capabilities
    supervisor: Supervisor
    monitor: FaultMonitor
    loop: Loop
    tick: TickFn


def build_pipeline(
    rig: Rig,
    controller: Controller,
    capabilities: Capabilities,
    *,
    period_s: float,
    supervisor_config: SupervisorConfig | None = None,
    fault_config: FaultConfig | None = None,
    loop_config: LoopConfig | None = None,
    clock: Clock | None = None,
    observer: Observer | None = None,
    on_event: Callable[[str, dict], None] | None = None,
    on_experiment_done: Callable[[str, dict, dict], None] | None = None,
    wrap_tick: TickWrapper | None = None,
    on_loop_fault: Callable[[str], None] | None = None,
    on_built: Callable[[Supervisor, FaultMonitor], None] | None = None,
) -> Pipeline:
    """Wire an opened ``rig`` (its ``capabilities``) and ``controller`` into a Loop.

    The fault monitor checks each sample before the supervisor's tick, so the command written in
    reply to the first faulty sample is already the safe ramp; a fault the loop itself sees (a rig
    error, missed deadlines) latches in the supervisor through :func:`loop_cause`, then
    ``on_loop_fault`` (if given) hears of it. With ``loop_config`` the loop is built as that
    section says (real-time options, miss limit; ``clock`` overrides its clock), else a plain Loop
    on ``clock``. ``on_built(supervisor, monitor)`` runs before the tick takes their methods
    (bench/bench_tick.py times them there).
    """
    sup = Supervisor(
        controller,
        supervisor_config or SupervisorConfig(),
        period_s=period_s,
        safe_current_a=capabilities.safe_current_a,
        current_limit_a=capabilities.current_limit_a,
        enable_output=rig.enable_output,
        on_event=on_event,
        on_experiment_done=on_experiment_done,
        spindle_counts_per_rev=capabilities.spindle_counts_per_rev if capabilities.has_spindle else 0,
    )
    monitor = FaultMonitor(fault_config or FaultConfig(), period_s, capabilities=capabilities)
    if on_built is not None:
        on_built(sup, monitor)
    tick = monitored_tick(sup, monitor)
    if wrap_tick is not None:
        tick = wrap_tick(tick)

    def on_fault(message: str) -> None:
        sup.fault(loop_cause(message))
        if on_loop_fault is not None:
            on_loop_fault(message)

    if loop_config is not None:
        loop = loop_from_config(loop_config, rig, tick, clock=clock, on_fault=on_fault, observer=observer)
    else:
        if clock is None:
            raise ValueError("build_pipeline: give a clock or a loop_config")
        loop = Loop(rig, tick, clock, period_s, on_fault=on_fault, observer=observer)
    return Pipeline(rig=rig, capabilities=capabilities, supervisor=sup, monitor=monitor, loop=loop, tick=tick)
