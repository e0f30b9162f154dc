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
import platform
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from ssgmt_rt.control.params import load_models  # noqa: E402
from ssgmt_rt.scenario import MODES, load_scenario  # noqa: E402
from ssgmt_rt.simulate import run_scenario  # noqa: E402

# The paper's Table 3 (RMS µm, RRMS %): sine (the text says 3 Hz, the figure 2 Hz) and sweep.
PAPER = {
    ("sine", 22): (0.976, 2.37), ("sine", 40): (1.038, 2.53), ("sine", 70): (1.113, 2.70),
    ("sweep", 22): (1.056, 2.60), ("sweep", 40): (1.129, 2.79), ("sweep", 70): (1.259, 3.11),
}
TABLE3 = ["sine2hz_22c", "sine2hz_40c", "sine2hz_70c", "sine3hz_22c", "sine3hz_40c", "sine3hz_70c",
          "sweep_22c", "sweep_40c", "sweep_70c"]
EXTRA = {"sine3hz_31c_between": 2.0, "sine3hz_22c_spread10": 2.0}
COMPARE = ["sine3hz_22c", "sweep_22c", "sine3hz_70c"]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--stdout", action="store_true")
    args = ap.parse_args()
    scen_dir = ROOT / "config" / "scenarios"
    t0 = time.perf_counter()
    models_cache: dict[str, object] = {}

    def run(name: str, mode: str | None = None) -> dict:
        sc = load_scenario(scen_dir / f"{name}.yaml")
        key = repr((sc.calibration, sc.calibration_rig or (sc.rig.seed, sc.rig.variation)))
        rep, _ = run_scenario(sc, mode=mode, models=models_cache.get(key))
        if key not in models_cache and rep["calibration"]["path"]:
            models_cache[key] = load_models(rep["calibration"]["path"])
        print(f"results: {name} {rep['mode']}: RRMS {rep['rrms_pct']:.2f} % "
              f"({time.perf_counter() - t0:.0f} s)", file=sys.stderr, flush=True)
        return rep

    out = ["# Results: tracking in simulation beside the paper's Table 3", "",
           "Produced by `python scripts/results_table.py` "
           f"({dt.date.today().isoformat()}, Python {platform.python_version()}). "
           "Every figure is desired vs *true* displacement of the simulated plant over the scoring "
           "window (after 3 s of tracking), with the loop closed on self-sensing only (lock-in → "
           "GRNN); definitions in `../shared/spec/targets.md`. Bars: RRMS ≤ 1.0 % and NRMSE_pp ≤ "
           "1.0 % for every Table 3 row; ≤ 2.0 % between calibrated temperatures and on a unit with "
           "±10 % spread.", "",
           "## Table 3, hybrid mode (the paper's controller)", "",
           "| scenario | T °C | RMS µm | RRMS % | NRMSE_pp % | max abs err µm | sensed RMS err µm | "
           "paper RMS µm | paper RRMS % | bar met | command |",
           "|---|---|---|---|---|---|---|---|---|---|---|"]
    for name in TABLE3:
        r = run(name)
        kind = r["trajectory"]["kind"]
        paper = PAPER.get((kind, int(r["temperature_c"])), (float("nan"), float("nan")))
        ok = r["rrms_pct"] <= 1.0 and r["nrmse_pp_pct"] <= 1.0
        out.append(f"| {name} | {r['temperature_c']:g} | {r['rms_um']:.3f} | {r['rrms_pct']:.2f} | "
                   f"{r['nrmse_pp_pct']:.2f} | {r['max_abs_err_um']:.3f} | {r['sensed_rms_err_um']:.3f} | "
                   f"{paper[0]:.3f} | {paper[1]:.2f} | {'yes' if ok else '**no**'} | "
                   f"`ssgmt simulate config/scenarios/{name}.yaml` |")
    out += ["", "## Robustness", "",
            "| scenario | what | RMS µm | RRMS % | NRMSE_pp % | bar (RRMS) | met | command |",
            "|---|---|---|---|---|---|---|---|"]
    for name, bar in EXTRA.items():
        r = run(name)
        what = (f"±{100 * r['variation']:.0f} % unit spread" if r["variation"] > 0
                else f"{r['temperature_c']:g} °C, between calibrated temperatures")
        out.append(f"| {name} | {what} | {r['rms_um']:.3f} | {r['rrms_pct']:.2f} | {r['nrmse_pp_pct']:.2f} | "
                   f"≤ {bar} % | {'yes' if r['rrms_pct'] <= bar else '**no**'} | "
                   f"`ssgmt simulate config/scenarios/{name}.yaml` |")
    out += ["", "## Every mode beside the others", ""]
    for name in COMPARE:
        out += [f"`ssgmt compare config/scenarios/{name}.yaml`", "",
                "| mode | RMS µm | RRMS % | NRMSE_pp % | max abs err µm | sensed RMS err µm |",
                "|---|---|---|---|---|---|"]
        for mode in MODES:
            r = run(name, mode)
            out.append(f"| {mode} | {r['rms_um']:.3f} | {r['rrms_pct']:.2f} | {r['nrmse_pp_pct']:.2f} | "
                       f"{r['max_abs_err_um']:.3f} | {r['sensed_rms_err_um']:.3f} |")
        out.append("")
    text = "\n".join(out) + "\n"
    if args.stdout:
        print(text)
    else:
        (ROOT / "docs" / "RESULTS.md").write_text(text)
        print(f"results: wrote docs/RESULTS.md in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
