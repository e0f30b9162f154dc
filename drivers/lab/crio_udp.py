"""cRIO analog I/O over UDP: one fixed-layout binary frame each way per tick.

For targets that cannot run Python (the paper's cRIO-9082 runs LabVIEW RT on Phar Lap ETS), a small
I/O server on the target exchanges frames with this adapter. The layout, the sequence numbers, the
watchdog and the safe-output rule are specified in ``docs/CRIO-FRAMES.md``; :mod:`frame` functions
below are that document in code (the fake server in ``tests/fakes/crio_server.py`` uses them too).

Per tick: ``send`` transmits a command frame (the AO volts); ``receive`` waits for the target's
sample frame that answers it. Each command frame gets exactly one sample frame in reply, so if
``receive`` is called when the last command was already answered, it first re-sends the last outputs
as a new command frame (the heartbeat). A missing reply (timeout) gives a sample flagged
STALE | IO_ERROR with the previous values; more than ``max_lost`` in a row is a RigError. A reply
whose target sample counter did not advance is flagged STALE; more than ``max_stale`` in a row is a
RigError.
"""

from __future__ import annotations

import math
import select
import socket
import struct
import time
from dataclasses import dataclass, field
from typing import Any, Mapping

from ssgmt_rt.config import ConfigError, bounds

from ..interface import Flag, RigError
from .common import ChannelConfig, SplitAnalogIO, scale_inputs

# ----------------------------------------------------------------------------------------------
# Frame layout (docs/CRIO-FRAMES.md). Big-endian ("network order", LabVIEW's flatten default).
# ----------------------------------------------------------------------------------------------
VERSION = 2  # 2: the sample frame gained the encoder block (72 -> 88 bytes)
N_AO = 4
N_AI = 8
CMD_MAGIC = 0x53534743  # b"SSGC"
SAMPLE_MAGIC = 0x53534753  # b"SSGS"
CMD_FORMAT = ">IHHIIHH4f"  # magic, version, flags, seq, ack, watchdog_ms, reserved, ao[4]
# magic, version, status, seq, cmd_seq, t_us, ai[8], ao_applied[4],
# encoder: count, count at the last index, index count, age (us)
SAMPLE_FORMAT = ">IHHIIQ8f4fiiiI"
CMD_SIZE = struct.calcsize(CMD_FORMAT)  # 36
SAMPLE_SIZE = struct.calcsize(SAMPLE_FORMAT)  # 88

# Command flags (host -> target)
CMD_ENABLE = 1 << 0  # outputs may follow ao[]; clear: target drives every AO to its safe value
CMD_REARM = 1 << 1  # leave the tripped state (set only in the first frame after enabling)

# Sample status bits (target -> host)
ST_WATCHDOG_TRIPPED = 1 << 0  # no command frame within watchdog_ms: AO at safe values (latched)
ST_OUTPUT_LIVE = 1 << 1  # AO follow the commands (enabled, not tripped)
ST_AI_OVERRANGE = 1 << 2  # a C-series module reported over-range on some AI
ST_LATE = 1 << 3  # the target's loop overran since the previous sample frame
ST_CMD_GAP = 1 << 4  # the target saw a gap in the command sequence numbers
ST_BAD_FRAME = 1 << 5  # the target dropped a malformed command frame since the previous

assert CMD_SIZE == 36 and SAMPLE_SIZE == 88


@dataclass(frozen=True)
class CommandFrame:
    seq: int
    ack: int
    flags: int
    watchdog_ms: int
    ao_v: tuple[float, ...]


@dataclass(frozen=True)
class SampleFrame:
    status: int
    seq: int
    cmd_seq: int
    t_us: int
    ai_v: tuple[float, ...]
    ao_v: tuple[float, ...]
    enc_count: int = 0  # i32 position counter latched for this acquisition (wraps)
    enc_index_latch: int = 0  # i32 position counter at the last index pulse
    enc_index_count: int = 0  # i32 index pulses, +1 forward, -1 reverse
    enc_age_us: int = 0  # u32 from the counter latch to the acquisition (t_us)


def pack_command(frame: CommandFrame) -> bytes:
    ao = list(frame.ao_v) + [0.0] * (N_AO - len(frame.ao_v))
    return struct.pack(
        CMD_FORMAT,
        CMD_MAGIC,
        VERSION,
        frame.flags,
        frame.seq & 0xFFFFFFFF,
        frame.ack & 0xFFFFFFFF,
        frame.watchdog_ms,
        0,
        *ao,
    )


def unpack_command(data: bytes) -> CommandFrame:
    if len(data) != CMD_SIZE:
        raise ValueError(f"command frame must be {CMD_SIZE} bytes, got {len(data)}")
    magic, version, flags, seq, ack, wd, _res, *ao = struct.unpack(CMD_FORMAT, data)
    if magic != CMD_MAGIC:
        raise ValueError(f"bad command magic 0x{magic:08x}")
    if version != VERSION:
        raise ValueError(f"command frame version {version}, expected {VERSION}")
    return CommandFrame(seq, ack, flags, wd, tuple(ao))


def _i32(v: int) -> int:
    return ((int(v) + (1 << 31)) & 0xFFFFFFFF) - (1 << 31)


def pack_sample(frame: SampleFrame) -> bytes:
    ai = list(frame.ai_v) + [0.0] * (N_AI - len(frame.ai_v))
    ao = list(frame.ao_v) + [0.0] * (N_AO - len(frame.ao_v))
    return struct.pack(
        SAMPLE_FORMAT,
        SAMPLE_MAGIC,
        VERSION,
        frame.status,
        frame.seq & 0xFFFFFFFF,
        frame.cmd_seq & 0xFFFFFFFF,
        frame.t_us,
        *ai,
        *ao,
        _i32(frame.enc_count),
        _i32(frame.enc_index_latch),
        _i32(frame.enc_index_count),
        frame.enc_age_us & 0xFFFFFFFF,
    )


def unpack_sample(data: bytes) -> SampleFrame:
    if len(data) != SAMPLE_SIZE:
        raise ValueError(f"sample frame must be {SAMPLE_SIZE} bytes, got {len(data)}")
    magic, version, status, seq, cmd_seq, t_us, *rest = struct.unpack(SAMPLE_FORMAT, data)
    if magic != SAMPLE_MAGIC:
        raise ValueError(f"bad sample magic 0x{magic:08x} (not an SSGMT cRIO I/O server?)")
    if version != VERSION:
        raise ValueError(f"sample frame version {version}, this host speaks {VERSION}")
    return SampleFrame(
        status, seq, cmd_seq, t_us, tuple(rest[:N_AI]), tuple(rest[N_AI : N_AI + N_AO]), *rest[N_AI + N_AO :]
    )


# ----------------------------------------------------------------------------------------------
# The adapter
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class CrioUdpConfig:
    """``rig.crio.udp``: where the target's I/O server listens and how strict the host is."""

    host: str = "192.168.1.2"
    port: int = field(default=5005, metadata=bounds(ge=1, le=65535))
    local_host: str = "0.0.0.0"
    local_port: int = field(default=0, metadata=bounds(ge=0, le=65535))
    timeout_s: float = field(default=0.005, metadata=bounds(gt=0, le=10))  # per-tick reply wait
    open_timeout_s: float = field(default=1.0, metadata=bounds(gt=0, le=60))
    watchdog_ms: int = field(default=20, metadata=bounds(ge=1, le=65535))
    max_lost: int = field(default=3, metadata=bounds(ge=0))  # consecutive missing replies tolerated
    max_stale: int = field(default=3, metadata=bounds(ge=0))  # consecutive non-advancing samples
    ao_tolerance_v: float = field(default=1e-3, metadata=bounds(ge=0))  # applied-vs-commanded


class CrioUdp(SplitAnalogIO):
    """The host side of the frame protocol (docs/CRIO-FRAMES.md)."""

    def __init__(
        self, inputs: Mapping[str, ChannelConfig], outputs: Mapping[str, ChannelConfig], config: CrioUdpConfig
    ):
        for name, ch in list(inputs.items()) + list(outputs.items()):
            if ch.slot is None:
                raise ConfigError(f"rig.crio.inputs.{name}.slot", "is required for the UDP transport")
        for name, ch in inputs.items():
            if ch.slot >= N_AI:
                raise ConfigError(f"rig.crio.inputs.{name}.slot", f"must be < {N_AI} (frame has {N_AI} AI)")
        for name, ch in outputs.items():
            if ch.slot >= N_AO:
                raise ConfigError(f"rig.crio.outputs.{name}.slot", f"must be < {N_AO} (frame has {N_AO} AO)")
        self.inputs = dict(inputs)
        self.outputs = dict(outputs)
        self.cfg = config
        self._sock: socket.socket | None = None
        self._seq = 0
        self._ack = 0
        self._answered = True
        self._enabled = False
        self._rearm = False
        self._ao_v = self._safe_ao()
        self._last_inputs = {name: math.nan for name in self.inputs}
        self._last_sample_seq: int | None = None
        self._last_t_s = 0.0
        self._consecutive_lost = 0
        self._consecutive_stale = 0
        #: the encoder block of the last sample frame (count, index latch, index count, age_us)
        self.encoder_raw: tuple[int, int, int, int] = (0, 0, 0, 0)
        self.counters = {
            "sent": 0,
            "received": 0,
            "lost": 0,
            "stale": 0,
            "late_replies": 0,
            "bad_frames": 0,
            "target_late": 0,
            "target_cmd_gaps": 0,
            "ao_mismatch": 0,
        }

    @property
    def name(self) -> str:
        return f"cRIO UDP {self.cfg.host}:{self.cfg.port}"

    def _safe_ao(self) -> list[float]:
        ao = [0.0] * N_AO
        for ch in self.outputs.values():
            ao[ch.slot] = ch.safe_v
        return ao

    # --- lifecycle -------------------------------------------------------------------------

    def open(self) -> None:
        if self._sock is not None:
            return
        try:
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            sock.bind((self.cfg.local_host, self.cfg.local_port))
            sock.connect((self.cfg.host, self.cfg.port))
            sock.setblocking(False)
        except OSError as exc:
            raise RigError(f"{self.name}: cannot open UDP socket: {exc}") from None
        self._sock = sock
        self._ao_v = self._safe_ao()
        self._enabled = False
        try:
            self._send_frame()
            frame = self._wait_reply(self.cfg.open_timeout_s)
        except RigError:
            self.close()
            raise
        if frame is None:
            self.close()
            raise RigError(
                f"{self.name}: no reply within {self.cfg.open_timeout_s} s "
                "(is the target's I/O server running and reachable?)"
            )
        self._accept(frame)

    def close(self) -> None:
        sock, self._sock = self._sock, None
        if sock is None:
            return
        self._enabled = False
        self._ao_v = self._safe_ao()
        try:  # best effort: tell the target to go safe now rather than after the watchdog
            sock.send(
                pack_command(
                    CommandFrame(self._seq + 1, self._ack, 0, self.cfg.watchdog_ms, tuple(self._ao_v))
                )
            )
        except OSError:
            pass
        sock.close()

    # --- per tick --------------------------------------------------------------------------

    def set_enabled(self, on: bool) -> None:
        if on and not self._enabled:
            self._rearm = True
        self._enabled = bool(on)

    def send(self, outputs: dict[str, float]) -> None:
        ao = list(self._ao_v)
        for name, value in outputs.items():
            ch = self.outputs.get(name)
            if ch is None:
                raise ValueError(
                    f"{self.name}: unknown output channel {name!r} (configured: {', '.join(self.outputs)})"
                )
            v = ch.to_volts(float(value))
            if not math.isfinite(v):
                raise ValueError(f"{self.name}: output {name!r} must be finite, got {value!r}")
            ao[ch.slot] = min(max(v, ch.min_v), ch.max_v)
        self._ao_v = ao
        self._send_frame()

    def receive(self) -> tuple[dict[str, float], Flag, int, float]:
        if self._sock is None:
            raise RigError(f"{self.name}: not open")
        if self._answered:  # heartbeat: every receive answers a fresh command
            self._send_frame()
        frame = self._wait_reply(self.cfg.timeout_s)
        if frame is None:
            self.counters["lost"] += 1
            self._consecutive_lost += 1
            if self._consecutive_lost > self.cfg.max_lost:
                raise RigError(
                    f"{self.name}: {self._consecutive_lost} consecutive frames lost "
                    f"(no reply within {self.cfg.timeout_s} s each; limit {self.cfg.max_lost})"
                )
            self._answered = True  # give up on that one; the next receive sends a fresh frame
            return (
                dict(self._last_inputs),
                Flag.STALE | Flag.IO_ERROR,
                self._last_sample_seq or 0,
                self._last_t_s,
            )
        return self._accept(frame)

    def _accept(self, frame: SampleFrame) -> tuple[dict[str, float], Flag, int, float]:
        self._consecutive_lost = 0
        flags = Flag.NONE
        if self._last_sample_seq is not None and frame.seq == self._last_sample_seq:
            self.counters["stale"] += 1
            self._consecutive_stale += 1
            flags |= Flag.STALE
            if self._consecutive_stale > self.cfg.max_stale:
                raise RigError(
                    f"{self.name}: stale data: the target's sample counter stayed at "
                    f"{frame.seq} for {self._consecutive_stale} frames (limit {self.cfg.max_stale})"
                )
        else:
            self._consecutive_stale = 0
        self._last_sample_seq = frame.seq
        self._ack = frame.seq
        if frame.status & ST_WATCHDOG_TRIPPED:
            flags |= Flag.WATCHDOG_TRIPPED
        if frame.status & (ST_AI_OVERRANGE | ST_BAD_FRAME):
            flags |= Flag.IO_ERROR
        if frame.status & ST_BAD_FRAME:
            self.counters["bad_frames"] += 1
        if frame.status & ST_LATE:
            self.counters["target_late"] += 1
        if frame.status & ST_CMD_GAP:
            self.counters["target_cmd_gaps"] += 1
        if frame.status & ST_OUTPUT_LIVE:
            for name, ch in self.outputs.items():
                if abs(frame.ao_v[ch.slot] - self._ao_v[ch.slot]) > self.cfg.ao_tolerance_v:
                    self.counters["ao_mismatch"] += 1
                    flags |= Flag.IO_ERROR
        volts = {name: frame.ai_v[ch.slot] for name, ch in self.inputs.items()}
        values, range_flags = scale_inputs(self.inputs, volts)
        self._last_inputs = values
        self._last_t_s = frame.t_us * 1e-6
        self.encoder_raw = (frame.enc_count, frame.enc_index_latch, frame.enc_index_count, frame.enc_age_us)
        return values, flags | range_flags, frame.seq, self._last_t_s

    # --- frames ----------------------------------------------------------------------------

    def _send_frame(self) -> None:
        if self._sock is None:
            raise RigError(f"{self.name}: not open")
        self._seq = (self._seq + 1) & 0xFFFFFFFF
        flags = (CMD_ENABLE if self._enabled else 0) | (CMD_REARM if self._rearm and self._enabled else 0)
        ao = self._ao_v if self._enabled else self._safe_ao()
        data = pack_command(CommandFrame(self._seq, self._ack, flags, self.cfg.watchdog_ms, tuple(ao)))
        try:
            self._sock.send(data)
        except OSError as exc:
            raise RigError(f"{self.name}: send failed: {exc}") from None
        if self._enabled:
            self._rearm = False
        self._answered = False
        self.counters["sent"] += 1

    def _wait_reply(self, timeout_s: float) -> SampleFrame | None:
        """The sample frame answering the last command, or None after ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return None
            ready, _, _ = select.select([self._sock], [], [], remaining)
            if not ready:
                return None
            try:
                data = self._sock.recv(256)
            except ConnectionRefusedError:
                # ICMP port unreachable from an earlier send: nothing listens at that port.
                if self._last_sample_seq is None:
                    raise RigError(
                        f"{self.name}: connection refused: nothing listens there "
                        "(is the target's I/O server running?)"
                    ) from None
                continue
            except OSError as exc:
                raise RigError(f"{self.name}: receive failed: {exc}") from None
            try:
                frame = unpack_sample(data)
            except ValueError as exc:
                self.counters["bad_frames"] += 1
                if self._last_sample_seq is None:
                    raise RigError(f"{self.name}: {exc}") from None
                continue
            self.counters["received"] += 1
            if frame.cmd_seq != self._seq:
                self.counters["late_replies"] += 1  # answer to an older command: skip it
                continue
            self._answered = True
            return frame

    def device_identity(self) -> dict[str, Any]:
        """What the host knows of the target: its address and the frame protocol it answered in
        (the sample frame carries no serial; adding one would be frame version 3)."""
        return {
            "transport": "udp",
            "target": f"{self.cfg.host}:{self.cfg.port}",
            "protocol": f"SSGS v{VERSION}",
            "answered": self._last_sample_seq is not None,
        }

    def status(self) -> dict[str, Any]:
        return {
            "transport": "udp",
            "target": f"{self.cfg.host}:{self.cfg.port}",
            "enabled": self._enabled,
            "last_sample_seq": self._last_sample_seq,
            **self.counters,
        }
