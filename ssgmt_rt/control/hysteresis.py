"""Static hysteresis: the unilateral play operator and the polynomial-input Prandtl–Ishlinskii model.

:class:`PIModel` is the forward H or the inverse H⁻¹, monotone by construction when fitted by
:func:`fit_pi`; :meth:`PIModel.evaluate` (whole signal) and :meth:`PIModel.step` (per tick, the
:func:`pi_step` kernel) agree. The model and its identification: docs/CONTROL.md, "Static
hysteresis"; spec control.md §1.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from typing import Any

import numpy as np
from scipy.optimize import least_squares, lsq_linear
from scipy.special import comb


_accel: Any
try:  # the C accelerator (setup.py; ssgmt_rt/control/_fast.c), else the Python below
    from ssgmt_rt.control import _fast as _accel
except ImportError:
    _accel = None

__all__ = [
    "play",
    "play_step",
    "pi_step",
    "pi_step_levels",
    "pack_levels",
    "thresholds",
    "PIModel",
    "PIFit",
    "fit_pi",
    "bernstein_to_monomial",
    "rrms_pct",
]


def thresholds(m: int) -> np.ndarray:
    """The m + 1 normalised thresholds r_i = i / (m + 1), i = 0..m (r_0 = 0 is the identity)."""
    if m < 0:
        raise ValueError(f"m must be >= 0, got {m}")
    return np.arange(m + 1, dtype=float) / (m + 1)


def play(x, r, z0=None) -> tuple[np.ndarray, np.ndarray]:
    """Whole-signal unilateral play operators.

    ``x``: input sequence (n,); ``r``: thresholds (q,) >= 0; ``z0``: state before the first sample
    (q,), zeros by default (so z(0) = max(x(0) - r, min(x(0), 0)) as in the spec).
    Returns ``(z, zf)``: outputs (n, q) and the final state (q,), so that block-by-block calls
    chained through ``zf`` equal one call over the whole signal (scipy.signal.lfilter style).
    """
    x = np.asarray(x, dtype=float).ravel()
    r = np.asarray(r, dtype=float).ravel()
    if np.any(r < 0):
        raise ValueError("play thresholds must be >= 0")
    z = np.zeros(r.shape) if z0 is None else np.array(z0, dtype=float).ravel()
    if z.shape != r.shape:
        raise ValueError(f"z0 has shape {z.shape}, thresholds {r.shape}")
    out = np.empty((x.size, r.size))
    # Sequential in time; per threshold a plain-float loop is faster than numpy on tiny vectors.
    xs = x.tolist()
    for j in range(r.size):
        rj = float(r[j])
        zj = float(z[j])
        col = [0.0] * len(xs)
        for k, xk in enumerate(xs):
            if xk < zj:
                zj = xk
            lo = xk - rj
            if lo > zj:
                zj = lo
            col[k] = zj
        out[:, j] = col
        z[j] = zj
    return out, z


def play_step(x: float, r, z) -> None:
    """Advance the play operators one sample in place: ``z[i] = max(x - r[i], min(x, z[i]))``."""
    for i in range(len(z)):
        zi = z[i]
        if x < zi:
            zi = x
        lo = x - r[i]
        if lo > zi:
            zi = lo
        z[i] = zi


# ------------------------------------------------------------------------------------------------
# Per-tick kernels: in C where built (ssgmt_rt/control/_fast.c, the same arithmetic), else these
# ------------------------------------------------------------------------------------------------

#: layout of :attr:`PIModel.packed`: a header, then the polynomial's weights highest power first
#: (Horner), then the thresholds and the play weights in output units
_P_LO, _P_INV, _P_P0, _P_P1, _P_S0, _P_S1, _P_C, _P_NPOLY, _P_NOPS = range(9)
_P_HEADER = 9


def _pi_step_py(x, z, packed):
    """One sample of the PI model whose parameters are ``packed`` (:attr:`PIModel.packed`): advance
    the play state ``z`` in place, return the output (without covariates). Plain floats (the
    arrays as lists), the arithmetic of the C's ``pi_step`` in the same order: bit for bit."""
    pk = packed.tolist()
    npoly = int(pk[_P_NPOLY])
    nops = int(pk[_P_NOPS])
    if z.shape[0] < nops or len(pk) < _P_HEADER + npoly + 2 * nops:
        raise ValueError("PI step: the state or the packed parameters are too short for the model")
    xn = (x - pk[_P_LO]) * pk[_P_INV]
    if xn < 0.0:
        p = pk[_P_P0] + pk[_P_S0] * xn
    elif xn > 1.0:
        p = pk[_P_P1] + pk[_P_S1] * (xn - 1.0)
    else:
        p = 0.0
        for w in pk[_P_HEADER : _P_HEADER + npoly]:  # Horner
            p = p * xn + w
    acc = pk[_P_C]
    r0 = _P_HEADER + npoly
    zs = z[:nops].tolist()
    for i, (ri, wi) in enumerate(zip(pk[r0 : r0 + nops], pk[r0 + nops : r0 + 2 * nops])):
        zi = zs[i]
        if p < zi:
            zi = p
        q = p - ri
        if q > zi:
            zi = q
        zs[i] = zi
        acc += wi * zi
    z[:nops] = zs
    return acc


pi_step = _accel.pi_step if _accel is not None else _pi_step_py


def _pi_step_levels_py(x, q, z, packed, cov, out, bi, bj, alpha):
    """Every level's model in one call: row k of ``z`` is level k's play state (advanced in place),
    row k of ``packed`` its :attr:`PIModel.packed` (padded), ``cov[k] = (g, q_ref)`` its covariate
    term ``g (q − q_ref)``; ``out[k]`` receives level k's output. Returns the blend
    ``out[bi] + alpha (out[bj] − out[bi])``."""
    n = z.shape[0]
    if (
        packed.shape[0] != n
        or cov.shape[0] != n
        or cov.shape[1] != 2
        or out.shape[0] != n
        or not (0 <= bi < n and 0 <= bj < n)
    ):
        raise ValueError("PI levels: the arrays' rows or the blend's indices do not match the levels")
    for k in range(n):
        out[k] = pi_step(x, z[k], packed[k]) + cov[k, 0] * (q - cov[k, 1])
    return out[bi] + alpha * (out[bj] - out[bi])


pi_step_levels = _accel.pi_step_levels if _accel is not None else _pi_step_levels_py


def pack_levels(models) -> tuple[np.ndarray, np.ndarray]:
    """For :func:`pi_step_levels`: ``(z, packed)``, the models' initial play states (zeros) and
    :attr:`PIModel.packed` as the rows of two arrays (padded to the longest; row k of ``z`` holds
    model k's ``n_operators`` states first)."""
    models = list(models)
    if not models:
        raise ValueError("need at least one model")
    z = np.zeros((len(models), max(m.n_operators for m in models)))
    packed = np.zeros((len(models), max(m.packed.size for m in models)))
    for k, m in enumerate(models):
        packed[k, : m.packed.size] = m.packed
    return z, packed


def bernstein_to_monomial(beta) -> np.ndarray:
    """Monomial coefficients (ascending powers) of the Bernstein polynomial sum_k beta_k b_{k,l}(x)."""
    beta = np.asarray(beta, dtype=float)
    l = beta.size - 1
    w = np.zeros(l + 1)
    for k in range(l + 1):
        # b_{k,l}(x) = C(l,k) x^k (1-x)^(l-k) = sum_j C(l,k) C(l-k, j-k) (-1)^(j-k) x^j
        for j in range(k, l + 1):
            w[j] += beta[k] * comb(l, k) * comb(l - k, j - k) * (-1) ** (j - k)
    return w


def rrms_pct(reference, estimate) -> float:
    """100 · RMS(reference − estimate) / RMS(reference) (targets.md's RRMS)."""
    reference = np.asarray(reference, dtype=float)
    e = reference - np.asarray(estimate, dtype=float)
    return float(100.0 * np.sqrt(np.mean(e * e)) / np.sqrt(np.mean(reference * reference)))


@dataclass(frozen=True)
class PIModel:
    """A polynomial-input PI model (forward or inverse: only the meaning of input/output differs).

    Fields: input scaling ``in_lo``, ``in_span``; output scaling ``out_lo``, ``out_span``; the
    polynomial's monomial weights ``w_p`` (ascending powers, on the normalised input); the play
    thresholds ``r`` (normalised) and weights ``w_h``; the constant ``c`` (normalised output).
    ``input_unit``/``output_unit`` are labels ("a", "um") for files and errors.
    """

    in_lo: float
    in_span: float
    out_lo: float
    out_span: float
    w_p: tuple[float, ...]
    r: tuple[float, ...]
    w_h: tuple[float, ...]
    c: float = 0.0
    input_unit: str = ""
    output_unit: str = ""
    cov_weights: tuple[float, ...] = ()  # output units per covariate unit
    cov_ref: tuple[float, ...] = ()
    # Derived: plain floats (poly's extrapolation) and the packed parameters of the per-tick kernel.
    _fast: tuple = field(default=(), init=False, repr=False, compare=False)
    _packed: np.ndarray | None = field(default=None, init=False, repr=False, compare=False)

    def __post_init__(self):
        if not (self.in_span > 0 and math.isfinite(self.in_span)):
            raise ValueError(f"in_span must be > 0, got {self.in_span}")
        if not math.isfinite(self.out_span) or self.out_span == 0:
            raise ValueError(f"out_span must be finite and non-zero, got {self.out_span}")
        if len(self.r) != len(self.w_h):
            raise ValueError(f"{len(self.r)} thresholds but {len(self.w_h)} play weights")
        if len(self.w_p) < 2:
            raise ValueError("the polynomial needs at least the linear term")
        w_p = tuple(float(v) for v in self.w_p)
        d_p = tuple(j * w_p[j] for j in range(1, len(w_p)))
        p1 = sum(w_p)
        slope0 = d_p[0]
        slope1 = sum(d_p)
        w_out = tuple(self.out_span * float(w) for w in self.w_h)
        c_out = self.out_lo + self.out_span * float(self.c)
        if len(self.cov_weights) != len(self.cov_ref):
            raise ValueError(f"{len(self.cov_weights)} covariate weights but {len(self.cov_ref)} references")
        object.__setattr__(self, "cov_weights", tuple(float(v) for v in self.cov_weights))
        object.__setattr__(self, "cov_ref", tuple(float(v) for v in self.cov_ref))
        object.__setattr__(self, "w_p", w_p)
        object.__setattr__(self, "r", tuple(float(v) for v in self.r))
        object.__setattr__(self, "w_h", tuple(float(v) for v in self.w_h))
        object.__setattr__(
            self,
            "_fast",
            (self.in_lo, 1.0 / self.in_span, w_p[::-1], w_p[0], p1, slope0, slope1, self.r, w_out, c_out),
        )
        packed = np.array(
            (self.in_lo, 1.0 / self.in_span, w_p[0], p1, slope0, slope1, c_out, len(w_p), len(self.r))
            + w_p[::-1]
            + self.r
            + w_out,
            dtype=float,
        )
        packed.flags.writeable = False
        object.__setattr__(self, "_packed", packed)

    # ---------------------------------------------------------------- structure
    @property
    def n_operators(self) -> int:
        return len(self.r)

    @property
    def order(self) -> int:
        return len(self.w_p) - 1

    def cumulative_weights(self) -> np.ndarray:
        """sum_{j<=i} w_h[j]: all > 0 means the play part is monotone."""
        return np.cumsum(self.w_h)

    def is_monotone(self, n_grid: int = 201) -> bool:
        """Cumulative play weights > 0 and P' >= 0 over [0, 1] (so the whole map is increasing)."""
        xs = np.linspace(0.0, 1.0, n_grid)
        dp = np.polynomial.polynomial.polyval(xs, np.polynomial.polynomial.polyder(self.w_p))
        return bool(np.all(self.cumulative_weights() * np.sign(self.out_span) > 0) and np.all(dp >= -1e-12))

    def initial_state(self) -> np.ndarray:
        """The state before any input (all operators at 0): a float64 array, mutated by :meth:`step`."""
        return np.zeros(len(self.r))

    @property
    def packed(self) -> np.ndarray:
        """The parameters of the per-tick kernels (:func:`pi_step`) in one read-only float64 array:
        ``[in_lo, 1/in_span, P(0), P(1), P'(0), P'(1), out_lo + out_span c, len(w_p), len(r)]``, then
        ``w_p`` highest power first, ``r``, ``out_span w_h``."""
        assert self._packed is not None  # set in __post_init__
        return self._packed

    # ---------------------------------------------------------------- evaluation
    def poly(self, xn):
        """P on the normalised input, extrapolated linearly outside [0, 1] (keeps it monotone)."""
        xn = np.asarray(xn, dtype=float)
        p = np.polynomial.polynomial.polyval(np.clip(xn, 0.0, 1.0), self.w_p)
        _, _, _, p0, p1, s0, s1, *_ = self._fast
        p = np.where(xn < 0.0, p0 + s0 * xn, p)
        return np.where(xn > 1.0, p1 + s1 * (xn - 1.0), p)

    @property
    def n_covariates(self) -> int:
        return len(self.cov_weights)

    def covariate_term(self, cov) -> np.ndarray | float:
        """sum_k g[k] (q_k − q_ref[k]) for covariates ``cov`` ((n, k) or (k,)); 0 without covariates."""
        if not self.cov_weights:
            return 0.0
        q = np.asarray(cov, dtype=float)
        if q.ndim == 1 and self.n_covariates > 1:
            q = q[None, :]
        q = q.reshape(q.shape[0], -1) if q.ndim > 1 else q[:, None]
        if q.shape[1] != self.n_covariates:
            raise ValueError(f"model has {self.n_covariates} covariates, got {q.shape[1]}")
        return (q - np.asarray(self.cov_ref)) @ np.asarray(self.cov_weights)

    def evaluate(self, x, z0=None, cov=None) -> tuple[np.ndarray, np.ndarray]:
        """Whole-signal output for input sequence ``x`` (and covariates ``cov`` (n, k), default their
        reference values); returns ``(y, zf)`` (see :func:`play`)."""
        xn = (np.asarray(x, dtype=float) - self.in_lo) / self.in_span
        z, zf = play(self.poly(xn), self.r, z0)
        yn = self.c + z @ np.asarray(self.w_h)
        y = self.out_lo + self.out_span * yn
        if cov is not None:
            y = y + self.covariate_term(cov)
        return y, zf

    def __call__(self, x, z0=None, cov=None) -> np.ndarray:
        return self.evaluate(x, z0, cov)[0]

    def step(self, x: float, z: np.ndarray) -> float:
        """One sample: advance state ``z`` (a float64 array from :meth:`initial_state`) in place, return y.

        One call of :func:`pi_step`, no allocation; equals :meth:`evaluate` sample by
        sample (at the covariates' reference values: add ``cov_weights[k] * (q_k − cov_ref[k])`` for
        others).
        """
        return pi_step(x, z, self._packed)

    # ---------------------------------------------------------------- files
    def to_dict(self) -> dict:
        return {
            "in_lo": self.in_lo,
            "in_span": self.in_span,
            "out_lo": self.out_lo,
            "out_span": self.out_span,
            "w_p": list(self.w_p),
            "r": list(self.r),
            "w_h": list(self.w_h),
            "c": self.c,
            "input_unit": self.input_unit,
            "output_unit": self.output_unit,
            "cov_weights": list(self.cov_weights),
            "cov_ref": list(self.cov_ref),
        }

    @classmethod
    def from_dict(cls, d: dict) -> "PIModel":
        return cls(
            in_lo=float(d["in_lo"]),
            in_span=float(d["in_span"]),
            out_lo=float(d["out_lo"]),
            out_span=float(d["out_span"]),
            w_p=tuple(d["w_p"]),
            r=tuple(d["r"]),
            w_h=tuple(d["w_h"]),
            c=float(d.get("c", 0.0)),
            input_unit=str(d.get("input_unit", "")),
            output_unit=str(d.get("output_unit", "")),
            cov_weights=tuple(d.get("cov_weights", ())),
            cov_ref=tuple(d.get("cov_ref", ())),
        )


@dataclass(frozen=True)
class PIFit:
    """The result of :func:`fit_pi`: the model and its fit errors on the fitted samples."""

    model: PIModel
    rrms_pct: float  # 100·RMS(e)/RMS(y) (targets.md)
    nrmse_pp_pct: float  # 100·RMS(e)/(max y − min y)
    rms: float  # RMS(e) in output units
    max_abs: float
    n_samples: int


def _warmup_index(x: np.ndarray, frac: float = 0.02) -> int:
    """First sample after the input has visited both ends of its range (operators have forgotten z0)."""
    lo, hi = x.min(), x.max()
    tol = frac * (hi - lo)
    i_lo = int(np.argmax(x <= lo + tol))
    i_hi = int(np.argmax(x >= hi - tol))
    return max(i_lo, i_hi)


def _bernstein_beta(a: np.ndarray, order: int) -> np.ndarray:
    """Increasing Bernstein coefficients 0 = beta_0 < ... < beta_l = 1 from l − 1 free logits."""
    logits = np.concatenate(([0.0], a))
    inc = np.exp(logits - logits.max())
    inc /= inc.sum()
    return np.concatenate(([0.0], np.cumsum(inc)))


def fit_pi(
    x,
    y,
    *,
    m: int = 10,
    order: int = 4,
    min_cumulative: float = 1e-4,
    skip_warmup: bool = True,
    max_samples: int = 4000,
    input_unit: str = "",
    output_unit: str = "",
    cov=None,
) -> PIFit:
    """Identify a monotone polynomial-input PI model y ≈ H[x] from samples.

    ``m``: index of the last operator (m + 1 operators, thresholds i/(m+1)); ``order``: polynomial
    order l (the paper: m = 10, l = 4). ``min_cumulative``: lower bound of the cumulative play
    weights in normalised units (> 0: strictly monotone). ``skip_warmup``: do not score samples
    before the input has swept its whole range once (the operators' zero start state is not the
    rig's). Long records are decimated to at most ``max_samples`` for the fit (the operators still
    see every sample). For the inverse H⁻¹ call ``fit_pi(displacement, current)``.
    ``cov``: optional covariates (n,) or (n, k) entering linearly (unbounded weights), e.g. the rod
    temperature; a covariate that hardly varies gets a weight near 0 (ridge-regularised).
    Kept as one function: the fit's steps share their intermediate arrays; split, they would pass half a dozen each.
    """
    x = np.asarray(x, dtype=float).ravel()
    y = np.asarray(y, dtype=float).ravel()
    if x.size != y.size:
        raise ValueError(f"input has {x.size} samples, output {y.size}")
    if x.size < 4 * (m + order + 2):
        raise ValueError(f"too few samples ({x.size}) for {m + 1} operators and order {order}")
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
        raise ValueError("input and output must be finite")
    if order < 1:
        raise ValueError(f"polynomial order must be >= 1, got {order}")
    in_lo, in_hi = float(x.min()), float(x.max())
    out_lo, out_hi = float(y.min()), float(y.max())
    if in_hi - in_lo <= 0 or out_hi - out_lo <= 0:
        raise ValueError("input and output must both vary")
    in_span, out_span = in_hi - in_lo, out_hi - out_lo
    if cov is not None:
        q = np.asarray(cov, dtype=float)
        q = q[:, None] if q.ndim == 1 else q
        if q.shape[0] != x.size:
            raise ValueError(f"covariates have {q.shape[0]} rows, data {x.size}")
        if not np.all(np.isfinite(q)):
            raise ValueError("covariates must be finite")
        q_ref = q.mean(axis=0)
        qc = q - q_ref
        q_scale = np.where(qc.std(axis=0) > 0, qc.std(axis=0), 1.0)
    else:
        q_ref = np.zeros(0)
        qc = np.zeros((x.size, 0))
        q_scale = np.zeros(0)
    n_cov = qc.shape[1]
    xn = (x - in_lo) / in_span
    yn = (y - out_lo) / out_span
    r = thresholds(m)
    start = _warmup_index(xn) if skip_warmup else 0
    if x.size - start < 4 * (m + order + 2):
        start = 0
    idx = np.arange(start, x.size)
    if idx.size > max_samples:
        idx = idx[np.linspace(0, idx.size - 1, max_samples).round().astype(int)]
    target = yn[idx]
    # Cumulative parametrisation: sum_i w_i z_i = sum_i s_i (z_i - z_{i+1}), s_i = sum_{j<=i} w_j.
    lb = np.concatenate(([-np.inf], np.full(m + 1, min_cumulative), np.full(n_cov, -np.inf)))
    ub = np.full(m + 2 + n_cov, np.inf)
    qs = qc[idx] / q_scale / out_span if n_cov else np.zeros((idx.size, 0))
    # a light ridge on the covariate weights keeps them ~0 when the covariate carries no information
    ridge = np.zeros((n_cov, m + 2 + n_cov))
    if n_cov:
        ridge[:, m + 2 :] = 1e-3 * np.sqrt(idx.size) * np.eye(n_cov) / out_span

    def design(beta):
        p = np.polynomial.polynomial.polyval(xn, bernstein_to_monomial(beta))
        z, _ = play(p, r)
        zd = z.copy()
        zd[:, :-1] -= z[:, 1:]
        return np.column_stack((np.ones(idx.size), zd[idx], qs))

    def inner(beta):
        a_mat = design(beta)
        a_aug = np.vstack((a_mat, ridge)) if n_cov else a_mat
        t_aug = np.concatenate((target, np.zeros(n_cov))) if n_cov else target
        sol = lsq_linear(a_aug, t_aug, bounds=(lb, ub), method="bvls")
        return sol.x, a_mat @ sol.x - target

    def residual(a):
        return inner(_bernstein_beta(a, order))[1]

    a0 = np.zeros(order - 1)
    if order > 1:
        res = least_squares(residual, a0, method="trf", x_scale=1.0, max_nfev=200, diff_step=1e-4)
        a_best = res.x
    else:
        a_best = a0
    beta = _bernstein_beta(a_best, order)
    sol, _ = inner(beta)
    s = sol[1 : m + 2]
    w_h = np.diff(np.concatenate(([0.0], s)))
    # covariate weights back to output units per covariate unit
    g_cov = sol[m + 2 :] / q_scale if n_cov else np.zeros(0)
    model = PIModel(
        in_lo=in_lo,
        in_span=in_span,
        out_lo=out_lo,
        out_span=out_span,
        w_p=tuple(bernstein_to_monomial(beta)),
        r=tuple(r),
        w_h=tuple(w_h),
        c=float(sol[0]),
        input_unit=input_unit,
        output_unit=output_unit,
        cov_weights=tuple(g_cov),
        cov_ref=tuple(q_ref),
    )
    y_hat = model(x, cov=(q_ref + qc) if n_cov else None)
    e = (y - y_hat)[start:]
    yy = y[start:]
    rms = float(np.sqrt(np.mean(e * e)))
    return PIFit(
        model=model,
        rrms_pct=float(100 * rms / np.sqrt(np.mean(yy * yy))),
        nrmse_pp_pct=float(100 * rms / (yy.max() - yy.min())),
        rms=rms,
        max_abs=float(np.max(np.abs(e))),
        n_samples=int(x.size - start),
    )
