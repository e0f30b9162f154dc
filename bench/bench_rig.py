"""The simulated rig alone, in simulated time: 1 kHz tick, 20 kHz plant (config/sim.yaml).

    python bench/bench_rig.py [--ticks N] [--config FILE] [--against DIR ...] [--rounds R]
    python bench/bench_rig.py --parts [PROFILE] [--ticks N]
    python bench/bench_rig.py --same-as DIR [--ticks N]

Per command profile (hold, a 3 Hz 20 µm-class sine, a 0.1-100 Hz random current, 45 nm-class
steps) it prints the median, mean and 99th-percentile wall time of one ``write`` + ``read`` and the
real-time factor (loop period / mean tick time). The bar for rig + controller together is >= 10x
real time, i.e. <= 100 µs per tick; the rig should leave the controller most of that.
"x real time" is the loop period over the mean wall time per tick; "cpu us" the process CPU time
per tick.

``--against DIR``: the same measurement, side by side in one run, for another source tree (a
directory holding ``drivers/``, ``ssgmt_rt/`` and ``config/``, e.g. an older commit unpacked with
``git archive REV drivers ssgmt_rt config | tar -x -C DIR``), each tree in its own fresh process,
the trees taking turns for ``--rounds`` rounds; each figure is the median over the rounds.
``--parts``: the CPU time of each device model inside the running tick, for one profile.
``--same-as DIR``: not a timing: every Sample field of a set of runs (four configurations x the
profiles) in this tree and in DIR, and how many runs are bit-identical field by field.
The machine is shared with other work: figures are noisy (the load average is printed).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from side_by_side import fresh_runs  # noqa: E402  (bench/ is the script's directory)

PERIOD_S = 1e-3
COLUMNS = ("median", "mean", "p99", "cpu")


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


def bench(rig, currents: np.ndarray) -> tuple[np.ndarray, float]:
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


def measure(ticks: int, config: str | None) -> tuple[object, dict[str, dict[str, float]]]:
    """The rig and {profile: {median, mean, p99, cpu}} in µs per tick."""
    from drivers.sim.rig import SimRig

    rig = SimRig.from_file(config)
    rig.open(PERIOD_S)
    rig.enable_output(True)
    bench(rig, np.full(500, 0.5))  # warm-up (buffers, caches)
    out = {}
    for name, cur in profiles(ticks, np.random.default_rng(0)).items():
        us, cpu = bench(rig, cur)
        out[name] = {
            "median": float(np.median(us)),
            "mean": float(us.mean()),
            "p99": float(np.percentile(us, 99)),
            "cpu": cpu,
        }
    return rig, out


def parts(ticks: int, config: str | None, profile: str) -> None:
    """Where a tick goes: each device model's call timed (process CPU time) inside the running rig,
    so with the caches as the whole tick leaves them. Each timer costs ~0.3 µs, which the total
    includes and the parts do not."""
    from drivers.sim import rig as rig_module
    from drivers.sim.rig import SimRig

    rig = SimRig.from_file(config)
    rig.open(PERIOD_S)
    rig.enable_output(True)
    spent: dict[str, int] = {}
    clock = time.process_time_ns

    def timed(owner, attr: str, label: str) -> None:
        fn = getattr(owner, attr)
        spent.setdefault(label, 0)

        def wrapper(*a, **kw):
            t0 = clock()
            out = fn(*a, **kw)
            spent[label] += clock() - t0
            return out

        setattr(owner, attr, wrapper)

    timed(rig.amplifier, "step_values", "amplifier (drivers/sim/amplifier.py)")
    timed(rig.plant, "step", "plant (drivers/sim/plant.py)")
    timed(rig_module, "coil_phasor", "sensing phasor (drivers/sim/sensing.py)")
    timed(rig.lockin, "demodulate_linear", "lock-in (drivers/sim/lockin.py)")
    sensors = "reference sensors (drivers/sim/sensors.py)"
    timed(rig.thermocouple, "step", sensors)
    timed(rig.force_sensor, "measure", sensors)
    timed(rig.laser, "measure", sensors)
    cur = profiles(ticks + 500, np.random.default_rng(0))[profile].tolist()
    write, read = rig.write, rig.read
    for c in cur[:500]:
        write(c)
        read()
    for label in spent:
        spent[label] = 0
    t0 = clock()
    for c in cur[500:]:
        write(c)
        read()
    total = (clock() - t0) / ticks / 1e3
    print(
        f"sim rig, profile {profile!r}: process CPU us per tick over {ticks} ticks; load average "
        f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} cores"
    )
    for label, ns in sorted(spent.items(), key=lambda kv: -kv[1]):
        print(f"  {label:44s} {ns / ticks / 1e3:6.1f}")
    rest = total - sum(spent.values()) / ticks / 1e3
    print(f"  {'the rest of write() + read() and the timers':44s} {rest:6.1f}")
    print(f"  {'total':44s} {total:6.1f}")


#: The runs --same-as compares: configuration variants of config/sim.yaml x every profile.
VARIANTS = ("default", "variation 0.1 seed 3", "uncompensated coil + coil noise", "no ramp, 40 °C")


def sample_runs(ticks: int) -> dict[str, list[list[float]]]:
    """Every Sample field (and the true displacement and temperature) of each variant x profile
    run, with a load step at the middle and a 2.5 A step (overload with the uncompensated coil)
    near the end."""
    from dataclasses import astuple, replace

    from drivers.sim.rig import SimRig, load_sim_config

    cfg = load_sim_config()
    variants = dict(
        zip(
            VARIANTS,
            (
                cfg,
                replace(cfg, variation=0.1, seed=3),
                replace(cfg, sensing=replace(cfg.sensing, drive_coupling=1.0, noise_v_per_rthz=1e-7)),
                replace(cfg, command_ramp=False, ambient_c=40.0),
            ),
        )
    )
    out = {}
    for vname, c in variants.items():
        for pname, cur in profiles(ticks, np.random.default_rng(0)).items():
            rig = SimRig(c)
            rig.open(PERIOD_S)
            rig.enable_output(True)
            rows = []
            for k, i in enumerate(cur.tolist()):
                if k == ticks // 2:
                    rig.set_load_force_n(20.0)
                rig.write(i if k < ticks - ticks // 15 else 2.5)
                rows.append(
                    [float(v) for v in astuple(rig.read())] + [rig.true_displacement_m(), rig.temperature_c()]
                )
            out[f"{vname} / {pname}"] = rows
    return out


def same_as(args) -> int:
    from drivers.interface import Sample

    fields = [f for f in Sample.__slots__] + ["true displacement", "rod temperature"]
    here = Path(__file__).resolve()
    tree = Path(args.same_as).resolve()
    done = subprocess.run(
        [sys.executable, str(here), "--sample-json", "--ticks", str(args.ticks)],
        cwd=tree,
        env=dict(os.environ, PYTHONPATH=str(tree)),
        capture_output=True,
        text=True,
    )
    if done.returncode != 0:
        print(done.stderr, file=sys.stderr)
        return 1
    theirs = json.loads(done.stdout)
    ours = sample_runs(args.ticks)
    print(
        f"sim rig: this tree against {tree}, {len(ours)} runs of {args.ticks} ticks "
        f"({len(VARIANTS)} configurations x {len(ours) // len(VARIANTS)} profiles)"
    )
    print(
        f"{'field':22s} {'runs bit-identical':>18s} {'max |difference|':>17s}   "
        f"by configuration: " + ", ".join(VARIANTS)
    )
    for j, name in enumerate(fields):
        same, worst = 0, dict.fromkeys(VARIANTS, 0.0)
        for key, rows in ours.items():
            a = np.array([r[j] for r in rows])
            b = np.array([r[j] for r in theirs[key]])
            same += bool(np.array_equal(a, b, equal_nan=True))
            with np.errstate(invalid="ignore"):
                d = np.abs(a - b)
            variant = key.split(" / ")[0]
            worst[variant] = max(worst[variant], float(np.nanmax(d)) if np.isfinite(d).any() else 0.0)
        by = "" if same == len(ours) else "   " + ", ".join(f"{w:.2g}" for w in worst.values())
        print(f"{name:22s} {same:>11d} of {len(ours):<4d} {max(worst.values()):17.3g}{by}")
    return 0


def row(label: str, name: str, f: dict[str, float]) -> str:
    return (
        f"{label}{name:22s} {f['median']:10.1f} {f['mean']:9.1f} {f['p99']:8.1f} {f['cpu']:7.1f} "
        f"{PERIOD_S * 1e6 / f['mean']:12.1f}"
    )


def side_by_side(args) -> int:
    here = Path(__file__).resolve()
    trees = [("this tree", here.parent.parent)] + [(str(d), Path(d).resolve()) for d in args.against]
    for label, tree in trees:
        if not (tree / "drivers" / "sim" / "rig.py").is_file():
            print(f"bench_rig: {tree} has no drivers/sim/rig.py", file=sys.stderr)
            return 2
    load0 = os.getloadavg()[0]
    extra = ["--ticks", str(args.ticks)]
    if args.config:
        extra += ["--config", str(Path(args.config).resolve())]
    runs = fresh_runs(here, extra, trees, args.rounds)
    if runs is None:
        return 1
    load1 = os.getloadavg()[0]
    print(
        f"sim rig side by side: {args.ticks} ticks per profile, {args.rounds} rounds (fresh process "
        f"per tree and round, trees in turn), median over rounds; load average {load0:.1f} -> "
        f"{load1:.1f} on {os.cpu_count()} cores"
    )
    width = max(len(label) for label in runs) + 2
    print(
        f"{'tree':{width}s}{'profile':22s} {'median us':>10s} {'mean us':>9s} {'p99 us':>8s} "
        f"{'cpu us':>7s} {'x real time':>12s}"
    )
    for name in runs[trees[0][0]][0]:
        for label, rounds in runs.items():
            f = {c: statistics.median(r[name][c] for r in rounds) for c in COLUMNS}
            print(row(f"{label:{width}s}", name, f))
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ticks", type=int, default=10_000)
    ap.add_argument("--config", default=None)
    ap.add_argument(
        "--against",
        action="append",
        default=[],
        metavar="DIR",
        help="another source tree to measure side by side (repeatable)",
    )
    ap.add_argument("--rounds", type=int, default=3, help="rounds with --against")
    ap.add_argument(
        "--parts",
        metavar="PROFILE",
        nargs="?",
        const="sine 3 Hz 0.4 A",
        help="time each device model inside the tick for one profile (default the sine)",
    )
    ap.add_argument(
        "--same-as",
        metavar="DIR",
        help="compare every Sample field of a set of runs "
        "with another source tree's (are the results unchanged?)",
    )
    ap.add_argument("--json", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--sample-json", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.sample_json:
        print(json.dumps(sample_runs(args.ticks)))
        return 0
    if args.same_as:
        return same_as(args)
    if args.ticks < 100 or args.rounds < 1:
        ap.error("--ticks must be >= 100 and --rounds >= 1")
    if args.parts is not None:
        if args.parts not in profiles(100, np.random.default_rng(0)):
            ap.error(f"--parts: unknown profile {args.parts!r}")
        parts(args.ticks, args.config, args.parts)
        return 0
    if args.against:
        return side_by_side(args)
    rig, out = measure(args.ticks, args.config)
    if args.json:
        print(json.dumps(out))
        return 0
    print(
        f"sim rig: {rig.config.plant_hz:g} Hz plant, {rig.waveform_hz:g} Sa/s waveform, "
        f"{PERIOD_S * 1e3:g} ms tick, {args.ticks} ticks per profile; load average "
        f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} cores"
    )
    print(
        f"{'profile':22s} {'median us':>10s} {'mean us':>9s} {'p99 us':>8s} {'cpu us':>7s} "
        f"{'x real time':>12s}"
    )
    for name, f in out.items():
        print(row("", name, f))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
