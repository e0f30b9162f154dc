"""A fake cRIO I/O server: a real UDP server, in its own process, speaking docs/CRIO-FRAMES.md.

It plays the LabVIEW side: answers each command frame with one sample frame, keeps the watchdog
(trip -> AO at safe values until a REARM frame), and feeds the analog inputs from a pluggable
*physics*: a callable ``step(ao_v, enabled) -> ai_v`` (frame volts in, frame volts out).

* ``--physics linear``: a trivial first-order stand-in (for protocol tests, starts fast).
* ``--physics sim``: the simulated rig (``drivers.sim``) built from ``--sim-config``; its Sample is
  mapped to channel volts through the lab configuration's own channel scaling, so the lab rig on
  this fake sees what the simulated rig would see, quantised to float32 volts.

Time is driven by the frames (one command frame = one target period), like the simulated rig, so a
loop runs on it as fast as the CPU allows. Faults can be injected from the command line.

The watchdog counts wall-clock time since the last frame, as a real target counts its own clock,
and trips **on a timer, without waiting for a frame** (docs/CRIO-FRAMES.md, rule 2): the receive
loop's socket timeout is the time left to the watchdog deadline (last frame + its ``watchdog_ms``),
so once no frame has come for ``watchdog_ms`` the target wakes, sets every AO to its safe value and
latches WATCHDOG_TRIPPED (the plant, which advances per frame, sees the safe AO from the next frame
on). A frame that arrives late, before the timer fired, trips it just the same. ``--trip-log FILE``
appends one JSON line per trip (see :meth:`Target.trip`): when it tripped, how long after the last
frame (``gap_ms``) and the AO before and after, so a test can tell *when* the output went safe
without any change to the frames. With ``--host-paced`` the target's clock is the frames' (one
period per frame, as the physics), so a host that pauses between frames (a host-paced loop fitting
models for seconds in simulated time, as ``ssgmt calibrate`` does on a rig whose capabilities say
simulated) does not trip it, and there is no timer. It goes with ``rig.host_paced: true`` in the
host's configuration (tests/fakes/lab-fakes.yaml).

A new host session (a client at a new address) starts the target afresh: protocol state (sequence
numbers, target time, watchdog, enable) and a fresh plant (at the ambient temperature, magnetically
virgin), so every session is reproducible whatever ran before.

Run: ``PYTHONPATH=tests python -m fakes.crio_server --config config/lab-fakes.yaml``; it prints
``PORT <n>`` once it listens.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import socket
import sys
import time

from drivers.lab import crio_udp as fr
from drivers.lab.common import INPUT_FIELDS, ChannelConfig, load_channels
from ssgmt_rt.config import read_yaml


class LinearPhysics:
    """Drive current -> displacement by a fixed gain with a first-order lag; R falls with it."""

    GAIN_M_PER_A = 40e-6
    TAU_S = 2e-3

    def __init__(self, inputs: dict[str, ChannelConfig], outputs: dict[str, ChannelConfig], period_s: float):
        self.inputs, self.outputs, self.period_s = inputs, outputs, period_s
        self.current_a = 0.0
        self.encoder = (0, 0, 0, 0)  # no spindle: the counter block stays 0

    def reset(self) -> None:
        self.current_a = 0.0

    def step(self, ao_v: list[float], enabled: bool) -> list[float]:
        drive = self.outputs["drive"]
        cmd = drive.to_value(ao_v[drive.slot]) if enabled else 0.0
        alpha = 1.0 - math.exp(-self.period_s / self.TAU_S)
        self.current_a += alpha * (cmd - self.current_a)
        x_m = self.GAIN_M_PER_A * self.current_a
        values = {
            "lockin_r": 0.35 - 1.6e3 * x_m,
            "lockin_theta": 0.1,
            "current": self.current_a,
            "amp_voltage": 22.4 * self.current_a,
            "temperature": 22.0,
            "force": 630.0 + 1e6 * x_m,
            "ref_displacement": x_m,
        }
        return to_frame_volts(self.inputs, values)


class SimPhysics:
    """The simulated rig (drivers.sim) behind the frames."""

    def __init__(self, inputs, outputs, period_s: float, sim_config: str):
        from drivers.registry import rig_from_config

        cfg = read_yaml(sim_config)
        self.inputs, self.outputs, self.period_s = inputs, outputs, period_s
        self._rig_cfg = cfg.get("rig", cfg)
        self._rig_from_config = rig_from_config
        self.rig = None
        self._enabled = None
        self.encoder = (0, 0, 0, 0)

    def reset(self) -> None:
        if self.rig is not None:
            self.rig.close()
        self.rig = self._rig_from_config(self._rig_cfg)
        self.rig.open(self.period_s)
        self._enabled = None

    def step(self, ao_v: list[float], enabled: bool) -> list[float]:
        if self.rig is None:
            self.reset()
        if enabled != self._enabled:
            self.rig.enable_output(enabled)
            self._enabled = enabled
        drive = self.outputs["drive"]
        self.rig.write(drive.to_value(ao_v[drive.slot]))
        s = self.rig.read()
        self.encoder = spindle_counter(self.rig, s)
        values = {name: getattr(s, field) for name, field in INPUT_FIELDS.items()}
        return to_frame_volts(self.inputs, values)


def spindle_counter(rig, s) -> tuple[int, int, int, int]:
    """The cRIO counter block (count, count at the last index, index count, age_us) of the
    simulated rig's spindle encoder for sample ``s``; zeros without a spindle."""
    sp = getattr(rig, "spindle", None)
    if sp is None or sp.last is None:
        return (0, 0, 0, 0)
    enc = sp.last
    return (enc.counts, sp.index_latch_counts, enc.revs, int(round((s.t_s - enc.latch_t_s) * 1e6)))


def to_frame_volts(inputs: dict[str, ChannelConfig], values: dict[str, float]) -> list[float]:
    ai = [0.0] * fr.N_AI
    for name, ch in inputs.items():
        v = values.get(name, math.nan)
        ai[ch.slot] = ch.to_volts(v) if math.isfinite(v) else ch.max_v + 1.0  # NaN: out of window
    return ai


class Target:
    """The target's behaviour: watchdog, safe outputs, sequence numbers, fault injection."""

    def __init__(self, physics, outputs: dict[str, ChannelConfig], period_s: float, args):
        self.physics, self.outputs, self.period_us = physics, outputs, int(round(period_s * 1e6))
        self.args = args
        self.trip_log: str | None = getattr(args, "trip_log", None)
        self.trips = 0  # over the server's life (every session)
        self.client = ""
        self.reset()

    def reset(self) -> None:
        """A new host session: the protocol state and the plant afresh."""
        self.seq = 0
        self.frames = 0
        self.tripped = False
        self.last_rx = None
        self.last_wd_ms = None
        self.last_cmd_seq = None
        self.pending_status = 0
        self.ai = [0.0] * fr.N_AI
        self.enc = (0, 0, 0, 0)
        self.ao_applied = self.safe_ao()
        self.physics.reset()

    def safe_ao(self) -> list[float]:
        ao = [0.0] * fr.N_AO
        for ch in self.outputs.values():
            ao[ch.slot] = ch.safe_v
        return ao

    # -- the watchdog ------------------------------------------------------------------------------
    def watchdog_deadline(self) -> float | None:
        """When (``time.monotonic()``) the watchdog trips if no frame comes before; None when it
        cannot trip on time: no frame yet this session, already tripped, or host-paced."""
        if self.args.host_paced or self.tripped or self.last_rx is None:
            return None
        return self.last_rx + self.last_wd_ms * 1e-3

    def check_watchdog(self, now: float, by: str) -> bool:
        """The target's timed check (``by`` "timer": between frames; "frame": as a frame arrives):
        trip once the gap since the last frame exceeds that frame's watchdog_ms. Host-paced, the
        gap is one period per frame (the frames are the clock), so only a frame can trip it."""
        if self.tripped or self.last_rx is None:
            return False
        if self.args.host_paced:
            if by != "frame":
                return False
            gap_ms = self.period_us * 1e-3
        else:
            gap_ms = (now - self.last_rx) * 1e3
        if gap_ms > self.last_wd_ms:
            self.trip(now, gap_ms, by)
            return True
        return False

    def trip(self, now: float, gap_ms: float, by: str) -> None:
        """Every AO to its safe value at once and WATCHDOG_TRIPPED latched; with ``--trip-log``, one
        JSON line: ``trip`` (count), ``by`` (timer | frame), ``gap_ms`` (time since the last frame
        at the trip; host-paced: the target-clock gap), ``watchdog_ms`` (the last frame's),
        ``last_cmd_seq``, ``t_last_frame_s`` and ``t_trip_s`` (``time.monotonic()``, the system's
        monotonic clock, comparable with another process's), ``ao_before_v``/``ao_after_v``,
        ``client`` (the session's host address)."""
        before = list(self.ao_applied)
        self.tripped = True
        self.ao_applied = self.safe_ao()
        self.trips += 1
        if self.trip_log:
            rec = {
                "trip": self.trips,
                "by": by,
                "gap_ms": round(gap_ms, 3),
                "watchdog_ms": self.last_wd_ms,
                "last_cmd_seq": self.last_cmd_seq,
                "t_last_frame_s": self.last_rx,
                "t_trip_s": now,
                "ao_before_v": before,
                "ao_after_v": list(self.ao_applied),
                "host_paced": bool(self.args.host_paced),
                "client": self.client,
            }
            with open(self.trip_log, "a") as fh:
                fh.write(json.dumps(rec) + "\n")

    # -- one frame -----------------------------------------------------------------------------------
    def handle(self, data: bytes, now: float) -> bytes | None:
        try:
            cmd = fr.unpack_command(data)
        except ValueError:
            self.pending_status |= fr.ST_BAD_FRAME
            return None
        self.frames += 1
        a = self.args
        # watchdog: the gap since the previous frame on the target's clock, against that frame's
        # watchdog_ms, if the timer has not tripped it already (a frame that came late but before
        # the timer fired)
        self.check_watchdog(now, "frame")
        if self.last_cmd_seq is not None and cmd.seq != ((self.last_cmd_seq + 1) & 0xFFFFFFFF):
            self.pending_status |= fr.ST_CMD_GAP
        self.last_rx, self.last_wd_ms, self.last_cmd_seq = now, cmd.watchdog_ms, cmd.seq
        enabled = bool(cmd.flags & fr.CMD_ENABLE)
        if self.tripped and enabled and cmd.flags & fr.CMD_REARM:
            self.tripped = False
        live = enabled and not self.tripped
        self.ao_applied = list(cmd.ao_v) if live else self.safe_ao()
        frozen = a.stale_after and self.frames > a.stale_after
        if not frozen:
            self.ai = self.physics.step(self.ao_applied, enabled)
            self.enc = getattr(self.physics, "encoder", (0, 0, 0, 0))
            self.seq += 1
        if a.silent_after and self.frames > a.silent_after:
            return None
        if a.drop_every and self.frames % a.drop_every == 0:
            return None
        status = (
            self.pending_status
            | (fr.ST_WATCHDOG_TRIPPED if self.tripped else 0)
            | (fr.ST_OUTPUT_LIVE if live else 0)
        )
        self.pending_status = 0
        ai = list(self.ai)
        if a.overrange_slot is not None and self.frames > 1:
            ai[a.overrange_slot] = 99.0
        ao = list(self.ao_applied)
        if a.ao_offset_v and live:
            ao = [v + a.ao_offset_v for v in ao]
        reply = fr.pack_sample(
            fr.SampleFrame(
                status, self.seq, cmd.seq, self.seq * self.period_us, tuple(ai), tuple(ao), *self.enc
            )
        )
        if a.bad_magic:
            reply = b"XXXX" + reply[4:]
        return reply


def build_physics(kind: str, inputs, outputs, period_s: float, sim_config: str | None):
    if kind == "linear":
        return LinearPhysics(inputs, outputs, period_s)
    if kind == "sim":
        if not sim_config:
            raise SystemExit("--physics sim needs --sim-config")
        return SimPhysics(inputs, outputs, period_s, sim_config)
    raise SystemExit(f"unknown physics {kind!r}")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", required=True, help="lab configuration (its rig.crio channel map)")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=0)
    p.add_argument("--physics", default="linear", choices=["linear", "sim"])
    p.add_argument("--sim-config", default=None)
    p.add_argument("--drop-every", type=int, default=0, help="do not answer every Nth frame")
    p.add_argument("--stale-after", type=int, default=0, help="freeze the inputs after N frames")
    p.add_argument("--silent-after", type=int, default=0, help="stop answering after N frames")
    p.add_argument("--overrange-slot", type=int, default=None, help="drive this AI slot to 99 V")
    p.add_argument("--ao-offset-v", type=float, default=0.0, help="report applied AO off by this")
    p.add_argument("--bad-magic", action="store_true", help="answer with a wrong magic number")
    p.add_argument(
        "--host-paced",
        action="store_true",
        help="the watchdog counts frames (one period each), not wall-clock time: the host may "
        "pause between frames (rig.host_paced: true)",
    )
    p.add_argument(
        "--trip-log",
        default=None,
        metavar="FILE",
        help="append one JSON line per watchdog trip (when, how long after the last frame, "
        "the AO before and after)",
    )
    p.add_argument("--idle-exit-s", type=float, default=120.0, help="exit after this long without frames")
    args = p.parse_args(argv)

    cfg = read_yaml(args.config)
    crio = cfg["rig"]["crio"]
    period_s = float(crio.get("period_s", 1e-3))
    inputs = load_channels(crio.get("inputs"), "rig.crio.inputs", tuple(INPUT_FIELDS), "slot")
    outputs = load_channels(crio.get("outputs"), "rig.crio.outputs", ("drive",), "slot")
    physics = build_physics(args.physics, inputs, outputs, period_s, args.sim_config)
    target = Target(physics, outputs, period_s, args)

    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind((args.host, args.port))
    print(f"PORT {sock.getsockname()[1]}", flush=True)
    parent = os.getppid()
    client = None
    last = time.monotonic()
    while True:
        # the target's timed loop: wake at the watchdog deadline if no frame comes before it
        # (0.2 ms after it, so that the gap has passed; never 0: that is non-blocking mode)
        deadline = target.watchdog_deadline()
        wait_s = 0.5 if deadline is None else min(0.5, max(1e-4, deadline - time.monotonic() + 2e-4))
        sock.settimeout(wait_s)
        try:
            data, addr = sock.recvfrom(256)
        except socket.timeout:
            now = time.monotonic()
            target.check_watchdog(now, "timer")
            if now - last > args.idle_exit_s or os.getppid() != parent:
                return 0
            continue
        now = time.monotonic()
        last = now
        if addr != client:  # a new host session: start the target afresh
            client = addr
            target.reset()
            target.client = f"{addr[0]}:{addr[1]}"
        reply = target.handle(data, now)
        if reply is not None:
            sock.sendto(reply, addr)


if __name__ == "__main__":
    sys.exit(main())
