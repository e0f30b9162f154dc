"""The ``opcua:`` section of the fleet file (``ssgmt opcua``)."""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

from ssgmt_rt.config import ConfigError, bounds


@dataclass(frozen=True)
class OpcuaConfig:
    endpoint: str = field(
        default="opc.tcp://127.0.0.1:4840/ssgmt/",
        metadata=bounds(doc="where the server listens (opc.tcp://HOST:PORT/PATH)"),
    )
    rate_hz: float = field(default=10.0, metadata=bounds(gt=0, le=100, doc="variable updates per second"))
    state_dir: str = field(
        default="",
        metadata=bounds(
            doc="the server's certificate and key: '' = $STATE_DIRECTORY/opcua, else "
            "$XDG_STATE_HOME/ssgmt-rt/opcua (~/.local/state/ssgmt-rt/opcua)"
        ),
    )
    users_file: str = field(
        default="",
        metadata=bounds(
            doc="user names, roles and password hashes (ssgmt opcua --add-user); '' = no password users"
        ),
    )
    user_certificates: dict = field(
        default_factory=dict,
        metadata=bounds(
            doc="NAME: {role: observer|operator, certificate: FILE (DER or PEM)}: X.509 user tokens"
        ),
    )
    allow_anonymous: bool = field(
        default=True, metadata=bounds(doc="anonymous sessions (read and subscribe only, like an observer)")
    )
    trusted_clients_dir: str = field(
        default="",
        metadata=bounds(
            doc="certificates (DER or PEM) of the client applications allowed to open a session; "
            "'' = STATE/pki/trusted (ssgmt opcua --trust FILE puts one there). Refused clients' "
            "certificates are kept in STATE/pki/rejected"
        ),
    )
    trust_any_client: bool = field(
        default=False,
        metadata=bounds(
            doc="accept any client certificate (no trust list): a test bench only, a warning at start"
        ),
    )
    insecure: bool = field(
        default=False,
        metadata=bounds(
            doc="also offer the None security policy (no signing, no encryption): a test bench only"
        ),
    )
    application_uri: str = "urn:ssgmt-rt:opcua"
    server_name: str = "ssgmt-rt OPC UA"
    manufacturer: str = "ssgmt-rt"
    model: str = "SSGMT self-sensing giant magnetostrictive turning tool"
    serial_number: str = ""
    status_timeout_s: float = field(
        default=1.0,
        metadata=bounds(gt=0, le=30, doc="a status poll that takes longer marks the axis unavailable"),
    )

    def validate(self) -> None:
        if not self.endpoint.startswith("opc.tcp://"):
            raise ConfigError("endpoint", f"must be an opc.tcp:// URL, got {self.endpoint[:60]!r}")
        for name, entry in self.user_certificates.items():
            if not isinstance(entry, dict) or set(entry) != {"role", "certificate"}:
                raise ConfigError(f"user_certificates.{name}", "must be {role, certificate}")
            if entry["role"] not in ("observer", "operator"):
                raise ConfigError(
                    f"user_certificates.{name}.role", f"must be observer or operator, got {entry['role']!r}"
                )

    def pki_path(self, base: Path) -> Path:
        return self.state_path(base) / "pki"

    def trusted_path(self, base: Path) -> Path:
        if self.trusted_clients_dir:
            p = Path(self.trusted_clients_dir).expanduser()
            return p if p.is_absolute() else base / p
        return self.pki_path(base) / "trusted"

    def state_path(self, base: Path) -> Path:
        if self.state_dir:
            p = Path(self.state_dir).expanduser()
            return p if p.is_absolute() else base / p
        if os.environ.get("STATE_DIRECTORY"):
            return Path(os.environ["STATE_DIRECTORY"].split(":")[0]) / "opcua"
        root = os.environ.get("XDG_STATE_HOME") or str(Path.home() / ".local" / "state")
        return Path(root) / "ssgmt-rt" / "opcua"
