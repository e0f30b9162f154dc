"""The platform's own timing floor under the three PM QoS arrangements the loop can make.

    python bench/bench_platform.py [--duration 30] [--rounds 2] [--cpu 1] [--priority 50]
                                   [--interval-us 1000] [--json]

cyclictest (rt-tests) alone, one SCHED_FIFO thread pinned to ``--cpu``, taking turns round by round:

- ``global``: its default request of 0 µs on /dev/cpu_dma_latency — every CPU polls when idle
  (what the daemon does with ``loop.cpu_latency_us: 0`` and no ``loop.cpus``);
- ``this-cpu``: no request of its own (``--laptop``); ``--cpu``'s
  ``/sys/devices/system/cpu/cpuN/power/pm_qos_resume_latency_us`` set to ``n/a`` (that CPU polls,
  the others halt) for the run and restored after it (what the daemon does when pinned);
- ``none``: no request anywhere (idle CPUs halt; ``loop.cpu_latency_us: -1``).

Printed per run: latency p50/p90/p99/max, wake-ups ≥ 1 ms and ≥ 5 ms late, missed periods (wake-ups
an interval late or more plus intervals skipped after them, as bench_loop counts them), and the
machine's steal time over the run (/proc/stat: time the hypervisor ran something else while a vCPU
wanted to run). Needs root (SCHED_FIFO, the sysfs file) and cyclictest (``apt-get install rt-tests``).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys

import numpy as np

from ssgmt_rt.runtime.realtime import hold_cpu_resume_latency, release_cpu_resume_latency  # noqa: E402

ARRANGEMENTS = ("global", "this-cpu", "none")


def steal_ms() -> float:
    with open("/proc/stat") as f:
        fields = f.readline().split()
    return int(fields[8]) * 1000.0 / os.sysconf("SC_CLK_TCK")


def run_once(arrangement: str, duration_s: int, cpu: int | None, priority: int, interval_us: int) -> dict:
    """One cyclictest run under ``arrangement`` (pinned to ``cpu``; None: not pinned, only with
    ``global`` or ``none``)."""
    exe = shutil.which("cyclictest")
    if exe is None:
        raise SystemExit("bench_platform: cyclictest not found (apt-get install rt-tests)")
    if cpu is None and arrangement == "this-cpu":
        raise ValueError("the this-cpu arrangement needs a CPU")
    cmd = [exe, "-t1", f"-p{priority}", f"-i{interval_us}", f"-D{duration_s}", "-q", "-h20000"]
    if priority <= 0:
        cmd.insert(2, "--policy=other")
    if cpu is not None:
        cmd.append(f"-a{cpu}")
    if arrangement != "global":
        cmd.append("--laptop")
    restore: list[tuple[str, str]] = []
    if arrangement == "this-cpu":  # what the daemon does for a pinned loop
        restore, warnings = hold_cpu_resume_latency([cpu], 0)
        if not restore:
            raise SystemExit(f"bench_platform: {'; '.join(warnings)}")
    s0 = steal_ms()
    try:
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=duration_s + 60)
    finally:
        s1 = steal_ms()
        release_cpu_resume_latency(restore)
    if r.returncode != 0:
        raise SystemExit(f"bench_platform: {' '.join(cmd)} failed: {(r.stderr or r.stdout)[-300:]}")
    return {
        "arrangement": arrangement,
        "cmd": " ".join(cmd),
        **parse_cyclictest(r.stdout, duration_s, interval_us),
        "steal_ms": round(s1 - s0, 1),
    }


def parse_cyclictest(stdout: str, duration_s: float, interval_us: int) -> dict:
    """Figures from ``cyclictest -q -h N`` output: latency percentiles (µs), wake-ups ≥ 1 / 5 ms
    late, and the periods it missed, counted as the loop counts its misses: wake-ups an interval
    late or more, plus the intervals it skipped after them (it waits for the next deadline still
    ahead: those samples are never taken; the expected count is duration / interval)."""
    hist = {int(a): int(b) for a, b in re.findall(r"^(\d+)\s+(\d+)\s*$", stdout, re.M)}
    ov = re.search(r"# Histogram Overflows:\s+(\d+)", stdout)
    mx = re.search(r"# Max Latencies:\s+(\d+)", stdout)
    us = np.array(sorted(hist))
    n = np.array([hist[k] for k in us])
    overflow = int(ov.group(1)) if ov else 0
    total = int(n.sum()) + overflow
    cum = np.cumsum(n)

    def pct(q: float) -> float:
        return float(us[min(int(np.searchsorted(cum, q * total)), len(us) - 1)])

    expected = int(round(duration_s * 1e6 / interval_us))
    late_ge = int(n[us >= interval_us].sum()) + overflow
    skipped = max(0, expected - total)
    missed = late_ge + skipped
    return {
        "samples": total,
        "p50_us": pct(0.5),
        "p90_us": pct(0.9),
        "p99_us": pct(0.99),
        "max_us": float(mx.group(1)) if mx else float(us[n > 0].max()),
        "ge_1ms": int(n[us >= 1000].sum()) + overflow,
        "ge_5ms": int(n[us >= 5000].sum()) + overflow,
        "expected_samples": expected,
        "late_ge_interval": late_ge,
        "skipped": skipped,
        "missed_periods": missed,
        "missed_pct": 100.0 * missed / max(expected, 1),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--duration", type=int, default=30, help="seconds per run")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--cpu", type=int, default=1, help="the CPU cyclictest is pinned to")
    ap.add_argument("--priority", type=int, default=50)
    ap.add_argument("--interval-us", type=int, default=1000)
    ap.add_argument("--only", choices=ARRANGEMENTS, action="append", help="run only these (repeatable)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    if args.cpu not in os.sched_getaffinity(0):
        raise SystemExit(
            f"bench_platform: --cpu {args.cpu}: this machine has CPUs {sorted(os.sched_getaffinity(0))}"
        )
    order = args.only or list(ARRANGEMENTS)
    runs = []
    for k in range(args.rounds):
        for a in order:
            print(
                f"bench_platform: round {k + 1}/{args.rounds}, {a}, {args.duration} s",
                file=sys.stderr,
                flush=True,
            )
            r = run_once(a, args.duration, args.cpu, args.priority, args.interval_us)
            r["round"] = k + 1
            runs.append(r)
    if args.json:
        print(json.dumps(runs, indent=2))
        return 0
    print(
        f"cyclictest alone, SCHED_FIFO {args.priority}, cpu {args.cpu}, {args.interval_us} us, "
        f"{args.duration} s per run, {args.rounds} rounds taking turns"
    )
    print(
        f"{'round':>5} {'PM QoS':9} {'p50':>5} {'p90':>5} {'p99':>6} {'max':>7} {'>=1ms':>6} "
        f"{'>=5ms':>6} {'missed %':>9} {'steal ms':>9}"
    )
    for r in runs:
        print(
            f"{r['round']:5d} {r['arrangement']:9} {r['p50_us']:5.0f} {r['p90_us']:5.0f} "
            f"{r['p99_us']:6.0f} {r['max_us']:7.0f} {r['ge_1ms']:6d} {r['ge_5ms']:6d} "
            f"{r['missed_pct']:9.3f} {r['steal_ms']:9.0f}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
