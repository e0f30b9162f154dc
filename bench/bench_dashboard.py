"""``ssgmt dashboard`` with three browsers at 1 kHz: tick → browser latency and the dashboard's CPU,
and the daemon side by side without and with it, in one run on this machine.

    python bench/bench_dashboard.py [--duration 20] [--browsers 3] [--rate 1000] [--json]
                                    [--viewers chromium|websocket] [--screenshot FILE]

What it runs: ``ssgmt run`` (simulated rig, composite controller, cached calibration) tracking the
3 Hz / 20 um sine. Phase A: ``--duration`` seconds with only this script's subscriber. Phase B:
the same with ``ssgmt dashboard`` (at nice 10, as its systemd unit runs it), ``--browsers``
headless Chromium instances (Debian's chromium and chromium-driver, at nice 19: on this 2-core
machine they stand in for viewers on other machines) showing the page, and one WebSocket client
that completes its handshake and then never reads (a stalled tab). ``--viewers websocket``: the
browsers are instead processes that hold the page's WebSocket and time each update as the page
does, without drawing (what the daemon's machine carries when the viewers are elsewhere).

Printed: tick → browser latency p50/p99/max over all browsers (the page's receive time minus the
capture time of the oldest tick an update carries: decimation, the update period, the network and
the page's own event loop), and its part inside the dashboard (from that tick's capture to the
update leaving the server); the dashboard process's CPU (% of one core, user + system
over phase B); per phase the daemon's deadline misses, ticks it dropped, ticks and sequence gaps
this script's subscriber saw, per-tick lateness p50/p99/max, and whether a fault latched.
This machine is shared and has 2 cores: figures are noisy. The stand-in viewers run at nice 19
(they belong on other machines), the dashboard at nice 10 as its systemd unit runs it.

``--screenshot FILE`` (with chromium viewers) saves the first browser's page at the end of phase B:
the README's docs/img/dashboard.png is ``python bench/bench_dashboard.py --browsers 1 --duration 5
--screenshot docs/img/dashboard.png``.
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

from bench_loop import SINE, bench_config
from ssgmt_rt.service.client import Client
from ssgmt_rt.testing.dashboard import DashboardProcess, chrome, missing_browser
from ssgmt_rt.cli.daemon import (
    ensure_sim_calibration,
    start_daemon_process,
    stop_daemon_process,
    wait_ready,
)

ROOT = Path(__file__).resolve().parent.parent


def cpu_s(pid: int) -> float:
    f = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")


def stalled_websocket(base: str, token: str) -> socket.socket:
    """Log in, open /ws, then never read: the server's queue for it fills and drops."""
    import http.client
    from urllib.parse import urlparse

    u = urlparse(base)
    c = http.client.HTTPConnection(u.hostname, u.port, timeout=10)
    c.request("GET", f"/?token={token}")
    r = c.getresponse()
    cookie = r.getheader("Set-Cookie").split(";", 1)[0]
    c.close()
    s = socket.create_connection((u.hostname, u.port))
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    s.sendall(
        (
            f"GET /ws HTTP/1.1\r\nHost: {u.hostname}:{u.port}\r\nUpgrade: websocket\r\n"
            f"Connection: Upgrade\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n"
            f"Sec-WebSocket-Version: 13\r\nOrigin: {base}\r\nCookie: {cookie}\r\n\r\n"
        ).encode()
    )
    head = s.recv(1024)
    assert head.startswith(b"HTTP/1.1 101"), head[:80]
    return s


def ws_viewer_main(url: str, duration_s: float) -> int:
    """Child mode: one viewer holding /ws; prints the ages of the oldest tick of each update."""
    import asyncio

    import aiohttp

    base = url.split("/?", 1)[0]

    async def run() -> list[list[float]]:
        async with aiohttp.ClientSession(cookie_jar=aiohttp.CookieJar(unsafe=True)) as s:
            await s.get(url)
            ages = []
            async with s.ws_connect(base + "/ws", origin=base) as ws:
                end = time.time() + duration_s
                while time.time() < end:
                    msg = await ws.receive(timeout=5)
                    m = json.loads(msg.data)
                    if m.get("type") == "update" and m.get("t_wall_first"):
                        now = time.time()
                        ages.append([now - m["t_wall_first"], m["t_wall_sent"] - m["t_wall_first"]])
            return ages

    print(json.dumps(asyncio.run(run())))
    return 0


def phase(client: Client, duration_s: float) -> dict:
    st0 = client.status()
    lates, lost, gaps, ticks = [], 0, 0, 0
    with client.subscribe(["state"]) as sub:
        end = time.monotonic() + duration_s
        while time.monotonic() < end:
            m = sub.next(0.2)
            if m is not None:
                lates.append(np.asarray(m["cols"]["late_us"], dtype=float))
                ticks += m["n"]
        lost, gaps = sub.lost_ticks, sub.gaps
    st1 = client.status()
    late = np.concatenate(lates) if lates else np.zeros(1)
    return {
        "ticks": ticks,
        "lost_ticks": lost,
        "seq_gaps": gaps,
        "misses": st1["loop"]["overruns"] - st0["loop"]["overruns"],
        "daemon_dropped_ticks": st1["telemetry"]["ticks_dropped"] - st0["telemetry"]["ticks_dropped"],
        "late_us_p50": round(float(np.percentile(late, 50)), 1),
        "late_us_p99": round(float(np.percentile(late, 99)), 1),
        "late_us_max": round(float(late.max()), 1),
        "fault": st1["fault"],
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--duration", type=float, default=20.0, help="seconds per phase")
    ap.add_argument("--browsers", type=int, default=3)
    ap.add_argument("--rate", type=float, default=1000.0)
    ap.add_argument("--priority", type=int, default=0, help="the loop's SCHED_FIFO priority (0: normal)")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--viewers", choices=("chromium", "websocket"), default="chromium")
    ap.add_argument("--screenshot", type=Path, default=None, help="save the first browser's page (PNG)")
    ap.add_argument("--ws-viewer", default=None, help=argparse.SUPPRESS)  # internal: child mode
    args = ap.parse_args(argv)
    if args.ws_viewer:
        return ws_viewer_main(args.ws_viewer, args.duration)
    why = missing_browser() if args.viewers == "chromium" else None
    if why:
        print(f"bench_dashboard: {why}", file=sys.stderr)
        return 2
    work = Path(tempfile.mkdtemp(prefix="bench-dashboard-"))
    cfg = bench_config(args.rate, args.priority, "sleep", work / "run", False)
    cfg = ensure_sim_calibration(cfg, ROOT / "config" / "sim.yaml", "bench_dashboard")
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    proc, cfg_path = start_daemon_process(cfg, work, env=env)
    client = Client(f"ipc://{work}/run/command.sock", f"ipc://{work}/run/telemetry.sock", timeout_s=10)
    dash, drivers, stalled = None, [], None
    result: dict = {
        "rate_hz": args.rate,
        "duration_s": args.duration,
        "browsers": args.browsers,
        "viewers": args.viewers,
    }
    try:
        wait_ready(client, proc, timeout_s=3600)
        client.arm()
        time.sleep(0.5)
        client.track(SINE, label="bench sine 3 Hz")
        time.sleep(1.0)
        result["without"] = phase(client, args.duration)
        dash = DashboardProcess(cfg_path, work, env, nice=10)  # as systemd/ssgmt-dashboard.service
        viewers = []
        if args.viewers == "chromium":
            for i in range(args.browsers):
                d = chrome(work / f"chrome-{i}", 1400, 1000, nice=19)  # viewers belong elsewhere
                d.get(dash.url)
                drivers.append(d)
        stalled = stalled_websocket(dash.base, dash.token)
        time.sleep(3.0)  # pages loaded, history drawn
        for d in drivers:  # latency from here on
            d.execute_script(
                "window.ssgmtDashboard && (window.__skip = window.ssgmtDashboard.latency().length)"
            )
        if args.viewers == "websocket":
            viewers = [
                subprocess.Popen(
                    [sys.executable, __file__, "--ws-viewer", dash.url, "--duration", str(args.duration)],
                    stdout=subprocess.PIPE,
                    text=True,
                    env=env,
                    preexec_fn=lambda: os.nice(19),  # viewers belong elsewhere, as the browsers
                )
                for _ in range(args.browsers)
            ]
        c0, t0 = cpu_s(dash.proc.pid), time.monotonic()
        result["with"] = phase(client, args.duration)
        cpu = (cpu_s(dash.proc.pid) - c0) / (time.monotonic() - t0)
        lat, inside, draw = [], [], []
        for d in drivers:
            got = d.execute_script(
                "return [window.ssgmtDashboard.latency().slice(window.__skip || 0),"
                " window.ssgmtDashboard.serverAge().slice(window.__skip || 0),"
                " window.ssgmtDashboard.drawMs(), window.ssgmtDashboard.updates()]"
            )
            lat += got[0]
            inside += got[1]
            draw.append(round(got[2], 1))
        if args.screenshot and drivers:
            drivers[0].save_screenshot(str(args.screenshot))
        for v in viewers:
            for total, server in json.loads(v.communicate(timeout=args.duration + 30)[0]):
                lat.append(total)
                inside.append(server)
        lat_ms, in_ms = np.asarray(lat) * 1e3, np.asarray(inside) * 1e3

        def pct(a, q):
            return round(float(np.percentile(a, q)), 1) if len(a) else None

        result["dashboard"] = {
            "cpu_percent_of_one_core": round(100 * cpu, 1),
            "latency_ms_p50": pct(lat_ms, 50),
            "latency_ms_p99": pct(lat_ms, 99),
            "latency_ms_max": round(float(lat_ms.max()), 1) if lat else None,
            "inside_dashboard_ms_p50": pct(in_ms, 50),
            "inside_dashboard_ms_p99": pct(in_ms, 99),
            "updates_measured": len(lat),
            "page_draw_ms": draw,
            "load_average": os.getloadavg(),
        }
        client.stop()
        time.sleep(0.5)
    finally:
        for d in drivers:
            d.quit()
        if stalled is not None:
            stalled.close()
        if dash is not None:
            dash.stop()
        stop_daemon_process(proc)
        client.close()
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    d = result["dashboard"]
    print(
        f"dashboard, {args.browsers} viewers ({args.viewers}) + 1 stalled WebSocket, {args.rate:g} Hz, "
        f"{args.duration:g} s:"
    )
    print(
        f"  tick -> browser latency  p50 {d['latency_ms_p50']} ms  p99 {d['latency_ms_p99']} ms  "
        f"max {d['latency_ms_max']} ms  ({d['updates_measured']} updates)"
    )
    print(
        f"  of which in the dashboard p50 {d['inside_dashboard_ms_p50']} ms  p99 {d['inside_dashboard_ms_p99']} ms"
    )
    print(
        f"  dashboard CPU            {d['cpu_percent_of_one_core']} % of one core; page draw {d['page_draw_ms']} ms"
    )
    print(f"  load average             {' '.join(f'{x:.1f}' for x in d['load_average'])}")
    print(f"  {'daemon':24s} {'without':>12s} {'with':>12s}")
    for k in (
        "ticks",
        "lost_ticks",
        "seq_gaps",
        "misses",
        "daemon_dropped_ticks",
        "late_us_p50",
        "late_us_p99",
        "late_us_max",
        "fault",
    ):
        print(f"  {k:24s} {str(result['without'][k]):>12s} {str(result['with'][k]):>12s}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
