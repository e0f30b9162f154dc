"""Angle-indexed tool profiles: the depth the tool must be at, as a function of the spindle angle θ
(and, for a free-form surface, of the carriage position z).

* :class:`HarmonicProfile`: ``r(θ) = offset + Σ a_n cos(nθ + φ_n)`` — an oval is the 2nd harmonic,
  a three-lobe cam the 3rd (:meth:`HarmonicProfile.lobed`).
* :class:`TableProfile`: a table angle → depth, interpolated by a periodic cubic spline (C², exact at
  the nodes).
* :class:`SurfaceProfile`: ``r(θ, z)`` from a grid (rows at z, columns at θ): a periodic cubic
  spline in θ per row, linear in z between rows; with the carriage feed per revolution
  ``z = z0_m + feed_per_rev_m × revolutions``.

Each knows bounds of its depth and of its slopes (exact where the form allows, else safely
conservative), so a caller checks stroke and slew *before motion*: the tool's speed is
``|∂r/∂θ| 2π f + |∂r/∂z| feed f`` at spindle speed f, and :meth:`Profile.max_feasible_speed_hz`
names the speed up to which a slew limit holds. :func:`feasibility_cause` is that check as a one-line
reason (or None).

SI inside (metres, radians, rev/s); limits from the supervisor's configuration come in µm as named.
Pure: no I/O, no clocks.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.interpolate import CubicSpline

TWO_PI = 2.0 * math.pi


class ProfileError(ValueError):
    """A profile's definition is invalid; the message names the argument and the bound."""


class Profile:
    """The interface every angle-indexed profile has."""

    #: carriage feed per revolution (m); 0 for a profile of θ only
    feed_per_rev_m: float = 0.0

    def depth_m(self, theta_rad, z_m=0.0) -> np.ndarray:
        """Depth at angle(s) ``theta_rad`` (any real: periodic) and carriage position(s) ``z_m``."""
        raise NotImplementedError

    def slope_m_per_rad(self, theta_rad, z_m=0.0) -> np.ndarray:
        """∂r/∂θ at the same points."""
        raise NotImplementedError

    def depth_bounds_m(self) -> tuple[float, float]:
        """(min, max) of the depth over the whole profile."""
        raise NotImplementedError

    def max_slope_m_per_rad(self) -> float:
        """Bound on |∂r/∂θ|."""
        raise NotImplementedError

    def max_slope_z(self) -> float:
        """Bound on |∂r/∂z| (metres per metre); 0 for a profile of θ only."""
        return 0.0

    def z_m(self, revolutions) -> np.ndarray:
        """Carriage position at the given (unwrapped) spindle revolutions."""
        return np.zeros_like(np.asarray(revolutions, dtype=float))

    def at_revolutions(self, revolutions) -> np.ndarray:
        """Depth at unwrapped revolutions (angle / 2π), z from the feed: the reference at the
        estimator's predicted angles (``AngleEstimator.predict_ticks(...) / 2π``)."""
        rev = np.asarray(revolutions, dtype=float)
        return self.depth_m(TWO_PI * rev, self.z_m(rev))

    def max_speed_m_per_s(self, speed_hz: float) -> float:
        """Bound on the tool's speed along the profile at spindle speed ``speed_hz``."""
        f = abs(speed_hz)
        return (TWO_PI * self.max_slope_m_per_rad() + self.feed_per_rev_m * self.max_slope_z()) * f

    def max_feasible_speed_hz(self, slew_limit_um_per_s: float) -> float:
        """The highest spindle speed (rev/s) at which the profile stays within the slew limit
        (inf for a flat profile)."""
        if not (math.isfinite(slew_limit_um_per_s) and slew_limit_um_per_s > 0):
            raise ProfileError(f"slew_limit_um_per_s must be > 0, got {slew_limit_um_per_s!r}")
        per_hz = self.max_speed_m_per_s(1.0)
        return math.inf if per_hz <= 0.0 else slew_limit_um_per_s * 1e-6 / per_hz


def feasibility_cause(
    profile: Profile,
    speed_hz: float,
    *,
    stroke_min_um: float,
    stroke_max_um: float,
    slew_limit_um_per_s: float,
    offset_um: float = 0.0,
) -> str | None:
    """Why ``profile`` (shifted by ``offset_um``, the depth of its zero in the stroke) cannot be cut
    at ``speed_hz``, or None. Stroke does not depend on the speed; slew does, and the message names
    the speed at which the profile becomes feasible."""
    lo, hi = profile.depth_bounds_m()
    lo_um, hi_um = lo * 1e6 + offset_um, hi * 1e6 + offset_um
    if lo_um < stroke_min_um or hi_um > stroke_max_um:
        return (
            f"profile depth {lo_um:.3g} .. {hi_um:.3g} um leaves the stroke "
            f"[{stroke_min_um:g}, {stroke_max_um:g}] um at any speed"
        )
    slew_um = profile.max_speed_m_per_s(speed_hz) * 1e6
    if slew_um > slew_limit_um_per_s:
        f = profile.max_feasible_speed_hz(slew_limit_um_per_s)
        return (
            f"profile needs {slew_um:.4g} um/s at {abs(speed_hz) * 60:.0f} rpm, above the slew "
            f"limit {slew_limit_um_per_s:g} um/s: feasible up to {f * 60:.0f} rpm ({f:.3g} Hz)"
        )
    return None


def _spline_bounds(spl: CubicSpline) -> tuple[float, float, float]:
    """(min, max, max |slope|) of a periodic cubic spline over its period: exact, from the values
    at the knots and at the roots of its first and second derivatives."""
    x = spl.x
    d1, d2 = spl.derivative(1), spl.derivative(2)
    xs = np.concatenate([x, d1.roots(extrapolate=False)])
    xs = xs[np.isfinite(xs)]
    vals = spl(xs)
    xs2 = np.concatenate([x, d2.roots(extrapolate=False)])  # |r'| peaks where r'' = 0 or at knots
    xs2 = xs2[np.isfinite(xs2)]
    slopes = np.abs(d1(xs2))
    eps = 1e-12 * float(np.abs(vals).max())  # rounding: a bound is never inside the truth
    return float(vals.min()) - eps, float(vals.max()) + eps, float(slopes.max()) * (1.0 + 1e-12)


def _periodic_spline(theta_rad, values, what: str) -> CubicSpline:
    th = np.asarray(theta_rad, dtype=float)
    y = np.asarray(values, dtype=float)
    if th.ndim != 1 or th.size < 3:
        raise ProfileError(f"{what}: angles must be a list of at least 3, got {th.size}")
    if y.shape[0] != th.size:
        raise ProfileError(f"{what}: {y.shape[0]} depths for {th.size} angles")
    if not (np.all(np.isfinite(th)) and np.all(np.isfinite(y))):
        raise ProfileError(f"{what}: angles and depths must be finite")
    if th[0] < 0.0 or th[-1] >= TWO_PI or np.any(np.diff(th) <= 0.0):
        raise ProfileError(
            f"{what}: angles must increase strictly within [0, 2π) rad, got {th[0]:.6g} .. {th[-1]:.6g}"
        )
    x = np.append(th, th[0] + TWO_PI)
    yy = np.concatenate([y, y[:1]], axis=0)
    return CubicSpline(x, yy, bc_type="periodic", axis=0)


class HarmonicProfile(Profile):
    """``HarmonicProfile([(n, amplitude_m, phase_rad), ...], offset_m=0)``:
    ``r(θ) = offset + Σ a_n cos(nθ + φ_n)``, n = 1, 2, … per revolution."""

    def __init__(self, harmonics, offset_m: float = 0.0):
        terms = []
        for i, h in enumerate(harmonics):
            try:
                n, a, ph = h
            except (TypeError, ValueError):
                raise ProfileError(
                    f"harmonics[{i}]: must be (order, amplitude_m, phase_rad), got {h!r}"
                ) from None
            if (
                isinstance(n, bool)
                or not isinstance(n, (int, np.integer))
                and not (isinstance(n, float) and n.is_integer())
                or int(n) < 1
                or int(n) > 1000
            ):
                raise ProfileError(f"harmonics[{i}].order: must be an integer in [1, 1000], got {n!r}")
            for name, v in (("amplitude_m", a), ("phase_rad", ph)):
                if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                    raise ProfileError(f"harmonics[{i}].{name}: must be a finite number, got {v!r}")
            terms.append((int(n), float(a), float(ph)))
        if not terms:
            raise ProfileError("harmonics: must have at least one term")
        if not math.isfinite(offset_m):
            raise ProfileError(f"offset_m: must be finite, got {offset_m!r}")
        self.terms = tuple(terms)
        self.offset_m = float(offset_m)
        self._n = np.array([t[0] for t in terms], dtype=float)
        self._a = np.array([t[1] for t in terms])
        self._ph = np.array([t[2] for t in terms])

    @classmethod
    def lobed(cls, pv_m: float, lobes: int, *, offset_m: float = 0.0, phase_rad: float = 0.0):
        """``lobes`` lobes of peak-to-valley ``pv_m`` per revolution (2: an oval; 3: a three-lobe cam)."""
        if not (math.isfinite(pv_m) and pv_m >= 0.0):
            raise ProfileError(f"pv_m: must be >= 0, got {pv_m!r}")
        return cls([(lobes, 0.5 * pv_m, phase_rad)], offset_m)

    def _eval(self, theta, d: int) -> np.ndarray:
        th = np.asarray(theta, dtype=float)[..., None]
        arg = self._n * th + self._ph
        if d == 0:
            return self.offset_m + (self._a * np.cos(arg)).sum(-1)
        return (-self._a * self._n * np.sin(arg)).sum(-1)

    def depth_m(self, theta_rad, z_m=0.0) -> np.ndarray:
        return self._eval(theta_rad, 0)

    def slope_m_per_rad(self, theta_rad, z_m=0.0) -> np.ndarray:
        return self._eval(theta_rad, 1)

    def _grid(self, d: int) -> tuple[float, float]:
        """(min, max) of the d-th derivative: exact for one harmonic, else a dense grid widened by
        ½ max|f''| (π/N)² (an extremum has zero slope and lies within π/N of a grid point), so
        never inside the true range; clipped to the triangle bound."""
        w = np.abs(self._a) * self._n**d
        if len(self.terms) == 1:
            c = self.offset_m if d == 0 else 0.0
            return c - float(w[0]), c + float(w[0])
        n_grid = int(min(1 << 16, max(4096, 64 * self._n.max())))
        v = self._eval(np.arange(n_grid) * (TWO_PI / n_grid), d)
        pad = 0.5 * float((np.abs(self._a) * self._n ** (d + 2)).sum()) * (math.pi / n_grid) ** 2
        c = self.offset_m if d == 0 else 0.0
        tri = float(w.sum())
        return max(float(v.min()) - pad, c - tri), min(float(v.max()) + pad, c + tri)

    def depth_bounds_m(self) -> tuple[float, float]:
        return self._grid(0)

    def max_slope_m_per_rad(self) -> float:
        lo, hi = self._grid(1)
        return max(-lo, hi)


class TableProfile(Profile):
    """``TableProfile(angles_rad, depths_m)``: one revolution's depth at the given angles
    (strictly increasing in [0, 2π)), a periodic cubic spline between them."""

    def __init__(self, angles_rad, depths_m):
        self._spl = _periodic_spline(angles_rad, depths_m, "table")
        self._lo, self._hi, self._slope = _spline_bounds(self._spl)

    def depth_m(self, theta_rad, z_m=0.0) -> np.ndarray:
        return self._spl(np.mod(theta_rad, TWO_PI))

    def slope_m_per_rad(self, theta_rad, z_m=0.0) -> np.ndarray:
        return self._spl(np.mod(theta_rad, TWO_PI), 1)

    def depth_bounds_m(self) -> tuple[float, float]:
        return self._lo, self._hi

    def max_slope_m_per_rad(self) -> float:
        return self._slope


@dataclass(frozen=True)
class _Row:
    lo: float
    hi: float
    slope: float


class SurfaceProfile(Profile):
    """``SurfaceProfile(angles_rad, z_grid_m, depths_m, feed_per_rev_m, z0_m=None)``: ``depths_m``
    is ``len(z_grid_m) × len(angles_rad)``; beyond the grid's z range the edge row holds."""

    def __init__(self, angles_rad, z_grid_m, depths_m, feed_per_rev_m: float, z0_m: float | None = None):
        z = np.asarray(z_grid_m, dtype=float)
        r = np.asarray(depths_m, dtype=float)
        if z.ndim != 1 or z.size < 2 or not np.all(np.isfinite(z)) or np.any(np.diff(z) <= 0.0):
            raise ProfileError("z_grid_m: must be at least 2 finite positions, strictly increasing")
        if r.ndim != 2 or r.shape[0] != z.size:
            raise ProfileError(
                f"depths_m: must be {z.size} rows (one per z) of one depth per angle, got shape {r.shape}"
            )
        if not (math.isfinite(feed_per_rev_m) and feed_per_rev_m >= 0.0):
            raise ProfileError(f"feed_per_rev_m: must be >= 0, got {feed_per_rev_m!r}")
        self._spl = _periodic_spline(angles_rad, r.T, "surface")  # rows in θ, one column per z
        self.z_grid_m = z
        self.feed_per_rev_m = float(feed_per_rev_m)
        self.z0_m = float(z[0] if z0_m is None else z0_m)
        rows = [_spline_bounds(_periodic_spline(angles_rad, r[j], "surface")) for j in range(z.size)]
        self._lo = min(b[0] for b in rows)  # linear in z: the extremes lie on the rows
        self._hi = max(b[1] for b in rows)
        self._slope = max(b[2] for b in rows)
        dz = np.diff(z)
        diffs = [
            _spline_bounds(_periodic_spline(angles_rad, (r[j + 1] - r[j]) / dz[j], "surface"))
            for j in range(z.size - 1)
        ]
        self._slope_z = max(max(-b[0], b[1]) for b in diffs)

    def revolutions_span(self) -> float:
        """Revolutions from z0_m to the grid's end at the feed (inf without feed)."""
        if self.feed_per_rev_m == 0.0:
            return math.inf
        return (self.z_grid_m[-1] - self.z0_m) / self.feed_per_rev_m

    def z_m(self, revolutions) -> np.ndarray:
        return self.z0_m + self.feed_per_rev_m * np.asarray(revolutions, dtype=float)

    def _rows(self, theta_rad, d: int) -> np.ndarray:
        return self._spl(np.mod(theta_rad, TWO_PI), d)  # shape (..., nz)

    def _blend(self, vals: np.ndarray, z_m) -> np.ndarray:
        z = np.clip(np.asarray(z_m, dtype=float), self.z_grid_m[0], self.z_grid_m[-1])
        z = np.broadcast_to(z, vals.shape[:-1])
        j = np.clip(np.searchsorted(self.z_grid_m, z, side="right") - 1, 0, self.z_grid_m.size - 2)
        z0, z1 = self.z_grid_m[j], self.z_grid_m[j + 1]
        w = (z - z0) / (z1 - z0)
        a = np.take_along_axis(vals, j[..., None], -1)[..., 0]
        b = np.take_along_axis(vals, (j + 1)[..., None], -1)[..., 0]
        return a + w * (b - a)

    def depth_m(self, theta_rad, z_m=0.0) -> np.ndarray:
        th = np.asarray(theta_rad, dtype=float)
        shape = np.broadcast(th, np.asarray(z_m, dtype=float)).shape
        return self._blend(self._rows(np.broadcast_to(th, shape), 0), z_m)

    def slope_m_per_rad(self, theta_rad, z_m=0.0) -> np.ndarray:
        th = np.asarray(theta_rad, dtype=float)
        shape = np.broadcast(th, np.asarray(z_m, dtype=float)).shape
        return self._blend(self._rows(np.broadcast_to(th, shape), 1), z_m)

    def depth_bounds_m(self) -> tuple[float, float]:
        return self._lo, self._hi

    def max_slope_m_per_rad(self) -> float:
        return self._slope

    def max_slope_z(self) -> float:
        return self._slope_z
