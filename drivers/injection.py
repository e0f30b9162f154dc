"""Fault injection for the simulated rig, scriptable from a scenario.

A scenario's ``faults:`` list (``{t_s, kind, duration_s?, ...params}``) is validated by
:func:`parse_faults` and played by :class:`FaultInjectingRig` (a :class:`drivers.interface.Rig`
by delegation) and :func:`inject_controller_faults`; one kind per fault class (:data:`FAULT_KINDS`).
The kinds, their parameters and timing: docs/SIM-RIG.md, "Fault injection". The harness that runs
each case under the supervisor is ssgmt_rt.experiments.fault_cases (docs/RELIABILITY.md).
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field, fields as dc_fields
from typing import Any, Callable, Iterable, Mapping

from drivers.interface import Capabilities, DelegatingRig, Flag, Rig, RigError, Sample
from ssgmt_rt.config import ConfigError, bounds, load_section

SAMPLE_FIELDS = (
    "lockin_x_v",
    "lockin_y_v",
    "lockin_r_v",
    "lockin_theta_rad",
    "current_a",
    "amp_voltage_v",
    "temperature_c",
    "force_n",
)


# --------------------------------------------------------------------------------------------------
# Fault entries
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class FaultSpec:
    """Common to every entry: when it starts and how long it lasts (None: to the end)."""

    kind: str
    t_s: float = field(metadata=bounds(ge=0, doc="loop time the fault starts"))
    duration_s: float | None = field(default=None, metadata=bounds(gt=0))

    def active(self, t_s: float) -> bool:
        eps = 1e-9
        if t_s < self.t_s - eps:
            return False
        return self.duration_s is None or t_s < self.t_s + self.duration_s - eps

    def params(self) -> dict:
        return {
            f.name: getattr(self, f.name)
            for f in dc_fields(self)
            if f.name not in ("kind", "t_s", "duration_s")
        }


@dataclass(frozen=True)
class NonFinite(FaultSpec):
    field: str = dataclasses.field(default="lockin_r_v", metadata=bounds(choices=SAMPLE_FIELDS))
    value: str = dataclasses.field(default="nan", metadata=bounds(choices=("nan", "inf", "-inf")))


@dataclass(frozen=True)
class OutOfRange(FaultSpec):
    field: str = dataclasses.field(default="lockin_r_v", metadata=bounds(choices=SAMPLE_FIELDS))
    value: float = 1.5


@dataclass(frozen=True)
class Stuck(FaultSpec):
    field: str = dataclasses.field(default="lockin_r_v", metadata=bounds(choices=SAMPLE_FIELDS))


@dataclass(frozen=True)
class LockinOverload(FaultSpec):
    pass


@dataclass(frozen=True)
class LockinUnlock(FaultSpec):
    pass


@dataclass(frozen=True)
class IoError(FaultSpec):
    on: str = field(default="read", metadata=bounds(choices=("read", "write")))


@dataclass(frozen=True)
class Timeout(FaultSpec):
    delay_s: float = field(default=0.0, metadata=bounds(ge=0, le=10))


@dataclass(frozen=True)
class OverCurrent(FaultSpec):
    current_a: float = field(default=3.0, metadata=bounds(ge=-20, le=20))
    slew_a_per_s: float | None = field(
        default=None,
        metadata=bounds(gt=0, doc="the runaway drifts from the command at this rate; null (default): a step"),
    )


@dataclass(frozen=True)
class AmpFault(FaultSpec):
    reason: str = "over-temperature trip (injected)"


@dataclass(frozen=True)
class OverTemperature(FaultSpec):
    rise_c: float = field(default=70.0, metadata=bounds(gt=0, le=1000))
    ramp_s: float = field(default=0.0, metadata=bounds(ge=0, le=3600))


@dataclass(frozen=True)
class PreloadLost(FaultSpec):
    load_n: float = field(default=-600.0, metadata=bounds(ge=-1e5, le=1e5))


@dataclass(frozen=True)
class ForceOverload(FaultSpec):
    load_n: float = field(default=1500.0, metadata=bounds(ge=-1e5, le=1e5))


@dataclass(frozen=True)
class Stall(FaultSpec):
    stall_s: float = field(default=0.02, metadata=bounds(gt=0, le=60))


@dataclass(frozen=True)
class ControllerDiverge(FaultSpec):
    growth: float = field(default=2.0, metadata=bounds(gt=1, le=1e6, doc="weights × this per tick"))


#: kind → (entry class, fault class it provokes)
FAULT_KINDS: dict[str, tuple[type[FaultSpec], str]] = {
    "nonfinite": (NonFinite, "sensor.nonfinite"),
    "out_of_range": (OutOfRange, "sensor.range"),
    "stuck": (Stuck, "sensor.stuck"),
    "lockin_overload": (LockinOverload, "lockin.overload"),
    "lockin_unlock": (LockinUnlock, "lockin.unlocked"),
    "io_error": (IoError, "rig.io_error"),
    "timeout": (Timeout, "rig.stale"),
    "over_current": (OverCurrent, "amp.over_current"),
    "amp_fault": (AmpFault, "amp.fault"),
    "over_temperature": (OverTemperature, "thermal.over_temperature"),
    "preload_lost": (PreloadLost, "force.preload_lost"),
    "force_overload": (ForceOverload, "force.overload"),
    "stall": (Stall, "loop.deadline_misses"),
    "controller_diverge": (ControllerDiverge, "controller.diverged"),
}

#: kinds the rig wrapper does not play (they act on the controller)
CONTROLLER_KINDS = ("controller_diverge",)


def parse_fault(entry: Any, key: str = "faults[0]") -> FaultSpec:
    """One entry ``{t_s, kind, ...}`` → its FaultSpec; ConfigError names ``key`` and the field."""
    if isinstance(entry, FaultSpec):
        return entry
    if not isinstance(entry, Mapping):
        raise ConfigError(key, f"must be a mapping {{t_s, kind, ...}}, got {type(entry).__name__} {entry!r}")
    kind = entry.get("kind")
    if kind is None:
        raise ConfigError(f"{key}.kind", f"is required (known: {', '.join(FAULT_KINDS)})")
    if not isinstance(kind, str) or kind not in FAULT_KINDS:
        raise ConfigError(f"{key}.kind", f"unknown fault {kind!r} (known: {', '.join(FAULT_KINDS)})")
    return load_section(FAULT_KINDS[kind][0], entry, key)


def parse_faults(entries: Iterable[Any] | None, prefix: str = "faults") -> tuple[FaultSpec, ...]:
    """A scenario's ``faults:`` list → FaultSpecs (sorted by start time)."""
    if entries is None:
        return ()
    if isinstance(entries, (str, bytes, Mapping)) or not isinstance(entries, Iterable):
        raise ConfigError(prefix, f"must be a list of {{t_s, kind, ...}}, got {type(entries).__name__}")
    specs = [parse_fault(e, f"{prefix}[{i}]") for i, e in enumerate(entries)]
    return tuple(sorted(specs, key=lambda f: f.t_s))


# --------------------------------------------------------------------------------------------------
# The wrapper
# --------------------------------------------------------------------------------------------------


class FaultInjectingRig(DelegatingRig):
    """``FaultInjectingRig(rig, faults, *, sleep=time.sleep)``: ``rig`` with ``faults`` played on it.

    Attributes for tests: ``reads`` (reads so far = the next tick), ``commands`` (per tick, the
    command in force at the rig after that tick: the last ``write``, or the safe current after
    ``safe()``), ``started``/``ended`` (entry index → first/last tick it acted on), ``log``
    ((tick, index, kind, "start" | "end")), ``controller_faults`` (the entries for the controller).
    """

    def __init__(
        self,
        rig: Rig,
        faults: Iterable[Any] = (),
        *,
        sleep: Callable[[float], None] = time.sleep,
        prefix: str = "faults",
    ):
        self._rig = rig
        specs = parse_faults(faults, prefix)
        self.faults = specs
        self.controller_faults = tuple(f for f in specs if f.kind in CONTROLLER_KINDS)
        self._rig_faults = tuple((i, f) for i, f in enumerate(specs) if f.kind not in CONTROLLER_KINDS)
        for i, f in self._rig_faults:
            need = {
                "amp_fault": "amplifier",
                "preload_lost": "set_load_force_n",
                "force_overload": "set_load_force_n",
            }.get(f.kind)
            if need and not hasattr(rig, need):
                raise ConfigError(
                    f"{prefix}[{i}].kind",
                    f"{f.kind!r} needs a rig with {need} (the simulated rig), got {type(rig).__name__}",
                )
        self.sleep = sleep
        self.period_s = 1e-3
        self.reads = 0
        self.commands: list[float] = []
        self.started: dict[int, int] = {}
        self.ended: dict[int, int] = {}
        self.log: list[tuple[int, int, str, str]] = []
        self._active: dict[int, FaultSpec] = {}
        self._frozen: dict[int, float] = {}
        self._saved_load: dict[int, float] = {}
        self._runaway_from: dict[int, float] = {}
        self._cmd = math.nan
        self._safe_a = 0.0
        self._last: Sample | None = None
        self._write_error: FaultSpec | None = None
        self._runaway: OverCurrent | None = None

    # -- the Rig ---------------------------------------------------------------------------------------
    def open(self, period_s: float) -> Capabilities:
        caps = self._rig.open(period_s)
        self.period_s = float(caps.period_s)
        self._safe_a = caps.safe_current_a
        self._cmd = caps.safe_current_a
        return caps

    def close(self) -> None:
        self._rig.close()

    def capabilities(self) -> Capabilities:
        return self._rig.capabilities()

    def enable_output(self, on: bool) -> None:
        self._rig.enable_output(on)

    def safe(self) -> None:
        self._rig.safe()
        self._cmd = self._safe_a
        if self.commands:
            self.commands[-1] = self._safe_a

    def status(self) -> dict[str, Any]:
        st = dict(self._rig.status())
        st["fault_injection"] = [{"kind": f.kind, "t_s": f.t_s} for f in self._active.values()]
        return st

    def write(self, current_a: float) -> None:
        if self._write_error is not None:
            raise RigError(f"fault injection: write failed (io_error since t={self._write_error.t_s:g} s)")
        self._cmd = current_a
        if self.commands:
            self.commands[-1] = current_a
        if self._runaway is not None:
            i, f = next((i, f) for i, f in self._active.items() if f is self._runaway)
            current_a = self._runaway_a(i, f, (self.reads - 1) * self.period_s)
        self._rig.write(current_a)

    def _runaway_a(self, i: int, f: "OverCurrent", t_s: float) -> float:
        if f.slew_a_per_s is None:
            return f.current_a
        start = self._runaway_from.setdefault(i, self._cmd if math.isfinite(self._cmd) else 0.0)
        step = f.slew_a_per_s * (t_s - f.t_s + self.period_s)
        return min(f.current_a, start + step) if f.current_a >= start else max(f.current_a, start - step)

    def _begin(self, k: int, i: int, f: FaultSpec) -> None:
        self.started[i] = k
        self.log.append((k, i, f.kind, "start"))
        rig = self._rig
        if f.kind == "amp_fault":
            rig.amplifier.inject_fault(f.reason)
        elif f.kind in ("preload_lost", "force_overload"):
            load = rig.status().get("plant", {}).get("load_force_n", 0.0)
            self._saved_load[i] = float(load)
            rig.set_load_force_n(float(load) + f.load_n)
        elif f.kind == "stuck" and self._last is not None:
            self._frozen[i] = getattr(self._last, f.field)
        elif f.kind == "stall":
            self.sleep(f.stall_s)

    def _finish(self, k: int, i: int, f: FaultSpec) -> None:
        self.ended[i] = k - 1
        self.log.append((k, i, f.kind, "end"))
        rig = self._rig
        if f.kind == "amp_fault":
            rig.amplifier.clear_faults()
        elif f.kind in ("preload_lost", "force_overload"):
            rig.set_load_force_n(self._saved_load.pop(i, 0.0))
        self._frozen.pop(i, None)

    def read(self) -> Sample:
        k = self.reads
        self.reads = k + 1
        self.commands.append(self._cmd)
        t = k * self.period_s
        active = self._active
        for i, f in self._rig_faults:
            on = f.active(t) and not (f.kind == "stall" and i in self.started)
            if on and i not in active:
                active[i] = f
                self._begin(k, i, f)
            elif not on and i in active:
                del active[i]
                self._finish(k, i, f)
        self._write_error = None
        self._runaway = None
        stale = False
        for i, f in active.items():
            kind = f.kind
            if kind == "io_error":
                if f.on == "read":
                    self._rig.read()  # the rig's time goes on; the data are lost
                    raise RigError(f"fault injection: read failed (io_error since t={f.t_s:g} s)")
                self._write_error = f
            elif kind == "timeout":
                if f.delay_s:
                    self.sleep(f.delay_s)
                stale = True
            elif kind == "over_current":
                self._runaway = f
                self._rig.write(self._runaway_a(i, f, t))  # whatever is commanded
        s = self._rig.read()
        if stale and self._last is not None:
            s = self._last.copy()
            s.flags |= Flag.STALE
            return s
        for i, f in active.items():
            kind = f.kind
            if kind == "nonfinite":
                setattr(s, f.field, float(f.value))
            elif kind == "out_of_range":
                setattr(s, f.field, f.value)
            elif kind == "stuck":
                if i not in self._frozen:
                    self._frozen[i] = getattr(s, f.field)
                setattr(s, f.field, self._frozen[i])
            elif kind == "lockin_overload":
                s.flags |= Flag.LOCKIN_OVERLOAD
            elif kind == "lockin_unlock":
                s.flags |= Flag.LOCKIN_UNLOCKED
            elif kind == "over_temperature":
                frac = 1.0 if f.ramp_s == 0 else min(1.0, (t - f.t_s + self.period_s) / f.ramp_s)
                s.temperature_c += f.rise_c * frac
        self._last = s
        return s


class FaultInjectingController:
    """``FaultInjectingController(controller, faults)``: plays the controller kinds of a ``faults:``
    list (``controller_diverge``) on any controller that exposes its live weight arrays through
    ``weights_view()`` (the composite controller does): after each ``step`` in an active entry the
    arrays are multiplied in place by ``growth``. Everything else is delegated (``reset_state``
    restores the controller's own calibrated weights)."""

    def __init__(self, controller: Any, faults: Iterable[Any] = (), prefix: str = "faults"):
        self._ctrl = controller
        specs = parse_faults(faults, prefix)
        self.faults = tuple(f for f in specs if f.kind in CONTROLLER_KINDS)
        if self.faults and not callable(getattr(controller, "weights_view", None)):
            raise ConfigError(
                f"{prefix}",
                f"controller_diverge needs a controller with weights_view(), got {type(controller).__name__}",
            )

    def __getattr__(self, name: str) -> Any:
        ctrl = self.__dict__.get("_ctrl")
        if ctrl is None or name.startswith("__"):
            raise AttributeError(name)
        return getattr(ctrl, name)

    @property
    def wrapped(self) -> Any:
        return self._ctrl

    def step(self, sample: Sample, t_s: float) -> float:
        u = self._ctrl.step(sample, t_s)
        for f in self.faults:
            if f.active(t_s):
                w = self._ctrl.weights_view()
                for arr in w if isinstance(w, tuple) else (w,):
                    arr *= f.growth
        return u


def inject_controller_faults(controller: Any, faults: Iterable[Any] = (), prefix: str = "faults") -> Any:
    """``controller`` wrapped in a FaultInjectingController if ``faults`` has controller kinds, else
    ``controller`` itself (what a scenario runner calls beside ``FaultInjectingRig``)."""
    specs = parse_faults(faults, prefix)
    if not any(f.kind in CONTROLLER_KINDS for f in specs):
        return controller
    return FaultInjectingController(controller, specs, prefix)
