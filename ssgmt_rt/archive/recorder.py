"""``ssgmt recorder``: a process of its own, subscribed to the daemon's telemetry, that archives every
run and keeps the black box (docs/ARCHIVE.md says why it is not in the daemon).

- **Runs.** A run starts with a `track`, a `setpoint` (consecutive setpoints are one run) or an
  experiment, at the tick of its event, and ends when the state leaves running / experiment (or a
  new `track` replaces it): the rows of ``[start tick, end tick)`` go to one run file, written and
  flushed every ``archive.flush_s``.
- **Gaps.** A state frame whose ``tick0`` is past the next expected tick is a gap (the daemon
  dropped ticks, or this subscriber fell behind and ZeroMQ dropped frames): it is written to the
  run's ``/gaps`` and counted in the status, never filled in.
- **Black box.** The last ``archive.blackbox_s`` of rows in a preallocated ring; on a ``fault``
  event the window ``blackbox_pre_s`` before to ``blackbox_post_s`` after the latch is written
  with the cause and the event log.
- **A failing archive** (read-only, full): the recorder goes on receiving (the ring stays), logs a
  warning, shows it in its status file (``warning``, ``recording: false``), reports it to the
  daemon (the ``report`` command: a ``warning`` event in the telemetry's event log, where
  ``ssgmt telemetry`` and the dashboard show it) and tries again at the next run.
"""

from __future__ import annotations

import collections
import json
import logging
import math
import os
import signal
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable


from ssgmt_rt.archive.retention import apply_retention
from ssgmt_rt.archive.ring import Ring
from ssgmt_rt.archive.runfile import (
    SUFFIX,
    ArchiveError,
    RunWriter,
    git_commit,
    new_run_id,
    serials_of,
    sha256_file,
    wall_iso,
    write_window,
)
from ssgmt_rt.archive.settings import ArchiveConfig, writable_dir

log = logging.getLogger("ssgmt_rt.archive.recorder")

ACTIVE = ("running", "experiment")
EXPERIMENTS = ("identify", "calibrate")
MAX_CONFIG_BYTES = 1 << 20
EVENT_LOG = 500  # events kept for a black box


@dataclass
class ActiveRun:
    writer: RunWriter
    id: str
    kind: str
    label: str
    start_tick: int
    started_by: str
    end_tick: int | None = None
    outcome: str = ""
    cause: str = ""
    end_deadline: float = math.inf
    labels: list = field(default_factory=list)


@dataclass
class PendingBox:
    fault_tick: int
    cause: str
    t_wall: float
    deadline: float
    run_id: str


def _state_columns():
    from ssgmt_rt.service.protocol import STATE_COLUMNS

    return STATE_COLUMNS


class Recorder:
    def __init__(
        self,
        cfg: ArchiveConfig,
        folder: Path,
        client_factory: Callable[[], Any],
        *,
        status_file: Path | None = None,
        config_path: Path | None = None,
        clock=time.monotonic,
        wall=time.time,
    ):
        self.cfg = cfg
        self.folder = Path(folder)
        self.client_factory = client_factory
        self.status_file = status_file
        self.config_path = config_path
        self.clock, self.wall = clock, wall
        self.columns = _state_columns()
        self.client = None
        self.sub = None
        self.rate_hz: float | None = None
        self.ring: Ring | None = None
        self.enums: dict = {}
        self.run: ActiveRun | None = None  # the open run
        self.closing: list[ActiveRun] = []  # ended, waiting for their last rows
        self.boxes: list[PendingBox] = []
        self.events: collections.deque = collections.deque(maxlen=EVENT_LOG)
        self.gap_log: collections.deque = collections.deque(maxlen=1000)
        self.last_command: dict | None = None
        self.last_run: tuple[str, int, int] | None = None  # id, start tick, stop tick
        self._joined_state: str | None = None
        self._joined_activity = ""
        self.next_tick: int | None = None
        self.last_seq: dict[str, int] = {}
        self.context_cache: dict = {}
        self.stop = False
        # counters for the status
        self.frames = 0
        self.ticks = 0
        self.gaps = 0
        self.lost_ticks = 0
        self.lost_frames = 0
        self.daemon_restarts = 0
        self.runs_written = 0
        self.blackboxes_written = 0
        self.files_failed = 0
        self.deleted = 0
        self.lag_s = 0.0
        self.max_lag_s = 0.0
        self.warning: str | None = None
        self.warnings: list[str] = []
        self.outbox: collections.deque = collections.deque(maxlen=20)  # for the daemon's event log
        self.reported = 0
        self.report_refused: str | None = None
        self.last_files: collections.deque = collections.deque(maxlen=20)
        self._next_status = 0.0
        self._next_retention = 0.0
        reason = writable_dir(self.folder)
        if reason:
            self._warn(f"archive: recording stopped: {reason}")

    # -- the process ----------------------------------------------------------------------------------
    def connect(self, wait_s: float = math.inf) -> bool:
        """Subscribe and learn the loop's rate (waits for the daemon up to ``wait_s``)."""
        from ssgmt_rt.service.client import DaemonUnavailable

        deadline = self.clock() + wait_s
        while not self.stop:
            try:
                if self.client is None:
                    self.client = self.client_factory()
                    self.sub = self.client.subscribe(["state", "event"], hwm=self.cfg.rcvhwm)
                st = self.client.call("status", timeout_s=2.0)
                break
            except DaemonUnavailable:
                if self.clock() >= deadline:
                    return False
                self._write_status(force=True)
                time.sleep(0.5)
        else:
            return False
        self._status_context(st)
        rate = float(st["loop"]["rate_hz"])
        if self.rate_hz != rate or self.ring is None:
            self.rate_hz = rate
            self.ring = Ring(self.columns, int(math.ceil(self.cfg.blackbox_s * rate)))
        self._joined_state = st.get("state")
        self._joined_activity = st.get("activity") or ""
        log.info("recording %s at %g Hz into %s", self.client.telemetry_endpoint, rate, self.folder)
        return True

    @property
    def period_s(self) -> float:
        return 1.0 / self.rate_hz if self.rate_hz else 1e-3

    def serve(self, until: Callable[[], bool] | None = None) -> int:
        if not self.connect():
            return 1
        try:
            while not self.stop and not (until and until()):
                msg = self.sub.next(0.1)
                if msg is not None:
                    self.handle(msg)
                self.tick_housekeeping()
        finally:
            self.close()
        return 0

    def close(self) -> None:
        for run in [*self.closing, *([self.run] if self.run is not None else [])]:
            self._finish_run(run, outcome=run.outcome or "recorder_stopped")
        for box in list(self.boxes):
            self._write_box(box)
        self._write_status(force=True)
        if self.client is not None:
            self.client.close()
            self.client = None

    # -- messages -------------------------------------------------------------------------------------
    def handle(self, msg: dict) -> None:
        topic = msg.get("topic")
        seq = msg.get("seq")
        last = self.last_seq.get(topic)
        if last is not None and isinstance(seq, int):
            if seq <= last and topic == "state":
                self._daemon_restarted()
            elif seq > last + 1:
                self.lost_frames += seq - last - 1
        self.last_seq[topic] = seq
        if topic == "state":
            self._on_state(msg)
        elif topic == "event":
            self._on_event(msg)

    def _tick_of(self, t_s: Any) -> int | None:
        if not isinstance(t_s, (int, float)) or not math.isfinite(t_s):
            return None
        return int(round(t_s * self.rate_hz))

    def _on_state(self, msg: dict) -> None:
        cols, n, tick0 = msg["cols"], int(msg["n"]), int(msg["tick0"])
        self.frames += 1
        if n == 0:
            return
        self.enums = msg.get("enums") or self.enums
        self.lag_s = max(0.0, self.wall() - float(msg.get("t_wall", self.wall())))
        self.max_lag_s = max(self.max_lag_s, self.lag_s)
        if self.next_tick is not None and tick0 > self.next_tick:
            missing = tick0 - self.next_tick
            self.gaps += 1
            self.lost_ticks += missing
            self.gap_log.append((self.next_tick, missing))
            for run in [*self.closing, *([self.run] if self.run is not None else [])]:
                if self.next_tick >= run.start_tick and (
                    run.end_tick is None or self.next_tick < run.end_tick
                ):
                    run.writer.add_gap(self.next_tick, missing)
        self.next_tick = tick0 + n
        self.ticks += n
        self.ring.append(cols)
        if self.run is None and self._joined_state in ACTIVE:
            # the recorder started while a run went on: it is archived from here
            kind = self._kind_of(self._joined_activity, self._joined_state)
            self._joined_state = None
            self._start_run(kind, self._joined_activity, tick0, joined=True)
        self._joined_state = None
        for run in [*self.closing, *([self.run] if self.run is not None else [])]:
            ticks = cols["tick"]
            lo, hi = run.start_tick, run.end_tick
            if ticks[0] >= lo and (hi is None or ticks[-1] < hi):
                self._append(run, cols)
            else:
                keep = (ticks >= lo) & (ticks < hi if hi is not None else True)
                if keep.any():
                    self._append(run, {k: v[keep] for k, v in cols.items()})
        self._check_closing()
        for box in list(self.boxes):
            if self.next_tick > box.fault_tick + self._post_ticks():
                self._write_box(box)

    def _append(self, run: ActiveRun, cols) -> None:
        try:
            run.writer.append(cols)
        except ArchiveError as exc:
            self._write_failed(exc, run)

    def _on_event(self, msg: dict) -> None:
        event = {k: v for k, v in msg.items() if k not in ("v", "topic")}
        self.events.append(event)
        before = self.run
        try:
            self._event(msg)
        finally:
            for run in {id(r): r for r in (before, self.run) if r is not None}.values():
                if not run.writer.closed:
                    run.writer.add_event(event)

    def _event(self, msg: dict) -> None:
        kind = msg.get("kind")
        tick = self._tick_of(msg.get("t_s"))
        if kind == "command":
            if msg.get("cmd") == "report":  # this recorder's own warnings: not who started a run
                return
            self.last_command = {"cmd": msg.get("cmd"), "by": msg.get("by"), "t_wall": msg.get("t_wall")}
            return
        if tick is None:
            return
        if kind == "state":
            new, why = msg.get("new"), str(msg.get("why") or "")
            if new in ACTIVE and self.run is None:
                self._start_run(self._kind_of(why, new), why, tick)
            elif new not in ACTIVE and self.run is not None:
                outcome = {"fault": "fault", "off": "shutdown", "idle": "disarmed"}.get(new)
                if outcome is None:
                    outcome = "aborted" if "aborted" in why else "done" if "done" in why else "stopped"
                self._end_run(tick, outcome, cause=why if new == "fault" else "")
        elif kind in ("track", "setpoint"):
            label = str(msg.get("label") or kind)
            run = self.run
            if run is not None and run.start_tick == tick:
                run.kind, run.label = kind, label  # the state event's run, named
                self._set_run_attrs(run, kind=kind, label=label)
            elif run is not None and kind == "setpoint" and run.kind == "setpoint":
                run.labels.append(label)  # a further setpoint of the sequence
            else:
                if run is not None:
                    self._end_run(tick, "replaced")
                self._start_run(kind, label, tick)
        elif kind == "fault":
            cause = str(msg.get("cause") or "")
            self.boxes.append(
                PendingBox(
                    tick,
                    cause,
                    float(msg.get("t_wall") or self.wall()),
                    self.clock() + self.cfg.blackbox_post_s + 5.0,
                    self._run_at(tick),
                )
            )
            if self.run is not None:
                self._end_run(tick, "fault", cause=cause)
            for run in self.closing:
                if run.outcome == "fault":
                    run.cause = cause

    def _run_at(self, tick: int) -> str:
        """The id of the run that holds ``tick`` (its end tick included), '' if none."""
        for run in [*self.closing, *([self.run] if self.run is not None else [])]:
            if run.start_tick <= tick and (run.end_tick is None or tick <= run.end_tick):
                return run.id
        if self.last_run is not None and self.last_run[1] <= tick <= self.last_run[2]:
            return self.last_run[0]
        return ""

    @staticmethod
    def _kind_of(why: str, state: str | None) -> str:
        first = (why or "").split(" ", 1)[0]
        if state == "experiment":
            return first if first in EXPERIMENTS else "experiment"
        return "setpoint" if first == "setpoint" else "track"

    def _post_ticks(self) -> int:
        return int(round(self.cfg.blackbox_post_s * self.rate_hz))

    # -- runs -------------------------------------------------------------------------------------
    def _start_run(self, kind: str, label: str, tick: int, joined: bool = False) -> None:
        if not self.cfg.runs:
            return
        reason = writable_dir(self.folder)
        if reason:
            self._warn(f"archive: recording stopped: {reason}")
            return
        t_wall = self.wall()
        rid = new_run_id(kind, t_wall, self.folder)
        ctx = self._context()
        by = self.last_command or {}
        started_by = f"{by.get('cmd')} from {by.get('by')}" if by.get("cmd") else ""
        attrs = {
            "id": rid,
            "kind": kind,
            "label": label,
            "joined_late": joined,
            "start_wall": t_wall,
            "start_wall_iso": wall_iso(t_wall),
            "start_tick": tick,
            "start_t_s": tick * self.period_s,
            "rate_hz": self.rate_hz,
            "started_by": started_by,
            "recorder_flush_s": self.cfg.flush_s,
            **ctx,
        }
        try:
            w = RunWriter(
                self.folder / (rid + SUFFIX),
                self.columns,
                attrs,
                flush_s=self.cfg.flush_s,
                enums=self.enums,
                period_s=self.period_s,
                clock=lambda: self.clock(),
            )
        except ArchiveError as exc:
            self._write_failed(exc)
            return
        self.run = ActiveRun(w, rid, kind, label, tick, started_by)
        if self.warning and self.warning.startswith("archive: recording stopped"):
            log.warning("archive: recording again into %s", self.folder)
            self.outbox.append(f"archive: recording again into {self.folder}")
            self.warning = None
        # the rows of the run that arrived before its event
        if self.ring is not None and self.ring.count:
            back = self.ring.window(tick, self.next_tick or tick)
            if back["tick"].size:
                self._append(self.run, back)
            for first, n in self.gap_log:
                if first >= tick and self.run is not None:
                    self.run.writer.add_gap(first, n)
        log.info("run %s started at tick %d (%s)", rid, tick, label)

    def _set_run_attrs(self, run: ActiveRun, **attrs) -> None:
        try:
            run.writer.set_attrs(**attrs)
        except ArchiveError as exc:
            self._write_failed(exc, run)

    def _end_run(self, tick: int, outcome: str, cause: str = "") -> None:
        """The open run ends before ``tick``; it is closed once its rows up to there have come."""
        run, self.run = self.run, None
        run.end_tick, run.outcome, run.cause = max(tick, run.start_tick), outcome, cause
        run.end_deadline = self.clock() + 3.0
        self.closing.append(run)
        self._check_closing()

    def _check_closing(self) -> None:
        for run in list(self.closing):
            if self.next_tick is not None and self.next_tick >= run.end_tick:
                self._finish_run(run)

    def _finish_run(self, run: ActiveRun, outcome: str | None = None) -> None:
        if run is self.run:
            self.run = None
        if run in self.closing:
            self.closing.remove(run)
        if run.writer.closed:
            return
        stop_tick = run.end_tick if run.end_tick is not None else (self.next_tick or run.start_tick)
        t_wall = self.wall()
        final = {
            "outcome": outcome or run.outcome or "unknown",
            "cause": run.cause,
            "stop_wall": t_wall,
            "stop_wall_iso": wall_iso(t_wall),
            "stop_tick": stop_tick,
            "stop_t_s": stop_tick * self.period_s,
            "ticks_expected": stop_tick - run.start_tick,
            "labels": run.labels,
        }
        if self.enums:
            final["enums"] = self.enums
        try:
            run.writer.close(end_tick=run.end_tick, **final)
        except ArchiveError as exc:
            self._write_failed(exc, run)
            return
        self.runs_written += 1
        self.last_run = (run.id, run.start_tick, stop_tick)
        self.last_files.append(str(run.writer.path))
        log.info(
            "run %s: %s, %d rows, %d gaps", run.id, final["outcome"], run.writer.rows, run.writer.gap_count
        )

    def _daemon_restarted(self) -> None:
        self.daemon_restarts += 1
        log.warning("telemetry sequence restarted: the daemon restarted")
        for run in [*self.closing, *([self.run] if self.run is not None else [])]:
            run.cause = "the daemon restarted"
            self._finish_run(run, outcome="lost")
        self.next_tick = None
        self.last_seq.clear()
        if self.ring is not None:
            self.ring.clear()
        self.gap_log.clear()

    # -- the black box ------------------------------------------------------------------------------
    def _write_box(self, box: PendingBox) -> None:
        self.boxes.remove(box)
        pre = int(round(self.cfg.blackbox_pre_s * self.rate_hz))
        post = self._post_ticks()
        win = self.ring.window(box.fault_tick - pre, box.fault_tick + post + 1)
        ticks = win["tick"]
        lo = int(ticks[0]) if ticks.size else box.fault_tick
        hi = int(ticks[-1]) if ticks.size else box.fault_tick
        gaps = [(f, n) for f, n in self.gap_log if lo <= f <= hi]
        attrs = {
            "label": box.cause,
            "cause": box.cause,
            "outcome": "fault",
            "fault_tick": box.fault_tick,
            "fault_t_s": box.fault_tick * self.period_s,
            "fault_wall": box.t_wall,
            "fault_wall_iso": wall_iso(box.t_wall),
            "start_tick": lo,
            "stop_tick": hi + 1,
            "start_wall": box.t_wall - (box.fault_tick - lo) * self.period_s,
            "start_wall_iso": wall_iso(box.t_wall - (box.fault_tick - lo) * self.period_s),
            "pre_s": (box.fault_tick - lo) * self.period_s,
            "post_s": (hi - box.fault_tick) * self.period_s,
            "pre_s_configured": self.cfg.blackbox_pre_s,
            "post_s_configured": self.cfg.blackbox_post_s,
            "rate_hz": self.rate_hz,
            "run_id": box.run_id,
            **self._cached_context(),
        }
        reason = writable_dir(self.folder)
        if reason:
            self._warn(f"archive: black box of {box.cause!r} not written: {reason}")
            self.files_failed += 1
            return
        try:
            path = write_window(
                self.folder,
                "blackbox",
                self.columns,
                win,
                attrs,
                enums=self.enums,
                events=list(self.events),
                gaps=gaps,
                t_wall=box.t_wall,
                period_s=self.period_s,
            )
        except ArchiveError as exc:
            self.files_failed += 1
            self._warn(f"archive: black box of {box.cause!r} not written: {exc}")
            return
        self.blackboxes_written += 1
        self.last_files.append(str(path))
        log.warning(
            "black box of %s written to %s (%.2f s before, %.2f s after)",
            box.cause,
            path,
            attrs["pre_s"],
            attrs["post_s"],
        )

    # -- context ------------------------------------------------------------------------------------
    def _status_context(self, st: dict) -> dict:
        from ssgmt_rt import __version__

        d, m, rig = st.get("daemon") or {}, st.get("models") or {}, st.get("rig") or {}
        ctx = {
            "package_version": __version__,
            "git_commit": git_commit(),
            "daemon_version": d.get("version"),
            "daemon_pid": d.get("pid"),
            "protocol": d.get("protocol"),
            "telemetry_endpoint": d.get("telemetry_endpoint"),
            "rig_name": rig.get("name"),
            "rig_simulated": rig.get("simulated"),
            "rig": rig,
            "rig_serials": serials_of(rig.get("identity")),
            "axis": st.get("axis") or "",
            "models_source": m.get("source"),
            "models_path": m.get("path"),
            "models_sha256": m.get("sha256"),
            "models_based_on_sha256": m.get("based_on_sha256"),
        }
        cfg_path = d.get("config") or (str(self.config_path) if self.config_path else "")
        ctx["config_path"] = cfg_path
        text, sha = "", ""
        for candidate in (cfg_path, str(self.config_path or "")):
            if not candidate:
                continue
            try:
                p = Path(candidate)
                if p.is_file() and p.stat().st_size <= MAX_CONFIG_BYTES:
                    raw = p.read_bytes()
                    text, sha = raw.decode("utf-8", "replace"), sha256_file(p)
                    break
            except OSError:
                continue
        ctx["config_yaml"], ctx["config_sha256"] = text, sha
        self.context_cache.update(ctx)
        return ctx

    def _context(self) -> dict:
        from ssgmt_rt.service.client import DaemonError, DaemonUnavailable

        try:
            st = self.client.call("status", timeout_s=2.0)
            ctx = self._status_context(st)
            try:
                ctx["params"] = self.client.call("get_params", timeout_s=2.0)
            except DaemonError:
                pass
            self.context_cache["params"] = ctx.get("params")
            ctx["context_stale"] = False
            return ctx
        except (DaemonUnavailable, DaemonError):
            return {**self._cached_context(), "context_stale": True}

    def _cached_context(self) -> dict:
        return {k: v for k, v in self.context_cache.items() if v is not None}

    # -- failures and status ------------------------------------------------------------------------
    def _warn(self, message: str) -> None:
        if message != self.warning:
            log.warning("%s", message)
            self.outbox.append(message)
        self.warning = message
        self.warnings.append(f"{wall_iso(self.wall())} {message}")
        del self.warnings[:-20]

    def _write_failed(self, exc: Exception, run: ActiveRun | None = None) -> None:
        run = run or self.run
        if run is self.run:
            self.run = None
        if run in self.closing:
            self.closing.remove(run)
        if run is not None:
            run.writer._abandon()
        self.files_failed += 1
        self._warn(
            f"archive: recording stopped: {exc} (the recorder goes on; it tries again at the next run)"
        )

    def send_reports(self) -> None:
        """The warnings not yet told to the daemon, as ``report`` commands (a daemon that does not
        answer: kept for later; one that refuses, e.g. an observer key: logged once, dropped)."""
        from ssgmt_rt.service.client import DaemonError, DaemonUnavailable

        while self.outbox and self.client is not None:
            message = self.outbox[0]
            text = message.split(": ", 1)[1] if message.startswith("archive: ") else message
            try:
                self.client.call("report", source="archive", message=text, timeout_s=1.0)
            except DaemonUnavailable:
                return
            except DaemonError as exc:
                if self.report_refused is None:
                    log.warning("the daemon refuses the recorder's reports: %s: %s", exc.code, exc.message)
                self.report_refused = f"{exc.code}: {exc.message}"
            except Exception as exc:  # telling the daemon must never stop the recording
                log.warning("cannot report to the daemon: %s: %s", type(exc).__name__, exc)
                self.report_refused = f"{type(exc).__name__}: {exc}"
            else:
                self.reported += 1
            self.outbox.popleft()

    def tick_housekeeping(self) -> None:
        now = self.clock()
        if self.outbox:
            self.send_reports()
        for run in list(self.closing):
            if now >= run.end_deadline:
                self._finish_run(run)  # the end rows never came (a gap): close anyway
        for run in [*self.closing, *([self.run] if self.run is not None else [])]:
            try:
                run.writer.maybe_flush()
            except ArchiveError as exc:
                self._write_failed(exc, run)
        for box in list(self.boxes):
            if now >= box.deadline:
                self._write_box(box)
        if now >= self._next_retention and (self.cfg.keep_days > 0 or self.cfg.keep_gb > 0):
            self._next_retention = now + self.cfg.retention_every_s
            self.retention()
        self._write_status()

    def retention(self) -> list[Path]:
        protect = [r.writer.path for r in [*self.closing, *([self.run] if self.run else [])]]
        deleted = apply_retention(
            self.folder,
            keep_days=self.cfg.keep_days,
            keep_bytes=self.cfg.keep_gb * 1e9,
            protect=protect,
            now=self.wall(),
        )
        self.deleted += len(deleted)
        for p in deleted:
            log.info("retention: deleted %s", p.name)
        return deleted

    def status(self) -> dict:
        run = self.run
        return {
            "pid": os.getpid(),
            "t_wall": self.wall(),
            "archive_dir": str(self.folder),
            "connected": self.rate_hz is not None,
            "rate_hz": self.rate_hz,
            "recording": self.warning is None or not self.warning.startswith("archive: recording stopped"),
            "warning": self.warning,
            "warnings": list(self.warnings),
            "reported": self.reported,
            "report_refused": self.report_refused,
            "run": None
            if run is None
            else {
                "id": run.id,
                "kind": run.kind,
                "label": run.label,
                "path": str(run.writer.path),
                "rows": run.writer.rows,
                "gaps": run.writer.gap_count,
            },
            "frames": self.frames,
            "ticks": self.ticks,
            "gaps": self.gaps,
            "lost_ticks": self.lost_ticks,
            "lost_frames": self.lost_frames,
            "lag_s": self.lag_s,
            "max_lag_s": self.max_lag_s,
            "daemon_restarts": self.daemon_restarts,
            "runs_written": self.runs_written,
            "blackboxes_written": self.blackboxes_written,
            "files_failed": self.files_failed,
            "deleted": self.deleted,
            "last_files": list(self.last_files),
            "blackbox_s": self.cfg.blackbox_s,
            "ring_rows": self.ring.count if self.ring else 0,
        }

    def _write_status(self, force: bool = False) -> None:
        now = self.clock()
        if self.status_file is None or (not force and now < self._next_status):
            return
        self._next_status = now + 1.0
        tmp = self.status_file.with_name(self.status_file.name + ".tmp")
        try:
            tmp.write_text(json.dumps(self.status(), default=str))
            os.replace(tmp, self.status_file)
        except OSError as exc:
            if self.warning is None:
                self._warn(
                    f"recorder: cannot write its status file {self.status_file}: {exc.strerror or exc}"
                )


def run_recorder(
    config: dict,
    cfg: ArchiveConfig,
    folder: Path,
    status_file: Path | None,
    client_factory: Callable[[], Any],
    config_path: Path | None = None,
) -> int:
    rec = Recorder(cfg, folder, client_factory, status_file=status_file, config_path=config_path)

    def stop(*_):
        rec.stop = True

    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)
    return rec.serve()
