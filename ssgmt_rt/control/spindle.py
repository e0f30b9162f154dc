"""The spindle angle the controller uses: latency-compensated prediction and spindle supervision.

An encoder reading is a count latched some time before the loop sees it (``Sample.spindle_latch_t_s``
or the rig's known latency). :class:`AngleEstimator` unwraps the readings across revolutions,
fits the last ``window`` of them (angle against latch time; a line or a parabola) and predicts the
angle at any later time, so an angle-indexed reference has its value at the next ticks (the
FxNLMS preview and the sensing delay want future samples). Fitting many floor-quantised counts
recovers the angle to a fraction of a count: at 1 500 rpm with 16 384 counts and 1 ms latency the
prediction is within 0.02° of the true angle (tests/unit/control/test_control_spindle.py), where the raw
reading is 9° behind.

It also watches the spindle. Encoder loss (no angle, no index pulse for ``index_timeout_revs``
revolutions, a reading ``jump_counts`` away from the prediction, an index count that jumps) is
latched by ``update`` as a one-line cause (:attr:`AngleEstimator.fault`) until
:meth:`AngleEstimator.reset`; :meth:`AngleEstimator.check` adds a stopped (|speed| below
``min_speed_hz``) or reversed (against ``direction``) spindle, for a caller that is tracking.

Pure: times are arguments (rig time, seconds), no clock, no I/O.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from ssgmt_rt.config import ConfigError, bounds

TWO_PI = 2.0 * math.pi


@dataclass(frozen=True)
class AngleEstimatorParams:
    """The estimator and the spindle supervision (a ``spindle`` section where a caller configures it)."""

    counts_per_rev: int = field(
        default=16384,
        metadata=bounds(
            ge=4, le=1 << 24, doc="encoder counts per revolution (Capabilities.spindle_counts_per_rev)"
        ),
    )
    window: int = field(default=32, metadata=bounds(ge=3, le=1024, doc="readings in the fit"))
    order: int = field(
        default=2,
        metadata=bounds(choices=(1, 2), doc="1: constant speed over the window; 2: constant acceleration"),
    )
    min_speed_hz: float = field(
        default=0.5, metadata=bounds(ge=0, doc="below this |speed| (rev/s) the spindle counts as stopped")
    )
    direction: int = field(
        default=1,
        metadata=bounds(choices=(1, -1), doc="the expected sense of rotation (the sign of the speed)"),
    )
    index_timeout_revs: float = field(
        default=1.5,
        metadata=bounds(gt=1, le=100, doc="no index pulse over this many revolutions is an encoder loss"),
    )
    jump_counts: int = field(
        default=64,
        metadata=bounds(ge=1, doc="a reading this many counts from the prediction is an encoder jump"),
    )

    def validate(self) -> None:
        if self.window < self.order + 2:
            raise ConfigError("window", f"must be >= order + 2 = {self.order + 2}, got {self.window}")


def wrap_pi(a: float) -> float:
    """``a`` wrapped into [-π, π)."""
    return (a + math.pi) % TWO_PI - math.pi


def speed_cause(speed_hz: float, min_speed_hz: float, direction: int = 1) -> str | None:
    """Why a spindle at ``speed_hz`` (rev/s, signed) cannot be tracked, or None."""
    if not math.isfinite(speed_hz):
        return f"spindle: speed not available ({speed_hz!r})"
    if speed_hz * direction < -min_speed_hz:
        sense = "forward" if direction > 0 else "reverse"
        return f"spindle reversed: speed {speed_hz:.3g} rev/s, expected {sense} rotation"
    if abs(speed_hz) < min_speed_hz:
        return f"spindle stopped: speed {speed_hz:.3g} rev/s below min_speed_hz {min_speed_hz:g}"
    return None


class AngleEstimator:
    """``AngleEstimator(params)``; per sample ``update(latch_t_s, angle_rad, revs)``, then
    ``predict(t_s)`` / ``predict_ticks(t0_s, period_s, n)`` (unwrapped radians) and ``fault``."""

    def __init__(self, params: AngleEstimatorParams | None = None):
        self.p = AngleEstimatorParams() if params is None else params
        self.q_rad = TWO_PI / self.p.counts_per_rev
        self.reset()

    def reset(self) -> None:
        """Forget the readings and the latched fault (after the spindle runs again)."""
        self._t: deque[float] = deque(maxlen=self.p.window)
        self._th: deque[float] = deque(maxlen=self.p.window)
        self._coef: np.ndarray | None = None  # fit in (t - t_ref, theta - theta_ref)
        self._coef_l: list[float] = []
        self._dt, self._even = math.nan, 0
        self._pinv: np.ndarray | None = None
        self._pinv_dt = math.nan
        self._t_ref = 0.0
        self._th_ref = 0.0
        self._revs: int | None = None
        self._th_at_index = 0.0
        self.fault: str | None = None
        self.last_residual_counts = 0.0

    # -- readings -----------------------------------------------------------------------------------
    @property
    def ready(self) -> bool:
        """Enough readings for a fit of the configured order over the full window."""
        return len(self._t) >= self.p.window

    def update(self, latch_t_s: float, angle_rad: float, revs: int | None = None) -> float:
        """Add one reading (the angle from the index, [0, 2π), floor-quantised; the index count).
        Returns the unwrapped angle it was taken as (NaN if refused); a refused reading latches
        ``fault``."""
        if not (math.isfinite(angle_rad) and math.isfinite(latch_t_s)):
            self._latch(f"spindle encoder: no angle (angle {angle_rad!r}, latch time {latch_t_s!r})")
            return math.nan
        if self._t and latch_t_s <= self._t[-1]:
            return self._th[-1]  # a repeated (stale) reading: nothing new
        meas = angle_rad + 0.5 * self.q_rad  # the middle of the count the floor gave
        if self._t:
            guess = self.predict(latch_t_s)
            theta = guess + wrap_pi(meas - guess)
            if self.ready:
                res = (theta - guess) / self.q_rad
                self.last_residual_counts = res
                if abs(res) > self.p.jump_counts:
                    self._latch(
                        f"spindle encoder: reading {res:+.0f} counts from the prediction "
                        f"(limit jump_counts {self.p.jump_counts})"
                    )
                    return math.nan
        else:
            theta = meas + (TWO_PI * revs if revs is not None else 0.0)
        self._t.append(float(latch_t_s))
        self._th.append(theta)
        self._fit()
        self._check_index(theta, revs)
        return theta

    def check(self) -> str | None:
        """While the tool tracks the spindle: why it must stop (the latched encoder fault, a
        stopped or reversed spindle, too few readings yet), or None."""
        if self.fault is not None:
            return self.fault
        if not self.ready:
            return f"spindle: angle estimate not ready ({len(self._t)} of window {self.p.window} readings)"
        return speed_cause(self.speed_hz, self.p.min_speed_hz, self.p.direction)

    def _check_index(self, theta: float, revs: int | None) -> None:
        if revs is None:
            return
        if self._revs is None or revs != self._revs:
            if (
                self._revs is not None
                and abs(revs - self._revs) > 1 + abs(theta - self._th_at_index) / TWO_PI
            ):
                self._latch(f"spindle encoder: index count jumped from {self._revs} to {revs}")
            self._revs = revs
            self._th_at_index = theta
            return
        travel = abs(theta - self._th_at_index) / TWO_PI
        if travel > self.p.index_timeout_revs:
            self._latch(
                f"spindle encoder: no index pulse for {travel:.2f} revolutions "
                f"(limit index_timeout_revs {self.p.index_timeout_revs:g})"
            )

    def _latch(self, cause: str) -> None:
        if self.fault is None:
            self.fault = cause

    def _fit(self) -> None:
        n = len(self._t)
        self._t_ref, self._th_ref = self._t[-1], self._th[-1]
        if n >= 2:  # the readings are evenly spaced if each step equals the one before
            dt = self._t[-1] - self._t[-2]
            self._even = self._even + 1 if abs(dt - self._dt) <= 1e-6 * dt else 1
            self._dt = dt
        if n < 2:
            self._coef = None
            return
        y = np.fromiter(self._th, float, n) - self._th_ref
        if n == self.p.window and self._even >= n - 1:
            if not abs(self._pinv_dt - self._dt) <= 1e-6 * self._dt:  # evenly spaced: a fixed matrix
                self._pinv = self._solver(-self._dt * np.arange(n - 1, -1, -1.0), self.p.order)
                self._pinv_dt = self._dt
            assert self._pinv is not None
            self._coef = self._pinv @ y
            self._coef_l = self._coef.tolist()
            return
        t = np.fromiter(self._t, float, n) - self._t_ref
        self._coef = self._solver(t, min(self.p.order, n - 1)) @ y
        self._coef_l = self._coef.tolist()

    @staticmethod
    def _solver(t: np.ndarray, order: int) -> np.ndarray:
        """The least-squares matrix taking the angles at times ``t`` (the last 0) to the
        polynomial's coefficients in seconds, highest power first."""
        scale = -t[0] if t[0] < 0 else 1.0  # fit in t / span for conditioning
        pinv = np.linalg.pinv(np.vander(t / scale, order + 1))
        return pinv / (scale ** np.arange(order, -1, -1))[:, None]

    # -- predictions --------------------------------------------------------------------------------
    def predict(self, t_s: float) -> float:
        """The unwrapped angle (rad) at rig time ``t_s``."""
        if self._coef is None:
            if not self._th:
                return math.nan
            return self._th[-1]
        d, acc = t_s - self._t_ref, 0.0
        for c in self._coef_l:  # Horner, highest power first (plain floats: per-tick calls)
            acc = acc * d + c
        return self._th_ref + acc

    def predict_ticks(self, t0_s: float, period_s: float, n: int) -> np.ndarray:
        """The unwrapped angles at ``t0_s + k period_s``, k = 0 … n-1 (the next ticks' references)."""
        if self._coef is None:
            return np.full(n, self.predict(t0_s))
        dt = t0_s - self._t_ref + period_s * np.arange(n)
        return self._th_ref + np.polyval(self._coef, dt)

    def predict_array(self, t_s) -> np.ndarray:
        """The unwrapped angles (rad) at rig times ``t_s`` (any shape)."""
        t = np.asarray(t_s, dtype=float)
        if self._coef is None:
            return np.full(t.shape, self.predict(0.0))
        return self._th_ref + np.polyval(self._coef, t - self._t_ref)

    @property
    def speed_hz(self) -> float:
        """The fitted speed at the latest reading (rev/s, signed); NaN before two readings."""
        if self._coef is None:
            return math.nan
        return float(self._coef[-2]) / TWO_PI

    def revolutions(self, t_s: float) -> float:
        """The predicted angle at ``t_s`` in revolutions (unwrapped)."""
        return self.predict(t_s) / TWO_PI
