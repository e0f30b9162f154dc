"""Test-only fault injection into a running daemon (``daemon.allow_debug: true``; the ``debug_fault``
command). Not used otherwise: without ``allow_debug`` the daemon's loop talks to its rig directly.

:class:`DebugFaultRig` stands between the loop and the rig. ``inject(entry)`` (called in the loop's
thread, between ticks) wraps the rig in a fresh :class:`drivers.injection.FaultInjectingRig` whose
one entry starts ``delay_s`` after the next read, so a test can provoke any fault class of
issue 6 in a real daemon process at the moment it chooses (a scenario's ``faults:`` list has fixed
loop times, which a test cannot line up with a process it started). Once the entry has ended the
wrapper is dropped again. Controller kinds (``controller_diverge``) wrap the supervisor's
controller in a :class:`drivers.injection.FaultInjectingController` instead.
"""

from __future__ import annotations

import math
from typing import Any, Mapping

from drivers.interface import Capabilities, DelegatingRig, Rig, Sample


class _Opened(Rig):
    """The daemon's (already open) rig for a FaultInjectingRig: ``open`` returns its capabilities
    without opening it again; everything else, sim-only controls included, is delegated."""

    def __init__(self, rig: Rig, caps: Capabilities):
        self._rig = rig
        self._caps = caps

    def __getattr__(self, name: str) -> Any:
        rig = self.__dict__.get("_rig")
        if rig is None or name.startswith("__"):
            raise AttributeError(name)
        return getattr(rig, name)

    def open(self, period_s: float) -> Capabilities:
        return self._caps

    def close(self) -> None:  # the daemon closes the real rig itself
        pass

    def capabilities(self) -> Capabilities:
        return self._rig.capabilities()

    def read(self) -> Sample:
        return self._rig.read()

    def write(self, current_a: float) -> None:
        self._rig.write(current_a)

    def enable_output(self, on: bool) -> None:
        self._rig.enable_output(on)

    def safe(self) -> None:
        self._rig.safe()

    def status(self) -> dict[str, Any]:
        return self._rig.status()


class DebugFaultRig(DelegatingRig):
    """``DebugFaultRig(rig)``: ``rig``, with faults injected on demand (see the module docstring)."""

    def __init__(self, rig: Rig):
        self._rig = rig
        self._caps: Capabilities | None = None
        self.active: Any = None  # the FaultInjectingRig of the entry being played
        self.injected = 0
        self.log: list[dict] = []  # one record per injected entry (for status)

    # -- the Rig --------------------------------------------------------------------------------
    def open(self, period_s: float) -> Capabilities:
        self._caps = self._rig.open(period_s)
        return self._caps

    def close(self) -> None:
        self.active = None
        self._rig.close()

    def capabilities(self) -> Capabilities:
        return self._rig.capabilities()

    def read(self) -> Sample:
        fir = self.active
        if fir is None:
            return self._rig.read()
        try:
            return fir.read()
        finally:
            if 0 in fir.ended:  # the entry is over: back to the plain rig
                self.active = None
                self.log[-1]["ended_read"] = fir.reads - 1

    def write(self, current_a: float) -> None:
        (self.active or self._rig).write(current_a)

    def enable_output(self, on: bool) -> None:
        self._rig.enable_output(on)

    def safe(self) -> None:
        (self.active or self._rig).safe()

    def status(self) -> dict[str, Any]:
        st = dict((self.active or self._rig).status())
        st["debug_faults"] = list(self.log[-10:])
        return st

    # -- injection (the loop's thread, between ticks) ---------------------------------------------
    def inject(self, entry: Mapping[str, Any], *, tick: int, supervisor: Any, delay_s: float = 0.0) -> dict:
        """Play ``entry`` (``{kind, duration_s?, ...}`` as in a scenario's ``faults:``; its ``t_s`` is
        ``delay_s`` after the next read) from tick ``tick`` on. Raises ConfigError for a bad entry."""
        from drivers.injection import (
            CONTROLLER_KINDS,
            FaultInjectingController,
            FaultInjectingRig,
            inject_controller_faults,
            parse_fault,
        )

        if self._caps is None:
            raise RuntimeError("the rig is not open")
        period = self._caps.period_s
        spec = parse_fault({**dict(entry), "t_s": float(delay_s)}, "fault")
        record = {"kind": spec.kind, "tick": int(tick), "duration_s": spec.duration_s}
        if spec.kind in CONTROLLER_KINDS:
            # the controller's faults run on loop time: shift the entry to start at this tick
            shifted = parse_fault({**dict(entry), "t_s": tick * period + float(delay_s)}, "fault")
            ctrl = supervisor.controller
            # an earlier injection whose entries have all ended is dropped, not wrapped again (the
            # daemon's load/save of models looks through one wrapper only)
            now_s = tick * period
            while isinstance(ctrl, FaultInjectingController) and all(
                f.duration_s is not None and f.t_s + f.duration_s <= now_s for f in ctrl.faults
            ):
                ctrl = ctrl.wrapped
            supervisor.controller = inject_controller_faults(ctrl, [shifted])
        else:
            if self.active is not None:
                raise ValueError(f"a {self.active.faults[0].kind!r} fault is still being played")
            fir = FaultInjectingRig(_Opened(self._rig, self._caps), [spec])
            fir.open(period)
            self.active = fir
        self.injected += 1
        self.log.append(record)
        start = tick + int(math.ceil(float(delay_s) / period - 1e-9))
        return {
            "kind": spec.kind,
            "starts_at_tick": start,
            "params": spec.params(),
            "duration_s": spec.duration_s,
        }
