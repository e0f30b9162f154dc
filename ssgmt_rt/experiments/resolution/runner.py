"""The resolution experiment through the loop: a recorder that plays command segments on any rig,
the zero-field search, then the operating point, the calibration triangle and the staircase
(:func:`run_resolution`)."""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass, replace
from typing import Callable

import numpy as np

from drivers.interface import DemodSettings, Flag, LockIn, Rig, RigError
from ssgmt_rt.config import ConfigError
from ssgmt_rt.experiments.resolution.analysis import (
    LocalPolynomial,
    enbw_hz,
    fit_local_polynomial,
    lockin_filter,
    score_staircase,
    zero_field_current,
)
from ssgmt_rt.experiments.resolution.config import ResolutionConfig
from ssgmt_rt.runtime.loop import Loop, RealClock, SimClock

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

#: The loop period ``ssgmt resolution`` opens the rig for (the project's 1 kHz loop).
PERIOD_S = 1e-3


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


@dataclass
class _Calibration:
    """What the calibration triangle gave: the map inputs, every candidate map, the scored one,
    the staircase's step current and the summary the result carries."""

    names: tuple[str, ...]
    candidates: list[tuple[tuple[str, ...], int]]
    models: dict[tuple, LocalPolynomial]
    step_a: float
    summary: dict


def _experiment(
    rig: Rig, rec: _Recorder, cfg: ResolutionConfig, applied: DemodSettings, progress: Progress
) -> dict:
    """The operating point, the calibration triangle, the staircase, then the result mapping."""
    op, base = _operating_point(rig, rec, cfg, progress)
    cal = _calibrate(rig, rec, cfg, applied, op["current_a"], base, progress)
    levels, trace = _staircase(rec, cfg, op["current_a"], cal, progress)
    return _result(cfg, applied, op, cal, levels, trace)


def _operating_point(
    rig: Rig, rec: _Recorder, cfg: ResolutionConfig, progress: Progress
) -> tuple[dict, dict[str, np.ndarray]]:
    """Step 2: the operating point, approached from below (rising branch), held after the coil's
    heat settled; returns it and the hold's record."""
    settle_thermal = getattr(rig, "settle_thermal", None)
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
    return op, base


def _calibrate(
    rig: Rig,
    rec: _Recorder,
    cfg: ResolutionConfig,
    applied: DemodSettings,
    i_op: float,
    base: dict[str, np.ndarray],
    progress: Progress,
) -> _Calibration:
    """Step 3: the gain probe, the calibration triangle, every candidate map fitted on it, and the
    staircase's step current from the rising branches' gain."""
    dt = rec.period_s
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
    wave, first_n = _triangle(rec.current_a, lo_a, hi_a, cfg.calibration_cycles, cfg.calibration_period_s, dt)
    tri = rec.play(wave, "calibration triangle")
    _check_flags(tri, "calibration triangle")
    # the laser is filtered from the operating-point hold on, so that its filter and the lock-in's
    # are both settled when the fitted record (probe and triangle) begins
    cal = _concat([base, probe, tri])
    keep = slice(base["command_a"].size, None)

    names = _input_names(cfg.inputs, rig, cal)
    laser_f = lockin_filter(cal["ref_displacement_m"], dt, applied.time_constant_s, applied.order)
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
    resid = models[candidates[0]].predict(_features(cal, names)[keep]) - target
    # which samples were on a rising current (the applied current is command n - 1)
    slope = np.gradient(_applied(cal))[keep]
    rising, falling = slope > 0, slope < 0
    branch_offset = (
        float(np.mean(resid[rising]) - np.mean(resid[falling]))
        if rising.any() and falling.any()
        else math.nan
    )
    gain_stair = _staircase_gain(tri, first_n, i_op, i_op + span_m / gain_probe)
    di = cfg.step_nm * 1e-9 / gain_stair
    summary = {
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
        f"calibration: inputs {','.join(names)}, residual {summary['residual_rms_nm']:.1f} nm RMS, "
        f"staircase gain {gain_stair * 1e6:.2f} um/A, step {di * 1e3:.4f} mA"
    )
    return _Calibration(names, candidates, models, di, summary)


def _triangle(
    from_a: float, lo_a: float, hi_a: float, cycles: int, period_s: float, dt: float
) -> tuple[np.ndarray, int]:
    """The calibration triangle's command: down from ``from_a`` to ``lo_a``, then ``cycles``
    triangles between ``lo_a`` and ``hi_a``; and the number of samples of that first descent."""
    half = max(2, round(0.5 * period_s / dt))
    down = np.linspace(hi_a, lo_a, half + 1)[1:]
    up = np.linspace(lo_a, hi_a, half + 1)[1:]
    first = np.linspace(from_a, lo_a, max(2, round(abs(from_a - lo_a) / (hi_a - lo_a) * half)) + 1)[1:]
    return np.concatenate([first] + [np.concatenate([up, down])] * cycles), first.size


def _staircase_gain(tri: dict[str, np.ndarray], first_n: int, i_op: float, i_top_guess: float) -> float:
    """The staircase's gain (m/A): the secant of the triangle's rising branches between the
    operating current and the top step (``first_n``: the samples of the first descent)."""
    tri_applied = _applied(tri)
    tri_rising = np.gradient(tri_applied) > 0
    tri_rising[:first_n] = False  # the first descent, and its turn
    sel = tri_rising & (tri_applied >= i_op) & (tri_applied <= i_top_guess)
    if np.count_nonzero(sel) < 50:
        raise RigError("resolution: too few rising calibration samples over the staircase range")
    gain_stair = float(np.polyfit(tri_applied[sel], tri["ref_displacement_m"][sel], 1)[0])
    if not gain_stair > 0:
        raise RigError(f"resolution: rising-branch gain {gain_stair:g} m/A is not positive")
    return gain_stair


def _staircase(
    rec: _Recorder, cfg: ResolutionConfig, i_op: float, cal: _Calibration, progress: Progress
) -> tuple[dict[tuple, list], list[dict]]:
    """Step 4: the staircase from the triangle's bottom up; per candidate map the plateaus'
    windows (laser, sensed, true), and the trace of the scored map."""
    dt = rec.period_s
    rec.ramp(i_op, cfg.ramp_rate_a_per_s, "staircase start")
    n_settle = round(cfg.settle_s / dt)
    w = slice(n_settle, None)
    model = cal.models[cal.candidates[0]]
    levels: dict[tuple, list] = {c: [] for c in cal.candidates}
    trace = []
    t_off = 0.0
    for k in range(cfg.steps + 1):
        lv = rec.hold(cfg.settle_s + cfg.average_s, f"level {k}", i_op + k * cal.step_a)
        _check_flags(lv, f"level {k}")
        have_true = bool(np.all(np.isfinite(lv["true_m"])))
        for c, m in cal.models.items():
            entry = {"laser_m": lv["ref_displacement_m"][w], "sensed_m": m.predict(_features(lv, c[0]))[w]}
            if have_true:
                entry["true_m"] = lv["true_m"][w]
            levels[c].append(entry)
        n = lv["current_a"].size
        trace.append(
            {
                "t_s": t_off + dt * np.arange(n),
                "laser_m": lv["ref_displacement_m"],
                "sensed_m": model.predict(_features(lv, cal.names)),
                "true_m": lv["true_m"],
            }
        )
        t_off += dt * n
        progress(f"level {k}/{cfg.steps}")
    return levels, trace


_ALTERNATIVE_KEYS = ("max_abs_err_nm", "rms_err_nm", "sensed_noise_nm", "resolved_steps", "steps", "passes")


def _result(
    cfg: ResolutionConfig,
    applied: DemodSettings,
    op: dict,
    cal: _Calibration,
    levels: dict[tuple, list],
    trace: list[dict],
) -> dict:
    """Every candidate map scored on the staircase; the result mapping of the scored one, with the
    others' summaries as ``alternatives``."""
    tc, order = applied.time_constant_s, applied.order
    candidates = cal.candidates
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
    alternatives = [
        {
            "inputs": list(c[0]),
            "degree": c[1],
            **{k: scores[c]["summary"][k] for k in _ALTERNATIVE_KEYS},
        }
        for c in candidates[1:]
    ]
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
        "calibration": cal.summary,
        "staircase": {
            "step_current_ma": cal.step_a * 1e3,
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
