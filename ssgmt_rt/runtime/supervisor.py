"""The state machine that stands between the loop and the controller. Pure and tick-driven.

:class:`Supervisor` owns the states (idle, armed, running, experiment, fault, off), checks every
command before anything moves, and keeps the desired value within the stroke and slew limits.
Commands from other threads go through ``submit``. States, transitions and threading:
docs/ARCHITECTURE.md, "The supervisor"; the plans and experiments are ssgmt_rt.runtime.plans. What
changes the supervisor's state is here; beside it, stateless: the state names and command table
(states), the config and limits (limits), the argument checks (command_checks), the hand-off
(handoff), the sample's check (sample_checks), the angle-indexed trajectories' part (spindle_track).
"""

from __future__ import annotations

import math
import time
from typing import Any, Callable

from drivers.interface import Sample
from ssgmt_rt.runtime import spindle_track
from ssgmt_rt.runtime.command_checks import prepare_mode, prepare_track
from ssgmt_rt.runtime.controller import Controller

# the states, the config, the request and the refusals are re-exported: the service, the experiments
# and the tests take them from here
from ssgmt_rt.runtime.handoff import CommandQueue, Request
from ssgmt_rt.runtime.limits import (
    SupervisorConfig,
    bias_point_a,
    check_start_um,
    check_um,
    current_window,
    sensed_um,
    slew_key,
    stroke_and_slew,
)
from ssgmt_rt.runtime.plans import (
    BadArgument,
    Experiment,
    IllegalState,
    OutOfRange,
    Plan,
    SupervisorError as SupervisorError,
    calibrate_experiment,
    check_trajectory,
    identify_experiment,
)
from ssgmt_rt.runtime.sample_checks import sample_fault
from ssgmt_rt.runtime.states import ALLOWED as _ALLOWED
from ssgmt_rt.runtime.states import ARMED, EXPERIMENT, FAULT, IDLE, OFF, RUNNING
from ssgmt_rt.runtime.states import STATES as STATES
from ssgmt_rt.runtime.states import COMMANDS as _COMMANDS


class Supervisor:
    """See the module docstring."""

    def __init__(
        self,
        controller: Controller,
        config: SupervisorConfig | None = None,
        *,
        period_s: float,
        safe_current_a: float = 0.0,
        current_limit_a: float = math.inf,
        enable_output: Callable[[bool], None] | None = None,
        on_event: Callable[[str, dict], None] | None = None,
        on_experiment_done: Callable[[str, dict, dict], None] | None = None,
        spindle_counts_per_rev: int = 0,
    ):
        self.cfg = config or SupervisorConfig()
        # the rig's spindle encoder (Capabilities.spindle_counts_per_rev; 0: no spindle)
        self.spindle_counts_per_rev = int(spindle_counts_per_rev)
        self.controller = controller
        self.period_s = float(period_s)
        self.safe_current_a = float(safe_current_a)
        window = current_window(self.cfg, self.safe_current_a, current_limit_a)
        self.current_lo_a, self.current_hi_a = window
        self.bias_current_a = bias_point_a(self.cfg, controller, window)
        self.enable_output = enable_output
        self.on_event = on_event
        self.on_experiment_done = on_experiment_done

        self.state = IDLE
        self.fault_cause: str | None = None
        self._fault_condition: Callable[[Sample], bool] | None = None
        self.finished = False
        self.output_on = False
        self.u_a = self.safe_current_a  # last command
        self.t_s = 0.0
        self.plan: Plan | None = None
        self.stopping = False
        self.rest_um = math.nan
        self.experiment: Experiment | None = None
        self.activity = "safe"
        self.last_sample: Sample | None = None
        self.mode_name = getattr(controller, "mode", None) or "hybrid"
        self._queue = CommandQueue()
        self.debug_stall_s = 0.0

    # -- events --------------------------------------------------------------------------------------
    def _event(self, kind: str, **data) -> None:
        if self.on_event is not None:
            data.setdefault("t_s", self.t_s)
            self.on_event(kind, data)

    def _set_state(self, new: str, why: str = "") -> None:
        if new != self.state:
            old, self.state = self.state, new
            self._event("state", old=old, new=new, why=why)

    def _require(self, command: str) -> None:
        allowed = _ALLOWED.get(command)
        if allowed is not None and self.state not in allowed:
            states = ", ".join(allowed)
            extra = f" (fault: {self.fault_cause})" if self.state == FAULT else ""
            raise IllegalState(f"{command} is allowed in state {states}; the state is {self.state}{extra}")

    # -- thread-safe hand-off --------------------------------------------------------------------------
    def submit(self, command: str, /, **kwargs) -> Request:
        """Queue ``command`` for the next tick (from any thread). Stateless checks run here."""
        if command not in _COMMANDS:
            raise BadArgument(f"unknown supervisor command {command!r}")
        prepare = getattr(self, f"_prepare_{command}", None)
        if prepare is not None:
            kwargs = prepare(**kwargs)
        return self._queue.put(command, kwargs)

    def _apply(self, command: str, kwargs: dict) -> Any:
        return getattr(self, f"_apply_{command}")(**kwargs)

    @property
    def commands_applied(self) -> int:
        return self._queue.applied

    # -- public commands (act at once: the loop's own thread) ------------------------------------------
    def arm(self):
        return self._apply_arm()

    def disarm(self):
        return self._apply_disarm()

    def reset(self):
        return self._apply_reset()

    def setpoint(self, um: float):
        return self._apply_setpoint(**self._prepare_setpoint(um=um))

    def track(self, trajectory: Any, label: str = "trajectory"):
        """Follow ``trajectory`` (a control-core Trajectory, or a mapping such as ``{kind: sine, ...}``;
        its time 0 is where it starts) after a smooth move from where the desired value is now."""
        return self._apply_track(**self._prepare_track(trajectory=trajectory, label=label))

    def stop(self):
        return self._apply_stop()

    def mode(self, name: str):
        return self._apply_mode(**self._prepare_mode(name=name))

    def set_params(self, **params):
        return self._apply_set_params(params=params)

    def identify(self, **kw):
        return self._apply_identify(**self._prepare_identify(**kw))

    def calibrate(self, **kw):
        return self._apply_calibrate(**self._prepare_calibrate(**kw))

    def load_models(self, controller: Controller):
        return self._apply_load_models(controller=controller)

    def shutdown(self):
        return self._apply_shutdown()

    def fault(self, cause: str, condition: Callable[[Sample], bool] | None = None) -> None:
        """Latch a fault (any thread that is the loop's; the loop's on_fault)."""
        self._latch(cause, condition)

    # -- argument checks (no state; may run in the caller's thread) -------------------------------------
    def _prepare_setpoint(self, um: Any) -> dict:
        return {"um": check_um(um, "setpoint", self.limits())}

    def check_trajectory(self, traj: Any, chunk: int = 8192) -> dict:
        """Refuse a trajectory beyond the stroke or steeper than the slew limit, before motion
        (plans.check_trajectory against :meth:`limits`); returns the bounds found."""
        return check_trajectory(
            traj,
            self.limits(),
            period_s=self.period_s,
            horizon_s=self.cfg.validate_horizon_s,
            slew_key=self._slew_key(),
            chunk=chunk,
        )

    def limits(self) -> tuple[float, float, float]:
        """(stroke min, stroke max, slew) in µm, µm/s: the supervisor's config intersected with the
        controller's own limits where it has them (so the controller never refuses a checked plan)."""
        return stroke_and_slew(self.cfg, self.controller)

    def _slew_key(self) -> str:
        """Where the slew limit that applies comes from (the smaller of ours and the controller's)."""
        return slew_key(self.cfg, self.controller)

    def _prepare_track(
        self, trajectory: Any, label: str = "trajectory", start_s: float | None = None
    ) -> dict:
        return prepare_track(
            trajectory,
            label,
            start_s,
            check=self.check_trajectory,
            limits=self.limits(),
            slew_key=self._slew_key(),
            period_s=self.period_s,
            counts_per_rev=self.spindle_counts_per_rev,
            sample=self.last_sample,
        )

    def _prepare_mode(self, name: Any) -> dict:
        return prepare_mode(self.controller, name)

    def _prepare_identify(self, **kw) -> dict:
        self._require("identify")  # the state before the programme is built
        return {
            "experiment": identify_experiment(
                kw,
                period_s=self.period_s,
                bias_current_a=self.bias_current_a,
                current_window_a=(self.current_lo_a, self.current_hi_a),
                max_s=self.cfg.experiment_max_s,
            )
        }

    def _prepare_calibrate(self, **kw) -> dict:
        self._require("calibrate")
        return {
            "experiment": calibrate_experiment(
                kw,
                period_s=self.period_s,
                current_window_a=(self.current_lo_a, self.current_hi_a),
                max_s=self.cfg.experiment_max_s,
            )
        }

    # -- command application (the loop's thread) ----------------------------------------------------------
    def _enable(self, on: bool) -> None:
        if on != self.output_on:
            self.output_on = on
            if self.enable_output is not None:
                self.enable_output(on)

    def _apply_arm(self):
        self._require("arm")
        if self.fault_cause is not None:  # cannot happen (reset clears it), kept as a guard
            raise IllegalState(f"arm: fault latched ({self.fault_cause})")
        self._enable(True)
        self._set_state(ARMED, "arm")
        self.activity = "holding bias"
        return {"state": self.state, "bias_current_a": self.bias_current_a}

    def _apply_disarm(self):
        self._require("disarm")
        self.plan = None
        self.stopping = False
        self._set_state(IDLE, "disarm")
        self.activity = "ramping to safe"
        return {"state": self.state}

    def _apply_reset(self):
        self._require("reset")
        cond, sample = self._fault_condition, self.last_sample
        if cond is not None and sample is not None and cond(sample):
            raise IllegalState(f"reset: the fault's cause is still present ({self.fault_cause})")
        cause = self.fault_cause
        self.fault_cause = None
        self._fault_condition = None
        reset = getattr(self.controller, "reset_state", None)
        if reset is not None:
            reset()
        self._set_state(IDLE, f"reset after: {cause}")
        self.activity = "safe" if not self.output_on else "ramping to safe"
        return {"state": self.state, "cleared": cause}

    def _sensed_now_um(self) -> float:
        """Where the tool is (the controller's estimate), or where the desired value is."""
        if self.state == RUNNING and self.plan is not None:
            return self.plan.value_um(self.t_s)
        return sensed_um(self.cfg, self.controller, self.last_sample)

    def _hand_plan(self, plan: Plan) -> None:
        try:
            self.controller.set_trajectory(plan, start_s=0.0)  # the plan runs on loop time
        except (ValueError, TypeError) as exc:
            raise OutOfRange(f"{plan.label}: the controller refused it: {exc}") from None

    def _start_plan(self, plan: Plan) -> None:
        self._hand_plan(plan)
        if self.state == ARMED:
            self.rest_um = self.cfg.rest_um if self.cfg.rest_um is not None else plan.start_um
        self.plan = plan
        self.stopping = False
        self._set_state(RUNNING, plan.label)
        self.activity = plan.label

    def _start_um(self) -> float:
        """Where a move starts; refused (clearly) if the tool is outside the allowed stroke."""
        return check_start_um(self._sensed_now_um(), self.limits(), self.bias_current_a)

    def _plan(
        self,
        start_um: float,
        end_um: float,
        traj: Any,
        label: str,
        checked: dict | None = None,
        start_s: float | None = None,
    ) -> Plan:
        """A Plan from now, guarded by the limits; its moves at most as fast as the slew limit."""
        lim = self.limits()
        speed = min(self.cfg.move_speed_um_per_s, lim[2])
        return Plan(self.t_s, start_um, end_um, speed, traj, label, checked, guard=lim, start_s=start_s)

    def _apply_setpoint(self, um: float):
        self._require("setpoint")
        start = self._start_um()
        plan = self._plan(start, um, None, f"setpoint {um:g} um")
        self._start_plan(plan)
        self._event("setpoint", label=plan.label, um=um)  # a run's start also while running
        return {"state": self.state, "from_um": start, "to_um": um, "move_s": plan.move_s}

    def _apply_track(
        self,
        trajectory: Any,
        label: str = "trajectory",
        checked: dict | None = None,
        start_s: float | None = None,
    ):
        """``start_s``: the loop time at which the trajectory's time 0 falls (coordinated starts);
        the move onto its first value must fit before it."""
        self._require("track")
        start = self._start_um()
        first = float(trajectory.value_um(0.0))
        plan = self._plan(start, first, trajectory, label, checked, start_s=start_s)
        if start_s is not None and start_s < plan.move_end_s:
            raise OutOfRange(
                f"track: the start is {start_s - self.t_s:.3f} s away, but the move onto "
                f"the trajectory ({start:.4g} -> {first:.4g} um) takes {plan.move_s:.3f} s "
                f"at supervisor.move_speed_um_per_s: start later"
            )
        if spindle_track.is_angle_indexed(trajectory):
            spindle_track.bind(trajectory, self.controller, plan.t1_s, self.period_s)
        self._start_plan(plan)
        self._event("track", label=label)
        return {
            "state": self.state,
            "from_um": start,
            "starts_at_s": plan.t1_s,
            "duration_s": plan.traj_duration_s if math.isfinite(plan.traj_duration_s) else None,
        }

    def _apply_stop(self):
        self._require("stop")
        if self.state == EXPERIMENT:
            exp = self.experiment
            self.experiment = None
            self._set_state(ARMED, f"{exp.name} aborted" if exp else "stop")
            self.activity = "holding bias"
            self._event("experiment", name=exp.name if exp else "", status="aborted")
            return {"state": self.state}
        rest = self.rest_um if math.isfinite(self.rest_um) else self._sensed_now_um()
        start = self.plan.value_um(self.t_s) if self.plan is not None else self._sensed_now_um()
        plan = self._plan(start, rest, None, "stopping")
        self._hand_plan(plan)
        self.plan = plan
        self.stopping = True
        self.activity = "stopping"
        return {"state": self.state, "to_um": rest, "move_s": plan.move_s}

    def _apply_mode(self, name: str):
        self._require("mode")
        self.controller.set_mode(name)
        old, self.mode_name = self.mode_name, name
        self._event("mode", old=old, new=name)
        return {"mode": name}

    def _apply_set_params(self, params: dict):
        self._require("set_params")
        try:
            result = self.controller.set_params(**params)
        except (ValueError, TypeError, KeyError) as exc:
            raise BadArgument(f"params: {exc}") from None
        self._event("params", changed=sorted(params))
        return result if result is not None else self.get_params()

    def _apply_experiment(self, experiment: Experiment):
        self._require(experiment.name)
        self.experiment = experiment
        self._set_state(EXPERIMENT, experiment.name)
        self.activity = f"{experiment.name} 0 %"
        self._event("experiment", name=experiment.name, status="started", duration_s=experiment.duration_s)
        return {"state": self.state, "experiment": experiment.name, "duration_s": experiment.duration_s}

    def _apply_identify(self, experiment: Experiment):
        return self._apply_experiment(experiment)

    def _apply_calibrate(self, experiment: Experiment):
        return self._apply_experiment(experiment)

    def _apply_load_models(self, controller: Controller):
        """Swap in a controller built (off the loop) from new models; keeps the mode."""
        self._require("load_models")
        controller.set_mode(self.mode_name)
        self.controller = controller
        self._event("models", status="controller replaced")
        return {"loaded": True, "state": self.state}

    def _apply_shutdown(self):
        self.plan = None
        self.experiment = None
        self.stopping = False
        self._set_state(OFF, "shutdown")
        self.activity = "ramping to safe"
        return {"state": self.state}

    def _apply_snapshot(self, fn: Callable[[], Any]):
        """Run ``fn`` in the loop's thread between ticks (consistent copies of controller state)."""
        return fn()

    def _apply_debug_stall(self, seconds: float):
        """Test-only: block the loop's thread for ``seconds`` (the daemon gates it behind config)."""
        self.debug_stall_s = float(seconds)
        return {"stalling_s": self.debug_stall_s}

    def _latch(self, cause: str, condition: Callable[[Sample], bool] | None = None) -> None:
        if self.state == FAULT:
            return
        if self.state == OFF:
            self._event("fault", cause=cause, state=OFF)
            return
        self.fault_cause = cause
        self._fault_condition = condition
        self.plan = None
        self.experiment = None
        self.stopping = False
        self._set_state(FAULT, cause)
        self.activity = "ramping to safe"
        self._event("fault", cause=cause)

    # -- per tick ----------------------------------------------------------------------------------------
    def tick(self, sample: Sample, t_s: float) -> float:
        """The Loop's tick function: apply queued commands, check the sample, then the command of
        the state (the controller's while running, the experiment's programme, or a ramp)."""
        self.t_s = t_s
        self.last_sample = sample
        if self._queue:
            self._queue.drain(self._apply)
        if self.debug_stall_s:  # test-only (the daemon gates it behind config)
            stall, self.debug_stall_s = self.debug_stall_s, 0.0
            time.sleep(stall)
        st = self.state
        if (
            st != FAULT
            and st != OFF
            and (sample.flags or (st == RUNNING and not math.isfinite(sample.lockin_r_v)))
        ):
            # (a clean sample with a finite R passes unchanged)
            fault = sample_fault(sample, running=st == RUNNING, experiment=st == EXPERIMENT)
            if fault is not None:
                self._latch(*fault)
                st = self.state
        if st == RUNNING:
            return self._tick_running(sample, t_s)
        if st == EXPERIMENT:
            return self._tick_experiment(sample, t_s)
        if st == ARMED:
            return self._ramp(self.bias_current_a, self.cfg.current_slew_a_per_s * self.period_s)
        return self._tick_to_safe(st)

    def _fault_ramp(self, cause: str) -> float:
        """Latch ``cause`` and take this tick's step of the fast ramp to safe."""
        self._latch(cause)
        return self._ramp(self.safe_current_a, self.cfg.fault_slew_a_per_s * self.period_s)

    def _tick_running(self, sample: Sample, t_s: float) -> float:
        plan = self.plan
        spindle = plan.traj if plan is not None and getattr(plan.traj, "angle_indexed", False) else None
        if spindle is not None:  # this tick's encoder reading, before the plan's value of it
            fault = spindle_track.feed(spindle, t_s, sample)
            if fault is not None:
                self._latch(*fault)
                return self._ramp(self.safe_current_a, self.cfg.fault_slew_a_per_s * self.period_s)
        if plan is not None:
            try:
                broke = plan.advance(t_s)  # the desired value of this tick, held to the limits
            except Exception as exc:
                broke = f"{plan.label}: {type(exc).__name__}: {exc}"
            if broke is not None:
                return self._fault_ramp(f"trajectory.limit: {broke}")
        try:
            u = float(self.controller.step(sample, t_s))
        except Exception as exc:
            return self._fault_ramp(f"controller error: {type(exc).__name__}: {exc}")
        if not math.isfinite(u):
            return self._fault_ramp(f"controller output not finite: {u!r}")
        if spindle is not None:  # spindle-synchronous learning from the self-sensed position
            spindle_track.learn(spindle, t_s, self.controller)
        if self.stopping and self.plan is not None and self.plan.done(t_s):
            self.stopping = False
            self.plan = None
            self._set_state(ARMED, "stopped")
            self.activity = "holding bias"
        if u < self.current_lo_a:  # min(max(u, lo), hi) for the finite u
            u = self.current_lo_a
        elif u > self.current_hi_a:
            u = self.current_hi_a
        self.u_a = u
        return u

    def _tick_experiment(self, sample: Sample, t_s: float) -> float:
        exp = self.experiment
        assert exp is not None  # the EXPERIMENT state holds one
        u = exp.step(sample, t_s)
        if not math.isfinite(u):
            return self._fault_ramp(f"{exp.name}: programme output not finite")
        u = min(max(u, self.current_lo_a), self.current_hi_a)
        self.activity = f"{exp.name} {100 * exp.progress:.0f} %"
        if exp.done:
            self.experiment = None
            self._set_state(ARMED, f"{exp.name} done")
            self.activity = "holding bias"
            self._event("experiment", name=exp.name, status="done", ticks=exp.n)
            if self.on_experiment_done is not None:
                self.on_experiment_done(exp.name, exp.record, exp.meta)
        self.u_a = u
        return u

    def _tick_to_safe(self, st: str) -> float:
        """idle, fault, off: ramp to the safe current (fast in fault), then the amplifier off."""
        rate = self.cfg.fault_slew_a_per_s if st == FAULT else self.cfg.current_slew_a_per_s
        u = self._ramp(self.safe_current_a, rate * self.period_s)
        if u == self.safe_current_a and self.output_on:
            self._enable(False)
            self.activity = "safe"
            if st == OFF:
                self.finished = True
                self._event("shutdown", status="output safe, amplifier off")
        elif st == OFF and not self.output_on and not self.finished:
            self.finished = True
            self.activity = "safe"
            self._event("shutdown", status="output safe, amplifier off")
        return u

    def _ramp(self, target: float, max_step: float) -> float:
        u = self.u_a
        if u < target:
            u = min(u + max_step, target)
        elif u > target:
            u = max(u - max_step, target)
        self.u_a = u
        return u

    # -- queries (safe from any thread: reads of plain attributes) ----------------------------------------
    def get_params(self) -> dict:
        p = getattr(self.controller, "params", None)
        ctrl = p() if callable(p) else (dict(p) if isinstance(p, dict) else {})
        return {
            "controller": ctrl,
            "supervisor": {k: getattr(self.cfg, k) for k in self.cfg.__dataclass_fields__},
        }

    def desired_um(self) -> float:
        plan = self.plan
        return plan.value_um(self.t_s) if plan is not None and self.state == RUNNING else math.nan

    def status(self) -> dict:
        exp = self.experiment
        return {
            "state": self.state,
            "mode": self.mode_name,
            "activity": self.activity,
            "fault": self.fault_cause,
            "output_on": self.output_on,
            "current_a": self.u_a,
            "desired_um": _json_float(self.desired_um()),
            "t_s": self.t_s,
            "experiment": None if exp is None else {"name": exp.name, "progress": exp.progress},
            "plan": None
            if self.plan is None
            else {"label": self.plan.label, "t0_s": self.plan.t0_s, "span_s": _json_float(self.plan.span_s)},
            "commands_applied": self.commands_applied,
        }


def _json_float(x: float) -> float | None:
    return float(x) if isinstance(x, (int, float)) and math.isfinite(x) else None
