#!/usr/bin/env python3
"""What the self-sensing features see of a load: R, θ and the drive current at held currents on
the ascending and the descending branch, unloaded and under a load, against the lock-in noise.

For each held current it prints the change a load makes (ΔR mV, Δθ mrad, Δx µm of the true tool
position) beside the change the magnetic history makes at the same current (descending − ascending
branch), both in noise units, and the angle between the two in the noise-normalised (R, θ) plane:
a load the history cannot mimic is one whose direction differs from the history's (an angle well
away from 0° and 180°). Simulated rig of config/sim.yaml, 22 °C; nothing here is used by the
controller.

    PYTHONPATH=. python scripts/load_features.py [--load-n 100] [--currents 0,0.2,...]
"""

from __future__ import annotations

import argparse
import math

import numpy as np

from drivers.sim.rig import SimRig


def _hold(rig: SimRig, current_a: float, n: int) -> np.ndarray:
    out = np.empty((n, 3))
    for k in range(n):
        rig.write(current_a)
        s = rig.read()
        out[k] = (s.lockin_r_v, s.lockin_theta_rad, rig.true_displacement_m())
    return out


def _ramp(rig: SimRig, a: float, b: float, n: int) -> None:
    for c in np.linspace(a, b, n):
        rig.write(float(c))
        rig.read()


def measure(rig: SimRig, current_a: float, branch: str, load_n: float, settle: int, avg: int) -> dict:
    """Condition onto ``branch`` at ``current_a``, average unloaded, then under ``load_n``."""
    top, bottom = 2.0, -0.45
    if branch == "ascending":
        _ramp(rig, current_a, top, 300)
        _ramp(rig, top, bottom, 600)
        _ramp(rig, bottom, current_a, 400)
    else:
        _ramp(rig, current_a, bottom, 300)
        _ramp(rig, bottom, top, 600)
        _ramp(rig, top, current_a, 400)
    _hold(rig, current_a, settle)
    a = _hold(rig, current_a, avg)
    rig.set_load_force_n(load_n)
    _hold(rig, current_a, settle)
    b = _hold(rig, current_a, avg)
    rig.set_load_force_n(0.0)
    return {"unloaded": a.mean(axis=0), "loaded": b.mean(axis=0), "noise": a.std(axis=0)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--load-n", type=float, default=100.0)
    ap.add_argument("--currents", default="0,0.2,0.4,0.6,0.8,1.0")
    ap.add_argument("--settle", type=int, default=200, help="ticks after each change")
    ap.add_argument("--avg", type=int, default=200, help="ticks averaged")
    args = ap.parse_args()
    rig = SimRig.from_file()
    rig.open(1e-3)
    rig.enable_output(True)
    print(
        f"load {args.load_n:g} N; per held current: the load's change on each branch and the "
        f"history's change (desc − asc), noise units in brackets"
    )
    print(
        f"{'I A':>5} {'branch':>10} {'ΔR mV':>14} {'Δθ mrad':>14} {'Δx µm':>8} | "
        f"{'hist ΔR mV':>14} {'hist Δθ mrad':>14} {'hist Δx µm':>10} {'angle°':>7}"
    )
    for c in (float(v) for v in args.currents.split(",")):
        res = {
            br: measure(rig, c, br, args.load_n, args.settle, args.avg) for br in ("ascending", "descending")
        }
        noise = np.maximum(0.5 * (res["ascending"]["noise"] + res["descending"]["noise"]), 1e-12)
        hist = res["descending"]["unloaded"] - res["ascending"]["unloaded"]
        hv = hist[:2] / noise[:2]
        for br, r in res.items():
            d = r["loaded"] - r["unloaded"]
            dv = d[:2] / noise[:2]
            cosang = float(np.dot(dv, hv) / (np.linalg.norm(dv) * np.linalg.norm(hv) + 1e-30))
            ang = math.degrees(math.acos(max(-1.0, min(1.0, cosang))))
            print(
                f"{c:5.2f} {br:>10} {d[0] * 1e3:7.2f} ({dv[0]:+5.0f}) {d[1] * 1e3:7.2f} ({dv[1]:+5.0f}) "
                f"{d[2] * 1e6:8.2f} | {hist[0] * 1e3:7.2f} ({hv[0]:+5.0f}) {hist[1] * 1e3:7.2f} ({hv[1]:+5.0f}) "
                f"{hist[2] * 1e6:10.2f} {ang:7.1f}"
            )
    rig.close()


if __name__ == "__main__":
    main()
