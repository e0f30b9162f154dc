"""``ssgmt fleet status|arm|disarm|stop|reset|telemetry|track|interlock``: the axes of a fleet file
(``--fleet FILE``, default config/fleet.yaml), all or ``--axis`` ones, in parallel; one table (or
``--json``) with a row per axis. Exit status 0 when every axis did it, 1 when one or more did not
(their rows say why: ``unavailable``, ``miswired``, or the daemon's error), 2 for a usage or
fleet-file error."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

from ssgmt_rt.fleet.file import AXIS_RE, load_fleet
from ssgmt_rt.fleet.ops import Outcome, on_axes

ACTIONS = ("arm", "disarm", "stop", "reset")


def _fleet(args):
    return load_fleet(args.fleet)


def _axes(args):
    fleet = _fleet(args)
    names = [n for item in (args.axis or []) for n in item.split(",") if n]
    return fleet, fleet.select(names)


def _timeout(args, fleet) -> float:
    return args.timeout if args.timeout is not None else fleet.timeout_s


def _status_row(o: Outcome) -> list[str]:
    if not o.ok:
        return [o.axis, o.code, "-", "-", "-", "-", "-", o.error]
    st = o.result
    loop = st.get("loop", {})
    sensed = st.get("sensed_um")
    return [
        o.axis,
        st.get("state", "?"),
        st.get("mode", "?"),
        f"{loop.get('rate_hz', 0):g} Hz",
        str(loop.get("overruns", "?")),
        f"{loop.get('late_us', {}).get('p99', float('nan')):.0f} us",
        "-" if sensed is None else f"{sensed:.3f} um",
        st.get("fault") or "",
    ]


def _result_row(o: Outcome) -> list[str]:
    if not o.ok:
        return [o.axis, o.code, o.error]
    r = o.result
    text = (
        "  ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in r.items())
        if isinstance(r, dict)
        else str(r)
    )
    return [o.axis, "ok", text]


def _table(header: list[str], rows: list[list[str]]) -> str:
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(header)]
    line = lambda r: "  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip()  # noqa: E731
    return "\n".join([line(header)] + [line(r) for r in rows])


def _report(args, outcomes: list[Outcome], header: list[str], row) -> int:
    ok = all(o.ok for o in outcomes)
    if args.json:
        print(
            json.dumps(
                {"ok": ok, "axes": {o.axis: o.as_json() for o in outcomes}},
                indent=2,
                sort_keys=True,
                default=str,
            )
        )
    else:
        print(_table(header, [row(o) for o in outcomes]))
    if not ok:
        bad = [o.axis for o in outcomes if not o.ok]
        print(
            f"ssgmt fleet {args.action}: {len(bad)} of {len(outcomes)} axes failed: {', '.join(bad)}",
            file=sys.stderr,
        )
    return 0 if ok else 1


def cmd_status(args) -> int:
    fleet, axes = _axes(args)

    def status(c, ax):
        st = c.status()
        if st.get("axis") != ax.name:
            from ssgmt_rt.fleet.ops import Miswired

            raise Miswired(
                f"the daemon at {ax.command_endpoint} is axis {st.get('axis')!r}, the "
                f"fleet file says {ax.name!r}"
            )
        return st

    out = on_axes(axes, status, _timeout(args, fleet), verify=False)
    return _report(
        args,
        out,
        ["axis", "state", "mode", "loop", "overruns", "late p99", "sensed", "fault / error"],
        _status_row,
    )


def _action(name: str):
    def run(args) -> int:
        fleet, axes = _axes(args)
        out = on_axes(axes, lambda c, ax: c.call(name), _timeout(args, fleet))
        return _report(args, out, ["axis", "result", ""], _result_row)

    return run


def cmd_track(args) -> int:
    from ssgmt_rt.cli.daemon import _parse_kv

    fleet, axes = _axes(args)
    spec: dict[str, Any] = {"kind": args.kind, **_parse_kv(args.values, "fleet track")}
    start_at = args.start_at if args.start_at is not None else time.time() + args.lead
    if start_at - time.time() < 0.05:
        from ssgmt_rt.cli import UserError

        raise UserError(
            f"--start-at: {start_at - time.time():+.3f} s from now: give a time in the "
            f"future (the daemons refuse a start in the past)"
        )
    out = on_axes(
        axes, lambda c, ax: c.call("track", trajectory=spec, start_at=start_at), _timeout(args, fleet)
    )
    for o in out:
        if o.ok and isinstance(o.result, dict):
            o.result["start_at"] = start_at
    return _report(args, out, ["axis", "result", ""], _result_row)


def cmd_telemetry(args) -> int:
    """Each axis's state frames for ``--duration`` seconds; a summary row per axis."""
    import numpy as np

    from ssgmt_rt.cli.daemon import record_telemetry
    from ssgmt_rt.service.recording import save_recording

    fleet, axes = _axes(args)

    def tail(c, ax):
        with c.subscribe(["state"]) as sub:
            rec = record_telemetry(sub, duration_s=args.duration, idle_timeout_s=_timeout(args, fleet))
        data = rec["data"]
        if args.record:
            save_recording(Path(args.record) / f"{ax.name}.npz", data, rec["enums"])

        def last(k):
            v = data.get(k)
            return None if v is None or not len(v) or not np.isfinite(v[-1]) else float(v[-1])

        return {
            "ticks": rec["ticks"],
            "frames": rec["frames"],
            "gaps": rec["gaps"],
            "lost_ticks": rec["lost_ticks"],
            "sensed_um": last("sensed_um"),
            "desired_um": last("desired_um"),
            "temperature_c": last("temperature_c"),
            "late_us_max": float(np.max(data["late_us"])) if len(data.get("late_us", [])) else None,
        }

    if args.record and not Path(args.record).is_dir():
        from ssgmt_rt.cli import UserError

        raise UserError(f"--record: {args.record}: not a directory (one AXIS.npz per axis goes there)")
    out = on_axes(axes, tail, _timeout(args, fleet) + args.duration + 5, observer=True)
    return _report(args, out, ["axis", "result", ""], _result_row)


def cmd_interlock(args) -> int:
    from ssgmt_rt.fleet.interlock import run_interlock

    fleet, axes = _axes(args)
    return run_interlock(fleet, axes, duration_s=args.duration)


def axis_name(text: str) -> str:
    for n in text.split(","):
        if n and not AXIS_RE.fullmatch(n):
            raise argparse.ArgumentTypeError(
                f"{n[:40]!r}: an axis name is a letter then up to 15 of a-z 0-9 _ -"
            )
    return text


def register(subparsers, parent) -> None:
    from ssgmt_rt.cli import input_file, number
    from ssgmt_rt.cli.daemon import start_time

    p = subparsers.add_parser(
        "fleet",
        help="several daemons (one per axis) of a fleet file, in "
        "parallel: status, arm, disarm, stop, reset, telemetry, "
        "track, interlock",
    )
    sub = p.add_subparsers(dest="action", metavar="ACTION")
    sub.required = True
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument(
        "--fleet",
        default=None,
        metavar="FILE",
        type=input_file(1 << 20),
        help="the fleet file (default: config/fleet.yaml)",
    )
    common.add_argument(
        "--axis",
        action="append",
        type=axis_name,
        metavar="NAME[,NAME]",
        help="only these axes (repeatable; default: all)",
    )
    common.add_argument("--json", action="store_true", help="one JSON object: {ok, axes: {...}}")
    common.add_argument(
        "--timeout",
        type=number(0, 600, lo_open=True),
        default=None,
        help="seconds to wait for each daemon (default: the fleet file's timeout_s)",
    )
    sp = sub.add_parser("status", parents=[common], help="each axis's state, mode and loop figures")
    sp.set_defaults(func=cmd_status)
    for name in ACTIONS:
        sp = sub.add_parser(name, parents=[common], help=f"{name} every selected axis")
        sp.set_defaults(func=_action(name))
    sp = sub.add_parser(
        "track",
        parents=[common],
        help="the same trajectory on every selected axis, starting together at --start-at",
    )
    sp.add_argument("kind")
    sp.add_argument("values", nargs="*", metavar="KEY=VALUE")
    sp.add_argument(
        "--start-at",
        type=start_time,
        default=None,
        metavar="TIME",
        help="wall-clock start (Unix s, ISO 8601 with zone, +S from now); default: now + --lead",
    )
    sp.add_argument(
        "--lead",
        type=number(0.1, 3600),
        default=2.0,
        help="seconds from now when --start-at is not given (default 2)",
    )
    sp.set_defaults(func=cmd_track)
    sp = sub.add_parser(
        "telemetry", parents=[common], help="each axis's state frames for a while; a summary row per axis"
    )
    sp.add_argument(
        "--duration", type=number(0, 3600, lo_open=True), default=1.0, help="seconds of loop time (default 1)"
    )
    sp.add_argument("--record", default=None, metavar="DIR", help="write DIR/AXIS.npz per axis")
    sp.set_defaults(func=cmd_telemetry)
    sp = sub.add_parser(
        "interlock",
        parents=[common],
        help="run the software interlock: a fault "
        "on one axis stops the others (a convenience; hard interlocks are wired: "
        "docs/LAB.md)",
    )
    sp.add_argument(
        "--duration",
        type=number(0, 10**9, lo_open=True),
        default=None,
        help="stop after S seconds (default: until SIGTERM/SIGINT)",
    )
    sp.set_defaults(func=cmd_interlock)
