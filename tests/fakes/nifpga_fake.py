"""A fake ``nifpga.Session`` over a fake FPGA target, built from a real ``.lvbitx`` description.

``write_lvbitx(path, ...)`` writes a minimal bitfile that the real ``nifpga.Bitfile`` parser reads
(registers with their types and directions, DMA FIFOs). ``FakeSession(bitfile, resource)`` has the
call surface the adapter uses: ``registers[name].read()/.write(v)``, ``fifos[name].configure(depth)
/.start()/.stop()/.read(n, timeout_ms) -> (data, elements_remaining)/.write(data, timeout_ms)``,
``close()``; names come from the parsed bitfile, values are coerced to the register's type, a FIFO read
that cannot be satisfied raises nifpga's own ``FifoTimeoutError``, an unknown resource nifpga's
``ResourceNotFoundError``.

The target behaves like the FPGA VI described in drivers/lab/crio_fpga.py: each write of the host
heartbeat is one target period (the physics advances, the sample counter counts, AI registers and
the AI FIFO get a new acquisition); the watchdog trips when heartbeats stop for ``Watchdog ms``.
The physics is the same pluggable callable as the UDP fake's (slot-indexed volts in and out).
"""

from __future__ import annotations

import struct
import time
from collections import deque, namedtuple
from pathlib import Path
from xml.sax.saxutils import escape

import nifpga

ReadValues = namedtuple("ReadValues", ["data", "elements_remaining"])

# The FPGA VI the lab rig's fpga transport expects (names as in tests/fakes/lab-fakes-fpga.yaml).
AI_REGISTERS = [f"AI{k} (V)" for k in range(8)]
AO_REGISTERS = [f"AO{k} (V)" for k in range(4)]
DEFAULT_REGISTERS = (
    [(n, "SGL", True) for n in AI_REGISTERS]
    + [(n, "SGL", False) for n in AO_REGISTERS]
    + [
        ("Sample Count", "U32", True),
        ("Watchdog Tripped", "Boolean", True),
        ("Host Heartbeat", "U32", False),
        ("Watchdog ms", "U16", False),
        ("Output Enable", "Boolean", False),
        ("Rearm", "Boolean", False),
        # the spindle encoder's counter (drivers.lab.common.EncoderConfig defaults)
        ("Encoder Count", "I32", True),
        ("Encoder Index Latch", "I32", True),
        ("Encoder Index Count", "I32", True),
        ("Encoder Age us", "U32", True),
    ]
)
ENCODER_REGISTERS = ("Encoder Count", "Encoder Index Latch", "Encoder Index Count", "Encoder Age us")
DEFAULT_FIFOS = [("AI FIFO", "SGL"), ("AO FIFO", "SGL")]


def write_lvbitx(path: str | Path, registers=DEFAULT_REGISTERS, fifos=DEFAULT_FIFOS) -> Path:
    """A minimal .lvbitx: ``registers`` = [(name, type, is_indicator)], ``fifos`` = [(name, type)]."""
    regs = []
    for i, (name, tp, indicator) in enumerate(registers):
        inner = f"<{tp}><Name>{escape(name)}</Name></{tp}>"
        regs.append(
            f"<Register><Name>{escape(name)}</Name><Indicator>{str(indicator).lower()}</Indicator>"
            f"<Datatype>{inner}</Datatype><Offset>{98304 + 4 * i}</Offset>"
            f"<Internal>false</Internal><AccessMayTimeout>false</AccessMayTimeout></Register>"
        )
    chans = [
        f'<Channel name="{escape(name)}"><Number>{i}</Number><DataType><SubType>{tp}</SubType>'
        f"</DataType></Channel>"
        for i, (name, tp) in enumerate(fifos)
    ]
    xml = (
        '<?xml version="1.0" encoding="UTF-8"?><Bitfile><SignatureRegister>'
        "0123456789ABCDEF0123456789ABCDEF</SignatureRegister><Project><CompilationResultsTree>"
        "<CompilationResults><NiFpga><BaseAddressOnDevice>0</BaseAddressOnDevice>"
        f"<DmaChannelAllocationList>{''.join(chans)}</DmaChannelAllocationList></NiFpga>"
        "</CompilationResults></CompilationResultsTree></Project>"
        f"<VI><RegisterList>{''.join(regs)}</RegisterList></VI></Bitfile>"
    )
    path = Path(path)
    path.write_text(xml)
    return path


class FakeFpgaTarget:
    """The FPGA VI: registers by name, FIFOs, watchdog, and the physics behind the AI."""

    def __init__(self, physics, inputs, outputs, period_s: float = 1e-3):
        self.physics, self.inputs, self.outputs, self.period_s = physics, inputs, outputs, period_s
        self.values: dict[str, object] = {}
        self.ai_fifo: deque = deque()
        self.ao_block: list[float] | None = None
        self.count = 0
        self.last_beat_t: float | None = None
        self.tripped = False
        # fault knobs
        self.freeze_after: int | None = None  # sample counter and AI stop (stale)
        self.drop_fifo_every = 0  # no AI FIFO block every Nth period (lost)
        self.overrange_slot: int | None = None

    def reset(self, registers) -> None:
        self.types = {name: reg.datatype for name, reg in registers.items()}
        for name, reg in registers.items():
            self.values[name] = False if reg.datatype is nifpga.DataType.Bool else 0
        self.ai_fifo.clear()
        self.count = 0
        self.tripped = False
        self.last_beat_t = None
        self.physics.reset()

    def heartbeat(self) -> None:
        now = time.monotonic()
        wd = int(self.values.get("Watchdog ms", 0) or 0)
        if self.last_beat_t is not None and wd and (now - self.last_beat_t) * 1e3 > wd:
            self.tripped = True
        self.last_beat_t = now
        enabled = bool(self.values.get("Output Enable"))
        if self.tripped and enabled and self.values.get("Rearm"):
            self.tripped = False
        live = enabled and not self.tripped
        ao = [0.0] * 4
        for name, ch in self.outputs.items():
            if not live:
                v = ch.safe_v
            elif self.ao_block is not None:
                v = self.ao_block[ch.slot]
            else:
                v = float(self.values.get(ch.register, 0.0))
            ao[ch.slot] = v
        if self.freeze_after is not None and self.count >= self.freeze_after:
            return
        ai = self.physics.step(ao, enabled)
        if self.overrange_slot is not None:
            ai[self.overrange_slot] = 99.0
        self.count += 1
        self.values["Sample Count"] = self.count
        self.values["Watchdog Tripped"] = self.tripped
        for name, ch in self.inputs.items():
            if ch.register:
                self.values[ch.register] = _sgl(ai[ch.slot])
        enc = getattr(self.physics, "encoder", None)
        if enc is not None:
            for reg, v in zip(ENCODER_REGISTERS, enc):
                if reg in self.values:
                    self.values[reg] = _int_of(self.types[reg], v)
        if not (self.drop_fifo_every and self.count % self.drop_fifo_every == 0):
            n = max(ch.slot for ch in self.inputs.values()) + 1
            self.ai_fifo.extend(_sgl(v) for v in ai[:n])


TARGETS: dict[str, FakeFpgaTarget] = {}


def install(resource: str, target: FakeFpgaTarget) -> FakeFpgaTarget:
    TARGETS[resource] = target
    return target


def _int_of(dt, v: int) -> int:
    """A 32-bit integer as an indicator of type ``dt`` reads back: I32 signed, U32 unsigned."""
    v = int(v) & 0xFFFFFFFF
    return v - (1 << 32) if dt is nifpga.DataType.I32 and v >= 1 << 31 else v


def _sgl(v: float) -> float:
    return struct.unpack(">f", struct.pack(">f", float(v)))[0]


class FakeRegister:
    def __init__(self, session: "FakeSession", reg):
        self._s, self._reg = session, reg
        self.name = reg.name
        self.datatype = reg.datatype

    def read(self):
        self._s._check_open()
        return self._s.target.values[self.name]

    def write(self, data) -> None:
        self._s._check_open()
        dt = self.datatype
        if dt is nifpga.DataType.Bool:
            if not isinstance(data, (bool, int)):
                raise TypeError(f"{self.name}: Bool register, got {data!r}")
            value = bool(data)
        elif dt in (nifpga.DataType.Sgl, nifpga.DataType.Dbl):
            value = _sgl(data) if dt is nifpga.DataType.Sgl else float(data)
        else:
            if isinstance(data, float) and not data.is_integer():
                raise TypeError(f"{self.name}: {dt} register, got {data!r}")
            bits = int(str(dt)[1:])
            value = int(data) & ((1 << bits) - 1)
        self._s.target.values[self.name] = value
        if self.name == self._s.heartbeat:
            self._s.target.heartbeat()


class FakeFifo:
    def __init__(self, session: "FakeSession", name: str):
        self._s, self.name = session, name
        self.depth = 0
        self.started = False

    def configure(self, requested_depth: int) -> int:
        self.depth = int(requested_depth)
        return self.depth

    def start(self) -> None:
        self.started = True

    def stop(self) -> None:
        self.started = False

    def read(self, number_of_elements: int, timeout_ms: int = 0) -> ReadValues:
        self._s._check_open()
        q = self._s.target.ai_fifo
        if number_of_elements and len(q) < number_of_elements:
            raise nifpga.FifoTimeoutError(
                "NiFpga_ReadFifoSgl",
                ["session", "fifo", "data", "number of elements", "timeout", "elements remaining"],
                (0, self.name, None, number_of_elements, timeout_ms, None),
            )
        data = [q.popleft() for _ in range(number_of_elements)]
        return ReadValues(data, len(q))

    def write(self, data, timeout_ms: int = 0) -> int:
        self._s._check_open()
        self._s.target.ao_block = [_sgl(v) for v in data]
        return self.depth


class FakeSession:
    """``nifpga.Session(bitfile, resource)`` over :data:`TARGETS`."""

    def __init__(self, bitfile, resource, no_run: bool = False, reset_if_last_session_on_exit=False, **kw):
        if not isinstance(bitfile, nifpga.Bitfile):
            bitfile = nifpga.Bitfile(bitfile)
        target = TARGETS.get(resource)
        if target is None:
            raise nifpga.ResourceNotFoundError(
                "NiFpga_Open",
                ["bitfile", "signature", "resource", "attribute", "session"],
                (bitfile.filepath, bitfile.signature, resource, 0, None),
            )
        self.target = target
        self.heartbeat = "Host Heartbeat"
        self.registers = {
            name: FakeRegister(self, reg) for name, reg in bitfile.registers.items() if not reg.is_internal()
        }
        self.fifos = {name: FakeFifo(self, name) for name in bitfile.fifos}
        target.reset(self.registers)
        self._open = True

    def _check_open(self) -> None:
        if not self._open:
            raise nifpga.InvalidSessionError("NiFpga_ReadU32", ["session"], (0,))

    def close(self, reset_if_last_session: bool = False) -> None:
        self._open = False
