"""Reference sensors of the simulated rig: laser displacement (LK-G10-like), thermocouple, force (LDC-08).

Each is a small stateful object sampled once per loop tick; randomness comes only from the
``numpy.random.Generator`` passed in, so the same seed gives the same readings (drawn a chunk at a
time: the same numbers as one draw per reading, without a generator call per tick).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ssgmt_rt.config import bounds, load_section, to_mapping


@dataclass(frozen=True)
class SensorParams:
    """Reference sensors (config section ``rig.sensors``)."""

    laser_noise_m: float = field(default=10e-9, metadata=bounds(ge=0, doc="laser noise (RMS)"))
    laser_range_m: float = field(
        default=1e-3,
        metadata=bounds(
            gt=0, doc="laser measuring range (± about the reference distance); outside it reads NaN"
        ),
    )
    force_noise_n: float = field(default=0.05, metadata=bounds(ge=0, doc="force sensor noise (RMS)"))
    thermocouple_tau_s: float = field(default=3.0, metadata=bounds(ge=0, doc="first-order lag; 0 = none"))
    thermocouple_resolution_c: float = field(
        default=0.1, metadata=bounds(ge=0, doc="reading quantisation step; 0 = none")
    )


def _validated(params: SensorParams) -> SensorParams:
    return load_section(SensorParams, to_mapping(params), "rig.sensors")


class _Normals:
    """Standard normal draws from ``rng`` handed out one at a time, generated ``CHUNK`` at a time
    (numpy's Generator gives the same sequence however the draws are split)."""

    CHUNK = (
        128  # small: a refill is one tick's cost (1024 made every 1024th 5 kHz tick miss; docs/BENCHMARKS.md)
    )

    def __init__(self, rng: np.random.Generator):
        self.rng = rng
        self._buf: list[float] = []
        self._i = 0

    def next(self) -> float:
        i = self._i
        if i >= len(self._buf):
            self._buf = self.rng.standard_normal(self.CHUNK).tolist()
            i = 0
        self._i = i + 1
        return self._buf[i]


def _finite(what: str, value: float) -> float:
    if not math.isfinite(value):
        raise ValueError(f"{what} must be finite, got {value!r}")
    return float(value)


class Laser:
    """Laser displacement sensor: true displacement + white noise (``laser_noise_m`` RMS). Outside
    ``±laser_range_m`` the sensor has no valid reading and returns NaN (its alarm state), never a
    plausible number."""

    def __init__(self, params: SensorParams, rng: np.random.Generator):
        self.params = _validated(params)
        self.rng = rng
        self._normals = _Normals(rng)

    def measure(self, x_m: float) -> float:
        if not -self.params.laser_range_m <= x_m <= self.params.laser_range_m:
            _finite("laser: true displacement x_m", x_m)
            return math.nan
        return float(x_m) + self.params.laser_noise_m * self._normals.next()


class Thermocouple:
    """Thermocouple on the actuator: first-order lag of ``thermocouple_tau_s`` (exact discretisation,
    exact for a true temperature held constant over each step), read quantised to
    ``thermocouple_resolution_c`` (rounded to the nearest step)."""

    def __init__(self, params: SensorParams, initial_c: float):
        self.params = _validated(params)
        self._junction_c = _finite("thermocouple: initial_c", initial_c)
        self._decay_key: float | None = None
        self._decay = 0.0
        self._step_q: float | None = None  # the last reading's quantisation step count ...
        self._step_c = math.nan  # ... and that reading (it changes rarely)

    @property
    def junction_c(self) -> float:
        """The lagged (unquantised) junction temperature."""
        return self._junction_c

    def step(self, true_c: float, dt_s: float) -> float:
        """Advance by ``dt_s`` with the actuator at ``true_c``; returns the quantised reading."""
        if not -math.inf < true_c < math.inf:
            _finite("thermocouple: true_c", true_c)  # raises
        true_c = float(true_c)
        if dt_s != self._decay_key:  # a new step length: check it (and cache the decay)
            if not (math.isfinite(dt_s) and dt_s >= 0):
                raise ValueError(f"thermocouple: dt_s must be finite and >= 0, got {dt_s!r}")
            tau = self.params.thermocouple_tau_s
            self._decay = math.exp(-dt_s / tau) if tau > 0 else 0.0
            self._decay_key = dt_s
        if self._decay > 0.0:
            self._junction_c = true_c + (self._junction_c - true_c) * self._decay
        else:
            self._junction_c = true_c
        res = self.params.thermocouple_resolution_c  # reading_c(), inlined
        if res == 0:
            return self._junction_c
        q = math.floor(self._junction_c / res + 0.5)
        if q != self._step_q:  # a new step: round it (the same value as before)
            self._step_q = q
            self._step_c = round(q * res, 12)
        return self._step_c

    def reading_c(self) -> float:
        """The present reading (quantised) without advancing."""
        res = self.params.thermocouple_resolution_c
        if res == 0:
            return self._junction_c
        return round(math.floor(self._junction_c / res + 0.5) * res, 12)


class ForceSensor:
    """Force sensor: true force (the rig computes preload + k_disc x + load) + white noise
    (``force_noise_n`` RMS)."""

    def __init__(self, params: SensorParams, rng: np.random.Generator):
        self.params = _validated(params)
        self.rng = rng
        self._normals = _Normals(rng)

    def measure(self, force_n: float) -> float:
        force_n = _finite("force sensor: true force_n", force_n)
        return force_n + self.params.force_noise_n * self._normals.next()
