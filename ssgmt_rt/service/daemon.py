"""The daemon: the loop at a fixed rate, commands over ZeroMQ, telemetry to any number of subscribers.

Threads (one process)::

    ssgmt-loop       Loop.run() of the pipeline runtime.pipeline.build_pipeline wires, and the
                     telemetry observer (service.telemetry): a row per tick into a preallocated
                     batch; the full batches, stats and model frames encoded in the tick's slack
    ssgmt-publisher  the PUB socket's thread (service.telemetry.Publisher): events and whatever
                     the loop did not send itself; never blocks
    main             the ROUTER command socket (service.commands), signals, sd_notify (READY,
                     WATCHDOG only while the loop ticks, STATUS, STOPPING)

Commands reach the loop through ``Supervisor.submit`` (applied at the start of the next tick); the
main thread waits for the result (``daemon.command_timeout_s``) and replies. Bad input gets an error
reply and changes nothing. ``SIGTERM``/``SIGINT`` (or ``shutdown``): the output ramps to safe, the
amplifier goes off, the loop stops, the rig is closed, exit status 0. One daemon per endpoint (an
``flock`` held for its life); IPC sockets in a private runtime directory, TCP only with CurveZMQ
keys or ``security.insecure`` (ssgmt_rt.service.security; docs/PROTOCOL.md). The configuration is
read by service.settings, the models by service.models. The daemon always starts ``idle``.
"""

from __future__ import annotations

import logging
import math
import os
import signal
import sys
import threading
import time
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping

import zmq

from drivers.interface import Rig
from drivers.registry import rig_from_config
from ssgmt_rt import __version__
from ssgmt_rt.config import ConfigError, load_section, read_yaml
from ssgmt_rt.runtime.fault_detection import FaultConfig
from ssgmt_rt.runtime.loop import Clock
from ssgmt_rt.runtime.realtime import hold_cpu_resume_latency, release_cpu_resume_latency
from ssgmt_rt.runtime.pipeline import build_pipeline
from ssgmt_rt.runtime.supervisor import Request, SupervisorError
from ssgmt_rt.service.commands import dispatch
from ssgmt_rt.service.debug_commands import DebugFaultRig
from ssgmt_rt.service.models import AutoModels, build_controller
from ssgmt_rt.service import protocol
from ssgmt_rt.service.notify import Notifier
from ssgmt_rt.service.protocol import (
    MAX_ENVELOPE_FRAME_BYTES,
    MAX_ENVELOPE_FRAMES,
    PROTOCOL_VERSION,
    ProtocolError,
    check_args,
    decode_request,
    encode_error,
    encode_ok,
    request_id_of,
)
from ssgmt_rt.service.security import (
    OBSERVER_COMMANDS,
    OPERATOR,
    AccessDenied,
    EndpointLock,
    KeySet,
    RoleAuthenticator,
    SecurityConfig,
    any_tcp,
    authorize,
    check_endpoints,
    check_ipc_target,
    command_role_source,
    file_identity,
    load_keyset,
    lock_path,
    message_role,
    message_user,
    prepare_runtime_dir,
    remove_if_same,
    secure_bind,
)
from ssgmt_rt.service.settings import (
    MAX_REPLY_BYTES,
    MAX_START_AHEAD_S,
    aux_realtime,
    check_sections,
    endpoints,
    load_daemon_config,
    runtime_dir,
    saved_models_path,
)
from ssgmt_rt.service.telemetry import Publisher, TelemetryCapture, make_capture, make_observer

log = logging.getLogger("ssgmt_rt.service.daemon")
#: every accepted state-changing command and who sent it, logged also without --verbose
audit = logging.getLogger("ssgmt_rt.service.daemon.commands")
audit.setLevel(logging.INFO)


def accelerator_warnings(rig: Any) -> list[str]:
    """The C accelerators (setup.py) this daemon's per-tick path would use but that are not built:
    it then runs their Python, to the same results, slower (not measured: the control kernels'
    Python loops over numpy arrays, slower than the numpy code they replaced)."""
    from ssgmt_rt.control import hysteresis  # pulls scipy: at start, not at import

    missing = [
        name
        for name, mod in (
            ("ssgmt_rt.control._fast", hysteresis._accel),
            ("ssgmt_rt.service._wire", protocol._wire),
        )
        if mod is None
    ]
    # the simulated plant as loaded in this process with its rig (the registry's choice); the
    # service never imports drivers.sim itself
    plant = sys.modules.get("drivers.sim.plant")
    if (
        type(rig).__module__.startswith("drivers.sim")
        and plant is not None
        and getattr(plant, "_fast", None) is None
    ):
        missing.insert(0, "drivers.sim._fast")
    if not missing:
        return []
    return [
        f"C accelerators not built ({', '.join(missing)}): the loop runs their Python code, "
        f"slower; pip install again where a C compiler and the Python headers are available"
    ]


@dataclass
class _ServeDuties:
    """The main thread's periodic duties: READY once, the watchdog ping, the STATUS line."""

    wd_dt: float | None  # between watchdog pings (half systemd's WatchdogSec), or none
    status_dt: float
    next_wd: float
    next_status: float
    wd_ticks: int = -1  # the loop's tick count at the last ping
    ready_sent: bool = False

    @classmethod
    def start(cls, watchdog_s: float | None, status_hz: float) -> "_ServeDuties":
        now = time.monotonic()
        return cls(
            wd_dt=(watchdog_s / 2.0) if watchdog_s else None,
            status_dt=1.0 / status_hz,
            next_wd=now,
            next_status=now + 1.0 / status_hz,
        )


class Daemon:
    """Build with :meth:`from_config` (or inject ``rig``/``controller`` in tests), then :meth:`run`."""

    def __init__(
        self,
        config: Mapping[str, Any],
        *,
        rig: Rig,
        controller: Any | None = None,
        controller_factory: Callable[[float, Any], Any] | None = None,
        notifier: Notifier | None = None,
        config_path: str | None = None,
    ):
        check_sections(config)
        self.config = dict(config)
        self.config_path = config_path
        self.base_dir = Path(config_path).resolve().parent if config_path else None
        self.loop_cfg, self.sup_cfg, self.dcfg = load_daemon_config(self.config)
        self.sec_cfg = load_section(SecurityConfig, self.config.get("security"), "security")
        self.fault_cfg = load_section(FaultConfig, self.config.get("faults"), "faults")
        self.debug_rig = None
        self._cpu_latency_restore: list = []  # daemon.cpu_latency_us, released in close()
        if self.dcfg.allow_debug:  # test-only: faults injected on command (debug_fault)
            rig = self.debug_rig = DebugFaultRig(rig)
        self.rig = rig
        self.controller = controller
        self.controller_factory = controller_factory
        self.notifier = notifier or Notifier()
        self.ctx: zmq.Context | None = None
        self.cmd_sock: zmq.Socket | None = None
        self.command_endpoint, self.telemetry_endpoint = endpoints(self.dcfg)
        self.stop_loop = threading.Event()
        self.loop_error: BaseException | None = None
        self.loop_thread: threading.Thread | None = None
        self.started_wall = time.time()
        self.shutdown_reason: str | None = None
        self.shutdown_started: float | None = None
        self.last_experiment: dict | None = None
        self.requests_served = 0
        self.requests_failed = 0
        self.requests_forbidden = 0
        self.replies_dropped = 0  # to peers whose reply queue was full
        self.keys: KeySet | None = None
        self.auth: RoleAuthenticator | None = None
        self._locks: list[EndpointLock] = []  # one daemon per endpoint (_claim_endpoints)
        self._own_sockets: dict[str, tuple[int, int] | None] = {}  # bound IPC files: (dev, inode)
        self.security_warnings: list[str] = []
        self.models_info: dict = {}
        self.last_sensed_um = math.nan  # the observer's, every tick (also when not running)
        self._term = False
        self.exit_code = 0

    @classmethod
    def from_config(
        cls,
        config: Mapping[str, Any],
        config_path: str | None = None,
        *,
        auto_models: AutoModels | None = None,
        **kw,
    ) -> "Daemon":
        """The daemon of a configuration: its rig (drivers.registry) and, built at start, the
        controller :func:`ssgmt_rt.service.models.build_controller` names; ``auto_models`` gives
        the simulated rig's calibration for ``daemon.models: auto``."""
        if "rig" not in config:
            raise ConfigError("rig", "is required (the rig section: driver and its settings)")
        check_sections(config)
        load_daemon_config(config)  # every section checked before the rig is built
        base = Path(config_path).resolve().parent if config_path else None
        rig = rig_from_config(config["rig"], realtime=True)
        holder: dict = {}

        def factory(period_s, caps):
            return build_controller(config, period_s, caps, base, info=holder, auto_models=auto_models)

        daemon = cls(config, rig=rig, controller_factory=factory, config_path=config_path, **kw)
        daemon.models_info = holder  # filled when the controller is built (start)
        return daemon

    # -- setup --------------------------------------------------------------------------------------
    def _claim_endpoints(self) -> None:
        """One daemon per endpoint, decided before the rig is opened: an exclusive lock per
        endpoint (:class:`ssgmt_rt.service.security.EndpointLock`: beside an IPC socket, in the runtime
        directory for TCP), held until :meth:`close`; then the IPC targets are checked (nothing but
        a stale socket is ever replaced)."""
        eps = (
            ("daemon.command_endpoint", self.command_endpoint),
            ("daemon.telemetry_endpoint", self.telemetry_endpoint),
        )
        try:
            for key, ep in eps:
                if ep.startswith("ipc://"):  # the default endpoints: the runtime dir's fault
                    dir_key = key if getattr(self.dcfg, key.split(".")[1]) else "daemon.runtime_dir"
                    prepare_runtime_dir(Path(ep[len("ipc://") :]).parent, dir_key)
                path = lock_path(ep, runtime_dir(self.dcfg))
                if path is None:
                    continue
                if ep.startswith("tcp://"):
                    prepare_runtime_dir(path.parent, "daemon.runtime_dir")
                self._locks.append(EndpointLock(path, key, ep).acquire())
            for key, ep in eps:
                if ep.startswith("ipc://"):
                    check_ipc_target(ep[len("ipc://") :], key)
        except BaseException:
            self._release_locks()
            raise

    def _release_locks(self) -> None:
        while self._locks:
            self._locks.pop().release()

    def _remove_own_sockets(self) -> None:
        """Unlink the socket files this daemon bound, and only those (never another's file)."""
        for path, ident in self._own_sockets.items():
            remove_if_same(path, ident)
        self._own_sockets.clear()

    def _note_bound(self, endpoint: str) -> None:
        if endpoint.startswith("ipc://"):
            path = endpoint[len("ipc://") :]
            self._own_sockets[path] = file_identity(path)

    def _check_access(self) -> None:
        """The access policy, before anything is opened: TCP needs the server key pair (or
        ``security.insecure: true``, with a warning); IPC paths must fit a socket address."""
        eps = {
            "daemon.command_endpoint": self.command_endpoint,
            "daemon.telemetry_endpoint": self.telemetry_endpoint,
        }
        sec = self.sec_cfg
        if any_tcp(eps) and not sec.insecure:
            key, ep = next((k, e) for k, e in eps.items() if e.startswith("tcp://"))
            try:
                self.keys = load_keyset(sec.keys_path(self.base_dir))
            except ConfigError as exc:
                raise ConfigError(
                    key,
                    f"{ep}: TCP needs CurveZMQ keys, but {exc} — or set "
                    f"security.insecure: true to listen without them",
                ) from None
        self.security_warnings = check_endpoints(eps, self.keys, sec.insecure)

    def start(self) -> None:
        """Check the access policy, claim the endpoints, open the rig, build the tick pipeline,
        bind the sockets, then start the loop's thread."""
        self._check_access()
        self._claim_endpoints()
        affinity_warnings = self._set_affinity()
        caps = self.rig.open(self.loop_cfg.period_s)
        self.build_loop(caps)
        self.loop.warnings.extend(self.security_warnings)
        self.loop.warnings.extend(affinity_warnings)
        self.loop.warnings.extend(str(w) for w in getattr(self.rig, "warnings", None) or ())
        self.loop.warnings.extend(accelerator_warnings(self.rig))
        self._open_context()
        self._start_publisher()
        self._bind_commands()
        sys.setswitchinterval(self.dcfg.switch_interval_s)
        self.loop_thread = threading.Thread(target=self._loop_main, name="ssgmt-loop", daemon=True)
        self.loop_thread.start()

    def build_loop(self, caps: Any, clock: Clock | None = None) -> None:
        """What the loop's thread runs, on the opened rig (``caps``): the controller, the telemetry
        capture and publisher (not started), and the pipeline of runtime.pipeline with the
        telemetry observer; ``clock`` overrides the ``loop:`` section's (a benchmark's)."""
        period = self.loop_cfg.period_s
        if self.controller is None:
            if self.controller_factory is None:
                raise ConfigError("controller", "no controller given")
            self.controller = self.controller_factory(period, caps)
            if self.models_info.get("warning"):
                self.security_warnings.append(self.models_info["warning"])
        ctrl = self.controller
        self.mode_names = tuple(getattr(ctrl, "MODES", None) or getattr(ctrl, "modes", None) or ())
        if self.sup_cfg.stroke_max_um > caps.stroke_m * 1e6 + 1e-9:
            raise ConfigError(
                "supervisor.stroke_max_um",
                f"must not exceed the rig's stroke {caps.stroke_m * 1e6:g} um, got "
                f"{self.sup_cfg.stroke_max_um:g}",
            )
        self.capture = self._make_capture(period)
        self.publisher = Publisher(self, self.telemetry_endpoint, self.keys, self.sec_cfg.insecure)
        if self.dcfg.telemetry_sender == "loop":
            self.capture.sender = self.publisher.send_direct
        pipe = build_pipeline(
            self.rig,
            ctrl,
            caps,
            period_s=period,
            supervisor_config=self.sup_cfg,
            fault_config=self.fault_cfg,
            loop_config=self.loop_cfg,
            clock=clock,
            on_event=self.publisher.post_event,
            on_experiment_done=self._experiment_done,
        )
        self.sup, self.monitor, self.loop = pipe.supervisor, pipe.monitor, pipe.loop
        self.loop.observer = self._make_observer()  # it reads the supervisor built just now

    def _aux_priority(self) -> int:
        """The real-time priority of the daemon's other threads (daemon.aux_priority)."""
        return self.dcfg.aux_priority if self.dcfg.aux_priority >= 0 else max(1, self.loop_cfg.priority - 10)

    def _open_context(self) -> None:
        """The ZeroMQ context (its I/O thread's priority) and the ZAP handler, before any socket."""
        self.ctx = zmq.Context()
        if self.loop_cfg.priority > 0:
            # libzmq's I/O thread carries every telemetry frame and command: at real-time priority
            # (below the loop's) ordinary processes cannot delay it. Must be set before any socket.
            try:
                self.ctx.set(zmq.THREAD_SCHED_POLICY, os.SCHED_FIFO)
                self.ctx.set(zmq.THREAD_PRIORITY, self._aux_priority())
            except (zmq.ZMQError, AttributeError) as exc:
                self.loop.warnings.append(f"zmq I/O thread priority not set ({exc})")
        if self.keys is not None:  # the ZAP handler before any CURVE socket binds
            self.auth = RoleAuthenticator(self.ctx, self.keys).start()

    def _start_publisher(self) -> None:
        """The publisher thread, once it has bound the telemetry socket (or failed to)."""
        self.publisher.start()
        self.publisher.bound.wait(5)
        if self.publisher.error is not None:
            err = self.publisher.error
            if isinstance(err, ConfigError):
                raise err
            raise ConfigError("daemon.telemetry_endpoint", f"cannot bind {self.telemetry_endpoint}: {err}")
        self._note_bound(self.telemetry_endpoint)

    def _bind_commands(self) -> None:
        """The ROUTER command socket, bounded per peer (request size, replies queued)."""
        self.cmd_sock = self.ctx.socket(zmq.ROUTER)
        self.cmd_sock.setsockopt(zmq.LINGER, 0)
        self.cmd_sock.setsockopt(zmq.RCVHWM, 1000)
        # per frame: a far larger one drops its peer before it is buffered
        self.cmd_sock.setsockopt(zmq.MAXMSGSIZE, 4 * self.dcfg.max_request_bytes)
        # the replies queued for one peer, in bytes: at most this many replies of MAX_REPLY_BYTES;
        # mandatory routing makes a full queue an error (counted) instead of a silent drop
        self.cmd_sock.setsockopt(zmq.SNDHWM, max(1, self.dcfg.reply_queue_bytes // MAX_REPLY_BYTES))
        self.cmd_sock.setsockopt(zmq.ROUTER_MANDATORY, 1)
        try:  # IPC: private directory, 0600/0660 socket; TCP: CURVE server (or plain if insecure)
            secure_bind(
                self.cmd_sock,
                self.command_endpoint,
                self.keys,
                insecure=self.sec_cfg.insecure,
                key="daemon.command_endpoint",
            )
        except zmq.ZMQError as exc:
            raise ConfigError(
                "daemon.command_endpoint", f"cannot bind {self.command_endpoint}: {exc}"
            ) from None
        self._note_bound(self.command_endpoint)

    def _set_affinity(self) -> list[str]:
        """daemon.cpus for every thread of the process so far — this (main) one and those started
        at import (OpenBLAS's worker pool) — before the daemon starts its own threads and
        processes, which inherit it; and daemon.cpu_latency_us for those CPUs (released in
        close()). Warnings."""
        cpus, latency = self.dcfg.cpus, self.dcfg.cpu_latency_us
        if not cpus:
            return (
                ["daemon.cpu_latency_us needs daemon.cpus (the CPUs to hold it for); no request made"]
                if latency >= 0
                else []
            )
        warnings = []
        try:
            tids = [int(t) for t in os.listdir("/proc/self/task")]
        except OSError:
            tids = [0]
        try:
            for tid in tids:
                try:
                    os.sched_setaffinity(tid, set(cpus))
                except ProcessLookupError:  # a thread that ended meanwhile
                    pass
        except (AttributeError, OSError, ValueError) as exc:
            warnings.append(f"daemon.cpus {list(cpus)}: not applied ({exc})")
        if latency >= 0:
            self._cpu_latency_restore, ws = hold_cpu_resume_latency(cpus, latency)
            warnings += [f"daemon: {w}" for w in ws]
        return warnings

    def _make_capture(self, period_s: float) -> TelemetryCapture:
        return make_capture(period_s, self.dcfg, self.mode_names)

    def _make_observer(self) -> Callable[..., None]:
        return make_observer(self)

    def _loop_main(self) -> None:
        try:
            self.loop.run(stop_event=self.stop_loop)
        except BaseException as exc:
            self.loop_error = exc
            log.error("the loop stopped on an error: %s", traceback.format_exc())
        finally:
            self.capture.flush()

    def loop_t_s(self) -> float:
        return self.loop.tick_index * self.loop.period_s

    def loop_time_at(self, t_wall: float) -> float:
        """The loop time of the wall-clock instant ``t_wall`` (track's start_at), through the loop's
        deadline grid on CLOCK_MONOTONIC: tick k is due at base + (k - k0) period."""
        ahead = t_wall - time.time()
        if not 0 < ahead <= MAX_START_AHEAD_S:
            raise ProtocolError(
                "out_of_range",
                f"track: start_at must be in the future, at most "
                f"{MAX_START_AHEAD_S:g} s ahead (the daemon's clock), got {ahead:+.3f} s",
            )
        base, k0 = self.loop._anchor or (time.monotonic(), self.loop.tick_index)
        return k0 * self.loop.period_s + (time.monotonic() + ahead - base)

    def _experiment_done(self, name: str, record: dict, meta: dict) -> None:
        # the loop's thread: keep it short; fits (slow) belong in another thread
        self.last_experiment = {"name": name, "record": record, "meta": meta, "wall": time.time()}

    # -- status ---------------------------------------------------------------------------------------
    def status(self) -> dict:
        sup = self.sup.status()
        loop = self.loop.stats.summary()
        loop["running"] = bool(self.loop_thread and self.loop_thread.is_alive() and self.loop.running)
        loop["warnings"] = list(self.loop.warnings)
        loop["wait_policy"] = self.loop_cfg.wait_policy
        loop["priority"] = self.loop_cfg.priority
        caps = self.rig.capabilities()
        last = self.last_sensed_um
        return {
            "axis": self.dcfg.axis,
            "state": sup["state"],
            "mode": sup["mode"],
            "activity": sup["activity"],
            "fault": sup["fault"],
            "output_on": sup["output_on"],
            "current_a": sup["current_a"],
            "desired_um": sup["desired_um"],
            "sensed_um": last if isinstance(last, float) and math.isfinite(last) else None,
            "loop": loop,
            "telemetry": self.publisher.counters(),
            "supervisor": sup,
            "rig": {
                "name": caps.name,
                "simulated": caps.simulated,
                "current_limit_a": caps.current_limit_a,
                "stroke_um": caps.stroke_m * 1e6,
                "identity": caps.identity,  # device serials where the adapters report them
            },
            "daemon": {
                "pid": os.getpid(),
                "version": __version__,
                "protocol": PROTOCOL_VERSION,
                "uptime_s": time.time() - self.started_wall,
                "command_endpoint": self.command_endpoint,
                "telemetry_endpoint": self.telemetry_endpoint,
                "config": self.config_path,
                "stopping": self.shutdown_started is not None,
                "requests": self.requests_served,
                "request_errors": self.requests_failed,
                "requests_forbidden": self.requests_forbidden,
                "replies_dropped": self.replies_dropped,
                "last_experiment": None
                if self.last_experiment is None
                else {
                    "name": self.last_experiment["name"],
                    "ticks": int(len(self.last_experiment["record"]["t_s"])),
                },
            },
            "models": {
                k: self.models_info.get(k)
                for k in ("source", "path", "sha256", "configured_path", "based_on_sha256")
            }
            | {"saved_path": str(saved_models_path(self.dcfg, self.base_dir))},
            "security": {
                "curve": self.keys is not None,
                "insecure": self.sec_cfg.insecure,
                "warnings": list(self.security_warnings),
                "admitted": self.auth.admitted if self.auth else 0,
                "denied": self.auth.denied if self.auth else 0,
            },
            "debug_faults": (
                None
                if self.debug_rig is None
                else {
                    "injected": self.debug_rig.injected,
                    "active": self.debug_rig.active is not None,
                    "log": list(self.debug_rig.log[-10:]),
                }
            ),
        }

    def _status_line(self) -> str:
        st = self.loop.stats
        return (
            f"{self.sup.state} ({self.sup.mode_name}) {1 / self.loop.period_s:.0f} Hz "
            f"ticks={st.ticks} overruns={st.misses}"
            + (f" fault: {self.sup.fault_cause}" if self.sup.fault_cause else "")
        )

    # -- commands -------------------------------------------------------------------------------------
    def _submit(self, name: str, /, **kwargs) -> Any:
        req: Request = self.sup.submit(name, **kwargs)
        try:
            return req.wait(self.dcfg.command_timeout_s)
        except TimeoutError:
            if req.cancel():
                raise ProtocolError(
                    "timeout",
                    f"{name}: the loop did not take the command within "
                    f"{self.dcfg.command_timeout_s} s (nothing was done)",
                )
            return req.wait(None)

    def handle(self, frames: list[bytes], role: str | None = OPERATOR, who: str | None = None) -> list[bytes]:
        """One request (ROUTER frames) → the reply frames (same envelope). ``role``: the sender's
        (``security.message_role``); a command the role does not allow is answered ``forbidden``."""
        envelope, payload = frames[:-1], frames[-1]
        rid = None
        self.requests_served += 1
        try:
            rid, cmd, raw = decode_request(payload, self.dcfg.max_request_bytes, self.dcfg.max_request_items)
            authorize(role, cmd, who)
            args = check_args(cmd, raw)
            if cmd not in OBSERVER_COMMANDS:  # who changed what: the key's name on CurveZMQ
                audit.info("command %s (id %r) from %s", cmd, rid, who or "a local (IPC) client")
                # who: for the run archive (ssgmt recorder), which sees only the telemetry
                if getattr(self, "publisher", None) is not None:  # None before start()
                    self.publisher.post_event("command", {"cmd": cmd, "id": rid, "by": who or "local (IPC)"})
            return envelope + [encode_ok(rid, dispatch(self, cmd, args))]
        except AccessDenied as exc:
            self.requests_forbidden += 1
            log.warning("refused %s", exc)
            code, message = exc.code, str(exc)
        except ProtocolError as exc:
            if exc.code == "bad_request":
                rid = (
                    request_id_of(payload, self.dcfg.max_request_items)
                    if len(payload) <= self.dcfg.max_request_bytes
                    else None
                )
            code, message = exc.code, exc.message
        except SupervisorError as exc:
            code, message = exc.code, str(exc)
        except ConfigError as exc:
            code, message = "bad_argument", str(exc)
        except Exception as exc:
            log.error("request failed: %s", traceback.format_exc())
            code, message = "internal", f"{type(exc).__name__}: {exc}"
        self.requests_failed += 1
        return envelope + [encode_error(rid, code, message)]

    def _envelope_error(self, frames: list) -> list[bytes] | None:
        """The reply to a message whose envelope is over its bounds (frame count or size: each
        frame is echoed in the reply), sent to the peer's identity alone; None if it is fine."""
        sizes = [len(f.buffer) if hasattr(f, "buffer") else len(f) for f in frames[:-1]]
        if len(sizes) <= MAX_ENVELOPE_FRAMES and max(sizes, default=0) <= MAX_ENVELOPE_FRAME_BYTES:
            return None
        self.requests_served += 1
        self.requests_failed += 1
        ident = frames[0].bytes if hasattr(frames[0], "bytes") else bytes(frames[0])
        return [
            ident,
            b"",
            encode_error(
                None,
                "bad_request",
                (
                    f"envelope of {len(sizes)} frames, the largest {max(sizes)} bytes: the limits are "
                    f"{MAX_ENVELOPE_FRAMES} frames of at most {MAX_ENVELOPE_FRAME_BYTES} bytes"
                ),
            ),
        ]

    def _send_reply(self, reply: list[bytes]) -> None:
        if len(reply[-1]) > MAX_REPLY_BYTES:
            reply = reply[:-1] + [
                encode_error(
                    None,
                    "internal",
                    (f"the reply of {len(reply[-1])} bytes exceeds the limit of {MAX_REPLY_BYTES} bytes"),
                )
            ]
        try:
            self.cmd_sock.send_multipart(reply, zmq.NOBLOCK)
        except zmq.Again:
            self.replies_dropped += 1  # the peer's reply queue is full: it does not read
        except zmq.ZMQError:
            pass  # the peer is gone: nothing to do

    # -- main thread ----------------------------------------------------------------------------------
    def request_shutdown(self, why: str) -> None:
        if self.shutdown_started is None:
            self.shutdown_started = time.monotonic()
            self.shutdown_reason = why
            log.info("shutting down: %s", why)
            self.notifier.stopping(f"stopping ({why}): ramping the output to safe")
            self.publisher.post_event("shutdown", {"status": "started", "why": why})
            self.sup.submit("shutdown")

    def _on_signal(self, signum, frame) -> None:
        self._term = signal.Signals(signum).name

    def serve(self) -> int:
        """The main thread's loop until shutdown; returns the exit status."""
        if threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGTERM, self._on_signal)
            signal.signal(signal.SIGINT, self._on_signal)
        w = aux_realtime(self.loop_cfg, self.dcfg)
        if w:
            self.loop.warnings.append(w)
        poller = zmq.Poller()
        poller.register(self.cmd_sock, zmq.POLLIN)
        # roles per socket: a CURVE role only where the command socket is a CURVE server
        curve = command_role_source(self.command_endpoint, self.keys) == "curve"
        duty = _ServeDuties.start(self.notifier.watchdog_s, self.dcfg.status_hz)
        for w in self.loop.warnings:
            self.publisher.post_event("warning", {"message": w})
        while True:
            events = dict(poller.poll(self._wait_ms(duty)))
            if self.cmd_sock in events:
                self._answer_requests(curve)
            if self._term:
                self.request_shutdown(f"signal {self._term}")
                self._term = False
            now = time.monotonic()
            ticks = self.loop.tick_index
            if not duty.ready_sent and ticks > 0:
                duty.ready_sent = True
                self._announce_ready()
            self._notify(duty, now, ticks)
            if self._done(now):
                break
        return self.exit_code

    def _wait_ms(self, duty: _ServeDuties) -> int:
        """How long the main thread sleeps: until a command or its next periodic duty (watchdog
        ping, STATUS line), at most 100 ms (a dead loop is noticed within that); 20 ms while
        shutting down or before READY. Every wake-up takes the GIL from the loop's thread."""
        if self.shutdown_started is not None or not duty.ready_sent:
            return 20
        due = min(duty.next_status, duty.next_wd) if duty.wd_dt is not None else duty.next_status
        return int(min(100.0, max(1.0, (due - time.monotonic()) * 1e3 + 1.0)))

    def _answer_requests(self, curve: bool) -> None:
        """The requests waiting on the command socket (at most 100 at a time), each answered."""
        for _ in range(100):
            try:
                frames = self.cmd_sock.recv_multipart(zmq.NOBLOCK, copy=False)
            except zmq.Again:
                break
            reply = self._envelope_error(frames)
            if reply is None:
                role = message_role(frames, curve=curve)
                who = message_user(frames) if curve else None
                reply = self.handle([f.bytes for f in frames], role, who)
            del frames
            self._send_reply(reply)

    def _announce_ready(self) -> None:
        """The loop has ticked: READY to systemd, the warnings again, a line on stderr."""
        for w in self.loop.warnings:
            self.publisher.post_event("warning", {"message": w})
        self.notifier.ready(self._status_line())
        log.info(
            "ready: %s; commands %s, telemetry %s",
            self._status_line(),
            self.command_endpoint,
            self.telemetry_endpoint,
        )
        print(
            f"ssgmt run: ready at {1 / self.loop.period_s:g} Hz; commands "
            f"{self.command_endpoint}, telemetry {self.telemetry_endpoint}",
            file=sys.stderr,
            flush=True,
        )

    def _notify(self, duty: _ServeDuties, now: float, ticks: int) -> None:
        """The watchdog ping, only if the loop has ticked since the last one; the STATUS line."""
        if duty.wd_dt is not None and now >= duty.next_wd:
            duty.next_wd = now + duty.wd_dt
            healthy = ticks != duty.wd_ticks and self.loop_error is None and self.loop_thread.is_alive()
            if healthy:
                self.notifier.watchdog()
            duty.wd_ticks = ticks
        if now >= duty.next_status:
            duty.next_status = now + duty.status_dt
            self.notifier.status(self._status_line())

    def _done(self, now: float) -> bool:
        """Whether serving ends: the loop died (exit status 1), or the shutdown finished (or timed
        out: exit status 1)."""
        if self.loop_error is not None or not self.loop_thread.is_alive():
            if self.shutdown_started is None or self.loop_error is not None:
                log.error("the loop is not running (%s): exiting", self.loop_error)
                self.exit_code = 1
                return True
        if self.shutdown_started is not None:
            if self.sup.finished:
                return True
            if now - self.shutdown_started > self.dcfg.shutdown_timeout_s:
                log.error(
                    "shutdown: the output did not reach safe within %.1f s", self.dcfg.shutdown_timeout_s
                )
                self.exit_code = 1
                return True
        return False

    def close(self) -> None:
        self.stop_loop.set()
        if self.loop_thread is not None:
            self.loop_thread.join(max(1.0, 50 * self.loop.period_s))
            if self.loop_thread.is_alive():
                log.error("the loop thread did not stop; making the rig safe from the main thread")
        try:
            self.rig.safe()
            self.rig.enable_output(False)
        except Exception:
            log.error("rig.safe failed: %s", traceback.format_exc())
        try:
            self.rig.close()
        except Exception:
            log.error("rig.close failed: %s", traceback.format_exc())
        if hasattr(self, "publisher"):
            self.publisher.post_event("shutdown", {"status": "done", "exit_code": self.exit_code})
            self.publisher.stop_event.set()
            self.capture.wake.set()
            self.publisher.join(2.0)
        if self.cmd_sock is not None:
            self.cmd_sock.close(0)
        if self.auth is not None:  # after the CURVE sockets, before the context
            self.auth.stop()
            self.auth = None
        if self.ctx is not None:
            self.ctx.term()
        self._remove_own_sockets()
        self._release_locks()
        self._release_cpu_latency()
        self.notifier.close()

    def _release_cpu_latency(self) -> None:
        release_cpu_resume_latency(self._cpu_latency_restore)
        self._cpu_latency_restore = []

    def run(self) -> int:
        try:
            self.start()
        except BaseException:
            try:
                self._release_cpu_latency()
                self.rig.close()
            finally:
                if self.auth is not None:
                    self.auth.stop()
                    self.auth = None
                if self.ctx is not None:
                    self.ctx.destroy(0)
                self._remove_own_sockets()
                self._release_locks()
            raise
        try:
            return self.serve()
        finally:
            self.close()


def run_from_file(path: str | Path, auto_models: AutoModels | None = None) -> int:
    """``ssgmt run``: the daemon in the foreground."""
    config = read_yaml(path)
    daemon = Daemon.from_config(config, config_path=str(path), auto_models=auto_models)
    return daemon.run()
