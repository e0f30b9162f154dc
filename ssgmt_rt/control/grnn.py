"""Self-sensing: the generalized regression neural network (GRNN, Specht 1991) of spec control.md §4.

Kernel regression on standardised inputs, σ by closed-form leave-one-out cross-validation
(:func:`select_sigma`), a windowed per-tick evaluation (:meth:`GRNN.step`), and one network per
calibrated temperature (:class:`TemperatureTable`). Details: docs/CONTROL.md, "Self-sensing: the GRNN".
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from typing import Any

import numpy as np


_accel: Any
try:  # the C accelerator (setup.py; ssgmt_rt/control/_fast.c), else the Python below
    from ssgmt_rt.control import _fast as _accel
except ImportError:
    _accel = None

__all__ = [
    "INPUT_FIELDS",
    "GRNN",
    "fit_grnn",
    "loo_rmse",
    "select_sigma",
    "TemperatureTable",
]

# Network input name → drivers.interface.Sample attribute.
INPUT_FIELDS = {
    "r": "lockin_r_v",
    "theta": "lockin_theta_rad",
    "current": "current_a",
    "temperature": "temperature_c",
    "x": "lockin_x_v",
    "y": "lockin_y_v",
}


# ------------------------------------------------------------------------------------------------
# Per-tick kernels: in C where built (ssgmt_rt/control/_fast.c, the same arithmetic), else these
# ------------------------------------------------------------------------------------------------

#: log-kernels are clipped here before exp: exp's underflow path is slow, and e^-600 ≈ 1e-261 is as
#: good as zero against a kernel near 1
_CLIP = -600.0


def _log_kernels(t, x, d, q_last):
    """The log-kernels of the centres in rows ``t`` of the table: each row's [a, b, 1] times
    [x, 1, −‖s(x)‖²/2σ²], accumulated column by column (each centre's terms in the C's order)."""
    lk = t[:, 0] * x[0]
    for k in range(1, d):
        lk += t[:, k] * x[k]
    lk += t[:, d]
    lk += t[:, d + 1] * q_last
    return lk


def _kernel_sums(t, x, d, q_last, shift):
    """(Σ w_i y_i, Σ w_i) over the rows ``t``, w_i = exp(max(log-kernel − shift, −600))."""
    lk = _log_kernels(t, x, d, q_last)
    lk -= shift
    np.maximum(lk, _CLIP, out=lk)  # NaN stays NaN
    np.exp(lk, out=lk)
    return float(lk.dot(t[:, d + 2])), float(lk.sum())


def _grnn_window_py(v, d, wd, half_inv2, tab, half, min_den_per_centre):
    """ŷ for one input: the kernel sum over the centres within ``half`` of it along the sorted axis.

    ``v`` (3, d): the raw input, the inputs' means, 1/std (row 0 is written by the caller);
    ``d``: inputs; ``wd``: the sorted axis; ``tab`` (N, d + 4), sorted along that axis: per centre
    its log-kernel row ``[a (d), b, 1]`` (``a·x + b − ‖s(x)‖²/2σ²`` is its exact log-kernel, ≤ 0),
    its target and its sort key (the standardised input along ``wd``).

    The window (two bisections) is used when its kernels sum to at least its size times
    ``min_den_per_centre``; otherwise every centre is summed and, if all their kernels vanish, the
    exact max-shifted log-sum-exp is taken (the nearest centre's target).

    In numpy (what runs without the C accelerator, whose ``grnn_window`` does the same steps one
    centre at a time): numpy's exp and its sums may differ from the C's in the last bits, so the
    two agree to rounding, not bit for bit (tests/unit/control/test_control_fast.py).
    """
    n = tab.shape[0]
    if v.shape[0] != 3 or v.shape[1] != d or tab.shape[1] != d + 4 or not 0 <= wd < d or n < 1:
        raise ValueError("GRNN window: the input rows or the table do not match the inputs")
    x = v[0]
    ss = 0.0
    key = 0.0
    for k in range(d):
        sk = (float(x[k]) - float(v[1, k])) * float(v[2, k])
        if k == wd:
            key = sk
        ss += sk * sk
    q_last = -half_inv2 * ss
    keys = tab[:, d + 3]
    lo = int(np.searchsorted(keys, key - half, "left"))
    hi = max(lo, int(np.searchsorted(keys, key + half, "right")))
    m = hi - lo
    if m:
        num, den = _kernel_sums(tab[lo:hi], x, d, q_last, 0.0)
        if den >= m * min_den_per_centre:
            return num / den
    # every centre (the window could not be trusted): the exact sum
    num, den = _kernel_sums(tab, x, d, q_last, 0.0)
    if den < 1e-200:  # no centre within reach: shift by the exact max
        top = float(_log_kernels(tab, x, d, q_last).max())  # NaN propagates
        num, den = _kernel_sums(tab, x, d, q_last, top)
    return num / den if den else math.nan


grnn_window = _accel.grnn_window if _accel is not None else _grnn_window_py


class GRNN:
    """A fitted network. ``centres``: raw inputs (N, D); ``targets`` (N,); ``sigma`` (standardised)."""

    def __init__(
        self, centres, targets, sigma: float, *, mean=None, std=None, input_names: tuple[str, ...] = ("r",)
    ):
        c = np.asarray(centres, dtype=float)
        if c.ndim == 1:
            c = c[:, None]
        y = np.asarray(targets, dtype=float).ravel()
        if c.shape[0] != y.size:
            raise ValueError(f"{c.shape[0]} centres but {y.size} targets")
        if c.shape[0] < 2:
            raise ValueError("a GRNN needs at least two centres")
        if not (np.all(np.isfinite(c)) and np.all(np.isfinite(y))):
            raise ValueError("centres and targets must be finite")
        if not (sigma > 0 and math.isfinite(sigma)):
            raise ValueError(f"sigma must be > 0, got {sigma}")
        names = tuple(input_names)
        if len(names) != c.shape[1]:
            raise ValueError(f"{c.shape[1]} input columns but input_names {names}")
        for n in names:
            if n not in INPUT_FIELDS:
                raise ValueError(f"unknown GRNN input {n!r} (known: {', '.join(INPUT_FIELDS)})")
        self.centres = c
        self.targets = y
        self.sigma = float(sigma)
        self.input_names = names
        self.mean = c.mean(axis=0) if mean is None else np.asarray(mean, dtype=float).ravel()
        std = c.std(axis=0) if std is None else np.asarray(std, dtype=float).ravel()
        self.std = np.where(std > 0, std, 1.0)
        self._prepare()

    @property
    def n_centres(self) -> int:
        return self.targets.size

    @property
    def n_inputs(self) -> int:
        return self.centres.shape[1]

    def standardise(self, x) -> np.ndarray:
        return (np.asarray(x, dtype=float) - self.mean) / self.std

    def _prepare(self) -> None:
        s = self.standardise(self.centres)  # (N, D)
        inv2 = 1.0 / (self.sigma * self.sigma)
        n, d = s.shape
        # With s(x) = (x − m)/std:  −‖s(x) − c_i‖²/2σ² = a_i·x + b_i − ‖s(x)‖²/2σ², where
        # a_i = c_i/(std σ²) and b_i = −a_i·m − ‖c_i‖²/2σ². The product of [x, 1, −‖s(x)‖²/2σ²]
        # with the row [a_i, b_i, 1] gives the exact log-kernels (≤ 0; 0 at a centre), so the
        # log-sum-exp shift is known without a max over the centres.
        a = s / (self.std * self.sigma * self.sigma)
        ct = np.empty((d + 2, n))
        ct[:d] = a.T
        ct[d] = -(a @ self.mean) - 0.5 * inv2 * np.sum(s * s, axis=1)
        ct[d + 1] = 1.0
        self._d = d
        self._half_inv2 = 0.5 * inv2
        # the kernel's input rows: the raw input (written per tick), the means, 1/std
        self._v = np.empty((3, d))
        self._v[1] = self.mean
        self._v[2] = 1.0 / self.std
        self._x = self._v[0]
        self._cs = s
        self._prepare_window(s, ct)

    #: the window's half-width along the sorted input, in σ: a centre outside it has a kernel below
    #: e^(−W²/2) = e^(−50)
    WINDOW_SIGMA = 10.0
    #: the window is trusted when its kernels sum to at least (centres in it) · e^(−20): then its
    #: nearest centre's log-kernel is ≥ −20 and everything outside adds < N · e^(−30) of it
    WINDOW_MIN_LOG = -20.0

    def _prepare_window(self, s: np.ndarray, ct: np.ndarray) -> None:
        """The centres sorted along the input that separates them best (the fewest centres within
        ``WINDOW_SIGMA`` σ of each other along it), with their kernel rows, targets and sort keys in
        that order (the table of :func:`grnn_window`): a tick then evaluates only the centres within
        the window around its input along that axis."""
        n, d = s.shape
        half = self.WINDOW_SIGMA * self.sigma
        best, best_count = 0, math.inf
        for k in range(d):
            col = np.sort(s[:, k])
            count = float(np.mean(np.searchsorted(col, col + half) - np.searchsorted(col, col - half)))
            if count < best_count:
                best, best_count = k, count
        order = np.argsort(s[:, best], kind="stable")
        self._w_dim = best
        self._w_half = half
        tab = np.empty((n, d + 4))
        tab[:, : d + 2] = ct[:, order].T
        tab[:, d + 2] = self.targets[order]
        tab[:, d + 3] = s[order, best]  # sorted, for the bisections
        self._w_tab = tab
        self._w_min_den_per_centre = math.exp(self.WINDOW_MIN_LOG)

    # -------------------------------------------------------------- per tick
    def step(self, x) -> float:
        """ŷ for one raw input vector ``x`` (D,) (any sequence of D numbers), without allocation.

        One call of :func:`grnn_window`: only the centres within ``WINDOW_SIGMA`` σ of
        the input along the sorted axis are evaluated (two bisections find them; σ is small, so that
        is a few dozen of ~1000). The window is used only when its kernels sum to at least its size
        times e^(−20), i.e. its nearest centre has a log-kernel ≥ −20, so the centres left out
        (log-kernels < −50) change ŷ by less than N·e^(−30) of the target range: the same value as
        the full sum to ~1e-10. Otherwise (an input away from every centre along the other axes, or
        outside the window altogether) all centres are evaluated, and if all their kernels vanish
        the exact max-shifted log-sum-exp is used (the nearest centre's target).
        """
        xv = self._x
        d = self._d
        for k in range(d):
            xv[k] = x[k]
        return grnn_window(
            self._v, d, self._w_dim, self._half_inv2, self._w_tab, self._w_half, self._w_min_den_per_centre
        )

    # -------------------------------------------------------------- whole signal
    def predict(self, x, chunk: int = 2048) -> np.ndarray:
        """ŷ for many raw inputs (M, D) (or (M,) for one input), in chunks."""
        x = np.asarray(x, dtype=float)
        if x.ndim == 1:
            x = x[:, None] if self.n_inputs == 1 else x[None, :]
        if x.shape[1] != self.n_inputs:
            raise ValueError(f"expected {self.n_inputs} inputs {self.input_names}, got {x.shape[1]}")
        s = self.standardise(x)
        out = np.empty(x.shape[0])
        c = self._cs
        c2 = np.sum(c * c, axis=1)
        inv2 = 1.0 / (self.sigma * self.sigma)
        for a in range(0, x.shape[0], chunk):
            sb = s[a : a + chunk]
            d2 = np.sum(sb * sb, axis=1)[:, None] - 2.0 * sb @ c.T + c2[None, :]
            logit = -0.5 * inv2 * np.maximum(d2, 0.0)
            logit -= logit.max(axis=1, keepdims=True)
            np.maximum(logit, -600.0, out=logit)
            w = np.exp(logit)
            out[a : a + chunk] = (w @ self.targets) / w.sum(axis=1)
        return out

    def to_dict(self) -> dict:
        return {
            "centres": self.centres,
            "targets": self.targets,
            "sigma": self.sigma,
            "mean": self.mean,
            "std": self.std,
            "input_names": list(self.input_names),
        }

    @classmethod
    def from_dict(cls, d: dict) -> "GRNN":
        return cls(
            d["centres"],
            d["targets"],
            float(d["sigma"]),
            mean=d["mean"],
            std=d["std"],
            input_names=tuple(str(n) for n in d["input_names"]),
        )


def _sq_dists(s: np.ndarray) -> np.ndarray:
    sq = np.sum(s * s, axis=1)
    d2 = sq[:, None] - 2.0 * s @ s.T + sq[None, :]
    np.maximum(d2, 0.0, out=d2)
    return d2


def loo_rmse(d2: np.ndarray, y: np.ndarray, sigma: float) -> float:
    """Closed-form leave-one-out RMS error for width ``sigma`` from squared distances ``d2`` (N, N).

    The diagonal is excluded (kernel zeroed), the largest remaining exponent of each row subtracted.
    """
    n = y.size
    logit = d2 * (-0.5 / (sigma * sigma))
    np.fill_diagonal(logit, -np.inf)
    logit -= logit.max(axis=1, keepdims=True)
    np.maximum(logit, -600.0, out=logit)  # also maps the −inf diagonal to e^-600 ≈ 0
    np.exp(logit, out=logit)
    pred = (logit @ y) / logit.sum(axis=1)
    e = pred - y
    return float(np.sqrt(np.dot(e, e) / n))


@dataclass(frozen=True)
class SigmaSearch:
    sigma: float
    loo_rmse: float
    grid_sigma: tuple[float, ...]
    grid_rmse: tuple[float, ...]


class _LooKernel:
    """Distances prepared once for many σ: float32, each row's nearest *other* centre subtracted
    (the log-sum-exp shift, independent of σ), the diagonal at +inf (its kernel is zero)."""

    def __init__(self, d2: np.ndarray, y: np.ndarray):
        d = d2.copy()
        np.fill_diagonal(d, np.inf)
        d -= d.min(axis=1, keepdims=True)
        self.d = d.astype(np.float32)
        self.w = np.empty_like(self.d)
        self.y = y.astype(np.float32)
        self.y64 = y

    def rmse(self, sigma: float) -> float:
        w = self.w
        np.multiply(self.d, np.float32(-0.5 / (sigma * sigma)), out=w)
        np.maximum(w, np.float32(-80.0), out=w)  # float32 exp: stay clear of denormals
        np.exp(w, out=w)
        pred = (w @ self.y) / w.sum(axis=1)
        e = pred.astype(np.float64) - self.y64
        return float(np.sqrt(np.dot(e, e) / e.size))


def select_sigma(
    s: np.ndarray, y: np.ndarray, *, lo: float = 1e-3, hi: float = 3.0, n_grid: int = 24, tol: float = 0.01
) -> SigmaSearch:
    """σ minimising the closed-form LOO error: log grid over [lo, hi], then golden section on log σ.

    ``s``: standardised inputs (N, D); ``tol``: tolerance on log σ of the golden-section stage.
    The search runs in float32 (fast); the returned error is recomputed in float64.
    """
    s = np.asarray(s, dtype=float)
    if s.ndim == 1:
        s = s[:, None]
    y = np.asarray(y, dtype=float).ravel()
    d2 = _sq_dists(s)
    kern = _LooKernel(d2, y)
    grid = np.geomspace(lo, hi, n_grid)
    errs = np.array([kern.rmse(g) for g in grid])
    i = int(np.argmin(errs))
    a = math.log(grid[max(i - 1, 0)])
    b = math.log(grid[min(i + 1, n_grid - 1)])
    f = lambda ls: kern.rmse(math.exp(ls))  # noqa: E731
    gr = (math.sqrt(5.0) - 1.0) / 2.0
    c = b - gr * (b - a)
    d = a + gr * (b - a)
    fc, fd = f(c), f(d)
    while (b - a) > tol:
        if fc < fd:
            b, d, fd = d, c, fc
            c = b - gr * (b - a)
            fc = f(c)
        else:
            a, c, fc = c, d, fd
            d = a + gr * (b - a)
            fd = f(d)
    best_ls, best_f = (c, fc) if fc < fd else (d, fd)
    if errs[i] < best_f:  # the grid point itself (edge of the grid)
        best_ls = math.log(grid[i])
    sigma = math.exp(best_ls)
    return SigmaSearch(sigma, loo_rmse(d2, y, sigma), tuple(grid.tolist()), tuple(errs.tolist()))


def fit_grnn(
    x,
    y,
    *,
    input_names: tuple[str, ...] = ("r",),
    max_centres: int = 2000,
    sigma: float | None = None,
    seed: int = 0,
) -> tuple[GRNN, SigmaSearch | None]:
    """Fit a GRNN to inputs ``x`` (M, D) and targets ``y`` (M,).

    Samples are thinned to at most ``max_centres`` (evenly by index: calibration records are time
    series, so this keeps the coverage of every sweep), the inputs standardised, and σ chosen by
    :func:`select_sigma` unless given. Returns the network and the σ search (None if σ was given).
    """
    x = np.asarray(x, dtype=float)
    if x.ndim == 1:
        x = x[:, None]
    y = np.asarray(y, dtype=float).ravel()
    if x.shape[0] != y.size:
        raise ValueError(f"{x.shape[0]} input rows but {y.size} targets")
    good = np.all(np.isfinite(x), axis=1) & np.isfinite(y)
    if good.sum() < 10:
        raise ValueError(f"only {int(good.sum())} finite samples to fit a GRNN")
    x, y = x[good], y[good]
    if max_centres < 10:
        raise ValueError(f"max_centres must be >= 10, got {max_centres}")
    if y.size > max_centres:
        rng = np.random.default_rng(seed)
        # even thinning with a random phase inside each stride (no aliasing with periodic sweeps)
        edges = np.linspace(0, y.size, max_centres + 1)
        idx = np.minimum((edges[:-1] + rng.random(max_centres) * np.diff(edges)).astype(int), y.size - 1)
        x, y = x[idx], y[idx]
    mean = x.mean(axis=0)
    std = x.std(axis=0)
    std = np.where(std > 0, std, 1.0)
    search = None
    if sigma is None:
        search = select_sigma((x - mean) / std, y)
        sigma = search.sigma
    return GRNN(x, y, sigma, mean=mean, std=std, input_names=input_names), search


class TemperatureTable:
    """Models at calibrated temperatures, blended linearly in the measured temperature.

    ``temperatures_c``: increasing, distinct. :meth:`bracket` returns ``(i, j, alpha)`` so that the
    blended output is ``out_i + alpha·(out_j − out_i)``: linear interpolation between neighbouring
    levels and, up to ``extrapolate_c`` beyond the first or last level, linear extrapolation along
    the end interval (alpha < 0 or > 1); further out the value is held. ``alpha`` is exactly 0 at a
    calibrated temperature (one model suffices). With one level: always ``(0, 0, 0.0)``.
    """

    def __init__(self, temperatures_c, extrapolate_c: float = 5.0):
        t = [float(v) for v in temperatures_c]
        if not t:
            raise ValueError("need at least one calibrated temperature")
        if any(b <= a for a, b in zip(t, t[1:])):
            raise ValueError(f"calibrated temperatures must be increasing, got {t}")
        if not extrapolate_c >= 0:
            raise ValueError(f"extrapolate_c must be >= 0, got {extrapolate_c}")
        self.temperatures_c = tuple(t)
        self.extrapolate_c = float(extrapolate_c)

    def bracket(self, temperature_c: float) -> tuple[int, int, float]:
        t = self.temperatures_c
        n = len(t)
        if n == 1 or temperature_c != temperature_c:  # one level, or NaN: the first level
            return 0, 0, 0.0
        if temperature_c <= t[0]:
            x = max(temperature_c, t[0] - self.extrapolate_c)
            if x == t[0]:
                return 0, 0, 0.0
            return 0, 1, (x - t[0]) / (t[1] - t[0])
        if temperature_c >= t[-1]:
            x = min(temperature_c, t[-1] + self.extrapolate_c)
            if x == t[-1]:
                return n - 1, n - 1, 0.0
            return n - 1, n - 2, (x - t[-1]) / (t[-2] - t[-1])
        j = 1
        while t[j] < temperature_c:
            j += 1
        i = j - 1
        alpha = (temperature_c - t[i]) / (t[j] - t[i])
        if alpha >= 1.0:
            return j, j, 0.0
        return i, j, alpha
