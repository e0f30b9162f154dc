"""The state machine that stands between the loop and the controller. Pure and tick-driven.

:class:`Supervisor` owns the states (idle, armed, running, experiment, fault, off), checks every
command before anything moves, and keeps the desired value within the stroke and slew limits.
Commands from other threads go through ``submit``. States, transitions and threading:
docs/ARCHITECTURE.md, "The supervisor"; the plans and experiments are ssgmt_rt.runtime.plans.
"""

from __future__ import annotations

import collections
import math
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping

from drivers.interface import Flag, Sample
from ssgmt_rt.config import ConfigError, bounds
from ssgmt_rt.control.angle_trajectory import SpindleError, spindle_not_running
from ssgmt_rt.control.trajectory import trajectory_from_config
from ssgmt_rt.runtime.controller import Controller, suggest_bias_current_a

# the refusals are re-exported: the service and the tests take them from here with the states
from ssgmt_rt.runtime.plans import (
    BadArgument,
    Experiment,
    IllegalState,
    OutOfRange,
    Plan,
    SupervisorError,
    calibrate_experiment,
    check_trajectory,
    identify_experiment,
)

IDLE, ARMED, RUNNING, EXPERIMENT, FAULT, OFF = "idle", "armed", "running", "experiment", "fault", "off"
STATES = (IDLE, ARMED, RUNNING, EXPERIMENT, FAULT, OFF)


@dataclass(frozen=True)
class SupervisorConfig:
    """The ``supervisor:`` section. Displacements in µm as the controller senses them."""

    stroke_min_um: float = field(default=0.0, metadata=bounds(ge=-1000, le=1000))
    stroke_max_um: float = field(default=90.0, metadata=bounds(ge=-1000, le=1000))
    move_speed_um_per_s: float = field(
        default=200.0, metadata=bounds(gt=0, le=1e6, doc="peak speed of setpoint moves and transitions")
    )
    max_slew_um_per_s: float = field(
        default=20000.0, metadata=bounds(gt=0, le=1e7, doc="steepest trajectory accepted")
    )
    # the armed state's current; None: the controller's suggestion (bias_current_a(), e.g. from its
    # model at the middle of its stroke), else the middle of the current window
    bias_current_a: float | None = field(default=None, metadata=bounds(ge=-20, le=20))
    current_min_a: float = field(default=-2.5, metadata=bounds(ge=-20, le=20))
    current_max_a: float = field(default=2.5, metadata=bounds(ge=-20, le=20))
    current_slew_a_per_s: float = field(
        default=20.0, metadata=bounds(gt=0, le=1e6, doc="arm/disarm/stop/shutdown current ramps")
    )
    fault_slew_a_per_s: float = field(
        default=2000.0, metadata=bounds(gt=0, le=1e7, doc="ramp to safe on a fault (the coil cannot jump)")
    )
    rest_um: float | None = None  # where `stop` returns; None: where running began
    validate_horizon_s: float = field(
        default=120.0, metadata=bounds(gt=0, le=86400, doc="how far an endless trajectory is checked")
    )
    experiment_max_s: float = field(
        default=120.0,
        metadata=bounds(
            gt=0,
            le=3600,
            doc="longest identify/calibrate run accepted (its programme "
            "and record are built before it starts: 80 B a tick)",
        ),
    )

    def validate(self) -> None:
        if self.stroke_max_um <= self.stroke_min_um:
            raise ConfigError(
                "stroke_max_um", f"must be > stroke_min_um ({self.stroke_min_um}), got {self.stroke_max_um}"
            )
        if self.current_max_a <= self.current_min_a:
            raise ConfigError(
                "current_max_a", f"must be > current_min_a ({self.current_min_a}), got {self.current_max_a}"
            )
        if self.bias_current_a is not None and not (
            self.current_min_a <= self.bias_current_a <= self.current_max_a
        ):
            raise ConfigError(
                "bias_current_a",
                f"must be within [current_min_a, current_max_a] = "
                f"[{self.current_min_a}, {self.current_max_a}], got {self.bias_current_a}",
            )
        if self.rest_um is not None and not (self.stroke_min_um <= self.rest_um <= self.stroke_max_um):
            raise ConfigError(
                "rest_um",
                f"must be within the stroke [{self.stroke_min_um}, "
                f"{self.stroke_max_um}] um, got {self.rest_um}",
            )


# --------------------------------------------------------------------------------------------------
# Requests (thread-safe hand-off)
# --------------------------------------------------------------------------------------------------


class Request:
    """A queued command: ``wait(timeout_s)`` returns its result or raises its error."""

    __slots__ = ("name", "kwargs", "result", "error", "_done", "_lock", "_state")

    def __init__(self, name: str, kwargs: dict):
        self.name = name
        self.kwargs = kwargs
        self.result: Any = None
        self.error: BaseException | None = None
        self._done = threading.Event()
        self._lock = threading.Lock()
        self._state = "queued"  # queued → started | cancelled

    def take(self) -> bool:
        """The loop's thread: claim the request for applying (False if it was cancelled)."""
        with self._lock:
            if self._state == "cancelled":
                return False
            self._state = "started"
            return True

    def cancel(self) -> bool:
        """Withdraw a request that has not been applied (True); False if it is already applied."""
        with self._lock:
            if self._state == "queued":
                self._state = "cancelled"
                return True
            return False

    def finish(self, result: Any = None, error: BaseException | None = None) -> None:
        self.result, self.error = result, error
        self._done.set()

    @property
    def done(self) -> bool:
        return self._done.is_set()

    def wait(self, timeout_s: float | None = None) -> Any:
        if not self._done.wait(timeout_s):
            raise TimeoutError(
                f"command {self.name!r} not applied within {timeout_s} s (is the loop running?)"
            )
        if self.error is not None:
            raise self.error
        return self.result


# --------------------------------------------------------------------------------------------------
# The supervisor
# --------------------------------------------------------------------------------------------------

_ALLOWED = {
    "arm": (IDLE,),
    "disarm": (ARMED, RUNNING),
    "reset": (FAULT,),
    "setpoint": (ARMED, RUNNING),
    "track": (ARMED, RUNNING),
    "stop": (RUNNING, EXPERIMENT),
    "mode": (IDLE, ARMED, RUNNING),
    "set_params": (IDLE, ARMED, RUNNING),
    "identify": (ARMED,),
    "calibrate": (ARMED,),
    "load_models": (IDLE, ARMED),
}

_SENSOR_FIELDS = ("lockin_r_v",)
_FATAL_FLAGS = {
    Flag.AMP_FAULT: "amplifier fault",
    Flag.IO_ERROR: "rig I/O error",
    Flag.WATCHDOG_TRIPPED: "amplifier watchdog tripped",
}


def _flag_raised(flag: Flag) -> Callable[[Sample], bool]:
    """The reset condition of a fault latched on ``flag``: whether a sample still raises it."""
    return lambda x: bool(x.flags & flag)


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
        self.current_lo_a = max(self.cfg.current_min_a, -current_limit_a)
        self.current_hi_a = min(self.cfg.current_max_a, current_limit_a)
        if not (self.current_lo_a <= self.safe_current_a <= self.current_hi_a):
            # the safe current always wins over the configured window
            self.current_lo_a = min(self.current_lo_a, self.safe_current_a)
            self.current_hi_a = max(self.current_hi_a, self.safe_current_a)
        bias = self.cfg.bias_current_a
        if bias is None:
            bias = suggest_bias_current_a(controller)
            if bias is None:
                bias = 0.5 * (self.current_lo_a + self.current_hi_a)
        self.bias_current_a = min(max(bias, self.current_lo_a), self.current_hi_a)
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
        self._queue: collections.deque[Request] = collections.deque()
        self.commands_applied = 0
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
        req = Request(command, kwargs)
        self._queue.append(req)
        return req

    def _drain(self) -> None:
        q = self._queue
        while q:
            req = q.popleft()
            if not req.take():
                continue
            try:
                result = getattr(self, f"_apply_{req.name}")(**req.kwargs)
            except SupervisorError as exc:
                req.finish(error=exc)
            except Exception as exc:  # a bug in a command must not kill the loop
                req.finish(error=SupervisorError(f"{req.name}: {type(exc).__name__}: {exc}"))
            else:
                req.finish(result)
            self.commands_applied += 1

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
    def _check_um(self, um: Any, what: str) -> float:
        if isinstance(um, bool) or not isinstance(um, (int, float)):
            raise BadArgument(f"{what} must be a number (um), got {type(um).__name__} {um!r}")
        um = float(um)
        if not math.isfinite(um):
            raise BadArgument(f"{what} must be finite, got {um!r}")
        lo, hi, _ = self.limits()
        if not (lo <= um <= hi):
            raise OutOfRange(f"{what} {um:g} um is beyond the stroke [{lo:g}, {hi:g}] um")
        return um

    def _prepare_setpoint(self, um: Any) -> dict:
        return {"um": self._check_um(um, "setpoint")}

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
        lo, hi, slew = self.cfg.stroke_min_um, self.cfg.stroke_max_um, self.cfg.max_slew_um_per_s
        lim = getattr(self.controller, "limits", None)
        if lim is not None:
            lo = max(lo, float(getattr(lim, "min_um", lo)))
            hi = min(hi, float(getattr(lim, "max_um", hi)))
            slew = min(slew, float(getattr(lim, "max_slew_um_per_s", slew)))
        return lo, hi, slew

    def _slew_key(self) -> str:
        """Where the slew limit that applies comes from (the smaller of ours and the controller's)."""
        lim = getattr(self.controller, "limits", None)
        ctrl = getattr(lim, "max_slew_um_per_s", None)
        if ctrl is not None and float(ctrl) < self.cfg.max_slew_um_per_s:
            return getattr(lim, "slew_key", "") or "the controller's slew limit"
        return "supervisor.max_slew_um_per_s"

    def _prepare_track(
        self, trajectory: Any, label: str = "trajectory", start_s: float | None = None
    ) -> dict:
        if isinstance(trajectory, Mapping):
            try:
                trajectory = trajectory_from_config(trajectory, "trajectory")
            except ConfigError as exc:
                raise BadArgument(str(exc)) from None
            if label == "trajectory":
                label = f"track {trajectory.kind}"
        if getattr(trajectory, "angle_indexed", False):
            self._prepare_spindle(trajectory)
        checked = self.check_trajectory(trajectory)
        if start_s is not None and not (isinstance(start_s, (int, float)) and math.isfinite(start_s)):
            raise BadArgument(f"track: start_s must be a finite loop time, got {start_s!r}")
        return {"trajectory": trajectory, "label": label, "checked": checked, "start_s": start_s}

    def _prepare_spindle(self, traj: Any) -> None:
        """An angle-indexed kind: refused without a spindle, else checked at the spindle's speed
        now (the latest sample's) against the stroke and the slew limit, before motion."""
        if self.spindle_counts_per_rev <= 0:
            raise BadArgument(
                f"track {traj.kind}: the rig has no spindle (Capabilities.has_spindle is false): "
                f"angle-indexed trajectories need one"
            )
        s = self.last_sample
        speed = float(s.spindle_speed_hz) if s is not None else math.nan
        lo, hi, slew = self.limits()
        try:
            traj.prepare(
                speed,
                counts_per_rev=self.spindle_counts_per_rev,
                stroke_um=(lo, hi),
                slew_limit_um_per_s=slew,
                period_s=self.period_s,
            )
        except SpindleError as exc:
            key = f" ({self._slew_key()})" if "slew limit" in str(exc) else ""
            raise OutOfRange(f"track {exc}{key}") from None

    def _prepare_mode(self, name: Any) -> dict:
        modes = getattr(self.controller, "MODES", None) or getattr(self.controller, "modes", None)
        if not isinstance(name, str):
            raise BadArgument(f"mode must be a string, got {type(name).__name__} {name!r}")
        if modes and name not in modes:
            raise BadArgument(f"unknown mode {name!r} (modes: {', '.join(modes)})")
        return {"name": name}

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
        sense = getattr(self.controller, "sense_um", None)
        if sense is not None and self.last_sample is not None:
            try:
                v = float(sense(self.last_sample))
                if math.isfinite(v):
                    return v
            except Exception:
                pass
        v = getattr(self.controller, "last_sensed_um", math.nan)
        if isinstance(v, (int, float)) and math.isfinite(v):
            return float(v)
        if self.cfg.rest_um is not None:
            return self.cfg.rest_um
        return 0.5 * (self.cfg.stroke_min_um + self.cfg.stroke_max_um)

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
        start = self._sensed_now_um()
        lo, hi, _ = self.limits()
        if not (lo - 1e-6 <= start <= hi + 1e-6):
            raise OutOfRange(
                f"the tool is at {start:.4g} um, outside the stroke [{lo:.4g}, {hi:.4g}] "
                f"um the controller allows: a move cannot start there (bias point "
                f"{self.bias_current_a:.3g} A; check supervisor.bias_current_a and the "
                f"calibrated range)"
            )
        return start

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
        if getattr(trajectory, "angle_indexed", False):
            delay = 0.0
            params = getattr(self.controller, "params", None)
            if callable(params):
                eff = (params() or {}).get("effective") or {}
                delay = float(eff.get("sensing_delay_ticks", 0.0) or 0.0) * self.period_s
            trajectory.bind(plan.t1_s, delay)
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
    def _check_sample(self, s: Sample) -> None:
        flags = s.flags
        if flags:
            for flag, what in _FATAL_FLAGS.items():
                # a tripped watchdog matters with the output on *in this sample* (AMP_DISABLED
                # clear): the sample of the tick that applies `arm` was taken before the output
                # came on (a target still tripped after a host crash is re-armed by that tick's
                # write, the lab rig's REARM)
                if flags & flag and (flag != Flag.WATCHDOG_TRIPPED or not flags & Flag.AMP_DISABLED):
                    self._latch(what, _flag_raised(flag))
                    return
            if self.state in (RUNNING, EXPERIMENT) and flags & (Flag.LOCKIN_OVERLOAD | Flag.LOCKIN_UNLOCKED):
                self._latch(
                    f"lock-in {'overload' if flags & Flag.LOCKIN_OVERLOAD else 'unlocked'}: "
                    f"the sensed displacement is not trustworthy",
                    lambda x: bool(x.flags & (Flag.LOCKIN_OVERLOAD | Flag.LOCKIN_UNLOCKED)),
                )
                return
        if self.state == RUNNING:
            r = s.lockin_r_v
            if not math.isfinite(r):
                self._latch(
                    f"sensor value not finite: lockin_r_v = {r!r}", lambda x: not math.isfinite(x.lockin_r_v)
                )

    def tick(self, sample: Sample, t_s: float) -> float:
        """The Loop's tick function: apply queued commands, check the sample, then the command of
        the state (the controller's while running, the experiment's programme, or a ramp)."""
        self.t_s = t_s
        self.last_sample = sample
        if self._queue:
            self._drain()
        if self.debug_stall_s:  # test-only (the daemon gates it behind config)
            stall, self.debug_stall_s = self.debug_stall_s, 0.0
            time.sleep(stall)
        st = self.state
        if (
            st != FAULT
            and st != OFF
            and (sample.flags or (st == RUNNING and not math.isfinite(sample.lockin_r_v)))
        ):
            self._check_sample(sample)  # (a clean sample with a finite R passes it unchanged)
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
            why = spindle.feed(t_s, sample)
            if why is not None:
                p = spindle.estimator.p
                self._latch(why, lambda x: spindle_not_running(x, p.min_speed_hz, p.direction))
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
            spindle.learn(t_s, float(getattr(self.controller, "last_sensed_um", math.nan)))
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


_COMMANDS = (
    "arm",
    "disarm",
    "reset",
    "setpoint",
    "track",
    "stop",
    "mode",
    "set_params",
    "identify",
    "calibrate",
    "load_models",
    "shutdown",
    "snapshot",
    "debug_stall",
)
