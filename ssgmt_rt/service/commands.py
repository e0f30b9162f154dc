"""The daemon's commands: a table of name → handler, one per command of ``protocol.COMMANDS``.

A handler is called as ``handler(daemon, **args)`` with the arguments ``protocol.check_args`` has
checked against ``COMMANDS`` (so its keyword parameters are that command's arguments), in the main
thread; what changes the loop goes through ``Daemon._submit`` (applied at the start of a tick).
"""

from __future__ import annotations

import logging
import os
import re
import time
from typing import TYPE_CHECKING, Any, Callable, Mapping

import numpy as np

from ssgmt_rt import __version__
from ssgmt_rt.config import ConfigError
from ssgmt_rt.control.trajectory import MAX_SAMPLES, Trajectory, trajectory_from_config
from ssgmt_rt.runtime.supervisor import SupervisorError
from ssgmt_rt.service import models as model_policy
from ssgmt_rt.service.protocol import PROTOCOL_VERSION, ProtocolError, array_arg, check_finite

if TYPE_CHECKING:  # the daemon imports this module
    from ssgmt_rt.service.daemon import Daemon

Handler = Callable[..., Any]  # handler(daemon, **args) -> the reply's result
log = logging.getLogger("ssgmt_rt.service.daemon")

#: the commands still answered while the daemon shuts down
WHILE_STOPPING = frozenset({"ping", "status", "get_params", "shutdown"})

DEBUG_DISABLED = "debug commands are disabled (daemon.allow_debug: false)"


def ping(d: Daemon) -> dict:
    return {
        "pong": True,
        "protocol": PROTOCOL_VERSION,
        "version": __version__,
        "pid": os.getpid(),
        "t_wall": time.time(),
        "axis": d.dcfg.axis,
    }


def status(d: Daemon) -> dict:
    return d.status()


def _transition(name: str) -> Handler:
    """arm, disarm, reset, stop: the supervisor's transition of that name."""

    def handler(d: Daemon) -> Any:
        return d._submit(name)

    handler.__name__ = handler.__qualname__ = name
    return handler


def setpoint(d: Daemon, *, um: float) -> Any:
    return d._submit("setpoint", um=um)


def parse_trajectory(spec: Mapping[str, Any]) -> Trajectory:
    """``track``'s trajectory: samples uploaded as lists or little-endian float64 (never a client
    file), every number finite, then the trajectory's own checks (bad_argument naming the key)."""
    spec = dict(spec)
    if spec.get("kind") == "samples":
        for key in ("t_s", "d_um"):
            if key in spec:
                spec[key] = array_arg(spec[key], f"track: trajectory.{key}", max_n=MAX_SAMPLES, as_array=True)
        if "file" in spec:
            raise ProtocolError(
                "bad_argument", "track: upload the samples (t_s, d_um), the daemon does not read client files"
            )
    elif "file" in spec:  # the angle-indexed kinds: `ssgmt track KIND --file` sends the file's keys
        raise ProtocolError(
            "bad_argument",
            "track: send the profile's keys (ssgmt track KIND --file reads the file), "
            "the daemon does not read client files",
        )
    check_finite({k: v for k, v in spec.items() if not isinstance(v, np.ndarray)}, "track: trajectory")
    try:
        return trajectory_from_config(spec, "trajectory")
    except ConfigError as exc:
        raise ProtocolError("bad_argument", f"track: {exc}") from None


def track(
    d: Daemon, *, trajectory: Mapping[str, Any], label: str | None = None, start_at: float | None = None
) -> Any:
    traj = parse_trajectory(trajectory)
    label = label or f"track {trajectory.get('kind')}"
    if start_at is not None:  # wall clock → loop time, here at the command
        return d._submit("track", trajectory=traj, label=label, start_s=d.loop_time_at(start_at))
    return d._submit("track", trajectory=traj, label=label)


def mode(d: Daemon, *, name: str) -> Any:
    return d._submit("mode", name=name)


def get_params(d: Daemon) -> Any:
    return d.sup.get_params()


def set_params(d: Daemon, *, params: Mapping[str, Any]) -> Any:
    check_finite(params, "set_params: params")
    return d._submit("set_params", params=dict(params))


def _experiment(name: str) -> Handler:
    """identify, calibrate: the supervisor's experiment of that name; it applies the defaults of
    the arguments not given (protocol.COMMAND_DOCS), so only those given are passed on."""

    def handler(d: Daemon, **settings: Any) -> Any:
        return d._submit(name, **settings)

    handler.__name__ = handler.__qualname__ = name
    return handler


def save_models(d: Daemon, *, path: str | None = None) -> dict:
    """The controller's models with the adapted Ĝ, written atomically with a checksum; by default
    to the saved-models file the daemon starts from."""
    models = model_policy.models_to_save(d.sup.controller, d._submit, d.models_info)
    target = model_policy.save_target(d.dcfg, d.base_dir, path)
    out, sha = model_policy.write_models(models, target)
    d.publisher.post_event("models", {"status": "saved", "path": str(out), "sha256": sha})
    return {"path": str(out), "sha256": sha, "default": not path}


def load_models(d: Daemon, *, path: str) -> dict:
    """A new controller from the file (read and built here, off the loop), swapped in between ticks."""
    new, models, sha = model_policy.controller_from_file(
        path, d.dcfg.max_models_bytes, d.sup.controller, d.rig.capabilities(), d.loop.period_s
    )
    result = d._submit("load_models", controller=new)
    d.controller = new
    model_policy.note_loaded(d.models_info, models, sha, path)
    d.publisher.post_event("models", {"status": "loaded", "path": str(path), "sha256": sha})
    return {**result, "path": str(path), "sha256": sha}


def shutdown(d: Daemon) -> dict:
    d.request_shutdown("shutdown command")
    return {"state": "stopping"}


REPORT_SOURCE = re.compile(r"[a-z][a-z0-9_-]{0,31}")
REPORTS_PER_MINUTE = 10


def report(d: Daemon, *, source: str, message: str) -> dict:
    """A companion process's warning (the recorder's "recording stopped") into the event log, so
    that the operator sees it where the daemon's own warnings are; bounded in length and rate."""
    if not REPORT_SOURCE.fullmatch(source):
        raise ProtocolError(
            "bad_argument", f"report: source must match {REPORT_SOURCE.pattern}, got {source[:40]!r}"
        )
    now = time.monotonic()
    sent = [t for t in getattr(d, "_reports", []) if now - t < 60.0]
    if len(sent) >= REPORTS_PER_MINUTE:
        d._reports_dropped = getattr(d, "_reports_dropped", 0) + 1
        return {"posted": False, "dropped": d._reports_dropped}
    d._reports = [*sent, now]
    text = " ".join(message.split())[:300]
    log.warning("%s reports: %s", source, text)
    d.publisher.post_event("warning", {"message": f"{source}: {text}", "source": source})
    return {"posted": True}


def debug_stall(d: Daemon, *, seconds: float) -> Any:
    """Test-only (daemon.allow_debug): the loop's thread sleeps ``seconds``."""
    if not d.dcfg.allow_debug:
        raise ProtocolError("not_supported", DEBUG_DISABLED)
    if not (0 < seconds <= 60):
        raise ProtocolError("out_of_range", f"debug_stall: seconds must be in (0, 60], got {seconds}")
    return d._submit("debug_stall", seconds=float(seconds))


def debug_fault(d: Daemon, *, fault: Mapping[str, Any]) -> dict:
    """Test-only (daemon.allow_debug): play a fault entry (drivers.injection) from the next tick."""
    if d.debug_rig is None:
        raise ProtocolError("not_supported", DEBUG_DISABLED)
    check_finite(fault, "debug_fault: fault")
    entry = dict(fault)
    delay = entry.pop("delay_s", 0.0)
    if isinstance(delay, bool) or not isinstance(delay, (int, float)) or not 0 <= delay <= 60:
        raise ProtocolError(
            "bad_argument", f"debug_fault: fault.delay_s must be a number in [0, 60], got {delay!r}"
        )
    if "t_s" in entry:
        raise ProtocolError("bad_argument", "debug_fault: give delay_s (from the next tick), not t_s")
    from drivers.injection import parse_fault  # a test-only command: its ~50 ms import only here

    parse_fault({**entry, "t_s": 0.0}, "fault")  # ConfigError naming the key → bad_argument
    debug_rig = d.debug_rig

    def inject():  # the loop's thread, between ticks
        return debug_rig.inject(entry, tick=d.loop.tick_index + 1, supervisor=d.sup, delay_s=float(delay))

    try:
        result = d._submit("snapshot", fn=inject)
    except SupervisorError as exc:
        raise ProtocolError("bad_argument", f"debug_fault: {exc}") from None
    d.publisher.post_event("debug_fault", dict(result))
    return result


#: name → handler; the same names as protocol.COMMANDS (docs/PROTOCOL.md's command tables)
COMMAND_HANDLERS: dict[str, Handler] = {
    "ping": ping,
    "status": status,
    "arm": _transition("arm"),
    "disarm": _transition("disarm"),
    "reset": _transition("reset"),
    "setpoint": setpoint,
    "track": track,
    "stop": _transition("stop"),
    "mode": mode,
    "get_params": get_params,
    "set_params": set_params,
    "identify": _experiment("identify"),
    "calibrate": _experiment("calibrate"),
    "save_models": save_models,
    "load_models": load_models,
    "shutdown": shutdown,
    "report": report,
    "debug_stall": debug_stall,
    "debug_fault": debug_fault,
}


def dispatch(d: Daemon, cmd: str, args: Mapping[str, Any]) -> Any:
    """The result of command ``cmd`` (its ``args`` checked by ``protocol.check_args``)."""
    if d.shutdown_started is not None and cmd not in WHILE_STOPPING:
        raise ProtocolError("illegal_state", f"{cmd}: the daemon is shutting down")
    handler = COMMAND_HANDLERS.get(cmd)
    if handler is None:
        raise ProtocolError("not_supported", f"{cmd}: not implemented")
    return handler(d, **args)
