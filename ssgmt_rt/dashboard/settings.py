"""The ``dashboard:`` section of the daemon's configuration file, and the access rules it implies.

Loopback by default. A bind address that is not loopback is refused unless the page is served over
TLS (``certfile`` + ``keyfile``) or ``insecure: true`` says plain HTTP is acceptable (a warning
then); the token is required either way.
"""

from __future__ import annotations

import ipaddress
from dataclasses import dataclass, field
from pathlib import Path

from ssgmt_rt.config import ConfigError, bounds

LOOPBACK_NAMES = ("localhost",)


@dataclass(frozen=True)
class DashboardConfig:
    bind: str = field(default="127.0.0.1", metadata=bounds(doc="address to listen on (loopback by default)"))
    port: int = field(default=8750, metadata=bounds(ge=0, le=65535, doc="TCP port; 0 = any free port"))
    certfile: str = field(default="", metadata=bounds(doc="TLS certificate (PEM); needs keyfile"))
    keyfile: str = field(default="", metadata=bounds(doc="TLS private key (PEM); needs certfile"))
    insecure: bool = field(
        default=False,
        metadata=bounds(doc="allow a non-loopback bind without TLS (the token travels in clear): a warning"),
    )
    key: str = field(
        default="",
        metadata=bounds(
            doc="CurveZMQ key pair file of the dashboard (TCP endpoints); '' = security.client_key. "
            "Give it an observer key unless it must command"
        ),
    )
    allow_commands: bool = field(
        default=False,
        metadata=bounds(
            doc="show operator controls (arm, disarm, stop, reset, setpoint, track a scenario); the "
            "daemon still refuses them to an observer key"
        ),
    )
    update_hz: float = field(
        default=25.0, metadata=bounds(ge=20, le=30, doc="updates per second to each browser")
    )
    bucket_s: float = field(
        default=0.01,
        metadata=bounds(
            ge=0.004, le=1.0, doc="min/max envelope bucket: a trace sends 2 / bucket_s values per second"
        ),
    )
    history_s: float = field(
        default=60.0,
        metadata=bounds(ge=1, le=600, doc="time kept for a new browser and for saving a window (full rate)"),
    )
    queue_updates: int = field(
        default=50,
        metadata=bounds(
            ge=1, le=10000, doc="per browser: updates queued before the oldest is dropped (counted)"
        ),
    )
    max_browsers: int = field(default=20, metadata=bounds(ge=1, le=1000, doc="open WebSockets at most"))
    scenarios_dir: str = field(
        default="",
        metadata=bounds(
            doc="scenario files the operator may track by name; '' = the shipped config/scenarios"
        ),
    )

    def validate(self) -> None:
        if bool(self.certfile) != bool(self.keyfile):
            missing = "keyfile" if self.certfile else "certfile"
            raise ConfigError(missing, "is required with " + ("certfile" if self.certfile else "keyfile"))

    @property
    def tls(self) -> bool:
        return bool(self.certfile)


def is_loopback(host: str) -> bool:
    if host in LOOPBACK_NAMES:
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False  # a host name: treated as reachable from elsewhere


def check_access(cfg: DashboardConfig, prefix: str = "dashboard") -> list[str]:
    """Raise ConfigError for a bind the rules refuse; the warnings of one they accept."""
    if is_loopback(cfg.bind):
        return []
    if cfg.tls:
        return []
    if cfg.insecure:
        return [
            f"{prefix}.bind: {cfg.bind} is not loopback and the page is served without TLS "
            f"({prefix}.insecure: true): the token and the telemetry travel in clear"
        ]
    raise ConfigError(
        f"{prefix}.bind",
        f"{cfg.bind} is not loopback: needs TLS ({prefix}.certfile "
        f"and {prefix}.keyfile, or --certfile/--keyfile), or "
        f"{prefix}.insecure: true",
    )


def resolve(path: str, base_dir: Path | None) -> Path:
    p = Path(path).expanduser()
    return p if p.is_absolute() or base_dir is None else base_dir / p
