"""The fleet file (``config/fleet.yaml``): each axis and how to reach its daemon.

::

    axes:
      x: {config: x.yaml}                  # a daemon's configuration: its endpoints and keys
      z:                                   # or the endpoints themselves
        command_endpoint: tcp://10.0.0.12:5555
        telemetry_endpoint: tcp://10.0.0.12:5556
        key: keys/clients/cell.key_secret  # this client's CurveZMQ pair (TCP)
        server_key: keys/z-server.key      # the daemon's public key
        observer_key: keys/clients/hmi.key_secret   # optional: the OPC UA bridge's read-only pair
    timeout_s: 3
    interlock: {action: stop}
    opcua: {...}                           # ssgmt opcua (ssgmt_rt.opcua.settings)
    dashboard: {...}                       # ssgmt dashboard --fleet (ssgmt_rt.dashboard.settings)

Relative paths are from the fleet file's folder. Every error is a ConfigError naming the key
(``axes.z.command_endpoint: ...``).
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

from ssgmt_rt.config import ConfigError, bounds, default_config_path, load_section, read_yaml

AXIS_RE = re.compile(r"[a-z][a-z0-9_-]{0,15}")  # as daemon.axis
MAX_AXES = 64
SECTIONS = ("axes", "timeout_s", "interlock", "opcua", "dashboard")


def default_fleet_path() -> Path:
    return default_config_path("fleet.yaml")


@dataclass(frozen=True)
class AxisEntry:
    """One axis of ``axes:``: ``config`` (a daemon configuration file) or the endpoints."""

    config: str = ""
    command_endpoint: str = ""
    telemetry_endpoint: str = ""
    key: str = field(default="", metadata=bounds(doc="this client's CurveZMQ pair (NAME.key_secret)"))
    server_key: str = field(default="", metadata=bounds(doc="the daemon's public key file"))
    observer_key: str = field(
        default="",
        metadata=bounds(doc="a read-only pair for the OPC UA bridge's status and telemetry connection"),
    )

    def validate(self) -> None:
        if bool(self.config) == bool(self.command_endpoint):
            raise ConfigError(
                "config",
                "give either config (a daemon configuration file) or "
                "command_endpoint (with telemetry_endpoint), not both",
            )
        for k in ("command_endpoint", "telemetry_endpoint"):
            ep = getattr(self, k)
            if ep and not ep.startswith(("ipc://", "tcp://")):
                raise ConfigError(k, f"must be an ipc:// or tcp:// endpoint, got {ep[:60]!r}")
        if self.command_endpoint and not self.telemetry_endpoint:
            raise ConfigError("telemetry_endpoint", "is required with command_endpoint")


@dataclass(frozen=True)
class InterlockConfig:
    """``interlock:``: the optional rule run by ``ssgmt fleet interlock``."""

    action: str = field(
        default="stop",
        metadata=bounds(choices=("stop", "disarm"), doc="what the other axes get when one faults"),
    )
    on_unavailable: bool = field(
        default=True, metadata=bounds(doc="an axis whose daemon stops answering counts as a fault")
    )
    poll_s: float = field(default=0.1, metadata=bounds(ge=0.01, le=10, doc="status poll period"))


@dataclass(frozen=True)
class Axis:
    """An axis resolved: where its daemon is and with which keys."""

    name: str
    command_endpoint: str
    telemetry_endpoint: str
    curve: Any = None  # ClientKeys for TCP (operator's, or whatever `key` is)
    observer_curve: Any = None  # ClientKeys of observer_key (else None: use `curve`)
    source: str = ""

    def client(self, timeout_s: float = 3.0, observer: bool = False, context=None):
        from ssgmt_rt.service.client import Client

        curve = (self.observer_curve or self.curve) if observer else self.curve
        tcp = self.command_endpoint.startswith("tcp://")
        return Client(
            self.command_endpoint,
            self.telemetry_endpoint,
            timeout_s=timeout_s,
            curve=curve if tcp or self.telemetry_endpoint.startswith("tcp://") else None,
            context=context,
        )


@dataclass(frozen=True)
class Fleet:
    path: Path
    axes: dict[str, Axis]
    timeout_s: float
    interlock: InterlockConfig
    raw: dict

    def select(self, names: list[str] | None) -> list[Axis]:
        if not names:
            return list(self.axes.values())
        out = []
        for n in names:
            if n not in self.axes:
                raise ConfigError("--axis", f"{n!r} is not in {self.path} (axes: {', '.join(self.axes)})")
            if self.axes[n] not in out:
                out.append(self.axes[n])
        return out


def _path(base: Path, p: str) -> Path:
    q = Path(p).expanduser()
    return q if q.is_absolute() else base / q


def _resolve_axis(name: str, entry: AxisEntry, base: Path) -> Axis:
    from ssgmt_rt.service.settings import DaemonConfig, endpoints
    from ssgmt_rt.service.security import SecurityConfig, load_client_keyfile

    key = f"axes.{name}"
    curve = observer = None
    if entry.config:
        cfg_path = _path(base, entry.config)
        cfg = read_yaml(cfg_path)
        dcfg = load_section(DaemonConfig, cfg.get("daemon"), f"{cfg_path}: daemon")
        cmd, tel = endpoints(dcfg)
        sec = load_section(SecurityConfig, cfg.get("security"), f"{cfg_path}: security")
        if dcfg.axis != name:
            raise ConfigError(
                f"{key}.config", f"{cfg_path} names its axis {dcfg.axis!r} (daemon.axis), not {name!r}"
            )
        if entry.key or sec.client_key:
            curve = sec.client_keys(cfg_path.parent, str(_path(base, entry.key)) if entry.key else None)
        source = str(cfg_path)
        server = (
            _path(base, entry.server_key)
            if entry.server_key
            else (
                sec._resolve(sec.server_key, cfg_path.parent)
                if sec.server_key
                else sec.keys_path(cfg_path.parent) / "server.key"
            )
        )
    else:
        cmd, tel = entry.command_endpoint, entry.telemetry_endpoint
        source = cmd
        server = _path(base, entry.server_key) if entry.server_key else None
        if (entry.key or entry.observer_key) and server is None:
            raise ConfigError(f"{key}.server_key", "is required with key (the daemon's public key file)")
        if entry.key:
            curve = _keys(load_client_keyfile, _path(base, entry.key), server, f"{key}.key")
    if entry.observer_key:
        observer = _keys(load_client_keyfile, _path(base, entry.observer_key), server, f"{key}.observer_key")
    if (cmd.startswith("tcp://") or tel.startswith("tcp://")) and curve is None and observer is None:
        pass  # an insecure TCP daemon (security.insecure on its side): allowed, as `ssgmt status`
    return Axis(name, cmd, tel, curve, observer, source)


def _keys(loader, path: Path, server: Path, key: str):
    try:
        return loader(path, server)
    except ConfigError as exc:
        raise ConfigError(key, exc.reason if exc.key.startswith("security.") else str(exc)) from None


def load_fleet(path: str | Path | None = None, data: Mapping[str, Any] | None = None) -> Fleet:
    """The fleet file at ``path`` (default config/fleet.yaml), or ``data`` read from it."""
    p = Path(path) if path is not None else default_fleet_path()
    raw = dict(read_yaml(p) if data is None else data)
    for k in raw:
        if k not in SECTIONS:
            raise ConfigError(str(k)[:60], f"unknown key of the fleet file {p} (keys: {', '.join(SECTIONS)})")
    axes_raw = raw.get("axes")
    if not isinstance(axes_raw, Mapping) or not axes_raw:
        raise ConfigError(
            "axes", f"{p}: must be a mapping of axis name -> its daemon, with at least one axis"
        )
    if len(axes_raw) > MAX_AXES:
        raise ConfigError("axes", f"{len(axes_raw)} axes, at most {MAX_AXES}")
    timeout = raw.get("timeout_s", 3.0)
    if isinstance(timeout, bool) or not isinstance(timeout, (int, float)) or not 0 < timeout <= 60:
        raise ConfigError("timeout_s", f"must be a number in (0, 60], got {timeout!r}"[:120])
    base = p.resolve().parent
    axes: dict[str, Axis] = {}
    seen: dict[str, str] = {}
    for name, entry in axes_raw.items():
        if not isinstance(name, str) or not AXIS_RE.fullmatch(name):
            raise ConfigError(f"axes.{str(name)[:40]}", f"an axis name must match {AXIS_RE.pattern}")
        ax = _resolve_axis(name, load_section(AxisEntry, entry, f"axes.{name}"), base)
        if ax.command_endpoint in seen:
            raise ConfigError(
                f"axes.{name}",
                f"same command endpoint {ax.command_endpoint} as axis {seen[ax.command_endpoint]!r}",
            )
        seen[ax.command_endpoint] = name
        axes[name] = ax
    interlock = load_section(InterlockConfig, raw.get("interlock"), "interlock")
    return Fleet(p, axes, float(timeout), interlock, raw)
