"""OPC UA users: a file of password hashes (PBKDF2-SHA256, salted) and X.509 user certificates,
each mapped onto a daemon role, ``observer`` or ``operator``.

The users file (YAML, 0600)::

    alice: {role: operator, password: "pbkdf2_sha256$200000$<salt hex>$<hash hex>"}
    bob:   {role: observer, password: "pbkdf2_sha256$..."}
"""

from __future__ import annotations

import hashlib
import hmac
import os
import secrets
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from ssgmt_rt.config import ConfigError, read_yaml

OBSERVER, OPERATOR, ANONYMOUS = "observer", "operator", "anonymous"
ITERATIONS = 200_000


def hash_password(password: str, iterations: int = ITERATIONS) -> str:
    salt = secrets.token_bytes(16)
    h = hashlib.pbkdf2_hmac("sha256", password.encode(), salt, iterations)
    return f"pbkdf2_sha256${iterations}${salt.hex()}${h.hex()}"


def check_password(password: str, stored: str) -> bool:
    try:
        algo, it, salt, want = stored.split("$")
        if algo != "pbkdf2_sha256":
            return False
        got = hashlib.pbkdf2_hmac("sha256", password.encode(), bytes.fromhex(salt), int(it))
    except (ValueError, TypeError):
        return False
    return hmac.compare_digest(got.hex(), want)


def load_users(path: Path) -> dict[str, dict]:
    data = read_yaml(path) if path.exists() else {}
    for name, entry in data.items():
        if (
            not isinstance(entry, dict)
            or entry.get("role") not in (OBSERVER, OPERATOR)
            or not isinstance(entry.get("password"), str)
        ):
            raise ConfigError(f"{path}: {name}", "must be {role: observer|operator, password: HASH}")
    return data


def add_user(path: Path, name: str, role: str, password: str) -> None:
    users = load_users(path)
    users[name] = {"role": role, "password": hash_password(password)}
    tmp = path.with_name(path.name + ".tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as fh:
        yaml.safe_dump(users, fh, sort_keys=True)
    os.replace(tmp, path)


@dataclass(frozen=True)
class Identity:
    role: str  # observer | operator | anonymous
    name: str


def make_user_manager(
    users: dict[str, dict], certificates: dict[str, tuple[str, bytes]], allow_anonymous: bool
):
    """An asyncua user manager: password users, certificate users (DER bytes), anonymous."""
    from asyncua.crypto.permission_rules import User, UserRole

    class RoleUser(User):
        pass

    def user(role: str, name: str):
        u = RoleUser(role=UserRole.User if role != ANONYMOUS else UserRole.Anonymous, name=name)
        u.ssgmt_role = role  # what the ruleset and the methods act on
        return u

    class Manager:
        def get_user(
            self,
            iserver: Any,
            username: str | None = None,
            password: str | None = None,
            certificate: Any = None,
        ):
            if username is not None:
                entry = users.get(username)
                if entry is None or not check_password(password or "", entry["password"]):
                    return None
                return user(entry["role"], username)
            # asyncua passes the channel's peer certificate (the client application's) for every
            # token, the user certificate for an X509 token: a listed one is that user
            if certificate is not None:
                der = certificate if isinstance(certificate, bytes) else _der(certificate)
                for name, (role, want) in certificates.items():
                    if hmac.compare_digest(der, want):
                        return user(role, name)
            return user(ANONYMOUS, "anonymous") if allow_anonymous else None

    return Manager()


def _der(certificate: Any) -> bytes:
    from cryptography.hazmat.primitives.serialization import Encoding

    return certificate.public_bytes(Encoding.DER)


def role_of(user: Any) -> str:
    return getattr(user, "ssgmt_role", ANONYMOUS)
