"""The rest-position (tare) model: each calibrated temperature's displacement zero.

The calibration measures the reference reading at a rest state at the start and at the end of each
temperature (``experiments/calibrate/runner.rest_and_zero``); this module holds the result
(:class:`Tare`) and what the runtime and the experiments compute from it: the rest position as a
function of temperature, from two tares (:func:`zero_line`) or from a parameter set
(:func:`reference_zero_um`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Mapping

import numpy as np

from ssgmt_rt.config import to_mapping

if TYPE_CHECKING:  # the annotation only: the daemon imports this module without the model code
    from ssgmt_rt.control.params import ControlModels


@dataclass(frozen=True)
class Tare:
    """The zero of one temperature's displacement coordinate (``rest_and_zero``)."""

    ref_zero_um: float  # mean raw reference reading at the rest state (NaN: no reference)
    ref_std_um: float  # its standard deviation over the averaging window
    temperature_c: float  # thermocouple, mean over the window (NaN: none)
    rest: Any  # the rest state it was taken at (a dataclass: calibrate's RestCfg)
    probes: dict = field(default_factory=dict)  # mean of each probe over the window (its own unit)

    def to_dict(self) -> dict:
        return {
            "ref_zero_um": self.ref_zero_um,
            "ref_std_um": self.ref_std_um,
            "temperature_c": self.temperature_c,
            "rest": to_mapping(self.rest),
            "probes": dict(self.probes),
        }


def reference_zero_um(models: ControlModels, temperature_c: float) -> float:
    """The raw reference reading (µm) at the rest position at ``temperature_c``, from the parameter
    set's tares: what to subtract from the reference sensor to read it in the models' coordinate.

    Piecewise linear through every level's start and end tares (temperature, zero), extrapolated
    beyond them with the nearest level's slope. 0.0 for a parameter set without tares (its
    coordinate is the reference's own). Valid as long as the reference sensor has not been moved
    since the calibration; otherwise tare again (``rest_and_zero``)."""
    pts = []
    slopes = []
    for lv in models.levels:
        tare = lv.fit.get("tare") or {}
        if "ref_zero_um" not in tare or not math.isfinite(tare.get("temperature_c", math.nan)):
            continue
        pts.append((tare["temperature_c"], tare["ref_zero_um"]))
        end = tare.get("end") or {}
        if math.isfinite(end.get("temperature_c", math.nan)) and tare.get("zero_slope_um_per_c", 0.0) != 0.0:
            pts.append((end["temperature_c"], end["ref_zero_um"]))
        slopes.append(float(tare.get("zero_slope_um_per_c", 0.0)))
    if not pts:
        return 0.0
    pts.sort()
    t = np.array([p[0] for p in pts])
    z = np.array([p[1] for p in pts])
    x = float(temperature_c)
    if not math.isfinite(x):
        return float(z[0])
    if x < t[0]:
        return float(z[0] + slopes[0] * (x - t[0]))
    if x > t[-1]:
        return float(z[-1] + slopes[-1] * (x - t[-1]))
    return float(np.interp(x, t, z))


def zero_line(z0_um: float, t0_c: float, z1_um: float, t1_c: float, min_span_c: float) -> tuple[float, float]:
    """The rest position as a function of temperature from two tares: (slope µm/°C, reference °C).

    zero(T) = z0 + slope·(T − t0). With less than ``min_span_c`` between the two temperatures (or
    either unknown) the slope is 0 (zero(T) = z0: the drift cannot be told from noise)."""
    if not (math.isfinite(t0_c) and math.isfinite(t1_c)) or abs(t1_c - t0_c) < min_span_c:
        return 0.0, t0_c
    return (z1_um - z0_um) / (t1_c - t0_c), t0_c


def tare_rest_mapping(models: ControlModels) -> Mapping[str, Any] | None:
    """The rest state a parameter set was tared at, as stored (None: a file from before the tare)."""
    for lv in models.levels:
        rest = (lv.fit.get("tare") or {}).get("rest")
        if rest is not None:
            return rest
    return None
