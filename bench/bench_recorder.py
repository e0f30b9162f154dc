"""``ssgmt recorder`` at 1 kHz: the daemon's loop timing side by side without and with the recorder
attached (archiving the run, holding the black box), in one run on this machine, and whether the
recorder kept up (the gaps it counted, its lag behind the daemon).

    python bench/bench_recorder.py [--duration 20] [--rate 1000] [--json]

What it runs: ``ssgmt run`` (simulated rig, composite controller, cached calibration) tracking the
3 Hz / 20 um sine. Phase A: ``--duration`` seconds with only this script's subscriber. Phase B:
the same with ``ssgmt recorder`` (at nice 5, as systemd/ssgmt-recorder.service runs it) archiving
that run into a temporary directory. Printed per phase: the daemon's deadline misses, ticks it
dropped, ticks and sequence gaps this script's subscriber saw, per-tick lateness p50/p99/max;
for the recorder: its CPU (% of one core), the run file's rows, gaps and bytes, the ticks it lost,
its largest lag behind a frame's making. This machine is shared and has 2 cores: figures are noisy.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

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


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--duration", type=float, default=20.0, help="seconds per phase")
    ap.add_argument("--rate", type=float, default=1000.0)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    work = Path(tempfile.mkdtemp(prefix="bench-recorder-"))
    cfg = bench_config(args.rate, 0, "sleep", work / "run", False)
    cfg = ensure_sim_calibration(cfg, ROOT / "config" / "sim.yaml", "bench_recorder")
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    proc, cfg_path = start_daemon_process(cfg, work, env=env)
    client = Client(f"ipc://{work}/run/command.sock", f"ipc://{work}/run/telemetry.sock", timeout_s=10)
    rec = None
    folder = work / "archive"
    result: dict = {"rate_hz": args.rate, "duration_s": args.duration}
    try:
        wait_ready(client, proc, timeout_s=3600)
        client.arm()
        time.sleep(0.5)
        client.track(SINE, label="bench sine 3 Hz A")
        time.sleep(1.0)
        result["without"] = phase(client, args.duration)
        client.stop()
        time.sleep(0.5)
        log = open(work / "recorder.log", "w")
        rec = subprocess.Popen(
            [
                "nice",
                "-n",
                "5",
                sys.executable,
                "-m",
                "ssgmt_rt",
                "recorder",
                "--config",
                str(cfg_path),
                "--dir",
                str(folder),
            ],
            stdout=log,
            stderr=subprocess.STDOUT,
            env=env,
        )
        status_file = work / "run" / "recorder.json"
        end = time.monotonic() + 60
        while not status_file.exists() and time.monotonic() < end:
            time.sleep(0.1)
        client.track(SINE, label="bench sine 3 Hz B")
        time.sleep(1.0)
        c0, t0 = cpu_s(rec.pid), time.monotonic()
        result["with"] = phase(client, args.duration)
        cpu = (cpu_s(rec.pid) - c0) / (time.monotonic() - t0)
        client.stop()
        time.sleep(2.0)
        st = json.loads(status_file.read_text())
        rec.send_signal(signal.SIGTERM)
        rec.wait(30)
        import h5py

        runs = sorted(folder.glob("*-track.h5"))
        with h5py.File(runs[-1], "r") as f:
            rows, gaps, gap_ticks = (
                int(f["columns/tick"].shape[0]),
                int(f.attrs["gap_count"]),
                int(f.attrs["gap_ticks"]),
            )
        result["recorder"] = {
            "cpu_percent_of_one_core": round(100 * cpu, 1),
            "run_rows": rows,
            "run_gaps": gaps,
            "run_gap_ticks": gap_ticks,
            "run_bytes": runs[-1].stat().st_size,
            "bytes_per_tick": round(runs[-1].stat().st_size / max(rows, 1), 1),
            "lost_ticks": st["lost_ticks"],
            "lost_frames": st["lost_frames"],
            "max_lag_ms": round(1e3 * st["max_lag_s"], 1),
            "warning": st["warning"],
        }
    finally:
        if rec is not None and rec.poll() is None:
            rec.kill()
        stop_daemon_process(proc)
        client.close()
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    r = result["recorder"]
    print(f"recorder at {args.rate:g} Hz, {args.duration:g} s per phase:")
    print(
        f"  recorder CPU   {r['cpu_percent_of_one_core']} % of one core; run file {r['run_rows']} rows, "
        f"{r['run_gaps']} gaps ({r['run_gap_ticks']} ticks), {r['bytes_per_tick']} B/tick; lost "
        f"{r['lost_ticks']} ticks / {r['lost_frames']} frames; max lag {r['max_lag_ms']} ms"
    )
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
