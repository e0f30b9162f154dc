"""A Python BP4610 where state interacts, speaking the command table's strings.

pyvisa-sim stores values only; this fake adds what a real amplifier does with them:

* the mode cannot change while the output is on (error -221, settings conflict);
* values beyond the ratings are refused (error -222, data out of range) and leave the old value;
* a latched fault (``inject_fault``) switches the output off, shows in the status register, and
  refuses output-on (error -200) until the cause is gone (``clear_fault``) and ``*CLS`` is sent;
* unknown commands queue error -113.

Fault knobs for the adapter's failure paths: ``absent`` (factory raises as VISA would), ``idn``,
``fail_writes_after`` (writes raise after N), ``fail_next_writes`` (a glitch), ``timeout_queries`` (queries raise a timeout),
``gain_readback_scale`` (read-back differs from what was set).

It is a *resource*: ``write(str)``, ``query(str) -> str``, ``close()``; use ``factory`` as the
adapter's ``resource_factory``.
"""

from __future__ import annotations

from drivers.lab.bp4610 import CommandTable, parse_template

try:
    from pyvisa import constants as _vc
    from pyvisa.errors import VisaIOError

    def _timeout_error():
        return VisaIOError(_vc.StatusCode.error_timeout)

    def _io_error():
        return VisaIOError(_vc.StatusCode.error_io)
except ImportError:  # pragma: no cover

    def _timeout_error():
        return TimeoutError("VI_ERROR_TMO")

    def _io_error():
        return OSError("VI_ERROR_IO")


class FakeBp4610:
    RATED_CURRENT_A = 10.5
    RATED_VOLTAGE_V = 63.0

    def __init__(self, table: CommandTable):
        self.t = table
        self.idn = "NF Corporation,BP4610,FAKE0001,1.00"
        self.mode = table.mode_values["voltage"]
        self.gain = 1.0
        self.current_limit = 10.5
        self.voltage_limit = 63.0
        self.output = False
        self.fault_bits = 0  # latched status bits
        self.fault_cause = False  # the cause is still present
        self.errors: list[str] = []
        self.writes: list[str] = []
        self.closed = False
        # failure knobs
        self.absent = False
        self.fail_writes_after: int | None = None  # every write after the Nth fails (link gone)
        self.fail_next_writes = 0  # the next N writes fail (a glitch)
        self.timeout_queries = False
        self.gain_readback_scale = 1.0
        self._setters = {
            name: parse_template(getattr(table, name))
            for name in ("mode_set", "gain_set", "current_limit_set", "voltage_limit_set", "output_set")
        }

    # --- test controls ---------------------------------------------------------------------

    def inject_fault(self, bit: int = 2) -> None:
        """A protection trip (default: over-temperature): output off, bit latched."""
        self.fault_bits |= 1 << bit
        self.fault_cause = True
        self.output = False

    def clear_fault(self) -> None:
        self.fault_cause = False

    def factory(self, cfg=None):
        if self.absent:
            from drivers.interface import RigError

            raise RigError(f"BP4610 at {getattr(cfg, 'resource', '?')}: cannot open: VI_ERROR_RSRC_NFOUND")
        self.closed = False
        return self

    # --- resource surface ------------------------------------------------------------------

    def write(self, cmd: str) -> int:
        if self.closed:
            raise _io_error()
        if self.fail_writes_after is not None and len(self.writes) >= self.fail_writes_after:
            raise _io_error()
        if self.fail_next_writes > 0:
            self.fail_next_writes -= 1
            raise _io_error()
        self.writes.append(cmd)
        self._execute(cmd)
        return len(cmd)

    def query(self, cmd: str) -> str:
        if self.closed:
            raise _io_error()
        if self.timeout_queries:
            raise _timeout_error()
        t = self.t
        if cmd == t.identify:
            return self.idn
        if cmd == t.mode_query:
            return self.mode
        if cmd == t.gain_query:
            return f"{self.gain * self.gain_readback_scale:g}"
        if cmd == t.current_limit_query:
            return f"{self.current_limit:g}"
        if cmd == t.voltage_limit_query:
            return f"{self.voltage_limit:g}"
        if cmd == t.output_query:
            return t.output_values["on" if self.output else "off"]
        if cmd == t.error_query:
            return self.errors.pop(0) if self.errors else '0,"No error"'
        if cmd == t.status_query:
            return str(self.fault_bits)
        self.errors.append('-113,"Undefined header"')
        raise _timeout_error()  # a real instrument does not answer an unknown query

    def close(self) -> None:
        self.closed = True

    # --- the instrument --------------------------------------------------------------------

    def _execute(self, cmd: str) -> None:
        t = self.t
        if cmd == t.clear_status:
            if not self.fault_cause:
                self.fault_bits = 0
            self.errors.clear()
            return
        for name, pattern in self._setters.items():
            m = pattern.match(cmd)
            if m:
                getattr(self, "_" + name)(m.group(1))
                return
        self.errors.append('-113,"Undefined header"')

    def _number(self, text: str) -> float | None:
        try:
            return float(text)
        except ValueError:
            self.errors.append('-104,"Data type error"')
            return None

    def _mode_set(self, word: str) -> None:
        if word not in self.t.mode_values.values():
            self.errors.append('-224,"Illegal parameter value"')
        elif self.output and word != self.mode:
            self.errors.append('-221,"Settings conflict; switch the output off to change mode"')
        else:
            self.mode = word

    def _gain_set(self, text: str) -> None:
        v = self._number(text)
        if v is not None:
            if 0.01 <= v <= 10.0:
                self.gain = v
            else:
                self.errors.append('-222,"Data out of range"')

    def _current_limit_set(self, text: str) -> None:
        v = self._number(text)
        if v is not None:
            if 0.1 <= v <= self.RATED_CURRENT_A:
                self.current_limit = v
            else:
                self.errors.append('-222,"Data out of range"')

    def _voltage_limit_set(self, text: str) -> None:
        v = self._number(text)
        if v is not None:
            if 1.0 <= v <= self.RATED_VOLTAGE_V:
                self.voltage_limit = v
            else:
                self.errors.append('-222,"Data out of range"')

    def _output_set(self, word: str) -> None:
        if word == self.t.output_values["on"]:
            if self.fault_bits:
                self.errors.append('-200,"Execution error; protection latched"')
            else:
                self.output = True
        elif word == self.t.output_values["off"]:
            self.output = False
        else:
            self.errors.append('-224,"Illegal parameter value"')
