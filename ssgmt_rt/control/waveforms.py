"""Excitation waveforms: the calibration's current programmes and band-limited noise.

One value per tick at ``period_s``. The calibration plays them through the loop; the supervisor's
random-current experiment uses the same noise generator.
"""

from __future__ import annotations

from typing import Protocol, Sequence

import numpy as np


class QuasiStaticShape(Protocol):
    """The fields of ``calibrate.config.QuasiStaticCfg`` the quasi-static programme reads."""

    @property
    def current_min_a(self) -> float: ...
    @property
    def current_max_a(self) -> float: ...
    @property
    def frequency_hz(self) -> float: ...
    @property
    def major_loops(self) -> int: ...
    @property
    def minor_centres(self) -> Sequence[float]: ...
    @property
    def minor_amplitudes(self) -> Sequence[float]: ...
    @property
    def minor_frequency_hz(self) -> float: ...
    @property
    def minor_loops(self) -> int: ...


class StaticShape(Protocol):
    """The fields of ``calibrate.config.StaticCfg`` the static programme reads."""

    @property
    def current_min_a(self) -> float: ...
    @property
    def current_max_a(self) -> float: ...
    @property
    def frequency_hz(self) -> float: ...
    @property
    def periods(self) -> int: ...


def ramp_to(start_a: float, end_a: float, period_s: float, duration_s: float = 0.5) -> np.ndarray:
    """A linear ramp from ``start_a`` to ``end_a`` over ``duration_s`` (at least two ticks)."""
    n = max(2, int(round(duration_s / period_s)))
    return np.linspace(start_a, end_a, n)


def quasi_static_waveform(
    q: QuasiStaticShape, period_s: float, current_max_a: float | None = None
) -> np.ndarray:
    """Major loops over the working range (from ``current_min_a`` to ``current_max_a``, or the given
    cap), then minor loops of each amplitude around each centre, then back down to the bottom."""
    lo, hi = q.current_min_a, (q.current_max_a if current_max_a is None else current_max_a)
    mid, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
    t = np.arange(int(round(q.major_loops / q.frequency_hz / period_s))) * period_s
    parts = [mid - half * np.cos(2 * np.pi * q.frequency_hz * t)]  # starts at lo
    cur = lo
    for c in q.minor_centres:
        centre = lo + c * (hi - lo)
        for a in q.minor_amplitudes:
            amp = min(a * (hi - lo), centre - lo, hi - centre)
            start = centre - amp
            parts.append(np.linspace(cur, start, max(2, int(0.5 / period_s))))
            tm = np.arange(int(round(q.minor_loops / q.minor_frequency_hz / period_s))) * period_s
            parts.append(centre - amp * np.cos(2 * np.pi * q.minor_frequency_hz * tm))
            cur = parts[-1][-1]
    parts.append(np.linspace(cur, lo, max(2, int(1.0 / period_s))))
    return np.concatenate(parts)


def static_waveform(s: StaticShape, period_s: float) -> np.ndarray:
    """The paper's static hysteresis programme: a sine between the two currents, from the bottom."""
    mid, half = 0.5 * (s.current_min_a + s.current_max_a), 0.5 * (s.current_max_a - s.current_min_a)
    t = np.arange(int(round(s.periods / s.frequency_hz / period_s))) * period_s
    return mid - half * np.cos(2 * np.pi * s.frequency_hz * t)


def band_limited_noise(
    n: int, period_s: float, f_lo: float, f_hi: float, rms: float, rng: np.random.Generator
) -> np.ndarray:
    """Gaussian noise with a flat spectrum between f_lo and f_hi (FFT shaping), scaled to ``rms``."""
    spec = np.fft.rfft(rng.standard_normal(n))
    f = np.fft.rfftfreq(n, period_s)
    spec[(f < f_lo) | (f > f_hi)] = 0.0
    x = np.fft.irfft(spec, n)
    s = x.std()
    return x * (rms / s) if s > 0 else x
