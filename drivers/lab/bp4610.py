"""NF BP4610 bipolar power amplifier over VISA (pyvisa), in current mode.

The command strings live in a table (``bp4610-commands.yaml`` beside this file, or the file named
by ``rig.amplifier.commands``): they are believed correct but must be checked against the maker's
manual. The adapter sets current mode, the external-input gain and symmetric current and voltage
limits, verifies each by read-back, switches the output, and reads the status register and error
queue.

Safety: the output is switched off on ``close``, on a fault found by ``faults``/``check``, and on any
failed write or query (then a RigError is raised). pyvisa is imported lazily.
"""

from __future__ import annotations

import math
import re
import string
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping

from ssgmt_rt.config import ConfigError, bounds, read_yaml

from ..interface import PowerAmplifier, RigError
from .common import parse_idn, require

DEFAULT_COMMANDS = Path(__file__).resolve().parent / "bp4610-commands.yaml"
SIM_YAML = Path(__file__).resolve().parent / "bp4610-sim.yaml"


@dataclass(frozen=True)
class CommandTable:
    """The BP4610's command strings (see bp4610-commands.yaml)."""

    identify: str
    identity_contains: str
    clear_status: str
    mode_set: str
    mode_query: str
    mode_values: dict
    gain_set: str
    gain_query: str
    current_limit_set: str
    current_limit_query: str
    voltage_limit_set: str
    voltage_limit_query: str
    output_set: str
    output_query: str
    output_values: dict
    error_query: str
    no_error_prefix: str
    status_query: str
    status_bits: dict

    @classmethod
    def load(cls, path: str | Path, key: str = "rig.amplifier.commands") -> "CommandTable":
        data = read_yaml(path)
        names = [f.name for f in cls.__dataclass_fields__.values()]
        missing = [n for n in names if n not in data]
        if missing:
            raise ConfigError(f"{key} ({path})", f"missing entries: {', '.join(missing)}")
        unknown = sorted(set(data) - set(names))
        if unknown:
            raise ConfigError(f"{key} ({path}).{unknown[0]}", f"unknown entry (known: {', '.join(names)})")
        for n in names:
            if n.endswith(("_values", "_bits")):
                if not isinstance(data[n], Mapping):
                    raise ConfigError(f"{key} ({path}).{n}", "must be a mapping")
            elif not isinstance(data[n], str):
                raise ConfigError(f"{key} ({path}).{n}", f"must be a string, got {data[n]!r}")
        for n, need in (("mode_values", ("current", "voltage")), ("output_values", ("on", "off"))):
            for word in need:
                if word not in data[n]:
                    raise ConfigError(f"{key} ({path}).{n}.{word}", "is required")
        for n in names:
            if n.endswith("_set"):
                fields = [f for _, f, _, _ in string.Formatter().parse(data[n]) if f is not None]
                if len(fields) != 1:
                    raise ConfigError(
                        f"{key} ({path}).{n}", f"needs exactly one {{}} placeholder, got {data[n]!r}"
                    )
        bits = {}
        for b, text in data["status_bits"].items():
            if not isinstance(b, int) or not 0 <= b < 64:
                raise ConfigError(f"{key} ({path}).status_bits.{b}", "bit numbers must be integers 0..63")
            bits[b] = str(text)
        data["status_bits"] = bits
        data["mode_values"] = {k: str(v) for k, v in data["mode_values"].items()}
        data["output_values"] = {k: str(v) for k, v in data["output_values"].items()}
        return cls(**data)


@dataclass(frozen=True)
class Bp4610Config:
    """``rig.amplifier``: how to reach the BP4610 and its ratings."""

    resource: str = "ASRL/dev/ttyUSB0::INSTR"
    visa_library: str = ""  # "" = pyvisa's default; "@py" pyvisa-py; "file.yaml@sim"
    commands: str | None = None  # command table; default: bp4610-commands.yaml beside the driver
    timeout_s: float = field(default=2.0, metadata=bounds(gt=0, le=60))
    baud_rate: int = field(default=9600, metadata=bounds(gt=0))
    write_termination: str = "\n"
    read_termination: str = "\n"
    gain_a_per_v: float = field(default=1.0, metadata=bounds(gt=0))
    current_limit_a: float = field(default=3.0, metadata=bounds(gt=0))
    voltage_limit_v: float = field(default=60.0, metadata=bounds(gt=0))
    rated_current_a: float = field(default=10.0, metadata=bounds(gt=0))  # catalogue, as remembered
    rated_voltage_v: float = field(default=60.0, metadata=bounds(gt=0))
    readback_tolerance_rel: float = field(default=1e-3, metadata=bounds(ge=0))

    def validate(self) -> None:
        if self.current_limit_a > self.rated_current_a:
            raise ConfigError(
                "current_limit_a",
                f"must be <= rated_current_a ({self.rated_current_a}), got {self.current_limit_a}",
            )
        if self.voltage_limit_v > self.rated_voltage_v:
            raise ConfigError(
                "voltage_limit_v",
                f"must be <= rated_voltage_v ({self.rated_voltage_v}), got {self.voltage_limit_v}",
            )

    def command_table(self) -> CommandTable:
        return CommandTable.load(self.commands or DEFAULT_COMMANDS)


def open_visa_resource(cfg: Bp4610Config):
    """The default resource factory: pyvisa ResourceManager(visa_library).open_resource(resource)."""
    pyvisa = require("pyvisa", "pyvisa", "the BP4610 adapter")
    try:
        rm = pyvisa.ResourceManager(cfg.visa_library) if cfg.visa_library else pyvisa.ResourceManager()
    except Exception as exc:
        raise RigError(
            f"BP4610: no VISA library {cfg.visa_library or '(default)'!r}: {exc} "
            "(install NI-VISA, or pyvisa-py and use visa_library '@py')"
        ) from None
    kw: dict[str, Any] = {
        "read_termination": cfg.read_termination,
        "write_termination": cfg.write_termination,
        "timeout": int(cfg.timeout_s * 1000),
    }
    if cfg.resource.upper().startswith("ASRL"):
        kw["baud_rate"] = cfg.baud_rate
    try:
        res = rm.open_resource(cfg.resource, **kw)
    except Exception as exc:
        try:
            rm.close()
        except Exception:
            pass
        raise RigError(
            f"BP4610 at {cfg.resource}: cannot open: {exc} (is it connected and powered?)"
        ) from None
    res._ssgmt_rm = rm  # closed with the resource
    return res


class Bp4610(PowerAmplifier):
    """The BP4610 as a :class:`PowerAmplifier`.

    ``resource_factory(cfg)`` returns an object with ``write(str)``, ``query(str) -> str`` and
    ``close()`` (a pyvisa message-based resource, or a fake); default: :func:`open_visa_resource`.
    """

    def __init__(
        self, config: Bp4610Config, *, resource_factory: Callable[[Bp4610Config], Any] | None = None
    ):
        self.cfg = config
        self.table = config.command_table()
        self._factory = resource_factory or open_visa_resource
        self._res = None
        self._identity = ""
        self._on = False
        self.applied: dict[str, float | str] = {}

    @property
    def name(self) -> str:
        return f"BP4610 at {self.cfg.resource}"

    # --- low level: every failure makes the output safe first --------------------------------

    def _fail(self, message: str) -> RigError:
        self._emergency_off()
        return RigError(f"{self.name}: {message}; output switched off")

    def _emergency_off(self) -> None:
        self._on = False
        if self._res is None:
            return
        try:
            self._res.write(self.table.output_set.format(self.table.output_values["off"]))
        except Exception:
            pass

    def _write(self, cmd: str) -> None:
        if self._res is None:
            raise RigError(f"{self.name}: not open")
        try:
            self._res.write(cmd)
        except Exception as exc:
            raise self._fail(f"write {cmd!r} failed: {exc}") from None

    def _query(self, cmd: str) -> str:
        if self._res is None:
            raise RigError(f"{self.name}: not open")
        try:
            return str(self._res.query(cmd)).strip()
        except Exception as exc:
            kind = "timed out" if "TMO" in str(exc) or isinstance(exc, TimeoutError) else "failed"
            raise self._fail(f"query {cmd!r} {kind}: {exc}") from None

    def _query_float(self, cmd: str) -> float:
        text = self._query(cmd)
        try:
            value = float(text.split(",")[0])
        except ValueError:
            raise self._fail(f"query {cmd!r}: expected a number, got {text!r}") from None
        if not math.isfinite(value):
            raise self._fail(f"query {cmd!r}: not finite ({text!r})")
        return value

    # --- lifecycle -------------------------------------------------------------------------

    def open(self) -> str:
        """Connect, check the identity, clear the status, switch the output off. Returns *IDN?."""
        if self._res is not None:
            return self._identity
        self._res = self._factory(self.cfg)
        try:
            idn = self._query(self.table.identify)
            if self.table.identity_contains not in idn:
                raise self._fail(
                    f"wrong identity: {self.table.identify} answered {idn!r}, expected it "
                    f"to contain {self.table.identity_contains!r}"
                )
            self._write(self.table.output_set.format(self.table.output_values["off"]))
            self._write(self.table.clear_status)
            self.errors()  # drain old errors
        except RigError:
            self.close()
            raise
        self._identity = idn
        return idn

    def close(self) -> None:
        res = self._res
        if res is None:
            return
        self._emergency_off()
        self._res = None
        try:
            res.close()
        except Exception:
            pass
        rm = getattr(res, "_ssgmt_rm", None)
        if rm is not None:
            try:
                rm.close()
            except Exception:
                pass

    # --- PowerAmplifier --------------------------------------------------------------------

    def configure(self, *, gain_a_per_v: float, current_limit_a: float, voltage_limit_v: float) -> None:
        for name, v, rated in (
            ("gain_a_per_v", gain_a_per_v, math.inf),
            ("current_limit_a", current_limit_a, self.cfg.rated_current_a),
            ("voltage_limit_v", voltage_limit_v, self.cfg.rated_voltage_v),
        ):
            if not (math.isfinite(v) and 0 < v <= rated):
                raise self._fail(f"{name} must be in (0, {rated}], got {v!r}")
        t = self.table
        self._write(t.output_set.format(t.output_values["off"]))
        self._write(t.mode_set.format(t.mode_values["current"]))
        self._write(t.gain_set.format(gain_a_per_v))
        self._write(t.current_limit_set.format(current_limit_a))
        self._write(t.voltage_limit_set.format(voltage_limit_v))
        errors = self.errors()
        if errors:
            raise self._fail(f"configuration rejected: {'; '.join(errors)}")
        mode = self._query(t.mode_query)
        if mode.upper() != t.mode_values["current"].upper():
            raise self._fail(f"mode read back {mode!r}, expected {t.mode_values['current']!r} (current mode)")
        tol = self.cfg.readback_tolerance_rel
        for what, query, want in (
            ("gain", t.gain_query, gain_a_per_v),
            ("current limit", t.current_limit_query, current_limit_a),
            ("voltage limit", t.voltage_limit_query, voltage_limit_v),
        ):
            have = self._query_float(query)
            if abs(have - want) > tol * abs(want):
                raise self._fail(f"{what} read back {have!r}, asked {want!r} (tolerance {tol:.1%})")
        self.applied = {
            "mode": mode,
            "gain_a_per_v": gain_a_per_v,
            "current_limit_a": current_limit_a,
            "voltage_limit_v": voltage_limit_v,
        }

    def set_output(self, on: bool) -> None:
        t = self.table
        if on:
            faults = self.faults()
            if faults:
                raise self._fail(f"refusing to switch on with active faults: {'; '.join(faults)}")
        self._write(t.output_set.format(t.output_values["on" if on else "off"]))
        state = self._read_output()
        if state != bool(on):
            errors = self.errors()
            raise self._fail(
                f"output read back {'on' if state else 'off'} after switching "
                f"{'on' if on else 'off'}" + (f" ({'; '.join(errors)})" if errors else "")
            )
        self._on = state

    def _read_output(self) -> bool:
        t = self.table
        text = self._query(t.output_query).upper()
        if text == t.output_values["on"].upper() or text in ("ON", "1"):
            return True
        if text == t.output_values["off"].upper() or text in ("OFF", "0"):
            return False
        raise self._fail(
            f"output state {text!r} is neither {t.output_values['on']!r} nor {t.output_values['off']!r}"
        )

    def output_on(self) -> bool:
        return self._on

    def errors(self) -> list[str]:
        """Drain the error queue (at most 16 entries)."""
        out = []
        for _ in range(16):
            text = self._query(self.table.error_query)
            if text.startswith(self.table.no_error_prefix) or not text:
                break
            out.append(text)
        return out

    def status_faults(self) -> list[str]:
        text = self._query(self.table.status_query)
        try:
            word = int(float(text))
        except ValueError:
            raise self._fail(f"status {text!r} is not an integer") from None
        names = [self.table.status_bits.get(b, f"status bit {b}") for b in range(64) if word >> b & 1]
        return names

    def faults(self) -> list[str]:
        """Status-register faults and queued errors; a fault while on switches the output off."""
        faults = self.status_faults() + self.errors()
        if faults and self._on:
            self._emergency_off()
        return faults

    def clear_faults(self) -> list[str]:
        """Send the clear-status command (after the cause is removed); returns faults still active."""
        self._write(self.table.clear_status)
        return self.status_faults() + self.errors()

    def identity(self) -> str:
        return self._identity

    def device_identity(self) -> dict[str, str]:
        """The *IDN? answer as fields (manufacturer, model, serial, firmware); {} before open."""
        return parse_idn(self._identity) if self._identity else {}


def parse_template(template: str) -> re.Pattern:
    """A regex matching ``template`` with its one placeholder captured (used by fakes and tests)."""
    parts = []
    for literal, fieldname, spec, _conv in string.Formatter().parse(template):
        parts.append(re.escape(literal))
        if fieldname is not None:
            parts.append(r"(\S+)")
    return re.compile("^" + "".join(parts) + "$")
