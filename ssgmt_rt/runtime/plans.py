"""What the supervisor hands the controller and what it plays open loop: the :class:`Plan` (the
desired displacement over loop time, with its run-time guard of stroke and slew), the checks a
trajectory passes before motion, and the supervised experiments (current programmes, recorded).

The supervisor's refusals (:class:`SupervisorError` and its kinds, each with the protocol's error
code) are defined here, where the checks raise them; ssgmt_rt.runtime.supervisor re-exports them.
"""

from __future__ import annotations

import math
import time
from typing import Any, Callable

import numpy as np

from drivers.interface import Sample
from ssgmt_rt.control.trajectory import Trajectory
from ssgmt_rt.control.waveforms import band_limited_noise


class SupervisorError(Exception):
    """A command was refused. ``code`` is the protocol's error code."""

    code = "error"


class IllegalState(SupervisorError):
    code = "illegal_state"


class OutOfRange(SupervisorError):
    code = "out_of_range"


class BadArgument(SupervisorError):
    code = "bad_argument"


# --------------------------------------------------------------------------------------------------
# The desired-value plan: a smooth move from where we are, then a trajectory, then a hold.
# --------------------------------------------------------------------------------------------------


_STROKE_TOL_UM = 1e-6  # a move may start this far outside the stroke (Supervisor._start_um)


def trajectory_duration_s(traj: Any) -> float:
    """A trajectory's duration (its ``duration_s``, a value or a method); inf: endless."""
    d = getattr(traj, "duration_s", math.inf)
    d = d() if callable(d) else d
    return math.inf if d is None else float(d)


def trajectory_values_um(traj: Any, t_s: np.ndarray) -> np.ndarray:
    """A trajectory's values at the times ``t_s``: its vector method if it has one, else one by one."""
    for name in ("values_um", "value_um_array", "evaluate_um", "vector_um"):
        fn = getattr(traj, name, None)
        if fn is not None:
            return np.asarray(fn(t_s), dtype=float)
    f = traj.value_um
    return np.fromiter((f(float(t)) for t in t_s), dtype=float, count=len(t_s))


class Plan(Trajectory):
    """Desired displacement (µm) over *loop* time: a move from ``start_um`` at ``t0_s`` to the
    trajectory's first value (a raised-cosine blend whose peak speed is ``move_speed_um_per_s``),
    then ``traj`` (its own time origin at the end of the move), then a hold at its last value.
    ``traj`` None: the move's end is held.

    It is a control-core Trajectory whose time is the loop's: the supervisor hands it to the
    controller with ``set_trajectory(plan, start_s=0.0)``. ``range_um``/``max_slew_um_per_s`` come
    from the check made before motion (``checked``: min_um, max_um, max_slew_um_per_s of ``traj``),
    so the controller's own validation costs the loop nothing.

    ``guard`` (stroke min, stroke max, slew): the run-time limits. The supervisor calls
    :meth:`advance` once per tick; ``value_um(t)`` is then held within slew × |t − t_tick| of that
    tick's desired value and within the stroke (what the move and ``traj`` give, unless they break
    the limits). ``values_um`` is the unguarded plan.
    """

    kind = "plan"

    def __init__(
        self,
        t0_s: float,
        start_um: float,
        end_um: float,
        move_speed_um_per_s: float,
        traj: Any = None,
        label: str = "setpoint",
        checked: dict | None = None,
        guard: tuple[float, float, float] | None = None,
        start_s: float | None = None,
    ):
        super().__init__({"kind": "plan", "label": label})
        self.t0_s = float(t0_s)
        self.start_um = float(start_um)
        self.end_um = float(end_um)
        dist = abs(self.end_um - self.start_um)
        self.move_speed_um_per_s = float(move_speed_um_per_s)
        self.move_s = (math.pi / 2.0) * dist / move_speed_um_per_s if dist > 0 else 0.0
        self.move_end_s = self.t0_s + self.move_s
        # the trajectory's time 0: the move's end, or start_s if later (held at the end till then)
        self.t1_s = self.move_end_s if start_s is None else max(self.move_end_s, float(start_s))
        self.traj = traj
        self.label = label
        self.traj_duration_s = trajectory_duration_s(traj) if traj is not None else 0.0
        self.t_end_s = self.t1_s + self.traj_duration_s
        self.hold_um = self.end_um
        if traj is not None and math.isfinite(self.traj_duration_s):
            self.hold_um = float(traj.value_um(self.traj_duration_s))
        self.span_s = self.t_end_s - self.t0_s
        op = getattr(traj, "operating_point_um", None) if traj is not None else None
        op = op() if callable(op) else op
        self._op = float(op) if op is not None else self.end_um
        self.continuous = bool(getattr(traj, "continuous", True)) if traj is not None else True
        lo, hi = min(self.start_um, self.end_um), max(self.start_um, self.end_um)
        slew = self.move_speed_um_per_s if dist > 0 else 0.0
        if traj is not None:
            if checked is None:
                checked = {}
            lo = min(lo, checked.get("min_um", self.end_um))
            hi = max(hi, checked.get("max_um", self.end_um))
            slew = max(slew, checked.get("max_slew_um_per_s", 0.0))
        self._checked_traj = traj is None or bool(checked)
        self._range = (lo, hi)
        self._slew = slew
        self._guard = guard is not None
        if guard is not None:
            glo, ghi, gslew = guard
            self._g_lo, self._g_hi = float(glo) - _STROKE_TOL_UM, float(ghi) + _STROKE_TOL_UM
            self._g_slew = float(gslew) * (1.0 + 1e-9)
            self.guard_limits = (float(glo), float(ghi), float(gslew))
        # the last tick's desired value (advance()): what every value_um is held to
        self._at_t, self._at_v = self.t0_s, self.start_um

    @property
    def operating_point_um(self) -> float:
        return self._op

    @property
    def duration_s(self) -> float | None:
        return self.t_end_s if math.isfinite(self.t_end_s) else None

    def range_um(self, horizon_s: float) -> tuple[float, float]:
        if self._checked_traj:
            return self._range
        return super().range_um(horizon_s)

    def max_slew_um_per_s(self, horizon_s: float) -> float:
        if self._checked_traj:
            return self._slew
        return super().max_slew_um_per_s(horizon_s)

    def value_um(self, t_s: float) -> float:
        if not self._guard:
            return self.raw_um(t_s)
        if t_s == self._at_t:
            return self._at_v  # this tick's desired value (advance)
        return self._guarded(self.raw_um(t_s), t_s)

    def _guarded(self, v: float, t_s: float) -> float:
        """``v`` held within the slew limit of the last tick's value and within the stroke."""
        r = self._g_slew * abs(t_s - self._at_t) + 1e-9
        lo, hi = self._at_v - r, self._at_v + r
        if lo < self._g_lo:
            lo = self._g_lo
        if hi > self._g_hi:
            hi = self._g_hi
        if v < lo:
            v = lo
        elif v > hi:
            v = hi
        elif v != v:  # NaN: hold
            v = self._at_v
        return v

    def advance(self, t_s: float) -> str | None:
        """The tick at ``t_s``: fix its desired value (guarded) as what later values are held to.
        Returns why the unguarded value broke the limits (the caller latches ``trajectory.limit``),
        or None; a step/staircase edge followed at the slew limit is not a break."""
        raw = self.raw_um(t_s)  # evaluated once: the guard clamps this value
        dt, prev = t_s - self._at_t, self._at_v
        if not self._guard:
            v = raw
        elif t_s == self._at_t:
            v = self._at_v
        else:
            v = self._guarded(raw, t_s)
        self._at_t, self._at_v = t_s, v
        if v == raw or not self._guard:
            return None
        lo, hi, slew = self.guard_limits
        if raw != raw:
            return f"{self.label}: the desired value is not finite at t = {t_s:.6g} s"
        if not (self._g_lo <= raw <= self._g_hi):
            return (
                f"{self.label}: the desired value {raw:.6g} um at t = {t_s:.6g} s is beyond the "
                f"stroke [{lo:g}, {hi:g}] um"
            )
        if not self.continuous:
            return None
        return (
            f"{self.label}: the desired value steps {raw - prev:+.6g} um in {dt:.6g} s at "
            f"t = {t_s:.6g} s, above the slew limit {slew:g} um/s ({slew * dt:.6g} um)"
        )

    def raw_um(self, t_s: float) -> float:
        """The plan without the run-time guard."""
        if t_s < self.t1_s:
            if t_s <= self.t0_s:
                return self.start_um
            if t_s >= self.move_end_s:  # moved, waiting for start_s
                return self.end_um
            x = (t_s - self.t0_s) / self.move_s
            return self.start_um + (self.end_um - self.start_um) * 0.5 * (1.0 - math.cos(math.pi * x))
        if self.traj is None:
            return self.end_um
        if t_s >= self.t_end_s:
            return self.hold_um
        return float(self.traj.value_um(t_s - self.t1_s))

    def values_um(self, t_s: np.ndarray) -> np.ndarray:
        t = np.asarray(t_s, dtype=float)
        out = np.empty_like(t)
        pre = t <= self.t0_s
        mv = (t > self.t0_s) & (t < self.move_end_s)
        out[pre] = self.start_um
        out[(t >= self.move_end_s) & (t < self.t1_s)] = self.end_um
        if self.move_s > 0:
            x = (t[mv] - self.t0_s) / self.move_s
            out[mv] = self.start_um + (self.end_um - self.start_um) * 0.5 * (1.0 - np.cos(np.pi * x))
        rest = t >= self.t1_s
        if self.traj is None:
            out[rest] = self.end_um
        else:
            inside = rest & (t < self.t_end_s)
            out[inside] = trajectory_values_um(self.traj, t[inside] - self.t1_s)
            out[rest & ~inside] = self.hold_um
        return out

    def done(self, t_s: float) -> bool:
        return t_s >= self.t_end_s


# --------------------------------------------------------------------------------------------------
# Checks before motion
# --------------------------------------------------------------------------------------------------


def check_trajectory(
    traj: Any,
    limits: tuple[float, float, float],
    *,
    period_s: float,
    horizon_s: float,
    slew_key: str,
    chunk: int = 8192,
) -> dict:
    """Refuse a trajectory beyond the stroke or steeper than the slew limit (before motion).

    The control core's kinds (``analytic``): their analytic bounds over all time, O(terms) or
    O(samples) — exact, or a worst case the refusal names. A slope within the limit S moves the
    desired value at most S·T per tick on any grid, so this covers the loop's ticks wherever
    the trajectory's time 0 falls. Kinds with intended jumps (step, staircase: continuous =
    False) are checked for stroke only; the Plan follows their edges at the slew limit.

    Other objects with ``value_um``: sampled at a quarter of the loop period over their
    duration (endless ones: over ``horizon_s``; the end point included), the slope
    between neighbouring samples, in chunks with a GIL yield between them (this runs in the
    command thread while the loop runs). The run-time guard of the Plan holds the limits for
    whatever sampling misses. Returns the bounds found (the Plan's ``checked``).

    ``limits``: (stroke min, stroke max, slew) in µm, µm/s; ``slew_key``: where the slew limit
    comes from (named in refusals); ``horizon_s``: how far an endless trajectory is checked.
    """
    if not callable(getattr(traj, "value_um", None)):
        raise BadArgument(f"a trajectory needs value_um(t_s), got {type(traj).__name__}")
    if isinstance(traj, Trajectory) and getattr(traj, "analytic", False):
        return _check_analytic(traj, limits, period_s=period_s, horizon_s=horizon_s, slew_key=slew_key)
    dur = trajectory_duration_s(traj)
    horizon = min(dur, horizon_s) if dur > 0 else 0.0
    dt = period_s / 4  # finer than the loop
    n = int(horizon / dt) + 1
    if n > 2_000_000:
        dt = horizon / 2_000_000
        n = 2_000_001
    check_slew = bool(getattr(traj, "continuous", True))
    lo, hi, max_slew = limits
    tail_t = np.empty(0)
    tail_v = np.empty(0)
    vmin, vmax, smax = math.inf, -math.inf, 0.0
    for i0 in range(0, n, chunk):
        t = np.arange(i0, min(n, i0 + chunk)) * dt
        if math.isfinite(dur) and i0 + chunk >= n:
            t = np.append(t[t < dur], dur)
        v = trajectory_values_um(traj, t)
        if not np.all(np.isfinite(v)):
            i = int(np.argmin(np.isfinite(v)))
            raise BadArgument(f"trajectory is not finite at t = {t[i]:.6g} s")
        bad = (v < lo) | (v > hi)
        if bad.any():
            i = int(np.argmax(bad))
            raise OutOfRange(
                f"trajectory reaches {v[i]:.6g} um at t = {t[i]:.6g} s, beyond the stroke [{lo:g}, {hi:g}] um"
            )
        vmin, vmax = min(vmin, float(v.min())), max(vmax, float(v.max()))
        if check_slew:
            tt = np.concatenate([tail_t, t])
            vv = np.concatenate([tail_v, v])
            if len(vv) > 1:
                slope = np.abs(np.diff(vv)) / np.diff(tt)
                i = int(np.argmax(slope))
                smax = max(smax, float(slope[i]))
                if slope[i] > max_slew:
                    raise OutOfRange(
                        f"trajectory slews at {slope[i]:.6g} um/s at t = "
                        f"{tt[i]:.6g} s, above the limit {max_slew:g} um/s "
                        f"({slew_key})"
                    )
            tail_t, tail_v = tt[-1:], vv[-1:]
        time.sleep(0)  # let the loop's thread have the GIL
    return {"min_um": vmin, "max_um": vmax, "max_slew_um_per_s": smax if check_slew else max_slew}


def _check_analytic(
    traj: Trajectory, limits: tuple[float, float, float], *, period_s: float, horizon_s: float, slew_key: str
) -> dict:
    lo, hi, max_slew = limits
    dur = trajectory_duration_s(traj)
    horizon = min(dur, horizon_s) if dur > 0 else period_s
    kind = traj.kind
    note = f" ({traj.range_note})" if getattr(traj, "range_note", "") else ""
    vmin, vmax = (float(v) for v in traj.range_um(horizon))
    if not (math.isfinite(vmin) and math.isfinite(vmax)):
        raise BadArgument(f"trajectory ({kind}) is not finite: it spans {vmin:g}..{vmax:g} um")
    if not (vmin >= lo - 1e-9 and vmax <= hi + 1e-9):
        raise OutOfRange(
            f"trajectory ({kind}) spans {vmin:.6g}..{vmax:.6g} um{note}, beyond the "
            f"stroke [{lo:g}, {hi:g}] um"
        )
    if not traj.continuous:  # edges followed at the slew limit (the Plan)
        return {"min_um": vmin, "max_um": vmax, "max_slew_um_per_s": max_slew}
    slew = float(traj.max_slew_um_per_s(horizon))
    note = f" ({traj.slew_note})" if getattr(traj, "slew_note", "") else ""
    if not slew <= max_slew * (1 + 1e-9):
        p = period_s
        raise OutOfRange(
            f"trajectory ({kind}) slews at {slew:.6g} um/s{note}, above the limit "
            f"{max_slew:g} um/s ({slew_key}: {max_slew * p:.4g} um "
            f"per {p * 1e3:g} ms tick)"
        )
    return {"min_um": vmin, "max_um": vmax, "max_slew_um_per_s": slew}


# --------------------------------------------------------------------------------------------------
# Supervised experiments
# --------------------------------------------------------------------------------------------------


class Experiment:
    """A current programme played open loop from the armed state, with every tick recorded.

    ``program(t_rel_s) -> current_a`` for ``0 <= t_rel_s < duration_s``. The record (numpy arrays:
    t_s, current_a, lockin_r_v, lockin_theta_rad, temperature_c, force_n, ref_displacement_m,
    current_meas_a) is handed to ``on_experiment_done(name, record, meta)`` when it ends.
    """

    FIELDS = (
        "t_s",
        "current_a",
        "current_meas_a",
        "lockin_x_v",
        "lockin_y_v",
        "lockin_r_v",
        "lockin_theta_rad",
        "temperature_c",
        "force_n",
        "ref_displacement_m",
    )

    def __init__(
        self,
        name: str,
        program: Callable[[float], float],
        duration_s: float,
        period_s: float,
        meta: dict | None = None,
    ):
        if not (duration_s > 0 and math.isfinite(duration_s)):
            raise BadArgument(f"{name}: duration_s must be a positive finite number, got {duration_s!r}")
        self.name = name
        self.program = program
        self.duration_s = float(duration_s)
        self.meta = dict(meta or {})
        n = int(math.ceil(self.duration_s / period_s))
        if n > 10_000_000:
            raise BadArgument(f"{name}: {n} ticks is too long a record (max 1e7)")
        self.n = n
        self.record = {k: np.full(n, np.nan) for k in self.FIELDS}
        self.i = 0
        self.t0_s = math.nan

    def step(self, sample: Sample, t_s: float) -> float:
        if math.isnan(self.t0_s):
            self.t0_s = t_s
        u = float(self.program(t_s - self.t0_s))
        i = self.i
        if i < self.n:
            r = self.record
            r["t_s"][i] = t_s - self.t0_s
            r["current_a"][i] = u
            r["current_meas_a"][i] = sample.current_a
            r["lockin_x_v"][i] = sample.lockin_x_v
            r["lockin_y_v"][i] = sample.lockin_y_v
            r["lockin_r_v"][i] = sample.lockin_r_v
            r["lockin_theta_rad"][i] = sample.lockin_theta_rad
            r["temperature_c"][i] = sample.temperature_c
            r["force_n"][i] = sample.force_n
            r["ref_displacement_m"][i] = sample.ref_displacement_m
            self.i = i + 1
        return u

    @property
    def done(self) -> bool:
        return self.i >= self.n

    @property
    def progress(self) -> float:
        return self.i / self.n if self.n else 1.0


def sine_current_program(low_a: float, high_a: float, frequency_hz: float) -> Callable[[float], float]:
    """The paper's static-hysteresis drive: a sine between ``low_a`` and ``high_a`` starting at low."""
    mid, amp = 0.5 * (low_a + high_a), 0.5 * (high_a - low_a)
    w = 2 * math.pi * frequency_hz
    return lambda t: mid - amp * math.cos(w * t)


def random_current_program(
    center_a: float,
    rms_a: float,
    f_lo_hz: float,
    f_hi_hz: float,
    duration_s: float,
    period_s: float,
    seed: int = 0,
) -> Callable[[float], float]:
    """Band-limited random current (flat spectrum f_lo..f_hi, the calibration's own generator),
    precomputed at the loop period."""

    n = int(math.ceil(duration_s / period_s)) + 1
    x = band_limited_noise(n, period_s, f_lo_hz, f_hi_hz, rms_a, np.random.default_rng(seed))
    xs = (x + center_a).tolist()

    def program(t: float) -> float:
        i = int(t / period_s)
        return xs[i if i < n else n - 1]

    return program


def identify_experiment(
    kw: dict, *, period_s: float, bias_current_a: float, current_window_a: tuple[float, float], max_s: float
) -> Experiment:
    """``identify``'s run from its arguments (``duration_s``, ``rms_a``, ``f_lo_hz``, ``f_hi_hz``,
    ``seed``, ``center_a``: default the bias point): band-limited random current, every bound
    checked before the programme is built (its cost is its length)."""
    kind, p = "identify", period_s
    dur = kw.pop("duration_s", 20.0)
    rms = kw.pop("rms_a", 0.15)
    f_lo, f_hi = kw.pop("f_lo_hz", 0.1), kw.pop("f_hi_hz", 100.0)
    seed = kw.pop("seed", 0)
    center = kw.pop("center_a", bias_current_a)
    _no_extra(kind, kw)
    nums = {"duration_s": dur, "rms_a": rms, "f_lo_hz": f_lo, "f_hi_hz": f_hi, "center_a": center}
    _check_numbers(kind, nums)
    _check_duration(kind, dur, max_s)
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 2**64:
        raise OutOfRange(f"identify: seed must be an integer in [0, 2**64), got {seed!r}")
    if not rms > 0:
        raise OutOfRange(f"identify: rms_a must be > 0, got {rms}")
    if not (0 < f_lo < f_hi <= 0.5 / p):
        raise OutOfRange(
            f"identify: need 0 < f_lo_hz < f_hi_hz <= {0.5 / p:g} Hz (Nyquist), got {f_lo}, {f_hi}"
        )
    _check_current_window(kind, center - 4 * rms, center + 4 * rms, current_window_a)
    prog = random_current_program(center, rms, f_lo, f_hi, dur, p, int(seed))
    return Experiment(kind, prog, dur, p, {**nums, "seed": seed})


def calibrate_experiment(
    kw: dict, *, period_s: float, current_window_a: tuple[float, float], max_s: float
) -> Experiment:
    """``calibrate``'s run from its arguments (``duration_s``, ``low_a``, ``high_a``,
    ``frequency_hz``): the quasi-static sine, every bound checked first."""
    kind, p = "calibrate", period_s
    dur = kw.pop("duration_s", 20.0)
    low, high = kw.pop("low_a", 0.4), kw.pop("high_a", 2.0)
    f = kw.pop("frequency_hz", 0.1)
    _no_extra(kind, kw)
    nums = {"duration_s": dur, "low_a": low, "high_a": high, "frequency_hz": f}
    _check_numbers(kind, nums)
    _check_duration(kind, dur, max_s)
    f_max = 0.05 / p  # at least 20 ticks a cycle: the quasi-static loop
    if not 0 < f <= f_max:
        raise OutOfRange(
            f"{kind}: frequency_hz must be in (0, {f_max:g}] Hz (20 ticks a cycle at the loop rate), got {f}"
        )
    if not (low < high):
        raise OutOfRange(f"{kind}: low_a must be < high_a, got {low}, {high}")
    _check_current_window(kind, low, high, current_window_a)
    return Experiment(kind, sine_current_program(low, high, f), dur, p, nums)


def _no_extra(kind: str, kw: dict) -> None:
    if kw:
        raise BadArgument(f"{kind}: unknown argument {sorted(kw)[0]!r}")


def _check_numbers(kind: str, nums: dict) -> None:
    for k, v in nums.items():
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise BadArgument(f"{kind}: {k} must be a finite number, got {v!r}")
    if nums.get("duration_s", 1) <= 0:
        raise OutOfRange(f"{kind}: duration_s must be > 0, got {nums['duration_s']}")


def _check_duration(kind: str, duration_s: float, max_s: float) -> None:
    if duration_s > max_s:
        raise OutOfRange(
            f"{kind}: duration_s must be <= {max_s:g} s (supervisor.experiment_max_s), got {duration_s:g}"
        )


def _check_current_window(kind: str, lo: float, hi: float, window_a: tuple[float, float]) -> None:
    if lo < window_a[0] or hi > window_a[1]:
        raise OutOfRange(
            f"{kind}: current {lo:.3g}..{hi:.3g} A is outside the allowed "
            f"[{window_a[0]:g}, {window_a[1]:g}] A"
        )
