"""The daemon's tick in simulated time: what the loop thread of ``ssgmt run`` costs per tick, by part.

    python bench/bench_tick.py [--rate 5000] [--ticks N] [--models FILE]
    python bench/bench_tick.py --against DIR [--against DIR ...] [--chunks C] [--rounds R]
    python bench/bench_tick.py --profile [N]

What it builds: the daemon's own objects (:meth:`ssgmt_rt.service.daemon.Daemon.from_config` on
config/sim.yaml at ``--rate``; then what ``Daemon.start`` builds for the loop thread: the rig
opened at the period, the controller from the calibration, the telemetry capture, the supervisor,
the fault monitor, ``monitored_tick``, the daemon's observer and ``loop_from_config`` with the
``loop:`` section, so the manual gc of the daemon too) but no sockets and no threads: ``loop.run``
runs in the calling thread against a :class:`~ssgmt_rt.runtime.loop.SimClock`, so the figures are the
per-tick work alone, without the wake-up latency. The calibration is the one the daemon would
load at that rate (``daemon.models: auto``: the cached calibration of ``ssgmt simulate``, made
now if missing, ~100 s at 5 kHz), or ``--models FILE``. The supervisor gets the commands
bench/bench_loop.py sends (mode hybrid, arm, 0.5 s later track the 3 Hz 20 um sine), 1.5 s of loop
time pass, then ``--ticks`` ticks are measured. Full telemetry batches are handed back between
chunks of ticks (the publisher thread's job; its encoding is not the loop's cost).

Printed per tick (median, mean, p99 in us): the whole tick in wall time and in the thread's CPU
time (from one timestamp per tick taken in the clock's ``sleep_until``: read, monitor, supervisor
and controller, write, observer, the loop's statistics, gc), then each part, timed in a second
run of the same build with a timer around each (rig read, rig write, fault monitor, supervisor
without the controller, controller, observer with the telemetry capture, gc); "loop bookkeeping"
is the whole tick of the first run less the parts' means (each part's figure includes its
timer's ~0.1 us, so the bookkeeping is slightly under-counted).

``--against DIR``: side by side in one run with another source tree (a directory holding
``drivers/``, ``ssgmt_rt/`` and ``config/``, e.g. ``git archive REV | tar -x -C DIR``). The whole
tick: each tree built and started in its own process, then ``--chunks`` chunks of 2000 ticks
measured per tree, the processes taking turns chunk by chunk (this shared VM's speed drifts by
tens of per cent within a minute: interleaving puts the drift on both trees alike), with the
median of the per-chunk ratios. The parts: a fresh process per tree and round, the trees taking
turns for ``--rounds`` rounds, each figure the median over the rounds. Every tree uses the same
calibration file (resolved once here).
``--profile [N]``: the top N cProfile entries (by own time) of the measured ticks.
The machine is shared (2 cores): figures are noisy; the load average is printed.
"""

from __future__ import annotations

import argparse
import array
import cProfile
import gc
import io
import json
import os
import pstats
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from side_by_side import fresh_runs  # noqa: E402  (bench/ is the script's directory)

SINE = {"kind": "sine", "amplitude_um": 20.0, "frequency_hz": 3.0, "offset_um": 40.0}
PARTS = (
    "rig read",
    "rig write",
    "fault monitor",
    "supervisor (without the controller)",
    "controller",
    "observer + telemetry capture",
    "gc",
)
_TIMED = (
    "rig read",
    "rig write",
    "fault monitor",
    "supervisor + controller",
    "controller",
    "observer + telemetry capture",
    "gc",
)
CHUNK_TICKS = 2000  # fewer than the capture's buffers hold (256 x 10 ticks at 5 kHz)


def daemon_config(rate_hz: float, runtime_dir: Path, models: str = "auto") -> dict:
    """config/sim.yaml as bench/bench_loop.py runs it at ``rate_hz`` (the calibration at that
    period, the lock-in's output at the loop rate), at normal priority, unpinned, no PM QoS request
    (nothing here waits on a real clock)."""
    from ssgmt_rt.config import default_config_path, read_yaml

    cfg = read_yaml(default_config_path("sim.yaml"))
    cfg["loop"] = {
        **(cfg.get("loop") or {}),
        "rate_hz": rate_hz,
        "wait_policy": "sleep",
        "priority": 0,
        "cpus": [],
        "cpu_latency_us": -1,
        "lock_memory": False,
        "max_consecutive_misses": 1_000_000,
    }
    cfg["daemon"] = {**(cfg.get("daemon") or {}), "runtime_dir": str(runtime_dir), "models": models}
    if abs(rate_hz - 1000.0) > 1e-9:
        cfg["calibration"] = {
            **(cfg.get("calibration") or {}),
            "period_s": 1.0 / rate_hz,
            "temperatures_c": [22.0],
        }
        rig = dict(cfg["rig"])
        rig["lockin"] = {**(rig.get("lockin") or {}), "rate_hz": rate_hz}
        cfg["rig"] = rig
    return cfg


def resolve_models(rate_hz: float, models: str) -> str:
    """The calibration file the daemon would load (``auto``: made now if not cached)."""
    if models != "auto":
        return str(Path(models).resolve())
    from ssgmt_rt.cli.daemon import ensure_sim_calibration
    from ssgmt_rt.config import default_config_path

    cfg = daemon_config(rate_hz, Path(tempfile.gettempdir()), "auto")
    cfg = ensure_sim_calibration(cfg, default_config_path("sim.yaml"), "bench_tick")
    return cfg["daemon"]["models"]


class StampClock:
    """A SimClock that stamps the wall and thread CPU clocks each time the loop waits (one stamp
    per tick: the span between two stamps is one whole tick)."""

    def __init__(self, n: int):
        from ssgmt_rt.runtime.loop import SimClock

        self.sim = SimClock()
        self.spins = False
        self.now_s = self.sim.now_s
        self.wall = array.array("q", bytes(8 * n))
        self.cpu = array.array("q", bytes(8 * n))
        self.i = 0
        self.on = False

    def prepare(self) -> list[str]:
        return []

    def sleep_until(self, deadline_s: float) -> None:
        if self.on:
            i = self.i
            self.wall[i] = time.perf_counter_ns()
            self.cpu[i] = time.thread_time_ns()
            self.i = i + 1
        self.sim.sleep_until(deadline_s)


class Timers:
    """Wrappers that add each call's wall time (ns) to a per-tick slot of its part."""

    def __init__(self, n: int):
        self.n = n
        self.tick = -1
        self.spent = {p: [0] * n for p in _TIMED}
        self.on = False

    def wrap(self, part: str, fn):
        acc = self.spent[part]
        clock = time.perf_counter_ns

        def timed(*a, **kw):
            if not self.on:
                return fn(*a, **kw)
            t0 = clock()
            out = fn(*a, **kw)
            acc[self.tick] += clock() - t0
            return out

        return timed


class _GcShim:
    """ssgmt_rt.runtime.loop's ``gc`` with the loop's manual collections (``collect(generation)``) timed;
    the full collection before each ``run`` is not a tick's."""

    def __init__(self, timed_collect):
        self._timed = timed_collect

    def collect(self, *generation):
        return self._timed(*generation) if generation else gc.collect()

    def __getattr__(self, name):
        return getattr(gc, name)


def build(rate_hz: float, models: str, n_stamps: int, timers: Timers | None = None):
    """The daemon's loop-thread objects (Daemon.start without sockets and threads), wired by
    build_pipeline as the daemon wires them."""
    from ssgmt_rt.runtime import loop as loop_module
    from ssgmt_rt.runtime.pipeline import build_pipeline
    from ssgmt_rt.service.daemon import Daemon
    from ssgmt_rt.service.telemetry import Publisher

    # the runtime directory is only named (no socket is bound): nothing is created there
    cfg = daemon_config(rate_hz, Path(tempfile.gettempdir()) / "bench-tick-no-sockets", models)
    d = Daemon.from_config(cfg)
    period = d.loop_cfg.period_s
    caps = d.rig.open(period)
    d.controller = d.controller_factory(period, caps)
    ctrl = d.controller
    d.mode_names = tuple(getattr(ctrl, "MODES", None) or getattr(ctrl, "modes", None) or ())
    d.capture = d._make_capture(period)  # encodes each full batch, as in the daemon
    d.publisher = Publisher(d, d.telemetry_endpoint)  # not started: events queue up

    def time_parts(sup, monitor) -> None:  # before the tick takes their methods
        if timers is not None:
            w = timers.wrap
            d.rig.read = w("rig read", d.rig.read)
            d.rig.write = w("rig write", d.rig.write)
            monitor.check = w("fault monitor", monitor.check)
            sup.tick = w("supervisor + controller", sup.tick)
            ctrl.step = w("controller", ctrl.step)
            loop_module.gc = _GcShim(w("gc", gc.collect))

    clock = StampClock(n_stamps)
    pipe = build_pipeline(
        d.rig,
        ctrl,
        caps,
        period_s=period,
        supervisor_config=d.sup_cfg,
        fault_config=d.fault_cfg,
        loop_config=d.loop_cfg,
        clock=clock,
        on_event=d.publisher.post_event,
        on_experiment_done=d._experiment_done,
        on_built=time_parts,
    )
    d.sup, d.monitor, d.loop = pipe.supervisor, pipe.monitor, pipe.loop
    observer = d._make_observer()  # it reads the supervisor built just now
    if timers is not None:
        observer = timers.wrap("observer + telemetry capture", observer)
    d.loop.observer = observer
    return d, clock


def start(d, clock) -> None:
    """bench_loop's commands and 2 s of loop time: the supervisor is then tracking the sine."""
    from ssgmt_rt.control.trajectory import trajectory_from_config

    rate = 1.0 / d.loop.period_s
    sup = d.sup
    sup.submit("mode", name="hybrid")
    sup.submit("arm")
    run_ticks(d, clock, int(round(0.5 * rate)), False)
    sup.submit("track", trajectory=trajectory_from_config(dict(SINE), "trajectory"), label="bench sine 3 Hz")
    run_ticks(d, clock, int(round(1.5 * rate)), False)
    check_running(d)


def check_running(d) -> None:
    if d.sup.state != "running":
        raise SystemExit(
            f"bench_tick: the supervisor is {d.sup.state!r}, not running (fault: {d.sup.fault_cause})"
        )


def run_ticks(
    d, clock, ticks: int, measure: bool, timers: Timers | None = None, profile: cProfile.Profile | None = None
) -> None:
    """``ticks`` ticks in chunks; full telemetry batches and events handed back in between, as
    the publisher thread does. ``measure``: the clock stamps them (and the timers, the profile)."""
    cap, pub = d.capture, d.publisher
    left = ticks
    while left > 0:
        k = min(CHUNK_TICKS, left)
        clock.on = measure
        if timers is not None:
            timers.on = measure
        if profile is not None and measure:
            profile.enable()
        d.loop.run(k)
        if profile is not None and measure:
            profile.disable()
        clock.on = False
        if timers is not None:
            timers.on = False
        while cap.ready:
            cap.release(cap.ready.popleft())
        pub.events.clear()
        pub.frames.clear()
        left -= k


def drive(d, clock, n: int, timers: Timers | None = None, profile: cProfile.Profile | None = None):
    """:func:`start`, then ``n`` measured ticks."""
    start(d, clock)
    run_ticks(d, clock, n, True, timers, profile)
    check_running(d)


def serve(rate_hz: float, models: str) -> int:
    """For --against: build, start, print ``ready``, then per ``run`` line on stdin measure one
    chunk of ticks and print its ticks' wall and CPU µs as one JSON line."""
    d, clock = build(rate_hz, models, CHUNK_TICKS)
    gc.collect()
    start(d, clock)
    print("ready", flush=True)
    for line in sys.stdin:
        if line.strip() != "run":
            break
        clock.i = 0
        run_ticks(d, clock, CHUNK_TICKS, True)
        check_running(d)
        wall, cpu, _ = tick_spans(clock, [0])
        print(json.dumps({"wall": wall.tolist(), "cpu": cpu.tolist()}), flush=True)
    return 0


def interleaved(trees: list[tuple[str, Path]], rate_hz: float, models: str, chunks: int) -> dict:
    """Every tree in its own process, all built and started, then measured chunk by chunk in
    turn (the order alternating): the machine's drifts fall on every tree alike."""
    here = Path(__file__).resolve()
    procs = {}
    for label, tree in trees:
        procs[label] = subprocess.Popen(
            [sys.executable, str(here), "--serve", "--rate", str(rate_hz), "--models", models],
            cwd=tree,
            env=dict(os.environ, PYTHONPATH=str(tree)),
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
        )
    try:
        for label, p in procs.items():
            if p.stdout.readline().strip() != "ready":
                raise SystemExit(f"bench_tick: {label} did not start (see its stderr)")
        got: dict[str, list[dict]] = {label: [] for label in procs}
        order = list(procs)
        for c in range(chunks):
            for label in order if c % 2 == 0 else order[::-1]:
                p = procs[label]
                p.stdin.write("run\n")
                p.stdin.flush()
                got[label].append(json.loads(p.stdout.readline()))
    finally:
        for p in procs.values():
            if p.stdin:
                p.stdin.close()
            p.wait(30)
    return got


def _stats(us: np.ndarray) -> dict[str, float]:
    return {"median": float(np.median(us)), "mean": float(us.mean()), "p99": float(np.percentile(us, 99))}


def tick_spans(clock: StampClock, chunk_starts: list[int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Wall and CPU µs of each tick whose start and end stamps fall in the same chunk, and which
    stamps those are (a mask over the stamps but the last)."""
    wall = np.frombuffer(clock.wall, dtype=np.int64)[: clock.i]
    cpu = np.frombuffer(clock.cpu, dtype=np.int64)[: clock.i]
    keep = np.ones(max(clock.i - 1, 0), dtype=bool)
    for s in chunk_starts:  # the span from a chunk's last stamp to the next's first
        if 0 < s <= len(keep):
            keep[s - 1] = False
    return np.diff(wall)[keep] * 1e-3, np.diff(cpu)[keep] * 1e-3, keep


def measure(rate_hz: float, models: str, n: int) -> dict:
    """{"total": {...}, "cpu": {...}, "parts": {part: {...}}, "bookkeeping": mean µs}. The timed
    run first, the whole tick second: the first run in a process is the noisier (seen: its median
    10-40 % above the second's, on either tree)."""
    from ssgmt_rt.runtime import loop as loop_module

    starts = list(range(0, n, CHUNK_TICKS))
    timers = Timers(n)
    d2, clock2 = build(rate_hz, models, n, timers)
    # index the part timers by the stamp count: each stamp starts the tick it times
    orig = clock2.sleep_until

    def sleep_until(deadline_s: float) -> None:
        orig(deadline_s)
        timers.tick = clock2.i - 1 if clock2.on else 0

    clock2.sleep_until = sleep_until
    gc.collect()
    try:
        drive(d2, clock2, n, timers)
    finally:
        loop_module.gc = gc  # build() timed the loop's collections
    wall2, _, keep = tick_spans(clock2, starts)
    own_ns = timer_cost_ns()
    spent = {p: np.array(timers.spent[p][: len(keep)], dtype=float)[keep] for p in _TIMED}
    spent["supervisor (without the controller)"] = (
        spent.pop("supervisor + controller") - spent["controller"] + own_ns
    )
    # each part less its timer's own reading (a no-op timed alone); gc only where it ran
    parts = {p: _stats(np.maximum(spent[p] - own_ns * (spent[p] > 0), 0.0) * 1e-3) for p in PARTS}
    d2.rig.close()
    del d2, clock2, timers, spent

    d, clock = build(rate_hz, models, n)
    gc.collect()
    drive(d, clock, n)
    wall, cpu, _ = tick_spans(clock, starts)
    out = {"ticks": int(len(wall)), "total": _stats(wall), "cpu": _stats(cpu), "last_tick": _tracking(d)}
    d.rig.close()
    out["parts"] = parts
    out["timed_total"] = _stats(wall2)
    out["timer_ns"] = own_ns
    out["bookkeeping"] = out["total"]["mean"] - sum(v["mean"] for v in parts.values())
    return out


def timer_cost_ns(n: int = 20_000) -> float:
    """What a part's timer adds inside its own reading: the median of a timed no-op."""
    t = Timers(n)
    fn = t.wrap("gc", lambda: None)
    t.on = True
    for k in range(n):
        t.tick = k
        fn()
    return float(np.median(t.spent["gc"]))


def _tracking(d) -> dict:
    """The controller's last figures (a check that both trees ran the same thing)."""
    c = d.sup.controller
    return {
        "last_error_um": float(getattr(c, "last_error_um", float("nan"))),
        "last_current_a": float(getattr(c, "last_current_a", float("nan"))),
        "tick": int(d.loop.tick_index),
    }


def profile_run(rate_hz: float, models: str, n: int, top: int) -> None:
    d, clock = build(rate_hz, models, n)
    prof = cProfile.Profile()
    drive(d, clock, n, profile=prof)
    s = io.StringIO()
    pstats.Stats(prof, stream=s).sort_stats("tottime").print_stats(top)
    print(
        f"bench_tick --profile: {n} ticks at {rate_hz:g} Hz, top {top} by own time "
        f"(cProfile inflates every call; the ranking matters, not the times)"
    )
    print(s.getvalue())


def print_result(label: str, r: dict, rate_hz: float) -> None:
    period_us = 1e6 / rate_hz
    print(
        f"{label}whole tick, wall        {r['total']['median']:8.1f} {r['total']['mean']:8.1f} "
        f"{r['total']['p99']:8.1f}   ({100 * r['total']['mean'] / period_us:.0f} % of the "
        f"{period_us:g} us period)"
    )
    print(
        f"{label}whole tick, thread CPU  {r['cpu']['median']:8.1f} {r['cpu']['mean']:8.1f} "
        f"{r['cpu']['p99']:8.1f}"
    )
    for p in PARTS:
        f = r["parts"][p]
        print(f"{label}  {p:36s}  {f['median']:8.1f} {f['mean']:8.1f} {f['p99']:8.1f}")
    print(f"{label}  {'loop bookkeeping (rest)':36s}  {'':8s} {r['bookkeeping']:8.1f}")


HEADER = f"{'':32s}{'median':>9s}{'mean':>9s}{'p99':>9s}  (us per tick)"


def side_by_side(args, models: str) -> int:
    here = Path(__file__).resolve()
    trees = [("this tree", here.parent.parent)] + [(str(d), Path(d).resolve()) for d in args.against]
    for label, tree in trees:
        if not (tree / "ssgmt_rt" / "service" / "daemon.py").is_file():
            print(f"bench_tick: {tree} has no ssgmt_rt/service/daemon.py", file=sys.stderr)
            return 2
    load0 = os.getloadavg()[0]
    # 1. the whole tick, interleaved chunk by chunk
    chunks = interleaved(trees, args.rate, models, args.chunks)
    # 2. the parts, a fresh process per tree and round, trees in turn
    runs = fresh_runs(
        here, ["--ticks", str(args.ticks), "--rate", str(args.rate), "--models", models], trees, args.rounds
    )
    if runs is None:
        return 1
    load1 = os.getloadavg()[0]
    print(
        f"daemon tick side by side at {args.rate:g} Hz, models {models}; load average "
        f"{load0:.1f} -> {load1:.1f} on {os.cpu_count()} cores"
    )
    print(
        f"whole tick: {args.chunks} chunks of {CHUNK_TICKS} ticks per tree, the trees' processes "
        f"taking turns chunk by chunk"
    )
    print(f"{'':32s}{'median':>9s}{'mean':>9s}{'p99':>9s}  (us per tick)")
    for label, got in chunks.items():
        for what in ("wall", "cpu"):
            f = _stats(np.concatenate([np.asarray(c[what]) for c in got]))
            print(
                f"  {label + ', ' + ('wall' if what == 'wall' else 'thread CPU'):30s}"
                f"{f['median']:9.1f}{f['mean']:9.1f}{f['p99']:9.1f}"
            )
    ours = chunks[trees[0][0]]
    for label, _ in trees[1:]:
        ratios = [float(np.median(a["wall"]) / np.median(b["wall"])) for a, b in zip(ours, chunks[label])]
        q = np.percentile(ratios, [25, 50, 75])
        print(
            f"  this tree / {label}: chunk medians' ratio, median {q[1]:.3f} (quartiles "
            f"{q[0]:.3f}-{q[2]:.3f})"
        )

    def med(rounds, *path):
        vals = []
        for r in rounds:
            v = r
            for k in path:
                v = v[k]
            vals.append(v)
        return statistics.median(vals)

    if not args.rounds:
        return 0
    print(
        f"by part: {args.ticks} ticks, {args.rounds} rounds (fresh process per tree and round, "
        f"trees in turn), median over rounds"
    )
    print(HEADER)
    for label, rounds in runs.items():
        print(f"{label}:")
        agg = {
            "total": {s: med(rounds, "total", s) for s in ("median", "mean", "p99")},
            "cpu": {s: med(rounds, "cpu", s) for s in ("median", "mean", "p99")},
            "parts": {p: {s: med(rounds, "parts", p, s) for s in ("median", "mean", "p99")} for p in PARTS},
            "bookkeeping": med(rounds, "bookkeeping"),
        }
        print_result("", agg, args.rate)
        checks = {json.dumps(r["last_tick"], sort_keys=True) for r in rounds}
        print(f"  controller at the last tick: {' / '.join(sorted(checks))}")
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rate", type=float, default=5000.0, help="loop rate (Hz)")
    ap.add_argument("--ticks", type=int, default=20_000, help="measured ticks")
    ap.add_argument(
        "--models",
        default="auto",
        help="parameter file (default: the daemon's cached calibration at this rate, made now if missing)",
    )
    ap.add_argument(
        "--against",
        action="append",
        default=[],
        metavar="DIR",
        help="another source tree to measure side by side (repeatable)",
    )
    ap.add_argument("--rounds", type=int, default=3, help="rounds of the parts with --against")
    ap.add_argument(
        "--chunks",
        type=int,
        default=20,
        help=f"chunks of {CHUNK_TICKS} ticks per tree for the interleaved whole tick with --against",
    )
    ap.add_argument("--serve", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument(
        "--profile",
        type=int,
        nargs="?",
        const=30,
        metavar="N",
        help="print the top N cProfile entries (default 30)",
    )
    ap.add_argument("--json", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.ticks < 100 or args.rounds < 0 or args.chunks < 1:
        ap.error(
            "--ticks must be >= 100, --rounds >= 0 (0: with --against, the whole tick only) and --chunks >= 1"
        )
    models = resolve_models(args.rate, args.models)
    if args.serve:
        return serve(args.rate, models)
    if args.profile is not None:
        profile_run(args.rate, models, args.ticks, args.profile)
        return 0
    if args.against:
        return side_by_side(args, models)
    r = measure(args.rate, models, args.ticks)
    if args.json:
        print(json.dumps(r))
        return 0
    print(
        f"daemon tick at {args.rate:g} Hz in simulated time: {r['ticks']} ticks tracking the 3 Hz "
        f"20 um sine (hybrid); models {models}; load average {os.getloadavg()[0]:.1f} on "
        f"{os.cpu_count()} cores"
    )
    print(HEADER)
    print_result("", r, args.rate)
    print(
        f"  (the timed run's whole tick: mean {r['timed_total']['mean']:.1f} us, the timers' "
        f"own cost included)"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
