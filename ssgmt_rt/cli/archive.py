"""The archive's commands: ``recorder``, ``runs list|show|plot|export``, ``capture``."""

from __future__ import annotations

import json
import math
import re
import sys
import time
from datetime import datetime
from pathlib import Path

from ssgmt_rt.archive.runfile import ArchiveError, load_run, run_files, run_info


def _user_error(msg: str) -> Exception:
    from ssgmt_rt.cli import UserError

    return UserError(msg)


def _config(args) -> tuple[dict, Path]:
    from ssgmt_rt.config import default_config_path, read_yaml

    path = Path(args.config) if args.config else default_config_path()
    return read_yaml(path), path


def _settings(args):
    from ssgmt_rt.archive.settings import archive_dir, load_archive_config

    config, path = _config(args)
    cfg = load_archive_config(config)
    folder = Path(args.dir) if getattr(args, "dir", None) else archive_dir(config, path.resolve().parent, cfg)
    return config, path, cfg, folder


def _client_factory(args, config: dict, path: Path):
    from ssgmt_rt.service.client import Client

    def factory():
        return Client.from_config(
            config, base_dir=path.resolve().parent, key_file=getattr(args, "key", None), timeout_s=5.0
        )

    return factory


# -- recorder ----------------------------------------------------------------------------------------
def cmd_recorder(args) -> int:
    import logging

    from ssgmt_rt.archive.runfile import h5py_module
    from ssgmt_rt.archive.recorder import run_recorder
    from ssgmt_rt.archive.settings import status_path

    config, path, cfg, folder = _settings(args)
    status_file = status_path(config, path.resolve().parent, cfg)
    if args.status:
        try:
            st = json.loads(status_file.read_text())
        except FileNotFoundError:
            raise _user_error(f"no recorder status at {status_file} (is `ssgmt recorder` running?)") from None
        except (OSError, ValueError) as exc:
            raise _user_error(f"{status_file}: cannot read: {exc}") from None
        if args.json:
            print(json.dumps(st, indent=2, sort_keys=True))
        else:
            age = time.time() - float(st.get("t_wall") or 0)
            print(
                f"recorder pid {st.get('pid')}  {'recording' if st.get('recording') else 'NOT RECORDING'}"
                f"  into {st.get('archive_dir')}  (status {age:.0f} s old)"
            )
            if st.get("warning"):
                print(f"warning: {st['warning']}")
            run = st.get("run")
            print(f"run: {run['id'] + ' (' + str(run['rows']) + ' rows)' if run else 'none'}")
            for k in (
                "frames",
                "ticks",
                "gaps",
                "lost_ticks",
                "lost_frames",
                "max_lag_s",
                "runs_written",
                "blackboxes_written",
                "files_failed",
                "deleted",
            ):
                print(f"{k}: {st.get(k)}")
        return 0
    try:
        h5py_module()
    except ArchiveError as exc:
        raise _user_error(str(exc)) from None
    logging.basicConfig(
        level=logging.INFO, stream=sys.stderr, format="%(asctime)s %(name)s %(levelname)s: %(message)s"
    )
    log = logging.getLogger("ssgmt_rt.archive.recorder")

    def unraisable(u) -> None:
        # h5py releasing objects of a file that can no longer be written (disk full): already
        # reported as the recording's warning; one line, not a traceback
        log.debug("ignored while releasing %r: %s", u.object, u.exc_value)

    sys.unraisablehook = unraisable
    try:
        status_file.parent.mkdir(parents=True, exist_ok=True)
    except OSError:
        pass
    return run_recorder(
        config, cfg, folder, status_file, _client_factory(args, config, path), config_path=path.resolve()
    )


# -- runs --------------------------------------------------------------------------------------------
_REL = re.compile(r"^(\d+(?:\.\d+)?)\s*([smhdw])$")


def parse_when(text: str, key: str) -> float:
    """A time for --since/--until: ISO 8601 (local time without a zone) or an age (30m, 2h, 7d)."""
    m = _REL.match(text.strip())
    if m:
        scale = {"s": 1, "m": 60, "h": 3600, "d": 86400, "w": 604800}[m.group(2)]
        return time.time() - float(m.group(1)) * scale
    try:
        return datetime.fromisoformat(text.strip()).timestamp()
    except ValueError:
        raise _user_error(
            f"{key}: expected an ISO date/time (2025-03-01, 2025-03-01T14:30) or an age "
            f"(30m, 2h, 7d), got {text[:40]!r}"
        ) from None


def _infos(folder: Path) -> list[dict]:
    out = []
    for p in run_files(folder):
        try:
            out.append(run_info(p))
        except ArchiveError as exc:
            out.append(
                {"id": p.stem, "path": str(p), "error": str(exc), "kind": "?", "outcome": "unreadable"}
            )
    return out


def _matches(info: dict, args) -> bool:
    if args.faults and not (info.get("kind") == "blackbox" or info.get("outcome") == "fault"):
        return False
    for key in ("kind", "outcome", "axis"):
        want = getattr(args, key)
        if want and str(info.get(key, "")) != want:
            return False
    start = info.get("start_wall")
    if args.since is not None and not (isinstance(start, (int, float)) and start >= args.since_t):
        return False
    if args.until is not None and not (isinstance(start, (int, float)) and start <= args.until_t):
        return False
    return True


def _summary(info: dict) -> dict:
    fig = info.get("figures") or {}
    return {
        "id": info.get("id"),
        "kind": info.get("kind"),
        "label": info.get("label"),
        "outcome": info.get("outcome", ""),
        "complete": info.get("complete"),
        "start": info.get("start_wall_iso"),
        "stop": info.get("stop_wall_iso", ""),
        "duration_s": fig.get("duration_s"),
        "rows": info.get("rows"),
        "gaps": info.get("gap_count"),
        "gap_ticks": info.get("gap_ticks"),
        "axis": info.get("axis", ""),
        "cause": info.get("cause", ""),
        "path": info.get("path"),
        **({"error": info["error"]} if "error" in info else {}),
    }


def cmd_runs_list(args) -> int:
    _, _, _, folder = _settings(args)
    args.since_t = parse_when(args.since, "--since") if args.since is not None else None
    args.until_t = parse_when(args.until, "--until") if args.until is not None else None
    rows = [_summary(i) for i in _infos(folder) if _matches(i, args)]
    if args.json:
        print(json.dumps(rows, indent=2, default=str))
        return 0
    if not rows:
        print(
            f"no runs in {folder}" + (" matching the filters" if folder.is_dir() else " (no such directory)")
        )
        return 0
    print(f"{'id':<38} {'outcome':<16} {'rows':>8} {'gaps':>5} {'s':>8}  label")
    for r in rows:
        dur = r["duration_s"]
        outcome = r["outcome"] or ("(in progress)" if r["complete"] is False else "")
        cells = [
            str(r["id"] or ""),
            str(outcome),
            "" if r["rows"] is None else str(r["rows"]),
            "" if r["gaps"] is None else str(r["gaps"]),
            "" if dur is None else f"{dur:.2f}",
        ]
        print(
            f"{cells[0]:<38} {cells[1]:<16} {cells[2]:>8} {cells[3]:>5} {cells[4]:>8}  {r['label'] or ''}"
            + (f"  [{r['cause']}]" if r["cause"] else "")
            + (f"  {r['error']}" if "error" in r else "")
        )
    return 0


def resolve_run(folder: Path, ident: str) -> Path:
    """A run file by path, id, or a unique part of its id."""
    p = Path(ident)
    if p.suffix == ".h5" and p.is_file():
        return p
    files = run_files(folder)
    exact = [f for f in files if f.stem == ident]
    if exact:
        return exact[0]
    hits = [f for f in files if ident in f.stem]
    if len(hits) == 1:
        return hits[0]
    if not hits:
        raise _user_error(f"no run {ident!r} in {folder} (`ssgmt runs list` shows them)")
    raise _user_error(
        f"{ident!r} matches {len(hits)} runs in {folder} (e.g. {hits[0].stem}, {hits[1].stem}): "
        f"give more of the id"
    )


def _load(path: Path, columns=None) -> dict:
    try:
        return load_run(path, columns)
    except ArchiveError as exc:
        raise _user_error(str(exc)) from None


def cmd_runs_show(args) -> int:
    _, _, _, folder = _settings(args)
    path = resolve_run(folder, args.id)
    run = _load(path, columns=["tick"])
    info = run["info"]
    gaps = run["gaps"]
    if args.json:
        out = {**info, "gaps": gaps.tolist(), "events": run["events"]}
        print(json.dumps(out, indent=2, sort_keys=True, default=str))
        return 0
    for k in sorted(info):
        v = info[k]
        if k == "config_yaml":
            v = f"({len(str(v).splitlines())} lines; --json shows them)"
        elif isinstance(v, (dict, list)):
            v = json.dumps(v, sort_keys=True, default=str)
            v = v if len(v) <= 200 else v[:200] + " ... (--json)"
        print(f"{k}: {v}")
    print(
        f"gap list: {len(gaps)}"
        + (": " + ", ".join(f"{int(a)}+{int(b)}" for a, b in gaps[:10]) if len(gaps) else "")
    )
    print(f"events: {len(run['events'])}")
    return 0


def plot_data(path: Path) -> dict:
    """The columns of a run file as ``ssgmt plot`` draws them."""
    run = _load(path)
    return run["cols"]


def cmd_runs_plot(args) -> int:
    from ssgmt_rt.service.recording import plot_recording

    _, _, _, folder = _settings(args)
    path = resolve_run(folder, args.id)
    data = plot_data(path)
    if "t_s" not in data or "desired_um" not in data:
        raise _user_error(f"runs plot: {path} lacks the t_s / desired_um columns")
    out = args.out or str(path.with_suffix(".png"))
    print(plot_recording(data, out, title=path.name))
    return 0


def cmd_runs_export(args) -> int:
    from ssgmt_rt.service.recording import save_recording

    _, _, _, folder = _settings(args)
    path = resolve_run(folder, args.id)
    run = _load(path)
    out = args.csv or args.npz
    save_recording(out, run["cols"], run["enums"])
    print(out)
    return 0


# -- capture -----------------------------------------------------------------------------------------
def cmd_capture(args) -> int:
    from ssgmt_rt.archive.capture import capture
    from ssgmt_rt.archive.runfile import h5py_module
    from ssgmt_rt.archive.settings import writable_dir
    from ssgmt_rt.archive.trigger import TriggerError, parse_trigger
    from ssgmt_rt.service.client import DaemonError, DaemonUnavailable
    from ssgmt_rt.service.protocol import STATE_COLUMNS

    if not (args.trigger or args.on_state or args.on_event):
        raise _user_error("capture: give --trigger EXPR, --on-state NAME or --on-event KIND")
    text = args.trigger
    if args.on_state:
        if not re.fullmatch(r"[a-z_]+", args.on_state):
            raise _user_error(
                f"--on-state: a state name (idle, armed, running, experiment, fault, off), "
                f"got {args.on_state[:40]!r}"
            )
        cond = f"state == '{args.on_state}'"
        text = f"({text}) or {cond}" if text else cond
    trigger = None
    if text:
        try:
            trigger = parse_trigger(text, [n for n, _ in STATE_COLUMNS])
        except TriggerError as exc:
            raise _user_error(f"--trigger: {exc}") from None
    try:
        h5py_module()
    except ArchiveError as exc:
        raise _user_error(str(exc)) from None
    config, path, cfg, folder = _settings(args)
    reason = writable_dir(folder)
    if reason:
        raise _user_error(f"capture: the archive directory {reason}")

    def show(p: Path) -> None:
        print(p, flush=True)

    def ready() -> None:
        print(
            f"capture: waiting for {text or 'event ' + args.on_event} "
            f"(pre {args.pre:g} s, post {args.post:g} s)",
            file=sys.stderr,
            flush=True,
        )

    try:
        with _client_factory(args, config, path)() as client:
            files = capture(
                client,
                folder,
                trigger=trigger,
                on_event=args.on_event,
                pre_s=args.pre,
                post_s=args.post,
                repeat=args.repeat,
                timeout_s=args.timeout if args.timeout is not None else math.inf,
                hwm=cfg.rcvhwm,
                on_file=show,
                ready=ready,
            )
    except DaemonUnavailable as exc:
        raise _user_error(str(exc)) from None
    except DaemonError as exc:
        raise _user_error(f"{exc.code}: {exc.message}") from None
    except ArchiveError as exc:
        raise _user_error(str(exc)) from None
    if not files:
        print(f"capture: no trigger within {args.timeout:g} s", file=sys.stderr)
        return 1
    return 0


def register(subparsers, parent) -> None:
    from ssgmt_rt.cli import number, output_file

    def add_dir(p):
        p.add_argument(
            "--dir",
            default=None,
            metavar="DIR",
            help="the archive directory (default: archive.dir, else <daemon.state_dir>/archive)",
        )

    p = subparsers.add_parser(
        "recorder", parents=[parent], help="archive every run and keep the black box (a process of its own)"
    )
    add_dir(p)
    p.add_argument("--status", action="store_true", help="print the running recorder's status and exit")
    p.add_argument("--json", action="store_true", help="with --status: as JSON")
    p.add_argument(
        "--key",
        default=None,
        metavar="FILE",
        help="CurveZMQ key pair (NAME.key_secret) for TCP endpoints (default: security.client_key)",
    )
    p.set_defaults(func=cmd_recorder)

    p = subparsers.add_parser("runs", parents=[parent], help="the run archive: list, show, plot, export")
    sub = p.add_subparsers(dest="runs_command", metavar="SUBCOMMAND")
    sub.required = True
    sp = sub.add_parser("list", parents=[parent], help="the runs, oldest first")
    add_dir(sp)
    sp.add_argument(
        "--since", default=None, metavar="WHEN", help="started at or after (ISO time, or 2h, 7d ago)"
    )
    sp.add_argument("--until", default=None, metavar="WHEN", help="started at or before")
    sp.add_argument(
        "--kind", default=None, help="track, setpoint, identify, calibrate, simulate, capture, blackbox"
    )
    sp.add_argument(
        "--outcome", default=None, help="done, stopped, aborted, fault, replaced, shutdown, lost, ..."
    )
    sp.add_argument("--axis", default=None)
    sp.add_argument("--faults", action="store_true", help="black boxes and runs that ended in a fault")
    sp.add_argument("--json", action="store_true")
    sp.set_defaults(func=cmd_runs_list)
    sp = sub.add_parser("show", parents=[parent], help="a run's attributes, gaps and events")
    add_dir(sp)
    sp.add_argument("id", help="a run id, a unique part of one, or a run file")
    sp.add_argument("--json", action="store_true")
    sp.set_defaults(func=cmd_runs_show)
    sp = sub.add_parser("plot", parents=[parent], help="a run to PNG, as `ssgmt plot` draws a recording")
    add_dir(sp)
    sp.add_argument("id")
    sp.add_argument("--out", default=None, type=output_file(), help="PNG path (default: beside the run file)")
    sp.set_defaults(func=cmd_runs_plot)
    sp = sub.add_parser("export", parents=[parent], help="a run's columns as a recording (.csv or .npz)")
    add_dir(sp)
    sp.add_argument("id")
    g = sp.add_mutually_exclusive_group(required=True)
    g.add_argument("--csv", default=None, metavar="FILE", type=output_file((".csv",)))
    g.add_argument("--npz", default=None, metavar="FILE", type=output_file((".npz",)))
    sp.set_defaults(func=cmd_runs_export)

    p = subparsers.add_parser(
        "capture", parents=[parent], help="capture a window around a trigger into the archive"
    )
    add_dir(p)
    p.add_argument(
        "--trigger",
        default=None,
        metavar="EXPR",
        help="e.g. 'abs(error_um) > 0.5 and state == \"running\"' (docs/ARCHIVE.md: the grammar)",
    )
    p.add_argument("--on-state", default=None, metavar="NAME", help="trigger when the state becomes NAME")
    p.add_argument("--on-event", default=None, metavar="KIND", help="trigger on an event (fault, mode, ...)")
    p.add_argument("--pre", type=number(0, 60), default=0.2, help="seconds before the trigger (default 0.2)")
    p.add_argument("--post", type=number(0, 60), default=0.5, help="seconds after it (default 0.5)")
    p.add_argument(
        "--repeat",
        type=number(0, 10**6, integer=True),
        default=1,
        help="captures before exiting (default 1; 0: until --timeout or Ctrl-C)",
    )
    p.add_argument(
        "--timeout",
        type=number(0, 10**7, lo_open=True),
        default=None,
        help="give up after this many seconds (exit 1 if nothing was captured)",
    )
    p.add_argument(
        "--key", default=None, metavar="FILE", help="CurveZMQ key pair (NAME.key_secret) for TCP endpoints"
    )
    p.set_defaults(func=cmd_capture)
