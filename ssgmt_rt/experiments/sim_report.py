"""The report of an ``ssgmt simulate`` run: tracking and self-sensing scored against the truth in
the scored window, the machinist's figures (tool tip, drift, load, step recovery), and the text
report and plot of it.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from ssgmt_rt.config import ConfigError, to_mapping
from ssgmt_rt.experiments import spindle_scoring
from ssgmt_rt.experiments.metrics import tracking_metrics
from ssgmt_rt.experiments.scenario import Scenario
from ssgmt_rt.experiments.sim_recording import Recording, Truth
from ssgmt_rt.extras import require


def scenario_report(
    scenario: Scenario,
    mode: str,
    config: dict,
    r: Recording,
    ctrl: Any,
    models: Any,
    truth: Truth,
    zero: dict,
    tare0: Any,
    rest_cfg: Any,
    rest_from: str,
    end_state: str,
    loop: Any,
    cal_path: Path | None,
    cal_cached: bool,
    wall_cal: float,
    sim_s: float,
    wall_run: float,
) -> dict:
    """The scenario's report: tracking (desired vs the truth) and self-sensing (sensed vs the
    truth, also with the truth delayed by the calibrated sensing delay) in the scored window
    (:func:`scored_window`, :func:`scored_metrics`), the tare (:func:`tare_section`) and the
    machinist's figures (:func:`machining_figures`)."""
    period_s = 1.0 / scenario.loop_hz
    win = scored_window(scenario, r)
    m, sensed, sensed_aligned, delay_ticks = scored_metrics(r, win, ctrl, models, period_s)
    report = {
        "scenario": scenario.name,
        "mode": mode,
        "temperature_c": scenario.rig.temperature_c,
        "seed": scenario.rig.seed,
        "variation": scenario.rig.variation,
        "trajectory": dict(scenario.trajectory),
        "loop_hz": scenario.loop_hz,
        "duration_s": scenario.duration_s,
        "score_after_s": scenario.score_after_s,
        **m,
        "sensed_rms_err_um": sensed["rms_um"],
        "sensed_max_abs_err_um": sensed["max_abs_err_um"],
        "sensed_rms_err_aligned_um": sensed_aligned["rms_um"],
        "sensed_max_abs_err_aligned_um": sensed_aligned["max_abs_err_um"],
        "sensing_delay_ticks": delay_ticks,
        "current_range_a": [float(np.min(r.current_a[win])), float(np.max(r.current_a[win]))],
        "scored_against": "true displacement" if truth.true_m is not None else "reference laser",
        "displacement_coordinate": "µm above the rest position at the scenario temperature",
        "tare": tare_section(zero, tare0, rest_cfg, rest_from),
        "rig": str((config.get("rig") or {}).get("driver", "sim")),
        "state_at_end": end_state,
        "loop": loop.stats.summary(),
        "calibration": {
            "path": str(cal_path) if cal_path else None,
            "cached": cal_cached,
            "wall_s": round(wall_cal, 2),
        },
        "sim_speed_x": sim_s / wall_run if wall_run > 0 else math.inf,
    }
    coordinate, ref_c, thermal = zero["coordinate"], zero["reference_c"], scenario.thermal
    report.update(machining_figures(r, win, delay_ticks * period_s, dict(scenario.trajectory), ref_c))
    report["displacement_coordinate"] = (
        "µm above the rest position at the scenario temperature"
        if coordinate == "tared"
        else f"absolute: the tool tip, zero at the rest position at {ref_c:g} °C"
    )
    if thermal.time_compression != 1.0 or thermal.ambient:
        report["thermal_time_compression"] = thermal.time_compression
        report["ambient_profile"] = [list(p) for p in thermal.ambient]
    if hasattr(ctrl, "thermal_warnings"):
        report["thermal_warning_ticks"] = int(ctrl.thermal_warnings)
    return report


def scored_window(scenario: Scenario, r: Recording) -> np.ndarray:
    """The ticks scored: from ``score_after_s`` into the trajectory to its end (ConfigError naming
    ``score_after_s`` if that leaves none)."""
    win = (r.t_s >= r.score_from_s) & (r.t_s < r.track_start_s + scenario.duration_s)
    if not np.any(win):
        raise ConfigError("score_after_s", "leaves no samples to score")
    return win


def scored_metrics(
    r: Recording, win: np.ndarray, ctrl: Any, models: Any, period_s: float
) -> tuple[dict, dict, dict, float]:
    """Tracking (desired vs the truth), self-sensing (sensed vs the truth) and the self-sensing
    with the truth delayed by the calibrated sensing delay (what the controller compares the sensed
    value with: its error apart from its lag) in ``win``. Returns them and that delay (ticks)."""
    m = tracking_metrics(r.desired_um[win], r.true_um[win])
    sensed = tracking_metrics(r.true_um[win], r.sensed_um[win])
    delay_ticks = (
        float(ctrl.params()["effective"]["sensing_delay_ticks"])
        if hasattr(ctrl, "params")
        else float(models.sensing_delay_ticks)
    )
    true_lagged = np.interp(r.t_s - delay_ticks * period_s, r.t_s, r.true_um)
    win_a = win & (r.t_s - delay_ticks * period_s >= r.t_s[0])
    sensed_aligned = tracking_metrics(true_lagged[win_a], r.sensed_um[win_a])
    return m, sensed, sensed_aligned, delay_ticks


def tare_section(zero: dict, tare0: Any, rest_cfg: Any, rest_from: str) -> dict:
    """The report's ``tare``: the truth's zero line (start and end tare) and the rest state."""
    return {
        "zero_um": zero["z0_um"],
        "rod_temperature_c": zero["t0_c"],
        "end_zero_um": zero["z1_um"],
        "end_rod_temperature_c": zero["t1_c"],
        "zero_slope_um_per_c": zero["slope"],
        "reference_zero_um": tare0.ref_zero_um,
        "rest": to_mapping(rest_cfg),
        "rest_from": rest_from,
    }


def machining_figures(
    r: Recording, win: np.ndarray, delay_s: float, trajectory: dict, reference_c: float
) -> dict:
    """What a machinist reads: the true tool tip in the absolute coordinate (error, drift), the load
    applied and the self-sensed load's error, and the recovery after a load step."""
    t = r.t_s
    out: dict[str, Any] = {}
    # in the tared coordinate the demand is read as a tool-tip position at the reference temperature
    e_abs = r.true_abs_um[win] - r.desired_um[win]
    m_abs = tracking_metrics(r.desired_um[win], r.true_abs_um[win])
    out["absolute"] = {
        "rms_um": m_abs["rms_um"],
        "rrms_pct": m_abs["rrms_pct"],
        "max_abs_err_um": m_abs["max_abs_err_um"],
        "reference_temperature_c": reference_c,
    }
    # drift: the spread of the error's mean over each trajectory period (1 s without a period)
    f = trajectory.get("frequency_hz")
    per = 1.0 / float(f) if isinstance(f, (int, float)) and f > 0 else 1.0
    tw = t[win]
    k = np.floor((tw - tw[0]) / per).astype(int)
    full = k < k.max() if k.max() > 0 else np.ones_like(k, dtype=bool)
    means = np.array([e_abs[k == j].mean() for j in np.unique(k[full])])
    out["tool_tip_drift_um"] = float(np.ptp(means)) if means.size else 0.0
    out["tool_tip_offset_um"] = [float(means[0]), float(means[-1])] if means.size else [0.0, 0.0]
    rc = r.rod_c[win]
    out["rod_temperature_c"] = [float(np.nanmin(rc)), float(np.nanmax(rc))]
    load = r.load_n
    if load is not None and np.any(np.isfinite(load[win])):
        lw = load[win]
        out["load_n"] = {
            "min": float(np.min(lw)),
            "max": float(np.max(lw)),
            "rms": float(np.sqrt(np.mean(lw * lw))),
            "mean": float(np.mean(lw)),
        }
        if np.max(np.abs(lw)) > 0.5:
            # the self-sensed load against the applied one delayed by the sensing delay
            lag = np.interp(t - delay_s, t, load)
            fe = r.force_est_n - lag
            on = win & (lag > 0.5)
            start = t[on][0] if np.any(on) else t[win][0]
            settled = on & (t >= start + 0.1)
            rms_load = out["load_n"]["rms"]
            if np.any(settled):
                out["force_estimate"] = {
                    "rms_err_n": float(np.sqrt(np.mean(fe[settled] ** 2))),
                    "mean_err_n": float(np.mean(fe[settled])),
                    "rms_err_pct_of_load_rms": float(100 * np.sqrt(np.mean(fe[settled] ** 2)) / rms_load),
                    "from_s": float(start + 0.1 - r.track_start_s),
                }
            # a step: the largest tick-to-tick rise of the held load inside the window
            d = np.diff(load)
            j = int(np.argmax(d))
            if d[j] > 20.0 and win[j + 1]:
                # recovery: the first time after which the error stays within 0.5 µm for 100 ms
                e = np.abs(r.desired_um - r.true_um)
                n_hold = max(1, int(round(0.1 / (t[1] - t[0]))))
                rec_ms = math.nan
                for q in range(j + 1, min(t.size - n_hold, j + 1 + 10 * n_hold)):
                    if np.all(e[q : q + n_hold] <= 0.5):
                        rec_ms = float((t[q] - t[j]) * 1e3)
                        break
                after = (t > t[j]) & (t <= t[j] + 0.5)
                late = (t > t[j] + 0.02) & (t <= t[j] + 0.12)
                out["step"] = {
                    "at_s": float(t[j + 1] - r.track_start_s),
                    "size_n": float(load[min(j + 10, t.size - 1)] - load[j]),
                    "recovery_ms": rec_ms,
                    "max_err_um": float(np.max(e[after])),
                    "max_err_20_120ms_um": float(np.max(e[late])) if np.any(late) else math.nan,
                }
    return out


def plot_recording(r: Recording, report: dict, path: str | Path) -> None:
    plt = require("matplotlib.pyplot", "plot", "simulate --plot")  # the [plot] extra

    fig, (ax1, ax2, ax3) = plt.subplots(
        3, 1, figsize=(10, 8.5), sharex=True, gridspec_kw={"height_ratios": [2, 1, 1]}
    )
    t = r.t_s - r.track_start_s
    ax1.plot(t, r.desired_um, "k-", lw=1.2, label="desired")
    ax1.plot(t, r.true_um, "C0-", lw=0.9, label="true (simulated plant)")
    ax1.plot(t, r.sensed_um, "C1--", lw=0.8, label="sensed (lock-in → GRNN)")
    ax1.set_ylabel("displacement (µm)")
    ax1.legend(loc="upper right", fontsize=8)
    ax1.set_title(
        f"{report['scenario']}: {report['mode']} at {report['temperature_c']} °C — "
        f"RMS {report['rms_um']:.3f} µm, RRMS {report['rrms_pct']:.2f} %, "
        f"NRMSE_pp {report['nrmse_pp_pct']:.2f} %",
        fontsize=9,
    )
    ax2.plot(t, r.desired_um - r.true_um, "C3-", lw=0.8, label="desired − true")
    ax2.plot(t, r.sensed_um - r.true_um, "C2-", lw=0.6, alpha=0.7, label="sensed − true")
    ax2.axvspan(t[0], r.score_from_s - r.track_start_s, color="0.9", label="not scored")
    ax2.set_ylabel("error (µm)")
    ax2.legend(loc="upper right", fontsize=8)
    if r.load_n is not None:
        ax3.plot(t, r.load_n, "C4-", lw=0.8, label="load applied")
    if r.force_est_n is not None:
        ax3.plot(t, r.force_est_n, "C5-", lw=0.6, alpha=0.8, label="load self-sensed")
    ax3.set_ylabel("load (N)")
    ax3.legend(loc="upper left", fontsize=8)
    if r.rod_c is not None:
        ax4 = ax3.twinx()
        ax4.plot(t, r.rod_c, "C3:", lw=1.0, label="rod temperature")
        ax4.set_ylabel("rod (°C)")
        ax4.legend(loc="upper right", fontsize=8)
    ax3.set_xlabel("time since tracking began (s)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def format_report(rep: dict) -> str:
    lines = [
        f"scenario {rep['scenario']}: {rep['mode']} at {rep['temperature_c']} °C, "
        f"{rep['trajectory'].get('kind')} trajectory, {rep['duration_s']} s "
        f"(scored after {rep['score_after_s']} s)",
        f"  tracking (desired vs {rep.get('scored_against', 'true')}): RMS {rep['rms_um']:.3f} µm   RRMS {rep['rrms_pct']:.2f} %   "
        f"NRMSE_pp {rep['nrmse_pp_pct']:.2f} %   max |e| {rep['max_abs_err_um']:.3f} µm",
        f"  self-sensing (sensed vs {rep.get('scored_against', 'true displacement')}): RMS {rep['sensed_rms_err_um']:.3f} µm   "
        f"max {rep['sensed_max_abs_err_um']:.3f} µm;   aligned (true delayed "
        f"{rep['sensing_delay_ticks']:.2f} ticks): RMS {rep['sensed_rms_err_aligned_um']:.3f} µm   "
        f"max {rep['sensed_max_abs_err_aligned_um']:.3f} µm",
        f"  displacement: µm above the rest position at the rod's temperature (zero: "
        f"{rep['tare']['zero_um']:.3f} µm of the {rep.get('scored_against', 'true')} at "
        f"{rep['tare']['rest']['current_a']:g} A after {rep['tare']['rest']['top_a']:g} A, "
        f"{rep['tare']['rod_temperature_c']:.2f} °C; {rep['tare']['end_zero_um']:.3f} µm at "
        f"{rep['tare']['end_rod_temperature_c']:.2f} °C after the run)",
        f"  drive current {rep['current_range_a'][0]:.3f} .. {rep['current_range_a'][1]:.3f} A while scored",
        f"  tool tip (absolute, zero at the rest position at {rep['absolute']['reference_temperature_c']:g} °C): "
        f"RMS {rep['absolute']['rms_um']:.3f} µm   RRMS {rep['absolute']['rrms_pct']:.2f} %   drift "
        f"{rep['tool_tip_drift_um']:.3f} µm   rod {rep['rod_temperature_c'][0]:.1f} .. {rep['rod_temperature_c'][1]:.1f} °C",
        f"  simulated {rep['sim_speed_x']:.1f}x faster than real time; state at end: {rep['state_at_end']}"
        + (f" ({rep['fault']})" if rep.get("fault") else ""),
    ]
    if "form_error" in rep:
        lines.append(spindle_scoring.format_line(rep["form_error"]))
    if "load_n" in rep:
        ld = rep["load_n"]
        lines.append(f"  load applied: {ld['min']:.1f} .. {ld['max']:.1f} N, RMS {ld['rms']:.1f} N")
    if "force_estimate" in rep:
        fe = rep["force_estimate"]
        lines.append(
            f"  self-sensed load: RMS error {fe['rms_err_n']:.2f} N ({fe['rms_err_pct_of_load_rms']:.1f} % of "
            f"the load's RMS), mean {fe['mean_err_n']:+.2f} N"
        )
    if "step" in rep:
        st = rep["step"]
        lines.append(
            f"  load step {st['size_n']:.0f} N at {st['at_s']:.2f} s: within 0.5 µm (for 100 ms) after "
            f"{st['recovery_ms']:.0f} ms; max error {st['max_err_um']:.2f} µm, "
            f"{st['max_err_20_120ms_um']:.2f} µm from 20 to 120 ms"
        )
    if rep.get("thermal_time_compression", 1.0) != 1.0:
        lines.append(
            f"  thermal time compressed {rep['thermal_time_compression']:g}x (heat capacity and "
            f"thermocouple lag)"
        )
    cal = rep["calibration"]
    if cal["path"]:
        how = "cached" if cal["cached"] else f"made in {cal['wall_s']} s"
        lines.append(f"  calibration: {cal['path']} ({how})")
    return "\n".join(lines)
