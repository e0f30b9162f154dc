#!/usr/bin/env python3
"""Soak: the daemon for a long time at its loop rate with telemetry and periodic commands.

    python scripts/soak.py                        # 3600 s on config/sim.yaml (composite controller)
    python scripts/soak.py --duration 300         # a short run
    python scripts/soak.py --standin              # the tests' stand-in PI (no calibration needed)
    python scripts/soak.py --json report.json

It starts ``ssgmt run`` as its own process (a private runtime and state directory), subscribes to
telemetry with a subscriber that keeps up (a thread that only counts), and runs a command cycle
every ``--cycle-s``: arm, track the paper's 3 Hz sine, stop, set a parameter, disarm, with
``status`` polled at 2 Hz throughout. It reports:

- deadline misses: the loop's overruns (and the longest run of them), wake-up lateness p99/max;
- lost telemetry samples for the subscriber that keeps up: ticks missing between its state frames
  (sequence gaps) plus ticks the daemon could not hand to its publisher (``ticks_dropped``), and
  the loop ticks it did not receive over the window it was subscribed;
- resident-memory growth of the daemon process (VmRSS from /proc) from the end of the warm-up
  (``--warmup-s``, default 10 % of the run, at least 30 s) to the end, and its slope;
- faults the daemon latched (e.g. ``loop.deadline_misses`` when the machine stalls the process for
  ``loop.max_consecutive_misses`` ticks): listed with their time; the soak resets them once the
  cause is gone and goes on (the latch is the safe reaction, not a failure of the soak);
- command errors (any reply that is not ok, other than those a latched fault explains), and the
  daemon's exit status on SIGTERM.

Targets (issue 6): 0 lost samples, memory growth <= 1 %. The script prints the figures; it does
not judge timing (a loaded machine misses deadlines), it exits 1 only if the daemon died, a
command failed or samples were lost.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from ssgmt_rt.cli.daemon import ensure_sim_calibration, start_daemon_process, wait_ready
from ssgmt_rt.config import read_yaml
from ssgmt_rt.service.client import Client, DaemonError

ROOT = Path(__file__).resolve().parent.parent


def rss_kb(pid: int) -> int:
    with open(f"/proc/{pid}/status") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    raise RuntimeError("no VmRSS")


class Keeper(threading.Thread):
    """The subscriber that keeps up: receives every message, counts, decodes nothing it needn't."""

    def __init__(self, client):
        super().__init__(name="soak-subscriber", daemon=True)
        self.sub = client.subscribe(["state"], hwm=1_000_000)
        self.stop_event = threading.Event()
        self.ticks = 0
        self.frames = 0
        self.first_tick: int | None = None
        self.last_tick: int | None = None
        self.worst: list[tuple[float, float, float, str]] = []  # (late_us, t_s, compute_us, state)

    def run(self) -> None:
        while not self.stop_event.is_set():
            m = self.sub.next(0.1)
            if m is None:
                continue
            self.frames += 1
            self.ticks += m["n"]
            cols = m["cols"]
            late = cols["late_us"]
            k = int(late.argmax())
            if late[k] > 10_000:  # a tick woke > 10 ms late
                self.worst.append(
                    (
                        float(late[k]),
                        float(cols["t_s"][k]),
                        float(cols["compute_us"][k]),
                        m["enums"]["state"][int(cols["state"][k])],
                    )
                )
            if self.first_tick is None:
                self.first_tick = m["tick0"]
            self.last_tick = m["tick0"] + m["n"] - 1


class Faulted(Exception):
    """The daemon latched a fault (recorded, then reset once the cause was gone)."""


class Session:
    """The soak's commands to the daemon: each counted, the errors a latched fault does not
    explain kept, a latched fault recorded and reset."""

    def __init__(self, client, t0: float):
        self.client = client
        self.t0 = t0
        self.commands = 0
        self.errors: list[str] = []
        self.faults: list[dict] = []

    def check_fault(self) -> None:
        st_ = self.client.status()
        if st_["state"] != "fault":
            return
        self.faults.append(
            {
                "t_s": round(time.monotonic() - self.t0, 1),
                "cause": st_["fault"],
                "loop_t_s": st_["supervisor"]["t_s"],
            }
        )
        end = time.monotonic() + 30
        while time.monotonic() < end:  # reset once the cause is gone
            try:
                self.client.reset()
                break
            except DaemonError:
                time.sleep(0.2)
        raise Faulted()

    def call(self, cmd: str, **kw):
        self.commands += 1
        try:
            return self.client.call(cmd, **kw)
        except DaemonError as exc:
            if exc.code == "illegal_state" and "the state is fault" in exc.message:
                self.check_fault()
            self.errors.append(f"t={time.monotonic() - self.t0:.1f} s {cmd}: {exc.code}: {exc.message}")
            return None

    def wait_state(self, state: str, timeout_s: float = 20.0) -> None:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            got = self.call("status")["state"]
            if got == state:
                return
            if got == "fault":
                self.check_fault()
            time.sleep(0.1)
        self.errors.append(f"state {state} not reached within {timeout_s} s")


def _parse(argv) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default=str(ROOT / "config" / "sim.yaml"))
    ap.add_argument("--duration", type=float, default=3600.0, help="seconds (default 3600)")
    ap.add_argument(
        "--warmup-s",
        type=float,
        default=None,
        help="memory baseline after this long (default 10 %% of the run, >= 30 s)",
    )
    ap.add_argument("--cycle-s", type=float, default=30.0, help="one command cycle every this long")
    ap.add_argument(
        "--standin", action="store_true", help="the tests' stand-in PI controller instead of the composite"
    )
    ap.add_argument("--json", default=None, metavar="FILE", help="also write the report here")
    return ap.parse_args(argv)


def _start(args: argparse.Namespace):
    """``ssgmt run`` on the configuration in a temporary directory: (process, its client)."""
    cfg_path = Path(args.config)
    config = read_yaml(cfg_path)
    env = dict(os.environ)
    env.pop("NOTIFY_SOCKET", None)
    if args.standin:
        config["daemon"] = {
            **(config.get("daemon") or {}),
            "controller_factory": "ssgmt_rt.testing.standins:laser_pi_factory",
        }
        config["supervisor"] = {**(config.get("supervisor") or {}), "bias_current_a": 1.2}
    else:
        config = ensure_sim_calibration(config, cfg_path, "soak")
    workdir = Path(tempfile.mkdtemp(prefix="ssgmt-soak-"))
    proc, path = start_daemon_process(config, workdir, env=env, config_path=cfg_path)
    run_dir = Path(read_yaml(path)["daemon"]["runtime_dir"])
    client = Client(f"ipc://{run_dir}/command.sock", f"ipc://{run_dir}/telemetry.sock", timeout_s=10)
    print(f"soak: daemon pid {proc.pid}, {args.duration:g} s, log {workdir}/daemon.log", file=sys.stderr)
    return proc, client


def _cycle_plan(client) -> tuple[dict, str | None, dict]:
    """The sine the cycles track (inside the stroke the controller and the supervisor allow),
    the numeric controller parameter they set back to its value, and the parameters."""
    p = client.get_params()
    eff = p["controller"].get("effective", {})
    sup = p["supervisor"]
    lo = max(eff.get("stroke_min_um", sup["stroke_min_um"]), sup["stroke_min_um"])
    hi = min(eff.get("stroke_max_um", sup["stroke_max_um"]), sup["stroke_max_um"])
    sine = {
        "kind": "sine",
        "amplitude_um": 0.3 * (hi - lo),
        "frequency_hz": 3.0,
        "offset_um": 0.5 * (lo + hi),
    }
    param = next(
        iter(
            k for k, v in p["controller"].items() if isinstance(v, (int, float)) and not isinstance(v, bool)
        ),
        None,
    )
    return sine, param, p


def _drive(session: Session, proc, args: argparse.Namespace, sine: dict, param, p: dict) -> dict:
    """The soak itself until ``--duration``: a command cycle every ``--cycle-s``, ``status`` at
    2 Hz, VmRSS every 5 s. Returns what it counted."""
    client, t0 = session.client, session.t0
    rss: list[tuple[float, int]] = [(0.0, rss_kb(proc.pid))]
    next_rss, next_cycle = 5.0, 1.0
    cycles = 0
    cycle_starts: list[float] = []
    track_starts: list[float] = []
    while True:
        now = time.monotonic() - t0
        if now >= args.duration:
            break
        if proc.poll() is not None:
            session.errors.append(f"the daemon exited ({proc.returncode}) at t={now:.1f} s")
            break
        if now >= next_rss:
            rss.append((now, rss_kb(proc.pid)))
            next_rss += 5.0
        try:
            if now >= next_cycle and args.duration - now > 0.6 * args.cycle_s:
                next_cycle += args.cycle_s
                cycles += 1
                cycle_starts.append(round(now, 1))
                session.check_fault()
                session.call("arm")
                time.sleep(0.5)
                res = session.call("track", trajectory=sine, label="soak sine")
                if res:
                    track_starts.append(round(client.status()["supervisor"]["t_s"], 2))
                time.sleep(0.4 * args.cycle_s)
                session.call("stop")
                session.wait_state("armed")
                if param is not None:
                    session.call("set_params", params={param: p["controller"][param]})
                session.call("disarm")
                session.wait_state("idle")
                continue
            session.call("status")
            session.check_fault()
        except Faulted:
            continue
        time.sleep(0.5)
    elapsed = time.monotonic() - t0
    rss.append((elapsed, rss_kb(proc.pid)))
    return {
        "elapsed": elapsed,
        "rss": rss,
        "cycles": cycles,
        "cycle_starts": cycle_starts,
        "track_starts": track_starts,
    }


def _report(
    args: argparse.Namespace, session: Session, keeper: Keeper, run: dict, st_start: dict, st: dict
) -> dict:
    """The report (module docstring) from the run's counts and the daemon's status before and after."""
    rss, elapsed = run["rss"], run["elapsed"]
    warmup = args.warmup_s if args.warmup_s is not None else max(30.0, 0.1 * args.duration)
    sub = keeper.sub
    base = next((kb for t, kb in rss if t >= warmup), rss[-1][1])
    end_kb = rss[-1][1]
    after = [(t, kb) for t, kb in rss if t >= warmup]
    slope = 0.0
    if len(after) >= 3:
        tt, kk = np.array(after, dtype=float).T
        slope = float(np.polyfit(tt, kk, 1)[0]) * 3600.0
    loop, loop0 = st["loop"], st_start["loop"]
    tel, tel0 = st["telemetry"], st_start["telemetry"]
    expected = (keeper.last_tick - keeper.first_tick + 1) if keeper.first_tick is not None else 0
    return {
        "duration_s": round(elapsed, 1),
        "rate_hz": loop["rate_hz"],
        "cycles": run["cycles"],
        "commands": session.commands,
        "command_errors": session.errors,
        "controller": "stand-in PI" if args.standin else "composite",
        "loop": {
            "ticks": loop["ticks"] - loop0["ticks"],
            "deadline_misses": loop["overruns"] - loop0["overruns"],
            "miss_fraction": (loop["overruns"] - loop0["overruns"]) / max(1, loop["ticks"] - loop0["ticks"]),
            "longest_miss_run": loop["longest_miss_run"],
            "late_us_p99": loop["late_us"]["p99"],
            "late_us_max": loop["late_us"]["max"],
            "compute_us_p99": loop["compute_us"]["p99"],
            "io_errors": loop["io_errors"],
            "warnings": loop["warnings"],
        },
        "telemetry": {
            "ticks_received": keeper.ticks,
            "ticks_expected": expected,
            "lost_ticks": sub.lost_ticks,
            "seq_gaps": sub.gaps,
            "ticks_dropped_by_daemon": tel["ticks_dropped"] - tel0["ticks_dropped"],
            "send_errors": tel["send_errors"] - tel0["send_errors"],
        },
        "memory": {
            "rss_start_kb": rss[0][1],
            "rss_baseline_kb": base,
            "rss_end_kb": end_kb,
            "warmup_s": warmup,
            "growth_pct": 100.0 * (end_kb - base) / base,
            "slope_kb_per_h": slope,
            "samples": len(rss),
            "series_s_kb": [(round(t, 1), kb) for t, kb in rss],
        },
        "cycle_starts_s": run["cycle_starts"],
        "faults": session.faults,
        "state_end": st["state"],
        "fault_end": st["fault"],
        "late_ticks_over_10ms": [
            {"late_us": round(a), "t_s": round(b, 3), "compute_us": round(c), "state": d}
            for a, b, c, d in keeper.worst[:50]
        ],
        "track_starts_loop_s": run["track_starts"],
    }


def _print_report(report: dict, errors: list[str]) -> None:
    L, T, M = report["loop"], report["telemetry"], report["memory"]
    print(
        f"soak: {report['duration_s']:.0f} s at {L and report['rate_hz']:g} Hz "
        f"({report['controller']}), {report['cycles']} command cycles, {report['commands']} commands, "
        f"{len(errors)} errors"
    )
    print(
        f"  deadline misses: {L['deadline_misses']} of {L['ticks']} ticks "
        f"({100 * L['miss_fraction']:.3f} %), longest run {L['longest_miss_run']}; late p99 "
        f"{L['late_us_p99']:.0f} us, max {L['late_us_max']:.0f} us; compute p99 {L['compute_us_p99']:.0f} us"
    )
    print(
        f"  telemetry (subscriber keeping up): {T['ticks_received']} of {T['ticks_expected']} ticks, "
        f"lost {T['lost_ticks']} (gaps {T['seq_gaps']}), dropped by the daemon {T['ticks_dropped_by_daemon']}"
    )
    print(
        f"  memory (VmRSS): {M['rss_start_kb'] / 1024:.1f} MiB at start, {M['rss_baseline_kb'] / 1024:.1f} MiB "
        f"after {M['warmup_s']:.0f} s, {M['rss_end_kb'] / 1024:.1f} MiB at the end: "
        f"{M['growth_pct']:+.2f} % ({M['slope_kb_per_h']:+.0f} kB/h fitted)"
    )
    worst = report["late_ticks_over_10ms"]
    print(
        f"  ticks that woke > 10 ms late: {len(worst)}"
        + "".join(
            f"\n    loop t={w['t_s']:.3f} s: {w['late_us'] / 1e3:.1f} ms late, that tick's "
            f"compute {w['compute_us']:.0f} us, {w['state']}"
            for w in worst[:10]
        )
    )
    print(
        f"  faults latched: {len(report['faults'])}"
        + "".join(f"\n    t={f['t_s']:.0f} s: {f['cause']}" for f in report["faults"])
    )
    print(
        f"  end: state {report['state_end']}, fault {report['fault_end']}; daemon exit status "
        f"{report['daemon_exit']} (SIGTERM)"
    )


def main(argv=None) -> int:
    args = _parse(argv)
    proc, client = _start(args)
    errors: list[str] = []
    report: dict = {}
    try:
        wait_ready(client, proc, 180)
        keeper = Keeper(client)
        keeper.start()
        time.sleep(0.5)
        sine, param, p = _cycle_plan(client)
        session = Session(client, time.monotonic())
        errors = session.errors
        st_start = client.status()
        run = _drive(session, proc, args, sine, param, p)
        time.sleep(0.5)
        st = client.status()
        keeper.stop_event.set()
        keeper.join(5)
        report = _report(args, session, keeper, run, st_start, st)
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(30)
            except Exception:
                proc.kill()
        client.close()
    report["daemon_exit"] = proc.returncode
    tel = report.get("telemetry", {})
    lost = (
        tel.get("lost_ticks", 1)
        + tel.get("ticks_dropped_by_daemon", 1)
        + max(0, tel.get("ticks_expected", 0) - tel.get("ticks_received", 0))
    )
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=2))
    if "loop" in report:
        _print_report(report, errors)
    for e in errors[:20]:
        print(f"  error: {e}")
    ok = report.get("daemon_exit") == 0 and not errors and lost == 0
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
