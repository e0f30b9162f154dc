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
        self._a = [0.0] * self.k.size  # plain floats: the per-tick scalar paths stay cheap
        self._b = [0.0] * self.k.size
        self.updates = 0

    @property
    def a_um(self) -> np.ndarray:
        return np.array(self._a)

    @property
    def b_um(self) -> np.ndarray:
        return np.array(self._b)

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

    def correction_at(self, theta_rad: float) -> float:
        """c(θ) at one angle (cos kθ, sin kθ by the angle-addition recurrence)."""
        c1, s1 = math.cos(theta_rad), math.sin(theta_rad)
        ck, sk, acc = c1, s1, 0.0
        for a, b in zip(self._a, self._b):
            acc += a * ck + b * sk
            ck, sk = ck * c1 - sk * s1, sk * c1 + ck * s1
        return acc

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
        g = 2.0 * self.p.gain * f * period_s * error_um  # one revolution removes `gain` of a harmonic
        ph = theta_rad + TWO_PI * speed_hz * self.p.lead_s  # the lead: per harmonic k, k × this
        c1, s1 = math.cos(ph), math.sin(ph)
        ck, sk = c1, s1
        n_live = min(len(self._a), int(self.p.max_harmonic_hz / f))
        a, b = self._a, self._b
        tot = slope = 0.0
        for i in range(len(a)):
            if i < n_live:
                a[i] += g * ck
                b[i] += g * sk
                ck, sk = ck * c1 - sk * s1, sk * c1 + ck * s1
            amp = math.hypot(a[i], b[i])
            tot += amp
            slope += (i + 1) * amp
        self.updates += 1
        scale = 1.0
        if tot > self.p.max_um:
            scale = self.p.max_um / tot
        if slope * scale > self.max_slope_um_per_rad:
            scale = self.max_slope_um_per_rad / slope
        if scale < 1.0:
            for i in range(len(a)):
                a[i] *= scale
                b[i] *= scale
