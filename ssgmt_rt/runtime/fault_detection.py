"""Fault detection: pure, per tick, no I/O, no clocks, nothing allocated on the healthy path.

A :class:`FaultMonitor` looks at each tick's sample and returns a cause (``"class: detail"``) or
None; the supervisor latches it. The classes are :data:`FAULT_CLASSES`, the thresholds
:class:`FaultConfig`; :func:`monitored_tick` and :func:`loop_cause` wire it into the loop.
What each class checks: docs/ARCHITECTURE.md, "Fault detection".
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from drivers.interface import Capabilities, Flag, Sample
from ssgmt_rt.config import ConfigError, bounds
from ssgmt_rt.control.angle_trajectory import SPINDLE_FAULT_CLASSES
from ssgmt_rt.runtime.controller import Controller
from ssgmt_rt.runtime.supervisor import Supervisor

#: Every fault class of issue 6, with what raises it, in the order :meth:`FaultMonitor.check` looks.
FAULT_CLASSES: dict[str, str] = {
    "rig.io_error": "the rig reported a transport error (Flag.IO_ERROR, or RigError from read/write)",
    "rig.stale": "stale_ticks samples in a row repeat old data (Flag.STALE, or seq did not advance)",
    "amp.fault": "the amplifier reports a fault (Flag.AMP_FAULT) or its watchdog tripped with the output on",
    "sensor.nonfinite": "a sensor value is NaN or infinite",
    "lockin.overload": "the lock-in's signal input is overloaded (Flag.LOCKIN_OVERLOAD)",
    "lockin.unlocked": "the lock-in's reference is not locked (Flag.LOCKIN_UNLOCKED)",
    "amp.over_current": "the measured drive current exceeds max_current_a",
    "sensor.range": "a sensor value outside its plausible range (R, theta, thermocouple)",
    "thermal.over_temperature": "the actuator temperature exceeds max_temperature_c",
    "force.preload_lost": "the force reading fell below force_min_n (preload lost)",
    "force.overload": "the force reading exceeds force_max_n (overload)",
    "sensor.stuck": "R frozen for stuck_window_ticks while the command moved",
    "controller.diverged": "controller weights or output not finite or beyond their bounds",
    "loop.deadline_misses": "loop.max_consecutive_misses deadlines missed in a row (detected by the Loop)",
}

#: Classes the supervisor latches itself (ssgmt_rt/runtime/supervisor.py; their causes are built in
#: sample_checks.py and spindle_track.py); gone once it resets (the
#: trajectory is dropped when the fault latches).
SUPERVISOR_FAULT_CLASSES: dict[str, str] = {
    "trajectory.limit": "a running trajectory left the stroke or exceeded the slew limit it was accepted under",
    **SPINDLE_FAULT_CLASSES,
}

#: Classes whose cause is gone once the supervisor resets (the condition is always False).
RESET_CLEARS = ("controller.diverged", "loop.deadline_misses")

# plain ints: IntFlag arithmetic costs ~1 µs per operation, an int's ~30 ns
_IO_ERROR, _STALE = int(Flag.IO_ERROR), int(Flag.STALE)
_OVERLOAD, _UNLOCKED = int(Flag.LOCKIN_OVERLOAD), int(Flag.LOCKIN_UNLOCKED)
_AMP_FAULT, _WATCHDOG, _DISABLED = int(Flag.AMP_FAULT), int(Flag.WATCHDOG_TRIPPED), int(Flag.AMP_DISABLED)

_BIG = 1e300  # "any finite value" bound: inf and NaN fail ``-_BIG <= v <= _BIG``
_THETA_LIM = math.pi + 1e-9


def fault_class(cause: str) -> str:
    """The class of a cause string (``"sensor.stuck: ..."`` → ``"sensor.stuck"``); ``""`` if none."""
    head = cause.split(":", 1)[0].strip()
    return head if head in FAULT_CLASSES or head in SUPERVISOR_FAULT_CLASSES else ""


def loop_cause(message: str) -> str:
    """A Loop ``on_fault`` message with its class prefixed (``rig.io_error`` or
    ``loop.deadline_misses``), so every latched cause reads ``class: detail``."""
    if fault_class(message):
        return message
    if message.startswith("rig I/O error"):
        detail = message[len("rig I/O error") :].lstrip(": ")
        return f"rig.io_error: {detail or message}"
    if "deadline" in message:
        return f"loop.deadline_misses: {message}"
    return message


@dataclass(frozen=True)
class FaultConfig:
    """The ``faults:`` section: thresholds of the fault monitor. Defaults suit the simulated rig
    (config/sim.yaml) and the paper's operating range (bias ≈ 1.2 A, R ≈ 185–345 mV, preload ≈
    630 N, 22–70 °C); the lab's values belong in its configuration file."""

    lockin_r_min_v: float = field(
        default=0.02, metadata=bounds(ge=0, doc="lowest plausible R while the output is on (V RMS)")
    )
    lockin_r_max_v: float = field(
        default=0.75,
        metadata=bounds(
            gt=0, doc="highest plausible R while the output is on (V RMS; ~ the 1 V peak input range)"
        ),
    )
    lockin_settle_s: float = field(
        default=0.05,
        metadata=bounds(
            ge=0, le=10, doc="R range and stuck checks start this long after the output is switched on"
        ),
    )
    temperature_sensor_min_c: float = field(
        default=-20.0,
        metadata=bounds(
            ge=-273.15, doc="a thermocouple reading below this is a broken sensor (sensor.range)"
        ),
    )
    temperature_sensor_max_c: float = field(
        default=250.0,
        metadata=bounds(le=2000, doc="a thermocouple reading above this is a broken sensor (sensor.range)"),
    )
    max_temperature_c: float = field(
        default=85.0, metadata=bounds(doc="over-temperature above this (the paper's chamber runs to 70 °C)")
    )
    temperature_hysteresis_c: float = field(
        default=5.0,
        metadata=bounds(ge=0, doc="the over-temperature is gone only below max_temperature_c minus this"),
    )
    max_current_a: float = field(
        default=2.6,
        metadata=bounds(
            gt=0,
            doc="|measured current| above this is over-current: just above the supervisor's "
            "current window (2.5 A); the 22.4 ohm coil at the 60 V compliance takes 2.68 A",
        ),
    )
    force_min_n: float = field(default=300.0, metadata=bounds(doc="preload lost below this (N)"))
    force_max_n: float = field(default=1500.0, metadata=bounds(doc="overload above this (N)"))
    stuck_window_ticks: int = field(
        default=50,
        metadata=bounds(
            ge=0, doc="R frozen this many ticks while the command moves is a stuck signal; 0 disables"
        ),
    )
    stuck_tolerance_v: float = field(
        default=1e-5,
        metadata=bounds(
            ge=0, doc="R within this of one value counts as frozen (below one ADC step of the R channel)"
        ),
    )
    stuck_min_command_a: float = field(
        default=0.02,
        metadata=bounds(gt=0, doc="the command must have moved at least this much over the frozen run"),
    )
    stale_ticks: int = field(default=3, metadata=bounds(ge=1, doc="stale samples in a row"))
    flag_ticks: int = field(
        default=1, metadata=bounds(ge=1, doc="lock-in overload/unlock flags in a row before it is a fault")
    )
    max_weight_norm: float = field(
        default=1e3,
        metadata=bounds(
            gt=0, doc="Euclidean norm bound of each controller weight vector (dimensionless taps)"
        ),
    )
    max_abs_output_a: float = field(
        default=10.0,
        metadata=bounds(gt=0, doc="bound of the command the loop writes (the amplifier's rating)"),
    )

    def validate(self) -> None:
        if self.lockin_r_max_v <= self.lockin_r_min_v:
            raise ConfigError(
                "lockin_r_max_v",
                f"must be > lockin_r_min_v ({self.lockin_r_min_v}), got {self.lockin_r_max_v}",
            )
        if self.temperature_sensor_max_c <= self.temperature_sensor_min_c:
            raise ConfigError(
                "temperature_sensor_max_c",
                f"must be > temperature_sensor_min_c "
                f"({self.temperature_sensor_min_c}), got {self.temperature_sensor_max_c}",
            )
        if not (self.temperature_sensor_min_c < self.max_temperature_c < self.temperature_sensor_max_c):
            raise ConfigError(
                "max_temperature_c",
                f"must be within the sensor's range "
                f"({self.temperature_sensor_min_c}, {self.temperature_sensor_max_c}) °C, "
                f"got {self.max_temperature_c}",
            )
        if self.max_temperature_c - self.temperature_hysteresis_c <= self.temperature_sensor_min_c:
            raise ConfigError(
                "temperature_hysteresis_c",
                f"leaves no reset window above temperature_sensor_min_c, got {self.temperature_hysteresis_c}",
            )
        if self.force_max_n <= self.force_min_n:
            raise ConfigError(
                "force_max_n", f"must be > force_min_n ({self.force_min_n}), got {self.force_max_n}"
            )


def _weights_accessor(controller: Controller | Callable[[], Any] | None) -> Callable[[], Any] | None:
    """How to get the controller's weight arrays: ``weights_view()`` (live arrays, the composite
    controller), else ``weights()`` (lists or a dict of them), else the object itself if it is a
    plain callable returning arrays."""
    if controller is None:
        return None
    for name in ("weights_view", "weights"):
        fn = getattr(controller, name, None)
        if callable(fn):
            return fn
    if callable(controller) and not hasattr(controller, "step"):
        return controller
    return None


class FaultMonitor:
    """Per-tick fault detection. ``FaultMonitor(config, period_s, capabilities=None)``.

    ``capabilities`` (the rig's) says which fields exist: temperature, force and lock-in phase are
    checked only where the rig has them (a field it lacks is NaN by contract). Without it every
    field is checked.
    """

    def __init__(
        self,
        config: FaultConfig | None = None,
        period_s: float = 1e-3,
        *,
        capabilities: Capabilities | None = None,
    ):
        if not (isinstance(period_s, (int, float)) and math.isfinite(period_s) and period_s > 0):
            raise ValueError(f"fault monitor: period_s must be a positive number, got {period_s!r}")
        self.config = cfg = config or FaultConfig()
        self.period_s = float(period_s)
        has_t = capabilities is None or capabilities.has_temperature
        has_f = capabilities is None or capabilities.has_force
        has_th = capabilities is None or capabilities.has_lockin_phase
        # (field, lo, hi): one comparison per field per tick; NaN and inf fail it
        # A rig without the lock-in's phase (the lab rig: R alone on an analog input) has no X/Y/θ.
        fields: list[tuple[str, float, float]] = [("current_a", -_BIG, _BIG)]
        if has_th:
            fields += [
                ("lockin_x_v", -_BIG, _BIG),
                ("lockin_y_v", -_BIG, _BIG),
                ("lockin_theta_rad", -_THETA_LIM, _THETA_LIM),
            ]
        if has_t:
            fields.append(("temperature_c", cfg.temperature_sensor_min_c, cfg.temperature_sensor_max_c))
        if has_f:
            fields.append(("force_n", -_BIG, _BIG))
        self._fields = tuple(fields)
        self._has_t, self._has_f = has_t, has_f
        self._settle_ticks = int(math.ceil(cfg.lockin_settle_s / self.period_s - 1e-9))
        self._lim2 = cfg.max_weight_norm**2
        # the thresholds of the healthy path, looked up once (the config is frozen)
        self._limits = (
            cfg.flag_ticks,
            cfg.max_current_a,
            cfg.lockin_r_max_v,
            cfg.lockin_r_min_v,
            cfg.max_temperature_c,
            cfg.force_min_n,
            cfg.force_max_n,
            cfg.stuck_window_ticks,
            cfg.max_abs_output_a,
        )
        self._ctrl: Controller | Callable[[], Any] | None = None
        self._ctrl_fn: Callable[[], Any] | None = None
        self.reset()

    def reset(self) -> None:
        """Forget the tracked history (stuck run, stale run, flag runs, time since output on)."""
        self.ticks = 0
        self.on_ticks = 0  # ticks since the amplifier output came on (0: off)
        self.last_seq = -1
        self.stale_run = 0
        self.overload_run = 0
        self.unlock_run = 0
        self._stuck_ref = math.nan
        self.stuck_run = 0
        self._cmd_lo = math.inf
        self._cmd_hi = -math.inf
        self.cause: str | None = None  # the last cause check() returned
        self.cause_class = ""

    # -- tracking and the check (every tick, every state) -------------------------------------------
    def check(
        self, sample: Sample, command_a: float, controller: Controller | Callable[[], Any] | None = None
    ) -> str | None:
        """The first fault this sample shows, as ``"class: detail"``, or None.

        ``command_a``: the command the loop wrote last (``Supervisor.u_a``); ``controller``: an
        object with ``weights_view()``/``weights()``, or a callable returning weight arrays.
        """
        # tracking first: the runs the checks below look at (stale, flags, stuck, time since on)
        s = sample
        self.ticks += 1
        flags = int(s.flags)
        if flags & _DISABLED:
            self.on_ticks = 0
        else:
            self.on_ticks += 1
        seq = s.seq
        last_seq = self.last_seq
        if flags & _STALE or (last_seq > 0 and seq <= last_seq):
            self.stale_run += 1
        elif self.stale_run:
            self.stale_run = 0
        if seq > last_seq:
            self.last_seq = seq
        if flags & (_OVERLOAD | _UNLOCKED):
            self.overload_run = self.overload_run + 1 if flags & _OVERLOAD else 0
            self.unlock_run = self.unlock_run + 1 if flags & _UNLOCKED else 0
        elif self.overload_run or self.unlock_run:
            self.overload_run = self.unlock_run = 0
        # stuck: the run of ticks R stays within tolerance of the run's first value, and the
        # command's excursion over that run
        r = s.lockin_r_v
        tol = self.config.stuck_tolerance_v
        ref = self._stuck_ref
        if r - ref <= tol and ref - r <= tol:  # False for NaN
            self.stuck_run += 1
            if command_a < self._cmd_lo:
                self._cmd_lo = command_a
            if command_a > self._cmd_hi:
                self._cmd_hi = command_a
        else:
            self._stuck_ref = r
            self.stuck_run = 1
            self._cmd_lo = self._cmd_hi = command_a
        cause = self._find(s, command_a, controller, flags)
        if cause is not None:
            self.cause = cause
            self.cause_class = cause.split(":", 1)[0]
        return cause

    def _find(
        self, s: Sample, command_a: float, controller: Controller | Callable[[], Any] | None, flags: int
    ) -> str | None:
        cfg = self.config
        if flags & _IO_ERROR:
            return "rig.io_error: the sample is flagged IO_ERROR (a transport error while reading it)"
        if self.stale_run >= cfg.stale_ticks:
            return (
                f"rig.stale: {self.stale_run} stale samples in a row (limit {cfg.stale_ticks}; seq {s.seq})"
            )
        if flags & _AMP_FAULT:  # before the lock-in: a trip overloads its input
            return "amp.fault: the amplifier reports a fault (AMP_FAULT)"
        if flags & _WATCHDOG and not flags & _DISABLED:
            return "amp.fault: the amplifier's watchdog zeroed the output with the output on"
        r = s.lockin_r_v
        if not (-_BIG <= r <= _BIG):
            return f"sensor.nonfinite: lockin_r_v is {r!r}"
        range_cause = None
        for name, lo, hi in self._fields:
            v = getattr(s, name)
            if not (lo <= v <= hi):
                if not math.isfinite(v):
                    return f"sensor.nonfinite: {name} is {v!r}"
                if range_cause is None:
                    range_cause = f"sensor.range: {name} = {v:.6g} outside [{lo:.6g}, {hi:.6g}]"
        flag_ticks, max_i, r_max, r_min, t_max, f_min, f_max, win, max_out = self._limits
        if self.overload_run >= flag_ticks:
            return f"lockin.overload: the signal input is overloaded ({self.overload_run} ticks)"
        if self.unlock_run >= flag_ticks:
            return f"lockin.unlocked: the reference is not locked ({self.unlock_run} ticks)"
        i = s.current_a
        if i > max_i or -i > max_i:
            return f"amp.over_current: |current_a| = {abs(i):.4g} A above {max_i:g} A"
        if range_cause is not None:
            return range_cause
        settled = self.on_ticks > self._settle_ticks
        if r > r_max or (settled and r < r_min):
            return f"sensor.range: lockin_r_v = {r:.6g} V outside [{r_min:g}, {r_max:g}] V"
        if self._has_t and s.temperature_c > t_max:
            return f"thermal.over_temperature: temperature_c = {s.temperature_c:.1f} °C above {t_max:g} °C"
        if self._has_f:
            f = s.force_n
            if f < f_min:
                return f"force.preload_lost: force_n = {f:.1f} N below {f_min:g} N"
            if f > f_max:
                return f"force.overload: force_n = {f:.1f} N above {f_max:g} N"
        if (
            win
            and settled
            and self.stuck_run >= win
            and self._cmd_hi - self._cmd_lo >= cfg.stuck_min_command_a
        ):
            return (
                f"sensor.stuck: lockin_r_v stayed within {cfg.stuck_tolerance_v:g} V of "
                f"{self._stuck_ref:.6g} V for {self.stuck_run} ticks while the command moved "
                f"{self._cmd_hi - self._cmd_lo:.3g} A"
            )
        if not (-max_out <= command_a <= max_out):
            return f"controller.diverged: the command {command_a!r} A is not finite or beyond ±{max_out:g} A"
        if controller is not None:
            return self._check_weights(controller)
        return None

    def _check_weights(self, controller: Controller | Callable[[], Any]) -> str | None:
        if controller is not self._ctrl:
            self._ctrl = controller
            self._ctrl_fn = _weights_accessor(controller)
        fn = self._ctrl_fn
        if fn is None:
            return None
        w = fn()
        lim2 = self._lim2
        if type(w) is tuple:  # the composite's (Ĝ taps, C taps): fast path
            for k, arr in enumerate(w):
                if type(arr) is not np.ndarray or arr.ndim != 1:
                    break
                n2 = arr.dot(arr)
                if not n2 <= lim2:  # NaN fails too
                    return self._diverged(f"weights[{k!r}]", float(n2))
            else:
                return None
        elif isinstance(w, np.ndarray):
            n2 = float(w @ w) if w.ndim == 1 else float(np.vdot(w, w))
            if not n2 <= lim2:
                return self._diverged("weights", n2)
            return None
        items = w.items() if isinstance(w, dict) else enumerate(w)
        for key, arr in items:
            if isinstance(arr, np.ndarray):
                n2 = float(arr @ arr) if arr.ndim == 1 else float(np.vdot(arr, arr))
            elif isinstance(arr, (int, float)):
                n2 = float(arr) * float(arr)
            else:
                a = np.asarray(arr, dtype=float).ravel()
                n2 = float(a @ a)
            if not n2 <= lim2:  # NaN fails too
                return self._diverged(f"weights[{key!r}]", n2)
        return None

    def _diverged(self, what: str, n2: float) -> str:
        norm = math.sqrt(n2) if n2 == n2 else n2
        return (
            f"controller.diverged: {what} norm {norm:.4g} is not finite or above "
            f"{self.config.max_weight_norm:g}"
        )

    # -- is the cause still there? -------------------------------------------------------------------
    def present(self, cls: str, s: Sample) -> bool:
        """Whether fault class ``cls`` still holds on ``s`` (the latest sample the monitor tracked)."""
        cfg = self.config
        flags = s.flags
        if cls == "rig.io_error":
            return bool(flags & Flag.IO_ERROR)
        if cls == "rig.stale":
            return self.stale_run > 0
        if cls == "sensor.nonfinite":
            if not math.isfinite(s.lockin_r_v):
                return True
            return any(not math.isfinite(getattr(s, name)) for name, _, _ in self._fields)
        if cls == "lockin.overload":
            return bool(flags & Flag.LOCKIN_OVERLOAD)
        if cls == "lockin.unlocked":
            return bool(flags & Flag.LOCKIN_UNLOCKED)
        if cls == "amp.fault":
            return bool(flags & Flag.AMP_FAULT) or bool(
                flags & Flag.WATCHDOG_TRIPPED and not flags & Flag.AMP_DISABLED
            )
        if cls == "amp.over_current":
            return not abs(s.current_a) <= cfg.max_current_a
        if cls == "sensor.range":
            if any(not (lo <= getattr(s, n) <= hi) for n, lo, hi in self._fields):
                return True
            r = s.lockin_r_v
            return r > cfg.lockin_r_max_v or (self.on_ticks > self._settle_ticks and r < cfg.lockin_r_min_v)
        if cls == "thermal.over_temperature":
            return not s.temperature_c <= cfg.max_temperature_c - cfg.temperature_hysteresis_c
        if cls == "force.preload_lost":
            return not s.force_n >= cfg.force_min_n
        if cls == "force.overload":
            return not s.force_n <= cfg.force_max_n
        if cls == "sensor.stuck":
            return bool(cfg.stuck_window_ticks) and self.stuck_run >= cfg.stuck_window_ticks
        if cls in RESET_CLEARS or cls in SUPERVISOR_FAULT_CLASSES:
            return False
        raise ValueError(f"unknown fault class {cls!r} (known: {', '.join(FAULT_CLASSES)})")

    def condition(self, cause: str) -> Callable[[Sample], bool] | None:
        """For ``Supervisor.fault(cause, condition)``: True while the cause's class still holds.
        None for a cause without a known class (the supervisor then allows reset at once)."""
        cls = fault_class(cause)
        if not cls or cls in RESET_CLEARS or cls in SUPERVISOR_FAULT_CLASSES:
            return None
        return lambda s: self.present(cls, s)

    def cleared(self, sample: Sample) -> bool:
        """Whether the last cause :meth:`check` returned is gone on ``sample``."""
        if not self.cause_class:
            return True
        return not self.present(self.cause_class, sample)


def monitored_tick(supervisor: Supervisor, monitor: FaultMonitor) -> Callable[[Sample, float], float]:
    """The Loop's tick function used by the daemon and by ``ssgmt simulate`` alike: check the
    sample (and the supervisor's last command and the controller), latch any fault with its reset
    condition, then let the supervisor compute the command (the safe output once latched).

    The controller is read from the supervisor every tick (``load_models`` swaps it between ticks),
    so the weights checked are always those of the controller that computes the command."""
    check = monitor.check
    condition = monitor.condition
    fault = supervisor.fault
    sup_tick = supervisor.tick

    def tick(sample: Sample, t_s: float) -> float:
        cause = check(sample, supervisor.u_a, supervisor.controller)
        if cause is not None:
            supervisor.t_s = t_s  # the events of the latch carry this tick's time
            fault(cause, condition(cause))
        return sup_tick(sample, t_s)

    return tick
