"""Angle-indexed trajectories: the desired depth as a function of the spindle angle, not of time.

Three kinds (``trajectory_from_config``): ``profile`` (Fourier harmonics per revolution; ``lobes`` +
``pv_um`` for an oval or a cam), ``profile_table`` (angle → depth, a periodic cubic spline) and
``surface`` (``r(θ, z)`` on a grid, ``z`` from the carriage feed per revolution). Depths in µm about
``offset_um``, the depth of the profile's middle in the controller's coordinate.

A :class:`SpindleTrajectory` is a control-core Trajectory whose ``value_um(τ)`` comes from an
:class:`~ssgmt_rt.control.spindle.AngleEstimator`: the supervisor feeds it each Sample's encoder
reading (:meth:`SpindleTrajectory.feed`) and the reference at any tick — now, the FxNLMS preview,
the sensing delay — is the profile at the angle predicted for that tick. It starts at the
profile's middle and fades the profile in over ``lead_in_revs`` revolutions (a raised cosine), so the
supervisor's smooth move onto it needs no angle. With ``learning`` an angle-indexed repetitive
feedforward (:mod:`ssgmt_rt.control.repetitive`) learns the error that repeats every revolution
from the self-sensed position (:meth:`SpindleTrajectory.learn`).

Bounds before motion depend on the spindle speed: :meth:`SpindleTrajectory.prepare` takes the speed
(plus ``speed_margin``) and the limits, and refuses a profile that does not fit, naming the speed
at which it would. Pure: times are arguments, no I/O.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from ssgmt_rt.config import ConfigError, load_section
from ssgmt_rt.control.angle_kinds import ANGLE_KIND_CONFIGS
from ssgmt_rt.control.profiles import HarmonicProfile, Profile, ProfileError, SurfaceProfile, TableProfile
from ssgmt_rt.control.repetitive import RepetitiveLearner, RepetitiveParams
from ssgmt_rt.control.spindle import AngleEstimator, AngleEstimatorParams, speed_cause
from ssgmt_rt.control.trajectory import Trajectory

TWO_PI = 2.0 * math.pi
#: the supervisor's fault classes for a spindle that cannot be followed
SPINDLE_FAULT_CLASSES = {
    "spindle.stopped": "the spindle stopped (|speed| below min_speed_hz) while the tool tracked its angle",
    "spindle.reversed": "the spindle turned against the expected direction while the tool tracked its angle",
    "spindle.encoder": "the spindle encoder was lost: no angle, no index pulse, or a jump in its counts",
}


class SpindleError(ValueError):
    """An angle-indexed trajectory cannot be cut (no spindle, infeasible at the speed)."""


def spindle_fault_cause(cause: str) -> str:
    """An estimator's one-line cause as ``spindle.<class>: detail`` (the supervisor latches it)."""
    for head, cls in (
        ("spindle stopped: ", "spindle.stopped"),
        ("spindle reversed: ", "spindle.reversed"),
        ("spindle encoder: ", "spindle.encoder"),
    ):
        if cause.startswith(head):
            return f"{cls}: {cause[len(head) :]}"
    if cause.startswith("spindle: "):
        return f"spindle.encoder: {cause[len('spindle: ') :]}"
    return f"spindle.encoder: {cause}"


def spindle_not_running(sample: Any, min_speed_hz: float = 0.5, direction: int = 1) -> bool:
    """The reset condition of a spindle fault: True while a sample shows no usable spindle
    (no angle, or a speed stopped or reversed)."""
    a = sample.spindle_angle_rad
    if not (isinstance(a, float) and math.isfinite(a)):
        return True
    return speed_cause(float(sample.spindle_speed_hz), min_speed_hz, direction) is not None


# ------------------------------------------------------------------------------------------------
# The trajectory
# ------------------------------------------------------------------------------------------------


class SpindleTrajectory(Trajectory):
    """``SpindleTrajectory(profile, offset_um, kind, spec, ...)``; see the module docstring."""

    analytic = True
    angle_indexed = True
    range_note = "the profile's bounds with the learned correction's"
    slew_note = "at the checked spindle speed, with the lead-in and the learned correction"

    def __init__(
        self,
        profile: Profile,
        offset_um: float,
        kind: str = "profile",
        spec: Mapping[str, Any] | None = None,
        *,
        lead_in_revs: float = 2.0,
        speed_margin: float = 0.1,
        learning: RepetitiveParams | None = None,
        estimator: AngleEstimatorParams | None = None,
    ):
        super().__init__(spec or {"kind": kind})
        self.kind = kind
        self.profile = profile
        self.offset_um = float(offset_um)
        lo, hi = profile.depth_bounds_m()
        self._lo_um, self._hi_um = lo * 1e6, hi * 1e6
        self._mid_um = 0.5 * (self._lo_um + self._hi_um)
        self.lead_in_revs = float(lead_in_revs)
        self.speed_margin = float(speed_margin)
        self.learning = learning if learning is not None else RepetitiveParams(enabled=False)
        self.estimator_params = estimator or AngleEstimatorParams()
        self.learner = RepetitiveLearner(self.learning)
        # harmonics: the depth about the middle at one angle in plain floats (the per-tick path)
        self._terms = (
            [(float(n), a * 1e6, ph) for n, a, ph in profile.terms]
            if isinstance(profile, HarmonicProfile)
            else None
        )
        self._c_um = profile.offset_m * 1e6 - self._mid_um if isinstance(profile, HarmonicProfile) else 0.0
        self.speed_hz = math.nan  # the speed it was checked for (prepare)
        self.origin_s = 0.0  # loop time of the trajectory's time 0 (bind)
        self.delay_s = 0.0  # the controller's sensing delay (what learn aligns the error by)
        self.period_s = 1e-3
        self._reset_run()

    # -- before motion ------------------------------------------------------------------------------
    def prepare(
        self,
        speed_hz: float,
        *,
        counts_per_rev: int,
        stroke_um: tuple[float, float],
        slew_limit_um_per_s: float,
        period_s: float,
    ) -> None:
        """Check the trajectory at ``speed_hz`` (the spindle now; ``speed_margin`` above it is
        allowed for) against the stroke and the slew limit; SpindleError naming the speed limit."""
        if not (isinstance(speed_hz, float) and math.isfinite(speed_hz)):
            raise SpindleError(f"{self.kind}: the spindle speed is not known ({speed_hz!r}): is it running?")
        p = self.estimator_params
        why = speed_cause(speed_hz, p.min_speed_hz, p.direction)
        if why is not None:
            raise SpindleError(f"{self.kind}: {why}")
        self.estimator_params = AngleEstimatorParams(**{**p.__dict__, "counts_per_rev": int(counts_per_rev)})
        self.period_s = float(period_s)
        self.speed_hz = abs(float(speed_hz))
        lo, hi = stroke_um
        c_max = self.learner.max_um
        vlo, vhi = self.offset_um + self._lo_um - self._mid_um, self.offset_um + self._hi_um - self._mid_um
        if vlo - c_max < lo - 1e-9 or vhi + c_max > hi + 1e-9:
            raise SpindleError(
                f"{self.kind}: the profile spans {vlo:.4g}..{vhi:.4g} um (offset_um {self.offset_um:g}, "
                f"learned correction ±{c_max:g} um), outside the stroke [{lo:g}, {hi:g}] um at any speed"
            )
        f_check = self.speed_hz * (1.0 + self.speed_margin)
        per_hz = self._slew_per_hz(0.0)  # µm/s per rev/s without the learning's share
        budget = 0.95 * slew_limit_um_per_s - per_hz * f_check
        if budget <= 0.0 or not math.isfinite(per_hz):
            f_ok = 0.95 * slew_limit_um_per_s / per_hz / (1.0 + self.speed_margin)
            raise SpindleError(
                f"{self.kind}: needs {per_hz * f_check:.4g} um/s at {f_check * 60:.0f} rpm (the spindle's "
                f"{self.speed_hz * 60:.0f} rpm + {100 * self.speed_margin:g} %), above the slew limit "
                f"{slew_limit_um_per_s:g} um/s: feasible up to {f_ok * 60:.0f} rpm ({f_ok:.3g} rev/s)"
            )
        # the learning gets the slew budget that is left (its slope bound at the checked speed)
        self.learner = RepetitiveLearner(self.learning, budget / (TWO_PI * f_check))
        self._reset_run()

    def _slew_per_hz(self, c_slope_um_per_rad: float) -> float:
        """Bound on |dvalue/dt| per rev/s of spindle speed: the profile, the lead-in's fade of the
        profile's swing and of the correction, and the correction's own slope."""
        prof = self.profile.max_speed_m_per_s(1.0) * 1e6  # |∂r/∂θ| 2π + |∂r/∂z| feed
        swing = max(self._hi_um - self._mid_um, self._mid_um - self._lo_um) + self.learner.max_um
        fade = (math.pi / 2.0) * swing / self.lead_in_revs  # peak w' × swing, w' per revolution
        return prof + fade + TWO_PI * c_slope_um_per_rad

    @property
    def checked_speed_hz(self) -> float:
        return self.speed_hz * (1.0 + self.speed_margin)

    def range_um(self, horizon_s: float) -> tuple[float, float]:
        c = self.learner.max_um
        return (
            self.offset_um + self._lo_um - self._mid_um - c,
            self.offset_um + self._hi_um - self._mid_um + c,
        )

    def max_slew_um_per_s(self, horizon_s: float) -> float:
        if not math.isfinite(self.speed_hz):
            return math.inf  # not prepared: refused
        return self._slew_per_hz(self.learner.slope_bound_um_per_rad) * self.checked_speed_hz

    @property
    def operating_point_um(self) -> float:
        return self.offset_um

    # -- at run time -----------------------------------------------------------------------------------
    def _reset_run(self) -> None:
        self.estimator = AngleEstimator(self.estimator_params)
        self.fed = 0
        self.fade_t0_s: float | None = None
        self.fade_s = math.inf
        self.rev0 = 0.0
        self.last_revs = math.nan  # the angle used at the last tick (revolutions, unwrapped)
        self.learner.reset()

    def bind(self, origin_s: float, delay_s: float = 0.0) -> None:
        """The loop time of the trajectory's time 0 (the end of the supervisor's move onto it) and
        the controller's sensing delay."""
        self.origin_s = float(origin_s)
        self.delay_s = float(delay_s)

    def feed(self, t_s: float, sample: Any) -> str | None:
        """This tick's encoder reading (loop time ``t_s``); returns why the spindle cannot be
        followed (``spindle.<class>: ...``), or None. The latch time is taken into loop time by
        the sample's own latency (rig time of the sample − rig time of the latch)."""
        lat = sample.t_s - sample.spindle_latch_t_s
        est = self.estimator
        est.update(t_s - lat, sample.spindle_angle_rad, int(sample.spindle_revs))
        self.fed += 1
        if est.ready:
            if self.fade_t0_s is None and t_s >= self.origin_s:
                self.fade_t0_s = t_s
                f = abs(est.speed_hz)
                self.fade_s = self.lead_in_revs / f if f > 0 else math.inf
                self.rev0 = est.revolutions(t_s)
            why = est.check()
        else:
            why = est.fault if (est.fault or self.fed <= 4 * est.p.window) else est.check()
        self.last_revs = est.revolutions(t_s)
        return None if why is None else spindle_fault_cause(why)

    def _weight(self, t) -> np.ndarray:
        if self.fade_t0_s is None:
            return np.zeros_like(t)
        x = np.clip((t - self.fade_t0_s) / self.fade_s, 0.0, 1.0)
        return 0.5 * (1.0 - np.cos(np.pi * x))

    def _depth_um(self, rev: np.ndarray) -> np.ndarray:
        """The profile's depth about its middle at unwrapped revolutions ``rev``."""
        p = self.profile
        return p.depth_m(TWO_PI * rev, p.z_m(rev - self.rev0)) * 1e6 - self._mid_um

    def values_um(self, t_s) -> np.ndarray:
        t = np.asarray(t_s, dtype=float) + self.origin_s
        w = self._weight(t)
        if self.fade_t0_s is None or not np.any(w):
            return np.full(t.shape, self.offset_um)
        rev = self.estimator.predict_array(t) / TWO_PI
        d = self._depth_um(rev)
        if self.learning.enabled:
            d = d + self.learner.correction_um(TWO_PI * rev)
        return self.offset_um + w * d

    def value_um(self, t_s: float) -> float:
        t = t_s + self.origin_s
        t0 = self.fade_t0_s
        if t0 is None or t <= t0:
            return self.offset_um
        x = (t - t0) / self.fade_s
        w = 1.0 if x >= 1.0 else 0.5 * (1.0 - math.cos(math.pi * x))
        th = self.estimator.predict(t)
        d = self._depth_at(th)
        if self.learning.enabled:
            d += self.learner.correction_at(th)
        return self.offset_um + w * d

    def _depth_at(self, theta_rad: float) -> float:
        """The profile's depth about its middle at one (unwrapped) angle."""
        terms = self._terms
        if terms is None:
            return float(self._depth_um(np.asarray(theta_rad / TWO_PI)))
        acc = self._c_um
        for n, a, ph in terms:
            acc += a * math.cos(n * theta_rad + ph)
        return acc

    def reference_um(self, revolutions) -> np.ndarray:
        """The profile (no lead-in, no correction) at unwrapped ``revolutions``: what the part should
        be, for scoring against the true angle."""
        return self.offset_um + self._depth_um(np.asarray(revolutions, dtype=float))

    def learn(self, t_s: float, sensed_um: float) -> None:
        """This tick's self-sensed position: the error against the profile at the angle the sensed
        value belongs to (``delay_s`` ago) updates the learner, once the profile is faded in."""
        if not self.learning.enabled or self.fade_t0_s is None:
            return
        t = t_s - self.delay_s
        if t < self.fade_t0_s + self.fade_s or not math.isfinite(sensed_um):
            return
        est = self.estimator
        th = est.predict(t)
        e = self.offset_um + self._depth_at(th) - sensed_um
        self.learner.update(th, e, est.speed_hz, self.period_s)


# ------------------------------------------------------------------------------------------------
# Building from configuration
# ------------------------------------------------------------------------------------------------


MAX_GRID_POINTS = 100_000


def _need(c: Any, name: str, prefix: str) -> Any:
    v = getattr(c, name)
    if v is None:
        raise ConfigError(f"{prefix}.{name}", "is required (or give file)")
    return v


def angle_trajectory_from_config(
    kind: str, rest: Mapping[str, Any], prefix: str, spec: dict, base_dir: str | Path | None = None
) -> SpindleTrajectory:
    """Build an angle-indexed kind from its keys (``rest``: the mapping without ``kind``)."""
    rest = dict(rest)
    if isinstance(rest.get("file"), str):
        from ssgmt_rt.config import read_yaml

        path = Path(rest["file"]).expanduser()
        if base_dir is not None and not path.is_absolute():
            path = Path(base_dir) / path
        if not path.is_file():
            raise ConfigError(f"{prefix}.file", f"no such file: {path}")
        data = read_yaml(path)
        if not isinstance(data, Mapping):
            raise ConfigError(f"{prefix}.file", f"{path} must hold a mapping of the {kind} keys")
        data = {k: v for k, v in data.items() if k != "kind"}
        rest = {**data, **{k: v for k, v in rest.items() if k != "file"}}
    for name in ("depths_um", "angles_deg"):
        v = rest.get(name)
        if isinstance(v, list) and len(v) > MAX_GRID_POINTS:
            raise ConfigError(f"{prefix}.{name}", f"has {len(v)} entries, at most {MAX_GRID_POINTS}")
    c = load_section(ANGLE_KIND_CONFIGS[kind], rest, prefix)
    offset = _need(c, "offset_um", prefix)
    try:
        if kind == "profile":
            if c.harmonics is not None:
                if c.lobes is not None or c.pv_um is not None:
                    raise ConfigError(f"{prefix}.harmonics", "give harmonics or lobes and pv_um, not both")
                terms = []
                for i, h in enumerate(c.harmonics):
                    if len(h) != 3:
                        raise ConfigError(
                            f"{prefix}.harmonics[{i}]", f"must be [order, amplitude_um, phase_rad], got {h!r}"
                        )
                    terms.append((h[0], h[1] * 1e-6, h[2]))
                prof: Profile = HarmonicProfile(terms)
            else:
                lobes, pv = _need(c, "lobes", prefix), _need(c, "pv_um", prefix)
                prof = HarmonicProfile.lobed(pv * 1e-6, lobes, phase_rad=c.phase_rad)
        elif kind == "profile_table":
            ang, dep = _need(c, "angles_deg", prefix), _need(c, "depths_um", prefix)
            prof = TableProfile(np.radians(ang), np.asarray(dep, float) * 1e-6)
        else:
            ang, z, dep = (_need(c, n, prefix) for n in ("angles_deg", "z_mm", "depths_um"))
            if any(len(row) != len(ang) for row in dep):
                raise ConfigError(
                    f"{prefix}.depths_um", f"every row must have {len(ang)} depths (angles_deg)"
                )
            prof = SurfaceProfile(
                np.radians(ang),
                np.asarray(z, float) * 1e-3,
                np.asarray(dep, float) * 1e-6,
                c.feed_um_per_rev * 1e-6,
                None if c.z0_mm is None else c.z0_mm * 1e-3,
            )
    except ProfileError as exc:
        raise ConfigError(prefix, str(exc)) from None
    est = AngleEstimatorParams(min_speed_hz=c.min_speed_hz, direction=c.direction)
    return SpindleTrajectory(
        prof,
        offset,
        kind,
        spec,
        lead_in_revs=c.lead_in_revs,
        speed_margin=c.speed_margin,
        learning=c.learning if c.learning is not None else RepetitiveParams(enabled=False),
        estimator=est,
    )
