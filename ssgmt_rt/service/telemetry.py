"""The daemon's telemetry: rows captured in the loop's thread, published on the PUB socket.

The observer (:func:`make_observer`) puts one row per tick into a preallocated batch of a
:class:`TelemetryCapture` and, in the tick's slack, makes the ``stats`` and ``model`` frames; the
:class:`Publisher` thread owns the PUB socket and sends what the loop's thread did not send itself.
"""

from __future__ import annotations

import array
import collections
import logging
import math
import struct
import threading
import time
import traceback
from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable

import numpy as np
import zmq

from ssgmt_rt.config import ConfigError
from ssgmt_rt.control.rest import reference_zero_um
from ssgmt_rt.runtime.loop import Observer
from ssgmt_rt.runtime.supervisor import RUNNING, STATES
from ssgmt_rt.service.models import model_snapshot
from ssgmt_rt.service.protocol import STATE_COLUMNS, encode_frame, encode_state_rows
from ssgmt_rt.service.security import KeySet, secure_bind
from ssgmt_rt.service.settings import DaemonConfig, aux_realtime

if TYPE_CHECKING:  # the daemon imports this module
    from ssgmt_rt.service.daemon import Daemon

log = logging.getLogger("ssgmt_rt.service.daemon")  # the daemon's one log, all threads

COLUMN_NAMES = tuple(name for name, _ in STATE_COLUMNS)
N_COLS = len(COLUMN_NAMES)


_ROW = struct.Struct(f"{N_COLS}d")


class _Batch:
    __slots__ = ("buf", "n", "tick0", "t_wall0", "frames")

    def __init__(self, size: int):
        # rows packed as float64 into a preallocated buffer: no row object stays alive, so the
        # loop's young-generation collections find almost nothing to traverse (tuples kept in a
        # list made each one cost ~300 µs at 5 kHz: 1000 ticks of live rows)
        self.buf = array.array("d", bytes(8 * N_COLS * size))
        self.n = 0
        self.tick0 = 0
        self.t_wall0 = 0.0  # wall time when the first row was captured
        self.frames: list[bytes] | None = None  # the encoded state frame, if made already

    def rows(self) -> np.ndarray:
        """The rows captured, (n, columns) float64: a view into the buffer, valid until the batch
        is released."""
        return np.frombuffer(self.buf, dtype=float, count=self.n * N_COLS).reshape(self.n, N_COLS)


class TelemetryCapture:
    """Rows into preallocated batches (loop thread); full batches into ``ready`` (publisher thread).

    If the publisher falls behind and every batch is in use, the tick is dropped and counted
    (``dropped_ticks``): the loop never waits.

    ``encoder(batch, seq) -> frames``, when given, encodes a full batch in the loop's thread, right
    after the tick that filled it (in its slack), so that the publisher thread only sends: it then
    holds the GIL for a few µs per frame instead of ~30 µs, which at 5 kHz overlapped the next
    tick's wake-up (docs/BENCHMARKS.md). ``seq`` counts the state frames encoded.
    """

    def __init__(
        self,
        period_s: float,
        batch_s: float,
        n_buffers: int,
        encoder: Callable[["_Batch", int], list[bytes]] | None = None,
        sender: Callable[[str, list[bytes]], bool] | None = None,
    ):
        self.encoder = encoder
        #: ``sender(topic, frames) -> bool``: sends an encoded batch from the loop's thread, or
        #: returns False (the socket busy, or frames waiting before it): then it goes to ``ready``
        self.sender = sender
        #: the state frames' enums (the encoder's, when the daemon made it): one object, so the
        #: encoder's cache of its packed form holds whichever thread encodes
        self.enums: dict | None = None
        self.encoded = 0
        self.encode_errors = 0
        self.batch_n = max(1, int(round(batch_s / period_s)))
        self.free: collections.deque[_Batch] = collections.deque(
            _Batch(self.batch_n) for _ in range(n_buffers)
        )
        self.ready: collections.deque[_Batch] = collections.deque()
        self.cur: _Batch | None = None
        self.dropped_ticks = 0
        self.captured_ticks = 0
        self.wake = threading.Event()
        # below this many free batches the loop's thread lets the publisher run (a GIL switch) at
        # each hand-over: a catch-up after a stall runs ticks back to back without ever sleeping,
        # and would otherwise outrun the publisher and drop ticks
        self.low_water = max(1, n_buffers // 4)

    def capture(self, row: tuple) -> None:
        b = self.cur
        if b is None:
            if not self.free:
                self.dropped_ticks += 1
                return
            b = self.cur = self.free.popleft()
            b.n = 0
            b.tick0 = int(row[0])
            b.t_wall0 = time.time()
        n = b.n
        _ROW.pack_into(b.buf, 8 * N_COLS * n, *row)
        b.n = n = n + 1
        self.captured_ticks += 1
        if n == self.batch_n:
            self._hand_over(b)

    def _hand_over(self, b: "_Batch") -> None:
        if self.encoder is not None:
            try:
                b.frames = self.encoder(b, self.encoded)
            except Exception:  # never the loop's problem: the publisher encodes it itself
                b.frames = None
                self.encode_errors += 1
            self.encoded += 1
            if b.frames is not None and self.sender is not None and self.sender("state", b.frames):
                # sent: no thread to wake, no GIL hand-over (the publisher thread would take the
                # GIL at a moment the loop did not choose: at 5 kHz the next tick's wake-up)
                self.cur = None
                b.frames = None
                self.free.append(b)
                return
        self.ready.append(b)
        self.cur = None
        self.wake.set()
        if len(self.free) < self.low_water:
            time.sleep(0)

    def flush(self) -> None:
        """Hand over a partly filled batch (the loop's thread, e.g. when it stops)."""
        b = self.cur
        if b is not None and b.n:
            self._hand_over(b)

    def release(self, b: _Batch) -> None:
        b.frames = None
        self.free.append(b)


class Publisher(threading.Thread):
    """The telemetry PUB socket's only user."""

    def __init__(self, daemon: "Daemon", endpoint: str, keys: KeySet | None = None, insecure: bool = False):
        super().__init__(name="ssgmt-publisher", daemon=True)
        self.d = daemon
        self.endpoint = endpoint
        self.keys = keys
        self.insecure = insecure
        self.stop_event = threading.Event()
        self.bound = threading.Event()
        self.error: BaseException | None = None
        self.seq = {t: 0 for t in ("state", "stats", "event", "model")}
        self.sent_frames = 0
        self.send_errors = 0
        self.events: collections.deque[tuple[str, dict]] = collections.deque(maxlen=10_000)
        self.events_dropped = 0
        # stats and model frames, encoded by the loop's thread in its slack (make_observer)
        self.frames: collections.deque[tuple[str, list[bytes]]] = collections.deque(maxlen=1000)
        self.posted = {"stats": 0, "model": 0}
        # the PUB socket is used by this thread and (daemon.telemetry_sender: loop) by the loop's
        # thread, one at a time: whoever holds the lock; the loop's thread never waits for it
        self.lock = threading.Lock()
        self.sock: zmq.Socket | None = None
        self.sent_direct = 0

    def send_direct(self, topic: str, frames: list[bytes]) -> bool:
        """Send ``frames`` now from the calling (the loop's) thread, or return False without
        waiting: the socket is in use, not bound (yet, or any more), or frames wait before these
        (their order must be kept: the state batches handed over, the posted frames)."""
        lock = self.lock
        if not lock.acquire(False):
            return False
        try:
            if self.sock is None or self.d.capture.ready or self.frames:
                return False
            self._send(self.sock, topic, frames)
            self.sent_direct += 1
            return True
        finally:
            lock.release()

    def post_frame(self, topic: str, frames: list[bytes]) -> None:
        """A frame encoded elsewhere (the loop's thread) for this thread to send."""
        self.posted[topic] += 1
        self.frames.append((topic, frames))
        self.d.capture.wake.set()

    def post_event(self, kind: str, data: dict) -> None:
        if len(self.events) == self.events.maxlen:
            self.events_dropped += 1
        self.events.append((kind, data))
        self.d.capture.wake.set()

    def _send(self, sock: zmq.Socket, topic: str, frames: list[bytes]) -> None:
        try:
            # copy=True: a zero-copy send would have pyzmq's own (normal-priority) garbage thread take
            # the GIL to release the buffer: preempted by other processes there, it stalls the loop
            sock.send_multipart(frames, flags=zmq.NOBLOCK, copy=True)
            self.sent_frames += 1
        except zmq.Again:
            self.send_errors += 1
        self.seq[topic] += 1

    def counters(self) -> dict:
        cap = self.d.capture
        return {
            "frames_sent": self.sent_frames,
            "send_errors": self.send_errors,
            "frames_sent_by_loop": self.sent_direct,
            "ticks_captured": cap.captured_ticks,
            "ticks_dropped": cap.dropped_ticks,
            "events_dropped": self.events_dropped,
            "batch_ticks": cap.batch_n,
            "encode_errors": cap.encode_errors,
            "seq": dict(self.seq),
        }

    def run(self) -> None:
        d = self.d
        try:
            sock = d.ctx.socket(zmq.PUB)
            sock.setsockopt(zmq.SNDHWM, d.dcfg.telemetry_hwm)
            sock.setsockopt(zmq.LINGER, 200)
            secure_bind(
                sock, self.endpoint, self.keys, insecure=self.insecure, key="daemon.telemetry_endpoint"
            )
        except (zmq.ZMQError, ConfigError) as exc:
            self.error = exc
            self.bound.set()
            return
        self.sock = sock
        self.bound.set()
        w = aux_realtime(d.loop_cfg, d.dcfg)
        if w:
            self.post_event("warning", {"message": w})
        cap = d.capture
        enums = cap.enums or {"state": list(STATES), "mode": list(d.mode_names)}
        try:
            while True:
                # every producer sets the event after its append (and the stop sets it too), and
                # it is cleared before the queues are read: no wake-up is lost. The timeout is only a
                # safety net: each wake-up takes the GIL, and at 10 ms (as it was) those made the
                # loop wake ~60 µs late every 10 ms once the loop sent its frames itself
                cap.wake.wait(0.5)
                cap.wake.clear()
                with self.lock:
                    self._send_pending(sock, cap, enums)
                if self.stop_event.is_set() and not cap.ready and not self.events:
                    break
        except BaseException as exc:  # pragma: no cover - reported by the main thread
            self.error = exc
            log.error("publisher failed: %s", traceback.format_exc())
        finally:
            with self.lock:
                self.sock = None
                sock.close()

    def _send_pending(self, sock: zmq.Socket, cap: TelemetryCapture, enums: dict) -> None:
        """Everything waiting: the state batches handed over, events, the posted frames."""
        d = self.d
        while cap.ready:
            b = cap.ready.popleft()
            try:
                frames = b.frames
                if frames is None:
                    frames = encode_state_rows(
                        self.seq["state"],
                        b.rows(),
                        b.tick0,
                        enums,
                        cap.dropped_ticks,
                        t_wall0=b.t_wall0,
                        axis=d.dcfg.axis,
                    )
            finally:
                cap.release(b)
            self._send(sock, "state", frames)
        while self.events:
            kind, data = self.events.popleft()
            body = {"kind": kind, **{k: v for k, v in data.items() if k != "t_s"}, "axis": d.dcfg.axis}
            self._send(
                sock, "event", encode_frame("event", self.seq["event"], data.get("t_s", d.loop_t_s()), body)
            )
        while self.frames:
            topic, frames = self.frames.popleft()
            self._send(sock, topic, frames)


def make_capture(period_s: float, dcfg: DaemonConfig, mode_names: tuple[str, ...]) -> TelemetryCapture:
    """The telemetry capture of the loop's thread, which also encodes each full batch (the
    publisher thread only sends it)."""
    enums = {"state": list(STATES), "mode": list(mode_names)}
    axis = dcfg.axis

    def encode_batch(b: _Batch, seq: int) -> list[bytes]:  # the loop's thread
        return encode_state_rows(
            seq, b.rows(), b.tick0, enums, cap.dropped_ticks, t_wall0=b.t_wall0, axis=axis
        )

    cap = TelemetryCapture(period_s, dcfg.telemetry_batch_s, dcfg.telemetry_buffers, encoder=encode_batch)
    cap.enums = enums  # the publisher's fallback encodes with the same object
    return cap


@dataclass(frozen=True)
class FrameSchedule:
    """On which ticks the observer makes the stats and model frames: every ``stats_every`` ticks
    the loop's summary (at ``stats_phase``), its encoding and send one tick later
    (``send_phase``), the model frame every ``model_every`` ticks one tick after that
    (``model_phase``); half a batch away from the tick that encodes a state batch, so that each
    fits a tick's slack alone (docs/BENCHMARKS.md)."""

    stats_every: int
    send_phase: int
    stats_phase: int
    model_every: int
    model_phase: int

    @classmethod
    def of(cls, period_s: float, dcfg: DaemonConfig, batch_n: int) -> "FrameSchedule":
        stats_every = max(1, int(round(1.0 / (dcfg.stats_hz * period_s))))
        model_every = max(1, int(round(1.0 / (dcfg.model_hz * period_s))))
        stats_phase = batch_n // 2 % stats_every
        return cls(
            stats_every=stats_every,
            send_phase=(stats_phase + 1) % stats_every,
            stats_phase=stats_phase,
            model_every=model_every,
            model_phase=(stats_phase + 2) % model_every,
        )


def _frame_poster(publisher: Publisher, direct: bool) -> Callable[[str, list[bytes]], None]:
    """``post(topic, frames)``: sent from the loop's thread when ``direct`` and the socket is free
    (daemon.telemetry_sender: loop), else handed to the publisher thread."""
    posted = publisher.posted
    post_frame = publisher.post_frame
    send_direct = publisher.send_direct if direct else None

    def post(topic: str, frames: list[bytes]) -> None:
        if send_direct is not None and send_direct(topic, frames):
            posted[topic] += 1
        else:
            post_frame(topic, frames)

    return post


def _frame_duties(daemon: "Daemon", sched: FrameSchedule) -> Callable[[int, float, str], None]:
    """``duties(k, t_s, state)`` on the ticks of ``sched``: the stats and model frames. They pause
    while the loop is stalled, as the state frames do."""
    sup = daemon.sup
    cap = daemon.capture
    posted = daemon.publisher.posted
    post = _frame_poster(daemon.publisher, daemon.dcfg.telemetry_sender == "loop")
    stats_every, stats_phase, send_phase = sched.stats_every, sched.stats_phase, sched.send_phase
    model_every, model_phase = sched.model_every, sched.model_phase
    pending: list = []  # the stats summary made, not yet sent: (summary, t_s)

    def duties(k: int, t_s: float, st: str) -> None:
        try:
            ks = k % stats_every
            if ks == stats_phase:
                pending[:] = [(daemon.loop.stats.summary(), t_s)]
            if ks == send_phase and pending:
                summary, t_summary = pending.pop()
                body = {
                    "loop": summary,
                    "telemetry": daemon.publisher.counters(),
                    "state": st,
                    "mode": sup.mode_name,
                    "axis": daemon.dcfg.axis,
                }
                post("stats", encode_frame("stats", posted["stats"], t_summary, body))
            if k % model_every == model_phase:
                body = {
                    "weights": model_snapshot(sup.controller),
                    "mode": sup.mode_name,
                    "axis": daemon.dcfg.axis,
                }
                post("model", encode_frame("model", posted["model"], t_s, body))
        except Exception:  # never the loop's problem: counted, the frame is skipped
            cap.encode_errors += 1

    return duties


def make_observer(daemon: "Daemon") -> Observer:
    """The loop's observer: one telemetry row per tick (and ``daemon.last_sensed_um``), and the
    stats and model frames on the ticks of their :class:`FrameSchedule`."""
    sup = daemon.sup
    state_code = {s: i for i, s in enumerate(STATES)}
    mode_code = {m: i for i, m in enumerate(daemon.mode_names)}
    sense_idle = daemon.dcfg.telemetry_sense_idle
    nan = math.nan
    # The reference (laser) is published in the models' tared coordinate (README: displacement
    # coordinate): its zero depends on the rod temperature, so it is refreshed once a second
    # (and when the controller is swapped), not every tick.
    zero_k = -(1 << 62)
    zero_ctrl = None
    zero_um = 0.0
    zero_every = max(1, int(round(1.0 / daemon.loop_cfg.period_s)))  # ticks in a second
    capture = daemon.capture.capture
    sched = FrameSchedule.of(daemon.loop_cfg.period_s, daemon.dcfg, daemon.capture.batch_n)
    stats_every, stats_phase, send_phase = sched.stats_every, sched.stats_phase, sched.send_phase
    model_every, model_phase = sched.model_every, sched.model_phase
    duties = _frame_duties(daemon, sched)

    def observer(k, t_s, s, u, late, compute):
        nonlocal zero_k, zero_ctrl, zero_um
        st = sup.state
        ctrl = sup.controller  # read each tick: load_models may swap it
        if k - zero_k >= zero_every or zero_ctrl is not ctrl:
            models = getattr(ctrl, "models", None)
            zero_um = reference_zero_um(models, s.temperature_c) if models is not None else 0.0
            zero_k, zero_ctrl = k, ctrl
        if st == RUNNING:
            d = getattr(ctrl, "last_desired_um", nan)
            y = getattr(ctrl, "last_sensed_um", nan)
        else:
            d = nan
            y = nan
            if sense_idle:
                sense = getattr(ctrl, "sense_um", None)
                if sense is not None:
                    try:
                        y = sense(s)
                    except Exception:
                        y = nan
        daemon.last_sensed_um = y
        capture(
            (
                k,
                t_s,
                d,
                y,
                s.ref_displacement_m * 1e6 - zero_um,
                d - y,
                u,
                s.current_a,
                s.lockin_r_v,
                s.lockin_theta_rad,
                s.temperature_c,
                s.force_n,
                s.spindle_angle_rad,
                late * 1e6,
                compute * 1e6,
                int(s.flags),
                state_code[st],
                mode_code.get(sup.mode_name, 255),
            )
        )
        ks = k % stats_every
        if ks == stats_phase or ks == send_phase or k % model_every == model_phase:
            duties(k, t_s, st)

    return observer
