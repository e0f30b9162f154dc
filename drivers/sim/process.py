"""The simulated rig in a process of its own, so its physics runs beside the loop as real hardware does.

:class:`SimProcessRig` runs a :class:`~drivers.sim.rig.SimRig` in a child process (``python -m
drivers.sim.process``, enabled by ``rig.process``): ``write`` hands the child the command, the
child computes the period while the loop sleeps, and ``read`` collects the sample. Same physics bit
for bit; the timing differences, the shared page and the socket messages: docs/SIM-RIG.md,
"The rig in its own process".
"""

from __future__ import annotations

import gc
import math
import mmap
import os
import pickle
import select
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from typing import Any

from drivers.interface import Capabilities, Flag, Rig, RigError, Sample
from drivers.sim.process_config import ProcessConfig

# the PM QoS request of the rig's own CPUs is the loop's own helper (an explicit ignore_imports
# entry of the drivers contract in pyproject.toml: realtime.py imports nothing of the runtime)
from ssgmt_rt.runtime.realtime import hold_cpu_resume_latency, release_cpu_resume_latency

#: t_s, seq, X, Y, R, theta, current, amplifier voltage, temperature, force, reference, flags,
#: spindle angle, revs, speed, latch time
_SAMPLE = struct.Struct("<dq9dqdqdd")
_F64 = struct.Struct("<d")
_I64 = struct.Struct("<q")
_CMD = struct.Struct("<qd")  # at 0: sequence, current
_DONE = struct.Struct("<qq")  # at 64: sequence, status
_CMD_AT, _DONE_AT, _SAMPLE_AT = 0, 64, 80
_PAGE = 4096
_MAX_MSG = 1 << 20


def _gil_holding_write():
    """``write(2)`` called with the GIL held (ctypes.PyDLL): waking the child must not give the
    daemon's other threads the GIL in the middle of the loop's tick."""
    import ctypes

    fn = ctypes.PyDLL(None).write
    fn.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_size_t]
    fn.restype = ctypes.c_ssize_t
    return fn


def _pack_into(buf, s: Sample) -> None:
    _SAMPLE.pack_into(
        buf,
        _SAMPLE_AT,
        s.t_s,
        s.seq,
        s.lockin_x_v,
        s.lockin_y_v,
        s.lockin_r_v,
        s.lockin_theta_rad,
        s.current_a,
        s.amp_voltage_v,
        s.temperature_c,
        s.force_n,
        s.ref_displacement_m,
        int(s.flags),
        s.spindle_angle_rad,
        s.spindle_revs,
        s.spindle_speed_hz,
        s.spindle_latch_t_s,
    )


def _unpack_from(buf) -> Sample:
    v = _SAMPLE.unpack_from(buf, _SAMPLE_AT)
    # a rig without a spindle: its NaN fields as the defaults' own object, so that samples compare
    # equal as the in-process rig's do (tuple equality takes identity before ==)
    ang, spd, lat = v[12], v[14], v[15]
    if ang != ang:
        ang = spd = lat = math.nan
    return Sample(
        v[0], v[1], v[2], v[3], v[4], v[5], v[6], v[7], v[8], v[9], v[10], Flag(v[11]), ang, v[13], spd, lat
    )


class _Remote:
    """An object inside the child's rig (``rig.amplifier``): attribute access gives deeper paths,
    a call is a ``C`` message."""

    def __init__(self, rig: "SimProcessRig", path: tuple[str, ...]):
        self._rig, self._path = rig, path

    def __getattr__(self, name: str) -> "_RemoteMethod":
        if name.startswith("_"):
            raise AttributeError(name)
        return _RemoteMethod(self._rig, self._path, name)


class _RemoteMethod:
    def __init__(self, rig: "SimProcessRig", path: tuple[str, ...], name: str):
        self._rig, self._path, self._name = rig, path, name

    def __call__(self, *args, **kwargs) -> Any:
        return self._rig.call(self._path, self._name, *args, **kwargs)


class SimProcessRig(Rig):
    """``SimProcessRig(rig_class, sim_config, process_config)``: ``rig_class(sim_config)`` (the
    :class:`~drivers.sim.rig.SimRig`) in a child process. Built by drivers.registry (the daemon's
    ``rig_from_config(..., realtime=True)``) when ``process.enabled``; the class reaches the child
    by name (pickled), so this module never imports the rig's."""

    name = "sim"

    def __init__(self, rig_class: type[Rig], sim_config: Any, process: ProcessConfig | None = None):
        self.rig_class = rig_class
        self.config = sim_config
        self.process = ProcessConfig(enabled=True) if process is None else process
        self.warnings: list[str] = []
        self.amplifier = _Remote(self, ("amplifier",))
        self._proc: subprocess.Popen | None = None
        self._sock: socket.socket | None = None
        self._page: mmap.mmap | None = None
        self._efd_cmd = self._efd_done = -1
        self._caps: Capabilities | None = None
        self._lock = threading.Lock()
        self._seq = 0  # advances asked for
        self._pending = False  # the last one's sample is not collected yet
        self._stash: Sample | BaseException | None = None  # collected ahead of a call's reply
        self._broken: str | None = None
        self._wake = _gil_holding_write()
        self._one = _I64.pack(1)

    # -- the child process -------------------------------------------------------------------------
    def _start(self) -> None:
        parent, child = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        memfd = os.memfd_create("ssgmt-sim-process")
        efd_cmd, efd_done = os.eventfd(0), os.eventfd(0, os.EFD_NONBLOCK)
        fds = (child.fileno(), memfd, efd_cmd, efd_done)
        try:
            os.ftruncate(memfd, _PAGE)
            self._page = mmap.mmap(memfd, _PAGE)
            env = dict(os.environ)
            root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
            env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
            self._proc = subprocess.Popen(
                [sys.executable, "-m", "drivers.sim.process", *map(str, fds)],
                pass_fds=fds,
                env=env,
                stdin=subprocess.DEVNULL,
                close_fds=True,
            )
        except BaseException:
            parent.close()
            for fd in (efd_cmd, efd_done):
                os.close(fd)
            raise
        finally:
            child.close()
            os.close(memfd)
        self._sock, self._efd_cmd, self._efd_done = parent, efd_cmd, efd_done
        self._seq, self._pending, self._stash, self._broken = 0, False, None, None

    def _fail(self, what: str) -> RigError:
        code = self._proc.poll() if self._proc is not None else None
        if code is not None:
            self._broken = f"sim process: exited with code {code} ({what})"
        return RigError(self._broken or f"sim process: {what}")

    def _check(self) -> None:
        if self._sock is None or self._broken:
            raise RigError(self._broken or "sim rig (process): not open")

    def _recv(self, timeout_s: float) -> bytes:
        self._check()
        self._sock.settimeout(timeout_s)
        try:
            msg = self._sock.recv(_MAX_MSG)
        except socket.timeout:
            raise self._fail(f"no reply within {timeout_s:g} s") from None
        except OSError as exc:
            self._broken = f"sim process: the socket failed ({exc})"
            raise RigError(self._broken) from None
        if not msg:
            self._broken = "sim process: it closed its socket"
            raise self._fail("it closed its socket")
        return msg

    def _send(self, msg: bytes) -> None:
        self._check()
        try:
            self._sock.sendall(msg)
        except OSError as exc:
            self._broken = f"sim process: the socket failed ({exc})"
            raise self._fail(f"send failed ({exc})") from None

    def _collect(self) -> Sample | BaseException:
        """The sample of advance ``self._seq`` from the page, waiting for it if need be (GIL
        released only then), or the child's exception for it (``read`` raises it). Transport
        failures raise RigError. Lock held."""
        page = self._page
        seq = self._seq
        done, status = _DONE.unpack_from(page, _DONE_AT)
        if done != seq:
            deadline = time.monotonic() + self.process.timeout_s
            poller = select.poll()
            poller.register(self._efd_done, select.POLLIN)
            while done != seq:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise self._fail(f"no sample within {self.process.timeout_s:g} s")
                if poller.poll(max(1, int(left * 1000) + 1)):
                    try:
                        os.eventfd_read(self._efd_done)
                    except BlockingIOError:
                        pass
                elif self._proc is not None and self._proc.poll() is not None:
                    raise self._fail("while waiting for a sample")
                done, status = _DONE.unpack_from(page, _DONE_AT)
        self._pending = False
        if status == 0:
            return _unpack_from(page)
        reply = self._recv(self.process.timeout_s)
        if reply[:1] == b"E":
            return pickle.loads(reply[1:])
        self._broken = f"sim process: protocol error (got {reply[:1]!r} for an advance's error)"
        raise RigError(self._broken)

    def _drain(self) -> None:
        """Collect the sample of an advance under way before anything else is asked (lock held);
        ``read`` returns it."""
        if self._pending:
            self._stash = self._collect()

    def _request(self, msg: bytes, timeout_s: float | None = None) -> Any:
        with self._lock:
            self._drain()
            self._send(msg)
            reply = self._recv(self.process.timeout_s if timeout_s is None else timeout_s)
        if reply[:1] in (b"c", b"o"):
            return pickle.loads(reply[1:])
        if reply[:1] == b"E":
            raise pickle.loads(reply[1:])
        raise RigError(f"sim process: protocol error (got {reply[:1]!r} for a reply)")

    def call(self, path: tuple[str, ...], name: str, *args, **kwargs) -> Any:
        """Call ``name`` on the child's rig (or the object at ``path`` inside it); its result."""
        return self._request(b"C" + pickle.dumps((tuple(path), name, args, kwargs)))

    # -- the Rig ---------------------------------------------------------------------------------------
    def open(self, period_s: float = 1e-3) -> Capabilities:
        if self._sock is None or self._broken:
            self.close()
            self._start()
        args = {
            "rig_class": self.rig_class,
            "config": self.config,
            "period_s": period_s,
            "process": self.process,
        }
        try:
            caps, warnings = self._request(b"O" + pickle.dumps(args), self.process.start_timeout_s)
        except RigError:
            self.close()
            raise
        self._stash = None
        self.warnings = list(warnings)
        self._caps = caps
        return caps

    def close(self) -> None:
        proc, sock = self._proc, self._sock
        if sock is not None and not self._broken:
            try:
                self._request(b"Q", 5.0)
            except Exception:
                pass
        if sock is not None:
            sock.close()
        for fd in (self._efd_cmd, self._efd_done):
            if fd >= 0:
                os.close(fd)
        self._efd_cmd = self._efd_done = -1
        if self._page is not None:
            self._page.close()
        self._sock, self._page = None, None
        if proc is not None:
            try:
                proc.wait(5.0)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        self._proc = None
        self._pending, self._stash = False, None

    def capabilities(self) -> Capabilities:
        if self._caps is None:
            raise RigError("sim rig (process): capabilities() before open()")
        return self._caps

    def read(self) -> Sample:
        with self._lock:
            s = self._stash
            if s is not None:
                self._stash = None
            else:
                if not self._pending:  # no write since the last read
                    self._seq += 1
                    self._send(b"R" + _I64.pack(self._seq))
                    self._pending = True
                s = self._collect()
        if isinstance(s, BaseException):
            raise s
        return s

    def write(self, current_a: float) -> None:
        if not isinstance(current_a, (int, float)) or not math.isfinite(current_a):
            raise ValueError(f"sim rig: write() needs a finite current in amperes, got {current_a!r}")
        if self._pending or self._stash is not None:
            # a second write before the read: the command of the period after (module docstring)
            self._request(b"W" + _F64.pack(float(current_a)))
            return
        with self._lock:
            self._check()
            self._seq = seq = self._seq + 1
            _CMD.pack_into(self._page, _CMD_AT, seq, float(current_a))
            if self._wake(self._efd_cmd, self._one, 8) != 8:
                self._broken = "sim process: could not wake it (eventfd write failed)"
                raise self._fail("eventfd write failed")
            self._pending = True

    def enable_output(self, on: bool) -> None:
        self.call((), "enable_output", bool(on))

    def safe(self) -> None:
        try:
            self.call((), "safe")
        except Exception:  # must not raise: a dead child has no output to make safe
            pass

    def status(self) -> dict[str, Any]:
        st = dict(self.call((), "status"))
        st["process"] = {
            "pid": None if self._proc is None else self._proc.pid,
            "cpus": list(self.process.cpus),
            "priority": self.process.priority,
        }
        return st

    # simulation-only controls, as SimRig's
    def set_ambient_c(self, ambient_c: float) -> None:
        self.call((), "set_ambient_c", ambient_c)

    def settle_thermal(self, current_rms_a: float | None = None) -> None:
        self.call((), "settle_thermal", current_rms_a)

    def set_load_force_n(self, force_n: float) -> None:
        self.call((), "set_load_force_n", force_n)

    def true_displacement_m(self) -> float:
        return self.call((), "true_displacement_m")

    def set_spindle_speed_rpm(self, rpm: float, ramp_s: float = 0.0) -> None:
        self.call((), "set_spindle_speed_rpm", rpm, ramp_s)

    def spindle_encoder_fault(self, *, jump_counts: int = 0, index_lost: bool | None = None) -> None:
        self.call((), "spindle_encoder_fault", jump_counts=jump_counts, index_lost=index_lost)

    def true_spindle_revolutions(self, t_s: float | None = None) -> float:
        return self.call((), "true_spindle_revolutions", t_s)

    def temperature_c(self) -> float:
        return self.call((), "temperature_c")


# ------------------------------------------------------------------------------------- the child
def _setup_child(proc: ProcessConfig) -> tuple[list[str], list]:
    """Affinity, priority and PM QoS of this process, as the loop sets its own; warnings."""
    warnings: list[str] = []
    restore: list = []
    if proc.cpus:
        try:
            os.sched_setaffinity(0, set(proc.cpus))
        except (OSError, ValueError) as exc:
            warnings.append(f"sim process: cpu affinity {proc.cpus}: not applied ({exc})")
    if proc.priority > 0:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(proc.priority))
        except OSError as exc:
            warnings.append(
                f"sim process: real-time priority SCHED_FIFO {proc.priority}: not "
                f"permitted ({exc}); running at normal priority"
            )
    if proc.cpu_latency_us >= 0:
        if proc.cpus:
            restore, ws = hold_cpu_resume_latency(proc.cpus, proc.cpu_latency_us)
            warnings += [f"sim process: {w}" for w in ws]
        else:
            warnings.append(
                "sim process: cpu_latency_us needs process.cpus (the CPUs to hold it for); no request made"
            )
    return warnings, restore


def serve(sock: socket.socket, page: mmap.mmap, efd_cmd: int, efd_done: int) -> int:
    """The child's loop: wait for the command eventfd or a socket message, act, until ``Q`` or the
    socket closes.
    Kept as one loop: the child's whole life (requests, shared memory, shutdown) reads top to bottom."""
    rig: Rig | None = None
    restore: list = []
    proc = ProcessConfig()
    advances = 0
    recv, send = sock.recv, sock.sendall
    poller = select.poll()
    poller.register(efd_cmd, select.POLLIN)
    poller.register(sock.fileno(), select.POLLIN)
    sock_fd = sock.fileno()

    def error(exc: BaseException) -> bytes:
        try:
            return b"E" + pickle.dumps(exc)
        except Exception:
            return b"E" + pickle.dumps(RigError(f"sim process: {type(exc).__name__}: {exc}"))

    def advance(seq: int) -> None:
        nonlocal advances
        try:
            if rig is None:
                raise RigError("sim rig (process): read() before open()")
            _pack_into(page, rig.read())
            status = 0
        except Exception as exc:
            send(error(exc))
            status = 1
        _DONE.pack_into(page, _DONE_AT, seq, status)  # published last
        os.eventfd_write(efd_done, 1)
        advances += 1
        if advances % proc.gc_every == 0:  # in the slack after the sample went out
            n = advances // proc.gc_every
            gc.collect(2 if n % 100 == 0 else 1 if n % 10 == 0 else 0)

    try:
        while True:
            for fd, _ in poller.poll():
                if fd == efd_cmd:
                    os.eventfd_read(efd_cmd)
                    seq, current_a = _CMD.unpack_from(page, _CMD_AT)
                    if rig is not None:
                        try:
                            rig.write(current_a)
                        except Exception:
                            pass  # the parent checked it: finite
                    advance(seq)
                    continue
                if fd != sock_fd:
                    continue
                try:
                    msg = recv(_MAX_MSG)
                except OSError:
                    return 1
                if not msg:  # the parent is gone
                    if rig is not None:
                        rig.close()
                        rig = None
                        print(
                            f"sim process {os.getpid()}: the parent closed the socket without "
                            f"closing the rig (it died?): output made safe, amplifier off; "
                            f"exiting",
                            file=sys.stderr,
                            flush=True,
                        )
                    return 0
                kind = msg[:1]
                if kind == b"R":
                    advance(_I64.unpack_from(msg, 1)[0])
                    continue
                try:
                    if kind == b"W":
                        if rig is None:
                            raise RigError("sim rig (process): write() before open()")
                        rig.write(_F64.unpack_from(msg, 1)[0])
                        reply = b"c" + pickle.dumps(None)
                    elif kind == b"C":
                        if rig is None:
                            raise RigError("sim rig (process): not open")
                        path, name, args, kwargs = pickle.loads(msg[1:])
                        obj = rig
                        for p in path:
                            obj = getattr(obj, p)
                        reply = b"c" + pickle.dumps(getattr(obj, name)(*args, **kwargs))
                    elif kind == b"O":
                        a = pickle.loads(msg[1:])
                        proc = a["process"]
                        warnings: list[str] = []
                        if rig is None:
                            warnings, restore = _setup_child(proc)
                            rig = a["rig_class"](a["config"])
                        caps = rig.open(a["period_s"])
                        gc.collect()
                        gc.freeze()
                        gc.disable()
                        reply = b"o" + pickle.dumps((caps, warnings))
                    elif kind == b"Q":
                        if rig is not None:
                            rig.close()
                        send(b"c" + pickle.dumps(None))
                        return 0
                    else:
                        reply = error(RigError(f"sim process: unknown message kind {kind!r}"))
                except Exception as exc:
                    reply = error(exc)
                send(reply)
    finally:
        if rig is not None:
            rig.close()  # safe output, amplifier off
        release_cpu_resume_latency(restore)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 4 or not all(a.isdigit() for a in argv):
        print(
            "usage: python -m drivers.sim.process SOCKET_FD MEMFD EVENTFD_CMD EVENTFD_DONE "
            "(started by SimProcessRig)",
            file=sys.stderr,
        )
        return 2
    # Ended by its parent (``Q``, or the socket closing), never by a signal meant for the daemon:
    # `systemctl stop` signals every process of the service's cgroup and Ctrl-C the whole
    # foreground process group, while the daemon still needs its rig to ramp the output to safe.
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    sock_fd, memfd, efd_cmd, efd_done = map(int, argv)
    sock = socket.socket(fileno=sock_fd)
    page = mmap.mmap(memfd, _PAGE)
    os.close(memfd)
    try:
        return serve(sock, page, efd_cmd, efd_done)
    finally:
        sock.close()


if __name__ == "__main__":
    sys.exit(main())
