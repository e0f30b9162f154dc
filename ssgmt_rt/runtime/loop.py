"""The fixed-rate control loop: absolute-deadline scheduling, the clocks, self-measurement.

The same :class:`Loop` runs the daemon (against :class:`RealClock`) and ``ssgmt simulate`` / tests
(against :class:`SimClock`, where waiting is a jump of simulated time). Per tick::

    clock.sleep_until(deadline)            # absolute deadline: base + j * period_s
    late = clock.now_s() - deadline        # wake-up lateness
    s = rig.read()                         # sample of the period just ended
    u = tick_fn(s, t_s)                    # t_s = loop time of this tick (k * period_s)
    rig.write(u)                           # compute time = read + tick_fn + write
    observer(k, t_s, s, u, late, compute)  # optional: telemetry capture
    missed = clock.now_s() > deadline + period_s

A missed deadline is counted, never skipped (after a stall the overdue ticks run back to back);
``max_consecutive_misses`` in a row, or a :class:`RigError`, call ``on_fault``. The thread's
real-time settings (affinity, priority, memory lock, PM QoS) are ssgmt_rt.runtime.realtime's;
the loop applies them around ``run`` and owns the garbage collector's mode (``gc_mode``).
"""

from __future__ import annotations

import array
import ctypes
import gc
import logging
import math
import os
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Protocol

import numpy as np

from drivers.interface import Rig, RigError, Sample
from ssgmt_rt.config import ConfigError, bounds
from ssgmt_rt.runtime.realtime import (
    GC_MODES,
    LIBC,
    RealtimeOptions,
    realtime_scheduled,
    apply_realtime,
    restore_realtime,
    set_timer_slack,
)

try:  # the deadline waits in C with the GIL released (setup.py); the Python waits below otherwise
    from ssgmt_rt.runtime import _wait  # type: ignore[attr-defined]
except ImportError:  # pragma: no cover - no C compiler at install
    _wait = None

log = logging.getLogger("ssgmt_rt.runtime.loop")

RATE_MIN_HZ = 100.0
RATE_MAX_HZ = 10_000.0

# --------------------------------------------------------------------------------------------------
# clock_nanosleep (Linux); time.sleep where libc lacks it
# --------------------------------------------------------------------------------------------------

_CLOCK_MONOTONIC = 1
_TIMER_ABSTIME = 1


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


_clock_nanosleep = getattr(LIBC, "clock_nanosleep", None) if LIBC is not None else None
if _clock_nanosleep is not None:
    _clock_nanosleep.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.POINTER(_Timespec), ctypes.c_void_p]
    _clock_nanosleep.restype = ctypes.c_int


class Clock(Protocol):
    spins: bool

    def now_s(self) -> float: ...

    def sleep_until(self, deadline_s: float) -> None: ...

    def prepare(self) -> list[str]: ...


WAIT_POLICIES = ("sleep", "sleep_spin", "spin")


class RealClock:
    """CLOCK_MONOTONIC with an absolute-deadline wait.

    ``policy="sleep"``: a single ``clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME)``; the wake-up
    lateness is the kernel's timer latency (tens of µs on a normal kernel with 1 ns timer slack).
    ``policy="sleep_spin"``: sleep until ``spin_s`` before the deadline, then poll the clock; costs
    about ``spin_s / period`` of a core and removes most of the timer latency. Never used at
    real-time priority (a spinning SCHED_FIFO thread can starve the machine).
    ``policy="spin"``: never sleep; poll the clock until the deadline. The loop's core is always
    busy, and the wake-up depends on no timer interrupt: on a VM whose host delivers them late
    (0.5-7.5 ms, about once a second on this project's machine: bench/timer_trace.py) it keeps the
    deadlines a sleep would miss. Normal scheduling only, like ``sleep_spin``; pin the loop (``loop.cpus``) and
    keep the daemon's other threads off its CPU (``daemon.cpus``), or they share the core with it.

    The waits are C (``runtime/_wait.c``) where it is built: they release the GIL while they
    sleep or poll, so the daemon's other threads run meanwhile; the spinning ones take it back
    ``grab_s`` before the deadline.
    """

    def __init__(
        self,
        policy: str = "sleep_spin",
        spin_s: float = 150e-6,
        timer_slack_ns: int = 1,
        grab_s: float = 30e-6,
    ):
        if policy not in WAIT_POLICIES:
            raise ValueError(f"wait policy must be one of {', '.join(WAIT_POLICIES)}, got {policy!r}")
        if not (0.0 <= spin_s <= 1e-3):
            raise ValueError(f"spin_s must be within [0, 1 ms], got {spin_s!r}")
        if not (0.0 <= grab_s <= 1e-3):
            raise ValueError(f"grab_s must be within [0, 1 ms], got {grab_s!r}")
        self.policy = policy
        self.spin_s = float(spin_s) if policy == "sleep_spin" else 0.0
        self.spins = policy != "sleep"
        self.timer_slack_ns = int(timer_slack_ns)
        #: the spinning waits take the GIL back this long before the deadline (the C wait): a
        #: thread holding it then delays the wait's end, not the tick
        self.grab_s = float(grab_s)
        self._ts = _Timespec()
        self._ts_ref = ctypes.byref(self._ts)
        self.now_s = time.monotonic  # CLOCK_MONOTONIC on Linux, the clock clock_nanosleep uses
        #: the C wait releases the GIL while it waits (None: the Python waits, which hold it
        #: while they poll)
        self.native = _wait is not None
        self._wait = self._wait_fn()

    def _wait_fn(self) -> Callable[[float], None]:
        if _wait is None:
            return self._sleep_until_py
        grab = self.grab_s
        if self.policy == "spin":
            spin_until = _wait.spin_until
            return lambda deadline_s: spin_until(deadline_s, grab)
        if self.spin_s:
            sleep_spin_until, spin = _wait.sleep_spin_until, self.spin_s
            return lambda deadline_s: sleep_spin_until(deadline_s, spin, grab)
        return _wait.sleep_until

    def prepare(self) -> list[str]:
        """Per-thread setup (call in the loop's thread): timer slack; refuse spinning at RT priority."""
        if self.spins and realtime_scheduled():
            raise ValueError(
                f"wait policy {self.policy!r} at real-time priority could starve the "
                f"machine; use 'sleep' with SCHED_FIFO"
            )
        warning = set_timer_slack(self.timer_slack_ns)
        return [warning] if warning else []

    def _sleep_abs(self, deadline_s: float) -> None:
        if _clock_nanosleep is None:
            delay = deadline_s - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            return
        sec = math.floor(deadline_s)
        self._ts.tv_sec = int(sec)
        self._ts.tv_nsec = int((deadline_s - sec) * 1e9)
        while _clock_nanosleep(_CLOCK_MONOTONIC, _TIMER_ABSTIME, self._ts_ref, None) == 4:  # EINTR
            pass

    def sleep_until(self, deadline_s: float) -> None:
        self._wait(deadline_s)

    def _sleep_until_py(self, deadline_s: float) -> None:
        """The waits without the C module: the spinning ones hold the GIL while they poll."""
        if self.policy == "spin":
            now = time.monotonic
            while now() < deadline_s:
                pass
        elif self.spin_s:
            wake = deadline_s - self.spin_s
            if wake > time.monotonic():
                self._sleep_abs(wake)
            now = time.monotonic
            while now() < deadline_s:
                pass
        elif deadline_s > time.monotonic():
            # not for a deadline already past (a tick that is late runs at once): the call releases
            # the GIL, and another thread holding it then delays the overdue tick further
            self._sleep_abs(deadline_s)


class SimClock:
    """Simulated time: ``sleep_until`` jumps to the deadline at once; ``now_s`` never moves by itself."""

    spins = False

    def __init__(self, start_s: float = 0.0):
        self._t_s = float(start_s)

    def now_s(self) -> float:
        return self._t_s

    def sleep_until(self, deadline_s: float) -> None:
        if deadline_s > self._t_s:
            self._t_s = deadline_s

    def prepare(self) -> list[str]:
        return []


# --------------------------------------------------------------------------------------------------
# Statistics
# --------------------------------------------------------------------------------------------------


class LoopStats:
    """Per-tick lateness and compute time, deadline misses. Fixed-size; nothing allocated per tick.

    Histograms have ``bin_s`` (1 µs) bins up to ``n_bins * bin_s`` (20 ms) plus one overflow bin;
    maxima are exact. Percentiles are reported as the upper edge of their bin (conservative),
    capped at the exact maximum.
    """

    def __init__(self, period_s: float, *, bin_s: float = 1e-6, n_bins: int = 20_000):
        self.period_s = float(period_s)
        self.bin_s = float(bin_s)
        self.n_bins = int(n_bins)
        self._inv_bin = 1.0 / self.bin_s
        self.reset()

    def reset(self) -> None:
        self.ticks = 0
        self.misses = 0
        self.consecutive_misses = 0
        self.longest_miss_run = 0
        self.last_miss_tick = -1
        self.last_miss_t_s = math.nan  # loop time of the last miss
        self.last_miss_wall_s = math.nan  # time.time() of the last miss
        self.io_errors = 0
        self.late_max_s = 0.0
        self.compute_max_s = 0.0
        self.late_sum_s = 0.0
        self.compute_sum_s = 0.0
        # array('q'): as cheap as a list to bump per tick, and readable as numpy without a copy
        self.late_hist = array.array("q", bytes(8 * (self.n_bins + 1)))
        self.compute_hist = array.array("q", bytes(8 * (self.n_bins + 1)))
        # the same counts per block of _BLOCK bins, kept by the loop as it counts: the reader's
        # percentile search starts from these instead of summing 20 000 bins (_percentiles)
        n_blocks = self.n_bins // self._BLOCK + 1
        self.late_blocks = array.array("q", bytes(8 * n_blocks))
        self.compute_blocks = array.array("q", bytes(8 * n_blocks))

    def record(self, late_s: float, compute_s: float, missed: bool, t_s: float) -> None:
        self.ticks += 1
        if late_s < 0.0:
            late_s = 0.0
        inv_bin, n_bins, blk = self._inv_bin, self.n_bins, self._BLOCK
        i = int(late_s * inv_bin)
        if i > n_bins:
            i = n_bins
        self.late_hist[i] += 1
        self.late_blocks[i // blk] += 1
        i = int(compute_s * inv_bin)
        if i > n_bins:
            i = n_bins
        self.compute_hist[i] += 1
        self.compute_blocks[i // blk] += 1
        self.late_sum_s += late_s
        self.compute_sum_s += compute_s
        if late_s > self.late_max_s:
            self.late_max_s = late_s
        if compute_s > self.compute_max_s:
            self.compute_max_s = compute_s
        if missed:
            self.misses += 1
            self.consecutive_misses += 1
            if self.consecutive_misses > self.longest_miss_run:
                self.longest_miss_run = self.consecutive_misses
            self.last_miss_tick = self.ticks - 1
            self.last_miss_t_s = t_s
            self.last_miss_wall_s = time.time()
        elif self.consecutive_misses:
            self.consecutive_misses = 0

    _BLOCK = 100  # bins per block of the two-level percentile search

    @classmethod
    def _percentiles(
        cls,
        hist: np.ndarray,
        qs: tuple[float, ...],
        bin_s: float,
        max_s: float,
        blocks: np.ndarray | None = None,
    ) -> list[float]:
        """The ``qs`` percentiles of a histogram: each the upper edge of the first bin whose
        cumulative count reaches ``q`` of the total (capped at the exact maximum). Searched block by
        block — sums of ``_BLOCK`` bins (``blocks``, else summed here), then the cumulative counts
        inside one block — so that a reader (the 10 Hz stats frame in the loop's own thread,
        ``status`` in the main thread) makes only short numpy calls on small arrays: a copy and a
        cumulative sum of all 20 000 bins took ~50 µs with the GIL held. ``hist`` and ``blocks`` may be the live
        arrays the loop keeps counting into: a tick counted meanwhile moves nothing by more than
        that one count."""
        blk = cls._BLOCK
        if blocks is None:
            blocks = np.add.reduceat(hist, np.arange(0, len(hist), blk))
        cum_blocks = np.cumsum(blocks)
        total = int(cum_blocks[-1])
        if total <= 0:
            return [0.0 for _ in qs]
        last = len(cum_blocks) - 1
        out = []
        for q in qs:
            target = math.ceil(q * total)  # integer counts: the first cumulative >= q·total
            bi = min(int(np.searchsorted(cum_blocks, target, side="left")), last)
            base = int(cum_blocks[bi - 1]) if bi else 0
            seg = np.cumsum(hist[bi * blk : (bi + 1) * blk]) + base
            i = bi * blk + min(int(np.searchsorted(seg, target, side="left")), len(seg) - 1)
            out.append(min((i + 1) * bin_s, max_s))
        return out

    def _live(self, kind: str) -> tuple[np.ndarray, np.ndarray]:
        """One histogram and its block sums as numpy views (no copy) of the loop's counters."""
        if kind == "late":
            return (
                np.frombuffer(self.late_hist, dtype=np.int64),
                np.frombuffer(self.late_blocks, dtype=np.int64),
            )
        return (
            np.frombuffer(self.compute_hist, dtype=np.int64),
            np.frombuffer(self.compute_blocks, dtype=np.int64),
        )

    def percentile_us(self, kind: str, q: float) -> float:
        """``kind`` "late" or "compute"; ``q`` in [0, 1]."""
        mx = self.late_max_s if kind == "late" else self.compute_max_s
        hist, blocks = self._live(kind)
        return 1e6 * self._percentiles(hist, (q,), self.bin_s, mx, blocks)[0]

    def late_histogram_us(self) -> tuple[list[float], list[int]]:
        """(bin lower edges in µs, counts) up to the last non-empty bin (the overflow bin last)."""
        hist = np.frombuffer(self.late_hist, dtype=np.int64).copy()
        nz = np.flatnonzero(hist)
        last = int(nz[-1]) if nz.size else 0
        return [i * self.bin_s * 1e6 for i in range(last + 1)], hist[: last + 1].tolist()

    def summary(self) -> dict[str, Any]:
        """JSON-ready figures: what ``ssgmt status --json`` shows under ``loop``."""
        b = self.bin_s
        lmax, cmax = self.late_max_s, self.compute_max_s
        ticks = self.ticks
        (lh, lb), (ch, cb) = self._live("late"), self._live("compute")
        late50, late99 = self._percentiles(lh, (0.5, 0.99), b, lmax, lb)
        comp50, comp99 = self._percentiles(ch, (0.5, 0.99), b, cmax, cb)

        def us(x: float) -> float:
            return round(1e6 * x, 1)

        return {
            "rate_hz": round(1.0 / self.period_s, 6),
            "ticks": ticks,
            "overruns": self.misses,
            "miss_fraction": (self.misses / ticks) if ticks else 0.0,
            "consecutive_misses": self.consecutive_misses,
            "longest_miss_run": self.longest_miss_run,
            "last_miss_tick": self.last_miss_tick,
            "last_miss_t_s": None if math.isnan(self.last_miss_t_s) else self.last_miss_t_s,
            "last_miss_wall_s": None if math.isnan(self.last_miss_wall_s) else self.last_miss_wall_s,
            "io_errors": self.io_errors,
            "late_us": {
                "p50": us(late50),
                "p99": us(late99),
                "max": us(lmax),
                "mean": us(self.late_sum_s / ticks) if ticks else 0.0,
            },
            "compute_us": {
                "p50": us(comp50),
                "p99": us(comp99),
                "max": us(cmax),
                "mean": us(self.compute_sum_s / ticks) if ticks else 0.0,
            },
        }


# --------------------------------------------------------------------------------------------------
# Configuration
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class LoopConfig:
    """The ``loop:`` section of a configuration file."""

    rate_hz: float = field(default=1000.0, metadata=bounds(ge=RATE_MIN_HZ, le=RATE_MAX_HZ, doc="loop rate"))
    wait_policy: str = field(default="sleep_spin", metadata=bounds(choices=WAIT_POLICIES))
    spin_s: float = field(default=150e-6, metadata=bounds(ge=0.0, le=1e-3))
    timer_slack_ns: int = field(default=1, metadata=bounds(ge=1, le=1_000_000))
    priority: int = field(default=0, metadata=bounds(ge=0, le=99, doc="SCHED_FIFO priority; 0 = normal"))
    cpus: list[int] = field(default_factory=list, metadata=bounds(ge=0))
    lock_memory: bool = False
    gc_mode: str = field(default="manual", metadata=bounds(choices=GC_MODES))
    gc_every_ticks: int = field(default=1000, metadata=bounds(ge=1))
    max_consecutive_misses: int = field(default=10, metadata=bounds(ge=1))
    cpu_latency_us: int = field(
        default=-1,
        metadata=bounds(
            ge=-1,
            le=1_000_000,
            doc="hold a PM QoS CPU-latency request of this many µs while the loop "
            "runs (0: the idle loop polls instead of halting): for the CPUs in "
            "`cpus` when the loop is pinned to fewer than all (sysfs "
            "pm_qos_resume_latency_us), else for all (/dev/cpu_dma_latency, as "
            "cyclictest does); -1 makes none",
        ),
    )

    @property
    def period_s(self) -> float:
        return 1.0 / self.rate_hz

    def validate(self) -> None:
        n_cpus = os.cpu_count() or 1  # a larger number overflows, or fails, in sched_setaffinity
        for i, cpu in enumerate(self.cpus):
            if cpu >= n_cpus:
                raise ConfigError(
                    f"cpus[{i}]", f"must be < {n_cpus} (this machine has CPUs 0..{n_cpus - 1}), got {cpu}"
                )
        if self.priority > 0 and self.wait_policy != "sleep":
            raise ConfigError(
                "wait_policy",
                f"must be 'sleep' at real-time priority (priority "
                f"{self.priority}): spinning at SCHED_FIFO can starve "
                f"the machine, got {self.wait_policy!r}",
            )

    def realtime(self) -> RealtimeOptions:
        return RealtimeOptions(
            self.priority,
            tuple(self.cpus),
            self.lock_memory,
            self.gc_mode,
            self.gc_every_ticks,
            self.cpu_latency_us,
        )

    def clock(self) -> RealClock:
        return RealClock(self.wait_policy, self.spin_s, self.timer_slack_ns)


# --------------------------------------------------------------------------------------------------
# The loop
# --------------------------------------------------------------------------------------------------

TickFn = Callable[[Sample, float], float]
Observer = Callable[[int, float, Sample, float, float, float], None]


class Loop:
    """Read → tick_fn → write at a fixed period against ``clock``; measures itself every tick."""

    def __init__(
        self,
        rig: Rig,
        tick_fn: TickFn,
        clock: Clock,
        period_s: float,
        *,
        max_consecutive_misses: int = 10,
        on_fault: Callable[[str], None] | None = None,
        observer: Observer | None = None,
        realtime: RealtimeOptions | None = None,
    ):
        rate = 1.0 / period_s if period_s > 0 else math.inf
        if not (RATE_MIN_HZ * (1 - 1e-9) <= rate <= RATE_MAX_HZ * (1 + 1e-9)):
            raise ValueError(
                f"loop rate must be within {RATE_MIN_HZ:g}-{RATE_MAX_HZ:g} Hz, "
                f"got period_s={period_s!r} ({rate:g} Hz)"
            )
        if max_consecutive_misses < 1:
            raise ValueError(f"max_consecutive_misses must be >= 1, got {max_consecutive_misses}")
        self.rig = rig
        self.tick_fn = tick_fn
        self.clock = clock
        self.period_s = float(period_s)
        self.max_consecutive_misses = int(max_consecutive_misses)
        self.on_fault = on_fault
        self.observer = observer
        self.realtime = realtime or RealtimeOptions(gc_mode="normal")
        self.stats = LoopStats(self.period_s)
        self.tick_index = 0  # ticks run so far (across run() calls)
        self.warnings: list[str] = []
        self.running = False
        self._miss_fault_raised = False
        self._last_deadline_s = -math.inf
        self._anchor: tuple[float, int] | None = None

    @property
    def t_s(self) -> float:
        """Loop time of the next tick."""
        return self.tick_index * self.period_s

    # -- real-time setup ---------------------------------------------------------------------------
    def _warn(self, text: str) -> None:
        self.warnings.append(text)
        log.warning(text)

    def _setup(self) -> dict:
        saved: dict[str, Any] = {"gc_enabled": gc.isenabled()}
        for w in self.clock.prepare():
            self._warn(w)
        rt = self.realtime
        saved.update(apply_realtime(rt, self.clock, self._warn))
        if rt.gc_mode in ("freeze", "manual"):
            gc.collect()
            gc.freeze()
        if rt.gc_mode == "manual":
            gc.disable()
        return saved

    def _teardown(self, saved: dict) -> None:
        if saved.get("gc_enabled"):
            gc.enable()
        restore_realtime(saved)

    # -- the loop ------------------------------------------------------------------------------------
    def _fault(self, cause: str) -> None:
        if self.on_fault is not None:
            self.on_fault(cause)

    def run(self, n_ticks: int | None = None, stop_event: threading.Event | None = None) -> LoopStats:
        """Run ``n_ticks`` ticks (None: until ``stop_event`` is set). Returns the (cumulative) stats."""
        if n_ticks is not None and n_ticks < 0:
            raise ValueError(f"n_ticks must be >= 0, got {n_ticks}")
        saved = self._setup()
        self.running = True
        rig, tick_fn, clock, observer = self.rig, self.tick_fn, self.clock, self.observer
        stats = self.stats
        period = self.period_s
        now = clock.now_s
        perf = time.perf_counter
        gc_every = self.realtime.gc_every_ticks if self.realtime.gc_mode == "manual" else 0
        t_now = now()
        if self._anchor is None or t_now > self._last_deadline_s + period:
            self._anchor = (t_now, self.tick_index)  # (re)start the deadline grid now
        base, k0 = self._anchor  # else: continue the grid exactly
        record = stats.record
        stopped = stop_event.is_set if stop_event is not None else None
        max_misses = self.max_consecutive_misses
        j = 0
        try:
            while n_ticks is None or j < n_ticks:
                if stopped is not None and stopped():
                    break
                k = self.tick_index
                deadline = base + (k - k0) * period
                self._last_deadline_s = deadline
                clock.sleep_until(deadline)
                late = now() - deadline
                t_s = k * period
                c0 = perf()
                try:
                    sample = rig.read()
                    u = tick_fn(sample, t_s)
                    rig.write(u)
                except RigError as exc:
                    stats.io_errors += 1
                    rig.safe()
                    sample, u = None, math.nan
                    self._fault(f"rig I/O error: {exc}")
                compute = perf() - c0
                if observer is not None and sample is not None:
                    observer(k, t_s, sample, u, late, compute)
                missed = now() > deadline + period
                record(late, compute, missed, t_s)
                if missed:
                    if stats.consecutive_misses >= max_misses and not self._miss_fault_raised:
                        self._miss_fault_raised = True
                        self._fault(
                            f"{stats.consecutive_misses} consecutive deadline misses "
                            f"(limit {max_misses}) at t={t_s:.3f} s"
                        )
                elif self._miss_fault_raised:
                    self._miss_fault_raised = False
                k += 1
                self.tick_index = k
                j += 1
                if gc_every and k % gc_every == 0:
                    # young generation every gc_every ticks, the middle one every 10th time, the
                    # old one every 100th: cyclic garbage is still freed (the frozen start-up heap
                    # is never scanned), each collection in one tick's slack
                    n = k // gc_every
                    gc.collect(2 if n % 100 == 0 else 1 if n % 10 == 0 else 0)
        except BaseException:
            rig.safe()
            raise
        finally:
            self.running = False
            self._teardown(saved)
        return stats


def loop_from_config(
    cfg: LoopConfig, rig: Rig, tick_fn: TickFn, clock: Clock | None = None, **kwargs
) -> Loop:
    """A Loop as the ``loop:`` section describes it (RealClock by default)."""
    return Loop(
        rig,
        tick_fn,
        clock if clock is not None else cfg.clock(),
        cfg.period_s,
        max_consecutive_misses=cfg.max_consecutive_misses,
        realtime=cfg.realtime(),
        **kwargs,
    )
