"""The loop thread's real-time settings: CPU affinity, SCHED_FIFO priority, memory lock, timer
slack and PM QoS CPU-latency requests. Each one that is not permitted is a warning, never a failure.

:func:`apply_realtime` sets them in the calling thread (the loop's) from :class:`RealtimeOptions`
and :func:`restore_realtime` undoes them; the helpers are also used on their own (the daemon's
other threads, the simulated rig's own process, bench/bench_platform.py).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import struct
from dataclasses import dataclass
from typing import Any, Callable, Iterable

_PR_SET_TIMERSLACK = 29
_MCL_CURRENT, _MCL_FUTURE, _MCL_ONFAULT = 1, 2, 4


def _load_libc():
    try:
        name = ctypes.util.find_library("c") or "libc.so.6"
        return ctypes.CDLL(name, use_errno=True)
    except OSError:
        return None


#: the C library (None where it cannot be loaded); each helper degrades to a warning without it
LIBC = _load_libc()


def set_timer_slack(ns: int) -> str | None:
    """Set the calling thread's timer slack; returns a warning string when it cannot."""
    prctl = getattr(LIBC, "prctl", None) if LIBC is not None else None
    if prctl is None:
        return "timer slack: prctl not available on this platform (default slack ~50 us applies)"
    if prctl(_PR_SET_TIMERSLACK, ctypes.c_ulong(int(ns)), 0, 0, 0) != 0:
        err = ctypes.get_errno()
        return f"timer slack: prctl(PR_SET_TIMERSLACK, {ns}) failed: {os.strerror(err)}"
    return None


def lock_memory() -> str | None:
    """mlockall(current | future | on-fault); returns a warning string when not permitted."""
    mlockall = getattr(LIBC, "mlockall", None) if LIBC is not None else None
    if mlockall is None:
        return "memory lock: mlockall not available on this platform"
    if mlockall(_MCL_CURRENT | _MCL_FUTURE | _MCL_ONFAULT) == 0:
        return None
    err = ctypes.get_errno()
    if err == 22:  # EINVAL: kernel without MCL_ONFAULT
        if mlockall(_MCL_CURRENT | _MCL_FUTURE) == 0:
            return None
        err = ctypes.get_errno()
    hint = (
        " (raise the memlock limit: LimitMEMLOCK=infinity in the unit, or ulimit -l)"
        if err in (1, 11, 12)
        else ""
    )
    return f"memory lock: mlockall failed: {os.strerror(err)}{hint}; pages may be swapped out"


#: the kernel's PM QoS interface: while a file descriptor holding a request is open, no CPU enters an
#: idle state whose exit latency exceeds the smallest request (Documentation/power/pm_qos_interface)
CPU_LATENCY_DEVICE = "/dev/cpu_dma_latency"


def hold_cpu_latency(latency_us: int, device: str | None = None) -> tuple[int | None, str | None]:
    """Ask that idle CPUs wake within ``latency_us`` µs (0: never halt; the idle loop polls), as
    cyclictest does by default. Returns ``(fd, None)`` — the request holds while ``fd`` is open — or
    ``(None, warning)`` when it cannot be made. On a virtual machine a halted vCPU costs a VM exit to
    wake (each thread wake-up, each tick), which is what this removes."""
    if not (isinstance(latency_us, int) and latency_us >= 0):
        raise ValueError(f"cpu latency must be an integer >= 0 µs, got {latency_us!r}")
    device = CPU_LATENCY_DEVICE if device is None else device
    try:
        fd = os.open(device, os.O_WRONLY)
    except OSError as exc:
        return None, (
            f"cpu latency {latency_us} µs: {device} not writable ({exc.strerror}); idle CPUs "
            f"may sleep deeply (root, or a udev rule giving the service's group write access)"
        )
    try:
        os.write(fd, struct.pack("i", latency_us))
    except OSError as exc:
        os.close(fd)
        return None, f"cpu latency {latency_us} µs: the request was refused ({exc.strerror})"
    return fd, None


#: the per-CPU form (Documentation/ABI/testing/sysfs-devices-power): the CPU's idle states are limited
#: to those that resume within the value; "n/a" allows none (the idle loop polls), "0" is no constraint
CPU_RESUME_LATENCY_PATH = "/sys/devices/system/cpu/cpu{cpu}/power/pm_qos_resume_latency_us"


def hold_cpu_resume_latency(
    cpus: Iterable[int], latency_us: int, path_fmt: str | None = None
) -> tuple[list[tuple[str, str]], list[str]]:
    """The PM QoS request of :func:`hold_cpu_latency` for ``cpus`` only (the CPUs the loop thread is
    pinned to), through each CPU's ``pm_qos_resume_latency_us``. Returns ``(restore, warnings)``:
    ``restore`` lists ``(path, previous value)`` for :func:`release_cpu_resume_latency`.

    Why not always the global request: it keeps *every* CPU polling when idle, which on a VM can
    make the host deschedule it (docs/BENCHMARKS.md, bench/bench_platform.py). Unlike the file
    descriptor of the global request, a sysfs value outlives a killed process: a value found
    already set to ours is reported, and reset to "0" (no constraint) on release."""
    if not (isinstance(latency_us, int) and latency_us >= 0):
        raise ValueError(f"cpu latency must be an integer >= 0 µs, got {latency_us!r}")
    fmt = CPU_RESUME_LATENCY_PATH if path_fmt is None else path_fmt
    want = "n/a" if latency_us == 0 else str(latency_us)
    restore: list[tuple[str, str]] = []
    warnings: list[str] = []
    for cpu in sorted(cpus):
        path = fmt.format(cpu=cpu)
        try:
            with open(path) as f:
                prev = f.read().strip()
            with open(path, "w") as f:
                f.write(want)
        except OSError as exc:
            warnings.append(
                f"cpu latency {latency_us} µs on cpu {cpu}: {path} not writable "
                f"({exc.strerror}); its idle states are not limited (root, or the udev "
                f"rule systemd/60-ssgmt-rt.rules)"
            )
            continue
        if prev == want:
            warnings.append(
                f"cpu latency on cpu {cpu}: {path} was already {prev!r} (left by a run "
                f"that did not exit cleanly?); it is reset to '0' (no constraint) at exit"
            )
            prev = "0"
        restore.append((path, prev))
    return restore, warnings


def release_cpu_resume_latency(restore: list[tuple[str, str]]) -> None:
    for path, prev in restore:
        try:
            with open(path, "w") as f:
                f.write(prev)
        except OSError:
            pass


def unlock_memory() -> None:
    munlockall = getattr(LIBC, "munlockall", None) if LIBC is not None else None
    if munlockall is not None:
        munlockall()


def _pinned_cpus() -> set[int]:
    """The CPUs the calling thread may run on, if that is fewer than the machine has; else empty."""
    try:
        mine = os.sched_getaffinity(0)
    except (AttributeError, OSError):
        return set()
    n = os.cpu_count() or len(mine)
    return set(mine) if len(mine) < n else set()


def realtime_scheduled() -> bool:
    try:
        return os.sched_getscheduler(0) in (os.SCHED_FIFO, os.SCHED_RR)
    except (AttributeError, OSError):
        return False


GC_MODES = ("normal", "freeze", "manual")


@dataclass(frozen=True)
class RealtimeOptions:
    """The loop thread's settings (``LoopConfig.realtime()``). ``gc_mode``: ``normal``; ``freeze``
    (gc.freeze() before the loop); ``manual`` (freeze, the collector off in the hot loop and a
    collection every ``gc_every_ticks`` ticks in the tick's slack)."""

    priority: int = 0  # SCHED_FIFO priority 1..99; 0 keeps normal scheduling
    cpus: tuple[int, ...] = ()  # CPU affinity of the loop thread; () leaves it alone
    lock_memory: bool = False  # mlockall where permitted
    gc_mode: str = "manual"
    gc_every_ticks: int = 1000
    cpu_latency_us: int = -1  # PM QoS request held while the loop runs (hold_cpu_latency); -1: none


def apply_realtime(rt: RealtimeOptions, clock: Any, warn: Callable[[str], None]) -> dict[str, Any]:
    """Apply ``rt`` (but its gc mode, the loop's own) to the calling thread; each setting not
    permitted is passed to ``warn``. Returns what :func:`restore_realtime` needs. A spinning
    ``clock`` at real-time priority is refused (ValueError)."""
    saved: dict[str, Any] = {}
    if rt.cpus:
        try:
            saved["affinity"] = os.sched_getaffinity(0)
            os.sched_setaffinity(0, set(rt.cpus))
        except (AttributeError, OSError, ValueError, OverflowError) as exc:
            warn(f"cpu affinity {list(rt.cpus)}: not applied ({exc})")
    if getattr(clock, "policy", None) == "spin" and not _pinned_cpus():
        warn(
            "wait policy 'spin' keeps a core busy, and the loop is not pinned: it moves "
            "between CPUs and shares them with every other thread (set loop.cpus, and "
            "daemon.cpus to the others)"
        )
    if rt.priority > 0:
        if clock.spins:
            raise ValueError(
                f"wait policy {getattr(clock, 'policy', 'sleep_spin')!r} at "
                f"real-time priority could starve the machine; use 'sleep' with "
                f"SCHED_FIFO"
            )
        try:
            saved["sched"] = (os.sched_getscheduler(0), os.sched_getparam(0))
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(rt.priority))
        except (AttributeError, OSError) as exc:
            saved.pop("sched", None)
            warn(
                f"real-time priority SCHED_FIFO {rt.priority}: not permitted ({exc}); "
                f"running at normal priority (LimitRTPRIO= in the unit, or CAP_SYS_NICE)"
            )
    if rt.lock_memory:
        w = lock_memory()
        if w:
            warn(w)
        else:
            saved["locked"] = True
    if rt.cpu_latency_us >= 0:
        pinned = _pinned_cpus()
        if pinned:  # only the CPUs the loop runs on (hold_cpu_resume_latency)
            saved["cpu_resume_latency"], ws = hold_cpu_resume_latency(pinned, rt.cpu_latency_us)
            for w in ws:
                warn(w)
        else:
            fd, w = hold_cpu_latency(rt.cpu_latency_us)
            if w:
                warn(w)
            else:
                saved["cpu_latency_fd"] = fd
    return saved


def restore_realtime(saved: dict[str, Any]) -> None:
    """Undo :func:`apply_realtime` (its ``saved``) in the same thread."""
    release_cpu_resume_latency(saved.get("cpu_resume_latency", []))
    if "cpu_latency_fd" in saved:
        try:
            os.close(saved["cpu_latency_fd"])  # the PM QoS request ends with its fd
        except OSError:
            pass
    if "sched" in saved:
        policy, param = saved["sched"]
        try:
            os.sched_setscheduler(0, policy, param)
        except OSError:
            pass
    if "affinity" in saved:
        try:
            os.sched_setaffinity(0, saved["affinity"])
        except OSError:
            pass
