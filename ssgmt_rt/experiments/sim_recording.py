"""What ``ssgmt simulate`` records of a scenario: the truth it is scored against (the plant's true
displacement, else the reference laser), the loop's observer filling per-tick buffers, and the
:class:`Recording` with the truth in the controller's coordinate (the zero line between the tares).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from ssgmt_rt.control.rest import zero_line
from ssgmt_rt.experiments.scenario import Scenario


@dataclass
class Recording:
    """Per-tick record of a scenario (loop time, desired/true/sensed µm, current A)."""

    t_s: np.ndarray
    desired_um: np.ndarray
    true_um: np.ndarray
    sensed_um: np.ndarray
    current_a: np.ndarray
    track_start_s: float
    score_from_s: float
    load_n: np.ndarray | None = None  # applied load (the simulated rig's), N
    force_est_n: np.ndarray | None = None  # the controller's self-sensed load, N
    rod_c: np.ndarray | None = None  # the rod's temperature, °C
    true_abs_um: np.ndarray | None = None  # true tool tip, absolute coordinate (µm)
    extra: dict | None = None  # the recorder's probes (spindle angles), name → per-tick array
    trajectory: Any = None  # the trajectory tracked (a spindle scenario's plots need it)


@dataclass
class Truth:
    """What a scenario is scored against: the plant's true displacement where the rig has one
    (``true_displacement_m``), else the reference laser; the rod's temperature (the plant's own
    where the rig has one, else the sample's) for the truth's zero line."""

    true_m: Callable[[], float] | None
    rod_c: Callable[[], float] | None

    @classmethod
    def of(cls, rig: Any) -> "Truth":
        rod_c = getattr(rig, "temperature_c", None)
        return cls(getattr(rig, "true_displacement_m", None), rod_c if callable(rod_c) else None)

    @property
    def probes(self) -> dict[str, Callable[[], float]]:
        """What the tares read at the rest state besides the sample."""
        probes: dict[str, Callable[[], float]] = {}
        truth = self.true_m
        if truth is not None:
            probes["true_um"] = lambda: truth() * 1e6
        if self.rod_c is not None:
            probes["rod_c"] = self.rod_c
        return probes

    def zero_of(self, tare: Any) -> tuple[float, float]:
        """A tare's zero of the truth (µm) and the rod's temperature there."""
        z = tare.probes["true_um"] if self.true_m is not None else tare.ref_zero_um
        return z, tare.probes.get("rod_c", tare.temperature_c)


class _Recorder:
    """The loop's observer while ``on``: loop time, desired, true, sensed, current, the rod's
    temperature, the applied load and the controller's load estimate of each tick into
    preallocated buffers of ``cap`` ticks."""

    def __init__(self, cap: int, ctrl: Any, truth: Truth):
        self.cap, self.ctrl, self.truth = cap, ctrl, truth
        self.rec = {k: np.full(cap, np.nan) for k in ("t", "d", "x", "y", "u", "temp", "load", "fest")}
        self.i = 0
        self.on = False
        self.load_of = None  # the applied load (the simulated rig's ``applied_load_n``), if any
        self.probes: dict[str, Callable[[float, Any], float]] = {}

    def add_probe(self, name: str, fn: Callable[[float, Any], float]) -> None:
        """Record ``fn(t_s, sample)`` each tick as well (under ``name`` in Recording.extra)."""
        self.probes[name] = fn
        self.rec[name] = np.full(self.cap, np.nan)

    def observer(self, k: int, t_s: float, sample: Any, u: float, late_s: float, compute_s: float) -> None:
        if self.on and self.i < self.cap:
            i, rec, ctrl = self.i, self.rec, self.ctrl
            truth, rod_c = self.truth.true_m, self.truth.rod_c
            rec["t"][i] = t_s
            rec["d"][i] = ctrl.last_desired_um
            rec["x"][i] = (truth() if truth is not None else sample.ref_displacement_m) * 1e6
            rec["temp"][i] = rod_c() if rod_c is not None else sample.temperature_c
            rec["y"][i] = ctrl.last_sensed_um
            rec["u"][i] = u
            rec["load"][i] = self.load_of() if self.load_of is not None else math.nan
            rec["fest"][i] = getattr(ctrl, "last_force_n", math.nan)
            for name, fn in self.probes.items():
                rec[name][i] = fn(t_s, sample)
            self.i = i + 1


def _recording(
    recorder: _Recorder,
    truth: Truth,
    tare0: Any,
    tare1: Any,
    rest_cfg: Any,
    track_start_s: float,
    scenario: Scenario,
    ctrl: Any,
    base_rig: Any,
) -> tuple[Recording, dict]:
    """The recording with the truth in the controller's coordinate: tared, its zero is the rest
    position at the rod's temperature, linear between the two tares; absolute, the rest position at
    the reference temperature. Returns it and that zero line (with the coordinate)."""
    n, rec = recorder.i, recorder.rec
    z0_um, t0_c = truth.zero_of(tare0)
    z1_um, t1_c = truth.zero_of(tare1) if tare1 is not None else (z0_um, t0_c)
    slope, _ = zero_line(z0_um, t0_c, z1_um, t1_c, 0.02 if truth.rod_c is not None else rest_cfg.min_span_c)
    temp = rec["temp"][:n]
    zero_um = z0_um + (slope * (temp - t0_c) if slope != 0.0 else 0.0)
    # the absolute coordinate's zero: the true rest position at the reference temperature (the
    # start's tare, moved along the two tares' line, or the plant's own thermal growth without an
    # end tare, if the start was not at the reference)
    ref_c = float(getattr(ctrl, "p", None).reference_temperature_c) if hasattr(ctrl, "p") else 22.0
    z_ref_um = z0_um + (slope * (ref_c - t0_c) if slope != 0.0 else _growth_um(base_rig, ref_c - t0_c))
    coordinate = getattr(getattr(ctrl, "p", None), "coordinate", "tared")
    r = Recording(
        t_s=rec["t"][:n],
        desired_um=rec["d"][:n],
        true_um=(rec["x"][:n] - zero_um) if coordinate == "tared" else rec["x"][:n] - z_ref_um,
        sensed_um=rec["y"][:n],
        current_a=rec["u"][:n],
        track_start_s=track_start_s,
        score_from_s=track_start_s + scenario.score_after_s,
        load_n=rec["load"][:n],
        force_est_n=rec["fest"][:n],
        rod_c=temp,
        true_abs_um=rec["x"][:n] - z_ref_um,
        extra={k: rec[k][:n] for k in recorder.probes},
        trajectory=getattr(recorder, "trajectory", None),
    )
    return r, {
        "z0_um": z0_um,
        "t0_c": t0_c,
        "z1_um": z1_um,
        "t1_c": t1_c,
        "slope": slope,
        "coordinate": coordinate,
        "reference_c": ref_c,
    }


def _growth_um(rig: Any, delta_c: float) -> float:
    """The simulated stack's thermal growth over ``delta_c`` (µm; 0 for a rig without a plant)."""
    plant = getattr(rig, "plant", None)
    if plant is None or delta_c == 0.0:
        return 0.0
    return float(plant.params.thermal.expansion_m_per_k) * delta_c * 1e6
