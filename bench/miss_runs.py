"""Where a loop run's deadline misses come from, from bench_loop's ``--dump`` files.

    python bench/miss_runs.py DUMP.npz [DUMP.npz ...] [--period-us 200] [--phases 10,50,500]
                              [--window-s 2]

A tick counts as missed here when its wake-up lateness plus its compute exceeded the period (the
daemon's own counter also includes the observer's time after the compute, so it counts a few more).
Misses are grouped into runs of consecutive missed ticks: an isolated miss is one tick too slow; a
long run is a stall and the catch-up after it (the loop runs overdue ticks back to back). Per
phase (tick index modulo N): the median compute and lateness and the miss share of the phases
with the most misses — a periodic cost (a telemetry batch every 10 ticks at 5 kHz, the 10 Hz
statistics) shows there — and how many of the isolated misses fall on phase 0. Per window of
``--window-s`` seconds of loop time: the busiest windows, and the misses outside the windows that
hold 100 or more (a host stall cluster).
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

RUN_BINS = (1, 2, 5, 20, 100, 1000)


def analyse(path: str, period_us: float, phases: list[int], top: int = 4, window_s: float = 2.0) -> None:
    d = np.load(path)
    tick, late, comp = d["tick"], d["late_us"], d["compute_us"]
    miss = (late + comp) > period_us
    n_miss = int(miss.sum())
    print(
        f"{path}: {len(tick)} ticks, {n_miss} missed ({100 * n_miss / max(len(tick), 1):.3f} %); "
        f"compute p50/p90/p99 {np.percentile(comp, 50):.1f}/{np.percentile(comp, 90):.1f}/"
        f"{np.percentile(comp, 99):.1f} us, late p50/p90/p99 {np.percentile(late, 50):.1f}/"
        f"{np.percentile(late, 90):.1f}/{np.percentile(late, 99):.1f} us; "
        f"{int((late > 1000).sum())} ticks woke > 1 ms late"
    )
    if n_miss:
        edges = np.diff(np.concatenate([[0], miss.astype(np.int8), [0]]))
        lens = np.flatnonzero(edges == -1) - np.flatnonzero(edges == 1)
        parts = []
        for lo, hi in zip(RUN_BINS, RUN_BINS[1:] + (None,)):
            m = lens >= lo if hi is None else (lens >= lo) & (lens < hi)
            label = f"{lo}" if hi == lo + 1 else (f"{lo}+" if hi is None else f"{lo}-{hi - 1}")
            parts.append(f"{label}: {int(m.sum())} runs, {100 * lens[m].sum() / n_miss:.0f} %")
        print("  misses by run length: " + "; ".join(parts))
        starts = np.flatnonzero(edges == 1)
        iso_ticks = tick[starts[lens == 1]]
        if phases:
            print(
                f"  isolated misses: {len(iso_ticks)}; on phase 0 of "
                + ", ".join(f"mod {m}: {int((iso_ticks % m == 0).sum())}" for m in phases)
            )
        win = ((tick - tick[0]) * period_us * 1e-6 // window_s).astype(np.int64)
        per_win = np.bincount(win[miss], minlength=int(win[-1]) + 1)
        busiest = np.argsort(per_win)[::-1][:3]
        outside = int(per_win[per_win < 100].sum())
        print(
            f"  per {window_s:g} s window: busiest "
            + ", ".join(f"{int(per_win[w])} at {w * window_s:g} s" for w in busiest)
            + f"; outside windows with 100+ misses: {outside} "
            f"({100 * outside / max(len(tick), 1):.3f} % of ticks)"
        )
    for m in phases:
        ph = tick % m
        med_c = np.array([np.median(comp[ph == p]) for p in range(m)])
        med_l = np.array([np.median(late[ph == p]) for p in range(m)])
        share = np.array([miss[ph == p].mean() for p in range(m)])
        worst = np.argsort(share)[::-1][:top]
        cells = ", ".join(
            f"{int(p)}: {100 * share[p]:.0f} % (compute {med_c[p]:.0f}, late {med_l[p]:.0f})" for p in worst
        )
        print(
            f"  phase mod {m}: typical compute {np.median(med_c):.0f} us, late "
            f"{np.median(med_l):.0f} us; most missed {cells}"
        )


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("dumps", nargs="+")
    ap.add_argument("--period-us", type=float, default=200.0)
    ap.add_argument("--phases", default="10,50,500")
    ap.add_argument("--window-s", type=float, default=2.0)
    args = ap.parse_args(argv)
    if args.window_s <= 0 or args.period_us <= 0:
        ap.error("--window-s and --period-us must be positive")
    phases = [int(x) for x in args.phases.split(",") if x]
    for p in args.dumps:
        analyse(p, args.period_us, phases, window_s=args.window_s)
    return 0


if __name__ == "__main__":
    sys.exit(main())
