"""The dashboard's side of the telemetry: decimation to min/max envelopes, per-browser queues, and
the feed that turns the daemon's frames into updates for the page (no HTTP here).

:class:`Feed` reads the daemon's ``state``, ``stats``, ``event`` and ``model`` topics in a thread
of its own (a :class:`ssgmt_rt.service.client.Subscription`); ``take_update()``, called at
``update_hz``, turns what arrived since the last call into one update: for each trace the min and
max of every ``bucket_s`` of loop time that has closed, the latest state and mode, the events, the
latest stats and model, the lateness and compute histograms, and the losses it saw (sequence gaps,
ticks missing between frames, ticks the daemon itself dropped). A gap in the ticks becomes an
empty bucket, so the plot shows a hole instead of a line across it.
"""

from __future__ import annotations

import asyncio
import collections
import math
import threading
from typing import Any, Callable

import numpy as np

#: the columns plotted, as min/max envelopes
TRACES = (
    "desired_um",
    "sensed_um",
    "reference_um",
    "error_um",
    "current_a",
    "current_meas_a",
    "lockin_r_v",
    "lockin_theta_rad",
    "temperature_c",
    "force_n",
    "late_us",
    "compute_us",
)
#: histogram bins (µs) of the per-tick lateness and compute time: log-spaced, 1 µs .. 100 ms
HIST_EDGES_US = np.logspace(0, 5, 61)
EVENTS_KEPT = 200


def _json_list(a: np.ndarray) -> list:
    """Floats for JSON: NaN and ±inf become null."""
    return [x if math.isfinite(x) else None for x in np.asarray(a, dtype=float).tolist()]


class Envelope:
    """Min/max of each ``bucket_s`` of loop time, per column. Buckets are keyed by
    ``floor(t_s / bucket_s)``; the last (open) one waits for a sample of a later bucket."""

    def __init__(self, bucket_s: float, columns: tuple[str, ...] = TRACES):
        if not bucket_s > 0:
            raise ValueError("bucket_s must be > 0")
        self.bucket_s = bucket_s
        self.columns = columns
        self._t = np.empty(0)
        self._v = {c: np.empty(0) for c in columns}
        self._last_key: int | None = None  # the last bucket emitted

    def push(self, t_s: np.ndarray, cols: dict[str, np.ndarray]) -> dict[str, Any]:
        """Add samples (loop time ascending); the buckets that closed: ``{t_s, min, max}`` with
        ``t_s`` the bucket's start and None where a column had no finite value (or a gap)."""
        t = np.concatenate([self._t, np.asarray(t_s, dtype=float)])
        vals = {
            c: np.concatenate(
                [self._v[c], np.asarray(cols[c], dtype=float) if c in cols else np.full(len(t_s), np.nan)]
            )
            for c in self.columns
        }
        out: dict[str, Any] = {
            "t_s": [],
            "min": {c: [] for c in self.columns},
            "max": {c: [] for c in self.columns},
        }
        if t.size == 0:
            return out
        keys = np.floor(t / self.bucket_s + 1e-9).astype(np.int64)
        closed = int(np.searchsorted(keys, keys[-1], side="left"))
        self._t = t[closed:]
        self._v = {c: v[closed:] for c, v in vals.items()}
        if closed == 0:
            return out
        k = keys[:closed]
        starts = np.concatenate([[0], np.flatnonzero(np.diff(k)) + 1])
        bkeys = k[starts]
        with np.errstate(invalid="ignore"):
            mins = {c: np.fmin.reduceat(vals[c][:closed], starts) for c in self.columns}
            maxs = {c: np.fmax.reduceat(vals[c][:closed], starts) for c in self.columns}
        # a missing bucket (ticks lost, or a stalled loop) becomes one empty bucket: a visible hole
        prev = np.concatenate([[self._last_key if self._last_key is not None else bkeys[0] - 1], bkeys[:-1]])
        hole = (bkeys - prev) > 1
        if hole.any():
            idx = np.flatnonzero(hole)
            bkeys = np.insert(bkeys, idx, prev[idx] + 1)
            mins = {c: np.insert(v, idx, np.nan) for c, v in mins.items()}
            maxs = {c: np.insert(v, idx, np.nan) for c, v in maxs.items()}
        self._last_key = int(k[-1])
        out["t_s"] = (bkeys * self.bucket_s).tolist()
        out["min"] = {c: _json_list(v) for c, v in mins.items()}
        out["max"] = {c: _json_list(v) for c, v in maxs.items()}
        return out


class BrowserQueue:
    """One browser's outgoing updates: at most ``maxlen``; a full queue drops its oldest and counts
    it, so a browser that does not read costs memory bounded by ``maxlen`` and nothing else."""

    def __init__(self, maxlen: int):
        self.maxlen = maxlen
        self.items: collections.deque = collections.deque()
        self.dropped = 0
        self._ready = asyncio.Event()

    def put(self, item: Any) -> None:
        if len(self.items) >= self.maxlen:
            self.items.popleft()
            self.dropped += 1
        self.items.append(item)
        self._ready.set()

    async def get(self) -> Any:
        while not self.items:
            self._ready.clear()
            await self._ready.wait()
        return self.items.popleft()

    def __len__(self) -> int:
        return len(self.items)


class Feed:
    """The daemon's telemetry → the page's updates. ``subscribe()`` makes the Subscription (called
    in the reader thread, which owns that socket)."""

    def __init__(self, subscribe: Callable[[], Any], *, bucket_s: float, history_s: float, axis: str = ""):
        self._subscribe = subscribe
        self.axis = axis  # the name this daemon is expected to give (daemon.axis); '' = any
        self.bucket_s = bucket_s
        self.history_s = history_s
        self.envelope = Envelope(bucket_s)
        self._lock = threading.Lock()
        self._frames: list[dict] = []  # state frames since the last update
        self._events: list[dict] = []
        self._stats: dict | None = None
        self._model: dict | None = None
        self._ring: collections.deque = collections.deque()  # full-rate state frames, history_s
        self.enums: dict = {}
        self.events: collections.deque = collections.deque(maxlen=EVENTS_KEPT)
        self.history: collections.deque = collections.deque()  # past updates' buckets
        self.last_stats: dict | None = None
        self.last_model: dict | None = None
        self.status: dict | None = None  # the daemon's status (polled by the server)
        self.state: str | None = None
        self.mode: str | None = None
        self.hist = {
            "edges_us": HIST_EDGES_US.tolist(),
            "late_us": np.zeros(len(HIST_EDGES_US) + 1, dtype=np.int64),
            "compute_us": np.zeros(len(HIST_EDGES_US) + 1, dtype=np.int64),
        }
        self.losses = {"seq_gaps": 0, "seq_lost": 0, "lost_ticks": 0, "daemon_dropped_ticks": 0, "frames": 0}
        self.t_wall_last: float | None = None  # capture time of the newest tick sent
        self.updates = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.reader_error: str | None = None

    # -- reader thread --------------------------------------------------------------------------------
    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="dashboard-telemetry", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5)

    def _run(self) -> None:
        try:
            sub = self._subscribe()
        except Exception as exc:  # e.g. bad keys: shown on the page, the server keeps going
            self.reader_error = f"{type(exc).__name__}: {exc}"
            return
        try:
            while not self._stop.is_set():
                msg = sub.next(0.1)
                if msg is not None:
                    self.ingest(msg, sub)
        finally:
            sub.close()
            owner = getattr(sub, "owner", None)
            if owner is not None:
                owner.close()

    def ingest(self, msg: dict, sub: Any = None) -> None:
        """One decoded telemetry message (``sub``: the Subscription that counted its sequence)."""
        topic = msg.get("topic")
        named = msg.get("axis")
        if self.axis and named is not None and named != self.axis:  # a miswired config or fleet file
            self.reader_error = f"the telemetry names its axis {named!r}, not {self.axis!r}: dropped"
            return
        with self._lock:
            if sub is not None:
                self.losses.update(seq_gaps=sub.gaps, seq_lost=sub.lost, lost_ticks=sub.lost_ticks)
            if topic == "state":
                self._frames.append(msg)
                self.losses["frames"] += 1
                self.losses["daemon_dropped_ticks"] = int(msg.get("dropped_ticks") or 0)
                self._ring.append(msg)
                t_end = float(msg["t_s"])
                while self._ring and float(self._ring[0]["t_s"]) < t_end - self.history_s:
                    self._ring.popleft()
            elif topic == "event":
                self._events.append({k: v for k, v in msg.items() if k not in ("v", "seq")})
            elif topic == "stats":
                self._stats = {k: msg.get(k) for k in ("t_s", "t_wall", "loop", "telemetry", "state", "mode")}
            elif topic == "model":
                self._model = {k: msg.get(k) for k in ("t_s", "weights", "mode")}

    # -- the server's timer ------------------------------------------------------------------------
    def take_update(self) -> dict:
        with self._lock:
            frames, self._frames = self._frames, []
            events, self._events = self._events, []
            stats, self._stats = self._stats, None
            model, self._model = self._model, None
            losses = dict(self.losses)
        upd: dict[str, Any] = {"type": "update", "n": self.updates, "bucket_s": self.bucket_s}
        self.updates += 1
        if frames:
            self.enums = frames[-1].get("enums") or self.enums
            cols = {
                c: np.concatenate([f["cols"][c] for f in frames if c in f["cols"]])
                for c in frames[-1]["cols"]
            }
            env = self.envelope.push(cols["t_s"], cols)
            if env["t_s"]:
                upd["buckets"] = env
                self.history.append(env)
                t_end = env["t_s"][-1]
                while (
                    self.history
                    and self.history[0]["t_s"]
                    and self.history[0]["t_s"][-1] < t_end - self.history_s
                ):
                    self.history.popleft()
            self.state = self._name("state", cols["state"][-1]) if "state" in cols else self.state
            self.mode = self._name("mode", cols["mode"][-1]) if "mode" in cols else self.mode
            last = frames[-1]
            period = (
                float(cols["t_s"][-1] - cols["t_s"][0]) / (len(cols["t_s"]) - 1)
                if len(cols["t_s"]) > 1
                else 0.0
            )
            t_wall_newest = float(last.get("t_wall0", 0.0)) + period * (int(last["n"]) - 1)
            if env["t_s"]:
                # the newest tick this update carries: the last of its last closed bucket
                carried = min(float(cols["t_s"][-1]), env["t_s"][-1] + self.bucket_s - period)
                self.t_wall_last = t_wall_newest - (float(cols["t_s"][-1]) - carried)
                # and the oldest: the first of its first bucket (what the page's latency counts)
                upd["t_wall_first"] = t_wall_newest - (float(cols["t_s"][-1]) - env["t_s"][0])
            for name in ("late_us", "compute_us"):
                if name in cols:
                    v = np.asarray(cols[name], dtype=float)
                    v = v[np.isfinite(v)]
                    idx = np.searchsorted(HIST_EDGES_US, v, side="right")
                    self.hist[name] += np.bincount(idx, minlength=len(HIST_EDGES_US) + 1)
        upd["state"], upd["mode"] = self.state, self.mode
        upd["t_wall_last"] = self.t_wall_last
        upd["losses"] = losses
        if events:
            self.events.extend(events)
            upd["events"] = events
        if stats is not None:
            self.last_stats = stats
            upd["stats"] = stats
        if model is not None:
            self.last_model = model
            upd["model"] = model
        if frames and self.updates % 5 == 1:  # histograms at a fifth of the update rate
            upd["hist"] = self.hist_json()
        if self.reader_error:
            upd["reader_error"] = self.reader_error
        return upd

    def _name(self, enum: str, code: Any) -> str:
        names = self.enums.get(enum) or []
        code = int(code)
        return names[code] if 0 <= code < len(names) else str(code)

    def hist_json(self) -> dict:
        return {
            "edges_us": self.hist["edges_us"],
            "late_us": self.hist["late_us"].tolist(),
            "compute_us": self.hist["compute_us"].tolist(),
        }

    def snapshot(self) -> dict:
        """What a browser that just connected gets: the kept buckets, events and latest frames."""
        t, mins, maxs = [], {c: [] for c in TRACES}, {c: [] for c in TRACES}
        for env in list(self.history):
            t.extend(env["t_s"])
            for c in TRACES:
                mins[c].extend(env["min"][c])
                maxs[c].extend(env["max"][c])
        return {
            "type": "hello",
            "bucket_s": self.bucket_s,
            "history_s": self.history_s,
            "traces": list(TRACES),
            "buckets": {"t_s": t, "min": mins, "max": maxs},
            "events": list(self.events),
            "stats": self.last_stats,
            "model": self.last_model,
            "hist": self.hist_json(),
            "state": self.state,
            "mode": self.mode,
            "status": self.status,
            "losses": dict(self.losses),
        }

    def window(self, t0_s: float, t1_s: float) -> tuple[dict[str, np.ndarray], dict]:
        """The full-rate state columns with ``t0_s <= t_s <= t1_s`` (as ``ssgmt telemetry
        --record`` writes them) and the enums."""
        with self._lock:
            frames = [
                f
                for f in self._ring
                if float(f["cols"]["t_s"][-1]) >= t0_s and float(f["cols"]["t_s"][0]) <= t1_s
            ]
            enums = dict(frames[-1].get("enums") or {}) if frames else dict(self.enums)
        if not frames:
            return {}, enums
        names = list(frames[-1]["cols"])
        cols = {c: np.concatenate([f["cols"][c] for f in frames]) for c in names}
        keep = (cols["t_s"] >= t0_s) & (cols["t_s"] <= t1_s)
        return {c: np.array(v[keep]) for c, v in cols.items()}, enums

    def kept_range(self) -> tuple[float, float] | None:
        with self._lock:
            if not self._ring:
                return None
            return float(self._ring[0]["cols"]["t_s"][0]), float(self._ring[-1]["cols"]["t_s"][-1])
