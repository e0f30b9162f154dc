"""The machinist's figures: form error of a tool-tip record against its angle-indexed profile.

The error is ``actual - reference`` at each sample, with the sample's true spindle angle (unwrapped
revolutions). Per whole revolution (the samples of ``floor(revs) = k``): peak-to-valley, RMS about
the revolution's mean (a constant offset is the part's size, not its form), the mean, and the
harmonic content (amplitudes of cos/sin kθ fitted by least squares, so the samples need not be
evenly spaced in angle). Over the scored revolutions: the same figures of all their samples
together, and the worst revolution's PV. Samples with a NaN are left out. Micrometres out, metres in.
Pure: no I/O, no clocks.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

TWO_PI = 2.0 * math.pi


@dataclass(frozen=True)
class RevolutionError:
    """One revolution's form error (µm)."""

    rev: int
    n_samples: int
    pv_um: float
    rms_um: float
    mean_um: float
    harmonics_um: tuple[float, ...]  # amplitude of harmonic 1, 2, … per revolution


def harmonic_amplitudes(theta_rad, error, n_harmonics: int) -> np.ndarray:
    """Amplitudes of harmonics 1 … n_harmonics of ``error`` sampled at angles ``theta_rad``
    (least squares with the mean; harmonics the samples cannot resolve are left out as NaN)."""
    th = np.asarray(theta_rad, dtype=float)
    e = np.asarray(error, dtype=float)
    n_fit = int(min(n_harmonics, max(0, (th.size - 1) // 2)))
    out = np.full(n_harmonics, math.nan)
    if n_fit == 0:
        return out
    k = np.arange(1, n_fit + 1)
    a = np.column_stack([np.ones_like(th), np.cos(np.outer(th, k)), np.sin(np.outer(th, k))])
    coef, *_ = np.linalg.lstsq(a, e, rcond=None)
    out[:n_fit] = np.hypot(coef[1 : 1 + n_fit], coef[1 + n_fit :])
    return out


def _figures(e_m: np.ndarray) -> tuple[float, float, float]:
    mean = float(e_m.mean())
    return (float(e_m.max() - e_m.min()) * 1e6, float(np.sqrt(np.mean((e_m - mean) ** 2))) * 1e6, mean * 1e6)


def per_revolution(
    revolutions, actual_m, reference_m, *, n_harmonics: int = 8, min_samples: int = 8
) -> list[RevolutionError]:
    """The form error of each whole revolution in the record. A revolution counts when it has at
    least ``min_samples`` samples spread over all of it (the record's partial first and last
    revolutions drop out)."""
    rev, e = _check(revolutions, actual_m, reference_m)
    k = np.floor(rev).astype(np.int64)
    out = []
    for r in np.unique(k):
        sel = k == r
        n = int(sel.sum())
        frac = rev[sel] - r
        if n < min_samples or frac.min() > 1.5 / n or frac.max() < 1.0 - 1.5 / n:
            continue
        pv, rms, mean = _figures(e[sel])
        harm = harmonic_amplitudes(TWO_PI * rev[sel], e[sel], n_harmonics) * 1e6
        out.append(RevolutionError(int(r), n, pv, rms, mean, tuple(float(h) for h in harm)))
    return out


def form_error(
    revolutions, actual_m, reference_m, *, score_revs=None, n_harmonics: int = 8, min_samples: int = 8
) -> dict:
    """The ``form_error`` figures of a record: ``per_revolution`` (list of dicts) and, over the
    scored revolutions (``score_revs``: revolution numbers to score, e.g. ``range(5, 25)``; None =
    every whole one), ``pv_um``, ``rms_um``, ``mean_um``, ``worst_rev_pv_um``, ``harmonics_um`` and
    ``scored_revs``. JSON-ready (floats and lists)."""
    rev, e = _check(revolutions, actual_m, reference_m)
    revs = per_revolution(rev, e, np.zeros_like(e), n_harmonics=n_harmonics, min_samples=min_samples)
    whole = [r.rev for r in revs]
    if score_revs is None:
        scored = whole
    else:
        want = {int(r) for r in score_revs}
        missing = sorted(want - set(whole))
        if missing:
            raise ValueError(
                f"score_revs: revolution(s) {missing[:5]} not whole in the record "
                f"(whole: {whole[0] if whole else '-'} .. {whole[-1] if whole else '-'})"
            )
        scored = sorted(want)
    result: dict = {
        "per_revolution": [asdict(r) | {"harmonics_um": list(r.harmonics_um)} for r in revs],
        "scored_revs": list(scored),
    }
    if not scored:
        result.update(
            pv_um=math.nan,
            rms_um=math.nan,
            mean_um=math.nan,
            worst_rev_pv_um=math.nan,
            harmonics_um=[math.nan] * n_harmonics,
        )
        return result
    sel = np.isin(np.floor(rev).astype(np.int64), scored)
    pv, rms, mean = _figures(e[sel])
    harm = harmonic_amplitudes(TWO_PI * rev[sel], e[sel], n_harmonics) * 1e6
    by_rev = {r.rev: r for r in revs}
    result.update(
        pv_um=pv,
        rms_um=rms,
        mean_um=mean,
        worst_rev_pv_um=max(by_rev[r].pv_um for r in scored),
        harmonics_um=[float(h) for h in harm],
    )
    return result


def _check(revolutions, actual_m, reference_m) -> tuple[np.ndarray, np.ndarray]:
    rev = np.asarray(revolutions, dtype=float).ravel()
    act = np.asarray(actual_m, dtype=float).ravel()
    ref = np.asarray(reference_m, dtype=float).ravel()
    if not rev.size == act.size == ref.size:
        raise ValueError(
            f"revolutions, actual_m, reference_m: lengths differ ({rev.size}, {act.size}, {ref.size})"
        )
    ok = np.isfinite(rev) & np.isfinite(act) & np.isfinite(ref)
    return rev[ok], act[ok] - ref[ok]
