"""Rig + controller in simulated time: ``sim_speed_x`` of one scenario, optionally side by side with
another source tree.

    python bench/bench_simulate.py [--runs 5] [--scenario config/scenarios/sine3hz_22c.yaml]
                                   [--calibration FILE] [--against DIR]

Each run is a fresh process running ``ssgmt_rt.experiments.simulate.run_scenario`` on the scenario with the
parameter file ``--calibration`` (default: the one ``ssgmt simulate`` caches for this tree, made
first if missing) and prints ``sim_speed_x`` (simulated seconds per wall-clock second of the
scenario's loop), ``cpu_x`` (simulated seconds per second of the process's CPU time over the whole
``run_scenario``, setup included: less swayed by a loaded machine than the wall clock), the loop's
compute p50 and the RRMS. With ``--against DIR`` (e.g. ``git worktree
add /tmp/before COMMIT``) the two trees take turns with the same parameter file, so the ratio is
measured under the same conditions. The machine is shared: figures are noisy; the load average is
printed.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

CODE = r"""
import json, sys
from pathlib import Path
from ssgmt_rt.control.params import load_models
try:
    from ssgmt_rt.experiments.scenario import load_scenario
    from ssgmt_rt.experiments.simulate import run_scenario
except ImportError:        # a tree from before the layers were folders (--against)
    import importlib
    load_scenario = importlib.import_module("ssgmt_rt." + "scenario").load_scenario
    run_scenario = importlib.import_module("ssgmt_rt." + "simulate").run_scenario
import time
sc, models = load_scenario(Path(sys.argv[1])), load_models(sys.argv[2])
cpu0 = time.process_time()
rep, _ = run_scenario(sc, models=models)
cpu_x = rep["duration_s"] / (time.process_time() - cpu0)
print(json.dumps({"x": rep["sim_speed_x"], "cpu_x": cpu_x, "rrms": rep["rrms_pct"],
                  "c50": rep["loop"]["compute_us"]["p50"]}))
"""


def cached_calibration(scenario: Path) -> str:
    out = subprocess.run(
        [sys.executable, "-m", "ssgmt_rt.cli", "simulate", str(scenario), "--json"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        check=True,
    )
    return json.loads(out.stdout)["calibration"]["path"]


def one_run(tree: Path, scenario: Path, cal: str) -> dict:
    env = {**os.environ, "PYTHONPATH": str(tree)}
    out = subprocess.run(
        [sys.executable, "-c", CODE, str(scenario.resolve()), cal],
        cwd=tree,
        env=env,
        capture_output=True,
        text=True,
    )
    if out.returncode:
        raise SystemExit(f"bench_simulate: the run in {tree} failed:\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--scenario", default=str(ROOT / "config/scenarios/sine3hz_22c.yaml"))
    ap.add_argument("--calibration", help="parameter file (default: this tree's cached calibration)")
    ap.add_argument("--against", help="another source tree, taking turns with this one")
    args = ap.parse_args()
    scenario = Path(args.scenario)
    cal = args.calibration or cached_calibration(scenario)
    trees = [ROOT] + ([Path(args.against).resolve()] if args.against else [])
    res: dict[Path, list[dict]] = {t: [] for t in trees}
    print(
        f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores; {scenario.name}, "
        f"parameter file {cal}",
        flush=True,
    )
    for _ in range(args.runs):
        for t in trees:
            res[t].append(one_run(t, scenario, cal))
    for t in trees:
        xs = [r["x"] for r in res[t]]
        cs = [r["cpu_x"] for r in res[t]]
        print(
            f"{str(t):24s} sim_speed_x median {statistics.median(xs):5.2f} (runs {', '.join(f'{x:.2f}' for x in xs)}); "
            f"cpu_x median {statistics.median(cs):5.2f} (runs {', '.join(f'{x:.2f}' for x in cs)}); "
            f"compute p50 {statistics.median(r['c50'] for r in res[t]):.0f} us; RRMS {res[t][0]['rrms']:.4f} %"
        )
    if args.against:
        for key in ("x", "cpu_x"):
            a, b = (statistics.median(r[key] for r in res[t]) for t in trees)
            print(f"ratio this tree / against ({'sim_speed_x' if key == 'x' else key}): {a / b:.3f}")
    print(f"load average {os.getloadavg()[0]:.2f} at the end")


if __name__ == "__main__":
    main()
