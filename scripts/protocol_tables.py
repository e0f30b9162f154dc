#!/usr/bin/env python3
"""Regenerate the tables of docs/PROTOCOL.md from the code's own tables.

    python scripts/protocol_tables.py            # rewrites the generated blocks of docs/PROTOCOL.md
    python scripts/protocol_tables.py --check    # exit 1 (naming the blocks) if the file differs

Each block sits between ``<!-- BEGIN GENERATED: NAME -->`` and ``<!-- END GENERATED: NAME -->``;
the text outside them is left alone. Sources: the commands from ``ssgmt_rt.service.protocol.COMMANDS`` and
``COMMAND_DOCS``, their states from the supervisor's ``_ALLOWED``, their roles from
``ssgmt_rt.service.security.OBSERVER_COMMANDS``; the trajectory kinds from
``ssgmt_rt.control.trajectory.KIND_CONFIGS`` (the dataclasses' types, defaults and bounds); the
error codes from ``ssgmt_rt.service.protocol.ERROR_CODES``; the enums and columns from what the daemon
publishes (``ssgmt_rt.runtime.supervisor.STATES``, the shipped controller's ``MODES``,
``drivers.interface.Flag``, ``ssgmt_rt.service.protocol.STATE_COLUMNS``). Takes about a second.
"""

from __future__ import annotations

import argparse
import dataclasses
import re
import sys
import types
import typing
from pathlib import Path

from drivers.interface import Flag
from ssgmt_rt.service import protocol
from ssgmt_rt.runtime import supervisor
from ssgmt_rt.control import composite, trajectory
from ssgmt_rt.service.security import OBSERVER, OBSERVER_COMMANDS, OPERATOR

ROOT = Path(__file__).resolve().parent.parent

DOC = ROOT / "docs" / "PROTOCOL.md"
COMMAND = "python scripts/protocol_tables.py"

#: key suffix → unit (the project's naming rule: the unit is in the name)
UNITS = (
    ("_um_per_s", "µm/s"),
    ("_um", "µm"),
    ("_us", "µs"),
    ("_hz", "Hz"),
    ("_rad", "rad"),
    ("_a", "A"),
    ("_s", "s"),
    ("_n", "N"),
    ("_c", "°C"),
    ("_v", "V"),
)
#: names that are a unit themselves
UNIT_NAMES = {"um": "µm", "seconds": "s"}

#: prose per trajectory kind (what the dataclass cannot say)
KIND_NOTES = {
    "hold": "holds `value_um`",
    "step": "`initial_um`, at `at_s` a jump to `final_um` (the controller's current slew shapes the edge)",
    "staircase": "`start_um`, then `n_steps` steps of `step_um` every `dwell_s`; holds after the last",
    "ramp": "`start_um` until `at_s`, a straight line to `end_um` over `duration_s`, then holds",
    "sine": "`offset_um + amplitude_um · sin(2π · frequency_hz · t + phase_rad)`",
    "sweep": "a chirp from `f0_hz` to `f1_hz` over `duration_s` (required over the protocol: a "
    "scenario may take its own duration), then on at `f1_hz`",
    "triangle": "starts at `offset_um`, rising; peaks at `offset_um ± amplitude_um`",
    "multisine": "`offset_um + Σ amplitudes_um[i] · sin(2π · frequencies_hz[i] · t + phases_rad[i])`; "
    "the lists of equal length, not empty; `phases_rad` zeros if not given",
    "samples": "`t_s` and `d_um`, or `file`; linear interpolation through (`t_s`, `d_um`), at least 2 samples, `t_s` strictly "
    "increasing; the first value before, the last after. Over the protocol `t_s` and "
    "`d_um` are lists of numbers or `bin` of little-endian float64; `file` is refused "
    "(the daemon reads no client files; scenarios and `ssgmt track samples --file` read it)",
    "profile": "angle-indexed (needs a spindle): `offset_um` + the harmonics `[[order, amplitude_um, "
    "phase_rad], ...]` per revolution, or `lobes` of `pv_um` (2: an oval, 3: a cam) about it, at "
    "the spindle angle predicted for each tick; faded in over `lead_in_revs`; checked at the "
    "spindle's speed (+ `speed_margin`), refused naming the rpm up to which it is feasible; "
    "`learning`: the angle-indexed repetitive feedforward (docs/CONTROL.md). `file` is refused over "
    "the protocol (`ssgmt track profile --file F.yaml` sends its keys)",
    "profile_table": "angle-indexed: one revolution's `depths_um` at `angles_deg` (increasing in "
    "[0, 360)), a periodic cubic spline; the other keys as `profile`",
    "surface": "angle-indexed free-form r(θ, z): `depths_um` rows at `z_mm`, columns at `angles_deg` "
    "(periodic spline in θ, linear in z), the carriage feeding `feed_um_per_rev` from `z0_mm` "
    "(default the first row); the other keys as `profile`",
}

#: meaning per state (ssgmt_rt.runtime.supervisor.STATES) and per mode of the shipped controller
STATE_NOTES = {
    "idle": "safe output; the amplifier is switched off once the output has reached it",
    "armed": "amplifier on, holding the bias point",
    "running": "following a setpoint or a trajectory through the controller",
    "experiment": "playing an `identify` / `calibrate` current programme, recorded",
    "fault": "latched; safe output, amplifier off; left only by `reset`",
    "off": "after `shutdown` (or SIGTERM): output safe, amplifier off, the daemon exiting",
}
MODE_NOTES = {
    "open_loop": "`control.manual_current_a`, or the straight-line inverse of the desired value; no adaptation",
    "feedforward": "the desired value through the hysteresis inverse H⁻¹, without the adaptive C",
    "hybrid": "the adaptive controller C on the previewed desired value, then H⁻¹ (the default)",
    "hybrid_feedback": "`hybrid` plus a PI term on the self-sensed error (`control.kp`, `ki_per_s`)",
}
#: per state column (ssgmt_rt.service.protocol.STATE_COLUMNS)
COLUMN_NOTES = {
    "tick": "tick number since the daemon started",
    "t_s": "loop time of the tick (tick × period)",
    "desired_um": "the desired displacement (NaN when not running)",
    "sensed_um": "self-sensing estimate (also when not running, `daemon.telemetry_sense_idle`; else NaN)",
    "reference_um": "reference sensor (laser) in the models' tared coordinate where the rig has one, "
    "else NaN",
    "error_um": "desired − sensed (NaN when not running)",
    "current_a": "current command written to the rig",
    "current_meas_a": "amplifier current monitor",
    "lockin_r_v": "lock-in R (V RMS)",
    "lockin_theta_rad": "lock-in θ",
    "temperature_c": "thermocouple",
    "force_n": "force sensor",
    "spindle_angle_rad": "the spindle encoder's angle from its index mark, [0, 2π) in counts; NaN without a spindle",
    "late_us": "this tick's wake-up lateness",
    "compute_us": "this tick's read + control + write time",
    "flags": "`drivers.interface.Flag` bits of the sample (*enums*)",
    "state": "code into `enums.state`",
    "mode": "code into `enums.mode` (255: a mode not in the list)",
}


def md(text: object) -> str:
    return str(text).replace("|", "\\|").replace("\n", " ")


def unit_of(key: str) -> str:
    if key in UNIT_NAMES:
        return UNIT_NAMES[key]
    for suffix, unit in UNITS:
        if key.endswith(suffix):
            return unit
    return "—"


def _need(table: dict, names, what: str) -> None:
    missing = [n for n in names if n not in table]
    extra = [n for n in table if n not in names]
    if missing or extra:
        raise SystemExit(
            f"protocol_tables: {what}: no note for {missing}, notes without a "
            f"counterpart {extra}: update scripts/protocol_tables.py"
        )


def commands_block() -> list[str]:
    table = protocol.command_table()
    allowed = supervisor._ALLOWED
    out = ["| cmd | arguments | roles | states | result |", "| --- | --- | --- | --- | --- |"]
    for cmd, spec in table.items():
        args = ", ".join(f"`{k}`" + ("" if a["required"] else "?") for k, a in spec["args"].items())
        roles = f"{OBSERVER}, {OPERATOR}" if cmd in OBSERVER_COMMANDS else OPERATOR
        states = ", ".join(allowed[cmd]) if cmd in allowed else "any"
        if spec.get("test_only"):
            states += "; **test only**: `not_supported` unless `daemon.allow_debug: true`"
        out.append(f"| `{cmd}` | {args or '–'} | {roles} | {states} | {md(spec['result'])} |")
    out += [
        "",
        "Arguments (`?`: optional):",
        "",
        "| cmd | argument | type | required / default | unit | bounds | meaning |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for cmd, spec in table.items():
        for key, a in spec["args"].items():
            arg = a["arg"]
            if a["required"]:
                need = "required"
            elif arg.default is None:
                need = "optional"
            else:
                d = arg.default
                need = f"`{d!r}`" if isinstance(d, (int, float)) else md(d)
            out.append(
                f"| `{cmd}` | `{key}` | {a['type']} | {need} | {unit_of(key)} | "
                f"{md(arg.bounds_text()) or '—'} | {md(arg.doc)} |"
            )
    return out


def _type_name(tp) -> tuple[str, bool]:
    """(the type in the protocol's words, whether null is allowed)."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        non_none = [a for a in args if a is not type(None)]
        name, _ = (
            _type_name(non_none[0])
            if len(non_none) == 1
            else (" or ".join(_type_name(a)[0] for a in non_none), False)
        )
        return name, type(None) in args
    if origin in (list, tuple):
        if not args:
            return "list", False
        inner = _type_name(args[0])[0]
        return (f"list of ({inner})" if inner.startswith("list") else f"list of {inner}s"), False
    if dataclasses.is_dataclass(tp):  # a nested section (e.g. the profile's learning)
        return f"map (`{tp.__name__}`)", False
    return {float: "number", int: "integer", str: "string", bool: "bool"}.get(tp, str(tp)), False


def _bounds_of(meta, is_list: bool) -> str:
    if not meta:
        return "—"
    if meta.get("choices"):
        return "one of " + ", ".join(f"`{c}`" for c in meta["choices"])
    bits = [
        f"{w} {meta[k]:g}"
        for k, w in (("gt", ">"), ("ge", ">="), ("lt", "<"), ("le", "<="))
        if meta.get(k) is not None
    ]
    return ("each " if is_list and bits else "") + ", ".join(bits) if bits else "—"


def trajectories_block() -> list[str]:
    classes = {
        c.kind: c
        for c in vars(trajectory).values()
        if isinstance(c, type) and issubclass(c, trajectory.Trajectory) and c.kind != "base"
    }
    _need(KIND_NOTES, trajectory.KINDS, "trajectory kinds")
    out = [
        "| kind | key | type | required / default | unit | bounds |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    notes = []
    for kind, cfg in trajectory.KIND_CONFIGS.items():
        hints = typing.get_type_hints(cfg)
        for f in dataclasses.fields(cfg):
            name, nullable = _type_name(hints[f.name])
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                need = "required"
            elif f.default is None:
                need = "optional"
            else:
                need = f"`{f.default!r}`"
            is_list = name.startswith("list")
            out.append(
                f"| `{kind}` | `{f.name}` | {name} | {need} | {unit_of(f.name)} | "
                f"{_bounds_of(f.metadata, is_list)} |"
            )
        cls = classes.get(kind)  # the angle-indexed kinds share one class (continuous)
        checked = "stroke and slew" if cls is None or cls.continuous else "stroke only"
        notes.append(f"- `{kind}` (checked: {checked}): {KIND_NOTES[kind]}.")
    return out + [""] + notes


def errors_block() -> list[str]:
    return [
        "| code | meaning |",
        "| --- | --- |",
        *[f"| `{code}` | {md(text)} |" for code, text in protocol.ERROR_CODES.items()],
    ]


def enums_block() -> list[str]:
    _need(STATE_NOTES, supervisor.STATES, "states")
    _need(MODE_NOTES, composite.MODES, "modes")
    out = ["| enum | code | name | meaning |", "| --- | --- | --- | --- |"]
    out += [f"| `state` | {i} | `{s}` | {md(STATE_NOTES[s])} |" for i, s in enumerate(supervisor.STATES)]
    out += [f"| `mode` | {i} | `{m}` | {md(MODE_NOTES[m])} |" for i, m in enumerate(composite.MODES)]
    out += [
        "",
        "`flags` bits (`drivers.interface.Flag`; not in `enums`):",
        "",
        "| bit | value | name |",
        "| --- | --- | --- |",
    ]
    out += [f"| {f.value.bit_length() - 1} | {f.value} | `{f.name}` |" for f in Flag if f.value]
    return out


def columns_block() -> list[str]:
    names = [n for n, _ in protocol.STATE_COLUMNS]
    _need(COLUMN_NOTES, names, "state columns")
    return [
        "| column | dtype | unit | |",
        "| --- | --- | --- | --- |",
        *[f"| `{n}` | `{dt}` | {unit_of(n)} | {md(COLUMN_NOTES[n])} |" for n, dt in protocol.STATE_COLUMNS],
    ]


BLOCKS = {
    "commands": (
        commands_block,
        "`ssgmt_rt.service.protocol.COMMANDS` and `COMMAND_DOCS`, the supervisor's "
        "states, `ssgmt_rt.service.security.OBSERVER_COMMANDS`",
    ),
    "trajectories": (trajectories_block, "`ssgmt_rt.control.trajectory.KIND_CONFIGS`"),
    "errors": (errors_block, "`ssgmt_rt.service.protocol.ERROR_CODES`"),
    "enums": (
        enums_block,
        "`ssgmt_rt.runtime.supervisor.STATES`, `ssgmt_rt.control.composite.MODES`, `drivers.interface.Flag`",
    ),
    "columns": (columns_block, "`ssgmt_rt.service.protocol.STATE_COLUMNS`"),
}


def blocks() -> dict[str, str]:
    """Each generated block's text (between its markers)."""
    out = {}
    for name, (fn, source) in BLOCKS.items():
        out[name] = "\n".join([f"*Generated from {source} by `{COMMAND}`: do not edit by hand.*", "", *fn()])
    return out


def _pattern(name: str) -> re.Pattern:
    return re.compile(rf"(<!-- BEGIN GENERATED: {name} -->)(.*?)(<!-- END GENERATED: {name} -->)", re.S)


def render(text: str, generated: dict[str, str] | None = None) -> str:
    """``text`` with every generated block replaced; SystemExit naming a block without markers."""
    generated = blocks() if generated is None else generated
    for name, body in generated.items():
        pat = _pattern(name)
        if len(pat.findall(text)) != 1:
            raise SystemExit(
                f"protocol_tables: {DOC.name} needs exactly one '<!-- BEGIN GENERATED: "
                f"{name} -->' ... '<!-- END GENERATED: {name} -->' pair"
            )
        text = pat.sub(lambda m: m.group(1) + "\n" + body + "\n" + m.group(3), text)
    return text


def stale_blocks(text: str) -> list[str]:
    """The blocks of ``text`` that differ from what the code says now."""
    generated = blocks()
    return [
        name
        for name, body in generated.items()
        if (m := _pattern(name).search(text)) is None or m.group(2) != f"\n{body}\n"
    ]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--check", action="store_true", help="only check; exit 1 if a block is stale")
    ap.add_argument("--doc", default=str(DOC), help="the file (default docs/PROTOCOL.md)")
    args = ap.parse_args(argv)
    path = Path(args.doc)
    text = path.read_text()
    try:
        blocks()
    except ValueError as exc:  # the code's tables disagree with each other
        print(f"protocol_tables: {exc}", file=sys.stderr)
        return 2
    if args.check:
        stale = stale_blocks(text)
        if stale:
            print(
                f"{path}: generated blocks out of date: {', '.join(stale)}; run `{COMMAND}`", file=sys.stderr
            )
            return 1
        return 0
    new = render(text)
    if new != text:
        path.write_text(new)
        print(f"wrote {path}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
