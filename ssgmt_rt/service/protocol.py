"""The wire protocol of the daemon (version 1): msgpack over ZeroMQ.

This module is pure: encoding, decoding, argument checking; no sockets. The request/reply and
telemetry formats are written down in docs/PROTOCOL.md, whose tables are generated from here.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any, Mapping

import msgpack

try:  # the state frame's payload in C (setup.py; ssgmt_rt/service/_wire.c), else numpy and msgpack
    from ssgmt_rt.service import _wire
except ImportError:
    _wire = None
import numpy as np

PROTOCOL_VERSION = 1
# Cost bounds of a request, checked before it is decoded (daemon.max_request_bytes and
# daemon.max_request_items override the first two). The largest legitimate request, a samples
# trajectory at its count bound sent as float64 bins, is ~3.2 MB.
MAX_REQUEST_BYTES = 4 * 1024 * 1024
MAX_REQUEST_ITEMS = 16384  # msgpack values in one request (bins and strings count one)
MAX_REQUEST_DEPTH = 32  # nesting of maps and arrays
MAX_ID_CHARS = 256  # a string id
MAX_ENVELOPE_FRAMES = 8  # the frames before the request (the ROUTER's identity included)
MAX_ENVELOPE_FRAME_BYTES = 255  # each of them (ZeroMQ's own routing-id limit)

TOPICS = ("state", "stats", "event", "model")

# column name → dtype (little-endian); the order is the order of the columns in a frame
STATE_COLUMNS: tuple[tuple[str, str], ...] = (
    ("tick", "<i8"),
    ("t_s", "<f8"),  # loop time
    ("desired_um", "<f8"),
    ("sensed_um", "<f8"),  # self-sensing estimate (the controller's)
    ("reference_um", "<f8"),  # reference sensor (laser) in the models' tared coordinate, else NaN
    ("error_um", "<f8"),  # desired - sensed
    ("current_a", "<f8"),  # current command written to the rig
    ("current_meas_a", "<f8"),  # amplifier current monitor
    ("lockin_r_v", "<f8"),
    ("lockin_theta_rad", "<f8"),
    ("temperature_c", "<f8"),
    ("force_n", "<f8"),
    ("spindle_angle_rad", "<f8"),  # the spindle encoder's angle from the index, NaN without a spindle
    ("late_us", "<f4"),  # wake-up lateness of the tick
    ("compute_us", "<f4"),  # read + control + write
    ("flags", "<u4"),  # drivers.interface.Flag bits of the sample
    ("state", "u1"),  # code into enums["state"]
    ("mode", "u1"),  # code into enums["mode"]
)

#: error code → what it means (docs/PROTOCOL.md's table of error codes is generated from this)
ERROR_CODES = {
    "bad_request": "the frame is not a valid request: not msgpack, not a map, `cmd` not a string, "
    "`id` neither an integer, a string nor null, an unknown field, another version, "
    "too large, too many values, nested too deep, an envelope over its bounds; the "
    "reply carries the id if it could be read",
    "unknown_command": "no such command (the message lists them)",
    "bad_argument": "a missing, unknown or wrongly typed argument, a non-finite number, a bad "
    "trajectory or parameter key (the message names it)",
    "out_of_range": "a value beyond its bound: the stroke, the slew limit, the current window, an "
    "argument's bound (the message names the value and the bound)",
    "illegal_state": "not allowed in the present state; the message names the states that allow it "
    "(and the latched fault)",
    "forbidden": "the client's role does not allow the command (observers: `ping`, `status`, `get_params`)",
    "timeout": "the loop did not take the command within `daemon.command_timeout_s`; nothing was done",
    "not_supported": "this daemon or its controller cannot do it (e.g. debug commands disabled)",
    "io_error": "a file could not be read or written",
    "internal": "an unexpected error in the daemon; it keeps running and logs a traceback",
}


class ProtocolError(Exception):
    """A request that gets an error reply. ``code`` is one of ERROR_CODES."""

    def __init__(self, code: str, message: str):
        assert code in ERROR_CODES, code
        self.code = code
        self.message = message
        super().__init__(f"{code}: {message}")


# --------------------------------------------------------------------------------------------------
# Commands and their arguments
# --------------------------------------------------------------------------------------------------

NUM, INT, STR, MAP, BOOL = "number", "integer", "string", "map", "bool"

# command → {argument: (type, required)}
COMMANDS: dict[str, dict[str, tuple[str, bool]]] = {
    "ping": {},
    "status": {},
    "arm": {},
    "disarm": {},
    "reset": {},
    "setpoint": {"um": (NUM, True)},
    "track": {"trajectory": (MAP, True), "label": (STR, False), "start_at": (NUM, False)},
    "stop": {},
    "mode": {"name": (STR, True)},
    "get_params": {},
    "set_params": {"params": (MAP, True)},
    "identify": {
        "duration_s": (NUM, False),
        "rms_a": (NUM, False),
        "f_lo_hz": (NUM, False),
        "f_hi_hz": (NUM, False),
        "center_a": (NUM, False),
        "seed": (INT, False),
    },
    "calibrate": {
        "duration_s": (NUM, False),
        "low_a": (NUM, False),
        "high_a": (NUM, False),
        "frequency_hz": (NUM, False),
    },
    "save_models": {"path": (STR, False)},  # default: the daemon's saved-models file
    "load_models": {"path": (STR, True)},
    "shutdown": {},
    "report": {"source": (STR, True), "message": (STR, True)},  # a companion process's warning
    # test-only (refused unless the daemon's config says daemon.allow_debug: true)
    "debug_stall": {"seconds": (NUM, True)},
    "debug_fault": {"fault": (MAP, True)},  # a drivers.injection entry, played from the next tick
}


def _type_ok(value: Any, kind: str) -> bool:
    if kind == NUM:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if kind == INT:
        return isinstance(value, int) and not isinstance(value, bool)
    if kind == STR:
        return isinstance(value, str)
    if kind == MAP:
        return isinstance(value, Mapping)
    if kind == BOOL:
        return isinstance(value, bool)
    return True


def check_finite(value: Any, where: str) -> None:
    """Every number anywhere in ``value`` (nested maps/lists) must be finite."""
    if isinstance(value, float):
        if not math.isfinite(value):
            raise ProtocolError("bad_argument", f"{where} must be finite, got {value!r}")
    elif isinstance(value, Mapping):
        for k, v in value.items():
            check_finite(v, f"{where}.{k}")
    elif isinstance(value, (list, tuple)):
        for i, v in enumerate(value):
            check_finite(v, f"{where}[{i}]")


def check_args(cmd: str, args: Any) -> dict:
    """Validate ``args`` of ``cmd`` against COMMANDS; returns them as a plain dict."""
    if cmd not in COMMANDS:
        raise ProtocolError(
            "unknown_command", f"unknown command {cmd!r} (commands: {', '.join(sorted(COMMANDS))})"
        )
    if args is None:
        args = {}
    if not isinstance(args, Mapping):
        raise ProtocolError("bad_argument", f"{cmd}: args must be a map, got {type(args).__name__}")
    schema = COMMANDS[cmd]
    for key in args:
        if key not in schema:
            known = ", ".join(sorted(schema)) or "none"
            raise ProtocolError("bad_argument", f"{cmd}: unknown argument {key!r} (arguments: {known})")
    for key, (kind, required) in schema.items():
        if key not in args:
            if required:
                raise ProtocolError("bad_argument", f"{cmd}: argument {key!r} ({kind}) is required")
            continue
        v = args[key]
        if not _type_ok(v, kind):
            raise ProtocolError(
                "bad_argument", f"{cmd}: {key} must be a {kind}, got {type(v).__name__} {_short(v)}"
            )
        if kind != MAP:
            check_finite(v, f"{cmd}: {key}")
    check_arg_bounds(cmd, args)
    return dict(args)


def _short(v: Any) -> str:
    """A bounded description of ``v``: never the repr of a large container or string (a 16 MiB
    list formatted into a message held the GIL for a second)."""
    if isinstance(v, (list, tuple, Mapping)) and len(v) > 8:
        return f"({type(v).__name__} of {len(v)} items)"
    if isinstance(v, (str, bytes, bytearray)) and len(v) > 60:
        return repr(v[:57]) + f"... ({len(v)} long)"
    r = repr(v) if not isinstance(v, (list, tuple, Mapping)) else _short_container(v)
    return r if len(r) <= 60 else r[:57] + "..."


@dataclass(frozen=True)
class Arg:
    """What an argument of :data:`COMMANDS` means beyond its type. ``default``: what an absent
    optional argument stands for (a value, or in words); ``gt``/``ge``/``le``: static bounds that
    :func:`check_args` enforces (``out_of_range``); ``limit``: the bound, in words, that depends on
    the configuration or the state and is checked later (before anything moves)."""

    doc: str = ""
    default: Any = None
    gt: float | None = None
    ge: float | None = None
    le: float | None = None
    limit: str = ""

    def bounds_text(self) -> str:
        parts = [
            f"> {self.gt:g}" if self.gt is not None else "",
            f">= {self.ge:g}" if self.ge is not None else "",
            f"<= {self.le:g}" if self.le is not None else "",
        ]
        return ", ".join([p for p in parts if p] + ([self.limit] if self.limit else []))


_STROKE = (
    "within the stroke: `supervisor.stroke_min_um`..`stroke_max_um` intersected with the "
    "controller's (`get_params`: `controller.effective.stroke_min_um`..`stroke_max_um`)"
)
_WINDOW = (
    "within the current window (`supervisor.current_min_a`..`current_max_a`, within ± the "
    "rig's current limit)"
)

#: per command of :data:`COMMANDS`: its result and what its arguments mean (docs/PROTOCOL.md's
#: command tables are generated from COMMANDS, this, the supervisor's states and the roles)
COMMAND_DOCS: dict[str, dict[str, Any]] = {
    "ping": {"result": "`{pong, protocol, version, pid, t_wall}`"},
    "status": {"result": "see *status* below"},
    "arm": {
        "result": "`{state, bias_current_a}`: amplifier on, the current ramps to the bias point "
        "(*Bias point*)"
    },
    "disarm": {"result": "`{state}`: the current ramps to safe, then the amplifier is switched off"},
    "reset": {"result": "`{state, cleared}` → idle, once the fault's cause is gone; never back into motion"},
    "setpoint": {
        "result": "`{state, from_um, to_um, move_s}`",
        "args": {"um": Arg("the desired displacement", limit=_STROKE)},
    },
    "track": {
        "result": "`{state, from_um, starts_at_s, duration_s}` (`duration_s` null for endless kinds)",
        "args": {
            "trajectory": Arg(
                "`{kind, ...}`: see *Trajectory kinds*", limit=_STROKE + "; continuous kinds: the slew limit"
            ),
            "label": Arg("shown in `status.activity`", default="`track KIND`"),
            "start_at": Arg(
                "Unix time (s, the daemon's clock) at which the trajectory's "
                "time 0 falls: the move onto its first value is made now, "
                "then held (coordinated starts of several axes)",
                default="at the end of the move",
                limit="in the future, at most 3600 s ahead, and after the move onto the first value",
            ),
        },
    },
    "stop": {
        "result": "`{state, to_um, move_s}`: back to the rest point, then armed (from an "
        "experiment: `{state}`, the experiment aborted)"
    },
    "mode": {
        "result": "`{mode}`",
        "args": {"name": Arg("the controller's mode", limit="one of `enums.mode`")},
    },
    "get_params": {"result": "`{controller: {...}, supervisor: {...}}`"},
    "set_params": {
        "result": "the controller's new parameters",
        "args": {
            "params": Arg(
                "controller parameters (the `control:` section's keys)",
                limit="each key's own bound; all or nothing",
            )
        },
    },
    "identify": {
        "result": "`{state: experiment, experiment, duration_s}`",
        "args": {
            "duration_s": Arg(
                "length of the run", default=20.0, gt=0, limit="<= `supervisor.experiment_max_s` (120 s)"
            ),
            "rms_a": Arg(
                "RMS of the random current", default=0.15, limit="> 0; `center_a` ± 4 `rms_a` " + _WINDOW
            ),
            "f_lo_hz": Arg("lower band edge", default=0.1, limit="0 < `f_lo_hz` < `f_hi_hz`"),
            "f_hi_hz": Arg("upper band edge", default=100.0, limit="<= half the loop rate"),
            "center_a": Arg("the current it varies around", default="the bias current", limit=_WINDOW),
            "seed": Arg("of the random programme", default=0, limit="an integer in [0, 2**64)"),
        },
    },
    "calibrate": {
        "result": "as `identify`",
        "args": {
            "duration_s": Arg(
                "length of the run", default=20.0, gt=0, limit="<= `supervisor.experiment_max_s` (120 s)"
            ),
            "low_a": Arg("the sine's lowest current", default=0.4, limit="< `high_a`, " + _WINDOW),
            "high_a": Arg("the sine's highest current", default=2.0, limit=_WINDOW),
            "frequency_hz": Arg("of the current sine", default=0.1, limit="in (0, 0.05 × the loop rate]"),
        },
    },
    "save_models": {
        "result": "`{path, sha256, default}`",
        "args": {
            "path": Arg(
                "a file on the daemon's machine", default="the saved-models file (`status.models.saved_path`)"
            )
        },
    },
    "load_models": {
        "result": "`{loaded, state, path, sha256}`",
        "args": {"path": Arg("a saved-models file on the daemon's machine")},
    },
    "shutdown": {"result": "`{state: stopping}`, then as SIGTERM"},
    "report": {
        "result": "`{posted}`: a `warning` event `{message, source}` in the telemetry's event log "
        "(how `ssgmt recorder` tells the operator that recording stopped); at most 10 a minute, "
        "the others answered `posted: false` and counted",
        "args": {
            "source": Arg("who reports: a short name (`archive`)", limit="a-z 0-9 _ -, at most 32"),
            "message": Arg("one line", limit="cut to 300 characters"),
        },
    },
    "debug_stall": {
        "result": "blocks the loop's thread (for the watchdog test)",
        "test_only": True,
        "args": {"seconds": Arg("how long", gt=0, le=60)},
    },
    "debug_fault": {
        "result": "`{kind, starts_at_tick, params, duration_s}`: the fault is played from that tick",
        "test_only": True,
        "args": {
            "fault": Arg(
                "a `drivers.injection` entry `{kind, duration_s?, delay_s?, ...}`",
                limit="`delay_s` in [0, 60]; no `t_s`",
            )
        },
    },
}


def check_arg_bounds(cmd: str, args: Mapping[str, Any]) -> None:
    """The static bounds of :data:`COMMAND_DOCS` (``out_of_range`` naming the argument and bound)."""
    for key, arg in COMMAND_DOCS.get(cmd, {}).get("args", {}).items():
        v = args.get(key)
        if not isinstance(v, (int, float)) or isinstance(v, bool):
            continue
        if (
            (arg.gt is not None and not v > arg.gt)
            or (arg.ge is not None and not v >= arg.ge)
            or (arg.le is not None and not v <= arg.le)
        ):
            raise ProtocolError("out_of_range", f"{cmd}: {key} must be {arg.bounds_text()}, got {v!r}")


def command_table() -> dict[str, dict[str, Any]]:
    """COMMANDS joined with COMMAND_DOCS: per command, ``args`` → {type, required, and the Arg}.
    ValueError when the two tables disagree (a command or an argument in one only)."""
    if set(COMMANDS) != set(COMMAND_DOCS):
        raise ValueError(f"COMMANDS and COMMAND_DOCS differ: {sorted(set(COMMANDS) ^ set(COMMAND_DOCS))}")
    out = {}
    for cmd, schema in COMMANDS.items():
        docs = COMMAND_DOCS[cmd].get("args", {})
        if set(schema) != set(docs):
            raise ValueError(
                f"{cmd}: the arguments of COMMANDS and COMMAND_DOCS differ: {sorted(set(schema) ^ set(docs))}"
            )
        out[cmd] = {
            **COMMAND_DOCS[cmd],
            "args": {k: {"type": t, "required": req, "arg": docs[k]} for k, (t, req) in schema.items()},
        }
    return out


def _short_container(v: Any) -> str:
    if isinstance(v, Mapping):
        return "{" + ", ".join(f"{_short(k)}: {_short(x)}" for k, x in v.items()) + "}"
    return "[" + ", ".join(_short(x) for x in v) + "]"


# --------------------------------------------------------------------------------------------------
# Encoding
# --------------------------------------------------------------------------------------------------


def _default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, (set, frozenset, tuple)):
        return list(obj)
    raise TypeError(f"cannot encode {type(obj).__name__}")


def packb(obj: Any) -> bytes:
    return msgpack.packb(obj, use_bin_type=True, default=_default)


def unpackb(data: bytes) -> Any:
    return msgpack.unpackb(data, raw=False, strict_map_key=False)


def encode_request(cmd: str, args: Mapping[str, Any] | None = None, req_id: int | str = 0) -> bytes:
    return packb({"v": PROTOCOL_VERSION, "id": req_id, "cmd": cmd, "args": dict(args or {})})


_FIXED = {
    0xC0: 0,
    0xC2: 0,
    0xC3: 0,
    0xCA: 4,
    0xCB: 8,
    0xCC: 1,
    0xCD: 2,
    0xCE: 4,
    0xCF: 8,
    0xD0: 1,
    0xD1: 2,
    0xD2: 4,
    0xD3: 8,
    0xD4: 2,
    0xD5: 3,
    0xD6: 5,
    0xD7: 9,
    0xD8: 17,
}
_SIZED = {
    0xC4: 1,
    0xC5: 2,
    0xC6: 4,
    0xD9: 1,
    0xDA: 2,
    0xDB: 4,  # bin, str: length bytes
    0xC7: 1,
    0xC8: 2,
    0xC9: 4,
}  # ext: length bytes (+ type)
_CONTAINERS = {0xDC: (2, 1), 0xDD: (4, 1), 0xDE: (2, 2), 0xDF: (4, 2)}  # length bytes, per entry


def check_request_cost(
    frame: bytes, max_items: int = MAX_REQUEST_ITEMS, max_depth: int = MAX_REQUEST_DEPTH
) -> None:
    """Refuse (bad_request) a msgpack frame holding more than ``max_items`` values or nested
    deeper than ``max_depth``, from its headers alone, before anything is decoded: decoding 16 MiB
    of small values holds the GIL for most of a second. Stops at the first value over a bound, so
    its cost is bounded by ``max_items``; malformed data is left to the decoder to report."""
    n = len(frame)
    pos = 0
    items = 0
    pending = [1]  # values still to read at each open level
    while pending and pos < n:
        if pending[-1] == 0:
            pending.pop()
            continue
        pending[-1] -= 1
        items += 1
        if items > max_items:
            raise ProtocolError(
                "bad_request",
                f"request holds more than {max_items} values (the limit; send long arrays as float64 bins)",
            )
        b = frame[pos]
        pos += 1
        count = 0
        if b <= 0x7F or b >= 0xE0:
            continue
        if 0xA0 <= b <= 0xBF:
            pos += b & 0x1F
            continue
        if 0x90 <= b <= 0x9F:
            count = b & 0x0F
        elif 0x80 <= b <= 0x8F:
            count = 2 * (b & 0x0F)
        elif b in _FIXED:
            pos += _FIXED[b]
            continue
        elif b in _SIZED:
            w = _SIZED[b]
            pos += w + int.from_bytes(frame[pos : pos + w], "big") + (1 if b >= 0xC7 and b <= 0xC9 else 0)
            continue
        elif b in _CONTAINERS:
            w, per = _CONTAINERS[b]
            count = per * int.from_bytes(frame[pos : pos + w], "big")
            pos += w
        else:
            return  # 0xc1 (never used): the decoder reports it
        if count:
            if len(pending) > max_depth:
                raise ProtocolError(
                    "bad_request", f"request nested deeper than {max_depth} levels (the limit)"
                )
            pending.append(count)


def decode_request(
    frame: bytes, max_bytes: int = MAX_REQUEST_BYTES, max_items: int = MAX_REQUEST_ITEMS
) -> tuple[Any, str, dict]:
    """(id, cmd, raw args) from a request frame; ProtocolError("bad_request") when malformed or
    over a cost bound (bytes, values, nesting), which are checked before it is decoded."""
    if len(frame) > max_bytes:
        raise ProtocolError(
            "bad_request", f"request of {len(frame)} bytes exceeds the limit of {max_bytes} bytes"
        )
    check_request_cost(frame, max_items)
    try:
        msg = msgpack.unpackb(
            frame,
            raw=False,
            strict_map_key=False,
            max_str_len=max_bytes,
            max_bin_len=max_bytes,
            max_array_len=max_items,
            max_map_len=max_items,
        )
    except Exception as exc:
        text = str(exc)
        raise ProtocolError(
            "bad_request",
            f"not valid msgpack ({type(exc).__name__}: {text if len(text) <= 120 else text[:117] + '...'})",
        ) from None
    if not isinstance(msg, Mapping):
        raise ProtocolError("bad_request", f"a request must be a map, got {type(msg).__name__}")
    req_id = msg.get("id")
    if not (req_id is None or isinstance(req_id, (int, str))) or isinstance(req_id, bool):
        raise ProtocolError("bad_request", f"id must be an integer or a string, got {_short(req_id)}")
    if isinstance(req_id, str) and len(req_id) > MAX_ID_CHARS:
        raise ProtocolError("bad_request", f"id must be at most {MAX_ID_CHARS} characters, got {len(req_id)}")
    v = msg.get("v", PROTOCOL_VERSION)
    if isinstance(v, bool) or not isinstance(v, int) or v != PROTOCOL_VERSION:
        raise ProtocolError(
            "bad_request",
            f"protocol version {_short(v)} not supported (v must be "
            f"the integer {PROTOCOL_VERSION}: the version this "
            f"daemon speaks)",
        )
    cmd = msg.get("cmd")
    if not isinstance(cmd, str):
        raise ProtocolError("bad_request", f"cmd must be a string, got {_short(cmd)}")
    unknown = set(msg) - {"v", "id", "cmd", "args"}
    if unknown:
        raise ProtocolError(
            "bad_request",
            f"unknown request field {sorted(map(str, unknown))[0]!r} (fields: v, id, cmd, args)",
        )
    return req_id, cmd, msg.get("args")


def request_id_of(frame: bytes, max_items: int = MAX_REQUEST_ITEMS) -> Any:
    """Best effort: the id of a request that failed to decode fully (None if unknown, or if the
    frame is over a cost bound: it is not decoded then)."""
    try:
        check_request_cost(frame, max_items)
        msg = unpackb(frame)
        rid = msg.get("id") if isinstance(msg, Mapping) else None
        if isinstance(rid, str) and len(rid) > MAX_ID_CHARS:
            return None
        return rid if isinstance(rid, (int, str)) and not isinstance(rid, bool) else None
    except Exception:
        return None


def encode_ok(req_id: Any, result: Any) -> bytes:
    return packb({"v": PROTOCOL_VERSION, "id": req_id, "ok": True, "result": result})


def encode_error(req_id: Any, code: str, message: str) -> bytes:
    return packb(
        {"v": PROTOCOL_VERSION, "id": req_id, "ok": False, "error": {"code": code, "message": message}}
    )


# --------------------------------------------------------------------------------------------------
# Telemetry frames
# --------------------------------------------------------------------------------------------------


def encode_frame(
    topic: str, seq: int, t_s: float, body: Mapping[str, Any], t_wall: float | None = None
) -> list[bytes]:
    msg = {
        "v": PROTOCOL_VERSION,
        "topic": topic,
        "seq": seq,
        "t_wall": time.time() if t_wall is None else t_wall,
        "t_s": t_s,
    }
    msg.update(body)
    return [topic.encode(), packb(msg)]


def encode_state_frame(
    seq: int,
    columns: Mapping[str, np.ndarray],
    n: int,
    tick0: int,
    enums: Mapping[str, list[str]],
    dropped_ticks: int,
    t_wall: float | None = None,
    t_wall0: float | None = None,
) -> list[bytes]:
    """A columnar ``state`` frame of the first ``n`` entries of each column. ``t_wall0``: the wall
    time at which the first of them was captured (tick-to-subscriber latency)."""
    cols = {}
    dtypes = {}
    for name, dt in STATE_COLUMNS:
        arr = columns[name][:n]
        cols[name] = arr.astype(dt, copy=False).tobytes()
        dtypes[name] = dt
    t_s = float(columns["t_s"][n - 1]) if n else 0.0
    return encode_frame(
        "state",
        seq,
        t_s,
        {
            "n": n,
            "tick0": tick0,
            "cols": cols,
            "dtypes": dtypes,
            "enums": enums,
            "dropped_ticks": dropped_ticks,
            "t_wall0": t_wall0,
        },
        t_wall,
    )


#: per column of STATE_COLUMNS: its index and dtype where it is not float64 (the others are sliced
#: out of one transposed copy)
_STATE_NAMES = tuple(name for name, _ in STATE_COLUMNS)
_STATE_DTYPES = {name: dt for name, dt in STATE_COLUMNS}
_STATE_OTHER = tuple((j, name, dt) for j, (name, dt) in enumerate(STATE_COLUMNS) if dt != "<f8")


def encode_state_rows(
    seq: int,
    rows: np.ndarray,
    tick0: int,
    enums: Mapping[str, list[str]],
    dropped_ticks: int,
    t_wall: float | None = None,
    t_wall0: float | None = None,
    axis: str | None = None,
) -> list[bytes]:
    """:func:`encode_state_frame` of the ticks in ``rows`` ((n, columns) C-contiguous float64, the
    columns in :data:`STATE_COLUMNS` order): the same bytes. In C where built (``_wire.c``: the
    loop's thread encodes a batch in a tick's slack, where its caches are cold and the numpy and
    msgpack path below costs tens of µs; docs/BENCHMARKS.md), else :func:`_encode_state_rows_py`.
    ``axis`` (the daemon's name) is appended as the map's last key, after either encoder."""
    if _wire is None:
        frames = _encode_state_rows_py(seq, rows, tick0, enums, dropped_ticks, t_wall, t_wall0)
    else:
        n = rows.shape[0]
        parts = _state_parts(enums)
        t_s = float(rows[n - 1, 1]) if n else 0.0
        frames = [
            b"state",
            _wire.state_payload(
                rows,
                n,
                _STATE_CODES,
                _STATE_PACKED_NAMES,
                parts,
                seq,
                time.time() if t_wall is None else t_wall,
                t_s,
                tick0,
                dropped_ticks,
                t_wall0,
            ),
        ]
    if axis is not None:
        frames[1] = with_last_key(frames[1], "axis", axis)
    return frames


_LAST_KEY_PAIRS: dict[tuple[str, Any], bytes] = {}  # the packed pair, made once per (key, value)


def with_last_key(payload: bytes, key: str, value: Any) -> bytes:
    """A msgpack fixmap (< 15 entries) with one more entry at its end: one byte changed and the
    pair appended, nothing re-encoded (the state frame's columns stay as the encoder made them)."""
    head = payload[0]
    if not 0x80 <= head < 0x8F:
        raise ValueError(f"not a msgpack fixmap with room for a key (0x{head:02x})")
    pair = _LAST_KEY_PAIRS.get((key, value))
    if pair is None:
        pair = _LAST_KEY_PAIRS[(key, value)] = packb(key) + packb(value)
    return b"".join((bytes((head + 1,)), memoryview(payload)[1:], pair))


def _encode_state_rows_py(seq, rows, tick0, enums, dropped_ticks, t_wall=None, t_wall0=None):
    """:func:`encode_state_rows` with numpy and msgpack: one transposed copy, a conversion per
    non-float64 column."""
    n = rows.shape[0]
    cols_t = np.ascontiguousarray(rows.T)  # (columns, n): each column contiguous
    raw = cols_t.tobytes()
    width = 8 * n
    cols = {name: raw[j * width : (j + 1) * width] for j, name in enumerate(_STATE_NAMES)}
    for j, name, dt in _STATE_OTHER:
        cols[name] = cols_t[j].astype(dt).tobytes()
    t_s = float(rows[n - 1, 1]) if n else 0.0
    return encode_frame(
        "state",
        seq,
        t_s,
        {
            "n": n,
            "tick0": tick0,
            "cols": cols,
            "dtypes": _STATE_DTYPES,
            "enums": enums,
            "dropped_ticks": dropped_ticks,
            "t_wall0": t_wall0,
        },
        t_wall,
    )


#: for _wire.state_payload: each column's dtype as a code, its name packed, and the frame's
#: constant parts between the numbers (the key order of encode_frame and encode_state_frame)
_STATE_CODES = bytes(
    {"<f8": "d", "<i8": "q", "<f4": "f", "<u4": "I", "u1": "B"}[dt].encode()[0] for _, dt in STATE_COLUMNS
)
_STATE_PACKED_NAMES = tuple(msgpack.packb(name) for name in _STATE_NAMES)
_parts_cache: list = [None, None]


def _state_parts(enums: Mapping[str, list[str]]) -> tuple[bytes, ...]:
    if _parts_cache[0] is not enums:
        k = packb
        _parts_cache[:] = [
            enums,
            (
                k("v") + k(PROTOCOL_VERSION) + k("topic") + k("state") + k("seq"),
                k("t_wall"),
                k("t_s"),
                k("n"),
                k("tick0"),
                k("cols"),
                k("dtypes") + k(_STATE_DTYPES) + k("enums") + k(enums) + k("dropped_ticks"),
                k("t_wall0"),
            ),
        ]
    return _parts_cache[1]


def decode_frame(frames: list[bytes]) -> dict:
    """(topic frame, payload) → dict; a ``state`` frame's columns become numpy arrays."""
    if len(frames) != 2:
        raise ProtocolError("bad_request", f"a telemetry message has 2 frames, got {len(frames)}")
    msg = unpackb(frames[1])
    if msg.get("topic") == "state":
        dtypes = msg.get("dtypes", {})
        msg["cols"] = {k: np.frombuffer(v, dtype=dtypes.get(k, "<f8")) for k, v in msg["cols"].items()}
    return msg


def array_arg(
    value: Any, name: str, max_n: int | None = None, as_array: bool = False
) -> list[float] | np.ndarray:
    """A sample array sent as a list of numbers or as a bin of little-endian float64; at most
    ``max_n`` values (checked before conversion); a float64 array with ``as_array``."""
    n = (
        len(value) // 8
        if isinstance(value, (bytes, bytearray))
        else (len(value) if isinstance(value, (list, tuple)) else 0)
    )
    if max_n is not None and n > max_n:
        raise ProtocolError("out_of_range", f"{name}: {n} samples, at most {max_n} allowed")
    if isinstance(value, (bytes, bytearray)):
        if len(value) % 8:
            raise ProtocolError(
                "bad_argument",
                f"{name}: a binary array must hold float64 values "
                f"(length a multiple of 8), got {len(value)} bytes",
            )
        arr = np.frombuffer(value, dtype="<f8")
    elif isinstance(value, (list, tuple)):
        if not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in value):
            raise ProtocolError("bad_argument", f"{name}: must be a list of numbers")
        arr = np.asarray(value, dtype=float)
    else:
        raise ProtocolError(
            "bad_argument", f"{name}: must be a list of numbers or a float64 bin, got {type(value).__name__}"
        )
    if not np.all(np.isfinite(arr)):
        raise ProtocolError("bad_argument", f"{name}: must be finite everywhere")
    return arr.astype(float) if as_array else arr.tolist()
