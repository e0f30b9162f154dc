"""A small parameter file for daemon tests that need the composite controller but not its accuracy
(restart, saved models): a linear-ish stand-in actuator (40 µm/A, R falling 1.95 mV/µm), fitted
with the project's own fitting code on ten seconds of synthetic data (a few seconds of fitting). Not
a calibration of the simulated rig: the real one is ``ssgmt simulate``'s (minutes)."""

from __future__ import annotations

import functools

import numpy as np

from ssgmt_rt.control.grnn import fit_grnn
from ssgmt_rt.control.hysteresis import fit_pi
from ssgmt_rt.control.params import ControlModels, LevelModels


@functools.lru_cache(maxsize=None)
def tiny_models(period_s: float = 1e-3, taps: int = 20) -> ControlModels:
    """The stand-in's models, fitted once per process for each (period, taps) and shared: they are
    frozen, a controller copies what it adapts, and a caller that edits their arrays copies them
    first (seven test modules need them; each fit takes seconds on a loaded machine)."""
    t = np.arange(0.0, 10.0, period_s)
    i = 1.2 - 1.0 * np.cos(2 * np.pi * 0.2 * t)  # 0.2 .. 2.2 A
    d = 40.0 * i + 2.0 * np.sin(2 * np.pi * 0.2 * t)  # a little lag: a thin loop
    fwd = fit_pi(i, d, input_unit="a", output_unit="um").model
    inv = fit_pi(d, i, input_unit="um", output_unit="a").model
    r = 0.35 - 1.95e-3 * d
    net, _ = fit_grnn(r, d, input_names=("r",), max_centres=200)
    g = np.zeros(taps)
    g[0] = 1.0
    level = LevelModels(temperature_c=22.0, forward=fwd, inverse=inv, sensor=net, ambient_c=22.0)
    return ControlModels(
        levels=(level,),
        g_fir=g,
        period_s=period_s,
        open_loop=(0.0, 40.0),
        current_range_a=(float(i.min()), float(i.max())),
        displacement_range_um=(float(d.min()), float(d.max())),
        provenance={"rig": "tiny stand-in (ssgmt_rt/testing/standin_models.py)"},
    )
