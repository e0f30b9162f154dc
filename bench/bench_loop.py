"""The daemon's loop timing, side by side with cyclictest (rt-tests), in one run on this machine.

    python bench/bench_loop.py [--rate 1000] [--duration 60] [--priority 0] [--policy sleep]
                               [--subscribers 1] [--json] [--keep DIR]

What it runs: ``ssgmt run`` as a subprocess (the product: the simulated rig of config/sim.yaml,
the composite controller with the cached calibration, the supervisor) tracking the paper's 3 Hz,
20 um sine in hybrid mode, with two telemetry subscribers: one that reads every state frame and
one that is connected and never reads (a stalled subscriber). Over the same ``--duration``
window, ``cyclictest`` runs one thread at the same interval and scheduling policy (normal
scheduling at ``--priority 0``, SCHED_FIFO one priority above the loop otherwise, so that the loop
never delays it; ``-m`` memory locking when the loop locks memory), placed as the loop is: with the
loop pinned (``loop.cpus``, config/sim.yaml) on the same CPU and without a PM QoS request of its
own (``--laptop``; the daemon holds one for that CPU), else anywhere with its default global
request of 0 µs (/dev/cpu_dma_latency), which the daemon then makes too. Needs ``cyclictest``
(``apt-get install rt-tests``); without it the loop figures are printed alone.
``--cyclictest-when before`` runs it alone, for the same duration, right before the daemon starts
(same CPU, same request, set by the bench: needs root): at 5 kHz a cyclictest on the loop's CPU
preempts the loop every 200 µs and costs it ~30 µs of compute per tick.
``--set loop.cpu_latency_us=-1 --no-cyclictest`` measures the daemon without any request.
cyclictest's missed periods are counted as the loop counts its misses: its
wake-ups an interval late or more, plus the intervals it skipped after them.

Printed: ticks and deadline misses in the window (from the daemon's own counters), wake-up
lateness p50/p99/max from the per-tick ``late_us`` telemetry column (every tick of the window)
next to cyclictest's latency p50/p99/max, compute time p50/p99, what the reading subscriber lost
(sequence and tick gaps), the ticks the daemon dropped for the stalled one (counted, not waited
for), and the daemon's resident memory (VmRSS and peak VmHWM).

At a rate other than 1 kHz the calibration is made at that period (one temperature, 22 C; minutes
the first time, cached by ``ssgmt simulate``'s cache) and the simulated lock-in's output rate is
set to the loop rate. This machine is shared and has 2 cores: figures are noisy, say so.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent

from ssgmt_rt.service.client import Client  # noqa: E402
from ssgmt_rt.cli.daemon import (  # noqa: E402
    ensure_sim_calibration,
    start_daemon_process,
    stop_daemon_process,
    wait_ready,
)
from ssgmt_rt.config import default_config_path, read_yaml  # noqa: E402
from bench_platform import parse_cyclictest, run_once  # noqa: E402  (bench/ is the script's directory)

SINE = {"kind": "sine", "amplitude_um": 20.0, "frequency_hz": 3.0, "offset_um": 40.0}


def bench_config(
    rate_hz: float, priority: int, policy: str, runtime_dir: Path, lock_memory: bool, models: str = "auto"
) -> dict:
    cfg = read_yaml(default_config_path("sim.yaml"))
    loop = dict(cfg.get("loop") or {})
    loop.update(
        {
            "rate_hz": rate_hz,
            "wait_policy": policy,
            "priority": priority,
            "lock_memory": lock_memory,
            "max_consecutive_misses": 1_000_000,
        }
    )
    cfg["loop"] = loop
    daemon = dict(cfg.get("daemon") or {})
    daemon.update({"runtime_dir": str(runtime_dir), "models": models})
    cfg["daemon"] = daemon
    if abs(rate_hz - 1000.0) > 1e-9:
        cal = dict(cfg.get("calibration") or {})
        cal.update({"period_s": 1.0 / rate_hz, "temperatures_c": [22.0]})
        cfg["calibration"] = cal
        rig = dict(cfg["rig"])
        rig["lockin"] = {**(rig.get("lockin") or {}), "rate_hz": rate_hz}
        cfg["rig"] = rig
    return cfg


def apply_override(cfg: dict, item: str) -> None:
    """``KEY=VALUE`` (dotted key, YAML value) into the config mapping."""
    import yaml

    key, sep, value = item.partition("=")
    if not sep or not key:
        raise SystemExit(f"--set needs KEY=VALUE, got {item!r}")
    *path, last = key.split(".")
    node = cfg
    for k in path:
        node = node.setdefault(k, {})
        if not isinstance(node, dict):
            raise SystemExit(f"--set {key}: {k} is not a section")
    try:
        node[last] = float(value) if any(c in value for c in ".eE") else int(value)
    except ValueError:
        node[last] = yaml.safe_load(value)  # (YAML 1.1 reads 5e-3 as a string: numbers first)


class Reader(threading.Thread):
    """A subscriber that keeps up: every state frame, its late_us/compute_us columns."""

    def __init__(self, client: Client):
        super().__init__(daemon=True)
        self.sub = client.subscribe(["state"])
        self.stop = threading.Event()
        self.window: tuple[int, int] | None = None
        self.late: list[np.ndarray] = []
        self.comp: list[np.ndarray] = []
        self.ticks: list[np.ndarray] = []
        self.age_s: list[float] = []

    def run(self) -> None:
        while not self.stop.is_set():
            msg = self.sub.next(0.2)
            if msg is None:
                continue
            now = time.time()
            if msg.get("t_wall0"):
                self.age_s.append(now - msg["t_wall0"])
            c = msg["cols"]
            self.ticks.append(c["tick"].astype(np.int64))
            self.late.append(c["late_us"].astype(float))
            self.comp.append(c["compute_us"].astype(float))

    def columns(self, t0: int, t1: int) -> dict[str, np.ndarray]:
        tick = np.concatenate(self.ticks)
        sel = (tick >= t0) & (tick < t1)
        return {
            "tick": tick[sel],
            "late_us": np.concatenate(self.late)[sel],
            "compute_us": np.concatenate(self.comp)[sel],
        }


class Counter(threading.Thread):
    """One more subscriber that keeps up: it only counts (Client.subscribe checks every frame's
    sequence number and tick range for what it lost)."""

    def __init__(self, client: Client):
        super().__init__(daemon=True)
        self.sub = client.subscribe(["state"])
        self.stop = threading.Event()

    def run(self) -> None:
        while not self.stop.is_set():
            self.sub.next(0.2)


def cyclictest_placement(loop_cfg: dict) -> tuple[list[int], bool]:
    """Where cyclictest runs beside the daemon, and whether it makes its own PM QoS request: on the
    loop's CPUs (``loop.cpus``, those this machine has) under the daemon's per-CPU request
    (``--laptop``: its global request would keep every CPU polling, which the daemon avoids), or,
    when the loop is not pinned, anywhere with its global request as the daemon makes one."""
    have = os.sched_getaffinity(0)
    cpus = sorted(c for c in (loop_cfg.get("cpus") or []) if c in have)
    pinned = bool(cpus) and len(cpus) < len(have)
    own_request = not pinned and int(loop_cfg.get("cpu_latency_us", -1)) >= 0
    return (cpus if pinned else []), own_request


def run_cyclictest(
    interval_us: int,
    duration_s: float,
    priority: int,
    lock: bool,
    out: dict,
    cpus: list[int] | None = None,
    own_request: bool = True,
) -> None:
    """cyclictest beside the loop. At SCHED_FIFO it runs one priority above the loop, so that the
    loop never delays it (on a shared CPU the loop's ~0.1 ms ticks would): its figures are the
    platform's, and the loop bears its preemptions."""
    exe = shutil.which("cyclictest")
    if exe is None:
        out["error"] = "cyclictest not found (apt-get install rt-tests)"
        return
    cmd = [exe, "-t1", f"-i{interval_us}", f"-D{int(round(duration_s))}", "-q", "-h20000"]
    cmd += [f"-p{min(priority + 1, 99)}"] if priority > 0 else ["--policy=other", "-p0"]
    if lock:
        cmd.append("-m")
    if cpus:
        cmd.append("-a" + ",".join(map(str, cpus)))
    if not own_request:
        cmd.append("--laptop")
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=duration_s + 60)
    out["cmd"] = " ".join(cmd)
    if r.returncode != 0:
        out["error"] = (r.stderr or r.stdout).strip()[-300:]
        return
    out.update(parse_cyclictest(r.stdout, duration_s, interval_us))


def proc_memory_mb(pid: int) -> dict:
    out = {}
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith(("VmRSS", "VmHWM")):
                k, v = line.split(":")
                out[k.lower() + "_mb"] = round(int(v.split()[0]) / 1024, 1)
    except OSError:
        pass
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rate", type=float, default=1000.0)
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--priority", type=int, default=0, help="SCHED_FIFO priority (0: normal)")
    ap.add_argument(
        "--policy",
        default="sleep",
        choices=("sleep", "sleep_spin", "spin"),
        help="loop.wait_policy; spin: never sleep (with --priority 0 only)",
    )
    ap.add_argument("--lock-memory", action="store_true", help="mlockall (and cyclictest -m)")
    ap.add_argument(
        "--subscribers",
        type=int,
        default=1,
        help="subscribers that keep up (the first measures; each counts what it lost)",
    )
    ap.add_argument("--no-cyclictest", action="store_true")
    ap.add_argument(
        "--cyclictest-when",
        choices=("beside", "before"),
        default="beside",
        help="beside: during the loop's window, on its CPU one priority above it (it "
        "preempts the loop every interval, which costs the loop at 5 kHz); before: "
        "alone for the same duration right before the daemon starts, on the same "
        "CPU under the same PM QoS request and scheduling policy (needs root "
        "for the request)",
    )
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--keep", default=None, help="work directory to keep (daemon.log, config)")
    ap.add_argument("--models", default="auto", help="parameter file (default: the cached calibration)")
    ap.add_argument("--dump", default=None, help="save the window's per-tick late/compute to this .npz")
    ap.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a config key for the daemon (dotted, YAML value), e.g. "
        "daemon.switch_interval_s=0.005; repeatable",
    )
    args = ap.parse_args(argv)

    work = Path(args.keep or tempfile.mkdtemp(prefix="bench-loop-"))
    work.mkdir(parents=True, exist_ok=True)
    cfg = bench_config(args.rate, args.priority, args.policy, work / "run", args.lock_memory, args.models)
    cfg = ensure_sim_calibration(cfg, default_config_path("sim.yaml"), "bench_loop")
    for item in args.set:
        apply_override(cfg, item)
    cyc: dict = {}
    if not args.no_cyclictest and args.cyclictest_when == "before":
        cyc_cpus, cyc_request = cyclictest_placement(cfg["loop"])
        print(f"bench_loop: cyclictest alone first, {args.duration:g} s", file=sys.stderr)
        cyc = run_once(
            "global" if cyc_request else ("this-cpu" if cyc_cpus else "none"),
            int(round(args.duration)),
            cyc_cpus[0] if cyc_cpus else None,
            args.priority,
            int(round(1e6 / args.rate)),
        )
        cyc["when"] = "before"
    print(
        f"bench_loop: starting the daemon at {args.rate:g} Hz ({work}/daemon.log; a first run "
        f"at a new rate calibrates first)",
        file=sys.stderr,
    )
    proc, cfg_path = start_daemon_process(cfg, work)
    client = Client(f"ipc://{work}/run/command.sock", f"ipc://{work}/run/telemetry.sock", timeout_s=10)
    result: dict = {
        "rate_hz": args.rate,
        "overrides": list(args.set),
        "duration_s": args.duration,
        "priority": args.priority,
        "policy": args.policy,
        "lock_memory": args.lock_memory,
    }
    try:
        wait_ready(client, proc, timeout_s=3600)
        reader = Reader(client)
        reader.start()
        others = [Counter(client) for _ in range(max(0, args.subscribers - 1))]
        for o in others:
            o.start()
        stalled = client.subscribe(["state", "stats", "event", "model"], hwm=1000)  # never read
        client.mode("hybrid")
        client.arm()
        time.sleep(0.5)
        client.track(SINE, label="bench sine 3 Hz")
        time.sleep(1.5)
        st0 = client.status()
        th = None
        if not args.no_cyclictest and args.cyclictest_when == "beside":
            cyc_cpus, cyc_request = cyclictest_placement(cfg["loop"])
            th = threading.Thread(
                target=run_cyclictest,
                args=(
                    int(round(1e6 / args.rate)),
                    args.duration,
                    args.priority,
                    args.lock_memory,
                    cyc,
                    cyc_cpus,
                    cyc_request,
                ),
            )
            th.start()
        time.sleep(args.duration)
        st1 = client.status()
        mem = proc_memory_mb(proc.pid)
        if th is not None:
            th.join(args.duration + 60)
        time.sleep(0.3)
        reader.stop.set()
        reader.join(2)
        for o in others:
            o.stop.set()
            o.join(2)
        t0, t1 = st0["loop"]["ticks"], st1["loop"]["ticks"]
        cols = reader.columns(t0, t1)
        late, comp = cols["late_us"], cols["compute_us"]
        if args.dump:
            np.savez(args.dump, **cols)
        ticks = t1 - t0
        misses = st1["loop"]["overruns"] - st0["loop"]["overruns"]
        # While catching up after a stall the loop runs overdue ticks back to back: each one takes
        # the period minus the lateness it recovers. The smaller that cost, the fewer ticks a stall
        # makes late (about stall / (period - cost)).
        period_us = 1e6 / args.rate
        tk = cols["tick"]
        over = (late[:-1] > 3 * period_us) & (late[1:] > 2 * period_us) & (np.diff(tk) == 1)
        catch_up = period_us + late[1:][over] - late[:-1][over]
        result.update(
            {
                "ticks": ticks,
                "misses": misses,
                "miss_pct": 100.0 * misses / max(ticks, 1),
                "late_us": {
                    "p50": float(np.percentile(late, 50)),
                    "p99": float(np.percentile(late, 99)),
                    "max": float(late.max()),
                },
                "compute_us": {
                    "p50": float(np.percentile(comp, 50)),
                    "p99": float(np.percentile(comp, 99)),
                    "max": float(comp.max()),
                },
                "catch_up": {
                    "overdue_ticks": int(over.sum()),
                    "tick_cost_p50_us": float(np.median(catch_up)) if over.any() else None,
                    "compute_p50_us": (float(np.median(comp[:-1][over])) if over.any() else None),
                },
                "reader": {
                    "ticks_seen": int(len(cols["tick"])),
                    "seq_gaps": reader.sub.gaps,
                    "lost_ticks": reader.sub.lost_ticks,
                },
                "subscribers": 1 + len(others),
                "others_lost_ticks": [o.sub.lost_ticks for o in others],
                "others_seq_gaps": [o.sub.gaps for o in others],
                "daemon_dropped_ticks": st1["telemetry"]["ticks_dropped"],
                "state_at_end": st1["state"],
                "fault": st1["fault"],
                "memory": mem,
                "warnings": st1["loop"]["warnings"],
                "cyclictest": cyc,
            }
        )
        stalled.close()
        client.stop()
        time.sleep(0.5)
    finally:
        stop_daemon_process(proc)
        client.close()
    result["daemon_exit"] = proc.returncode
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    r = result
    print(
        f"loop {r['rate_hz']:g} Hz, {r['duration_s']:g} s, policy {r['policy']}, "
        f"priority {r['priority']} ({'SCHED_FIFO' if r['priority'] else 'SCHED_OTHER'}), "
        f"memory lock {'on' if r['lock_memory'] else 'off'}"
    )
    print(
        f"  ticks {r['ticks']}, deadline misses {r['misses']} ({r['miss_pct']:.3f} %), "
        f"state {r['state_at_end']}" + (f", fault {r['fault']}" if r["fault"] else "")
    )
    lu, cu = r["late_us"], r["compute_us"]
    print(f"  wake-up lateness  p50 {lu['p50']:7.1f} us  p99 {lu['p99']:7.1f} us  max {lu['max']:8.1f} us")
    c = r["cyclictest"]
    if "p99_us" in c:
        print(
            f"  cyclictest        p50 {c['p50_us']:7.1f} us  p99 {c['p99_us']:7.1f} us  "
            f"max {c['max_us']:8.1f} us   ({c['cmd']}"
            + (", alone before the daemon" if c.get("when") == "before" else ", beside it")
            + ")"
        )
        print(
            f"  cyclictest missed periods {c['missed_periods']} of {c['expected_samples']} "
            f"({c['missed_pct']:.3f} %): {c['late_ge_interval']} wake-ups an interval late or more, "
            f"{c['skipped']} intervals skipped after them"
        )
    elif c:
        print(f"  cyclictest: {c.get('error')}")
    print(f"  compute           p50 {cu['p50']:7.1f} us  p99 {cu['p99']:7.1f} us  max {cu['max']:8.1f} us")
    cu = r["catch_up"]
    if cu["overdue_ticks"]:
        print(
            f"  catching up: {cu['overdue_ticks']} overdue ticks run back to back, each taking "
            f"p50 {cu['tick_cost_p50_us']:.1f} us (compute {cu['compute_p50_us']:.1f} us of it)"
        )
    rd = r["reader"]
    print(
        f"  subscriber that reads: {rd['ticks_seen']} ticks, {rd['seq_gaps']} sequence gaps, "
        f"{rd['lost_ticks']} ticks lost; stalled subscriber: daemon dropped "
        f"{r['daemon_dropped_ticks']} ticks (never waited)"
    )
    if r["others_lost_ticks"]:
        print(
            f"  {len(r['others_lost_ticks'])} more subscribers that read: ticks lost "
            f"{r['others_lost_ticks']}, sequence gaps {r['others_seq_gaps']}"
        )
    m = r["memory"]
    print(
        f"  daemon memory: VmRSS {m.get('vmrss_mb')} MB, peak VmHWM {m.get('vmhwm_mb')} MB; "
        f"exit status {r['daemon_exit']}"
    )
    for w in r["warnings"]:
        print(f"  warning: {w}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
