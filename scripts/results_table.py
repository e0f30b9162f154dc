#!/usr/bin/env python3
"""Regenerate docs/RESULTS.md: every Table 3 scenario (and the spread / between-temperature ones) in
hybrid mode beside the paper's figures, and each scenario in every mode.

    python scripts/results_table.py            # writes docs/RESULTS.md, progress on stderr
    python scripts/results_table.py --stdout   # print instead

Each row is also reproducible on its own with the command printed beside it.
"""

from __future__ import annotations

import argparse
import datetime as dt
import math
import platform
import sys
import time
from dataclasses import replace
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

from ssgmt_rt.control.params import load_models  # noqa: E402
from ssgmt_rt.experiments.scenario import MODES, load_scenario  # noqa: E402
from ssgmt_rt.experiments.simulate import run_scenario  # noqa: E402

# The paper's Table 3 (RMS µm, RRMS %): sine (the text says 3 Hz, the figure 2 Hz) and sweep.
PAPER = {
    ("sine", 22): (0.976, 2.37),
    ("sine", 40): (1.038, 2.53),
    ("sine", 70): (1.113, 2.70),
    ("sweep", 22): (1.056, 2.60),
    ("sweep", 40): (1.129, 2.79),
    ("sweep", 70): (1.259, 3.11),
}
TABLE3 = [
    "sine2hz_22c",
    "sine2hz_40c",
    "sine2hz_70c",
    "sine3hz_22c",
    "sine3hz_40c",
    "sine3hz_70c",
    "sweep_22c",
    "sweep_40c",
    "sweep_70c",
]
EXTRA = {"sine3hz_31c_between": 2.0, "sine3hz_22c_spread10": 2.0}
COMPARE = ["sine3hz_22c", "sweep_22c", "sine3hz_70c"]
# Machining (targets.md): name -> (what, RRMS bar %, RRMS % before the load rejection, docs/SIM-RIG.md)
MACHINING = {
    "sine3hz_22c": ("no load (as Table 3)", 1.0, 0.17),
    "load100_step_3hz": ("100 N step", 1.0, 14.5),
    "load300_step_3hz": ("300 N step", 1.5, 48.4),
    "cut_al_finish_3hz": ("aluminium finishing, depth-proportional", 1.0, 2.26),
    "cut_steel_finish_3hz": ("steel finishing, depth-proportional", 1.0, 5.88),
    "load_periodic_2x10x_3hz": ("100 N, 2x and 10x per revolution, 2 % random", 1.0, 14.8),
    "load_periodic_6_30hz_rand10_3hz": ("100 N, 2x and 10x the trajectory frequency, 10 % random", 1.0, None),
    "warmup_22_45c": ("warm-up 22 -> 45 °C, absolute coordinate (thermal time 60x)", 1.0, None),
    "warmup_22_45c_tared": (
        "the same, the loop in the tared coordinate (no thermal compensation)",
        1.0,
        None,
    ),
}


def machining_section(run) -> list[str]:
    """The loaded and warm-up scenarios: the true tool tip, the load, the self-sensed load."""
    out = [
        "## Machining: under load and warming (true tool tip, self-sensing loop)",
        "",
        "Bars (targets.md): RRMS ≤ 1 % (300 N step ≤ 1.5 %), back within 0.5 µm ≤ 20 ms after a step, "
        "the self-sensed load within 10 % of the applied RMS (≤ 5 N for the 100 N step once settled), "
        "warm-up drift ≤ 1 µm. *before* is the figure without load rejection (docs/SIM-RIG.md). "
        "*recovery* is the time after the step from which the error stays within 0.5 µm for 100 ms; "
        "*abs.* is the tool tip in the absolute coordinate (zero at the rest position at 22 °C), "
        "*drift* the spread of its error's mean over each trajectory period.",
        "",
        "| scenario | what | load min..max (RMS) N | RRMS % | before % | RMS µm | max µm | recovery ms | "
        "load est. err N (% RMS) | abs. RRMS % | drift µm | rod °C | bar met | command |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, (what, bar, before) in MACHINING.items():
        r = run(name)
        if name.endswith("_tared"):  # a comparison row, not a bar
            bar = math.inf
        ld = r.get("load_n") or {"min": 0.0, "max": 0.0, "rms": 0.0}
        st = r.get("step")
        fe = r.get("force_estimate")
        ok = r["rrms_pct"] <= bar and (fe is None or fe["rms_err_pct_of_load_rms"] <= 10.0)
        if "step" in name:
            ok = ok and st is not None and st["recovery_ms"] <= 20.0
            ok = ok and (fe is None or "100" not in name or abs(fe["rms_err_n"]) <= 5.0)
        if name.startswith("warmup"):
            ok = ok and r["tool_tip_drift_um"] <= 1.0 and r["absolute"]["rrms_pct"] <= bar
        rod = r["rod_temperature_c"]
        cmd = (
            f"`ssgmt simulate config/scenarios/{name}.yaml`"
            if not name.endswith("_tared")
            else f"`ssgmt simulate` of {name[:-6]}.yaml with `control: {{coordinate: tared}}`"
        )
        before_s = "" if before is None else f"{before:.2f}"
        rec_s = (
            ""
            if st is None or "step" not in name
            else (f"{st['recovery_ms']:.0f}" if st["recovery_ms"] == st["recovery_ms"] else "> 1000")
        )
        fe_s = "" if fe is None else f"{fe['rms_err_n']:.1f} ({fe['rms_err_pct_of_load_rms']:.1f} %)"
        out.append(
            f"| {name} | {what} | {ld['min']:.0f}..{ld['max']:.0f} ({ld['rms']:.0f}) | {r['rrms_pct']:.2f} | "
            f"{before_s} | {r['rms_um']:.3f} | {r['max_abs_err_um']:.2f} | {rec_s} | {fe_s} | "
            f"{r['absolute']['rrms_pct']:.2f} | {r['tool_tip_drift_um']:.2f} | {rod[0]:.1f}..{rod[1]:.1f} | "
            f"{'' if bar == math.inf else ('yes' if ok else '**no**')} | {cmd} |"
        )
    return out + [""]


def calibration_section(models_cache: dict) -> list[str]:
    """The calibrations behind the tables: fit errors and tares per temperature."""
    from ssgmt_rt.experiments.calibrate.fits import summary

    out = [
        "## The calibrations behind these figures",
        "",
        "`calibration: auto` calibrates the scenario's unit once (cached): the same experiments as "
        "`ssgmt calibrate --out FILE` (whose summary prints these columns) on the simulated rig of "
        "`config/sim.yaml` with the unit's seed and spread. Bars: static PI fit RRMS ≤ 1 % (forward and "
        "inverse), dynamic model RRMS ≤ 1.5 % at 0.5–10 Hz. *zero* is the raw laser reading at the "
        "rest state at the start of the temperature, *slope* the rest position's drift with the rod "
        "temperature measured between the start and end tares.",
        "",
    ]
    for key, models in models_cache.items():
        s = summary(models)
        _, seed, variation = key
        what = f"seed {seed}, spread ±{100 * variation:.0f} %" if variation else f"nominal unit, seed {seed}"
        cmd = (
            "`ssgmt calibrate --out models.npz`"
            if (seed, variation) == (1, 0.0)
            else f"`ssgmt calibrate --out models.npz` with `rig: {{seed: {seed}, variation: {variation:g}}}`"
        )
        out += [
            f"{what} ({cmd}); wall time {models.provenance.get('wall_s', float('nan')):.0f} s on this "
            f"machine (loaded, shared)",
            "",
            "| T °C (rod) | zero µm | slope µm/°C | static fwd % | static inv % | "
            "dynamic RRMS % 0.5/1/5/10 Hz | self-sensing LOO nm | gain dB to 100 Hz |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for lv in s["levels"]:
            dyn = "/".join(f"{v:.2f}" for v in lv["dynamic_model_rrms_pct"].values())
            g = lv["bandwidth_gain_db"]
            out.append(
                f"| {lv['temperature_c']:.1f} | {lv['tare_zero_um']:.2f} | {lv['tare_slope_um_per_c']:.3f} | "
                f"{lv['static_forward_rrms_pct']:.3f} | {lv['static_inverse_rrms_pct']:.3f} | {dyn} | "
                f"{1e3 * lv['sensor_loo_rmse_um']:.0f} | {g[0]:+.2f}..{g[1]:+.2f} |"
            )
        out.append("")
    return out


def resolution_section() -> list[str]:
    """The 45 nm staircase with static lock-in settings (bar: self-sensing max error <= 10 nm),
    with the tracking filter beside it to show the static settings are what resolves the steps."""
    import json
    import subprocess

    out = [
        "## Self-sensing on a 45 nm open-loop staircase (static lock-in settings)",
        "",
        "| command | worst level error vs laser nm | RMS nm | vs true nm | steps resolved | bar (≤ 10 nm) |",
        "|---|---|---|---|---|---|",
    ]
    for extra in ([], ["--time-constant-s", "0.000273606", "--order", "8"]):
        cmd = [sys.executable, "-m", "ssgmt_rt", "resolution", "--json", "-q", *extra]
        r = json.loads(subprocess.run(cmd, capture_output=True, text=True, check=True, cwd=ROOT).stdout)
        s = r["summary"]
        worst = s["max_abs_err_nm"]
        shown = "ssgmt resolution" + ("" if not extra else " " + " ".join(extra))
        print(f"results: {shown}: worst {worst:.2f} nm", file=sys.stderr, flush=True)
        out.append(
            f"| `{shown}` | {worst:.2f} | {s['rms_err_nm']:.2f} | {s['max_abs_err_true_nm']:.2f} | "
            f"{s['resolved_steps']}/{s['steps']} | {'met' if s['passes'] else '**not met**'} |"
        )
    return out + [
        "",
        "The second row is the tracking filter (TC 0.27 ms, order 8), for contrast: the static "
        "settings are what resolve 45 nm steps.",
        "",
    ]


def _scenario_runner(scen_dir: Path, t0: float, models_cache: dict[tuple, object]):
    """``run(name, mode=None)``: the scenario's report, the calibration of each unit loaded once."""

    def run(name: str, mode: str | None = None) -> dict:
        if name.endswith("_tared"):  # the scenario with the loop in the tared coordinate
            sc = load_scenario(scen_dir / f"{name[:-6]}.yaml")
            sc = replace(sc, control={**sc.control, "coordinate": "tared"}, name=name)
        else:
            sc = load_scenario(scen_dir / f"{name}.yaml")
        unit = sc.calibration_rig or sc.rig
        key = (sc.calibration, unit.seed, unit.variation)
        rep, _ = run_scenario(sc, mode=mode, models=models_cache.get(key))
        if key not in models_cache and rep["calibration"]["path"]:
            models_cache[key] = load_models(rep["calibration"]["path"])
        print(
            f"results: {name} {rep['mode']}: RRMS {rep['rrms_pct']:.2f} % ({time.perf_counter() - t0:.0f} s)",
            file=sys.stderr,
            flush=True,
        )
        return rep

    return run


def _intro() -> list[str]:
    """The page's title and what its figures are."""
    return [
        "# Results: tracking in simulation beside the paper's Table 3",
        "",
        "Produced by `python scripts/results_table.py` "
        f"({dt.date.today().isoformat()}, Python {platform.python_version()}). "
        "Every figure is desired vs *true* displacement of the simulated plant over the scoring "
        "window (after 3 s of tracking), with the loop closed on self-sensing only (lock-in → "
        "GRNN); definitions in `../shared/spec/targets.md`. Bars: RRMS ≤ 1.0 % and NRMSE_pp ≤ "
        "1.0 % for every Table 3 row; ≤ 2.0 % between calibrated temperatures and on a unit with "
        "±10 % spread.",
        "",
        "Displacements are the tool's extension above its rest position at the rod's present "
        "temperature (README, *Displacement coordinate*): the calibration tares the laser at a rest "
        "state (2.4 A, then −0.45 A) at each temperature, and the scenario tares the true "
        "displacement the same way before (and after) the run. The trajectories are the paper's "
        "20 µm amplitude on a 40 µm offset at every temperature. *sensed RMS err* is sensed vs true; "
        "*aligned* is the same with the truth delayed by the calibrated sensing delay (≈ 2 ticks, "
        "which the controller allows for), i.e. the self-sensing's error apart from its lag. "
        "*current* is the drive current's range over the scoring window (the amplifier's DC "
        "compliance is 60 V / 22.4 Ω ≈ 2.68 A).",
        "",
    ]


def _table3_section(run) -> list[str]:
    """The paper's Table 3 rows, hybrid mode, beside the paper's figures."""
    out = [
        "## Table 3, hybrid mode (the paper's controller)",
        "",
        "| scenario | T °C | RMS µm | RRMS % | NRMSE_pp % | max abs err µm | sensed RMS err µm | "
        "aligned µm | current A | paper RMS µm | paper RRMS % | bar met | command |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name in TABLE3:
        r = run(name)
        kind = r["trajectory"]["kind"]
        paper = PAPER.get((kind, int(r["temperature_c"])), (float("nan"), float("nan")))
        ok = r["rrms_pct"] <= 1.0 and r["nrmse_pp_pct"] <= 1.0
        cur = r["current_range_a"]
        out.append(
            f"| {name} | {r['temperature_c']:g} | {r['rms_um']:.3f} | {r['rrms_pct']:.2f} | "
            f"{r['nrmse_pp_pct']:.2f} | {r['max_abs_err_um']:.3f} | {r['sensed_rms_err_um']:.3f} | "
            f"{r['sensed_rms_err_aligned_um']:.3f} | {cur[0]:.2f}..{cur[1]:.2f} | "
            f"{paper[0]:.3f} | {paper[1]:.2f} | {'yes' if ok else '**no**'} | "
            f"`ssgmt simulate config/scenarios/{name}.yaml` |"
        )
    return out


def _robustness_section(run) -> list[str]:
    """Between calibrated temperatures and on a unit with spread, against their bars."""
    out = [
        "",
        "## Robustness",
        "",
        "| scenario | what | RMS µm | RRMS % | NRMSE_pp % | bar (RRMS) | met | command |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, bar in EXTRA.items():
        r = run(name)
        what = (
            f"±{100 * r['variation']:.0f} % unit spread"
            if r["variation"] > 0
            else f"{r['temperature_c']:g} °C, between calibrated temperatures"
        )
        out.append(
            f"| {name} | {what} | {r['rms_um']:.3f} | {r['rrms_pct']:.2f} | {r['nrmse_pp_pct']:.2f} | "
            f"≤ {bar} % | {'yes' if r['rrms_pct'] <= bar else '**no**'} | "
            f"`ssgmt simulate config/scenarios/{name}.yaml` |"
        )
    return out


def _compare_section(run) -> list[str]:
    """Every mode beside the others on the COMPARE scenarios."""
    out = ["", "## Every mode beside the others", ""]
    for name in COMPARE:
        out += [
            f"`ssgmt compare config/scenarios/{name}.yaml`",
            "",
            "| mode | RMS µm | RRMS % | NRMSE_pp % | max abs err µm | sensed RMS err µm | aligned µm |",
            "|---|---|---|---|---|---|---|",
        ]
        for mode in MODES:
            r = run(name, mode)
            out.append(
                f"| {mode} | {r['rms_um']:.3f} | {r['rrms_pct']:.2f} | {r['nrmse_pp_pct']:.2f} | "
                f"{r['max_abs_err_um']:.3f} | {r['sensed_rms_err_um']:.3f} | "
                f"{r['sensed_rms_err_aligned_um']:.3f} |"
            )
        out.append("")
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--stdout", action="store_true")
    ap.add_argument(
        "--machining",
        action="store_true",
        help="only the machining section (printed; docs/RESULTS.md untouched)",
    )
    args = ap.parse_args()
    scen_dir = ROOT / "config" / "scenarios"
    t0 = time.perf_counter()
    models_cache: dict[tuple, object] = {}

    run = _scenario_runner(scen_dir, t0, models_cache)

    if args.machining:
        print("\n".join(machining_section(run)))
        return 0
    out = _intro() + _table3_section(run) + _robustness_section(run) + _compare_section(run)
    out += machining_section(run)
    out += resolution_section()
    out += calibration_section(models_cache)
    text = "\n".join(out) + "\n"
    if args.stdout:
        print(text)
    else:
        (ROOT / "docs" / "RESULTS.md").write_text(text)
        print(f"results: wrote docs/RESULTS.md in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
