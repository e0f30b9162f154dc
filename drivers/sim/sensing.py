"""The sensing coil: its small-signal response to the excitation, and the waveform the lock-in sees.

A phasor model at the oscillator frequency driven by the rod's present magnetic state
(:meth:`drivers.sim.plant.Plant.small_signal`), and :func:`synthesize` for the block's waveform.
Pure functions, no state. The equations: docs/SIM-RIG.md, "The sensing coil".
"""

from __future__ import annotations

import cmath
import math
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from ssgmt_rt.config import bounds

from .plant import MU0, RodSmallSignal

SQRT2 = math.sqrt(2.0)


@dataclass(frozen=True)
class SensingParams:
    """The sensing coil and its preamplifier (config ``rig.sensing``)."""

    turns_gain: float = field(
        default=781.0, metadata=bounds(gt=0, doc="N_cs x G: sensing-coil turns times preamplifier gain")
    )
    air_area_ratio: float = field(
        default=1.55,
        metadata=bounds(ge=0, doc="A_air / A_m: the coil's air gap flux area relative to the rod"),
    )
    conductivity_s_per_m: float = field(
        default=1.0 / 0.6e-6,
        metadata=bounds(ge=0, doc="rod conductivity for the eddy-current factor (0 disables it)"),
    )
    drive_coupling: float = field(
        default=1.0,
        metadata=bounds(
            ge=0,
            le=1,
            doc="fraction of the drive-induced (slow) voltage reaching the lock-in: 1 = an "
            "uncompensated coil; a compensation winding would lower it",
        ),
    )
    noise_v_per_rthz: float = field(
        default=0.0,
        metadata=bounds(ge=0, doc="coil + preamplifier white noise (the lock-in adds its own input noise)"),
    )


def eddy_factor(omega: float, mu: float, sigma: float, radius_m: float) -> complex:
    """2 J1(kappa r) / (kappa r J0(kappa r)) with kappa = sqrt(-j omega mu sigma): the mean field in a
    conducting cylinder relative to the surface field. Power series in q = (kappa r / 2)^2 (entire,
    converges fast for the |q| < ~5 met here; checked against scipy.special.jv in the tests)."""
    q = -1j * omega * mu * sigma * radius_m * radius_m / 4.0
    if q == 0:
        return 1.0 + 0j
    if abs(q) > 30.0:
        raise ValueError(f"eddy_factor: |kappa r / 2|^2 = {abs(q):.1f} too large for the series")
    # J1(z)/(z/2) = sum (-q)^n / (n! (n+1)!),  J0(z) = sum (-q)^n / (n!)^2
    num = 0j
    den = 0j
    term = 1.0 + 0j  # (-q)^n / (n!)^2
    for n in range(60):
        den += term
        num += term / (n + 1)
        term *= -q / ((n + 1) * (n + 1))
        if abs(term) < 1e-17 * abs(den):
            break
    return num / den


class EddyFactorCache:
    """:func:`eddy_factor` from a second-order expansion in mu around a cached point, refreshed
    when mu moves by more than 2 % (third-order error < 3e-7 relative, 0.1 µV on R; tests). One per rig:
    the values depend on the order of calls, so a shared cache would break bit-for-bit runs."""

    REL = 0.02

    def __init__(self):
        self._cache: dict[tuple[float, float, float], tuple[float, complex, complex, complex]] = {}
        self._last: tuple = (None, None, None, None)

    def __call__(self, omega: float, mu: float, sigma: float, radius_m: float) -> complex:
        last = self._last  # the entry used last (one frequency at a time)
        if omega == last[0] and sigma == last[1] and radius_m == last[2]:
            mu_c, eta0, d1, d2 = last[3]
            dm = mu - mu_c
            if -self.REL * mu_c <= dm <= self.REL * mu_c:
                return eta0 + dm * (d1 + 0.5 * dm * d2)
        key = (omega, sigma, radius_m)
        got = self._cache.get(key)
        if got is not None:
            mu_c, eta0, d1, d2 = got
            dm = mu - mu_c
            if -self.REL * mu_c <= dm <= self.REL * mu_c:
                self._last = (*key, got)
                return eta0 + dm * (d1 + 0.5 * dm * d2)
        h = 0.01 * mu
        e_m, eta0, e_p = (eddy_factor(omega, m, sigma, radius_m) for m in (mu - h, mu, mu + h))
        d1 = (e_p - e_m) / (2.0 * h)
        d2 = (e_p - 2.0 * eta0 + e_m) / (h * h)
        if len(self._cache) > 64:
            self._cache.clear()
        self._cache[key] = (mu, eta0, d1, d2)
        self._last = (*key, self._cache[key])
        return eta0


class Phasor(NamedTuple):
    """The sensing coil's response at one state: voltage (peak phasor, V) and tool vibration (peak
    phasor, m), both relative to the excitation current ``i_s cos(phase)``. A NamedTuple: built once
    per tick on the hot path."""

    v: complex
    x: complex

    @property
    def r_v(self) -> float:
        """What the lock-in reads: RMS amplitude."""
        return abs(self.v) / SQRT2

    @property
    def theta_rad(self) -> float:
        return cmath.phase(self.v)


def coil_phasor(
    rod: RodSmallSignal, frequency_hz: float, h_s_am: float, params: SensingParams, eddy=eddy_factor
) -> Phasor:
    """The phasor model at the rod's state ``rod`` for an excitation field ``h_s_am`` (peak) at
    ``frequency_hz``. ``eddy``: the eddy-current factor function (an :class:`EddyFactorCache` on
    the hot path)."""
    w = 2.0 * math.pi * frequency_hz
    h_eq, d, mu_t, e_h, k_m, k_t, m_eff, c_m, area, length, radius = rod
    mech = complex(k_t - m_eff * w * w, w * c_m)
    d2e = d * d * e_h
    mu_eff = (mu_t - d2e) + d2e * k_m / mech
    sigma = params.conductivity_s_per_m
    eta = eddy(w, mu_t, sigma, radius) if sigma > 0 else 1.0 + 0j
    flux_per_h = eta * area * mu_eff + params.air_area_ratio * area * MU0
    v = 1j * w * params.turns_gain * h_s_am * flux_per_h
    x = eta * d * length * h_s_am * k_m / mech
    return Phasor(v, x)


def flux_per_turn(h_am, m_am, area_m2: float, air_area_ratio: float):
    """Phi = mu0 (A_m (H + M) + A_air H): the slow flux through one sensing-coil turn (arrays ok)."""
    return MU0 * area_m2 * ((1.0 + air_area_ratio) * h_am + m_am)


def synthesize(
    phase_rad: np.ndarray,
    v_start: complex,
    v_end: complex,
    v_slow: np.ndarray | float = 0.0,
    noise_v: np.ndarray | None = None,
    out: np.ndarray | None = None,
) -> np.ndarray:
    """The sensing-coil voltage at the oscillator phases of one block: the carrier
    ``Re(V_k exp(j phase_k))`` with V_k linear from ``v_start`` (just before the block) to ``v_end``
    (its last sample), plus the slow induced voltage ``v_slow`` (per sample or a constant) and
    ``noise_v``. Written into ``out`` if given (then returned), else a new array."""
    n = len(phase_rad)
    if out is None:
        out = np.empty(n)
    tmp = _scratch(n)
    np.cos(phase_rad, out=out)
    if v_start == v_end:
        # constant phasor: Re(V e^{j phi}) = |V| cos(phi + arg V)
        np.add(phase_rad, cmath.phase(v_end), out=out)
        np.cos(out, out=out)
        out *= abs(v_end)
    else:
        frac = _fraction(n)
        re0, im0 = v_start.real, v_start.imag
        dre, dim = v_end.real - re0, v_end.imag - im0
        np.multiply(frac, dre, out=tmp)
        tmp += re0
        out *= tmp  # (re0 + dre f) cos(phi)
        np.multiply(frac, dim, out=tmp)
        tmp += im0
        ph_sin = _scratch(n, 1)
        np.sin(phase_rad, out=ph_sin)
        tmp *= ph_sin
        out -= tmp  # - (im0 + dim f) sin(phi)
    if not (isinstance(v_slow, float) and v_slow == 0.0):
        out += v_slow
    if noise_v is not None:
        out += noise_v
    return out


class CarrierSynth:
    """:func:`synthesize` for blocks whose phases advance uniformly, ``phase_k = phase_0 + k dphi``
    (the lock-in oscillator's): the carrier of a linearly interpolated phasor is then one small
    matrix product with a basis precomputed per (n, dphi), ``Re(e^{j phase_0} (V0 + dV f_k)
    e^{j k dphi})``. Equal to :func:`synthesize` to rounding (tests)."""

    def __init__(self):
        self._key = None

    def __call__(
        self,
        phase0: float,
        dphi: float,
        n: int,
        v_start: complex,
        v_end: complex,
        v_slow=0.0,
        noise_v=None,
        repeat: int = 1,
    ) -> np.ndarray:
        """``v_slow``: a constant, or one value per sample, or (``repeat`` > 1) one value per group
        of ``repeat`` consecutive samples."""
        if (n, dphi) != self._key:
            k = np.arange(n, dtype=float)
            f = np.arange(1, n + 1, dtype=float) / n
            c, s = np.cos(k * dphi), np.sin(k * dphi)
            self._basis = np.stack([c, -s, f * c, -f * s], axis=1)
            self._coef = np.empty(4)
            self._out = np.empty(n)
            self._key = (n, dphi)
        rot = cmath.exp(1j * phase0)
        a = v_start * rot
        b = (v_end - v_start) * rot
        coef = self._coef
        coef[0], coef[1], coef[2], coef[3] = a.real, a.imag, b.real, b.imag
        out = np.dot(self._basis, coef, out=self._out)
        if repeat > 1 and not isinstance(v_slow, float):
            out.reshape(-1, repeat)[:] += np.asarray(v_slow).reshape(-1, 1)
        elif not (isinstance(v_slow, float) and v_slow == 0.0):
            out += v_slow
        if noise_v is not None:
            out += noise_v
        return out


_SCRATCH: dict[tuple[int, int], np.ndarray] = {}
_FRACTIONS: dict[int, np.ndarray] = {}


def _scratch(n: int, slot: int = 0) -> np.ndarray:
    buf = _SCRATCH.get((n, slot))
    if buf is None:
        buf = _SCRATCH[(n, slot)] = np.empty(n)
    return buf


def _fraction(n: int) -> np.ndarray:
    f = _FRACTIONS.get(n)
    if f is None:
        f = _FRACTIONS[n] = np.arange(1, n + 1, dtype=float) / n
    return f
