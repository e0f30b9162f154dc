"""The simulated rig alone, in simulated time: 1 kHz tick, 20 kHz plant (config/sim.yaml).

    python bench/bench_rig.py [--ticks N] [--config FILE]

Per command profile (hold, a 3 Hz 20 µm-class sine, a 0.1-100 Hz random current, 45 nm-class
steps) it prints the median, mean and 99th-percentile wall time of one ``write`` + ``read`` and the
real-time factor (loop period / mean tick time). The bar for rig + controller together is >= 10x
real time, i.e. <= 100 µs per tick; the rig should leave the controller's 20-30 µs of room.
"x real time" is the loop period over the mean wall time per tick; "cpu us" the process CPU time
per tick.
The machine is shared with other work: figures are noisy, run twice.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from drivers.sim.rig import SimRig

PERIOD_S = 1e-3


def profiles(n: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
    t = np.arange(n) * PERIOD_S
    import scipy.signal

    sos = scipy.signal.butter(4, (0.1, 100.0), btype="bandpass", fs=1 / PERIOD_S, output="sos")
    w = scipy.signal.sosfilt(sos, rng.standard_normal(n))
    return {
        "hold 0.5 A": np.full(n, 0.5),
        "sine 3 Hz 0.4 A": 0.8 + 0.4 * np.sin(2 * np.pi * 3 * t),
        "random 0.1-100 Hz": 0.3 + 0.02 * w / np.std(w),
        "steps every 0.3 s": 0.2 + 1e-3 * np.floor(t / 0.3),
    }


def bench(rig: SimRig, currents: np.ndarray) -> tuple[np.ndarray, float]:
    """Wall time of each tick (µs) and the process CPU time per tick (µs, less sensitive to other
    processes on a shared machine)."""
    out = np.empty(len(currents))
    write, read, clock = rig.write, rig.read, time.perf_counter_ns
    cpu0 = time.process_time()
    for k, c in enumerate(currents.tolist()):
        t0 = clock()
        write(c)
        read()
        out[k] = clock() - t0
    cpu_us = (time.process_time() - cpu0) / len(currents) * 1e6
    return out * 1e-3, cpu_us


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ticks", type=int, default=10_000)
    ap.add_argument("--config", default=None)
    args = ap.parse_args(argv)
    rig = SimRig.from_file(args.config)
    rig.open(PERIOD_S)
    rig.enable_output(True)
    print(f"sim rig: {rig.config.plant_hz:g} Hz plant, {rig.waveform_hz:g} Sa/s waveform, "
          f"{PERIOD_S * 1e3:g} ms tick, {args.ticks} ticks per profile")
    print(f"{'profile':22s} {'median us':>10s} {'mean us':>9s} {'p99 us':>8s} {'cpu us':>7s} "
          f"{'x real time':>12s}")
    bench(rig, np.full(500, 0.5))                       # warm-up (buffers, caches)
    for name, cur in profiles(args.ticks, np.random.default_rng(0)).items():
        us, cpu = bench(rig, cur)
        print(f"{name:22s} {np.median(us):10.1f} {us.mean():9.1f} {np.percentile(us, 99):8.1f} "
              f"{cpu:7.1f} {PERIOD_S * 1e6 / us.mean():12.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
