"""cRIO analog I/O through ``nifpga`` on an NI Linux Real-Time target (Python runs on the cRIO).

Register and DMA FIFO names come from configuration and are checked against the bitfile before a
session opens (a ConfigError lists what the bitfile has). Modes ``registers`` and ``fifo``, the
FPGA watchdog and the encoder registers: docs/LAB.md, "The cRIO FPGA adapter".
nifpga is imported lazily; it needs NI-RIO's libNiFpga on the target.
"""

from __future__ import annotations

import math
from pathlib import Path
from dataclasses import dataclass, field
from typing import Any, Mapping

from ssgmt_rt.config import ConfigError, bounds

from ..interface import Flag, RigError
from .common import ChannelConfig, EncoderConfig, SplitAnalogIO, load_factory, require, scale_inputs


@dataclass(frozen=True)
class CrioFpgaConfig:
    """``rig.crio.fpga``: the bitfile, the resource and the names of its registers and FIFOs."""

    bitfile: str = "ssgmt_io.lvbitx"
    resource: str = "RIO0"
    session_factory: str = "nifpga:Session"
    mode: str = field(default="registers", metadata=bounds(choices=("registers", "fifo")))
    sample_counter: str = "Sample Count"
    heartbeat_control: str = "Host Heartbeat"
    watchdog_ms_control: str = "Watchdog ms"
    enable_control: str = "Output Enable"
    rearm_control: str = "Rearm"
    tripped_indicator: str = "Watchdog Tripped"
    ai_fifo: str | None = None
    ao_fifo: str | None = None
    fifo_depth: int = field(default=1024, metadata=bounds(ge=2))
    timeout_ms: int = field(default=5, metadata=bounds(ge=0))
    watchdog_ms: int = field(default=20, metadata=bounds(ge=1, le=65535))
    max_lost: int = field(default=3, metadata=bounds(ge=0))
    max_stale: int = field(default=3, metadata=bounds(ge=0))

    def validate(self) -> None:
        if self.mode == "fifo" and not (self.ai_fifo and self.ao_fifo):
            raise ConfigError("ai_fifo", "fifo mode needs both ai_fifo and ao_fifo")


class CrioFpga(SplitAnalogIO):
    """The cRIO's FPGA through an nifpga Session (``session_factory(bitfile=..., resource=...)``)."""

    def __init__(
        self,
        inputs: Mapping[str, ChannelConfig],
        outputs: Mapping[str, ChannelConfig],
        config: CrioFpgaConfig,
        *,
        period_s: float = 1e-3,
        prefix: str = "rig.crio",
        session_factory=None,
        encoder: EncoderConfig | None = None,
    ):
        self.inputs, self.outputs, self.cfg, self.prefix = dict(inputs), dict(outputs), config, prefix
        self.encoder = encoder
        #: the encoder's latched values of the last read (count, index latch, index count, age_us)
        self.encoder_raw: tuple[int, int, int, int] = (0, 0, 0, 0)
        self.period_s = period_s  # the FPGA's acquisition period: t_s = sample counter x period
        need = "slot" if config.mode == "fifo" else "register"
        for kind, chans in (("inputs", self.inputs), ("outputs", self.outputs)):
            for name, ch in chans.items():
                if need == "slot" and ch.slot is None:
                    raise ConfigError(f"{prefix}.{kind}.{name}.slot", "is required in fifo mode")
                if need == "register" and not ch.register:
                    raise ConfigError(f"{prefix}.{kind}.{name}.register", "is required in registers mode")
        self._factory = session_factory
        self._session = None
        self._beat = 0
        self._sent_since_receive = False
        self._enabled = False
        self._rearm_pending = False
        self._ao_v = {name: ch.safe_v for name, ch in self.outputs.items()}
        self._last_count: int | None = None
        self._last_inputs = {name: math.nan for name in self.inputs}
        self._consecutive_stale = 0
        self._consecutive_lost = 0
        self.counters = {"ticks": 0, "stale": 0, "lost": 0, "overruns": 0}
        self._nifpga = None

    @property
    def name(self) -> str:
        return f"cRIO FPGA {self.cfg.resource}"

    # --- bitfile check -----------------------------------------------------------------------

    def check_bitfile(self):
        """Every configured name must exist in the bitfile, with the right direction."""
        nifpga = require("nifpga", "nifpga", "the cRIO FPGA transport")
        key = f"{self.prefix}.fpga.bitfile"
        try:
            bitfile = nifpga.Bitfile(self.cfg.bitfile)
            self._signature = str(getattr(bitfile, "signature", "") or "")
        except FileNotFoundError:
            raise ConfigError(key, f"no such file: {self.cfg.bitfile}") from None
        except Exception as exc:
            raise ConfigError(key, f"cannot parse {self.cfg.bitfile}: {exc}") from None
        regs, fifos = bitfile.registers, bitfile.fifos
        c = self.cfg
        wanted: list[tuple[str, str, bool]] = [  # (config key, register name, must be indicator)
            (f"{self.prefix}.fpga.sample_counter", c.sample_counter, True),
            (f"{self.prefix}.fpga.tripped_indicator", c.tripped_indicator, True),
            (f"{self.prefix}.fpga.heartbeat_control", c.heartbeat_control, False),
            (f"{self.prefix}.fpga.watchdog_ms_control", c.watchdog_ms_control, False),
            (f"{self.prefix}.fpga.enable_control", c.enable_control, False),
            (f"{self.prefix}.fpga.rearm_control", c.rearm_control, False),
        ]
        if self.encoder is not None:
            e = self.encoder
            wanted += [
                (f"{self.prefix}.encoder.{k}", getattr(e, k), True)
                for k in ("count_register", "index_latch_register", "index_count_register", "age_register")
            ]
        if c.mode == "registers":
            wanted += [
                (f"{self.prefix}.inputs.{n}.register", ch.register, True) for n, ch in self.inputs.items()
            ]
            wanted += [
                (f"{self.prefix}.outputs.{n}.register", ch.register, False) for n, ch in self.outputs.items()
            ]
        for cfg_key, reg, indicator in wanted:
            if reg not in regs:
                raise ConfigError(
                    cfg_key,
                    f"register {reg!r} is not in {self.cfg.bitfile} (registers: {', '.join(sorted(regs))})",
                )
            if regs[reg].is_indicator != indicator:
                want, have = ("an indicator", "a control") if indicator else ("a control", "an indicator")
                raise ConfigError(cfg_key, f"register {reg!r} must be {want}, but the bitfile has {have}")
        if c.mode == "fifo":
            for cfg_key, fifo in (
                (f"{self.prefix}.fpga.ai_fifo", c.ai_fifo),
                (f"{self.prefix}.fpga.ao_fifo", c.ao_fifo),
            ):
                if fifo not in fifos:
                    raise ConfigError(
                        cfg_key,
                        f"DMA FIFO {fifo!r} is not in {self.cfg.bitfile} "
                        f"(FIFOs: {', '.join(sorted(fifos)) or 'none'})",
                    )
        return bitfile

    # --- lifecycle -------------------------------------------------------------------------

    def open(self) -> None:
        if self._session is not None:
            return
        self.check_bitfile()
        self._nifpga = require("nifpga", "nifpga", "the cRIO FPGA transport")
        factory = self._factory or load_factory(
            self.cfg.session_factory, f"{self.prefix}.fpga.session_factory", "the cRIO FPGA transport"
        )
        try:
            self._session = factory(bitfile=self.cfg.bitfile, resource=self.cfg.resource)
        except Exception as exc:
            raise RigError(
                f"{self.name}: cannot open an FPGA session with {self.cfg.bitfile}: {exc} "
                "(NI-RIO installed? resource name right?)"
            ) from None
        try:
            self._reg(self.cfg.enable_control).write(False)
            self._reg(self.cfg.watchdog_ms_control).write(self.cfg.watchdog_ms)
            self._write_outputs(safe=True)
            if self.cfg.mode == "fifo":
                for f in (self.cfg.ai_fifo, self.cfg.ao_fifo):
                    fifo = self._session.fifos[f]
                    fifo.configure(self.cfg.fifo_depth)
                    fifo.start()
                ai = self._session.fifos[self.cfg.ai_fifo]  # drop what the open produced
                left = ai.read(0, 0).elements_remaining
                if left:
                    ai.read(left, 0)
            self._last_count = None
        except RigError:
            self.close()
            raise
        except Exception as exc:
            self.close()
            raise RigError(f"{self.name}: setting up the FPGA failed: {exc}") from None

    def close(self) -> None:
        s, self._session = self._session, None
        if s is None:
            return
        self._session = s
        try:
            self._enabled = False
            self._reg(self.cfg.enable_control).write(False)
            self._write_outputs(safe=True)
        except Exception:
            pass
        self._session = None
        try:
            s.close()
        except Exception:
            pass

    # --- helpers ---------------------------------------------------------------------------

    def _reg(self, name: str):
        try:
            return self._session.registers[name]
        except KeyError:
            raise RigError(f"{self.name}: the session has no register {name!r}") from None

    def _fpga_call(self, what: str, fn, *args):
        try:
            return fn(*args)
        except Exception as exc:
            raise RigError(f"{self.name}: {what} failed: {exc}") from None

    def _write_outputs(self, safe: bool = False) -> None:
        c = self.cfg
        self._beat = (self._beat + 1) & 0xFFFFFFFF
        if c.mode == "registers":
            for name, ch in self.outputs.items():
                v = ch.safe_v if safe or not self._enabled else self._ao_v[name]
                self._fpga_call(f"writing {ch.register!r}", self._reg(ch.register).write, v)
        else:
            n = max(ch.slot for ch in self.outputs.values()) + 1
            block = [0.0] * n
            for name, ch in self.outputs.items():
                block[ch.slot] = ch.safe_v if safe or not self._enabled else self._ao_v[name]
            self._fpga_call(
                f"writing FIFO {c.ao_fifo!r}", self._session.fifos[c.ao_fifo].write, block, c.timeout_ms
            )
        if self._rearm_pending and self._enabled:
            self._fpga_call("rearm", self._reg(c.rearm_control).write, True)
            self._rearm_pending = False
        else:
            self._fpga_call("rearm", self._reg(c.rearm_control).write, False)
        self._fpga_call("heartbeat", self._reg(c.heartbeat_control).write, self._beat)
        self._sent_since_receive = True

    # --- per tick --------------------------------------------------------------------------

    def set_enabled(self, on: bool) -> None:
        if on and not self._enabled:
            self._rearm_pending = True
        self._enabled = bool(on)
        if self._session is not None:
            self._fpga_call("output enable", self._reg(self.cfg.enable_control).write, bool(on))

    def send(self, outputs: dict[str, float]) -> None:
        if self._session is None:
            raise RigError(f"{self.name}: not open")
        for name, value in outputs.items():
            ch = self.outputs.get(name)
            if ch is None:
                raise ValueError(f"{self.name}: unknown output channel {name!r}")
            v = ch.to_volts(float(value))
            if not math.isfinite(v):
                raise ValueError(f"{self.name}: output {name!r} must be finite, got {value!r}")
            self._ao_v[name] = min(max(v, ch.min_v), ch.max_v)
        self._write_outputs()

    def receive(self) -> tuple[dict[str, float], Flag, int, float]:
        if self._session is None:
            raise RigError(f"{self.name}: not open")
        if not self._sent_since_receive:
            self._write_outputs()  # heartbeat
        self._sent_since_receive = False
        c = self.cfg
        self.counters["ticks"] += 1
        flags = Flag.NONE
        if c.mode == "registers":
            volts = {
                name: float(self._fpga_call(f"reading {ch.register!r}", self._reg(ch.register).read))
                for name, ch in self.inputs.items()
            }
        else:
            n = max(ch.slot for ch in self.inputs.values()) + 1
            fifo = self._session.fifos[c.ai_fifo]
            try:
                got = fifo.read(n, c.timeout_ms)
            except Exception as exc:
                if type(exc).__name__ != "FifoTimeoutError":
                    raise RigError(f"{self.name}: reading FIFO {c.ai_fifo!r} failed: {exc}") from None
                self.counters["lost"] += 1
                self._consecutive_lost += 1
                if self._consecutive_lost > c.max_lost:
                    raise RigError(
                        f"{self.name}: {self._consecutive_lost} consecutive samples lost "
                        f"(FIFO {c.ai_fifo!r} timed out after {c.timeout_ms} ms each; "
                        f"limit {c.max_lost})"
                    ) from None
                last = self._last_count or 0
                return dict(self._last_inputs), Flag.STALE | Flag.IO_ERROR, last, last * self.period_s
            self._consecutive_lost = 0
            data = list(got.data)
            while got.elements_remaining >= n:  # behind: keep the newest block
                self.counters["overruns"] += 1
                got = fifo.read(n, 0)
                data = list(got.data)
            volts = {name: float(data[ch.slot]) for name, ch in self.inputs.items()}
        count = int(self._fpga_call("reading the sample counter", self._reg(c.sample_counter).read))
        if self._last_count is not None and count == self._last_count:
            self.counters["stale"] += 1
            self._consecutive_stale += 1
            flags |= Flag.STALE
            if self._consecutive_stale > c.max_stale:
                raise RigError(
                    f"{self.name}: stale data: {c.sample_counter!r} stayed at {count} for "
                    f"{self._consecutive_stale} reads (limit {c.max_stale})"
                )
        else:
            self._consecutive_stale = 0
        self._last_count = count
        if self._fpga_call("reading the watchdog", self._reg(c.tripped_indicator).read):
            flags |= Flag.WATCHDOG_TRIPPED
        if self.encoder is not None:
            e = self.encoder
            self.encoder_raw = tuple(
                int(self._fpga_call(f"reading {r!r}", self._reg(r).read))
                for r in (e.count_register, e.index_latch_register, e.index_count_register, e.age_register)
            )
        values, range_flags = scale_inputs(self.inputs, volts)
        self._last_inputs = values
        return values, flags | range_flags, count, count * self.period_s

    def device_identity(self) -> dict[str, Any]:
        """What the host knows of the target: the FPGA resource, the bitfile and its signature
        (the compiled FPGA personality; a different build has another)."""
        return {
            "transport": "fpga",
            "resource": self.cfg.resource,
            "bitfile": Path(self.cfg.bitfile).name,
            "signature": getattr(self, "_signature", ""),
        }

    def status(self) -> dict[str, Any]:
        return {
            "transport": "fpga",
            "resource": self.cfg.resource,
            "bitfile": self.cfg.bitfile,
            "mode": self.cfg.mode,
            "enabled": self._enabled,
            "last_sample_count": self._last_count,
            **self.counters,
        }
