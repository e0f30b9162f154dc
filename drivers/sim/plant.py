"""The physics plant of the simulated SSGMT: the rod, its coil, its mechanics and its temperature.

:meth:`Plant.step` runs one block of sub-steps (drive field, eddy lag, Jiles–Atherton with the
Villari stress term, magnetostriction, mechanics, thermal); :meth:`Plant.small_signal` gives the
rod's small-signal properties to the sensing model. Pure numerics, no I/O, no clock; state is an
explicit :class:`PlantState`. SI inside, °C at the interface.
The equations: docs/SIM-RIG.md, "The plant" and section 1.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, replace
from typing import NamedTuple

import numpy as np

try:  # the C accelerator (setup.py): the same arithmetic, bit for bit (tests/unit/drivers/test_sim_plant.py)
    from drivers.sim import _fast
except ImportError:  # not built (no C compiler at install): the Python code below, slower
    _fast = None

from ssgmt_rt.config import ConfigError, bounds

MU0 = 4e-7 * math.pi
KELVIN = 273.15


# ------------------------------------------------------------------------------------- parameters
@dataclass(frozen=True)
class CoilParams:
    """Drive coil and bias magnets (config ``rig.plant.coil``)."""

    field_per_a_am: float = field(
        default=30.7e3, metadata=bounds(gt=0, doc="centre field per ampere of the thick solenoid (A/m per A)")
    )
    field_efficiency: float = field(
        default=0.95,
        metadata=bounds(gt=0, le=1, doc="eta_H: fraction of the centre field that reaches the rod"),
    )
    resistance_ohm: float = field(default=22.4, metadata=bounds(gt=0))
    inductance_h: float = field(default=0.1, metadata=bounds(ge=0, doc="with the rod inside"))
    h_bias_am: float = field(
        default=24e3, metadata=bounds(ge=0, doc="bias field of the permanent magnets at t0_c")
    )
    h_bias_tempco_per_k: float = field(
        default=-0.0012,
        metadata=bounds(gt=-0.01, lt=0.01, doc="relative change of the bias field per kelvin (NdFeB)"),
    )


@dataclass(frozen=True)
class JilesAthertonParams:
    """Magnetisation and magnetostriction of the Terfenol-D rod at t0_c (config ``rig.plant.ja``)."""

    ms_am: float = field(default=7.65e5, metadata=bounds(gt=0, doc="saturation magnetisation"))
    a_am: float = field(default=17e3, metadata=bounds(gt=0, doc="anhysteretic shape parameter"))
    k_am: float = field(default=4e3, metadata=bounds(gt=0, doc="pinning (loss) parameter"))
    c: float = field(default=0.18, metadata=bounds(ge=0, le=1, doc="reversibility"))
    lambda_sat: float = field(default=1390e-6, metadata=bounds(gt=0, lt=0.01, doc="saturation strain"))
    rod_length_m: float = field(default=0.1, metadata=bounds(gt=0))
    rod_radius_m: float = field(default=5e-3, metadata=bounds(gt=0))
    eddy_tau_s: float = field(default=40e-6, metadata=bounds(ge=0, doc="eddy-current field lag"))
    max_step_am: float = field(
        default=100.0,
        metadata=bounds(gt=0, le=2000, doc="largest field increment per Jiles–Atherton integration step"),
    )


@dataclass(frozen=True)
class MagnetoelasticParams:
    """Small-signal laws of the rod at the magnetic state H_eq (config ``rig.plant.magnetoelastic``):
    piezomagnetic coefficient d = d_max (H/H_d) exp(1 - |H|/H_d), permeability at constant stress
    mu_T/mu0 = 1 + mu_t_extra / (1 + (H/mu_t_h_am)^2), Young's modulus at constant B, E^B; the ΔE
    effect gives E^H = 1 / (1/E^B + d^2/mu_T)."""

    d_max_m_per_a: float = field(default=1.46e-8, metadata=bounds(gt=0))
    h_d_am: float = field(default=16.5e3, metadata=bounds(gt=0))
    mu_t_extra: float = field(default=8.4, metadata=bounds(ge=0))
    mu_t_h_am: float = field(default=80e3, metadata=bounds(gt=0))
    e_b_pa: float = field(default=50.7e9, metadata=bounds(gt=0))


@dataclass(frozen=True)
class MechanicsParams:
    """Mass–spring–damper of rod, output part and tool (config ``rig.plant.mechanics``)."""

    m_eff_kg: float = field(default=0.49, metadata=bounds(gt=0))
    q_m: float = field(default=2.05, metadata=bounds(gt=0.5, doc="quality factor (underdamped)"))
    k_disc_n_per_m: float = field(default=1.0e6, metadata=bounds(ge=0, doc="disc-spring stiffness"))
    preload_n: float = field(default=630.0, metadata=bounds(ge=0))


@dataclass(frozen=True)
class ThermalParams:
    """Temperature laws and the lumped thermal state (config ``rig.plant.thermal``)."""

    t0_c: float = field(default=22.0, metadata=bounds(gt=-50, lt=150, doc="reference temperature"))
    curie_c: float = field(default=380.0, metadata=bounds(gt=150, doc="Curie temperature"))
    ms_exponent: float = field(default=0.36, metadata=bounds(gt=0, lt=2))
    r_th_k_per_w: float = field(default=0.3, metadata=bounds(gt=0, doc="rod/coil to ambient"))
    c_th_j_per_k: float = field(default=1000.0, metadata=bounds(gt=0, doc="heat capacity"))
    expansion_m_per_k: float = field(
        default=-0.53e-6,
        metadata=bounds(doc="thermal growth of the stack at the tool: (12 - 17.3) ppm/K x 0.1 m"),
    )


@dataclass(frozen=True)
class StressParams:
    """How a load (the stress change from the calibrated preload) enters the magnetisation
    (config ``rig.plant.stress``; see docs/SIM-RIG.md for what is assumed)."""

    villari_gain: float = field(
        default=1.0,
        metadata=bounds(
            ge=0,
            le=3,
            doc="g in H_sigma = g (sigma/mu0) d(lambda)/dM: 1 = consistent with the strain law "
            "(Maxwell relation), 1.5 = the Sablik–Jiles isotropic form, 0 = load-blind rod",
        ),
    )


@dataclass(frozen=True)
class PlantParams:
    """All the physics of one unit (config ``rig.plant``)."""

    coil: CoilParams = field(default_factory=CoilParams)
    ja: JilesAthertonParams = field(default_factory=JilesAthertonParams)
    magnetoelastic: MagnetoelasticParams = field(default_factory=MagnetoelasticParams)
    mechanics: MechanicsParams = field(default_factory=MechanicsParams)
    thermal: ThermalParams = field(default_factory=ThermalParams)
    stress: StressParams = field(default_factory=StressParams)

    def validate(self) -> None:
        if self.thermal.curie_c <= self.thermal.t0_c + 100:
            raise ConfigError("thermal.curie_c", f"must be well above t0_c, got {self.thermal.curie_c}")


#: The parameters a unit-to-unit ``variation`` scales: (section, field). Geometry and the
#: integration step are not varied.
VARIED = (
    ("coil", "field_efficiency"),
    ("coil", "resistance_ohm"),
    ("coil", "inductance_h"),
    ("coil", "h_bias_am"),
    ("ja", "ms_am"),
    ("ja", "a_am"),
    ("ja", "k_am"),
    ("ja", "c"),
    ("ja", "lambda_sat"),
    ("ja", "eddy_tau_s"),
    ("magnetoelastic", "d_max_m_per_a"),
    ("magnetoelastic", "h_d_am"),
    ("magnetoelastic", "mu_t_extra"),
    ("magnetoelastic", "e_b_pa"),
    ("mechanics", "m_eff_kg"),
    ("mechanics", "q_m"),
    ("mechanics", "k_disc_n_per_m"),
    ("mechanics", "preload_n"),
    ("thermal", "r_th_k_per_w"),
    ("thermal", "c_th_j_per_k"),
    ("thermal", "expansion_m_per_k"),
)


def vary(params: PlantParams, variation: float, rng: np.random.Generator) -> PlantParams:
    """A unit drawn from the population: each parameter in :data:`VARIED` scaled by an independent
    factor uniform in ``[1 - variation, 1 + variation]`` (``c`` kept <= 1, ``q_m`` > 0.5)."""
    if not 0 <= variation < 0.5:
        raise ConfigError("variation", f"must be in [0, 0.5), got {variation!r}")
    factors = rng.uniform(1.0 - variation, 1.0 + variation, size=len(VARIED))
    sections = {f.name: getattr(params, f.name) for f in fields(params)}
    changes: dict[str, dict[str, float]] = {}
    for (sec, name), fac in zip(VARIED, factors):
        value = getattr(sections[sec], name) * float(fac)
        if name == "c":
            value = min(value, 1.0)
        if name == "q_m":
            value = max(value, 0.51)
        changes.setdefault(sec, {})[name] = value
    return replace(params, **{sec: replace(sections[sec], **ch) for sec, ch in changes.items()})


# ------------------------------------------------------------------------------ Langevin helpers
def langevin(x: float) -> float:
    """L(x) = coth(x) - 1/x (odd, |L| < 1)."""
    if -1e-3 < x < 1e-3:
        return x / 3.0 - x * x * x / 45.0
    return 1.0 / math.tanh(x) - 1.0 / x


def langevin_slope(x: float) -> float:
    """L'(x) = 1/x^2 - 1/sinh(x)^2."""
    if -1e-3 < x < 1e-3:
        return 1.0 / 3.0 - x * x / 15.0
    if x > 350.0 or x < -350.0:
        return 1.0 / (x * x)
    s = math.sinh(x)
    return 1.0 / (x * x) - 1.0 / (s * s)


def inverse_langevin(y: float, guess: float | None = None) -> float:
    """x with L(x) = y, for |y| < 1. Newton from ``guess`` (same sign as y) or from Cohen's Padé
    approximation, kept inside a bracket of the root (bisection when a step leaves it), so it
    converges from any start."""
    if not -1.0 < y < 1.0:
        raise ValueError(f"inverse_langevin needs |y| < 1, got {y!r}")
    return _inverse_langevin(y, 0.0 if guess is None else guess, guess is not None)


def _inverse_langevin_py(y: float, guess: float, has_guess: bool) -> float:
    """:func:`inverse_langevin` for ``|y| < 1`` (not checked), from ``guess`` if ``has_guess``:
    the Python reference of ``_fast.inverse_langevin``."""
    if y == 0.0:
        return 0.0
    sign = 1.0 if y > 0.0 else -1.0
    y = abs(y)
    x = abs(guess) if has_guess and guess * sign > 0.0 else y * (3.0 - y * y) / (1.0 - y * y)
    lo, hi = 0.0, math.inf  # L(lo) < y < L(hi)
    tanh, sinh = math.tanh, math.sinh
    for _ in range(200):
        # langevin(x) - y and langevin_slope(x), inlined (the same arithmetic)
        if -1e-3 < x < 1e-3:
            f = (x / 3.0 - x * x * x / 45.0) - y
            slope = 1.0 / 3.0 - x * x / 15.0
        else:
            f = (1.0 / tanh(x) - 1.0 / x) - y
            if x > 350.0 or x < -350.0:
                slope = 1.0 / (x * x)
            else:
                sh = sinh(x)
                slope = 1.0 / (x * x) - 1.0 / (sh * sh)
        if f > 0.0:
            hi = x
        elif f < 0.0:
            lo = x
        else:
            break
        x_new = x - f / slope
        if not lo < x_new < hi:
            x_new = 0.5 * (lo + hi) if hi < math.inf else 2.0 * x + 1.0
        if abs(x_new - x) <= 1e-10 * (1.0 + x):
            x = x_new
            break
        x = x_new
    return sign * x


_inverse_langevin = _fast.inverse_langevin if _fast is not None else _inverse_langevin_py


# ------------------------------------------------------------------------ temperature-scaled laws
@dataclass(frozen=True)
class ThermalScaling:
    """The Jiles–Atherton and bias parameters at temperature T (the paper's laws)."""

    ms_am: float
    a_am: float
    k_am: float
    lambda_sat: float
    h_bias_am: float


def scaled_at(params: PlantParams, temperature_c: float) -> ThermalScaling:
    """Ms ∝ ((Tc - T)/(Tc - T0))^0.36, lambda_sat ∝ (Tc - T), a ∝ T, k ∝ (Tc - T) (T in kelvin),
    H_bias relative tempco."""
    th, ja, coil = params.thermal, params.ja, params.coil
    t_k, t0_k, tc_k = temperature_c + KELVIN, th.t0_c + KELVIN, th.curie_c + KELVIN
    if t_k >= tc_k - 1.0:
        raise ValueError(f"rod temperature {temperature_c:.1f} °C at or above the Curie temperature")
    rel = (tc_k - t_k) / (tc_k - t0_k)
    return ThermalScaling(
        ms_am=ja.ms_am * rel**th.ms_exponent,
        a_am=ja.a_am * t_k / t0_k,
        k_am=ja.k_am * rel,
        lambda_sat=ja.lambda_sat * rel,
        h_bias_am=coil.h_bias_am * (1.0 + coil.h_bias_tempco_per_k * (temperature_c - th.t0_c)),
    )


# ---------------------------------------------------------------------------- Jiles–Atherton core
def _ja_advance_py(
    h0: float, h1: float, m_irr: float, ms: float, a: float, k: float, max_step: float
) -> tuple[float, float]:
    """Advance the irreversible magnetisation along the monotone field path h0 → h1 (A/m).

    Pure and rate independent: the result depends on (h0, h1, m_irr) and the parameters only.
    Returns ``(M_irr, M_an)`` at h1; the anhysteretic magnetisation is ``ms * L(h / a)``.
    ``ja_advance`` is this, or ``_fast.ja_advance`` (the same arithmetic in C) where it is built.
    """
    dh = h1 - h0
    if dh == 0.0:
        return m_irr, ms * langevin(h1 / a)
    n = int(abs(dh) / max_step) + 1
    step = dh / n
    delta = 1.0 if dh > 0 else -1.0
    ds = abs(step)
    decay = math.exp(-ds / k)
    tanh, exp = math.tanh, math.exp
    h = h0
    u0 = ms * langevin(h / a)
    for _ in range(n):
        h += step
        x = h / a  # u1 = ms * langevin(h / a), inlined
        u1 = ms * ((x / 3.0 - x * x * x / 45.0) if -1e-3 < x < 1e-3 else (1.0 / tanh(x) - 1.0 / x))
        if delta * (u0 - m_irr) > 0.0:
            # active over the whole increment: exact for M_an linear along the increment
            # (_relax(m_irr, u0, u1, ds, k, decay), inlined)
            gk = (u1 - u0) / ds * k
            m_irr = u1 - gk + (m_irr - u0 + gk) * decay
        elif delta * (u1 - m_irr) > 0.0:
            # the clamp releases inside the increment, where M_an reaches M_irr
            ds_r = ds * (u1 - m_irr) / (u1 - u0)
            m_irr = _relax(m_irr, m_irr, u1, ds_r, k, exp(-ds_r / k))
        u0 = u1
    return m_irr, u0


def _relax(y0: float, u0: float, u1: float, ds: float, k: float, decay: float) -> float:
    """Exact solution of dy/ds = (u(s) - y)/k over [0, ds] for u linear from u0 to u1."""
    if ds <= 0.0:
        return y0
    gk = (u1 - u0) / ds * k
    return u1 - gk + (y0 - u0 + gk) * decay


#: :func:`_ja_advance_py`, or the same arithmetic in C where built (bit-identical)
ja_advance = _fast.ja_advance if _fast is not None else _ja_advance_py

#: convergence of the effective-field solve (A/m)
H_E_TOL_AM = 1e-7


def _ja_effective_py(
    h: float,
    alpha: float,
    h_ja: float,
    m_irr: float,
    m_guess: float,
    ms: float,
    a: float,
    k: float,
    c: float,
    max_step: float,
) -> tuple[float, float, float]:
    """Solve ``H_e = h + alpha M(H_e)`` with ``M(H_e)`` Jiles–Atherton advanced from ``(h_ja, m_irr)``
    along the effective field: bracketed Newton (``|alpha M| <= |alpha| Ms`` bounds the root),
    bisection when a step leaves the bracket. Returns ``(H_e, M_irr, M_an)`` at the last point
    evaluated. The Python reference of the C block's loaded path (``_fast.c: ja_effective``)."""
    span = alpha * ms if alpha > 0.0 else -alpha * ms
    lo, hi = h - span, h + span
    x = h + alpha * m_guess
    if not lo <= x <= hi:
        x = h
    c1 = 1.0 - c
    mi, man = m_irr, 0.0
    for _ in range(200):
        mi, man = ja_advance(h_ja, x, m_irr, ms, a, k, max_step)
        g = x - h - alpha * (c * man + c1 * mi)
        if g > 0.0:
            hi = x
        elif g < 0.0:
            lo = x
        else:
            break
        xa = x / a  # langevin_slope(xa), inlined
        if -1e-3 < xa < 1e-3:
            lp = 1.0 / 3.0 - xa * xa / 15.0
        elif xa > 350.0 or xa < -350.0:
            lp = 1.0 / (xa * xa)
        else:
            sh = math.sinh(xa)
            lp = 1.0 / (xa * xa) - 1.0 / (sh * sh)
        dmi = (man - mi) / k if (x - h_ja) * (man - mi) > 0.0 else 0.0
        gp = 1.0 - alpha * (c * ms * lp / a + c1 * dmi)
        x_new = x - g / gp if gp > 0.0 else 0.5 * (lo + hi)
        if not lo < x_new < hi:
            x_new = 0.5 * (lo + hi)
        if -H_E_TOL_AM <= x_new - x <= H_E_TOL_AM:
            break
        x = x_new
    return x, mi, man


#: :func:`_ja_effective_py`, or the same arithmetic in C where built (bit-identical)
_ja_effective = _fast.ja_effective if _fast is not None else _ja_effective_py


def ja_path(
    h_path, params: PlantParams, temperature_c: float | None = None, m_irr0: float = 0.0, h0: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """Quasi-static Jiles–Atherton along a field path (A/m) starting from ``(h0, m_irr0)``
    (default: the demagnetised rod at zero field). Returns ``(M, M_irr)`` at each point of the path.
    Rate independent by construction; the reference for :class:`Plant` and for the calibration."""
    sc = scaled_at(params, params.thermal.t0_c if temperature_c is None else temperature_c)
    c, step = params.ja.c, params.ja.max_step_am
    m_out, mi_out = [], []
    h_prev, m_irr = h0, m_irr0
    for h in h_path:
        h = float(h)
        m_irr, m_an = ja_advance(h_prev, h, m_irr, sc.ms_am, sc.a_am, sc.k_am, step)
        m_out.append(c * m_an + (1.0 - c) * m_irr)
        mi_out.append(m_irr)
        h_prev = h
    return np.asarray(m_out), np.asarray(mi_out)


# ------------------------------------------------------------------------- small-signal laws
class RodSmallSignal(NamedTuple):
    """The rod's small-signal properties at its present magnetic state (for ΔE and sensing).
    A NamedTuple: built once per tick on the hot path."""

    h_eq_am: float  # the state field a L^-1(M/Ms)
    d_m_per_a: float  # piezomagnetic coefficient d33
    mu_t: float  # permeability at constant stress (H/m)
    e_h_pa: float  # Young's modulus at constant H (ΔE effect)
    k_m_n_per_m: float  # rod stiffness E^H A_m / l_m
    k_t_n_per_m: float  # k_m + k_disc
    m_eff_kg: float
    c_m_n_s_per_m: float  # damping sqrt(k_t M_eff) / Q_m
    area_m2: float  # rod cross-section A_m
    length_m: float  # rod length l_m
    radius_m: float


def small_signal_at(h_eq_am: float, params: PlantParams) -> RodSmallSignal:
    """The magneto-elastic laws (:class:`MagnetoelasticParams`) at the state field ``h_eq_am``."""
    me, mech, ja = params.magnetoelastic, params.mechanics, params.ja
    h = h_eq_am
    q = h / me.h_d_am
    d = me.d_max_m_per_a * q * math.exp(1.0 - (q if q >= 0.0 else -q))
    r = h / me.mu_t_h_am
    mu_t = MU0 * (1.0 + me.mu_t_extra / (1.0 + r * r))
    e_h = 1.0 / (1.0 / me.e_b_pa + d * d / mu_t)
    area = math.pi * ja.rod_radius_m * ja.rod_radius_m
    k_m = e_h * area / ja.rod_length_m
    k_t = k_m + mech.k_disc_n_per_m
    c_m = math.sqrt(k_t * mech.m_eff_kg) / mech.q_m
    return RodSmallSignal(
        h, d, mu_t, e_h, k_m, k_t, mech.m_eff_kg, c_m, area, ja.rod_length_m, ja.rod_radius_m
    )


#: floor of 1 - alpha_s chi in the loaded small-signal laws (a tension that would make it vanish)
STRESS_DEN_MIN = 0.1


def _small_signal_law(params: PlantParams):
    """:func:`small_signal_at` for fixed ``params`` as a one-argument function (the same
    arithmetic, the parameters looked up once): the plant's hot path."""
    me, mech, ja = params.magnetoelastic, params.mechanics, params.ja
    h_d, d_max, mu_t_h, mu_t_extra = me.h_d_am, me.d_max_m_per_a, me.mu_t_h_am, me.mu_t_extra
    inv_e_b = 1.0 / me.e_b_pa
    area = math.pi * ja.rod_radius_m * ja.rod_radius_m
    l_m, r_m = ja.rod_length_m, ja.rod_radius_m
    k_disc, m_eff, q_m = mech.k_disc_n_per_m, mech.m_eff_kg, mech.q_m
    exp, sqrt = math.exp, math.sqrt

    def law(h: float, alpha: float = 0.0) -> RodSmallSignal:
        q = h / h_d
        d = d_max * q * exp(1.0 - (q if q >= 0.0 else -q))
        r = h / mu_t_h
        if alpha == 0.0:
            mu_t = MU0 * (1.0 + mu_t_extra / (1.0 + r * r))
        else:
            # under a load: chi at constant stress through the effective field, chi / (1 - alpha chi)
            chi = mu_t_extra / (1.0 + r * r)
            den = 1.0 - alpha * chi
            s = 1.0 / (den if den > STRESS_DEN_MIN else STRESS_DEN_MIN)
            d = d * s
            mu_t = MU0 * (1.0 + s * chi)
        e_h = 1.0 / (inv_e_b + d * d / mu_t)
        k_m = e_h * area / l_m
        k_t = k_m + k_disc
        c_m = sqrt(k_t * m_eff) / q_m
        return RodSmallSignal(h, d, mu_t, e_h, k_m, k_t, m_eff, c_m, area, l_m, r_m)

    return law


def zoh_second_order(k: float, c: float, m: float, dt: float) -> tuple[float, ...]:
    """Exact zero-order-hold discretisation of m x'' + c x' + k x = u (underdamped):
    returns (p11, p12, p21, p22, g1, g2) with [x, v]' = P [x, v] + g u."""
    wn2 = k / m
    sigma = c / (2.0 * m)
    wd = math.sqrt(wn2 - sigma * sigma)
    e = math.exp(-sigma * dt)
    cs, sn = math.cos(wd * dt), math.sin(wd * dt)
    p11 = e * (cs + sigma / wd * sn)
    p12 = e * sn / wd
    p21 = -wn2 * e * sn / wd
    p22 = e * (cs - sigma / wd * sn)
    return p11, p12, p21, p22, (1.0 - p11) / k, -p21 / k


# indices into the C block's arrays (drivers/sim/_fast.c: enum IO_*, P_*): the state in and out, and
# what the block produced; the laws of the block
(
    _IO_H,
    _IO_H_JA,
    _IO_M_IRR,
    _IO_M,
    _IO_X,
    _IO_V,
    _IO_X_SUM,
    _IO_I2_SUM,
    _IO_MOVED,
    _IO_MONOTONE,
    _IO_T,
    _IO_H_EQ,
    _IO_REFRESH,
    _IO_SMALL_NEW,
    _IO_GROWTH,
    _IO_ALPHA,
    _IO_SMALL,
) = range(17)
_IO_N = _IO_SMALL + 11
(
    _P_LAG,
    _P_HB,
    _P_GAIN_H,
    _P_C,
    _P_MAX_STEP,
    _P_MS,
    _P_A,
    _P_K,
    _P_P11,
    _P_P12,
    _P_P21,
    _P_P22,
    _P_G1,
    _P_G2,
    _P_DRIVE,
    _P_LOAD,
    _P_EPS,
    _P_INTERP,
    _P_AMBIENT,
    _P_R_COIL,
    _P_R_TH,
    _P_TH_DECAY,
    _P_T_LAWS,
    _P_EXPANSION,
    _P_T0,
    _P_H_D,
    _P_D_MAX,
    _P_MU_T_H,
    _P_MU_T_EXTRA,
    _P_INV_E_B,
    _P_AREA,
    _P_L_M,
    _P_R_M,
    _P_K_DISC,
    _P_M_EFF,
    _P_Q_M,
    _P_MU0,
    _P_ALPHA_PER_N,
    _P_F_MIN,
    _P_SMALL_ALPHA,
    _P_DEN_MIN,
) = range(41)
_P_N = 41
if _fast is not None and (_fast.IO_N, _fast.P_N, getattr(_fast, "H_E_TOL_AM", None)) != (
    _IO_N,
    _P_N,
    H_E_TOL_AM,
):
    raise ImportError("drivers.sim._fast was built from another version of _fast.c: pip install again")


# ------------------------------------------------------------------------------------ the plant
@dataclass
class PlantState:
    """Everything that evolves. Copy it (``copy.copy``) to snapshot, assign it back to restore."""

    h_am: float = 0.0  # internal field (after the eddy-current lag)
    h_ja_am: float = 0.0  # field at which the Jiles–Atherton state was last advanced
    m_irr_am: float = 0.0
    m_am: float = 0.0
    h_eq_am: float = 0.0  # state field a L^-1(M/Ms)
    x_m: float = 0.0  # mechanical displacement (rod and tool, without thermal growth)
    v_m_per_s: float = 0.0
    temperature_c: float = 22.0  # lumped rod/coil temperature
    ambient_c: float = 22.0
    load_force_n: float = 0.0  # external (cutting) load, positive pushes the tool back


class BlockResult(NamedTuple):
    """What one block of sub-steps produced (lists have one entry per sub-step). A NamedTuple:
    built once per tick on the hot path."""

    h_am: list[float] | np.ndarray  # internal field (Plant.step_block: the plant's array)
    m_am: list[float] | np.ndarray  # magnetisation
    moved: bool  # whether H or M changed during the block
    x_mean_m: float  # mean total displacement over the block (incl. thermal growth)
    x_end_m: float  # total displacement at the end of the block
    monotone: bool = True  # H never both rose and fell over the block (from the state before
    # it), so neither did M: each sub-step's change is within the total


class Plant:
    """The rod, coil, mechanics and thermal state of one unit. Pure: time enters only as ``dt_s``.

    ``Plant(params, ambient_c, current_a)`` starts from a demagnetised rod at the ambient temperature,
    magnetised along its initial curve to the field of the bias magnets plus ``current_a``, at rest.
    """

    #: field changes smaller than this (A/m) within a sub-step are carried to the next one
    H_EPS_AM = 1e-3
    #: largest monotone in-block field span integrated once and interpolated (A/m)
    INTERP_MAX_AM = 400.0

    def __init__(self, params: PlantParams, ambient_c: float | None = None, current_a: float = 0.0):
        self.params = params
        t = params.thermal.t0_c if ambient_c is None else float(ambient_c)
        self.state = PlantState(temperature_c=t, ambient_c=t)
        self._area = math.pi * params.ja.rod_radius_m**2
        self._small_signal_at = _small_signal_law(params)
        coil, th = params.coil, params.thermal
        self._step_consts = (
            coil.field_efficiency * coil.field_per_a_am,
            params.ja.c,
            params.ja.max_step_am,
            params.ja.rod_length_m,
            coil.resistance_ohm,
            th.r_th_k_per_w,
            th.expansion_m_per_k,
            th.t0_c,
        )
        self._f_min_n = -params.mechanics.preload_n  # the rod cannot be pulled beyond its preload
        self._small_alpha = 0.0  # alpha_s the small-signal laws were taken at
        self._load_now_n = 0.0  # the load of the last sub-step
        self._load_seen_n = 0.0  # the load the magnetisation has responded to
        self._stepped = False  # whether a block has run
        self._set_temperature_laws()
        h = self.applied_field_am(current_a)
        st = self.state
        st.m_irr_am, m_an = ja_advance(0.0, h, 0.0, self._ms, self._a, self._k, params.ja.max_step_am)
        st.m_am = params.ja.c * m_an + (1.0 - params.ja.c) * st.m_irr_am
        st.h_am = st.h_ja_am = h
        self._update_state_field()
        st.x_m = self.static_displacement_m() - self.thermal_growth_m()
        self._mech_key = None
        self._dt_key = None
        self._th_key = None
        self._c_dt_key = self._c_mech_key = self._c_th_key = None
        if _fast is not None:
            # the C block's arrays: its laws (the constants set here, the rest per block), the state
            # in and out, and the per-sub-step buffers of each block length
            self._par = np.zeros(_fast.P_N)
            self._par[[_P_GAIN_H, _P_C, _P_MAX_STEP]] = self._step_consts[:3]
            self._par[_P_EPS], self._par[_P_INTERP] = self.H_EPS_AM, self.INTERP_MAX_AM
            _, _, _, l_m, r_coil, r_th, expansion, t0 = self._step_consts
            me, mech, ja = params.magnetoelastic, params.mechanics, params.ja
            self._par[[_P_R_COIL, _P_R_TH, _P_EXPANSION, _P_T0]] = (r_coil, r_th, expansion, t0)
            # the small-signal laws' constants, as _small_signal_law takes them
            self._par[
                [
                    _P_H_D,
                    _P_D_MAX,
                    _P_MU_T_H,
                    _P_MU_T_EXTRA,
                    _P_INV_E_B,
                    _P_AREA,
                    _P_L_M,
                    _P_R_M,
                    _P_K_DISC,
                    _P_M_EFF,
                    _P_Q_M,
                    _P_MU0,
                ]
            ] = (
                me.h_d_am,
                me.d_max_m_per_a,
                me.mu_t_h_am,
                me.mu_t_extra,
                1.0 / me.e_b_pa,
                math.pi * ja.rod_radius_m * ja.rod_radius_m,
                ja.rod_length_m,
                ja.rod_radius_m,
                mech.k_disc_n_per_m,
                mech.m_eff_kg,
                mech.q_m,
                MU0,
            )
            self._par[[_P_F_MIN, _P_DEN_MIN]] = (self._f_min_n, STRESS_DEN_MIN)
            self._io = np.zeros(_fast.IO_N)
            self._load_buf: dict[int, np.ndarray] = {}
            self._block_bufs: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}

    # ------------------------------------------------------------------------------ laws
    def _set_temperature_laws(self) -> None:
        sc = scaled_at(self.params, self.state.temperature_c)
        self._ms, self._a, self._k = sc.ms_am, sc.a_am, sc.k_am
        self._lambda, self._h_bias = sc.lambda_sat, sc.h_bias_am
        self._t_laws = self.state.temperature_c
        # alpha_s per newton of load: sigma = -F / A_m, alpha_s = g 2 sigma lambda_sat / (mu0 Ms^2)
        self._alpha_per_n = (
            -self.params.stress.villari_gain * 2.0 * sc.lambda_sat / (MU0 * sc.ms_am * sc.ms_am * self._area)
        )

    def stress_alpha(self, load_n: float) -> float:
        """alpha_s of the effective field H_e = H + alpha_s M under ``load_n`` (0 without a load)."""
        return self._alpha_per_n * (load_n if load_n > self._f_min_n else self._f_min_n)

    def _update_state_field(self, alpha: float | None = None) -> None:
        if alpha is None:
            alpha = self._small_alpha
        st = self.state
        y = st.m_am / self._ms
        if y > 1.0 - 1e-12:
            y = 1.0 - 1e-12
        elif y < -1.0 + 1e-12:
            y = -1.0 + 1e-12
        h_eq = st.h_eq_am
        st.h_eq_am = self._a * _inverse_langevin(y, h_eq / self._a, h_eq != 0.0)
        self._small = self._small_signal_at(st.h_eq_am, alpha)
        self._small_alpha = alpha

    def applied_field_am(self, current_a: float) -> float:
        """H_a = H_bias(T) + eta_H H0/I i: the field the coil and magnets apply to the rod."""
        coil = self.params.coil
        return self._h_bias + coil.field_efficiency * coil.field_per_a_am * current_a

    def current_for_field_a(self, h_a_am: float) -> float:
        """The coil current that applies ``h_a_am`` at the present temperature."""
        coil = self.params.coil
        return (h_a_am - self._h_bias) / (coil.field_efficiency * coil.field_per_a_am)

    def small_signal(self) -> RodSmallSignal:
        """The rod's small-signal properties at its present magnetic state."""
        return self._small

    def free_strain(self, m_am: float) -> float:
        """lambda_sat(T) (M/Ms(T))^2."""
        y = m_am / self._ms
        return self._lambda * y * y

    def thermal_growth_m(self) -> float:
        th = self.params.thermal
        return th.expansion_m_per_k * (self.state.temperature_c - th.t0_c)

    def static_displacement_m(self) -> float:
        """Where the tool comes to rest for the present magnetisation, load and temperature."""
        s = self._small
        x_free = self.params.ja.rod_length_m * self.free_strain(self.state.m_am)
        return (s.k_m_n_per_m * x_free - self.state.load_force_n) / s.k_t_n_per_m + self.thermal_growth_m()

    def displacement_m(self) -> float:
        """The present total displacement of the tool (mechanics plus thermal growth)."""
        return self.state.x_m + self.thermal_growth_m()

    def force_on_sensor_n(self) -> float:
        """The force sensor's true input: preload + k_disc x + load (the last sub-step's)."""
        mech = self.params.mechanics
        return mech.preload_n + mech.k_disc_n_per_m * self.state.x_m + self._load_now_n

    # --------------------------------------------------------------------------- controls
    def set_ambient_c(self, ambient_c: float) -> None:
        self.state.ambient_c = float(ambient_c)

    def set_load_force_n(self, force_n: float) -> None:
        """The held external load: it rises linearly over the next block (a step through the
        tool's ~1 kHz mechanics); set before the first block, it is the initial state."""
        self.state.load_force_n = self._load_now_n = float(force_n)

    def equilibrium_temperature_c(self, current_rms_a: float) -> float:
        th, coil = self.params.thermal, self.params.coil
        return self.state.ambient_c + current_rms_a**2 * coil.resistance_ohm * th.r_th_k_per_w

    def settle_thermal(self, current_rms_a: float = 0.0) -> None:
        """Jump the thermal state to equilibrium with the ambient at this RMS coil current. The
        magnetisation follows the new laws at once; the mechanics rest at the new static point."""
        self.state.temperature_c = self.equilibrium_temperature_c(current_rms_a)
        self._set_temperature_laws()
        self._refresh_magnetisation()
        self.state.x_m = self.static_displacement_m() - self.thermal_growth_m()
        self.state.v_m_per_s = 0.0

    def move_quasi_static(self, current_a: float) -> None:
        """Move the coil current to ``current_a`` infinitely slowly: Jiles–Atherton along the field
        path, the mechanics at rest at the static point, no time passes (no heating). For the
        calibration and for tests; the rig never calls it."""
        st, p = self.state, self.params
        h = self.applied_field_am(current_a)
        alpha = self.stress_alpha(st.load_force_n)
        if alpha == 0.0:
            st.m_irr_am, m_an = ja_advance(
                st.h_ja_am, h, st.m_irr_am, self._ms, self._a, self._k, p.ja.max_step_am
            )
            h_e = h
        else:
            h_e, st.m_irr_am, m_an = _ja_effective(
                h,
                alpha,
                st.h_ja_am,
                st.m_irr_am,
                st.m_am,
                self._ms,
                self._a,
                self._k,
                p.ja.c,
                p.ja.max_step_am,
            )
        st.m_am = p.ja.c * m_an + (1.0 - p.ja.c) * st.m_irr_am
        st.h_am, st.h_ja_am = h, h_e
        self._load_now_n = self._load_seen_n = st.load_force_n
        self._update_state_field(alpha)
        st.x_m = self.static_displacement_m() - self.thermal_growth_m()
        st.v_m_per_s = 0.0

    def _refresh_magnetisation(self) -> None:
        st = self.state
        m_an = self._ms * langevin(st.h_ja_am / self._a)
        st.m_am = self.params.ja.c * m_an + (1.0 - self.params.ja.c) * st.m_irr_am
        self._update_state_field()

    # ------------------------------------------------------------------------------- step
    def _respond_to_held_load(self) -> None:
        """A held load set before the first block is the plant's initial state: the magnetisation
        responds to it quasi-statically at the present field. (Later changes rise over a block.)"""
        st, p = self.state, self.params
        f = st.load_force_n
        alpha = self.stress_alpha(f) if f != 0.0 else 0.0
        if alpha == 0.0:
            st.m_irr_am, m_an = ja_advance(
                st.h_ja_am, st.h_am, st.m_irr_am, self._ms, self._a, self._k, p.ja.max_step_am
            )
            h_e = st.h_am
        else:
            h_e, st.m_irr_am, m_an = _ja_effective(
                st.h_am,
                alpha,
                st.h_ja_am,
                st.m_irr_am,
                st.m_am,
                self._ms,
                self._a,
                self._k,
                p.ja.c,
                p.ja.max_step_am,
            )
        st.m_am = p.ja.c * m_an + (1.0 - p.ja.c) * st.m_irr_am
        st.h_ja_am = h_e
        self._load_seen_n = f
        self._update_state_field(alpha)

    def _block_loads(self, n: int, load_n) -> tuple[list | None, float]:
        """The loads of a block's sub-steps (None: no load at all, the unloaded path) and the last."""
        if load_n is None:
            f = self.state.load_force_n
            f0 = self._load_seen_n
            if f != f0:
                if not self._stepped:  # set before the first step: the initial state
                    self._respond_to_held_load()
                else:  # a held-load change rises over the block (1 ms at
                    self._load_seen_n = f  # 1 kHz), as through the tool's ~1 kHz mechanics
                    return [f0 + (f - f0) * ((j + 1) / n) for j in range(n)], f
            return (None if f == 0.0 else [f] * n), f
        loads = load_n.tolist() if isinstance(load_n, np.ndarray) else [float(f) for f in load_n]
        if len(loads) != n:
            raise ValueError(f"plant step: load_n needs one value per sub-step ({n}), got {len(loads)}")
        self._load_seen_n = loads[-1]
        for f in loads:
            if f != 0.0:
                return loads, loads[-1]
        return None, 0.0

    def step(self, current_a, dt_s: float, load_n=None) -> BlockResult:
        """Advance one block: ``current_a`` holds the coil current of each sub-step of ``dt_s``;
        ``load_n`` the external load of each (default: the held ``state.load_force_n``).

        Per sub-step: applied field → eddy lag → Jiles–Atherton → free strain → mechanics (exact ZOH,
        stiffness from the state at the block start). After the block: the thermal state (exact for
        the block's mean i^2), the temperature laws and the state field.

        Jiles–Atherton is advanced to every sub-step's field, except on a block whose field path is
        monotone and spans at most ``INTERP_MAX_AM``: there it is advanced once, to the block's last
        field, and the sub-steps in between take M interpolated linearly in H (the end state is the
        same, since the model is rate independent; the in-block error is far below a nanometre).

        The sub-steps run in C where the accelerator is built (``_fast.block``), else in Python
        (:meth:`_step_py`); the same arithmetic, bit for bit.
        """
        res = self.step_block(current_a, dt_s, load_n)
        if _fast is None:
            return res
        return res._replace(h_am=res.h_am.tolist(), m_am=res.m_am.tolist())

    def step_block(self, current_a, dt_s: float, load_n=None) -> BlockResult:
        """:meth:`step` for the rig's hot path: with the accelerator, ``h_am`` and ``m_am`` are the
        plant's own float64 buffers (valid until the next step of the same length), not lists."""
        if _fast is None:
            return self._step_py(current_a, dt_s, load_n)
        p, st = self.params, self.state
        n = len(current_a)
        loads, load_end = self._block_loads(n, load_n)
        self._stepped = True
        bufs = self._block_bufs.get(n)
        if bufs is None:
            bufs = self._block_bufs[n] = (np.empty(n), np.empty(n), np.empty(n))
        cur, hs_a, ms_a = bufs
        cur[:] = current_a
        par = self._par
        # (keys of their own: _step_py keeps its laws in attributes, these go into par)
        if dt_s != self._c_dt_key:
            par[_P_LAG] = math.exp(-dt_s / p.ja.eddy_tau_s) if p.ja.eddy_tau_s > 0 else 0.0
            self._c_dt_key = dt_s
            self._c_mech_key = None
        small = self._small
        k_t = small.k_t_n_per_m
        if k_t != self._c_mech_key:
            par[_P_P11 : _P_G2 + 1] = zoh_second_order(k_t, small.c_m_n_s_per_m, small.m_eff_kg, dt_s)
            self._c_mech_key = k_t
        ms = self._ms
        par[_P_HB] = self._h_bias
        par[_P_MS] = ms
        par[_P_A] = self._a
        par[_P_K] = self._k
        par[_P_DRIVE] = small.k_m_n_per_m * self._step_consts[3] * self._lambda / (ms * ms)
        par[_P_LOAD] = 0.0 if loads is None else load_end
        par[_P_ALPHA_PER_N] = self._alpha_per_n
        par[_P_SMALL_ALPHA] = self._small_alpha
        par[_P_AMBIENT] = st.ambient_c
        par[_P_T_LAWS] = self._t_laws
        if (n, dt_s) != self._c_th_key:
            r_th = self._step_consts[5]
            par[_P_TH_DECAY] = math.exp(-n * dt_s / (r_th * p.thermal.c_th_j_per_k))
            self._c_th_key = (n, dt_s)
        io = self._io
        io[0:6] = (st.h_am, st.h_ja_am, st.m_irr_am, st.m_am, st.x_m, st.v_m_per_s)
        io[_IO_T] = st.temperature_c
        io[_IO_H_EQ] = st.h_eq_am
        if loads is None:
            _fast.block(cur, par, io, hs_a, ms_a)
        else:
            lb = self._load_buf.get(n)
            if lb is None:
                lb = self._load_buf[n] = np.empty(n)
            lb[:] = loads
            _fast.block(cur, par, io, hs_a, ms_a, lb)
        (
            st.h_am,
            st.h_ja_am,
            st.m_irr_am,
            st.m_am,
            x,
            v,
            x_sum,
            _,
            moved,
            monotone,
            st.temperature_c,
            h_eq,
            refresh,
            small_new,
            growth,
            alpha_end,
        ) = io[:_IO_SMALL].tolist()
        st.x_m, st.v_m_per_s = x, v
        self._load_now_n = load_end
        if refresh:
            self._refresh_laws(load_end)
        elif small_new:
            st.h_eq_am = h_eq
            self._small = RodSmallSignal._make(io[_IO_SMALL:].tolist())
            self._small_alpha = alpha_end
        return BlockResult(hs_a, ms_a, moved != 0.0, x_sum / n + growth, x + growth, monotone != 0.0)

    def _refresh_laws(self, load_end_n: float) -> None:
        """After a temperature change: the laws, and the magnetisation and state field under them."""
        self._set_temperature_laws()
        self._small_alpha = self.stress_alpha(load_end_n) if load_end_n != 0.0 else 0.0
        self._refresh_magnetisation()

    def _step_py(self, current_a, dt_s: float, load_n=None) -> BlockResult:
        """:meth:`step` in Python: the reference of ``_fast.block``, and the plant where it is not
        built.
        Kept as one function: the Python reference of the C block, statement for statement, so the two can be compared line by line."""
        p, st = self.params, self.state
        n = len(current_a)
        loads, load_end = self._block_loads(n, load_n)
        self._stepped = True
        if dt_s != self._dt_key:
            self._lag = math.exp(-dt_s / p.ja.eddy_tau_s) if p.ja.eddy_tau_s > 0 else 0.0
            self._dt_key = dt_s
            self._mech_key = None
        k_t = self._small.k_t_n_per_m
        if k_t != self._mech_key:
            s = self._small
            self._zoh = zoh_second_order(k_t, s.c_m_n_s_per_m, s.m_eff_kg, dt_s)
            self._mech_key = k_t
        gain_h, c, max_step, l_m, r_coil, r_th, expansion, t0 = self._step_consts
        hb = self._h_bias
        lag = self._lag
        lag1 = 1.0 - lag
        ms, a, k = self._ms, self._a, self._k
        h0 = h = st.h_am
        h_ja, m_irr, m0 = st.h_ja_am, st.m_irr_am, st.m_am

        # field path: eddy lag of the applied field
        hs = []
        append = hs.append
        i2_sum = 0.0
        for i in current_a.tolist() if isinstance(current_a, np.ndarray) else current_a:
            i2_sum += i * i
            h = lag * h + lag1 * (hb + gain_h * i)
            append(h)
        path = [h0, *hs]
        # monotone: never both a rise and a fall between consecutive sub-steps (non-decreasing,
        # or non-increasing: reversed, non-decreasing)
        ordered = sorted(path)
        monotone = path == ordered or path[::-1] == ordered

        # magnetisation along it, then the mechanics (exact ZOH per sub-step)
        p11, p12, p21, p22, g1, g2 = self._zoh
        drive = self._small.k_m_n_per_m * l_m * self._lambda / (ms * ms)
        load = 0.0
        x, v = st.x_m, st.v_m_per_s
        x_sum = 0.0
        span = h - h0
        alpha_end = 0.0
        if loads is not None:
            # under a load: the effective field H_e = H + alpha_s M, solved at every sub-step
            ms_list = [0.0] * n
            m = m0
            eps = self.H_EPS_AM
            alpha_per_n, f_min = self._alpha_per_n, self._f_min_n
            moved = h != h0
            if monotone:  # M follows a monotone field monotonically at a constant load
                f0 = loads[0]
                for f in loads:
                    if f != f0:
                        monotone = False
                        break
            for j in range(n):
                hj, f = hs[j], loads[j]
                al = alpha_per_n * (f if f > f_min else f_min)
                if al == 0.0:
                    if hj - h_ja > eps or h_ja - hj > eps:
                        m_irr, m_an = ja_advance(h_ja, hj, m_irr, ms, a, k, max_step)
                        m = c * m_an + (1.0 - c) * m_irr
                        h_ja = hj
                        moved = True
                else:
                    he, mi, man = _ja_effective(hj, al, h_ja, m_irr, m, ms, a, k, c, max_step)
                    if he - h_ja > eps or h_ja - he > eps:
                        m_irr, m = mi, c * man + (1.0 - c) * mi
                        h_ja = he
                        moved = True
                ms_list[j] = m
                u = drive * m * m - f
                x, v = p11 * x + p12 * v + g1 * u, p21 * x + p22 * v + g2 * u
                x_sum += x
                alpha_end = al
        elif monotone and -self.H_EPS_AM <= h - h_ja <= self.H_EPS_AM:
            ms_list = [m0] * n  # the field did not move (enough)
            moved = h != h0
            u = drive * m0 * m0 - load
            for _ in range(n):
                x, v = p11 * x + p12 * v + g1 * u, p21 * x + p22 * v + g2 * u
                x_sum += x
        elif monotone and -self.INTERP_MAX_AM <= span <= self.INTERP_MAX_AM:
            m_irr, m_an = ja_advance(h_ja, h, m_irr, ms, a, k, max_step)
            m1 = c * m_an + (1.0 - c) * m_irr
            h_ja = h
            slope = (m1 - m0) / span if span != 0.0 else 0.0
            ms_list = [m0 + slope * (hj - h0) for hj in hs]
            for m in ms_list:
                u = drive * m * m - load
                x, v = p11 * x + p12 * v + g1 * u, p21 * x + p22 * v + g2 * u
                x_sum += x
            ms_list[-1] = m1
            moved = True
        else:
            ms_list = [0.0] * n
            m = m0
            eps = self.H_EPS_AM
            for j in range(n):
                hj = hs[j]
                if hj - h_ja > eps or h_ja - hj > eps:
                    m_irr, m_an = ja_advance(h_ja, hj, m_irr, ms, a, k, max_step)
                    m = c * m_an + (1.0 - c) * m_irr
                    h_ja = hj
                ms_list[j] = m
                u = drive * m * m - load
                x, v = p11 * x + p12 * v + g1 * u, p21 * x + p22 * v + g2 * u
                x_sum += x
            moved = True
        st.h_am, st.h_ja_am, st.m_irr_am, st.m_am = h, h_ja, m_irr, ms_list[-1]
        st.x_m, st.v_m_per_s = x, v
        self._load_now_n = load_end
        return self._end_block(n, dt_s, i2_sum, moved, hs, ms_list, x_sum, x, monotone, alpha_end, load_end)

    def _end_block(
        self,
        n: int,
        dt_s: float,
        i2_sum: float,
        moved: bool,
        hs: list,
        ms_list: list,
        x_sum: float,
        x: float,
        monotone: bool,
        alpha_end: float = 0.0,
        load_end: float = 0.0,
    ) -> BlockResult:
        """After the sub-steps: the thermal state, the temperature laws and the state field."""
        p, st = self.params, self.state
        _, _, _, _, r_coil, r_th, expansion, t0 = self._step_consts
        growth = expansion * (st.temperature_c - t0)  # thermal_growth_m()

        # thermal state: exact for the block's mean heating power
        t_eq = st.ambient_c + (i2_sum / n) * r_coil * r_th
        if (n, dt_s) != self._th_key:
            self._th_decay = math.exp(-n * dt_s / (r_th * p.thermal.c_th_j_per_k))
            self._th_key = (n, dt_s)
        st.temperature_c = t_eq + (st.temperature_c - t_eq) * self._th_decay
        if abs(st.temperature_c - self._t_laws) > 1e-3:
            self._refresh_laws(load_end)
        elif moved or alpha_end != self._small_alpha:
            self._update_state_field(alpha_end)
        return BlockResult(hs, ms_list, moved, x_sum / n + growth, x + growth, monotone)
