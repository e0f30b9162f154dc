"""Self-sensing of the load: the tool force and the displacement under load from the lock-in
channels and the drive current (pure: no I/O, no clock).

A load on the rod changes its magnetisation and permeability (Villari / ΔE), so the lock-in's R
and θ move at a held current; the magnetic history moves them too, in another direction of the
(R, θ) plane (scripts/load_features.py prints both). With the drive current that makes three
numbers for three unknowns (history, load, displacement): one calibrated temperature's
:class:`LoadModel` maps them, by least-squares polynomials in the standardised inputs, to

    F̂      = P_F(z)                          tool load, N (positive pushes the tool back)
    Δx̂     = P_x(z)                          correction of the unloaded GRNN's displacement, µm
    c(i)    = c0 + c1 i                       compliance under load, µm/N: x ≈ H(i) − c(i) F

with ``z = (inputs − mean) / std``, the inputs the level's GRNN inputs plus ``current``; the
current taken ``current_delay_ticks`` ago (the lock-in's lag: R and θ of a sample show the rod as
it was that long before, so a current read with them would lead them, and a fast change of the
loop's own current would read as a load: :func:`delayed`). The
controller applies the correction only in proportion to |F̂| up to a gate (unloaded, the GRNN alone
is the better estimate), and feeds ``c(i) F̂`` forward into H⁻¹'s input.

The reference force of a lab rig's force cell is ``force_n − (f0 + k_sensor · x)`` (preload and
the disc spring's share, fitted on the unloaded records); ``force_zero`` holds (f0, k_sensor).
"""

from __future__ import annotations

import itertools
import math
import operator
from typing import TYPE_CHECKING, Any, ClassVar
from dataclasses import dataclass, field

import numpy as np

_accel: Any
try:  # the C accelerator (setup.py; ssgmt_rt/control/_fast.c), else LoadModel.step_py
    from ssgmt_rt.control import _fast as _accel
except ImportError:
    _accel = None

__all__ = ["LoadModel", "exponents", "design_matrix", "delayed"]

MAX_DEGREE = 8
MAX_TERMS = 256
#: inputs are clamped to this many standard deviations about the calibration's mean, and the
#: outputs to the calibrated load range (with a margin): a polynomial must not extrapolate far
Z_CLAMP = 4.0
RANGE_MARGIN = 0.2


def exponents(n_inputs: int, degree: int) -> np.ndarray:
    """The monomials' exponent rows (n_terms, n_inputs), constant first, by total degree."""
    rows = [np.zeros(n_inputs, dtype=int)]
    for d in range(1, degree + 1):
        for combo in itertools.combinations_with_replacement(range(n_inputs), d):
            e = np.zeros(n_inputs, dtype=int)
            for k in combo:
                e[k] += 1
            rows.append(e)
    return np.array(rows, dtype=int)


def design_matrix(z: np.ndarray, exps: np.ndarray) -> np.ndarray:
    """Monomials of standardised inputs ``z`` (n, k) for exponent rows ``exps``: (n, n_terms)."""
    z = np.atleast_2d(np.asarray(z, dtype=float))
    out = np.ones((z.shape[0], exps.shape[0]))
    for k in range(exps.shape[1]):
        col = z[:, k]
        for j, p in enumerate(exps[:, k]):
            if p:
                out[:, j] *= col**p
    return out


def delayed(v: np.ndarray, d: float) -> np.ndarray:
    """``v`` (per tick) ``d`` ticks (fractional, ≥ 0) earlier, linear between ticks; the first
    ticks see v[0]. The controller's per-tick ring (CompositeController) gives the same values."""
    v = np.asarray(v, dtype=float)
    k = np.arange(v.size) - float(d)
    return np.interp(k, np.arange(v.size), v, left=v[0])


def _pair(v) -> tuple[float, float]:
    a, b = (float(x) for x in v)
    return a, b


@dataclass(frozen=True)
class LoadModel:
    """One calibrated temperature's load model (see the module docstring)."""

    input_names: tuple[str, ...]
    mean: tuple[float, ...]
    std: tuple[float, ...]
    degree: int
    force_coef: tuple[float, ...]
    disp_coef: tuple[float, ...]
    compliance_um_per_n: tuple[float, float] = (0.0, 0.0)
    force_zero: tuple[float, float] = (math.nan, 0.0)  # force cell: f0 (N), k_sensor (N/µm)
    force_range_n: tuple[float, float] = (0.0, 0.0)  # the loads the calibration covered
    current_delay_ticks: float = 0.0  # the current input's lag (ticks; 0 in files before it)
    fit: dict = field(default_factory=dict)

    if TYPE_CHECKING:  # derived in __post_init__ (not fields: not saved, not compared)
        _exps: ClassVar[np.ndarray]
        _mean: ClassVar[np.ndarray]
        _inv_std: ClassVar[np.ndarray]
        _coef: ClassVar[np.ndarray]
        _chain: ClassVar[tuple[tuple[int, int], ...]]
        _mean_l: ClassVar[tuple[float, ...]]
        _inv_std_l: ClassVar[tuple[float, ...]]
        _cf: ClassVar[tuple[float, ...]]
        _cx: ClassVar[tuple[float, ...]]
        _f_lo: ClassVar[float]
        _f_hi: ClassVar[float]
        _dx_max: ClassVar[float]
        _packed: ClassVar[tuple]

    def __post_init__(self):
        n = len(self.input_names)
        if not (0.0 <= self.current_delay_ticks <= 50.0):
            raise ValueError(
                f"load model current_delay_ticks must be in [0, 50], got {self.current_delay_ticks}"
            )
        if not 1 <= self.degree <= MAX_DEGREE:
            raise ValueError(f"load model degree must be in [1, {MAX_DEGREE}], got {self.degree}")
        if len(self.mean) != n or len(self.std) != n:
            raise ValueError(f"load model: mean/std need {n} entries (inputs {self.input_names})")
        if not all(math.isfinite(s) and s > 0 for s in self.std):
            raise ValueError("load model: std entries must be finite and > 0")
        exps = exponents(n, self.degree)
        if exps.shape[0] > MAX_TERMS:
            raise ValueError(f"load model: {exps.shape[0]} terms, at most {MAX_TERMS}")
        for name in ("force_coef", "disp_coef"):
            v = getattr(self, name)
            if len(v) != exps.shape[0]:
                raise ValueError(f"load model: {name} needs {exps.shape[0]} terms, got {len(v)}")
            if not all(math.isfinite(c) for c in v):
                raise ValueError(f"load model: {name} holds non-finite values")
        object.__setattr__(self, "_exps", exps)
        object.__setattr__(self, "_mean", np.asarray(self.mean, dtype=float))
        object.__setattr__(self, "_inv_std", 1.0 / np.asarray(self.std, dtype=float))
        object.__setattr__(
            self,
            "_coef",
            np.stack((np.asarray(self.force_coef, dtype=float), np.asarray(self.disp_coef, dtype=float))),
        )
        # the per-tick chain: term j = term parent(j) · z[var(j)] (exponent rows by total degree)
        rows = {tuple(r): j for j, r in enumerate(exps.tolist())}
        chain = []
        for r in exps.tolist()[1:]:
            v = next(k for k, e in enumerate(r) if e > 0)
            parent = list(r)
            parent[v] -= 1
            chain.append((rows[tuple(parent)], v))
        object.__setattr__(self, "_chain", tuple(chain))
        object.__setattr__(self, "_mean_l", tuple(float(v) for v in self.mean))
        object.__setattr__(self, "_inv_std_l", tuple(1.0 / float(v) for v in self.std))
        object.__setattr__(self, "_cf", tuple(float(v) for v in self.force_coef))
        object.__setattr__(self, "_cx", tuple(float(v) for v in self.disp_coef))
        f_lo, f_hi = self.force_range_n
        span = max(f_hi - f_lo, 1.0)
        object.__setattr__(self, "_f_lo", f_lo - RANGE_MARGIN * span)
        object.__setattr__(self, "_f_hi", f_hi + RANGE_MARGIN * span)
        # the correction's bound: the compliance's yield at the largest load, with the margin
        c = max(abs(self.compliance_um_per_n[0]) + abs(self.compliance_um_per_n[1]) * 3.0, 0.01)
        object.__setattr__(self, "_dx_max", (1.0 + RANGE_MARGIN) * c * max(abs(f_lo), abs(f_hi), 1.0) + 1.0)
        # the C kernel's arguments (force.LoadModel.step, _fast.c: load_poly), made once
        object.__setattr__(
            self,
            "_packed",
            (
                np.array(self._mean_l),
                np.array(self._inv_std_l),
                np.array(chain, dtype=float).reshape(-1),
                np.array(self._cf),
                np.array(self._cx),
                Z_CLAMP,
                self._f_lo,
                self._f_hi,
                self._dx_max,
            ),
        )

    @property
    def n_terms(self) -> int:
        return int(self._exps.shape[0])

    def terms(self, x) -> np.ndarray:
        """The monomials of one input tuple (the per-tick path)."""
        z = np.clip((np.asarray(x, dtype=float) - self._mean) * self._inv_std, -Z_CLAMP, Z_CLAMP)
        return np.prod(z[None, :] ** self._exps, axis=1)

    def _bounded(self, f, dx):
        lo, hi = self._f_lo, self._f_hi
        return np.clip(f, lo, hi), np.clip(dx, -self._dx_max, self._dx_max)

    def step(self, x) -> tuple[float, float]:
        """(F̂ N, Δx̂ µm) of one input tuple (in ``input_names`` order), within the calibrated range:
        :meth:`step_py` in C where built (the same operations in order: bit for bit)."""
        if _accel is None:
            return self.step_py(x)
        return _accel.load_poly(x, *self._packed)

    def step_py(self, x) -> tuple[float, float]:
        """:meth:`step` in Python, the reference. Plain floats: each monomial is its parent's times
        one input (numpy costs more at this size)."""
        z = [min(max((v - m) * s, -Z_CLAMP), Z_CLAMP) for v, m, s in zip(x, self._mean_l, self._inv_std_l)]
        t = [1.0]
        for p, v in self._chain:
            t.append(t[p] * z[v])
        f = sum(map(operator.mul, t, self._cf))
        dx = sum(map(operator.mul, t, self._cx))
        f = self._f_lo if f < self._f_lo else (self._f_hi if f > self._f_hi else f)
        dm = self._dx_max
        return f, (-dm if dx < -dm else (dm if dx > dm else dx))

    def predict(self, x) -> tuple[np.ndarray, np.ndarray]:
        """(F̂, Δx̂) of inputs (n, k)."""
        z = np.clip(
            (np.atleast_2d(np.asarray(x, dtype=float)) - self._mean) * self._inv_std, -Z_CLAMP, Z_CLAMP
        )
        a = design_matrix(z, self._exps) @ self._coef.T
        return self._bounded(a[:, 0], a[:, 1])

    def compliance(self, current_a: float) -> float:
        c0, c1 = self.compliance_um_per_n
        return c0 + c1 * current_a

    def to_dict(self) -> dict:
        return {
            "input_names": list(self.input_names),
            "mean": list(self.mean),
            "std": list(self.std),
            "degree": self.degree,
            "force_coef": list(self.force_coef),
            "disp_coef": list(self.disp_coef),
            "compliance_um_per_n": list(self.compliance_um_per_n),
            "force_zero": list(self.force_zero),
            "force_range_n": list(self.force_range_n),
            "current_delay_ticks": self.current_delay_ticks,
            "fit": self.fit,
        }

    @classmethod
    def from_dict(cls, d: dict) -> "LoadModel":
        return cls(
            input_names=tuple(str(n) for n in d["input_names"]),
            mean=tuple(float(v) for v in d["mean"]),
            std=tuple(float(v) for v in d["std"]),
            degree=int(d["degree"]),
            force_coef=tuple(float(v) for v in d["force_coef"]),
            disp_coef=tuple(float(v) for v in d["disp_coef"]),
            compliance_um_per_n=_pair(d.get("compliance_um_per_n", (0.0, 0.0))),
            force_zero=_pair(d.get("force_zero", (math.nan, 0.0))),
            force_range_n=_pair(d.get("force_range_n", (0.0, 0.0))),
            current_delay_ticks=float(d.get("current_delay_ticks", 0.0)),
            fit=dict(d.get("fit", {})),
        )
