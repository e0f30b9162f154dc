"""``ssgmt resolution``: self-sensing on a 45 nm open-loop staircase (the paper's Fig. 9).

    ssgmt resolution [--config FILE] [--json] [--plot PNG] [--seed N] [--time-constant-s TC]
                     [--order N] [-q]

Drives any rig through the driver interface with the daemon's loop; the analysis functions are
pure. The procedure, the scoring and the error budget: docs/RESULTS.md, "Self-sensing on a 45 nm
open-loop staircase".
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass, field, replace
from typing import Callable

import numpy as np

from drivers.interface import DemodSettings, Flag, LockIn, Rig, RigError
from ssgmt_rt.config import ConfigError, bounds, load_section
from ssgmt_rt.runtime.loop import Loop, RealClock, SimClock
from ssgmt_rt.extras import require

__all__ = [
    "StaticLockInCfg",
    "ResolutionConfig",
    "LocalPolynomial",
    "lockin_filter",
    "enbw_hz",
    "zero_field_current",
    "fit_local_polynomial",
    "plateau_stats",
    "score_staircase",
    "run_resolution",
    "format_report",
    "write_plot",
]

Progress = Callable[[str], None]

#: Flags that make a sample unusable for this experiment.
BAD_FLAGS = (
    Flag.LOCKIN_OVERLOAD
    | Flag.LOCKIN_UNLOCKED
    | Flag.AMP_FAULT
    | Flag.AMP_CURRENT_LIMIT
    | Flag.AMP_VOLTAGE_LIMIT
    | Flag.AMP_DISABLED
    | Flag.WATCHDOG_TRIPPED
    | Flag.IO_ERROR
)

INPUT_CHOICES = ("auto", "xy", "r")
#: The loop period ``ssgmt resolution`` opens the rig for (the project's 1 kHz loop).
PERIOD_S = 1e-3


# ------------------------------------------------------------------------------------------------
# Configuration (the optional ``resolution:`` section)
# ------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class StaticLockInCfg:
    """The lock-in filter for the static measurement (frequency, rate, range and excitation stay
    as the rig has them)."""

    time_constant_s: float = field(
        default=0.1, metadata=bounds(gt=0, le=10.0, doc="demodulator filter time constant")
    )
    order: int = field(default=4, metadata=bounds(ge=1, le=8, doc="filter order"))


@dataclass(frozen=True)
class ResolutionConfig:
    """The staircase experiment (config section ``resolution``)."""

    lockin: StaticLockInCfg = field(default_factory=StaticLockInCfg)
    h_a_am: float = field(
        default=20e3, metadata=bounds(gt=0, le=200e3, doc="applied field at the operating point")
    )
    operating_current_a: float | None = field(
        default=None,
        metadata=bounds(
            doc="drive current at the operating point; null: found from the laser (zero-field search)"
        ),
    )
    coil_field_per_a_am: float = field(
        default=0.95 * 30.7e3,
        metadata=bounds(gt=0, doc="field on the rod per coil ampere, eta_H * H0/I (physics.md §1)"),
    )
    search_current_a: float = field(
        default=-1.6,
        metadata=bounds(doc="low end of the zero-field search triangle (must take H_a well below 0)"),
    )
    search_rate_a_per_s: float = field(default=0.4, metadata=bounds(gt=0, le=10))
    search_window_a: float = field(
        default=0.1,
        metadata=bounds(gt=0, doc="half-width of the parabola fitted through each branch's laser minimum"),
    )
    approach_a: float = field(
        default=0.15, metadata=bounds(gt=0, doc="the operating point is approached from this far below")
    )
    ramp_rate_a_per_s: float = field(default=0.5, metadata=bounds(gt=0, le=10))
    probe_step_a: float = field(
        default=2e-3, metadata=bounds(gt=0, le=0.1, doc="current step of the gain probe")
    )
    step_nm: float = field(default=45.0, metadata=bounds(gt=0, le=10e3))
    steps: int = field(default=10, metadata=bounds(ge=1, le=100))
    settle_s: float = field(default=1.0, metadata=bounds(ge=0, doc="wait after each step"))
    thermal_wait_s: float = field(
        default=300.0,
        metadata=bounds(
            ge=0,
            doc="hold at the operating point for the coil's heat to settle (rigs without "
            "settle_thermal; a simulated rig jumps to equilibrium instead)",
        ),
    )
    average_s: float = field(default=15.0, metadata=bounds(gt=0, doc="scored part of each level"))
    batches: int = field(default=5, metadata=bounds(ge=2, le=100, doc="batch means for the standard errors"))
    calibration_cycles: int = field(default=6, metadata=bounds(ge=1, le=100))
    calibration_period_s: float = field(default=10.0, metadata=bounds(gt=0))
    calibration_margin_nm: float = field(
        default=100.0,
        metadata=bounds(ge=0, doc="the triangle spans the staircase range plus this either side"),
    )
    inputs: str = field(
        default="auto",
        metadata=bounds(
            choices=INPUT_CHOICES, doc="map inputs: xy (X, Y), r (R alone), auto (xy if the rig has phase)"
        ),
    )
    degree: int = field(default=2, metadata=bounds(ge=1, le=2, doc="polynomial degree of the map"))
    resolve_snr: float = field(
        default=3.0, metadata=bounds(gt=0, doc="a step must be this many times the self-sensed trace noise")
    )
    max_error_nm: float = field(default=10.0, metadata=bounds(gt=0, doc="the bar (targets.md)"))

    def validate(self) -> None:
        if self.settle_s < 5.0 * self.lockin.time_constant_s:
            raise ConfigError(
                "settle_s",
                f"must be >= 5 lock-in time constants "
                f"({5.0 * self.lockin.time_constant_s:g} s), got {self.settle_s!r}",
            )
        if self.operating_current_a is not None and not math.isfinite(self.operating_current_a):
            raise ConfigError("operating_current_a", f"must be finite, got {self.operating_current_a!r}")


def load_config(data: dict | None, prefix: str = "resolution") -> ResolutionConfig:
    return load_section(ResolutionConfig, data, prefix)


# ------------------------------------------------------------------------------------------------
# Pure analysis
# ------------------------------------------------------------------------------------------------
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


# ------------------------------------------------------------------------------------------------
# The experiment
# ------------------------------------------------------------------------------------------------
_COLUMNS = (
    "current_a",
    "lockin_x_v",
    "lockin_y_v",
    "lockin_r_v",
    "lockin_theta_rad",
    "ref_displacement_m",
    "true_m",
    "command_a",
    "flags",
)


class _Recorder:
    """Plays command segments through one :class:`~ssgmt_rt.runtime.loop.Loop` and records every sample
    (and the true displacement where the rig has it). Sample n of a segment was read before command
    n was written: it reflects command n − 1."""

    def __init__(self, rig: Rig, period_s: float, current_a: float = 0.0):
        self.rig = rig
        self._true = getattr(rig, "true_displacement_m", None)
        self.faults: list[str] = []
        self._cmd: list[float] = []
        self._k = 0
        self._rows: list[tuple] = []
        clock = SimClock() if rig.capabilities().simulated else RealClock()
        self.loop = Loop(
            rig, self._tick, clock, period_s, on_fault=self.faults.append, observer=self._observe
        )
        self.period_s = period_s
        self.current_a = float(current_a)  # the command in force (segments start from it)
        self.simulated_s = 0.0
        self.limit_a = rig.capabilities().current_limit_a

    def _tick(self, sample, t_s) -> float:
        u = self._cmd[self._k]
        self._k += 1
        return u

    def _observe(self, k, t_s, s, u, late, compute) -> None:
        true = self._true
        self._rows.append(
            (
                s.current_a,
                s.lockin_x_v,
                s.lockin_y_v,
                s.lockin_r_v,
                s.lockin_theta_rad,
                s.ref_displacement_m,
                true() if true is not None else math.nan,
                u,
                int(s.flags),
            )
        )

    def play(self, command_a, label: str) -> dict[str, np.ndarray]:
        cmd = np.asarray(command_a, dtype=float)
        if cmd.ndim != 1 or cmd.size == 0 or not np.all(np.isfinite(cmd)):
            raise ValueError(f"{label}: command must be a non-empty finite 1-D array")
        peak = float(np.max(np.abs(cmd)))
        if peak > self.limit_a:
            raise ConfigError(
                "resolution", f"{label} needs {peak:.3f} A, above the rig's current limit {self.limit_a:g} A"
            )
        self._cmd = cmd.tolist()
        self._k = 0
        self._rows = []
        self.loop.run(cmd.size)
        if self.faults:
            raise RigError(f"resolution: {label}: rig fault: {self.faults[0]}")
        self.current_a = float(cmd[-1])
        self.simulated_s += cmd.size * self.period_s
        a = np.array(self._rows, dtype=float).reshape(-1, len(_COLUMNS))
        out = {k: a[:, j] for j, k in enumerate(_COLUMNS)}
        out["flags"] = a[:, -1].astype(np.int64)
        return out

    def ramp(self, to_a: float, rate_a_per_s: float, label: str) -> dict[str, np.ndarray]:
        n = max(1, math.ceil(abs(to_a - self.current_a) / (rate_a_per_s * self.period_s)))
        return self.play(np.linspace(self.current_a, to_a, n + 1)[1:], label)

    def hold(self, duration_s: float, label: str, current_a: float | None = None) -> dict[str, np.ndarray]:
        c = self.current_a if current_a is None else current_a
        return self.play(np.full(max(1, round(duration_s / self.period_s)), c), label)


def _check_flags(rec: dict, label: str, mask: Flag = BAD_FLAGS) -> None:
    bad = rec["flags"] & int(mask)
    n = int(np.count_nonzero(bad))
    if n:
        names = [f.name for f in Flag if f and f & mask and np.any(bad & int(f))]
        raise RigError(f"resolution: {label}: {n} samples flagged {', '.join(names)}")


def _applied(rec: dict) -> np.ndarray:
    """The command in force during each sample's period (command n − 1; the first: command 0)."""
    c = rec["command_a"]
    return np.concatenate(([c[0]], c[:-1]))


def _current(rec: dict) -> np.ndarray:
    """The measured drive current, or the applied command where the rig has no monitor."""
    i = rec["current_a"]
    return i if np.all(np.isfinite(i)) else _applied(rec)


def _features(rec: dict, names: tuple[str, ...]) -> np.ndarray:
    cols = {"x": "lockin_x_v", "y": "lockin_y_v", "r": "lockin_r_v"}
    return np.column_stack([rec[cols[n]] for n in names])


def _concat(recs: list[dict]) -> dict[str, np.ndarray]:
    return {k: np.concatenate([r[k] for r in recs]) for k in recs[0]}


def print_progress(msg: str) -> None:
    """Progress on stderr (the default of the command line)."""
    print(f"resolution: {msg}", file=sys.stderr, flush=True)


def _find_operating_current(rec: _Recorder, cfg: ResolutionConfig, progress: Progress) -> dict:
    start = rec.current_a
    down = rec.ramp(cfg.search_current_a, cfg.search_rate_a_per_s, "zero-field search (falling)")
    up = rec.ramp(start, cfg.search_rate_a_per_s, "zero-field search (rising)")
    for r, lab in ((down, "falling"), (up, "rising")):
        # the lock-in may overload while the rod passes through zero field: only the laser counts
        _check_flags(
            r, f"zero-field search ({lab})", BAD_FLAGS & ~(Flag.LOCKIN_OVERLOAD | Flag.LOCKIN_UNLOCKED)
        )
        if not np.all(np.isfinite(r["ref_displacement_m"])):
            raise RigError(f"resolution: zero-field search ({lab}): the laser reads no displacement")
    i0, i_f, i_r = zero_field_current(
        _current(down),
        down["ref_displacement_m"],
        _current(up),
        up["ref_displacement_m"],
        cfg.search_window_a,
    )
    i_op = i0 + cfg.h_a_am / cfg.coil_field_per_a_am
    progress(
        f"zero field at {i0:.4f} A (branch minima {i_f:.4f} / {i_r:.4f} A); "
        f"operating current {i_op:.4f} A for {cfg.h_a_am / 1e3:g} kA/m"
    )
    return {
        "current_a": i_op,
        "found_by": "zero-field search (laser minimum)",
        "zero_field_current_a": i0,
        "branch_minima_a": [i_f, i_r],
    }


def run_resolution(
    rig: Rig,
    cfg: ResolutionConfig | None = None,
    progress: Progress | None = None,
    *,
    start_current_a: float = 0.0,
) -> dict:
    """Run the experiment on an open rig with its output enabled, commanding ``start_current_a``
    now; returns the result mapping (``summary`` holds the scores). The lock-in settings in force
    before are restored and the current is ramped back to ``start_current_a``."""
    cfg = ResolutionConfig() if cfg is None else cfg
    progress = progress or (lambda msg: None)
    caps = rig.capabilities()
    if not caps.has_reference_displacement:
        raise ConfigError(
            "rig",
            "the resolution experiment needs a reference displacement sensor (laser); this rig has none",
        )
    lockin = getattr(rig, "lockin", None)
    if not isinstance(lockin, LockIn):
        raise ConfigError(
            "rig.lockin",
            "the resolution experiment configures the lock-in's filter; this rig has no lock-in device",
        )
    if cfg.average_s < 10 * cfg.batches * caps.period_s:
        raise ConfigError(
            "resolution.average_s",
            f"too short for {cfg.batches} batches of 10 samples "
            f"at {caps.period_s:g} s, got {cfg.average_s!r}",
        )
    if not math.isfinite(start_current_a) or abs(start_current_a) > caps.current_limit_a:
        raise ValueError(
            f"start_current_a must be finite and within the rig's limit, got {start_current_a!r}"
        )
    rec = _Recorder(rig, caps.period_s, start_current_a)
    start_a = rec.current_a
    wall0 = time.perf_counter()
    saved = lockin.settings()
    applied = lockin.configure(
        replace(saved, time_constant_s=cfg.lockin.time_constant_s, order=cfg.lockin.order)
    )
    progress(
        f"lock-in: TC {applied.time_constant_s * 1e3:g} ms, order {applied.order}, "
        f"{applied.frequency_hz:g} Hz"
    )
    done = False
    try:
        result = _experiment(rig, rec, cfg, applied, progress)
        done = True
    finally:
        try:
            rec.ramp(start_a, cfg.ramp_rate_a_per_s, "return")
        except Exception:
            if done:  # else the experiment's own error is the one to see
                raise
        finally:
            lockin.configure(saved)
    result["simulated_s" if caps.simulated else "duration_s"] = rec.simulated_s
    result["wall_s"] = time.perf_counter() - wall0
    result["rig"] = caps.name
    return result


def _experiment(
    rig: Rig, rec: _Recorder, cfg: ResolutionConfig, applied: DemodSettings, progress: Progress
) -> dict:
    """Kept as one function (not split this time): the staircase's steps share the loop and the recorded arrays; a candidate for named steps."""
    tc, order, dt = applied.time_constant_s, applied.order, rec.period_s
    settle_thermal = getattr(rig, "settle_thermal", None)

    # --- 2. operating point, approached from below (rising branch)
    if cfg.operating_current_a is None:
        op = _find_operating_current(rec, cfg, progress)
    else:
        op = {"current_a": float(cfg.operating_current_a), "found_by": "configuration"}
    i_op = op["current_a"]
    rec.ramp(i_op - cfg.approach_a, cfg.ramp_rate_a_per_s, "approach (down)")
    rec.ramp(i_op, cfg.ramp_rate_a_per_s, "approach (up)")
    if settle_thermal is not None:
        settle_thermal()
    elif cfg.thermal_wait_s > 0:
        progress(f"holding the operating point {cfg.thermal_wait_s:g} s for the coil's heat to settle")
        rec.hold(cfg.thermal_wait_s, "thermal wait")
    base = rec.hold(max(2.0, cfg.settle_s + 1.0), "operating point")
    _check_flags(base, "operating point")

    # --- 3. gain probe, then the calibration triangle
    tail = slice(-round(1.0 / dt), None)  # the last second of a hold
    x0 = float(np.mean(base["ref_displacement_m"][tail]))
    probe = rec.hold(cfg.settle_s + 1.0, "gain probe", i_op + cfg.probe_step_a)
    _check_flags(probe, "gain probe")
    x1 = float(np.mean(probe["ref_displacement_m"][tail]))
    gain_probe = (x1 - x0) / cfg.probe_step_a  # m/A
    if not (math.isfinite(gain_probe) and gain_probe > 0):
        raise RigError(
            f"resolution: the laser did not move up with the probe step "
            f"({(x1 - x0) * 1e9:+.1f} nm for {cfg.probe_step_a * 1e3:g} mA)"
        )
    span_m = cfg.steps * cfg.step_nm * 1e-9
    lo_a = i_op - cfg.calibration_margin_nm * 1e-9 / gain_probe
    hi_a = i_op + (span_m + cfg.calibration_margin_nm * 1e-9) / gain_probe
    progress(
        f"probe gain {gain_probe * 1e6:.2f} um/A; calibration triangle "
        f"{lo_a:.4f} .. {hi_a:.4f} A, {cfg.calibration_cycles} x {cfg.calibration_period_s:g} s"
    )
    half = max(2, round(0.5 * cfg.calibration_period_s / dt))
    down = np.linspace(hi_a, lo_a, half + 1)[1:]
    up = np.linspace(lo_a, hi_a, half + 1)[1:]
    first = np.linspace(
        rec.current_a, lo_a, max(2, round(abs(rec.current_a - lo_a) / (hi_a - lo_a) * half)) + 1
    )[1:]
    wave = np.concatenate([first] + [np.concatenate([up, down])] * cfg.calibration_cycles)
    tri = rec.play(wave, "calibration triangle")
    _check_flags(tri, "calibration triangle")
    # the laser is filtered from the operating-point hold on, so that its filter and the lock-in's
    # are both settled when the fitted record (probe and triangle) begins
    cal = _concat([base, probe, tri])
    keep = slice(base["command_a"].size, None)

    names = _input_names(cfg.inputs, rig, cal)
    laser_f = lockin_filter(cal["ref_displacement_m"], dt, tc, order)
    target = laser_f[keep]
    # every candidate map on the same calibration data; the configured one is scored, the others
    # are reported beside it
    candidates = [(names, cfg.degree)] + [
        (n, d)
        for n in (("x", "y"), ("r",))
        for d in (1, 2)
        if (n, d) != (names, cfg.degree) and (n == ("r",) or names == ("x", "y"))
    ]
    models = {c: fit_local_polynomial(_features(cal, c[0])[keep], target, c[1], c[0]) for c in candidates}
    model = models[candidates[0]]
    resid = model.predict(_features(cal, names)[keep]) - target
    # which samples were on a rising current (the applied current is command n - 1)
    slope = np.gradient(_applied(cal))[keep]
    rising, falling = slope > 0, slope < 0
    branch_offset = (
        float(np.mean(resid[rising]) - np.mean(resid[falling]))
        if rising.any() and falling.any()
        else math.nan
    )

    # staircase gain: secant of the triangle's rising branches between i_op and the top step
    i_top_guess = i_op + span_m / gain_probe
    tri_applied = _applied(tri)
    tri_rising = np.gradient(tri_applied) > 0
    tri_rising[: first.size] = False  # the first descent, and its turn
    sel = tri_rising & (tri_applied >= i_op) & (tri_applied <= i_top_guess)
    if np.count_nonzero(sel) < 50:
        raise RigError("resolution: too few rising calibration samples over the staircase range")
    gain_stair = float(np.polyfit(tri_applied[sel], tri["ref_displacement_m"][sel], 1)[0])
    if not gain_stair > 0:
        raise RigError(f"resolution: rising-branch gain {gain_stair:g} m/A is not positive")
    di = cfg.step_nm * 1e-9 / gain_stair
    cal_out = {
        "inputs": list(names),
        "degree": cfg.degree,
        "samples": int(target.size),
        "residual_rms_nm": float(np.sqrt(np.mean(resid**2)) * 1e9),
        "branch_offset_nm": branch_offset * 1e9,
        "probe_gain_um_per_a": gain_probe * 1e6,
        "staircase_gain_um_per_a": gain_stair * 1e6,
        "span_nm": float((target.max() - target.min()) * 1e9),
        "sensitivity_uv_per_nm": _sensitivity(models[(names, 1)]),
        "r_sensitivity_uv_per_nm": _sensitivity(models[(("r",), 1)]),
    }
    progress(
        f"calibration: inputs {','.join(names)}, residual {cal_out['residual_rms_nm']:.1f} nm RMS, "
        f"staircase gain {gain_stair * 1e6:.2f} um/A, step {di * 1e3:.4f} mA"
    )

    # --- 4. the staircase, from the triangle's bottom up
    rec.ramp(i_op, cfg.ramp_rate_a_per_s, "staircase start")
    n_settle = round(cfg.settle_s / dt)
    w = slice(n_settle, None)
    levels: dict[tuple, list] = {c: [] for c in candidates}
    trace = []
    t_off = 0.0
    for k in range(cfg.steps + 1):
        lv = rec.hold(cfg.settle_s + cfg.average_s, f"level {k}", i_op + k * di)
        _check_flags(lv, f"level {k}")
        have_true = bool(np.all(np.isfinite(lv["true_m"])))
        for c, m in models.items():
            entry = {"laser_m": lv["ref_displacement_m"][w], "sensed_m": m.predict(_features(lv, c[0]))[w]}
            if have_true:
                entry["true_m"] = lv["true_m"][w]
            levels[c].append(entry)
        n = lv["current_a"].size
        trace.append(
            {
                "t_s": t_off + dt * np.arange(n),
                "laser_m": lv["ref_displacement_m"],
                "sensed_m": model.predict(_features(lv, names)),
                "true_m": lv["true_m"],
            }
        )
        t_off += dt * n
        progress(f"level {k}/{cfg.steps}")
    scores = {
        c: score_staircase(
            levels[c],
            step_nm=cfg.step_nm,
            resolve_snr=cfg.resolve_snr,
            max_error_nm=cfg.max_error_nm,
            batches=cfg.batches,
        )
        for c in candidates
    }
    scored = scores[candidates[0]]
    alternatives = []
    for c in candidates[1:]:
        sm = scores[c]["summary"]
        alternatives.append(
            {
                "inputs": list(c[0]),
                "degree": c[1],
                **{
                    k: sm[k]
                    for k in (
                        "max_abs_err_nm",
                        "rms_err_nm",
                        "sensed_noise_nm",
                        "resolved_steps",
                        "steps",
                        "passes",
                    )
                },
            }
        )
    ref = float(np.mean(levels[candidates[0]][0]["laser_m"]))
    tr = {k: np.concatenate([t[k] for t in trace]) for k in trace[0]}
    return {
        "lockin": {
            "time_constant_s": tc,
            "order": order,
            "frequency_hz": applied.frequency_hz,
            "excitation_v": applied.excitation_v,
            "enbw_hz": enbw_hz(tc, order),
            "bandwidth_hz": math.sqrt(2.0 ** (1.0 / order) - 1.0) / (2.0 * math.pi * tc),
        },
        "operating_point": {**op, "laser_um": ref * 1e6},
        "calibration": cal_out,
        "staircase": {
            "step_current_ma": di * 1e3,
            "settle_s": cfg.settle_s,
            "average_s": cfg.average_s,
            "plateaus": scored["plateaus"],
            "steps": scored["steps"],
        },
        "summary": scored["summary"],
        "alternatives": alternatives,
        "trace": {
            "t_s": tr["t_s"],
            "laser_nm": (tr["laser_m"] - ref) * 1e9,
            "sensed_nm": (tr["sensed_m"] - ref) * 1e9,
            "true_nm": (tr["true_m"] - ref) * 1e9,
            "window_start_s": [
                cfg.settle_s + k * (cfg.settle_s + cfg.average_s) for k in range(cfg.steps + 1)
            ],
            "window_s": cfg.average_s,
        },
    }


def _sensitivity(model: "LocalPolynomial") -> float:
    """|d(lock-in inputs)/d(displacement)| in µV/nm from a linear map (its gradient g is s/|s|² for
    a sensitivity vector s)."""
    return float(1e-3 / np.linalg.norm(model.gradient()))


def _input_names(choice: str, rig: Rig, cal: dict) -> tuple[str, ...]:
    xy_ok = (
        rig.capabilities().has_lockin_phase
        and np.all(np.isfinite(cal["lockin_x_v"]))
        and np.all(np.isfinite(cal["lockin_y_v"]))
    )
    if choice == "xy" and not xy_ok:
        raise ConfigError(
            "resolution.inputs",
            "xy needs the lock-in's X and Y, which this rig does not deliver (use r or auto)",
        )
    if choice == "xy" or (choice == "auto" and xy_ok):
        return ("x", "y")
    if not np.all(np.isfinite(cal["lockin_r_v"])):
        raise RigError("resolution: the lock-in's R is not finite during the calibration")
    return ("r",)


# ------------------------------------------------------------------------------------------------
# Output
# ------------------------------------------------------------------------------------------------
def format_report(res: dict) -> str:
    li, op, cal, st, sm = (
        res[k] for k in ("lockin", "operating_point", "calibration", "staircase", "summary")
    )
    lines = [
        f"Self-sensing on a {sm['step_nm']:g} nm open-loop staircase (paper Fig. 9), rig {res['rig']}",
        f"  lock-in   TC {li['time_constant_s'] * 1e3:g} ms, order {li['order']} (-3 dB {li['bandwidth_hz']:.3g} Hz,"
        f" ENBW {li['enbw_hz']:.3g} Hz), f_s {li['frequency_hz']:g} Hz",
        f"  operating {op['current_a']:.4f} A ({op['found_by']}), laser {op['laser_um']:.3f} um",
        f"  map       local polynomial deg {cal['degree']} in {','.join(cal['inputs'])}: residual "
        f"{cal['residual_rms_nm']:.1f} nm RMS over {cal['span_nm']:.0f} nm, branch offset "
        f"{cal['branch_offset_nm']:+.2f} nm; sensitivity {cal['sensitivity_uv_per_nm']:.3f} uV/nm "
        f"(R alone {cal['r_sensitivity_uv_per_nm']:.3f})",
        f"  steps     {st['step_current_ma']:.4f} mA each (gain {cal['staircase_gain_um_per_a']:.2f} um/A); "
        f"hold {st['settle_s']:g} s + {st['average_s']:g} s scored",
        "",
        "  level   laser nm  sensed nm    true nm   err nm  err(true) nm  trace noise nm",
    ]
    for p in st["plateaus"]:
        true = f"{p['true_nm']:9.1f}" if "true_nm" in p else "      n/a"
        et = f"{p['error_true_nm']:+8.2f}" if "error_true_nm" in p else "     n/a"
        lines.append(
            f"  {p['level']:5d}  {p['laser_nm']:9.1f}  {p['sensed_nm']:9.1f}  {true}  "
            f"{p['error_nm']:+7.2f}      {et}        {p['sensed_noise_nm']:6.1f}"
        )
    lines += ["", "  step   laser nm  sensed nm   SNR  resolved"]
    for s in st["steps"]:
        lines.append(
            f"  {s['step']:4d}  {s['laser_nm']:9.1f}  {s['sensed_nm']:9.1f}  {s['snr']:5.1f}  "
            f"{'yes' if s['resolved'] else 'NO'}"
        )
    true_part = (
        f", vs true {sm['max_abs_err_true_nm']:.2f} nm max / {sm['rms_err_true_nm']:.2f} nm RMS"
        if "max_abs_err_true_nm" in sm
        else ""
    )
    lines += [
        "",
        f"  sensed vs laser: max |err| {sm['max_abs_err_nm']:.2f} nm, RMS {sm['rms_err_nm']:.2f} nm"
        f"{true_part}",
        f"  steps resolved: {sm['resolved_steps']}/{sm['steps']}; bar max |err| <= "
        f"{sm['max_error_bar_nm']:g} nm and every step resolved: {'PASS' if sm['passes'] else 'FAIL'}",
    ]
    if res["alternatives"]:
        lines.append("  other maps on the same data:")
        for alt in res["alternatives"]:
            lines.append(
                f"    {','.join(alt['inputs']):>4} deg {alt['degree']}: max |err| "
                f"{alt['max_abs_err_nm']:5.2f} nm, RMS {alt['rms_err_nm']:5.2f} nm, trace noise "
                f"{alt['sensed_noise_nm']:5.1f} nm, resolved {alt['resolved_steps']}/{alt['steps']}"
            )
    t = res.get("simulated_s", res.get("duration_s"))
    lines.append(
        f"  {t:.1f} s {'simulated' if 'simulated_s' in res else 'on the rig'} in {res['wall_s']:.1f} s wall"
    )
    return "\n".join(lines)


def write_plot(res: dict, path) -> None:
    """The staircase (laser, self-sensed, true; plateau means) and the per-level errors, PNG."""
    plt = require("matplotlib.pyplot", "plot", "resolution --plot")  # the [plot] extra

    tr, st, sm = res["trace"], res["staircase"], res["summary"]
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(9, 7), gridspec_kw={"height_ratios": [3, 1.3]})
    t = np.asarray(tr["t_s"])
    a1.plot(t, tr["laser_nm"], lw=0.3, color="0.75", label="laser (raw, 10 nm RMS)")
    a1.plot(t, tr["sensed_nm"], lw=0.8, color="C1", label="self-sensed")
    if np.any(np.isfinite(tr["true_nm"])):
        a1.plot(t, tr["true_nm"], lw=0.8, color="k", ls="--", label="true")
    for p, t0 in zip(st["plateaus"], tr["window_start_s"]):
        a1.hlines(
            p["laser_nm"],
            t0,
            t0 + tr["window_s"],
            color="C0",
            lw=2,
            label="laser plateau mean" if p["level"] == 0 else None,
        )
        a1.hlines(
            p["sensed_nm"],
            t0,
            t0 + tr["window_s"],
            color="C3",
            lw=1.2,
            label="self-sensed plateau mean" if p["level"] == 0 else None,
        )
    a1.set(
        xlabel="t (s)",
        ylabel="displacement (nm, re level 0)",
        title=f"{sm['step_nm']:g} nm staircase, TC {res['lockin']['time_constant_s'] * 1e3:g} ms "
        f"order {res['lockin']['order']}: max |sensed - laser| {sm['max_abs_err_nm']:.1f} nm, "
        f"{sm['resolved_steps']}/{sm['steps']} steps resolved",
    )
    lo = min(p["laser_nm"] for p in st["plateaus"]) - 3 * sm["step_nm"]
    hi = max(p["laser_nm"] for p in st["plateaus"]) + 3 * sm["step_nm"]
    a1.set_ylim(lo, hi)
    a1.legend(fontsize=7, loc="upper left")
    lv = [p["level"] for p in st["plateaus"]]
    a2.axhspan(
        -sm["max_error_bar_nm"],
        sm["max_error_bar_nm"],
        color="C2",
        alpha=0.12,
        label=f"bar ±{sm['max_error_bar_nm']:g} nm",
    )
    a2.plot(lv, [p["error_nm"] for p in st["plateaus"]], "o-", color="C3", label="sensed - laser")
    if "error_true_nm" in st["plateaus"][0]:
        a2.plot(
            lv, [p["error_true_nm"] for p in st["plateaus"]], "s--", color="k", ms=4, label="sensed - true"
        )
    a2.axhline(0, color="0.5", lw=0.5)
    a2.set(xlabel="level", ylabel="plateau error (nm)")
    a2.legend(fontsize=7, ncol=3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def jsonable(obj):
    """The result as JSON-ready values (numpy scalars to Python, non-finite floats to None)."""
    if isinstance(obj, dict):
        return {k: jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist())
    if isinstance(obj, (np.floating, float)):
        v = float(obj)
        return v if math.isfinite(v) else None
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    return obj
