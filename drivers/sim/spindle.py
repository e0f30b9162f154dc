"""The simulated lathe spindle and its incremental encoder (config section ``rig.spindle``).

Speed: a piecewise-linear base speed (constant, or a ramp from ``speed_rpm`` to ``ramp_to_rpm``;
:meth:`SpindleModel.set_speed_rpm` appends further ramps at run time, e.g. a stop) times
``1 + wobble_fraction * sin(2π wobble_hz t + φ)`` with the phase φ drawn from the rig's seed. The
angle is the exact integral of that speed (closed form per segment), so the true angle at any time
is known for scoring.

Encoder: an incremental counter of ``counts_per_rev`` counts per revolution (quadrature edges),
floor-quantised, with an index mark at angle 0. The rig reports the angle from the last index
latch, the signed count of index pulses, the speed from the count difference over one period, and
the time the counter was latched (``latency_s`` before the sample reaches the loop). Faults for
tests: a jump of the counter (lost or spurious counts) and a lost index signal.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass, field

import numpy as np

from ssgmt_rt.config import ConfigError, bounds

TWO_PI = 2.0 * math.pi
#: |speed| the model accepts (rpm): half a revolution per 1 ms tick is 30 000 rpm.
MAX_RPM = 12000.0


@dataclass(frozen=True)
class SpindleParams:
    """``rig.spindle``: the simulated spindle and encoder (see the module docstring)."""

    enabled: bool = field(
        default=False,
        metadata=bounds(
            doc="the rig has a spindle (Capabilities.has_spindle); off: the spindle_* fields are NaN"
        ),
    )
    speed_rpm: float = field(
        default=0.0, metadata=bounds(ge=-MAX_RPM, le=MAX_RPM, doc="speed at t = 0 (negative: reverse)")
    )
    ramp_to_rpm: float | None = field(
        default=None,
        metadata=bounds(ge=-MAX_RPM, le=MAX_RPM, doc="ramp the speed to this (null: constant speed)"),
    )
    ramp_start_s: float = field(default=0.0, metadata=bounds(ge=0, doc="start of the ramp"))
    ramp_duration_s: float = field(default=1.0, metadata=bounds(ge=0, doc="length of the ramp (0: a step)"))
    wobble_fraction: float = field(
        default=0.0,
        metadata=bounds(ge=0, le=0.1, doc="speed wobble amplitude, a fraction of the speed (0.02 = ±2 %)"),
    )
    wobble_hz: float = field(default=0.5, metadata=bounds(gt=0, le=50, doc="speed wobble frequency"))
    counts_per_rev: int = field(
        default=16384,
        metadata=bounds(ge=4, le=1 << 24, doc="encoder counts per revolution (after quadrature decoding)"),
    )
    latency_s: float = field(
        default=1e-3,
        metadata=bounds(ge=0, le=0.1, doc="from the counter latch to the sample reaching the loop"),
    )
    initial_angle_rad: float = field(
        default=0.0,
        metadata=bounds(
            ge=0, lt=TWO_PI, doc="spindle angle at t = 0 (the counter is referenced to the index at start)"
        ),
    )

    def validate(self) -> None:
        if (
            self.ramp_to_rpm is not None
            and self.ramp_duration_s == 0.0
            and self.ramp_start_s == 0.0
            and self.ramp_to_rpm != self.speed_rpm
        ):
            raise ConfigError(
                "ramp_duration_s",
                "must be > 0 for a ramp starting at 0 s (or set speed_rpm to the speed wanted)",
            )


@dataclass(frozen=True)
class EncoderReading:
    """One latched encoder reading, as the rig puts it in the Sample."""

    angle_rad: float
    revs: int
    speed_hz: float
    latch_t_s: float
    counts: int


class SpindleModel:
    """``SpindleModel(params, rng)``: the spindle's true angle and its encoder's readings.

    ``read(t_s, period_s)`` must be called with increasing times (once per rig period)."""

    def __init__(self, params: SpindleParams, rng: np.random.Generator | None = None):
        self.params = params
        self.cpr = int(params.counts_per_rev)
        self._w = float(params.wobble_fraction)
        self._omega = TWO_PI * params.wobble_hz
        self._phi = float(rng.uniform(0.0, TWO_PI)) if (rng is not None and self._w > 0) else 0.0
        r0 = params.initial_angle_rad / TWO_PI
        # segments: start time, base speed (Hz) at start, slope (Hz/s), revolutions at start
        self._t: list[float] = [0.0]
        self._seg: list[tuple[float, float, float, float]] = [(0.0, params.speed_rpm / 60.0, 0.0, r0)]
        if params.ramp_to_rpm is not None:
            self._ramp(params.ramp_start_s, params.ramp_to_rpm / 60.0, params.ramp_duration_s)
        self._jump = 0  # counts added by an injected counter fault
        self._index_lost = False
        self._index_n = math.floor(r0)  # index pulses counted (signed)
        self._index_ref = self._index_n * self.cpr
        self._prev_counts: int | None = None
        self.last: EncoderReading | None = None

    @property
    def index_latch_counts(self) -> int:
        """The counter's value latched at the last index pulse (what a cRIO counter reports)."""
        return self._index_ref

    # -- the true spindle ---------------------------------------------------------------------------
    def _find(self, t_s: float) -> int:
        return max(0, bisect.bisect_right(self._t, t_s) - 1)

    def base_speed_hz(self, t_s: float) -> float:
        t0, b0, k, _ = self._seg[self._find(t_s)]
        return b0 + k * (t_s - t0)

    def speed_hz(self, t_s: float) -> float:
        """The true speed (revolutions per second, signed) at ``t_s``."""
        b = self.base_speed_hz(t_s)
        return b * (1.0 + self._w * math.sin(self._omega * t_s + self._phi)) if self._w else b

    def revolutions(self, t_s: float) -> float:
        """The true angle at ``t_s`` in revolutions, unwrapped (exact integral of the speed)."""
        i = self._find(t_s)
        t0, b0, k, r0 = self._seg[i]
        return r0 + self._integral(t0, b0, k, t_s)

    def angle_rad(self, t_s: float) -> float:
        """The true angle at ``t_s`` in [0, 2π)."""
        return (self.revolutions(t_s) % 1.0) * TWO_PI

    def _integral(self, t0: float, b0: float, k: float, t: float) -> float:
        u = t - t0
        out = b0 * u + 0.5 * k * u * u
        if self._w:
            w, om, ph = self._w, self._omega, self._phi

            def anti(tau: float) -> float:
                g = b0 + k * (tau - t0)
                return -g * math.cos(om * tau + ph) / om + k * math.sin(om * tau + ph) / (om * om)

            out += w * (anti(t) - anti(t0))
        return out

    def _ramp(self, t_start: float, to_hz: float, duration_s: float) -> None:
        """From ``t_start`` on: the base speed ramps linearly to ``to_hz`` in ``duration_s``, then holds."""
        i = self._find(t_start)
        del self._seg[i + 1 :], self._t[i + 1 :]
        t0, b0, k, r0 = self._seg[i]
        b_start = b0 + k * (t_start - t0)
        r_start = r0 + self._integral(t0, b0, k, t_start)
        if duration_s > 0.0:
            slope = (to_hz - b_start) / duration_s
            self._seg.append((t_start, b_start, slope, r_start))
            self._t.append(t_start)
            t_end = t_start + duration_s
            r_end = r_start + self._integral(t_start, b_start, slope, t_end)
            self._seg.append((t_end, to_hz, 0.0, r_end))
            self._t.append(t_end)
        else:
            self._seg.append((t_start, to_hz, 0.0, r_start))
            self._t.append(t_start)

    def set_speed_rpm(self, t_s: float, rpm: float, ramp_s: float = 0.0) -> None:
        """From ``t_s`` on, ramp the base speed to ``rpm`` over ``ramp_s`` (0: at once)."""
        if not (isinstance(rpm, (int, float)) and math.isfinite(rpm) and abs(rpm) <= MAX_RPM):
            raise ValueError(f"sim spindle: rpm must be within ±{MAX_RPM:g}, got {rpm!r}")
        if not (isinstance(ramp_s, (int, float)) and math.isfinite(ramp_s) and 0.0 <= ramp_s <= 3600.0):
            raise ValueError(f"sim spindle: ramp_s must be in [0, 3600] s, got {ramp_s!r}")
        self._ramp(float(t_s), float(rpm) / 60.0, float(ramp_s))

    # -- encoder faults (tests) ---------------------------------------------------------------------
    def inject_count_jump(self, counts: int) -> None:
        """The counter gains (or loses, negative) ``counts`` at once: noise or lost edges."""
        self._jump += int(counts)

    def set_index_lost(self, lost: bool) -> None:
        """The index signal stops (True) or comes back (False)."""
        self._index_lost = bool(lost)

    # -- the encoder --------------------------------------------------------------------------------
    def read(self, t_s: float, period_s: float) -> EncoderReading:
        """The reading a sample at rig time ``t_s`` carries: latched ``latency_s`` earlier."""
        cpr = self.cpr
        t_latch = t_s - self.params.latency_s
        revs = self.revolutions(t_latch)
        counts = math.floor(revs * cpr) + self._jump
        n = math.floor(revs)
        if n != self._index_n and not self._index_lost:
            self._index_n = n  # an index pulse since the last latch
            self._index_ref = n * cpr + self._jump
        prev = self._prev_counts
        if prev is None:
            prev = math.floor(self.revolutions(t_latch - period_s) * cpr) + self._jump
        self._prev_counts = counts
        angle = ((counts - self._index_ref) % cpr) * (TWO_PI / cpr)
        self.last = EncoderReading(angle, self._index_n, (counts - prev) / (cpr * period_s), t_latch, counts)
        return self.last
