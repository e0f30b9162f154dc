"""Telemetry fan-out and command round trips of the running daemon, in one run on this machine.

    python bench/bench_telemetry.py [--subscribers 8] [--duration 30] [--rate 1000] [--json]
                                    [--priority P] [--policy sleep|sleep_spin|spin] [--set KEY=VALUE]

What it runs: ``ssgmt run`` as a subprocess (simulated rig, composite controller with the cached
calibration) tracking the 3 Hz / 20 um sine; ``--subscribers`` subscriber *processes* that keep
up (each reads every ``state`` frame); meanwhile this process sends commands in a loop and times
each round trip (client → daemon → reply): ``ping`` (transport only) and ``mode hybrid`` (applied
by the loop at its next tick, so it includes up to one loop period of waiting).

Printed per subscriber and overall: state frames and ticks received, ticks lost (gaps in the tick
numbers) and sequence gaps (target: none), tick-to-subscriber latency = receive time − the wall
time at which the oldest tick of the frame was captured (``t_wall0``), p50/p99/max; command round
trip p50/p99/max; the daemon's deadline misses over the window and its resident memory.
This machine is shared and has 2 cores: figures are noisy.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from bench_loop import SINE, apply_override, bench_config, proc_memory_mb
from ssgmt_rt.service.client import Client
from ssgmt_rt.cli.daemon import (
    ensure_sim_calibration,
    start_daemon_process,
    stop_daemon_process,
    wait_ready,
)

ROOT = Path(__file__).resolve().parent.parent


def subscriber_main(endpoint: str, duration_s: float) -> int:
    """One subscriber process: read state frames for ``duration_s``; print a JSON summary."""
    import zmq

    from ssgmt_rt.service.client import Subscription

    ctx = zmq.Context()
    sub = Subscription(ctx, endpoint, ["state"], hwm=100_000)
    ages = []
    ticks = 0
    first = last = None
    end = time.monotonic() + duration_s
    while time.monotonic() < end:
        msg = sub.next(0.5)
        if msg is None:
            continue
        now = time.time()
        ages.append(now - msg["t_wall0"])
        ticks += msg["n"]
        first = msg["tick0"] if first is None else first
        last = msg["tick0"] + msg["n"]
    sub.close()
    ctx.term()
    a = np.array(ages) * 1e3
    print(
        json.dumps(
            {
                "frames": sub.received,
                "ticks": ticks,
                "lost_ticks": sub.lost_ticks,
                "seq_gaps": sub.gaps,
                "first_tick": first,
                "end_tick": last,
                "age_ms": {
                    "p50": float(np.percentile(a, 50)),
                    "p99": float(np.percentile(a, 99)),
                    "max": float(a.max()),
                }
                if a.size
                else None,
            }
        )
    )
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--subscribers", type=int, default=8)
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--rate", type=float, default=1000.0)
    ap.add_argument("--priority", type=int, default=0)
    ap.add_argument(
        "--policy",
        default="sleep",
        choices=("sleep", "sleep_spin", "spin"),
        help="loop.wait_policy (spin: with --priority 0 only)",
    )
    ap.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a config key for the daemon (dotted, YAML value); repeatable",
    )
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--keep", default=None)
    ap.add_argument("--models", default="auto", help="parameter file (default: the cached calibration)")
    ap.add_argument("--subscriber", default=None, help=argparse.SUPPRESS)  # internal: child mode
    args = ap.parse_args(argv)
    if not args.subscriber and args.duration <= 4.0:
        ap.error(
            f"--duration must be above 4 s (the command round trips are timed over all but its "
            f"last 3 s), got {args.duration:g}"
        )
    if args.subscriber:
        return subscriber_main(args.subscriber, args.duration)

    work = Path(args.keep or tempfile.mkdtemp(prefix="bench-telemetry-"))
    work.mkdir(parents=True, exist_ok=True)
    cfg = bench_config(args.rate, args.priority, args.policy, work / "run", False, args.models)
    cfg = ensure_sim_calibration(cfg, ROOT / "config" / "sim.yaml", "bench_telemetry")
    for item in args.set:
        apply_override(cfg, item)
    print(f"bench_telemetry: starting the daemon ({work}/daemon.log)", file=sys.stderr)
    proc, _ = start_daemon_process(cfg, work)
    tel = f"ipc://{work}/run/telemetry.sock"
    client = Client(f"ipc://{work}/run/command.sock", tel, timeout_s=10)
    result: dict = {
        "rate_hz": args.rate,
        "duration_s": args.duration,
        "subscribers": args.subscribers,
        "priority": args.priority,
        "policy": args.policy,
        "overrides": list(args.set),
    }
    children = []
    try:
        wait_ready(client, proc, timeout_s=3600)
        client.mode("hybrid")
        client.arm()
        time.sleep(0.5)
        client.track(SINE, label="bench sine 3 Hz")
        time.sleep(1.0)
        children = [
            subprocess.Popen(
                [sys.executable, __file__, "--subscriber", tel, "--duration", str(args.duration)],
                stdout=subprocess.PIPE,
                text=True,
            )
            for _ in range(args.subscribers)
        ]
        time.sleep(1.0)  # let them connect
        st0 = client.status()
        rtt = {"ping": [], "mode": []}
        end = time.monotonic() + args.duration - 3.0
        while time.monotonic() < end:
            for cmd, kw in (("ping", {}), ("mode", {"name": "hybrid"})):
                t = time.perf_counter()
                client.call(cmd, **kw)
                rtt[cmd].append(time.perf_counter() - t)
            time.sleep(0.01)
        st1 = client.status()
        mem = proc_memory_mb(proc.pid)
        subs = [json.loads(c.communicate(timeout=args.duration + 30)[0]) for c in children]
        client.stop()
        time.sleep(0.5)
    finally:
        for c in children:
            if c.poll() is None:
                c.kill()
        stop_daemon_process(proc)
        client.close()

    ages = [s["age_ms"] for s in subs if s["age_ms"]]
    result.update(
        {
            "per_subscriber": subs,
            "lost_ticks_total": sum(s["lost_ticks"] for s in subs),
            "seq_gaps_total": sum(s["seq_gaps"] for s in subs),
            "age_ms_p99_worst": max(a["p99"] for a in ages) if ages else None,
            "age_ms_max_worst": max(a["max"] for a in ages) if ages else None,
            "rtt_ms": {
                k: {
                    "n": len(v),
                    "p50": 1e3 * float(np.percentile(v, 50)),
                    "p99": 1e3 * float(np.percentile(v, 99)),
                    "max": 1e3 * float(np.max(v)),
                }
                for k, v in rtt.items()
            },
            "loop_misses": st1["loop"]["overruns"] - st0["loop"]["overruns"],
            "loop_ticks": st1["loop"]["ticks"] - st0["loop"]["ticks"],
            "daemon_dropped_ticks": st1["telemetry"]["ticks_dropped"],
            "memory": mem,
            "daemon_exit": proc.returncode,
        }
    )
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    r = result
    print(
        f"telemetry at {r['rate_hz']:g} Hz to {r['subscribers']} subscriber processes for "
        f"{r['duration_s']:g} s; loop policy {r['policy']}, priority {r['priority']}"
        + (f", {' '.join(r['overrides'])}" if r["overrides"] else "")
    )
    for i, s in enumerate(subs):
        a = s["age_ms"] or {"p50": float("nan"), "p99": float("nan"), "max": float("nan")}
        print(
            f"  sub {i}: {s['frames']} frames, {s['ticks']} ticks, lost {s['lost_ticks']} ticks, "
            f"{s['seq_gaps']} seq gaps; tick->subscriber p50 {a['p50']:.2f} ms p99 {a['p99']:.2f} ms "
            f"max {a['max']:.2f} ms"
        )
    print(
        f"  all: lost ticks {r['lost_ticks_total']}, sequence gaps {r['seq_gaps_total']}, worst p99 "
        f"{r['age_ms_p99_worst']:.2f} ms, worst max {r['age_ms_max_worst']:.2f} ms"
    )
    for k, v in r["rtt_ms"].items():
        print(
            f"  command round trip {k:5s} ({v['n']}): p50 {v['p50']:.2f} ms  p99 {v['p99']:.2f} ms  "
            f"max {v['max']:.2f} ms"
        )
    print(
        f"  loop: {r['loop_ticks']} ticks, {r['loop_misses']} deadline misses in the window; daemon "
        f"hand-off drops {r['daemon_dropped_ticks']}; VmRSS {r['memory'].get('vmrss_mb')} MB"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
