"""Where a late wake-up's time goes: the timer interrupt, or the scheduler after it.

Runs ``cyclictest`` (rt-tests) under the kernel's trace events (tracefs: ``timer:hrtimer_start``,
``timer:hrtimer_expire_entry``, ``sched:sched_switch``; needs root) and splits every wake-up of
its thread in two:

- *interrupt delay*: from the timer's expiry time to the moment its interrupt handler ran
  (``hrtimer_expire_entry``'s ``now`` minus the ``softexpires`` the sleep armed). On a VM this is
  the host delivering the timer interrupt;
- *scheduling delay*: from that handler to the switch into the woken thread (the guest kernel: what
  ran on that CPU, a non-preemptible section, another thread of higher priority).

It prints the wake-ups later than ``--threshold-us`` with both parts and what was running when the
interrupt came, then the counts. A machine where the long ones are interrupt delays cannot be
helped by priorities or CPU isolation in the guest; only a wait that needs no timer avoids them
(``loop.wait_policy: spin``, docs/BENCHMARKS.md).

    python bench/timer_trace.py [--duration 20] [--interval-us 1000] [--priority 40] [--cpu 1]
                                [--keep-trace FILE]
"""

from __future__ import annotations

import argparse
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np

TRACEFS = Path("/sys/kernel/tracing")
EVENTS = ("timer/hrtimer_start", "timer/hrtimer_expire_entry", "sched/sched_switch")
LINE = re.compile(r"^\s*(.+?)-(\d+)\s+\[(\d+)\]\s+\S+\s+([\d.]+): (\w+): (.*)$")


def analyse(lines, comm: str = "cyclictest") -> list[dict]:
    """Wake-ups of the ``comm`` thread at a real-time or normal priority from a tracefs text trace:
    one dict per wake-up with ``t_s`` (trace clock), ``cpu``, ``irq_delay_us``, ``sched_delay_us``,
    ``interrupted`` (the task the interrupt came in) and ``prev`` (the task switched out)."""
    armed: dict[str, tuple[int, int]] = {}  # hrtimer -> (softexpires ns, the arming thread)
    fired: dict[int, tuple[float, float, str]] = {}  # thread -> (trace time, irq delay ns, task)
    out = []
    for ln in lines:
        m = LINE.match(ln)
        if not m:
            continue
        task, pid_s, cpu_s, ts_s, event, rest = m.groups()
        cpu, ts = int(cpu_s), float(ts_s)
        if event == "hrtimer_start" and task == comm and "function=hrtimer_wakeup" in rest:
            # armed by the sleeping thread itself; paired with that thread's next switch-in,
            # on whichever CPU (unpinned, the timer may fire on one and the thread run on another)
            h = re.search(r"hrtimer=(\S+)", rest)
            se = re.search(r"softexpires=(\d+)", rest)
            if h and se:
                armed[h.group(1)] = (int(se.group(1)), int(pid_s))
        elif event == "hrtimer_expire_entry" and "function=hrtimer_wakeup" in rest:
            h = re.search(r"hrtimer=(\S+)", rest)
            now = re.search(r"now=(\d+)", rest)
            if h and now and h.group(1) in armed:
                soft, pid = armed.pop(h.group(1))
                fired[pid] = (ts, int(now.group(1)) - soft, task)
        elif event == "sched_switch":
            nxt = re.search(r"prev_comm=(\S+) .*next_comm=(\S+) next_pid=(\d+)", rest)
            if nxt and int(nxt.group(3)) in fired:
                t_irq, irq_ns, interrupted = fired.pop(int(nxt.group(3)))
                out.append(
                    {
                        "t_s": ts,
                        "cpu": cpu,
                        "pid": int(nxt.group(3)),
                        "irq_delay_us": irq_ns / 1e3,
                        "sched_delay_us": (ts - t_irq) * 1e6,
                        "interrupted": interrupted,
                        "prev": nxt.group(1),
                    }
                )
    if out:  # the measuring thread: the one woken most often
        pids, counts = np.unique([x["pid"] for x in out], return_counts=True)
        main_pid = int(pids[np.argmax(counts)])
        out = [x for x in out if x["pid"] == main_pid]
    return out


def _write(path: Path, value: str) -> None:
    path.write_text(value)


def trace_cyclictest(duration_s: int, interval_us: int, priority: int, cpu: int | None) -> list[str]:
    exe = shutil.which("cyclictest")
    if exe is None:
        raise SystemExit("timer_trace: cyclictest not found (apt-get install rt-tests)")
    if not (TRACEFS / "trace").exists():
        raise SystemExit(f"timer_trace: no tracefs at {TRACEFS} (mount -t tracefs none {TRACEFS})")
    cmd = [exe, "-t1", f"-i{interval_us}", f"-D{duration_s}", "-q"]
    cmd += [f"-p{priority}"] if priority > 0 else ["--policy=other", "-p0"]
    if cpu is not None:
        cmd.append(f"-a{cpu}")
    try:
        try:
            _write(TRACEFS / "tracing_on", "0")
            _write(TRACEFS / "trace", "")
            _write(TRACEFS / "buffer_size_kb", "20000")
            for ev in EVENTS:
                _write(TRACEFS / "events" / ev / "enable", "1")
        except OSError as exc:
            raise SystemExit(f"timer_trace: cannot set up tracing ({exc}); needs root") from exc
        _write(TRACEFS / "tracing_on", "1")
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=duration_s + 60)
        _write(TRACEFS / "tracing_on", "0")
        if r.returncode != 0:
            raise SystemExit(f"timer_trace: {' '.join(cmd)} failed: {(r.stderr or r.stdout)[-300:]}")
        return (TRACEFS / "trace").read_text().splitlines()
    finally:  # whatever was enabled, even by a set-up that failed
        for path in [TRACEFS / "tracing_on"] + [TRACEFS / "events" / ev / "enable" for ev in EVENTS]:
            try:
                _write(path, "0")
            except OSError:
                pass
        try:
            _write(TRACEFS / "trace", "")
        except OSError:
            pass


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--duration", type=int, default=20)
    ap.add_argument("--interval-us", type=int, default=1000)
    ap.add_argument("--priority", type=int, default=40, help="SCHED_FIFO priority (0: normal)")
    ap.add_argument("--cpu", type=int, default=1, help="pin cyclictest here (-1: not pinned)")
    ap.add_argument("--threshold-us", type=float, default=300.0)
    ap.add_argument("--keep-trace", default=None, help="also write the raw trace here")
    ap.add_argument("--from-trace", default=None, help="analyse this saved trace instead of running")
    args = ap.parse_args(argv)
    if args.from_trace:
        lines = Path(args.from_trace).read_text().splitlines()
    else:
        lines = trace_cyclictest(
            args.duration, args.interval_us, args.priority, None if args.cpu < 0 else args.cpu
        )
        if args.keep_trace:
            Path(args.keep_trace).write_text("\n".join(lines) + "\n")
    w = analyse(lines)
    if not w:
        print("timer_trace: no wake-ups of cyclictest in the trace", file=sys.stderr)
        return 1
    irq = np.array([x["irq_delay_us"] for x in w])
    sch = np.array([x["sched_delay_us"] for x in w])
    tot = irq + sch
    late = [x for x, t in zip(w, tot) if t > args.threshold_us]
    print(
        f"{len(w)} wake-ups traced; interrupt delay p50 {np.median(irq):.1f} us p99 "
        f"{np.percentile(irq, 99):.1f} us max {irq.max():.1f} us; scheduling delay p50 "
        f"{np.median(sch):.1f} us p99 {np.percentile(sch, 99):.1f} us max {sch.max():.1f} us"
    )
    print(f"{len(late)} wake-ups later than {args.threshold_us:g} us:")
    print("  t (s, trace clock)  cpu  interrupt delay (us)  scheduling delay (us)  interrupt came in")
    for x in late:
        print(
            f"  {x['t_s']:18.4f}  {x['cpu']:3d}  {x['irq_delay_us']:20.1f}  "
            f"{x['sched_delay_us']:21.1f}  {x['interrupted']}"
        )
    n_irq = sum(1 for x in late if x["irq_delay_us"] > x["sched_delay_us"])
    print(
        f"mostly the interrupt's delay: {n_irq} of {len(late)}; mostly the scheduler's: "
        f"{len(late) - n_irq} of {len(late)}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
