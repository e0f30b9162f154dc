"""CLI commands of the daemon: run, status, arm, disarm, reset, setpoint, track, stop, mode, params,
save-models, load-models, telemetry, plot, demo. All but ``run``/``plot``/``demo`` talk to a running
daemon through :class:`ssgmt_rt.service.client.Client`, at the endpoints the configuration gives
(``--config``); for TCP endpoints with CurveZMQ, with the key pair of ``--key FILE`` (else
``security.client_key`` of the configuration)."""

from __future__ import annotations

import argparse
import json
import math
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from ssgmt_rt.config import ConfigError, default_config_path, parse_yaml, read_yaml
from ssgmt_rt.service.recording import MAX_RECORDING_BYTES, load_recording, plot_recording, save_recording


def _user_error(msg: str) -> Exception:
    from ssgmt_rt.cli import UserError

    return UserError(msg)


def _config(args) -> tuple[dict, Path]:
    path = Path(args.config) if args.config else default_config_path()
    return read_yaml(path), path


def _client(args, timeout_s: float | None = None):
    from ssgmt_rt.service.client import Client

    config, path = _config(args)
    return Client.from_config(
        config,
        base_dir=path.resolve().parent,
        key_file=getattr(args, "key", None),
        timeout_s=timeout_s or getattr(args, "timeout", 5.0),
    )


def _call(args, cmd: str, **kw) -> Any:
    from ssgmt_rt.service.client import DaemonError, DaemonUnavailable

    try:
        with _client(args) as c:
            return c.call(cmd, **kw)
    except DaemonError as exc:
        raise _user_error(f"{exc.code}: {exc.message}") from None
    except DaemonUnavailable as exc:
        raise _user_error(str(exc)) from None


def _print_result(args, result: Any) -> int:
    if getattr(args, "json", False):
        print(json.dumps(result, indent=2, sort_keys=True, default=str))
    elif isinstance(result, dict):
        print("  ".join(f"{k}={_fmt(v)}" for k, v in result.items()))
    else:
        print(result)
    return 0


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def _parse_kv(items: list[str], what: str) -> dict:
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise _user_error(f"{what}: expected KEY=VALUE, got {item!r}")
        try:
            out[key] = parse_yaml(value, key=f"{what} {key}")
        except ConfigError as exc:
            if "refused:" in str(exc):  # depth, aliases, integer range: not just a string
                raise _user_error(str(exc)) from None
            out[key] = value
    return out


# --------------------------------------------------------------------------------------------------
# run / status
# --------------------------------------------------------------------------------------------------


def cmd_run(args) -> int:
    import logging

    from ssgmt_rt.service.daemon import Daemon

    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING,
        format="%(asctime)s %(name)s %(levelname)s: %(message)s",
        stream=sys.stderr,
    )
    config, path = _config(args)
    if args.runtime_dir:
        config.setdefault("daemon", {})
        config["daemon"] = {**(config["daemon"] or {}), "runtime_dir": args.runtime_dir}
    return Daemon.from_config(config, config_path=str(path), auto_models=_auto_models).run()


def _auto_models(*args, **kw):
    """daemon.models: auto: the simulated rig's cached calibration of `ssgmt simulate`."""
    from ssgmt_rt.experiments.simulate import auto_calibration  # over a second: only when needed

    return auto_calibration(*args, **kw)


def _wait_row(loop: dict) -> str:
    """How the loop waits, as configured (a priority that was not permitted shows among the warnings)."""
    policy, prio = loop.get("wait_policy", "?"), loop.get("priority", 0)
    return f"{policy}, " + (f"SCHED_FIFO {prio}" if prio else "normal scheduling")


def _status_table(st: dict) -> str:
    loop = st["loop"]
    late, comp = loop["late_us"], loop["compute_us"]
    frac = 100.0 * loop.get("miss_fraction", 0.0)
    last = loop.get("last_miss_t_s")
    tel = st.get("telemetry", {})
    d = st.get("daemon", {})
    rows = [
        ("state", f"{st['state']} ({st['mode']}) - {st.get('activity', '')}"),
        ("fault", st.get("fault") or "-"),
        ("output", f"{'on' if st.get('output_on') else 'off'}, {st.get('current_a', math.nan):.4f} A"),
        ("desired", "-" if st.get("desired_um") is None else f"{st['desired_um']:.3f} um"),
        ("sensed", "-" if st.get("sensed_um") is None else f"{st['sensed_um']:.3f} um"),
        (
            "loop",
            f"{loop['rate_hz']:g} Hz, {loop['ticks']} ticks, {loop['overruns']} overruns "
            f"({frac:.3f} %)"
            + (f", last at t={last:.3f} s" if last is not None else "")
            + ("" if loop.get("running", True) else "  NOT RUNNING"),
        ),
        ("wait", _wait_row(loop)),
        ("late", f"p50 {late['p50']:.1f} us  p99 {late['p99']:.1f} us  max {late['max']:.1f} us"),
        ("compute", f"p50 {comp['p50']:.1f} us  p99 {comp['p99']:.1f} us  max {comp['max']:.1f} us"),
        (
            "telemetry",
            f"{tel.get('frames_sent', 0)} frames, {tel.get('ticks_dropped', 0)} ticks "
            f"dropped, {tel.get('batch_ticks', 0)} ticks/frame",
        ),
        (
            "rig",
            f"{st.get('rig', {}).get('name', '?')}"
            + (" (simulated)" if st.get("rig", {}).get("simulated") else ""),
        ),
        ("daemon", f"pid {d.get('pid')}, up {d.get('uptime_s', 0):.1f} s, protocol {d.get('protocol')}"),
        ("commands", d.get("command_endpoint", "")),
        ("telemetry", d.get("telemetry_endpoint", "")),
    ]
    for w in loop.get("warnings", []):
        rows.append(("warning", w))
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"{k:<{width}}  {v}" for k, v in rows)


def cmd_status(args) -> int:
    st = _call(args, "status")
    if args.json:
        print(json.dumps(st, indent=2, sort_keys=True, default=str))
    else:
        print(_status_table(st))
    return 0


def _simple(name: str):
    def run(args) -> int:
        return _print_result(args, _call(args, name))

    return run


def cmd_setpoint(args) -> int:
    return _print_result(args, _call(args, "setpoint", um=args.um))


def cmd_track(args) -> int:
    spec: dict[str, Any] = {"kind": args.kind, **_parse_kv(args.values, "track")}
    if args.file and args.kind != "samples":
        from ssgmt_rt.control.angle_kinds import ANGLE_KINDS  # (the daemon's commands load no control core)

        if args.kind in ANGLE_KINDS:
            return _track_angle_file(args, spec)
    if args.file:
        if args.kind != "samples":
            raise _user_error("track: --file goes with the 'samples' kind or an angle-indexed kind")
        from ssgmt_rt.control.trajectory import trajectory_from_config

        try:  # read and check the file here; upload the samples (the daemon reads no client files)
            traj = trajectory_from_config({"kind": "samples", "file": args.file}, "track")
        except ConfigError as exc:
            raise _user_error(str(exc).replace("track.file:", "track --file:", 1)) from None
        spec["t_s"], spec["d_um"] = traj.t.astype("<f8").tobytes(), traj.d.astype("<f8").tobytes()
        _check_request_size(args, "track", {"trajectory": spec}, f"track --file {args.file}")
    extra = {} if args.start_at is None else {"start_at": args.start_at}
    return _print_result(args, _call(args, "track", trajectory=spec, **extra))


def _track_angle_file(args, spec: dict) -> int:
    """``track profile|profile_table|surface --file F.yaml``: the file's keys (the command line's
    over them), checked here, sent as the trajectory (the daemon reads no client files)."""
    from ssgmt_rt.control.trajectory import trajectory_from_config

    try:
        data = read_yaml(Path(args.file))
        if not isinstance(data, dict):
            raise ConfigError("track --file", f"{args.file} must hold a mapping of the {args.kind} keys")
        spec = {**{k: v for k, v in data.items() if k != "kind"}, **spec}
        trajectory_from_config(spec, "track")
    except ConfigError as exc:
        raise _user_error(str(exc)) from None
    _check_request_size(args, "track", {"trajectory": spec}, f"track --file {args.file}")
    extra = {} if args.start_at is None else {"start_at": args.start_at}
    return _print_result(args, _call(args, "track", trajectory=spec, **extra))


def start_time(text: str) -> float:
    """An argparse type for ``--start-at``: Unix time in s, an ISO 8601 time with its zone
    (2030-01-01T12:00:00.5+00:00), or ``+S`` seconds from now; the Unix time."""
    import argparse
    from datetime import datetime

    try:
        if text.startswith("+"):
            v = time.time() + float(text[1:])
        else:
            try:
                v = float(text)
            except ValueError:
                t = datetime.fromisoformat(text)
                if t.tzinfo is None:
                    raise argparse.ArgumentTypeError(f"{text[:40]!r}: give the time zone (e.g. +00:00)")
                v = t.timestamp()
    except (ValueError, OverflowError):
        raise argparse.ArgumentTypeError(
            f"expected Unix seconds, an ISO 8601 time or +SECONDS, got {text[:40]!r}"
        ) from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"must be finite, got {text[:40]!r}")
    return v


def _check_request_size(args, cmd: str, kw: dict, what: str) -> None:
    """Refuse here a request above the configured daemon.max_request_bytes: the daemon would
    refuse it (or, above 4x, ZeroMQ would drop the connection and no reply would come)."""
    from ssgmt_rt.config import load_section
    from ssgmt_rt.service.settings import DaemonConfig
    from ssgmt_rt.service.protocol import encode_request

    config, path = _config(args)
    limit = load_section(DaemonConfig, config.get("daemon"), "daemon").max_request_bytes
    size = len(encode_request(cmd, kw, 0))
    if size > limit:
        raise _user_error(
            f"{what}: the request would be {size} bytes, above daemon.max_request_bytes = {limit} of {path}"
        )


def cmd_save_models(args) -> int:
    return _print_result(args, _call(args, "save_models", **({"path": args.path} if args.path else {})))


def cmd_load_models(args) -> int:
    return _print_result(args, _call(args, "load_models", path=args.path))


def cmd_mode(args) -> int:
    return _print_result(args, _call(args, "mode", name=args.name))


def cmd_params(args) -> int:
    if args.values:
        result = _call(args, "set_params", params=_parse_kv(args.values, "params"))
    else:
        result = _call(args, "get_params")
    if args.json or not isinstance(result, dict):
        print(json.dumps(result, indent=2, sort_keys=True, default=str))
        return 0
    for section, values in result.items():
        if isinstance(values, dict):
            for k, v in values.items():
                if isinstance(v, dict):
                    for kk, vv in v.items():
                        print(f"{section}.{k}.{kk} = {_fmt(vv)}")
                else:
                    print(f"{section}.{k} = {_fmt(v)}")
        else:
            print(f"{section} = {_fmt(values)}")
    return 0


# --------------------------------------------------------------------------------------------------
# telemetry / plot
# --------------------------------------------------------------------------------------------------

TABLE_COLS = (
    ("t_s", "t s", "{:9.3f}"),
    ("state", "state", "{:>10}"),
    ("mode", "mode", "{:>15}"),
    ("desired_um", "desired", "{:8.3f}"),
    ("sensed_um", "sensed", "{:8.3f}"),
    ("reference_um", "ref", "{:8.3f}"),
    ("error_um", "error", "{:8.3f}"),
    ("current_a", "I A", "{:7.4f}"),
    ("lockin_r_v", "R V", "{:7.4f}"),
    ("temperature_c", "T C", "{:6.2f}"),
    ("late_us", "late us", "{:7.1f}"),
)


MAX_SAMPLES_UPLOAD_BYTES = 64 << 20  # a `track --file` of (t_s, d_um) rows
MAX_KEY_FILE_BYTES = 64 << 10  # a CurveZMQ certificate is ~300 B


def _table_header() -> str:
    return " ".join(f"{h:>{len(f.format(0))}}" for _, h, f in TABLE_COLS)


def _table_row(row: dict, enums: dict) -> str:
    vals = []
    for key, _, f in TABLE_COLS:
        v = row[key]
        if key in ("state", "mode"):
            names = enums.get(key, [])
            v = names[int(v)] if int(v) < len(names) else str(int(v))
        vals.append(f.format(v))
    return " ".join(vals)


def record_telemetry(
    sub,
    *,
    duration_s: float | None = None,
    count: int | None = None,
    on_row=None,
    every: int = 1,
    idle_timeout_s: float = 5.0,
) -> dict:
    """Collect state frames into arrays until ``duration_s`` (loop time) or ``count`` ticks."""
    chunks: dict[str, list[np.ndarray]] = {}
    enums: dict[str, list[str]] = {}
    n_total = 0
    t_start = None
    frames = 0
    while True:
        msg = sub.next(idle_timeout_s)
        if msg is None:
            raise _user_error(f"telemetry: no state frame within {idle_timeout_s:g} s (is the loop running?)")
        if msg["topic"] != "state":
            continue
        frames += 1
        cols = msg["cols"]
        enums = msg.get("enums", enums)
        n = msg["n"]
        take = n
        if count is not None:
            take = min(n, count - n_total)
        if t_start is None and n:
            t_start = float(cols["t_s"][0])
        if duration_s is not None and n:
            t = cols["t_s"][:take]
            # t_s = tick x period: the end tick itself is excluded whatever the float rounding
            take = int(np.searchsorted(t, t_start + duration_s - 1e-9, side="left"))
        for k, v in cols.items():
            chunks.setdefault(k, []).append(np.array(v[:take]))
        if on_row is not None:
            for i in range(take):
                if (n_total + i) % every == 0:
                    on_row({k: v[i] for k, v in cols.items()}, enums)
        n_total += take
        if (count is not None and n_total >= count) or (duration_s is not None and take < n):
            break
    data = {k: np.concatenate(v) if v else np.empty(0) for k, v in chunks.items()}
    return {
        "data": data,
        "enums": enums,
        "ticks": n_total,
        "frames": frames,
        "gaps": sub.gaps,
        "lost_ticks": sub.lost_ticks,
    }


def cmd_telemetry(args) -> int:
    from ssgmt_rt.service.client import DaemonUnavailable

    if args.record and args.duration is None and args.count is None:
        raise _user_error("telemetry --record needs --duration S or --count N")
    try:
        with _client(args) as c:
            with c.subscribe(["state"]) as sub:
                table = not args.record or args.show
                if table:
                    print(_table_header())
                on_row = (lambda row, enums: print(_table_row(row, enums), flush=True)) if table else None
                every = args.every or 100
                rec = record_telemetry(
                    sub, duration_s=args.duration, count=args.count, on_row=on_row, every=every
                )
    except DaemonUnavailable as exc:
        raise _user_error(str(exc)) from None
    if args.record:
        save_recording(args.record, rec["data"], rec["enums"])
    summary = {
        "ticks": rec["ticks"],
        "frames": rec["frames"],
        "gaps": rec["gaps"],
        "lost_ticks": rec["lost_ticks"],
        "file": args.record,
    }
    print("telemetry: " + "  ".join(f"{k}={v}" for k, v in summary.items()), file=sys.stderr)
    return 0


def cmd_plot(args) -> int:
    if Path(args.file).suffix == ".h5":  # a run file of the archive (ssgmt runs)
        from ssgmt_rt.cli.archive import plot_data

        data = plot_data(Path(args.file))
        missing = [k for k in ("t_s", "desired_um") if k not in data]
    else:
        data, _ = load_recording(args.file)
        missing = [k for k in ("t_s", "desired_um", "late_us") if k not in data]
    if missing:
        raise _user_error(
            f"plot: {args.file} lacks column {missing[0]!r} (record it with `ssgmt telemetry --record`)"
        )
    out = args.out or str(Path(args.file).with_suffix(".png"))
    print(plot_recording(data, out, title=Path(args.file).name))
    return 0


# --------------------------------------------------------------------------------------------------
# demo
# --------------------------------------------------------------------------------------------------


def stop_daemon_process(proc: subprocess.Popen, timeout_s: float = 30.0) -> int | None:
    """SIGTERM a daemon process still running (it ramps to safe and exits 0), SIGKILL it if it has
    not exited within ``timeout_s``; returns its exit status."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)
    return proc.returncode


def start_daemon_process(
    config: dict, workdir: Path, *, env: dict | None = None, config_path: Path | None = None
) -> tuple[subprocess.Popen, Path]:
    """Write ``config`` (with a private runtime directory) and start ``ssgmt run`` on it."""
    config = dict(config)
    daemon = dict(config.get("daemon") or {})
    if not daemon.get("runtime_dir"):
        daemon["runtime_dir"] = str(workdir / "run")
    if not daemon.get("state_dir"):
        daemon["state_dir"] = str(workdir / "state")  # saved models stay with this run
    if daemon.get("models") and daemon["models"] != "auto" and config_path is not None:
        p = Path(daemon["models"]).expanduser()
        if not p.is_absolute():
            daemon["models"] = str((config_path.parent / p).resolve())
    config["daemon"] = daemon
    path = workdir / "daemon.yaml"
    path.write_text(yaml.safe_dump(config, sort_keys=False))
    log = open(workdir / "daemon.log", "w")
    proc = subprocess.Popen(
        [sys.executable, "-m", "ssgmt_rt", "run", "--config", str(path)],
        stdout=log,
        stderr=subprocess.STDOUT,
        env=env,
    )
    return proc, path


def wait_ready(client, proc: subprocess.Popen, timeout_s: float = 60.0) -> dict:
    from ssgmt_rt.service.client import DaemonUnavailable

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise _user_error(f"the daemon exited with status {proc.returncode} before it was ready")
        try:
            st = client.call("status", timeout_s=1.0)
            if st["loop"]["ticks"] > 0:
                return st
        except DaemonUnavailable:
            time.sleep(0.1)
    raise _user_error(f"the daemon was not ready within {timeout_s:g} s")


def _wait_state(client, state: str, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if client.status()["state"] == state:
            return
        time.sleep(0.05)
    raise _user_error(f"the daemon did not reach state {state!r} within {timeout_s:g} s")


def ensure_sim_calibration(config: dict, path: Path, who: str = "demo") -> dict:
    """With ``daemon.models: auto`` (the default) make (or find) the cached calibration here, with
    progress on the terminal, and return the config with that file as ``daemon.models``, so the
    daemon loads exactly it."""
    from ssgmt_rt.config import load_section
    from ssgmt_rt.service.settings import DaemonConfig

    dcfg = load_section(DaemonConfig, config.get("daemon"), "daemon")
    if dcfg.models != "auto" or dcfg.controller_factory:
        return config
    if (config.get("rig") or {}).get("driver") != "sim":
        raise _user_error(f"{who}: models 'auto' needs the simulated rig (rig.driver: sim)")
    from ssgmt_rt.experiments.simulate import auto_calibration

    rig = config.get("rig") or {}
    last = [""]

    def progress(what: str, frac: float) -> None:
        if what != last[0] or frac >= 1.0:
            print(
                f"\r{who}: calibrating the simulated rig (once; cached): {what} {100 * frac:3.0f} %   ",
                end="",
                file=sys.stderr,
                flush=True,
            )
            last[0] = what

    t0 = time.monotonic()
    _, cal_path, cached = auto_calibration(
        config,
        path,
        seed=int(rig.get("seed", 1)),
        variation=float(rig.get("variation", 0.0)),
        progress=progress,
    )
    if not cached:
        print(f"\n{who}: calibrated in {time.monotonic() - t0:.0f} s -> {cal_path}", file=sys.stderr)
    return {**config, "daemon": {**(config.get("daemon") or {}), "models": str(cal_path)}}


def _once_more_after_a_stall(c, run):
    """``run()``, and once more if it failed because the daemon latched ``loop.deadline_misses``:
    a host that stalls the process for ``loop.max_consecutive_misses`` periods (a shared VM does,
    now and then) makes the loop go safe; that is the machine, not the demo, so say so, ``reset``
    and run it again. Any other failure, or a second stall, is raised."""
    from ssgmt_rt.cli import UserError
    from ssgmt_rt.service.client import DaemonError

    for attempt in (1, 2):
        try:
            return run()
        except (DaemonError, UserError):
            st = c.status()
            cause = str(st.get("fault") or "")
            if attempt == 2 or st["state"] != "fault" or not cause.startswith("loop.deadline_misses"):
                raise
            print(
                f"demo: the machine stalled the loop ({cause}); the output went safe. "
                f"Resetting and running the demo once more",
                file=sys.stderr,
            )
            c.reset()
            _wait_state(c, "idle", 10.0)


def _demo_run(c, args, traj: dict) -> tuple[dict, dict]:
    """One go of the demo on a ready daemon: arm, track, record the telemetry, stop, disarm."""
    c.mode(args.mode)
    c.arm()
    time.sleep(args.settle)
    with c.subscribe(["state"]) as sub:
        time.sleep(0.2)
        res = c.track(traj, label=f"demo sine {args.frequency:g} Hz")
        print(
            f"demo: tracking {args.amplitude:g} um at {args.frequency:g} Hz on "
            f"{args.offset:g} um in {args.mode} mode for {args.duration:g} s",
            file=sys.stderr,
        )
        rec = record_telemetry(sub, duration_s=args.duration + res["starts_at_s"] - 0.0)
    c.stop()
    _wait_state(c, "armed", 10.0)
    c.disarm()
    _wait_state(c, "idle", 10.0)
    return res, rec


def cmd_demo(args) -> int:
    from ssgmt_rt.service.client import Client, DaemonError
    from ssgmt_rt.experiments.metrics import tracking_metrics

    config, path = _config(args)
    config = ensure_sim_calibration(config, path)
    workdir = Path(tempfile.mkdtemp(prefix="ssgmt-demo-"))
    traj = {
        "kind": "sine",
        "amplitude_um": args.amplitude,
        "frequency_hz": args.frequency,
        "offset_um": args.offset,
    }
    print(f"demo: starting the daemon on the simulated rig ({workdir}/daemon.log)", file=sys.stderr)
    proc, cfg_path = start_daemon_process(config, workdir, config_path=path)
    cmd_ep = tel_ep = None
    try:
        from ssgmt_rt.service.settings import DaemonConfig, endpoints
        from ssgmt_rt.config import load_section

        cmd_ep, tel_ep = endpoints(load_section(DaemonConfig, read_yaml(cfg_path).get("daemon"), "daemon"))
        with Client(cmd_ep, tel_ep, timeout_s=10.0) as c:
            wait_ready(c, proc)
            res, rec = _once_more_after_a_stall(c, lambda: _demo_run(c, args, traj))
            final = c.status()
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(30)
    except DaemonError as exc:
        raise _user_error(f"demo: {exc.code}: {exc.message}") from None
    finally:
        stop_daemon_process(proc, 15.0)
    data = rec["data"]
    t = data["t_s"]
    t_track = res["starts_at_s"]
    win = (
        (t >= t_track + args.score_after)
        & np.isfinite(data["desired_um"])
        & np.isfinite(data["reference_um"])
    )
    if win.sum() < 10:
        raise _user_error("demo: too few scored ticks (was the tracking window shorter than score_after?)")
    m = tracking_metrics(data["desired_um"][win], data["reference_um"][win])
    ms = tracking_metrics(data["reference_um"][win], data["sensed_um"][win])
    loop = final["loop"]
    report = {
        "trajectory": traj,
        "mode": args.mode,
        "scored_s": float(win.sum() * (t[1] - t[0])),
        "tracking_vs_laser": m,
        "sensed_vs_laser_rms_um": ms["rms_um"],
        "telemetry": {"ticks": rec["ticks"], "gaps": rec["gaps"], "lost_ticks": rec["lost_ticks"]},
        "loop": {k: loop[k] for k in ("rate_hz", "ticks", "overruns", "late_us", "compute_us")},
        "daemon_exit": rc,
    }
    if args.record:
        save_recording(args.record, data, rec["enums"])
    if args.json:
        print(json.dumps(report, indent=2, default=float))
    else:
        print(
            f"sine {args.amplitude:g} um {args.frequency:g} Hz on {args.offset:g} um, {args.mode}, "
            f"scored after {args.score_after:g} s of tracking ({report['scored_s']:.1f} s):"
        )
        print(
            f"  tracking error vs laser: RMS {m['rms_um']:.3f} um, RRMS {m['rrms_pct']:.2f} %, "
            f"NRMSE_pp {m['nrmse_pp_pct']:.2f} %, max {m['max_abs_err_um']:.3f} um"
        )
        print(f"  self-sensing vs laser:   RMS {ms['rms_um']:.3f} um")
        print(f"  telemetry: {rec['ticks']} ticks, {rec['gaps']} gaps, {rec['lost_ticks']} lost")
        print(
            f"  loop: {loop['rate_hz']:g} Hz, {loop['ticks']} ticks, {loop['overruns']} overruns, "
            f"late p99 {loop['late_us']['p99']:.1f} us, compute p99 {loop['compute_us']['p99']:.1f} us"
        )
        print(f"  daemon stopped (SIGTERM), exit status {rc}")
    return 0 if rc == 0 else 1


# --------------------------------------------------------------------------------------------------


def secret_key_file(text: str) -> str:
    """An argparse type for ``--key``: a regular file holding a CurveZMQ secret key (a public key
    given by mistake is named as such, not taken for a secret with loose permissions)."""
    import argparse
    import re

    from ssgmt_rt.cli import input_file
    from ssgmt_rt.config import read_file_bytes

    input_file(MAX_KEY_FILE_BYTES)(text)
    try:
        raw = read_file_bytes(Path(text).expanduser(), "--key", MAX_KEY_FILE_BYTES)
    except ConfigError as exc:
        raise argparse.ArgumentTypeError(exc.reason) from None
    if not re.search(rb"^\s*secret-key\s*=", raw, re.MULTILINE):
        hint = (
            " it is a public key: give the pair's NAME.key_secret"
            if re.search(rb"^\s*public-key\s*=", raw, re.MULTILINE)
            else " not a CurveZMQ certificate (ssgmt keys generate NAME writes NAME.key_secret)"
        )
        raise argparse.ArgumentTypeError(f"{text}: no secret key in it;{hint}")
    return text


def register(subparsers, parent) -> None:
    """Kept as one function: the argument table of the daemon's commands, one block per command."""
    from ssgmt_rt.cli import input_file, number, output_file

    seconds = number(0, 86400, lo_open=True)
    count = number(1, 10**9, integer=True)
    p = subparsers.add_parser("run", parents=[parent], help="run the daemon in the foreground")
    p.add_argument("--runtime-dir", default=None, help="directory of the IPC sockets")
    p.add_argument("-v", "--verbose", action="store_true", help="log at INFO level")
    p.set_defaults(func=cmd_run)

    def client_parser(name: str, help_: str, func) -> argparse.ArgumentParser:
        sp = subparsers.add_parser(name, parents=[parent], help=help_)
        sp.add_argument("--json", action="store_true", help="print the reply as JSON")
        sp.add_argument(
            "--timeout",
            type=number(0, 3600, lo_open=True),
            default=5.0,
            help="seconds to wait for the daemon (at most 3600)",
        )
        sp.add_argument(
            "--key",
            default=None,
            metavar="FILE",
            type=secret_key_file,
            help="CurveZMQ key pair of this client (NAME.key_secret) for TCP endpoints "
            "(default: security.client_key of the configuration)",
        )
        sp.set_defaults(func=func)
        return sp

    client_parser("status", "state, mode, loop timing and telemetry of the running daemon", cmd_status)
    client_parser("arm", "idle -> armed: amplifier on, hold the bias point", _simple("arm"))
    client_parser("disarm", "armed/running -> idle: ramp to safe, amplifier off", _simple("disarm"))
    client_parser("reset", "fault -> idle, once the cause is gone", _simple("reset"))
    sp = client_parser("setpoint", "move to a displacement (um), slew-limited", cmd_setpoint)
    sp.add_argument("um", type=number(), help="desired displacement in um")
    sp = client_parser(
        "track",
        "follow a trajectory: KIND key=value ... (e.g. sine amplitude_um=20 frequency_hz=3 offset_um=40)",
        cmd_track,
    )
    sp.add_argument(
        "kind",
        help="hold, step, staircase, ramp, sine, sweep, triangle, multisine, samples; with the spindle: "
        "profile, profile_table, surface",
    )
    sp.add_argument("values", nargs="*", metavar="KEY=VALUE")
    sp.add_argument(
        "--file",
        default=None,
        type=input_file(MAX_SAMPLES_UPLOAD_BYTES),
        help="samples: a .csv/.txt/.npy of (t_s, d_um), uploaded; profile, profile_table, surface: "
        "a YAML file of the kind's keys (key=value on the command line over them)",
    )
    sp.add_argument(
        "--start-at",
        type=start_time,
        default=None,
        metavar="TIME",
        help="the trajectory's time 0 at this wall-clock time (Unix s, ISO 8601 with zone, "
        "or +S from now); the move onto it is made first. Clocks: docs/FLEET.md",
    )
    client_parser("stop", "running -> armed: back to the rest point, hold the bias", _simple("stop"))
    sp = client_parser("mode", "open_loop, feedforward, hybrid or hybrid_feedback", cmd_mode)
    sp.add_argument("name")
    sp = client_parser("params", "show the parameters, or set KEY=VALUE ...", cmd_params)
    sp.add_argument("values", nargs="*", metavar="KEY=VALUE")
    sp = client_parser(
        "save-models",
        "save the controller's models (with the adapted G) atomically; "
        "the daemon starts from them after a restart",
        cmd_save_models,
    )
    sp.add_argument(
        "path",
        nargs="?",
        default=None,
        help="a file on the daemon's machine; relative: in daemon.state_dir; its directory "
        "must exist; only a parameter file is replaced (default: "
        "<daemon.state_dir>/models.npz)",
    )
    sp = client_parser(
        "load-models", "swap in the models of a parameter file (idle or armed)", cmd_load_models
    )
    sp.add_argument("path", help="a parameter file on the daemon's machine")
    sp = client_parser("telemetry", "tail the per-tick state as a table, or record it", cmd_telemetry)
    sp.add_argument("--count", type=count, default=None, help="stop after N ticks")
    sp.add_argument("--duration", type=seconds, default=None, help="stop after S seconds of loop time")
    sp.add_argument(
        "--record",
        default=None,
        metavar="FILE",
        type=output_file((".csv", ".npz")),
        help="write the ticks to FILE (.csv or .npz)",
    )
    sp.add_argument("--every", type=count, default=None, help="print every Nth tick (default 100)")
    sp.add_argument("--show", action="store_true", help="print the table also while recording")

    p = subparsers.add_parser("plot", parents=[parent], help="a recording to PNG: tracking, error, timing")
    p.add_argument(
        "file",
        type=input_file(MAX_RECORDING_BYTES),
        help="a recording of `ssgmt telemetry --record` (.csv or .npz) or a run file (.h5)",
    )
    p.add_argument("--out", default=None, type=output_file(), help="PNG path (default: beside the recording)")
    p.set_defaults(func=cmd_plot)

    p = subparsers.add_parser(
        "demo",
        parents=[parent],
        help="start the daemon on the simulated rig, track the paper's 3 Hz sine, "
        "print the tracking figures, stop it",
    )
    p.add_argument(
        "--duration", type=number(0, 3600, lo_open=True), default=8.0, help="seconds of tracking (default 8)"
    )
    p.add_argument(
        "--score-after", type=number(0, 3600), default=3.0, help="seconds before scoring (default 3)"
    )
    p.add_argument("--settle", type=number(0, 60), default=0.5, help="seconds armed before tracking")
    p.add_argument("--amplitude", type=number(), default=20.0)
    p.add_argument("--frequency", type=number(0, 10000, lo_open=True), default=3.0)
    p.add_argument("--offset", type=number(), default=40.0)
    p.add_argument("--mode", default="hybrid")
    p.add_argument(
        "--record",
        default=None,
        metavar="FILE",
        type=output_file((".csv", ".npz")),
        help="also save the telemetry (.csv/.npz)",
    )
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_demo)
