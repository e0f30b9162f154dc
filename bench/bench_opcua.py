"""``ssgmt opcua`` at 1 kHz: the daemon's loop timing side by side without and with the OPC UA
bridge attached, in one run, in alternating windows, and what the bridge costs itself.

    python bench/bench_opcua.py [--windows 6] [--window 10] [--rate 1000] [--opcua-rate 10]
                                [--client] [--json]

What it runs: ``ssgmt run`` (simulated rig, composite controller, cached calibration) tracking the
3 Hz / 20 um sine, and a fleet file naming it as axis ``x``. Then ``--windows`` pairs of windows of
``--window`` seconds each, alternating: *without* (no bridge process) and *with* (``ssgmt opcua``
at nice 5 over that fleet file, polling the daemon's status ``--opcua-rate`` times a second and
holding a telemetry subscription; ``--client``: also an asyncua client in a process of its own, at
nice 19, subscribed to the axis's variables, as a historian elsewhere would be). The bridge is
started before each *with* window and stopped after it; its start-up is outside the windows.
Alternating windows share the machine's load drift: a real cost of the bridge shows in every
pair, the machine's noise does not.

Printed per window and per condition (median over the windows, and the sums): the daemon's
deadline misses, ticks it dropped, ticks lost to this script's subscriber, per-tick lateness
p50/p99/max; and the bridge's CPU (% of one core over its windows). This machine is shared and has
2 cores: figures are noisy.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml

from bench_dashboard import cpu_s, phase
from bench_loop import SINE, bench_config
from ssgmt_rt.cli.daemon import (
    ensure_sim_calibration,
    start_daemon_process,
    stop_daemon_process,
    wait_ready,
)
from ssgmt_rt.service.client import Client

ROOT = Path(__file__).resolve().parent.parent

KEYS = ("misses", "daemon_dropped_ticks", "lost_ticks", "late_us_p50", "late_us_p99", "late_us_max")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def off_the_loop(cpus: set[int], nice: int):
    """A child's set-up: niced and, as the systemd units place it, on CPUs the loop thread leaves."""

    def setup() -> None:
        os.nice(nice)
        if cpus:
            os.sched_setaffinity(0, cpus)

    return setup


def start_bridge(fleet: Path, env: dict, log: Path, cpus: set[int]) -> subprocess.Popen:
    proc = subprocess.Popen(
        [sys.executable, "-m", "ssgmt_rt", "opcua", "--fleet", str(fleet)],
        stdout=subprocess.PIPE,
        stderr=open(log, "a"),
        text=True,
        env=env,
        preexec_fn=off_the_loop(cpus, 5),
    )
    line = proc.stdout.readline()
    if "serving" not in line:
        proc.kill()
        raise SystemExit(f"bench_opcua: the bridge did not start: {line!r}\n{log.read_text()[-2000:]}")
    return proc


def stop(proc: subprocess.Popen | None) -> None:
    if proc is not None and proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)


def client_main(url: str) -> int:
    """Child mode: an asyncua client subscribed to axis x's variables until killed."""
    import asyncio

    from asyncua import Client as UaClient

    class Handler:
        n = 0

        def datachange_notification(self, node, val, data):
            Handler.n += 1

    async def run() -> None:
        async with UaClient(url, timeout=10) as c:
            ns = await c.get_namespace_index("urn:ssgmt-rt")
            ax = await c.nodes.objects.get_child([f"{ns}:Machines", f"{ns}:SSGMT", f"{ns}:Axes", f"{ns}:x"])
            names = ("SensedDisplacement", "DesiredDisplacement", "Temperature", "Overruns", "State")
            nodes = [await ax.get_child(f"{ns}:{n}") for n in names]
            sub = await c.create_subscription(100, Handler())
            await sub.subscribe_data_change(nodes)
            while True:
                await asyncio.sleep(1.0)

    asyncio.run(run())
    return 0


def summary(windows: list[dict]) -> dict:
    out = {}
    for k in KEYS:
        v = [w[k] for w in windows]
        out[k] = (
            int(sum(v))
            if k in ("misses", "daemon_dropped_ticks", "lost_ticks")
            else round(float(np.median(v)), 1)
        )
    out["faults"] = [w["fault"] for w in windows if w["fault"]]
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--windows", type=int, default=6, help="pairs of windows (without, with)")
    ap.add_argument("--window", type=float, default=10.0, help="seconds per window")
    ap.add_argument("--rate", type=float, default=1000.0)
    ap.add_argument("--opcua-rate", type=float, default=10.0, help="the bridge's updates per second")
    ap.add_argument("--client", action="store_true", help="also an OPC UA client subscribed (nice 19)")
    ap.add_argument("--priority", type=int, default=0, help="the loop's SCHED_FIFO priority (0: normal)")
    ap.add_argument(
        "--anywhere", action="store_true", help="leave the bridge and client free to run on the loop's CPU"
    )
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--ua-client", default=None, help=argparse.SUPPRESS)  # internal: child mode
    args = ap.parse_args(argv)
    if args.ua_client:
        return client_main(args.ua_client)
    try:
        import asyncua  # noqa: F401
    except ImportError:
        print("bench_opcua: needs asyncua: pip install 'ssgmt-rt[opcua]'", file=sys.stderr)
        return 2
    work = Path(tempfile.mkdtemp(prefix="bench-opcua-"))
    cfg = bench_config(args.rate, args.priority, "sleep", work / "run", False)
    loop_cpus = set(cfg["loop"].get("cpus") or [])
    off = set() if args.anywhere or not loop_cpus else set(os.sched_getaffinity(0)) - loop_cpus
    cfg = ensure_sim_calibration(cfg, ROOT / "config" / "sim.yaml", "bench_opcua")
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    proc, cfg_path = start_daemon_process(cfg, work, env=env)
    url = f"opc.tcp://127.0.0.1:{free_port()}/ssgmt/"
    fleet = work / "fleet.yaml"
    fleet.write_text(
        yaml.safe_dump(
            {
                "axes": {"x": {"config": str(cfg_path)}},
                "opcua": {
                    "endpoint": url,
                    "rate_hz": args.opcua_rate,
                    "state_dir": str(work / "opcua"),
                    "insecure": True,  # the bench's client connects without a certificate
                    "allow_anonymous": True,
                },
            }
        )
    )
    client = Client(f"ipc://{work}/run/command.sock", f"ipc://{work}/run/telemetry.sock", timeout_s=10)
    result: dict = {
        "rate_hz": args.rate,
        "window_s": args.window,
        "opcua_rate_hz": args.opcua_rate,
        "priority": args.priority,
        "bridge_cpus": sorted(off) or "any",
    }
    without, with_, bridge_cpu, bridge_s = [], [], 0.0, 0.0
    bridge = ua_client = None
    try:
        wait_ready(client, proc, timeout_s=3600)
        client.arm()
        time.sleep(0.5)
        client.track(SINE, label="bench sine 3 Hz")
        time.sleep(1.0)
        for i in range(args.windows):
            w = phase(client, args.window)
            w["window"] = 2 * i
            without.append(w)
            bridge = start_bridge(fleet, env, work / "opcua.log", off)
            if args.client:
                ua_client = subprocess.Popen(
                    [sys.executable, __file__, "--ua-client", url],
                    env=env,
                    stdout=subprocess.DEVNULL,
                    stderr=open(work / "client.log", "a"),
                    preexec_fn=off_the_loop(off, 19),
                )
            time.sleep(2.0)  # connected, polling, subscribed: its start-up is not measured
            c0, t0 = cpu_s(bridge.pid), time.monotonic()
            w = phase(client, args.window)
            bridge_cpu += cpu_s(bridge.pid) - c0
            bridge_s += time.monotonic() - t0
            w["window"] = 2 * i + 1
            with_.append(w)
            stop(ua_client)
            stop(bridge)
            ua_client = bridge = None
            time.sleep(1.0)  # the bridge gone, the daemon's subscriber list settled
        client.stop()
        time.sleep(0.5)
    finally:
        stop(ua_client)
        stop(bridge)
        stop_daemon_process(proc)
        client.close()
    result["without"], result["with"] = summary(without), summary(with_)
    result["windows"] = sorted(without + with_, key=lambda w: w["window"])
    result["bridge_cpu_percent_of_one_core"] = round(100 * bridge_cpu / max(bridge_s, 1e-9), 1)
    result["client"] = bool(args.client)
    result["load_average"] = os.getloadavg()
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    print(
        f"OPC UA bridge at {args.rate:g} Hz, {args.windows} x 2 windows of {args.window:g} s "
        f"(bridge {args.opcua_rate:g} updates/s{', one OPC UA client subscribed' if args.client else ''}):"
    )
    print(
        f"  loop         priority {args.priority}, CPUs {sorted(loop_cpus) or 'any'}; bridge CPUs {result['bridge_cpus']}"
    )
    print(f"  bridge CPU   {result['bridge_cpu_percent_of_one_core']} % of one core over its windows")
    print(f"  load average {' '.join(f'{x:.1f}' for x in result['load_average'])}")
    print(f"  {'window':>6s} {'bridge':>7s} " + " ".join(f"{k:>20s}" for k in KEYS))
    for w in result["windows"]:
        print(
            f"  {w['window']:>6d} {'with' if w['window'] % 2 else 'without':>7s} "
            + " ".join(f"{w[k]:>20}" for k in KEYS)
        )
    print(f"  {'daemon (sum / median)':24s} {'without':>12s} {'with':>12s}")
    for k in KEYS:
        print(f"  {k:24s} {str(result['without'][k]):>12s} {str(result['with'][k]):>12s}")
    print(f"  {'faults':24s} {len(result['without']['faults']):>12d} {len(result['with']['faults']):>12d}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
