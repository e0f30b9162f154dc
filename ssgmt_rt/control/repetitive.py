"""Spindle-synchronous learning: an angle-indexed repetitive feedforward.

An error that repeats every revolution (the loop's residual lag at the profile's harmonics, a
periodic cutting force) is learned as a correction of the reference in the *angle* domain:
``c(θ) = Σ_k a_k cos kθ + b_k sin kθ`` over harmonics k = 1 … K of the revolution (the truncation
is the repetitive controller's Q filter: nothing above K per revolution is learned). Each tick the
self-sensed error e (the profile's value less the sensed position, never the plant) at the angle
it was made at moves the coefficients by ``gain × e`` spread over one revolution's ticks, with a
phase lead of ``lead_s`` (the loop's own lag) per harmonic — the classic adaptive feedforward
cancellation, equivalent to a repetitive controller with its memory indexed by angle. The memory is
the coefficients (a function of θ, not of time), so a change of spindle speed needs no relearning.

The correction is bounded (Σ|A_k| ≤ ``max_um``, Σ k|A_k| ≤ the slope budget the caller gives), so
a trajectory that adds it keeps the stroke and slew bounds it was checked under. Harmonics whose
frequency ``k × speed`` exceeds ``max_harmonic_hz`` are not adapted (the loop's phase there is
not known well enough). Pure: no I/O, no clocks.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ssgmt_rt.config import bounds

TWO_PI = 2.0 * math.pi


@dataclass(frozen=True)
class RepetitiveParams:
    """The ``learning:`` entry of an angle-indexed trajectory."""

    enabled: bool = field(default=True, metadata=bounds(doc="learn the repeating error (false: off)"))
    harmonics: int = field(default=12, metadata=bounds(ge=1, le=64, doc="harmonics per revolution learned"))
    gain: float = field(
        default=0.25,
        metadata=bounds(gt=0, le=1, doc="share of a harmonic's error removed per revolution"),
    )
    lead_s: float = field(
        default=0.0, metadata=bounds(ge=0, le=0.01, doc="phase lead: the loop's lag from reference to sensed")
    )
    max_harmonic_hz: float = field(
        default=250.0, metadata=bounds(gt=0, le=5000, doc="harmonics above this frequency are not adapted")
    )
    max_um: float = field(
        default=2.0, metadata=bounds(ge=0, le=20, doc="bound on the correction's amplitude (Σ|A_k|, µm)")
    )


class RepetitiveLearner:
    """``RepetitiveLearner(params, max_slope_um_per_rad)``: ``correction_um(θ)``, ``update(θ, e_um,
    speed_hz, period_s)``; the coefficients in ``a_um`` / ``b_um``."""

    def __init__(self, params: RepetitiveParams | None = None, max_slope_um_per_rad: float = math.inf):
        self.p = RepetitiveParams() if params is None else params
        self.k = np.arange(1, self.p.harmonics + 1, dtype=float)
        self.max_slope_um_per_rad = float(max_slope_um_per_rad)
        self.reset()

    def reset(self) -> None:
        self.a_um = np.zeros(self.k.size)
        self.b_um = np.zeros(self.k.size)
        self.updates = 0

    # bounds of what it can add (the caller's stroke and slew checks)
    @property
    def max_um(self) -> float:
        return self.p.max_um if self.p.enabled else 0.0

    @property
    def slope_bound_um_per_rad(self) -> float:
        if not self.p.enabled:
            return 0.0
        return min(self.max_slope_um_per_rad, float(self.k[-1]) * self.p.max_um)

    def correction_um(self, theta_rad) -> np.ndarray:
        """c(θ) at angle(s) ``theta_rad``."""
        th = np.asarray(theta_rad, dtype=float)[..., None] * self.k
        return (self.a_um * np.cos(th) + self.b_um * np.sin(th)).sum(-1)

    def slope_um_per_rad(self, theta_rad) -> np.ndarray:
        th = np.asarray(theta_rad, dtype=float)[..., None] * self.k
        return (self.k * (self.b_um * np.cos(th) - self.a_um * np.sin(th))).sum(-1)

    def amplitudes_um(self) -> np.ndarray:
        return np.hypot(self.a_um, self.b_um)

    def update(self, theta_rad: float, error_um: float, speed_hz: float, period_s: float) -> None:
        """One tick's error ``error_um`` (profile − sensed) made at spindle angle ``theta_rad``."""
        if not self.p.enabled:
            return
        f = abs(speed_hz)
        if not (math.isfinite(error_um) and math.isfinite(theta_rad) and f > 0.0):
            return
        ticks_per_rev = 1.0 / (f * period_s)
        g = 2.0 * self.p.gain / ticks_per_rev  # one revolution of updates removes `gain` of a harmonic
        ph = self.k * theta_rad + self.k * (TWO_PI * speed_hz * self.p.lead_s)
        live = self.k * f <= self.p.max_harmonic_hz
        self.a_um += np.where(live, g * error_um * np.cos(ph), 0.0)
        self.b_um += np.where(live, g * error_um * np.sin(ph), 0.0)
        self.updates += 1
        self._bound()

    def _bound(self) -> None:
        amp = np.hypot(self.a_um, self.b_um)
        scale = 1.0
        s = float(amp.sum())
        if s > self.p.max_um:
            scale = self.p.max_um / s
        sk = float((self.k * amp).sum()) * scale
        if sk > self.max_slope_um_per_rad:
            scale *= self.max_slope_um_per_rad / sk
        if scale < 1.0:
            self.a_um *= scale
            self.b_um *= scale
