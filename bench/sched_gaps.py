"""Where a stall came from: the longest stretches in a scheduler trace, per CPU and per thread.

    perf record -e sched:sched_switch -a -o perf.data -- sleep 140 &   # while bench_loop runs
    python bench/bench_loop.py --duration 130 --priority 40 --dump loop.npz
    perf script -i perf.data -F tid,cpu,time,event,trace > sched.txt
    python bench/sched_gaps.py sched.txt [--top 8] [--comm cyclictest --comm python]

Printed: per CPU, the longest intervals in which that CPU recorded no context switch at all; per
thread (by command name, at a real-time priority), the longest intervals it stayed *on* a CPU and the
longest it was off it, with the state it left in (``S`` asleep, e.g. its timer or the GIL; ``R``
preempted). A thread that normally runs for ~0.1 ms per wake-up and is seen "on CPU" for 10 ms while
the other CPU records nothing either was not running: the hypervisor had descheduled the virtual
machine (the guest kernel cannot see that, only the time it lost).
"""

from __future__ import annotations

import argparse
import re
import sys
from collections import defaultdict

SWITCH = re.compile(
    r"^\s*(\d+)\s+\[(\d+)\]\s+([\d.]+):\s+sched:sched_switch:\s+prev_comm=(.*?) "
    r"prev_pid=(\d+) prev_prio=(\d+) prev_state=(\S+) ==> next_comm=(.*?) "
    r"next_pid=(\d+) next_prio=(\d+)"
)


def parse(path: str) -> list[tuple]:
    events = []
    with open(path) as f:
        for line in f:
            m = SWITCH.match(line)
            if m:
                events.append(
                    (float(m[3]), int(m[2]), m[4], int(m[5]), int(m[6]), m[7], m[8], int(m[9]), int(m[10]))
                )
    if not events:
        raise SystemExit(
            f"sched_gaps: no sched:sched_switch lines in {path} (perf script -F tid,cpu,time,event,trace)"
        )
    events.sort()
    return events


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("trace", help="perf script output with sched:sched_switch events")
    ap.add_argument("--top", type=int, default=6)
    ap.add_argument(
        "--comm",
        action="append",
        default=None,
        help="threads to report by command name (default: every real-time thread)",
    )
    args = ap.parse_args(argv)
    ev = parse(args.trace)
    t0 = ev[0][0]
    print(f"{len(ev)} context switches over {ev[-1][0] - t0:.1f} s (times below from the trace's start)")

    by_cpu: dict[int, list[float]] = defaultdict(list)
    for e in ev:
        by_cpu[e[1]].append(e[0])
    for cpu in sorted(by_cpu):
        t = by_cpu[cpu]
        gaps = sorted(((t[i + 1] - t[i], t[i]) for i in range(len(t) - 1)), reverse=True)[: args.top]
        print(
            f"cpu {cpu}: longest without a switch: "
            + ", ".join(f"{g * 1e3:.1f} ms at {s - t0:.3f} s" for g, s in gaps)
        )

    on_since: dict[int, float] = {}
    off_since: dict[int, tuple[float, str]] = {}
    on_spans: dict[int, list] = defaultdict(list)
    off_spans: dict[int, list] = defaultdict(list)
    names: dict[int, str] = {}
    best: dict[int, int] = {}  # the highest priority a thread was seen at (kernel prio, lower)

    def name(pid: int, comm: str, prio: int) -> str:
        best[pid] = min(prio, best.get(pid, prio))
        p = best[pid]
        return f"{comm}[{pid}] " + (f"SCHED_FIFO {99 - p}" if p < 100 else "normal")

    for t, cpu, pcomm, ppid, pprio, pstate, ncomm, npid, nprio in ev:
        rt_prev, rt_next = pprio < 100, nprio < 100  # kernel prio < 100: SCHED_FIFO/RR
        if ppid and (args.comm is None and rt_prev or args.comm and pcomm in args.comm):
            names[ppid] = name(ppid, pcomm, pprio)
            if ppid in on_since:
                on_spans[ppid].append((t - on_since.pop(ppid), on_since.get(ppid, t), cpu))
            off_since[ppid] = (t, pstate)
        if npid and (args.comm is None and rt_next or args.comm and ncomm in args.comm):
            names[npid] = name(npid, ncomm, nprio)
            on_since[npid] = t
            if npid in off_since:
                ts, st = off_since.pop(npid)
                off_spans[npid].append((t - ts, ts, st))
    for pid in sorted(names, key=lambda p: names[p]):
        on = sorted(on_spans[pid], reverse=True)[: args.top]
        off = sorted(off_spans[pid], reverse=True)[: args.top]
        if not on and not off:
            continue
        print(f"{names[pid]}:")
        print("  longest on a CPU:  " + ", ".join(f"{d * 1e3:.2f} ms (cpu {c})" for d, _, c in on))
        print(
            "  longest off a CPU: "
            + ", ".join(f"{d * 1e3:.2f} ms at {s - t0:.3f} s ({st})" for d, s, st in off)
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
