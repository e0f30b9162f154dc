"""``ssgmt characterize``: the paper's rig experiments (section 5.2-5.3) on the simulated rig.

    ssgmt characterize [--config FILE] [--json] [--plot DIR]

Runs in simulated time, open loop at the rig interface; the analysis functions are pure and
tested on their own. The experiments and the figures they make: docs/RESULTS.md, "Rig characterisation".
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from drivers.interface import Flag
from drivers.sim.rig import SimRig
from ssgmt_rt.extras import require

# ---- experiment protocols (shared with scripts/fit_sensing.py, which calibrates to them) ----
#: Fig. 8: from the bias point down to SWEEP_START_KAM, then up through these H_a (kA/m)
SWEEP_START_KAM = 2.0
SWEEP_H_A_KAM = (
    2.0,
    5.0,
    8.0,
    11.0,
    14.0,
    17.0,
    20.0,
    25.0,
    30.0,
    35.0,
    40.0,
    50.0,
    60.0,
    70.0,
    80.0,
    90.0,
    100.0,
)
SWEEP_TARGET_KAM = (17.0, 100.0)
SWEEP_FREQUENCIES_HZ = (850.0, 900.0, 950.0, 1000.0, 1050.0)
#: Fig. 7: from the bias point down to RESONANCE_START_KAM, then up through these H_a (kA/m)
RESONANCE_START_KAM = 10.0
RESONANCE_H_A_KAM = (10.0, 15.0, 17.0, 20.0, 22.0, 25.0, 30.0, 40.0, 50.0, 70.0, 100.0)
RESONANCE_F_MIN_HZ, RESONANCE_F_MAX_HZ = 750.0, 1250.0
RESONANCE_F_STEP_HZ = 10.0
#: Fig. 9
STAIRCASE_H_A_KAM = 20.0
STAIRCASE_STEP_NM = 45.0
STAIRCASE_STEPS = 8
STAIRCASE_HOLD_S = 0.3
#: Fig. 10
BANDWIDTH_TEMPERATURES_C = (22.0, 40.0, 70.0)
BANDWIDTH_H_A_KAM = 25.0
BANDWIDTH_CURRENT_RMS_A = 0.02
BANDWIDTH_BAND_HZ = (0.1, 100.0)
BANDWIDTH_RECORD_S = 12.0
FIR_TAPS = 20
#: Fig. 12
LOOP_H_A_KAM = 25.0
LOOP_CURRENT_A = (0.4, 2.0)
LOOP_FREQUENCIES_HZ = (0.5, 1.0, 5.0, 10.0)
LOOP_CALIBRATION_HZ = 0.1
LOOP_INPUT_RANGE_V = 3.0

TICK_S = 1e-3
RAMP_KAM_PER_S = 40.0


def print_progress(msg: str) -> None:
    """Progress on stderr (the default of the command line)."""
    print(f"characterize: {msg}", file=sys.stderr, flush=True)


# ------------------------------------------------------------------------------- pure analysis
def peak_frequency(freqs_hz, r) -> tuple[float, bool]:
    """The frequency of the largest ``r`` on a uniform grid, refined by a parabola through the
    peak and its neighbours; ``inside`` is False when the peak sits at an end of the grid."""
    f = np.asarray(freqs_hz, float)
    r = np.asarray(r, float)
    k = int(np.argmax(r))
    if k == 0 or k == len(r) - 1:
        return float(f[k]), False
    y0, y1, y2 = r[k - 1], r[k], r[k + 1]
    den = y0 - 2.0 * y1 + y2
    off = 0.5 * (y0 - y2) / den if den != 0 else 0.0
    return float(f[k] + off * (f[k + 1] - f[k])), True


def fir_fit(u, y, taps: int = FIR_TAPS) -> np.ndarray:
    """Least-squares FIR ``y[n] = sum_k h[k] u[n-k]`` (means and linear trends removed first)."""
    u = _detrend(np.asarray(u, float))
    y = _detrend(np.asarray(y, float))
    if len(u) != len(y) or len(u) < 10 * taps:
        raise ValueError(f"fir_fit: need equal-length records of at least {10 * taps} samples")
    windows = np.lib.stride_tricks.sliding_window_view(u, taps)[:, ::-1]  # row n: u[n+taps-1-k]
    h, *_ = np.linalg.lstsq(windows, y[taps - 1 :], rcond=None)
    return h


def _detrend(v: np.ndarray) -> np.ndarray:
    t = np.arange(len(v), dtype=float)
    a, b = np.polyfit(t, v, 1)
    return v - (a * t + b)


def fir_response(h, freqs_hz, sample_hz: float = 1.0 / TICK_S) -> np.ndarray:
    """Complex frequency response of FIR ``h`` at ``freqs_hz``."""
    k = np.arange(len(h))
    return np.exp(-2j * np.pi * np.outer(np.asarray(freqs_hz, float), k) / sample_hz) @ np.asarray(h)


def flat_to_hz(freqs_hz, gain, tol_db: float = 3.0) -> float:
    """The highest frequency up to which ``gain`` stays within ±tol_db of its first value."""
    f = np.asarray(freqs_hz, float)
    g = np.abs(np.asarray(gain))
    db = 20.0 * np.log10(g / g[0])
    bad = np.nonzero(np.abs(db) > tol_db)[0]
    return float(f[-1] if len(bad) == 0 else f[max(bad[0] - 1, 0)])


def loop_width(current, x, inner: float = 0.8) -> float:
    """The largest vertical distance between the rising and falling branches of one cycle of
    ``x`` against ``current`` over the middle ``inner`` fraction of the current range."""
    i = np.asarray(current, float)
    x = np.asarray(x, float)
    k_lo, k_hi = int(np.argmin(i)), int(np.argmax(i))
    if k_lo < k_hi:
        rise = slice(k_lo, k_hi + 1)
        fall = np.r_[k_hi : len(i), 0 : k_lo + 1]
    else:
        fall = slice(k_hi, k_lo + 1)
        rise = np.r_[k_lo : len(i), 0 : k_hi + 1]
    lo, hi = i[k_lo], i[k_hi]
    mid, half = 0.5 * (lo + hi), 0.5 * inner * (hi - lo)
    grid = np.linspace(mid - half, mid + half, 101)
    xr = _branch(i[rise], x[rise], grid)
    xf = _branch(i[fall], x[fall], grid)
    return float(np.max(np.abs(xf - xr)))


def _branch(i, x, grid):
    order = np.argsort(i, kind="stable")
    return np.interp(grid, i[order], x[order])


def monotonic_span(x, r) -> float:
    """The displacement span of the longest run of consecutive points over which ``r`` falls."""
    best, start = 0.0, 0
    for k in range(1, len(r)):
        if r[k] >= r[k - 1]:
            start = k
        best = max(best, abs(x[k] - x[start]))
    return float(best)


# ------------------------------------------------------------------------------ the bench
class Bench:
    """Drives the simulated rig open loop, one tick per sample, and records what it reads."""

    def __init__(self, rig):
        self.rig = rig
        self.current_a = 0.0
        self.overloads = 0  # samples flagged LOCKIN_OVERLOAD so far

    def run(self, currents) -> dict[str, np.ndarray]:
        """Write each current for one tick; returns arrays of the samples read."""
        rig = self.rig
        n = len(currents)
        out = {
            k: np.empty(n)
            for k in ("t_s", "current_a", "x_m", "r_v", "theta_rad", "temperature_c", "true_x_m")
        }
        overload = 0
        t, cur, xl, rv, th, tc, tx = (
            out[k] for k in ("t_s", "current_a", "x_m", "r_v", "theta_rad", "temperature_c", "true_x_m")
        )
        for k, c in enumerate(currents):
            c = float(c)
            rig.write(c)
            s = rig.read()
            t[k], cur[k], xl[k], rv[k] = s.t_s, s.current_a, s.ref_displacement_m, s.lockin_r_v
            th[k], tc[k] = s.lockin_theta_rad, s.temperature_c
            tx[k] = rig.true_displacement_m()
            if s.flags & Flag.LOCKIN_OVERLOAD:
                overload += 1
        self.overloads += overload
        if n:
            self.current_a = float(currents[-1])
        return out

    def hold(self, duration_s: float) -> dict[str, np.ndarray]:
        return self.run(np.full(max(1, round(duration_s / TICK_S)), self.current_a))

    def ramp_to(self, current_a: float, rate_a_per_s: float) -> dict[str, np.ndarray]:
        n = max(1, math.ceil(abs(current_a - self.current_a) / (rate_a_per_s * TICK_S)))
        return self.run(np.linspace(self.current_a, current_a, n + 1)[1:])

    def field_current(self, h_a_kam: float) -> float:
        """The coil current for an applied field (the coil constant, as on the bench)."""
        return self.rig.plant.current_for_field_a(h_a_kam * 1e3)

    def ramp_to_field(self, h_a_kam: float, rate_kam_per_s: float = RAMP_KAM_PER_S):
        per_a = self.field_current(1.0) - self.field_current(0.0)  # A per kA/m
        return self.ramp_to(self.field_current(h_a_kam), rate_kam_per_s * abs(per_a))

    def set_frequency(self, f_hz: float) -> None:
        li = self.rig.lockin
        li.configure(replace(li.settings(), frequency_hz=float(f_hz)))

    def set_input_range(self, range_v: float) -> None:
        li = self.rig.lockin
        li.configure(replace(li.settings(), input_range_v=float(range_v)))

    def set_filter(self, time_constant_s: float, order: int) -> None:
        li = self.rig.lockin
        li.configure(replace(li.settings(), time_constant_s=time_constant_s, order=order))


def _mean(rec, key, last_s=None) -> float:
    v = rec[key]
    if last_s is not None:
        v = v[-max(1, round(last_s / TICK_S)) :]
    return float(np.mean(v))


# --------------------------------------------------------------------------- the experiments
def experiment_sweep(bench: Bench) -> dict:
    """Fig. 8: R at five f_s and the displacement along a rising H_a sweep."""
    bench.ramp_to_field(SWEEP_START_KAM)
    bench.hold(0.05)
    rows = {f: [] for f in SWEEP_FREQUENCIES_HZ}
    x_um, theta = [], []
    for h in SWEEP_H_A_KAM:
        bench.ramp_to_field(h)
        bench.hold(0.02)
        xs = []
        for f in SWEEP_FREQUENCIES_HZ:
            bench.set_frequency(f)
            bench.hold(0.012)
            rec = bench.hold(0.010)
            rows[f].append(_mean(rec, "r_v") * 1e3)
            xs.append(_mean(rec, "x_m"))
            if f == 950.0:
                theta.append(_mean(rec, "theta_rad"))
        x_um.append(float(np.mean(xs)) * 1e6)
    bench.set_frequency(950.0)
    span = {str(int(f)): monotonic_span(x_um, rows[f]) for f in SWEEP_FREQUENCIES_HZ}
    return {
        "h_a_kam": list(SWEEP_H_A_KAM),
        "displacement_um": x_um,
        "r_mv": rows[950.0],
        "theta_rad": theta,
        "r_mv_by_frequency": {str(int(f)): rows[f] for f in SWEEP_FREQUENCIES_HZ},
        "monotonic_span_um": span,
        "most_monotonic_hz": float(max(SWEEP_FREQUENCIES_HZ, key=lambda f: span[str(int(f))])),
        "sensitivity_mv_per_um": _sensitivity(x_um, rows[950.0]),
    }


def _sensitivity(x_um, r_mv) -> float:
    i0, i1 = (SWEEP_H_A_KAM.index(h) for h in SWEEP_TARGET_KAM)
    return float(abs(r_mv[i1] - r_mv[i0]) / abs(x_um[i1] - x_um[i0]))


def experiment_stroke(bench: Bench) -> dict:
    """After the sweep: on to the amplifier's largest output current, then back to the bias."""
    limit = bench.rig.amplifier.current_limit_a
    bench.ramp_to(limit, 2.0)
    rec = bench.hold(0.2)
    x_max = _mean(rec, "x_m", 0.1)
    i_max = _mean(rec, "current_a", 0.1)
    h_max = bench.rig.plant.applied_field_am(i_max) / 1e3
    bench.ramp_to_field(25.0)
    return {"max_current_a": i_max, "h_a_kam": h_max, "displacement_um": x_max * 1e6}


def experiment_resonance(bench: Bench) -> dict:
    """Fig. 7: R against f_s at rising H_a; f_sr where R peaks."""
    freqs = np.arange(RESONANCE_F_MIN_HZ, RESONANCE_F_MAX_HZ + 0.5 * RESONANCE_F_STEP_HZ, RESONANCE_F_STEP_HZ)
    bench.ramp_to_field(RESONANCE_START_KAM)
    curves, f_sr, inside = [], [], []
    for h in RESONANCE_H_A_KAM:
        bench.ramp_to_field(h)
        bench.hold(0.02)
        r = []
        for f in freqs:
            bench.set_frequency(f)
            bench.hold(0.008)
            r.append(_mean(bench.hold(0.004), "r_v") * 1e3)
        fp, ok = peak_frequency(freqs, r)
        curves.append(r)
        f_sr.append(fp)
        inside.append(ok)
    bench.set_frequency(950.0)
    k = int(np.argmin(f_sr))
    return {
        "h_a_kam": list(RESONANCE_H_A_KAM),
        "f_sr_hz": f_sr,
        "inside_sweep": inside,
        "min_f_sr_hz": f_sr[k],
        "min_at_h_a_kam": RESONANCE_H_A_KAM[k],
        "frequency_hz": freqs.tolist(),
        "r_mv": curves,
    }


def experiment_staircase(bench: Bench) -> dict:
    """Fig. 9: 45 nm open-loop steps at 20 kA/m (rising branch), long lock-in time constant."""
    rig = bench.rig
    saved = rig.lockin.settings()
    bench.set_filter(10e-3, 4)
    bench.ramp_to_field(STAIRCASE_H_A_KAM - 5.0)
    bench.ramp_to_field(STAIRCASE_H_A_KAM - 0.5)
    # probe the local slope on the way up (laser), the way an experimenter sizes the steps
    rec0 = bench.hold(0.2)
    i0, x0 = bench.current_a, _mean(rec0, "x_m", 0.1)
    bench.ramp_to_field(STAIRCASE_H_A_KAM, 5.0)
    rec1 = bench.hold(0.2)
    i1, x1 = bench.current_a, _mean(rec1, "x_m", 0.1)
    slope = (x1 - x0) / (i1 - i0)  # m per A
    di = STAIRCASE_STEP_NM * 1e-9 / slope
    rig.settle_thermal()
    bench.hold(0.2)
    plateaus_x, plateaus_r, noise = [], [], []
    t_trace, x_trace, r_trace = [], [], []
    for k in range(STAIRCASE_STEPS + 1):
        rec = bench.run(np.full(round(STAIRCASE_HOLD_S / TICK_S), i1 + k * di))
        tail = slice(-round(0.2 / TICK_S), None)
        plateaus_x.append(float(np.mean(rec["x_m"][tail])))
        plateaus_r.append(float(np.mean(rec["r_v"][tail])))
        noise.append(float(np.std(rec["x_m"][tail])))
        t_trace.append(rec["t_s"])
        x_trace.append(rec["x_m"])
        r_trace.append(rec["r_v"])
    rig.lockin.configure(saved)
    laser_steps = np.diff(plateaus_x) * 1e9
    r_steps = np.diff(plateaus_r) * 1e6
    noise_nm = float(np.mean(noise)) * 1e9
    # self-sensing with a local linear calibration (R slope per laser metre over the staircase)
    px, pr = np.asarray(plateaus_x), np.asarray(plateaus_r)
    a, b = np.polyfit(pr, px, 1)
    sensed = a * pr + b
    resolved = bool(
        np.all(laser_steps > 2.0 * noise_nm)
        and np.all(np.abs(laser_steps - STAIRCASE_STEP_NM) < 0.5 * STAIRCASE_STEP_NM)
    )
    t = np.concatenate(t_trace)
    return {
        "step_nm": STAIRCASE_STEP_NM,
        "h_a_kam": STAIRCASE_H_A_KAM,
        "step_current_ma": di * 1e3,
        "laser_step_nm": laser_steps.tolist(),
        "r_step_uv": r_steps.tolist(),
        "laser_noise_nm": noise_nm,
        "resolved": resolved,
        "sensed_max_error_nm": float(np.max(np.abs(sensed - px)) * 1e9),
        "trace": {
            "t_s": (t - t[0]).tolist(),
            "x_um": (np.concatenate(x_trace) * 1e6).tolist(),
            "r_mv": (np.concatenate(r_trace) * 1e3).tolist(),
        },
    }


def random_current(n: int, rms_a: float, band_hz, rng: np.random.Generator) -> np.ndarray:
    """Band-limited Gaussian current (Butterworth band-pass, forward-backward), scaled to rms_a."""
    import scipy.signal  # heavy import, needed only here

    sos = scipy.signal.butter(4, band_hz, btype="bandpass", fs=1.0 / TICK_S, output="sos")
    w = scipy.signal.sosfiltfilt(sos, rng.standard_normal(n + 4000))[2000:-2000]
    return w * (rms_a / np.std(w))


def experiment_bandwidth(bench: Bench, seed: int) -> dict:
    """Fig. 10: 20-tap FIR from a 0.1-100 Hz random current, at three ambient temperatures."""
    rig = bench.rig
    rng = np.random.default_rng([seed, 10])
    freqs = np.logspace(math.log10(BANDWIDTH_BAND_HZ[0]), math.log10(BANDWIDTH_BAND_HZ[1]), 61)
    out = {
        "temperature_c": list(BANDWIDTH_TEMPERATURES_C),
        "flat_to_hz": [],
        "sensed_flat_to_hz": [],
        "dc_gain_um_per_a": [],
        "frequency_hz": freqs.tolist(),
        "gain_db": [],
        "sensed_gain_db": [],
    }
    n = round(BANDWIDTH_RECORD_S / TICK_S)
    for temp in BANDWIDTH_TEMPERATURES_C:
        rig.set_ambient_c(temp)
        bench.ramp_to_field(BANDWIDTH_H_A_KAM)
        rig.settle_thermal()
        i0 = bench.field_current(BANDWIDTH_H_A_KAM)  # the bias field at this temperature
        bench.ramp_to(i0, 1.0)
        bench.hold(0.3)
        rec = bench.run(i0 + random_current(n, BANDWIDTH_CURRENT_RMS_A, BANDWIDTH_BAND_HZ, rng))
        bench.ramp_to(i0, 1.0)
        h = fir_fit(rec["current_a"], rec["x_m"])
        g = fir_response(h, freqs)
        hs = fir_fit(rec["current_a"], rec["r_v"])
        gs = fir_response(hs, freqs)
        out["flat_to_hz"].append(flat_to_hz(freqs, g))
        out["sensed_flat_to_hz"].append(flat_to_hz(freqs, gs))
        out["dc_gain_um_per_a"].append(float(np.sum(h)) * 1e6)
        out["gain_db"].append((20 * np.log10(np.abs(g) / abs(g[0]))).tolist())
        out["sensed_gain_db"].append((20 * np.log10(np.abs(gs) / abs(gs[0]))).tolist())
    rig.set_ambient_c(BANDWIDTH_TEMPERATURES_C[0])
    rig.settle_thermal()
    return out


def experiment_loops(bench: Bench) -> dict:
    """Fig. 12: hysteresis loops at 0.5-10 Hz, displacement sensed through the lock-in."""
    rig = bench.rig
    bench.ramp_to_field(LOOP_H_A_KAM)
    i_bias = bench.field_current(LOOP_H_A_KAM)
    lo, hi = i_bias + LOOP_CURRENT_A[0], i_bias + LOOP_CURRENT_A[1]
    mid, amp = 0.5 * (lo + hi), 0.5 * (hi - lo)
    rig.settle_thermal(math.sqrt(mid**2 + 0.5 * amp**2))
    saved = rig.lockin.settings()
    bench.set_input_range(LOOP_INPUT_RANGE_V)  # the coil's induced voltage reaches ~2 V at 10 Hz
    bench.ramp_to(lo, 1.0)

    def cycles(f_hz, n_cycles):
        t = np.arange(1, round(n_cycles / f_hz / TICK_S) + 1) * TICK_S
        return bench.run(mid - amp * np.cos(2 * np.pi * f_hz * t))

    # static calibration of R → displacement on a 0.1 Hz cycle (against the laser)
    cal = cycles(LOOP_CALIBRATION_HZ, 1)
    coef = np.polyfit(cal["r_v"], cal["x_m"], 3)
    out = {"frequency_hz": list(LOOP_FREQUENCIES_HZ), "width_um": [], "laser_width_um": [], "loops": []}
    for f in LOOP_FREQUENCIES_HZ:
        rec = cycles(f, 2)
        last = slice(len(rec["t_s"]) // 2, None)
        i, x_l = rec["current_a"][last], rec["x_m"][last]
        x_s = np.polyval(coef, rec["r_v"][last])
        out["width_um"].append(loop_width(i, x_s) * 1e6)
        out["laser_width_um"].append(loop_width(i, x_l) * 1e6)
        out["loops"].append(
            {
                "current_a": i[::5].tolist(),
                "sensed_um": (x_s[::5] * 1e6).tolist(),
                "laser_um": (x_l[::5] * 1e6).tolist(),
            }
        )
    bench.ramp_to(i_bias, 1.0)
    rig.lockin.configure(saved)
    return out


def characterize(config_path=None, progress=print_progress) -> dict:
    """Run every experiment on a fresh simulated rig; returns the result mapping."""
    rig = SimRig.from_file(config_path)
    rig.open(TICK_S)
    rig.enable_output(True)
    rig.settle_thermal()
    bench = Bench(rig)
    bench.hold(0.1)
    result: dict = {}
    wall = time.perf_counter()
    steps = (
        ("sweep_950hz", lambda: experiment_sweep(bench)),
        ("stroke", lambda: experiment_stroke(bench)),
        ("resonance", lambda: experiment_resonance(bench)),
        ("staircase", lambda: experiment_staircase(bench)),
        ("bandwidth", lambda: experiment_bandwidth(bench, rig.config.seed)),
        ("loop_width", lambda: experiment_loops(bench)),
    )
    for name, fn in steps:
        t0, w0, o0 = rig.time_s, time.perf_counter(), bench.overloads
        result[name] = fn()
        result[name]["lockin_overload_samples"] = bench.overloads - o0
        progress(f"{name}: {rig.time_s - t0:.1f} s simulated in {time.perf_counter() - w0:.1f} s")
    rig.close()
    result["simulated_s"] = rig.time_s
    result["wall_s"] = time.perf_counter() - wall
    result["seed"] = rig.config.seed
    return result


# ------------------------------------------------------------------------------------ output
def format_report(res: dict) -> str:
    sw, rs, st, bw, lw, sk = (
        res[k] for k in ("sweep_950hz", "resonance", "staircase", "bandwidth", "loop_width", "stroke")
    )
    i17, i100 = (sw["h_a_kam"].index(h) for h in SWEEP_TARGET_KAM)
    lines = [
        "SSGMT simulated rig: characterisation (paper section 5.2-5.3)",
        "",
        "Fig. 8  quasi-static sweep at f_s = 950 Hz (rising H_a)       target",
        f"  displacement 17 -> 100 kA/m   {sw['displacement_um'][i17]:6.1f} -> {sw['displacement_um'][i100]:6.1f} um"
        "   13.6 -> 95.6 um",
        f"  lock-in R    17 -> 100 kA/m   {sw['r_mv'][i17]:6.1f} -> {sw['r_mv'][i100]:6.1f} mV"
        "   345.6 -> 185.7 mV",
        f"  sensitivity                   {sw['sensitivity_mv_per_um']:6.2f} mV/um          1.95 mV/um",
        "  monotonic span of R vs x:     "
        + ", ".join(f"{f} Hz {v:.0f} um" for f, v in sw["monotonic_span_um"].items())
        + f"  (most: {sw['most_monotonic_hz']:.0f} Hz)",
        "",
        "  H_a kA/m   x um    R mV @850   900    950   1000   1050",
    ]
    for k, h in enumerate(sw["h_a_kam"]):
        rr = "  ".join(f"{sw['r_mv_by_frequency'][str(int(f))][k]:6.1f}" for f in SWEEP_FREQUENCIES_HZ)
        lines.append(f"  {h:7.1f}  {sw['displacement_um'][k]:6.2f}   {rr}")
    lines += ["", "Fig. 7  self-sensing resonance f_sr (f_s swept 750-1250 Hz, H_s = 100 A/m)"]
    for h, f, ok in zip(rs["h_a_kam"], rs["f_sr_hz"], rs["inside_sweep"]):
        lines.append(f"  H_a {h:6.1f} kA/m   f_sr {f:7.1f} Hz" + ("" if ok else "  (at the sweep end)"))
    lines.append(
        f"  minimum {rs['min_f_sr_hz']:.1f} Hz at H_a = {rs['min_at_h_a_kam']:.0f} kA/m"
        "   (target: near 20 kA/m at ~950 Hz)"
    )
    lines += [
        "",
        f"Fig. 9  open-loop staircase at {st['h_a_kam']:.0f} kA/m, {st['step_nm']:.0f} nm steps "
        f"({st['step_current_ma']:.3f} mA each)",
        "  laser steps nm  " + " ".join(f"{v:5.1f}" for v in st["laser_step_nm"]),
        "  R steps uV      " + " ".join(f"{v:5.1f}" for v in st["r_step_uv"]),
        f"  laser noise {st['laser_noise_nm']:.1f} nm RMS; resolved: {st['resolved']}; self-sensing "
        f"(linear in R) max error {st['sensed_max_error_nm']:.1f} nm",
        "",
        "Fig. 10 small-signal bandwidth (20-tap FIR, 0.1-100 Hz random current)",
    ]
    for t, f, fs_, g in zip(
        bw["temperature_c"], bw["flat_to_hz"], bw["sensed_flat_to_hz"], bw["dc_gain_um_per_a"]
    ):
        lines.append(
            f"  {t:4.0f} °C   flat (±3 dB) to {f:5.1f} Hz (laser), {fs_:5.1f} Hz (R); gain {g:6.1f} um/A"
        )
    lines += ["", "Fig. 12 hysteresis loop width (0.4-2 A above 25 kA/m)"]
    for f, w, wl in zip(lw["frequency_hz"], lw["width_um"], lw["laser_width_um"]):
        lines.append(f"  {f:5.1f} Hz   sensed {w:6.2f} um   laser {wl:6.2f} um")
    lines += [
        "",
        f"Stroke  {sk['displacement_um']:.1f} um at {sk['max_current_a']:.2f} A "
        f"(H_a {sk['h_a_kam']:.0f} kA/m), from the unmagnetised rod   (target >= 95 um)",
        "",
        f"{res['simulated_s']:.1f} s simulated in {res['wall_s']:.1f} s (seed {res['seed']})",
    ]
    return "\n".join(lines)


def write_plots(res: dict, directory) -> list[Path]:
    """The figures as PNG files in ``directory``; returns their paths."""
    plt = require("matplotlib.pyplot", "plot", "characterize --plot")  # the [plot] extra

    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    paths = []

    def save(fig, name):
        p = d / name
        fig.tight_layout()
        fig.savefig(p, dpi=110)
        plt.close(fig)
        paths.append(p)

    rs = res["resonance"]
    fig, ax = plt.subplots(figsize=(7, 4.5))
    colours = plt.cm.viridis(np.linspace(0.0, 0.95, len(rs["h_a_kam"])))
    for h, r, col in zip(rs["h_a_kam"], rs["r_mv"], colours):
        ax.plot(rs["frequency_hz"], r, color=col, label=f"{h:.0f} kA/m")
    ax.set(xlabel="f_s (Hz)", ylabel="R (mV)", title="Fig. 7: self-sensing signal vs f_s")
    ax.legend(fontsize=7, ncol=2)
    save(fig, "fig07_resonance.png")

    sw = res["sweep_950hz"]
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4.5))
    for f, r in sw["r_mv_by_frequency"].items():
        a1.plot(sw["h_a_kam"], r, marker="o", ms=3, label=f"{f} Hz")
        a2.plot(sw["displacement_um"], r, marker="o", ms=3, label=f"{f} Hz")
    a1.set(xlabel="H_a (kA/m)", ylabel="R (mV)", title="Fig. 8a: R vs driving field")
    a2.set(xlabel="displacement (µm)", ylabel="R (mV)", title="Fig. 8b: R vs displacement")
    a1.legend(fontsize=8)
    save(fig, "fig08_sweep.png")

    st = res["staircase"]
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    a1.plot(st["trace"]["t_s"], st["trace"]["x_um"], lw=0.5)
    a1.set(ylabel="laser (µm)", title=f"Fig. 9: {st['step_nm']:.0f} nm open-loop steps")
    a2.plot(st["trace"]["t_s"], st["trace"]["r_mv"], lw=0.5, color="C1")
    a2.set(xlabel="t (s)", ylabel="R (mV)")
    save(fig, "fig09_staircase.png")

    bw = res["bandwidth"]
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for t, g, gs in zip(bw["temperature_c"], bw["gain_db"], bw["sensed_gain_db"]):
        (line,) = ax.semilogx(bw["frequency_hz"], g, label=f"{t:.0f} °C laser")
        ax.semilogx(bw["frequency_hz"], gs, ls="--", color=line.get_color(), label=f"{t:.0f} °C R")
    ax.axhline(-3, color="grey", lw=0.5)
    ax.axhline(3, color="grey", lw=0.5)
    ax.set(xlabel="f (Hz)", ylabel="gain re 0.1 Hz (dB)", title="Fig. 10: frequency response")
    ax.legend(fontsize=8)
    save(fig, "fig10_bandwidth.png")

    lw = res["loop_width"]
    fig, axes = plt.subplots(1, len(lw["frequency_hz"]), figsize=(14, 4), sharey=True)
    for ax, f, loop, w in zip(axes, lw["frequency_hz"], lw["loops"], lw["width_um"]):
        ax.plot(loop["current_a"], loop["sensed_um"], label="self-sensed")
        ax.plot(loop["current_a"], loop["laser_um"], lw=0.8, label="laser")
        ax.set(xlabel="current (A)", title=f"{f:g} Hz (width {w:.2f} µm)")
    axes[0].set_ylabel("displacement (µm)")
    axes[0].legend(fontsize=8)
    fig.suptitle("Fig. 12: hysteresis loops")
    save(fig, "fig12_loops.png")
    return paths


def jsonable(obj):
    """The result as JSON-ready values (numpy scalars to Python, non-finite floats to None)."""
    if isinstance(obj, dict):
        return {k: jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, (np.floating, float)):
        v = float(obj)
        return v if math.isfinite(v) else None
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    return obj
