"""The daemon's configuration: the ``daemon:`` section, the sections a config file may hold, and
where the daemon's sockets and saved models live.

The client, the CLI and the dashboard find the daemon's endpoints here without importing the daemon.
"""

from __future__ import annotations

import os
import re
import tempfile
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

from ssgmt_rt.config import ConfigError, bounds, check_ipc_endpoint, endpoints_collide, load_section
from ssgmt_rt.runtime.loop import LoopConfig
from ssgmt_rt.runtime.supervisor import SupervisorConfig
from ssgmt_rt.service.protocol import MAX_REQUEST_BYTES, MAX_REQUEST_ITEMS

#: top-level sections of a configuration file the daemon accepts: its own, and those other commands
#: read from the same file (``ssgmt simulate``/``calibrate``: calibration; ``ssgmt resolution``)
KNOWN_SECTIONS = (
    "rig",
    "loop",
    "supervisor",
    "daemon",
    "control",
    "faults",
    "security",
    "calibration",
    "resolution",
    "dashboard",
    "archive",
)
SAVED_MODELS_NAME = "models.npz"
#: the largest reply sent; a larger one (a bug, or a controller with huge parameters) is replaced
#: by an error. With daemon.reply_queue_bytes it sets how many replies wait for a peer.
MAX_REPLY_BYTES = 64 * 1024
AXIS_RE = re.compile(r"[a-z][a-z0-9_-]{0,15}")  # daemon.axis
#: how far ahead ``track``'s ``start_at`` may be (s)
MAX_START_AHEAD_S = 3600.0


@dataclass(frozen=True)
class DaemonConfig:
    """The ``daemon:`` section."""

    axis: str = field(
        default="x",
        metadata=bounds(
            doc="this tool's axis name, in every status, "
            "event and telemetry frame (fleets: docs/FLEET.md); 1-16 of a-z 0-9 _ -, a "
            "letter first"
        ),
    )
    runtime_dir: str = (
        ""  # "" → $RUNTIME_DIRECTORY, /run/ssgmt-rt, $XDG_RUNTIME_DIR/ssgmt-rt, /tmp/ssgmt-rt-UID
    )
    command_endpoint: str = ""  # "" → ipc://<runtime_dir>/command.sock
    telemetry_endpoint: str = ""  # "" → ipc://<runtime_dir>/telemetry.sock
    telemetry_batch_s: float = field(
        default=0.002, metadata=bounds(ge=1e-4, le=0.1, doc="ticks per state frame = batch / period")
    )
    telemetry_buffers: int = field(default=256, metadata=bounds(ge=4, le=100_000))
    telemetry_hwm: int = field(default=2000, metadata=bounds(ge=1, le=10_000_000))
    telemetry_sender: str = field(
        default="loop",
        metadata=bounds(
            choices=("loop", "publisher"),
            doc="who sends the frames the loop's thread encodes (state "
            "batches, stats, model): 'loop' sends them itself, in the tick's slack, when the socket is "
            "free (the publisher thread then sends only events and what the loop could not); "
            "'publisher' hands every one to the publisher thread, woken to send it",
        ),
    )
    telemetry_sense_idle: bool = True  # sensed displacement also when not running (costs a GRNN eval)
    stats_hz: float = field(default=10.0, metadata=bounds(gt=0, le=100))
    model_hz: float = field(default=1.0, metadata=bounds(gt=0, le=100))
    status_hz: float = field(default=1.0, metadata=bounds(gt=0, le=100))
    command_timeout_s: float = field(default=2.0, metadata=bounds(gt=0, le=60))
    shutdown_timeout_s: float = field(default=5.0, metadata=bounds(gt=0, le=600))
    switch_interval_s: float = field(
        default=5e-5,
        metadata=bounds(
            ge=1e-6,
            le=0.1,
            doc="sys.setswitchinterval: how long another thread may hold the GIL while the loop waits for it",
        ),
    )
    max_request_bytes: int = field(
        default=MAX_REQUEST_BYTES,
        metadata=bounds(
            ge=1024,
            le=256 * 1024 * 1024,
            doc="largest request frame answered; ZeroMQ drops a peer "
            "sending a frame of more than 4 times this",
        ),
    )
    max_request_items: int = field(
        default=MAX_REQUEST_ITEMS,
        metadata=bounds(
            ge=64, le=10_000_000, doc="most msgpack values in a request, counted before it is decoded"
        ),
    )
    reply_queue_bytes: int = field(
        default=64 * 1024 * 1024,
        metadata=bounds(
            ge=MAX_REPLY_BYTES,
            le=1024 * 1024 * 1024,
            doc="replies held for one peer that does not read them, counted as replies of the largest "
            "size (64 KiB: the socket's high-water mark is this / 64 KiB, 1000 by default); "
            "beyond, replies to it are dropped and counted (status.daemon.replies_dropped)",
        ),
    )
    max_models_bytes: int = field(
        default=16 * 1024 * 1024,
        metadata=bounds(
            ge=64 * 1024,
            le=1024 * 1024 * 1024,
            doc="largest parameter file load_models reads (and its entries once decompressed)",
        ),
    )
    allow_debug: bool = False  # test-only commands (debug_stall, debug_fault)
    cpus: list[int] = field(
        default_factory=list,
        metadata=bounds(  # 8192: Linux's largest NR_CPUS
            ge=0,
            lt=8192,
            doc="CPU affinity of the daemon's other threads (commands, telemetry, libzmq's I/O) "
            "and of the processes it starts, set before any of them exists; the loop thread "
            "then pins itself to loop.cpus. Keeping them off the loop's CPU means none of them "
            "is preempted there holding the GIL when the loop wakes. [] = any CPU",
        ),
    )
    cpu_latency_us: int = field(
        default=-1,
        metadata=bounds(
            ge=-1,
            le=1_000_000,
            doc="PM QoS request for the CPUs in daemon.cpus while the daemon runs "
            "(as loop.cpu_latency_us for the loop's): its threads then wake "
            "fast to take the GIL while the loop sleeps; needs daemon.cpus; "
            "-1 makes none",
        ),
    )
    aux_priority: int = field(
        default=-1,
        metadata=bounds(
            ge=-1,
            le=99,
            doc="SCHED_FIFO priority of the command and publisher threads when "
            "the loop runs at real-time priority; -1: loop priority - 10",
        ),
    )
    models: str = "auto"  # the parameter file of `ssgmt calibrate` (relative: to the config
    # file); "auto" on the simulated rig: the cached calibration of
    # `ssgmt simulate` (made now if missing: minutes, once)
    controller_factory: str = ""  # "module:callable(config, period_s, caps, base_dir)"; "" = composite
    state_dir: str = ""  # saved models (save_models): "" → $STATE_DIRECTORY (systemd's
    # StateDirectory=, /var/lib/ssgmt-rt), $XDG_STATE_HOME/ssgmt-rt,
    # ~/.local/state/ssgmt-rt
    load_saved_models: bool = True  # start from <state_dir>/models.npz when it was adapted from
    # daemon.models (else from daemon.models itself)

    def validate(self) -> None:
        if not AXIS_RE.fullmatch(self.axis):
            raise ConfigError(
                "axis",
                f"must match {AXIS_RE.pattern} (a letter, then up to 15 of "
                f"a-z 0-9 _ -), got {self.axis[:40]!r}",
            )
        for key in ("command_endpoint", "telemetry_endpoint"):
            ep = getattr(self, key)
            if ep and not ep.startswith(("ipc://", "tcp://", "inproc://")):
                raise ConfigError(key, f"must be an ipc://, tcp:// or inproc:// endpoint, got {ep!r}")
            if ep.startswith("ipc://"):
                check_ipc_endpoint(ep, key)
        # the endpoints as the daemon binds them (defaults in the runtime directory included)
        cmd, tel = endpoints(self)
        if endpoints_collide(cmd, tel):

            def shown(key: str, ep: str) -> str:
                return ep if getattr(self, key) else f"{ep}, the default"

            raise ConfigError(
                "command_endpoint",
                f"{shown('command_endpoint', cmd)} is the same "
                f"socket as daemon.telemetry_endpoint "
                f"({shown('telemetry_endpoint', tel)}): the command and telemetry "
                f"sockets need different endpoints",
            )


def runtime_dir(cfg: DaemonConfig, create: bool = False) -> Path:
    """Where the IPC sockets live (see DaemonConfig.runtime_dir)."""
    if cfg.runtime_dir:
        d = Path(cfg.runtime_dir)
    elif os.environ.get("RUNTIME_DIRECTORY"):
        d = Path(os.environ["RUNTIME_DIRECTORY"].split(":")[0])
    elif Path("/run/ssgmt-rt").is_dir() and os.access("/run/ssgmt-rt", os.W_OK):
        d = Path("/run/ssgmt-rt")
    elif os.environ.get("XDG_RUNTIME_DIR"):
        d = Path(os.environ["XDG_RUNTIME_DIR"]) / "ssgmt-rt"
    else:
        d = Path(tempfile.gettempdir()) / f"ssgmt-rt-{os.getuid()}"
    if create:
        d.mkdir(mode=0o700, parents=True, exist_ok=True)
    return d


def state_dir(cfg: DaemonConfig, base_dir: Path | None = None) -> Path:
    """Where saved models go (see DaemonConfig.state_dir)."""
    if cfg.state_dir:
        return resolve_path(cfg.state_dir, base_dir)
    if os.environ.get("STATE_DIRECTORY"):
        return Path(os.environ["STATE_DIRECTORY"].split(":")[0])
    base = os.environ.get("XDG_STATE_HOME") or str(Path.home() / ".local" / "state")
    return Path(base) / "ssgmt-rt"


def saved_models_path(cfg: DaemonConfig, base_dir: Path | None = None) -> Path:
    return state_dir(cfg, base_dir) / SAVED_MODELS_NAME


def check_sections(config: Mapping[str, Any]) -> None:
    """Refuse a top-level key no command reads (a misspelt section would otherwise be ignored)."""
    if not isinstance(config, Mapping):
        raise ConfigError("config", f"must be a mapping of sections, got {type(config).__name__}")
    for key in config:
        if key not in KNOWN_SECTIONS:
            raise ConfigError(str(key), f"unknown section (sections: {', '.join(KNOWN_SECTIONS)})")


def endpoints(cfg: DaemonConfig, create: bool = False) -> tuple[str, str]:
    """(command, telemetry) endpoints."""
    if cfg.command_endpoint and cfg.telemetry_endpoint:
        return cfg.command_endpoint, cfg.telemetry_endpoint
    d = runtime_dir(cfg, create)
    return (
        cfg.command_endpoint or f"ipc://{d}/command.sock",
        cfg.telemetry_endpoint or f"ipc://{d}/telemetry.sock",
    )


def load_daemon_config(config: Mapping[str, Any]) -> tuple[LoopConfig, SupervisorConfig, DaemonConfig]:
    """The ``loop``, ``supervisor`` and ``daemon`` sections, each checked (ConfigError naming the key)."""
    return (
        load_section(LoopConfig, config.get("loop"), "loop"),
        load_section(SupervisorConfig, config.get("supervisor"), "supervisor"),
        load_section(DaemonConfig, config.get("daemon"), "daemon"),
    )


def aux_realtime(loop_cfg: LoopConfig, dcfg: DaemonConfig) -> str | None:
    """Put the calling (non-loop) thread at a real-time priority below the loop's, so that a thread
    holding the GIL is not preempted by ordinary processes while the loop waits for it."""
    if loop_cfg.priority <= 0:
        return None
    prio = dcfg.aux_priority if dcfg.aux_priority >= 0 else max(1, loop_cfg.priority - 10)
    if prio == 0:
        return None
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(min(prio, loop_cfg.priority)))
    except (AttributeError, OSError) as exc:
        return f"{threading.current_thread().name}: SCHED_FIFO {prio} not permitted ({exc})"
    return None


def resolve_path(path: str, base_dir: Path | None) -> Path:
    """``path`` with ``~`` expanded; a relative one is taken from ``base_dir`` (the config file's)."""
    p = Path(path).expanduser()
    return p if p.is_absolute() or base_dir is None else (base_dir / p)
