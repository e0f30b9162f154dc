"""Per-tick cost of the control law: H⁻¹ + NLMS Ĝ + FxNLMS C + GRNN self-sensing (K = 20).

    python bench/bench_control.py [--ticks N] [--centres 2000] [--params FILE] [--grnn] [--first]

Times ``CompositeController.step(sample, t_s)`` (the whole per-tick law: sample checks, GRNN on
``r``+``theta``, trajectory with preview, Ĝ update, C update and output, H⁻¹ of every calibrated
level, limits) and prints median / 99th percentile / max in µs for:

- ``1 level``: one calibrated temperature, ``--centres`` GRNN centres (the bar: p50 ≤ 25 µs,
  p99 ≤ 60 µs with 2000 centres);
- ``3 levels, between``: three temperatures and a thermocouple between two of them, so two GRNNs of
  ``--centres``/2 each are evaluated (the calibration caps each level at half the total) and three
  H⁻¹ are stepped;
- the same per mode (feedforward skips the adaptive filters).

With ``--grnn`` (needs ``--params``): ``GRNN.step`` of the first level alone, on inputs near its
centres, with the window of nearby centres (the product) against summing every centre (the window
opened to all), taking turns, median of 7 rounds.

With ``--python``: the kernels' Python (numpy) bound instead of the C accelerator, as on an
install without a compiler.

With ``--first``: the first ticks of a controller built first thing in the process (3 levels,
between two), in µs: what the loop's first tick costs (first calls: numpy's and Python's own, and
the kernels', whose first call loads nothing: they are C, or plain Python).

Models are synthetic (random centres, a PI model with the paper's 11 operators and order 4, a
20-tap FIR) unless ``--params`` gives a calibration file. The collector is frozen and disabled
while timing, as the loop's ``gc_mode: manual`` does. The machine is shared: figures are noisy;
the load average is printed.
"""

from __future__ import annotations

import argparse
import gc
import math
import os
import time

import numpy as np

from drivers.interface import Sample  # noqa: E402
from ssgmt_rt.control.composite import CompositeController  # noqa: E402
from ssgmt_rt.control.grnn import GRNN  # noqa: E402
from ssgmt_rt.control.hysteresis import PIModel, bernstein_to_monomial, thresholds  # noqa: E402
from ssgmt_rt.control.params import ControlModels, LevelModels, load_models  # noqa: E402

PERIOD = 1e-3


def synthetic_models(temps, centres_per_level, taps=20, seed=0) -> ControlModels:
    rng = np.random.default_rng(seed)
    w_p = tuple(bernstein_to_monomial([0.0, 0.2, 0.5, 0.8, 1.0]))
    r = tuple(thresholds(10))
    w_h = (0.55, 0.15, 0.08, 0.06, 0.05, 0.04, 0.03, 0.02, 0.01, 0.005, 0.005)
    levels = []
    for k, t in enumerate(temps):
        fwd = PIModel(-0.5, 3.0, 5.0 - k, 85.0, w_p, r, w_h, input_unit="a", output_unit="um")
        inv = PIModel(5.0 - k, 85.0, -0.5, 3.0, w_p, r, w_h, input_unit="um", output_unit="a")
        y = rng.uniform(5, 90, centres_per_level)
        x = np.column_stack(
            (
                0.36 - 1.9e-3 * y + 1e-3 * rng.standard_normal(y.size),
                0.8 + 6e-3 * y + 1e-3 * rng.standard_normal(y.size),
            )
        )
        net = GRNN(x, y, 0.01, input_names=("r", "theta"))
        levels.append(LevelModels(temperature_c=float(t), forward=fwd, inverse=inv, sensor=net))
    g = np.zeros(taps)
    g[:4] = [0.1, 0.5, 0.3, 0.1]
    return ControlModels(
        levels=tuple(levels),
        g_fir=g,
        period_s=PERIOD,
        sensing_delay_ticks=2.0,
        open_loop=(20.0, 30.0),
        current_range_a=(-0.5, 2.5),
        displacement_range_um=(5.0, 90.0),
    )


def time_steps(ctrl, ticks, temperature_c) -> np.ndarray:
    ctrl.set_trajectory({"kind": "sine", "amplitude_um": 20, "frequency_hz": 3, "offset_um": 40})
    samples = []
    for k in range(512):
        y = 40 + 20 * math.sin(2 * math.pi * 3 * k * PERIOD)
        samples.append(
            Sample(
                t_s=k * PERIOD,
                seq=k,
                lockin_x_v=0.3,
                lockin_y_v=0.1,
                lockin_r_v=0.36 - 1.9e-3 * y,
                lockin_theta_rad=0.8 + 6e-3 * y,
                current_a=0.5,
                temperature_c=temperature_c,
            )
        )
    for k in range(2000):  # warm-up (caches, branch history)
        ctrl.step(samples[k % 512], k * PERIOD)
    out = np.empty(ticks)
    perf = time.perf_counter_ns
    gc.collect()
    gc.freeze()
    gc.disable()
    try:
        for k in range(ticks):
            s = samples[k % 512]
            t0 = perf()
            ctrl.step(s, (2000 + k) * PERIOD)
            out[k] = perf() - t0
    finally:
        gc.enable()
        gc.unfreeze()
    return out * 1e-3


def bench_grnn(models: ControlModels, n: int) -> None:
    """GRNN.step of the first level: the window of nearby centres against every centre."""
    g = models.levels[0].sensor
    full = GRNN(g.centres, g.targets, g.sigma, mean=g.mean, std=g.std, input_names=g.input_names)
    full._w_half = math.inf  # the window holds every centre: the plain full sum
    rng = np.random.default_rng(0)
    xs = g.centres[rng.integers(0, g.n_centres, n)] + rng.normal(0, 2 * g.sigma, (n, g.n_inputs)) * g.std
    rows = [np.array(x) for x in xs]
    times: dict[str, list[float]] = {"window": [], "all centres": []}
    gc.collect()
    gc.freeze()
    gc.disable()
    try:
        for _ in range(7):
            for name, net in (("window", g), ("all centres", full)):
                t0 = time.perf_counter()
                for x in rows:
                    net.step(x)
                times[name].append((time.perf_counter() - t0) / n * 1e6)
    finally:
        gc.enable()
        gc.unfreeze()
    diff = max(abs(g.step(x) - full.step(x)) for x in rows[:2000])
    print(
        f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores; GRNN of the first level: "
        f"{g.n_centres} centres, {g.n_inputs} inputs, sigma {g.sigma:.4g}; {n} inputs near the centres"
    )
    for name, v in times.items():
        print(
            f"  {name:12s} median {np.median(v):6.2f} us per step (rounds: {', '.join(f'{x:.2f}' for x in v)})"
        )
    print(f"  largest difference between the two: {diff:.3g} um")


def first_ticks(centres: int, n: int = 5) -> None:
    models = synthetic_models([22.0, 40.0, 70.0], centres // 2)
    t0 = time.perf_counter()
    ctrl = CompositeController.from_models(models, PERIOD, mode="hybrid")
    t1 = time.perf_counter()
    ctrl.set_trajectory({"kind": "sine", "amplitude_um": 20, "frequency_hz": 3, "offset_um": 40})
    y = 40.0
    s = Sample(
        t_s=0.0,
        seq=0,
        lockin_x_v=0.3,
        lockin_y_v=0.1,
        lockin_r_v=0.36 - 1.9e-3 * y,
        lockin_theta_rad=0.8 + 6e-3 * y,
        current_a=0.5,
        temperature_c=31.0,
    )
    perf = time.perf_counter_ns
    out = []
    for k in range(n):
        a = perf()
        ctrl.step(s, k * PERIOD)
        out.append((perf() - a) * 1e-3)
    print(
        f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores; a fresh controller (3 levels, between; "
        f"built in {(t1 - t0) * 1e3:.1f} ms): first {n} ticks " + ", ".join(f"{v:.1f}" for v in out) + " us"
    )


def use_python_kernels() -> None:
    """Bind the control kernels' Python where the C accelerator (ssgmt_rt/control/_fast.c) was
    bound: what an install without a compiler runs."""
    from ssgmt_rt.control import composite, force, grnn, hysteresis, nlms

    hysteresis.pi_step = hysteresis._pi_step_py
    hysteresis.pi_step_levels = composite.pi_step_levels = hysteresis._pi_step_levels_py
    for name in ("_dot", "_nlms_update", "_ghat_update", "_fx_adapt", "_fx_output", "_hybrid"):
        setattr(nlms, name, getattr(nlms, f"{name}_py"))
    grnn.grnn_window = grnn._grnn_window_py
    force._accel = None  # LoadModel.step takes step_py


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ticks", type=int, default=20_000)
    ap.add_argument("--centres", type=int, default=2000, help="GRNN centres evaluated per tick (total)")
    ap.add_argument("--params", help="a calibration file instead of synthetic models")
    ap.add_argument("--grnn", action="store_true", help="GRNN.step alone: window vs all centres (--params)")
    ap.add_argument("--first", action="store_true", help="the first ticks of a fresh controller, first thing")
    ap.add_argument(
        "--python",
        action="store_true",
        help="the kernels' Python instead of the C accelerator (an install without a compiler)",
    )
    args = ap.parse_args()
    if args.python:
        use_python_kernels()
    if args.first:
        first_ticks(args.centres)
        return
    if args.grnn:
        if not args.params:
            ap.error("--grnn needs --params FILE (a calibration file)")
        bench_grnn(load_models(args.params), args.ticks)
        return

    cases = []
    if args.params:
        m = load_models(args.params)
        temps = m.temperatures_c
        between = 0.5 * (temps[0] + temps[1]) if len(temps) > 1 else temps[0]
        cases.append((f"{args.params}: at {temps[0]:.1f} °C", m, temps[0], "hybrid"))
        cases.append((f"{args.params}: at {between:.1f} °C", m, between, "hybrid"))
    else:
        one = synthetic_models([22.0], args.centres)
        three = synthetic_models([22.0, 40.0, 70.0], args.centres // 2)
        for mode in ("hybrid", "hybrid_feedback", "feedforward"):
            cases.append((f"1 level, {args.centres} centres", one, 22.0, mode))
        for mode in ("hybrid", "feedforward"):
            cases.append((f"3 levels, between (2 x {args.centres // 2} centres)", three, 31.0, mode))

    print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores; {args.ticks} ticks per case")
    print(f"{'case':48s} {'mode':16s} {'p50 us':>8s} {'p99 us':>8s} {'max us':>8s} {'mean us':>8s}")
    for label, models, temp, mode in cases:
        ctrl = CompositeController.from_models(models, PERIOD, mode=mode)
        t = time_steps(ctrl, args.ticks, temp)
        print(
            f"{label:48s} {mode:16s} {np.percentile(t, 50):8.1f} {np.percentile(t, 99):8.1f} "
            f"{t.max():8.1f} {t.mean():8.1f}"
        )


if __name__ == "__main__":
    main()
