#!/usr/bin/env python3
"""Per-tick cost of the fault monitor (ssgmt_rt.runtime.fault_detection.FaultMonitor.check) on the healthy path.

    python bench/bench_faults.py [--ticks 200000]

Prints the median over 5 repeats of the mean µs per ``check`` for: no controller, a controller
with two 20-tap weight arrays (the composite controller's size, via ``weights_view``), and with
``weights()`` returning lists (the slow fallback). Wall-clock figures on whatever the machine is
doing: noisy on a shared machine; the loop's budget is 1000 µs per tick.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

import numpy as np

from drivers.interface import Sample  # noqa: E402
from ssgmt_rt.runtime.fault_detection import FaultConfig, FaultMonitor  # noqa: E402


class Views:
    def __init__(self):
        self.g, self.c = np.full(20, 0.1), np.full(20, 0.05)

    def weights_view(self):
        return self.g, self.c


class Lists:
    def weights(self):
        return {"g": [0.1] * 20, "c": [0.05] * 20, "g_bias": 0.0, "c_bias": 0.0}


def per_check_us(controller, ticks: int) -> float:
    m = FaultMonitor(FaultConfig(), 1e-3)
    samples = [
        Sample(
            t_s=k * 1e-3,
            seq=k + 1,
            lockin_x_v=0.06,
            lockin_y_v=0.24,
            lockin_r_v=0.25 + 1e-4 * (k % 7),
            lockin_theta_rad=1.3,
            current_a=1.2,
            amp_voltage_v=27.0,
            temperature_c=22.0,
            force_n=700.0,
        )
        for k in range(1000)
    ]
    check = m.check
    t0 = time.perf_counter()
    for k in range(ticks):
        s = samples[k % 1000]
        s.seq = k + 1
        if check(s, 1.2 + 0.001 * (k % 5), controller) is not None:
            raise RuntimeError("false alarm in the benchmark")
    return (time.perf_counter() - t0) / ticks * 1e6


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--ticks", type=int, default=200_000)
    args = ap.parse_args(argv)
    for label, ctrl in (
        ("no controller", None),
        ("weights_view (2 x 20 taps)", Views()),
        ("weights() lists (2 x 20 taps + 2 biases)", Lists()),
    ):
        runs = [per_check_us(ctrl, args.ticks) for _ in range(5)]
        print(
            f"FaultMonitor.check, {label:<42s} {statistics.median(runs):6.2f} us/tick "
            f"(min {min(runs):.2f}, max {max(runs):.2f}; {args.ticks} ticks x 5)"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
