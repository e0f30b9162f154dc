"""The resolution experiment's output: the printed report, the plot (the [plot] extra) and the
result as JSON."""

from __future__ import annotations

import math

import numpy as np

from ssgmt_rt.extras import require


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
