"""Per-tick cost of the device emulators (lock-in, amplifier) on a 1 ms tick of 20 sub-steps at 20 kHz.

    python bench/bench_lockin.py [--ticks N]

Prints the median and 99th-percentile wall time per call. The machine is shared: figures are noisy.
For comparison it also times the pure reference demodulate_signal (scipy.signal.sosfilt) on one block.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from drivers.sim.amplifier import AmplifierEmulator, AmplifierParams
from drivers.sim.lockin import SQRT2, LockInEmulator, LockInEmulatorParams, demodulate_signal

FS = 20_000.0
N = 20


def timed(fn, ticks):
    out = np.empty(ticks)
    for k in range(ticks):
        t0 = time.perf_counter_ns()
        fn(k)
        out[k] = (time.perf_counter_ns() - t0) * 1e-3
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ticks", type=int, default=20_000)
    args = ap.parse_args()

    li = LockInEmulator(LockInEmulatorParams(), FS, np.random.default_rng(0))
    amp = AmplifierEmulator(AmplifierParams())
    amp.set_output(True)
    phase = li.oscillator_phase(N)
    v = SQRT2 * 0.2 * np.cos(phase + 0.3)
    exc = li.excitation_v(phase)
    zi = [None]

    def lockin_tick(k):
        ph = li.oscillator_phase(N)
        li.excitation_v(ph)
        li.demodulate(v, ph)

    def demod_only(k):
        li.demodulate(v, phase)

    def amp_tick(k):
        t = k * 1e-3
        amp.command(0.5 + 0.1 * np.sin(k * 0.01), t)
        amp.step(t, 1 / FS, N, 22.4, 0.1, exc)

    def reference(k):
        *_, zi[0] = demodulate_signal(v, phase, FS, 2.74e-4, 8, zi=zi[0])

    print(f"{args.ticks} ticks of {N} samples at {FS:g} Sa/s (noisy: shared 2-core machine)")
    for name, fn in [
        ("lock-in tick (phase + excitation + demodulate)", lockin_tick),
        ("lock-in demodulate only", demod_only),
        ("amplifier command + step", amp_tick),
        ("reference demodulate_signal (sosfilt)", reference),
    ]:
        us = timed(fn, args.ticks)
        print(f"{name:48s} median {np.median(us):6.1f} us   p99 {np.percentile(us, 99):6.1f} us")


if __name__ == "__main__":
    main()
