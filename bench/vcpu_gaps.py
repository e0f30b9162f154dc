"""How often the machine takes a busy CPU away: gaps in a clock-polling loop, one process per CPU.

Each process is pinned to one CPU and reads CLOCK_MONOTONIC in a tight loop for ``--duration``
seconds; any two consecutive readings further apart than ``--gap-us`` are a gap (the thread did not
run: on a VM, mostly the host running something else on that vCPU). Printed per CPU: the number of
gaps, the time they took (and its share of the run), the longest, and the gaps per 5 s so that a
cluster shows. Run it with one CPU busy and with both, one after the other, to see what keeping
the other vCPUs busy costs on this machine (the loop's ``wait_policy: spin`` keeps one busy):

    python bench/vcpu_gaps.py --cpus 1 --duration 60
    python bench/vcpu_gaps.py --cpus 0,1 --duration 60
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import sys
import time


def poll(cpu: int, duration_s: float, gap_s: float, queue) -> None:
    os.sched_setaffinity(0, {cpu})
    now = time.monotonic
    t0 = prev = now()
    end = t0 + duration_s
    gaps: list[tuple[float, float]] = []
    while True:
        t = now()
        if t - prev > gap_s:
            gaps.append((prev - t0, t - prev))
        prev = t
        if t >= end:
            break
    queue.put((cpu, gaps))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cpus", default="1", help="comma-separated CPUs to keep busy (default 1)")
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--gap-us", type=float, default=200.0)
    args = ap.parse_args(argv)
    try:
        cpus = [int(c) for c in args.cpus.split(",") if c.strip()]
    except ValueError:
        ap.error(f"--cpus must be comma-separated CPU numbers, got {args.cpus!r}")
    have = os.sched_getaffinity(0)
    missing = [c for c in cpus if c not in have]
    if not cpus or missing:
        ap.error(f"--cpus: this process may run on CPUs {sorted(have)}, got {args.cpus!r}")
    if args.duration <= 0:
        ap.error("--duration must be positive")
    q = mp.Queue()
    procs = [mp.Process(target=poll, args=(c, args.duration, args.gap_us * 1e-6, q)) for c in cpus]
    for p in procs:
        p.start()
    try:
        results = dict(q.get(timeout=args.duration + 30) for _ in procs)
    except Exception:  # queue.Empty: a poller died
        for p in procs:
            p.kill()
        print(
            f"vcpu_gaps: a polling process did not report (exit codes {[p.exitcode for p in procs]})",
            file=sys.stderr,
        )
        return 1
    for p in procs:
        p.join()
    print(
        f"{len(cpus)} CPU(s) busy ({args.cpus}) for {args.duration:g} s; gaps longer than {args.gap_us:g} us:"
    )
    nbins = int(args.duration // 5) + 1
    for cpu in cpus:
        gaps = results[cpu]
        lost = sum(g for _, g in gaps)
        longest = max((g for _, g in gaps), default=0.0)
        per_bin = [0] * nbins
        for t, _ in gaps:
            per_bin[min(int(t // 5), nbins - 1)] += 1
        print(
            f"  cpu {cpu}: {len(gaps)} gaps, {lost * 1e3:.1f} ms in all "
            f"({100 * lost / args.duration:.3f} % of the run), longest {longest * 1e3:.2f} ms; "
            f"per 5 s: {' '.join(map(str, per_bin))}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
