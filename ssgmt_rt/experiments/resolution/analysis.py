"""The resolution experiment's analysis, pure functions of recorded arrays: the lock-in's filter
and its noise bandwidth, the zero-field current, the local polynomial map from the lock-in's
outputs to displacement, the plateau statistics and the staircase's score."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


def enbw_hz(time_constant_s: float, order: int) -> float:
    """Noise-equivalent bandwidth of ``order`` cascaded first-order sections of time constant TC:
    ``(2n-3)!! / (2n-2)!! / (4 TC)`` (1/(4 TC) for one section)."""
    ratio = 1.0
    for k in range(1, int(order)):
        ratio *= (2 * k - 1) / (2 * k)
    return ratio / (4.0 * time_constant_s)


def lockin_filter(x, period_s: float, time_constant_s: float, order: int, zi_value=None) -> np.ndarray:
    """``x`` through the lock-in's low-pass: ``order`` first-order sections of time constant TC,
    each discretised exactly at ``period_s`` (unit DC gain), starting at rest at ``zi_value``
    (default: the first sample). Used to delay the laser as the lock-in output is delayed."""
    import scipy.signal  # heavy import, needed only here

    x = np.asarray(x, dtype=float)
    if x.ndim != 1 or x.size == 0:
        raise ValueError("lockin_filter: x must be a non-empty 1-D array")
    if not (time_constant_s > 0 and period_s > 0) or not 1 <= int(order) <= 8:
        raise ValueError(
            f"lockin_filter: need TC > 0, period > 0, order 1..8; got "
            f"{time_constant_s!r}, {period_s!r}, {order!r}"
        )
    p = math.exp(-period_s / time_constant_s)
    b, a = [1.0 - p], [1.0, -p]
    zi0 = scipy.signal.lfilter_zi(b, a)
    start = float(x[0] if zi_value is None else zi_value)
    y = x
    for _ in range(int(order)):
        y, _ = scipy.signal.lfilter(b, a, y, zi=zi0 * start)
    return y


def _branch_vertex(current_a: np.ndarray, x_m: np.ndarray, window_a: float) -> float:
    smooth = np.convolve(x_m, np.ones(25) / 25.0, mode="same")
    core = slice(12, len(x_m) - 12)
    k = int(np.argmin(smooth[core])) + 12
    sel = np.abs(current_a - current_a[k]) < window_a
    if np.count_nonzero(sel) < 20:
        raise ValueError(
            f"zero_field_current: only {np.count_nonzero(sel)} samples within {window_a:g} A of the minimum"
        )
    c2, c1, _ = np.polyfit(current_a[sel], x_m[sel], 2)
    if not c2 > 0:
        raise ValueError(
            "zero_field_current: no minimum of the displacement on a branch (the "
            "search did not pass through H_a = 0; lower search_current_a)"
        )
    vertex = -c1 / (2.0 * c2)
    lo, hi = current_a[sel].min(), current_a[sel].max()
    if not lo <= vertex <= hi:
        raise ValueError(
            f"zero_field_current: parabola vertex {vertex:.4f} A outside the fitted "
            f"range [{lo:.4f}, {hi:.4f}] A"
        )
    return float(vertex)


def zero_field_current(
    falling_current_a, falling_x_m, rising_current_a, rising_x_m, window_a: float = 0.1
) -> tuple[float, float, float]:
    """The current at H_a = 0 from one falling and one rising sweep of (current, laser): the
    displacement's minimum on each branch (vertex of a parabola fitted within ``window_a``)
    lies at ∓ the coercive field; returns ``(mean, falling_vertex, rising_vertex)``."""
    f = _branch_vertex(np.asarray(falling_current_a, float), np.asarray(falling_x_m, float), window_a)
    r = _branch_vertex(np.asarray(rising_current_a, float), np.asarray(rising_x_m, float), window_a)
    return 0.5 * (f + r), f, r


@dataclass
class LocalPolynomial:
    """``y ≈ Σ coef · monomials((u − centre) / scale)`` up to ``degree`` (constant first)."""

    centre: np.ndarray
    scale: np.ndarray
    coef: np.ndarray
    degree: int
    input_names: tuple[str, ...]

    def design(self, u) -> np.ndarray:
        u = np.asarray(u, dtype=float)
        if u.ndim == 1:
            u = u[:, None]
        if u.shape[1] != self.centre.size:
            raise ValueError(f"expected {self.centre.size} inputs {self.input_names}, got {u.shape[1]}")
        return _monomials((u - self.centre) / self.scale, self.degree)

    def predict(self, u) -> np.ndarray:
        return self.design(u) @ self.coef

    def gradient(self) -> np.ndarray:
        """d y / d u at the centre (per input unit)."""
        d = self.centre.size
        return self.coef[1 : 1 + d] / self.scale


def _monomials(s: np.ndarray, degree: int) -> np.ndarray:
    cols = [np.ones(s.shape[0])]
    d = s.shape[1]
    cols += [s[:, j] for j in range(d)]
    if degree >= 2:
        cols += [s[:, i] * s[:, j] for i in range(d) for j in range(i, d)]
    return np.column_stack(cols)


def fit_local_polynomial(u, y, degree: int = 1, input_names: tuple[str, ...] = ()) -> LocalPolynomial:
    """Least-squares polynomial map from inputs ``u`` (N, D) to ``y`` (N,), inputs centred and scaled
    by their mean and standard deviation."""
    u = np.asarray(u, dtype=float)
    if u.ndim == 1:
        u = u[:, None]
    y = np.asarray(y, dtype=float).ravel()
    if u.shape[0] != y.size:
        raise ValueError(f"{u.shape[0]} input rows but {y.size} targets")
    if not (np.all(np.isfinite(u)) and np.all(np.isfinite(y))):
        raise ValueError("fit_local_polynomial: inputs and targets must be finite")
    centre = u.mean(axis=0)
    scale = u.std(axis=0)
    if np.any(scale <= 0):
        raise ValueError("fit_local_polynomial: an input does not vary over the calibration")
    names = tuple(input_names) or tuple(f"u{j}" for j in range(u.shape[1]))
    model = LocalPolynomial(centre, scale, np.zeros(0), int(degree), names)
    a = model.design(u)
    if a.shape[0] <= a.shape[1]:
        raise ValueError(f"fit_local_polynomial: {a.shape[0]} samples for {a.shape[1]} coefficients")
    model.coef, *_ = np.linalg.lstsq(a, y, rcond=None)
    return model


def plateau_stats(v, batches: int = 5) -> dict[str, float]:
    """Mean, RMS spread and the standard error of the mean (by batch means: the samples of a
    low-passed signal are correlated, so std/√N would be too small) of one level's samples."""
    v = np.asarray(v, dtype=float)
    if v.size < batches:
        raise ValueError(f"plateau_stats: {v.size} samples for {batches} batches")
    if not np.all(np.isfinite(v)):
        raise ValueError("plateau_stats: non-finite samples")
    m = v.size // batches
    means = v[: m * batches].reshape(batches, m).mean(axis=1)
    return {
        "mean": float(v.mean()),
        "std": float(v.std()),
        "se": float(means.std(ddof=1) / math.sqrt(batches)),
    }


def score_staircase(
    levels: list[dict[str, np.ndarray]],
    *,
    step_nm: float,
    resolve_snr: float,
    max_error_nm: float,
    batches: int = 5,
) -> dict:
    """Score the levels of a staircase. Each level maps ``laser_m``, ``sensed_m`` and optionally
    ``true_m`` to the samples of its averaging window. Displacements in the result are nm relative to
    the first level's laser mean."""
    if len(levels) < 2:
        raise ValueError("score_staircase: need at least two levels")
    have_true = all("true_m" in lv for lv in levels)
    st = []
    for lv in levels:
        row = {
            k: plateau_stats(lv[k], batches)
            for k in ("laser_m", "sensed_m") + (("true_m",) if have_true else ())
        }
        st.append(row)
    ref = st[0]["laser_m"]["mean"]
    plateaus = []
    for k, row in enumerate(st):
        laser, sensed = row["laser_m"], row["sensed_m"]
        p = {
            "level": k,
            "laser_nm": (laser["mean"] - ref) * 1e9,
            "sensed_nm": (sensed["mean"] - ref) * 1e9,
            "error_nm": (sensed["mean"] - laser["mean"]) * 1e9,
            "sensed_noise_nm": sensed["std"] * 1e9,
            "sensed_se_nm": sensed["se"] * 1e9,
            "laser_se_nm": laser["se"] * 1e9,
        }
        if have_true:
            true = row["true_m"]
            p["true_nm"] = (true["mean"] - ref) * 1e9
            p["error_true_nm"] = (sensed["mean"] - true["mean"]) * 1e9
            p["laser_error_true_nm"] = (laser["mean"] - true["mean"]) * 1e9
        plateaus.append(p)
    steps = []
    for k in range(1, len(plateaus)):
        a, b = plateaus[k - 1], plateaus[k]
        laser_step = b["laser_nm"] - a["laser_nm"]
        sensed_step = b["sensed_nm"] - a["sensed_nm"]
        noise = max(a["sensed_noise_nm"], b["sensed_noise_nm"])
        ratio = sensed_step / laser_step if laser_step != 0 else math.nan
        s = {
            "step": k,
            "laser_nm": laser_step,
            "sensed_nm": sensed_step,
            "snr": sensed_step / noise if noise > 0 else math.inf,
            "resolved": bool(0.5 <= ratio <= 1.5 and sensed_step >= resolve_snr * noise),
        }
        if have_true:
            s["true_nm"] = b["true_nm"] - a["true_nm"]
        steps.append(s)
    err = np.array([p["error_nm"] for p in plateaus])
    summary = {
        "levels": len(plateaus),
        "max_abs_err_nm": float(np.max(np.abs(err))),
        "rms_err_nm": float(np.sqrt(np.mean(err**2))),
        "sensed_noise_nm": float(np.mean([p["sensed_noise_nm"] for p in plateaus])),
        "laser_step_mean_nm": float(np.mean([s["laser_nm"] for s in steps])),
        "sensed_step_mean_nm": float(np.mean([s["sensed_nm"] for s in steps])),
        "resolved_steps": int(sum(s["resolved"] for s in steps)),
        "steps": len(steps),
        "all_resolved": bool(all(s["resolved"] for s in steps)),
        "step_nm": float(step_nm),
        "max_error_bar_nm": float(max_error_nm),
    }
    if have_true:
        et = np.array([p["error_true_nm"] for p in plateaus])
        summary["max_abs_err_true_nm"] = float(np.max(np.abs(et)))
        summary["rms_err_true_nm"] = float(np.sqrt(np.mean(et**2)))
    summary["passes"] = bool(summary["max_abs_err_nm"] <= max_error_nm and summary["all_resolved"])
    return {"plateaus": plateaus, "steps": steps, "summary": summary}
