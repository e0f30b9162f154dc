"""Access control for the daemon's ZeroMQ sockets: private IPC by default, CurveZMQ with two roles
for TCP.

IPC sockets are protected by their runtime directory and file modes (:func:`prepare_runtime_dir`,
in ssgmt_rt.service.endpoint_files with the socket files and the endpoint lock);
TCP needs CurveZMQ, with client keys allow-listed as ``observer`` or ``operator`` and admitted by
the ZAP handler :class:`RoleAuthenticator`; :func:`check_endpoints` is the policy. The rules and
the key files: docs/PROTOCOL.md, "Access control"; the wiring: ``Daemon.start``
(ssgmt_rt/service/daemon.py).
"""

from __future__ import annotations

import logging
import os
import re
import stat
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import zmq
import zmq.auth
from zmq.auth.thread import ThreadAuthenticator
from zmq.utils import z85

from ssgmt_rt.config import ConfigError, bounds

# the endpoint files: re-exported, the daemon binds and locks through this module
from ssgmt_rt.service.endpoint_files import (  # noqa: F401
    IPC_PATH_MAX,
    EndpointLock,
    bind_ipc,
    check_ipc_target,
    file_identity,
    ipc_socket_mode,
    lock_path,
    prepare_runtime_dir,
    remove_if_same,
    endpoint_scheme as _scheme,
)

log = logging.getLogger("ssgmt_rt.service.security")

OBSERVER, OPERATOR, SERVER = "observer", "operator", "server"
ROLES = (OBSERVER, OPERATOR)
ROLE_DIRS = {OPERATOR: "operators", OBSERVER: "observers"}
#: what an observer may ask on the command socket (read-only)
OBSERVER_COMMANDS = frozenset({"ping", "status", "get_params"})
#: the error code of a refused command (listed in ssgmt_rt.service.protocol.ERROR_CODES)
FORBIDDEN = "forbidden"
FORBIDDEN_DOC = "the client's role does not allow this command (observers: ping, status, get_params)"

_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")


class AccessDenied(Exception):
    """A command refused for the client's role. ``code`` is :data:`FORBIDDEN`."""

    code = FORBIDDEN


def default_keys_dir() -> Path:
    """``$SSGMT_KEYS_DIR``, else ``$XDG_CONFIG_HOME/ssgmt-rt/keys``, else ``~/.config/ssgmt-rt/keys``."""
    env = os.environ.get("SSGMT_KEYS_DIR")
    if env:
        return Path(env).expanduser()
    base = os.environ.get("XDG_CONFIG_HOME") or str(Path.home() / ".config")
    return Path(base) / "ssgmt-rt" / "keys"


@dataclass(frozen=True)
class SecurityConfig:
    """The ``security:`` section."""

    keys_dir: str = field(
        default="",
        metadata=bounds(
            doc="key directory (layout in ssgmt_rt.service.security); '' = $SSGMT_KEYS_DIR or ~/.config/ssgmt-rt/keys"
        ),
    )
    insecure: bool = field(
        default=False,
        metadata=bounds(
            doc="allow TCP endpoints without CurveZMQ (anyone who reaches the port may command): "
            "a warning is logged and published"
        ),
    )
    client_key: str = field(
        default="",
        metadata=bounds(
            doc="clients (ssgmt status, arm, ...; ssgmt_rt.service.client): this client's key pair file "
            "(clients/NAME.key_secret of `ssgmt keys generate`) for TCP endpoints; --key overrides"
        ),
    )
    server_key: str = field(
        default="", metadata=bounds(doc="clients: the daemon's public key file; '' = server.key in keys_dir")
    )

    def keys_path(self, base_dir: str | Path | None = None) -> Path:
        if not self.keys_dir:
            return default_keys_dir()
        return self._resolve(self.keys_dir, base_dir)

    @staticmethod
    def _resolve(path: str, base_dir: str | Path | None) -> Path:
        p = Path(path).expanduser()
        return p if p.is_absolute() or base_dir is None else Path(base_dir) / p

    def client_keys(
        self, base_dir: str | Path | None = None, key_file: str | None = None
    ) -> "ClientKeys | None":
        """The client's CURVE keys (``key_file`` or ``client_key``), or None if neither is set."""
        f = key_file or self.client_key
        if not f:
            return None
        server = (
            self._resolve(self.server_key, base_dir)
            if self.server_key
            else self.keys_path(base_dir) / "server.key"
        )
        return load_client_keyfile(
            self._resolve(f, base_dir) if not key_file else Path(f).expanduser(), server
        )


# --------------------------------------------------------------------------------------------------
# Keys
# --------------------------------------------------------------------------------------------------


def _check_name(name: str) -> str:
    if not isinstance(name, str) or not _NAME_RE.match(name):
        raise ConfigError(
            "name",
            f"must be 1-64 characters of letters, digits, '_', '.', '-' "
            f"(starting with a letter or digit), got {name!r}",
        )
    return name


def _private_dir(path: Path) -> Path:
    path.mkdir(mode=0o700, parents=True, exist_ok=True)
    st = path.stat()
    if st.st_uid == os.geteuid() and st.st_mode & 0o077:
        os.chmod(path, 0o700)
    return path


def _check_secret_file(path: Path, key: str) -> None:
    """A secret key must be a regular file, ours, not readable by group or others."""
    try:
        st = path.stat()
    except OSError as exc:
        raise ConfigError(key, f"{path}: cannot read: {exc.strerror or exc}") from None
    if not stat.S_ISREG(st.st_mode):
        raise ConfigError(key, f"{path}: not a regular file")
    if st.st_size <= 1 << 16 and os.access(path, os.R_OK) and b"secret-key" not in path.read_bytes():
        raise ConfigError(key, f"{path}: no secret key in it (a public key? give the pair's NAME.key_secret)")
    if st.st_mode & 0o077:
        raise ConfigError(
            key,
            f"{path}: permissions {stat.S_IMODE(st.st_mode):04o} are too open "
            f"for a secret key (chmod 600 {path})",
        )


def _load_public(path: Path, key: str) -> bytes:
    try:
        public, _ = zmq.auth.load_certificate(path)
    except (OSError, ValueError) as exc:
        raise ConfigError(key, f"{path}: not a zmq certificate: {exc}") from None
    if len(public) != 40:
        raise ConfigError(key, f"{path}: the public key is not 40 Z85 characters")
    try:
        z85.decode(public)
    except Exception:
        raise ConfigError(key, f"{path}: the public key is not valid Z85") from None
    return public


@dataclass(frozen=True)
class KeySet:
    """The daemon's key pair and the allow-lists (Z85 public key → name) of both roles."""

    server_public: bytes
    server_secret: bytes
    operators: Mapping[bytes, str] = field(default_factory=dict)
    observers: Mapping[bytes, str] = field(default_factory=dict)

    def role_of(self, public_key: bytes | str) -> str | None:
        """``operator``, ``observer`` or None for a client's Z85 public key (operator wins)."""
        k = public_key.encode() if isinstance(public_key, str) else bytes(public_key)
        if k in self.operators:
            return OPERATOR
        if k in self.observers:
            return OBSERVER
        return None

    def name_of(self, public_key: bytes | str) -> str | None:
        k = public_key.encode() if isinstance(public_key, str) else bytes(public_key)
        return self.operators.get(k) or self.observers.get(k)


def load_keyset(keys_dir: str | Path, key: str = "security.keys_dir") -> KeySet:
    """The server pair and allow-lists from ``keys_dir`` (ConfigError naming the file on a problem)."""
    d = Path(keys_dir).expanduser()
    if not d.is_dir():
        raise ConfigError(key, f"{d}: no such key directory (make one: ssgmt keys generate server --dir {d})")
    secret_file = d / "server.key_secret"
    if not secret_file.exists():
        raise ConfigError(key, f"{secret_file}: no server key pair (ssgmt keys generate server --dir {d})")
    _check_secret_file(secret_file, key)
    try:
        public, secret = zmq.auth.load_certificate(secret_file)
    except (OSError, ValueError) as exc:
        raise ConfigError(key, f"{secret_file}: not a zmq certificate: {exc}") from None
    if not secret or len(secret) != 40:
        raise ConfigError(key, f"{secret_file}: no secret-key in the certificate")
    lists: dict[str, dict[bytes, str]] = {}
    for role, sub in ROLE_DIRS.items():
        entries: dict[bytes, str] = {}
        rd = d / sub
        if rd.is_dir():
            for f in sorted(rd.glob("*.key")):
                entries[_load_public(f, key)] = f.stem
        lists[role] = entries
    return KeySet(public, secret, lists[OPERATOR], lists[OBSERVER])


@dataclass(frozen=True)
class KeyEntry:
    role: str  # server | operator | observer | client
    name: str
    public_key: str  # Z85
    path: Path
    secret: bool  # the file holds a secret key
    problem: str = ""  # e.g. permissions too open


def list_keys(keys_dir: str | Path) -> list[KeyEntry]:
    """Every key file under ``keys_dir`` (see the layout), with any problem found."""
    d = Path(keys_dir).expanduser()
    out: list[KeyEntry] = []
    groups = [
        (SERVER, d, "server"),
        (OPERATOR, d / "operators", None),
        (OBSERVER, d / "observers", None),
        ("client", d / "clients", None),
    ]
    for role, folder, only in groups:
        if not folder.is_dir():
            continue
        for f in sorted(folder.iterdir()):
            if f.suffix not in (".key", ".key_secret") or (only and f.stem != only):
                continue
            problem = ""
            try:
                public, secret = zmq.auth.load_certificate(f)
            except (OSError, ValueError) as exc:
                out.append(KeyEntry(role, f.stem, "", f, False, f"unreadable: {exc}"))
                continue
            if secret is not None:
                try:
                    _check_secret_file(f, "")
                except ConfigError as exc:
                    problem = exc.reason
            out.append(KeyEntry(role, f.stem, public.decode(), f, secret is not None, problem))
    return out


@dataclass(frozen=True)
class GeneratedKey:
    name: str
    role: str
    public_file: Path
    secret_file: Path
    allow_file: Path | None  # the copy in operators/ or observers/ (None for the server)
    public_key: str


def _write_pair(folder: Path, name: str, metadata: dict, force: bool) -> tuple[Path, Path]:
    _private_dir(folder)
    pub, sec = folder / f"{name}.key", folder / f"{name}.key_secret"
    if not force:
        for p in (pub, sec):
            if p.exists():
                raise ConfigError("name", f"{p} exists (use --force to replace it)")
    old = os.umask(0o077)  # the secret is never readable by others, not even briefly
    try:
        pub_s, sec_s = zmq.auth.create_certificates(folder, name, metadata=metadata)
    finally:
        os.umask(old)
    os.chmod(sec_s, 0o600)
    os.chmod(pub_s, 0o644)
    return Path(pub_s), Path(sec_s)


def allow_key(
    public_file: str | Path, role: str, keys_dir: str | Path, name: str | None = None, force: bool = False
) -> Path:
    """Put a client's public key (a zmq certificate made anywhere) on ``role``'s allow-list."""
    if role not in ROLES:
        raise ConfigError("role", f"must be one of {', '.join(ROLES)}, got {role!r}")
    src = Path(public_file).expanduser()
    _load_public(src, "file")
    name = _check_name(name or src.name.split(".")[0])
    folder = _private_dir(Path(keys_dir).expanduser()) / ROLE_DIRS[role]
    folder.mkdir(mode=0o755, exist_ok=True)
    dst = folder / f"{name}.key"
    if dst.exists() and not force:
        raise ConfigError("name", f"{dst} exists (use --force to replace it)")
    public, _ = zmq.auth.load_certificate(src)
    other = folder.parent / ROLE_DIRS[OBSERVER if role == OPERATOR else OPERATOR] / f"{name}.key"
    if other.exists():
        raise ConfigError("name", f"{name!r} is already allow-listed as another role: {other}")
    tmp = dst.with_suffix(".key.tmp")
    tmp.write_text(
        "# ZeroMQ CURVE public certificate (allow-list entry, role "
        f"{role})\nmetadata\n    name = {name}\n    role = {role}\ncurve\n"
        f'    public-key = "{public.decode()}"\n'
    )
    os.chmod(tmp, 0o644)
    os.replace(tmp, dst)
    return dst


def generate_keys(name: str, keys_dir: str | Path, role: str = OBSERVER, force: bool = False) -> GeneratedKey:
    """A new CURVE key pair. ``role`` ``server``: the daemon's pair (``server.key[_secret]``);
    ``observer``/``operator``: a client pair in ``clients/`` and its public key on that role's
    allow-list."""
    d = _private_dir(Path(keys_dir).expanduser())
    if role == SERVER:
        if name != "server":
            raise ConfigError("name", f"the server's key pair is named 'server', got {name!r}")
        pub, sec = _write_pair(d, "server", {"role": SERVER}, force)
        return GeneratedKey("server", SERVER, pub, sec, None, zmq.auth.load_certificate(pub)[0].decode())
    if role not in ROLES:
        raise ConfigError("role", f"must be one of {', '.join((SERVER,) + ROLES)}, got {role!r}")
    _check_name(name)
    if name == "server":
        raise ConfigError("name", "'server' is the daemon's key pair (use --role server)")
    pub, sec = _write_pair(d / "clients", name, {"name": name, "role": role}, force)
    allow = allow_key(pub, role, d, name, force=force)
    return GeneratedKey(name, role, pub, sec, allow, zmq.auth.load_certificate(pub)[0].decode())


@dataclass(frozen=True)
class ClientKeys:
    public: bytes
    secret: bytes
    server_public: bytes


def load_client_keys(keys_dir: str | Path, name: str) -> ClientKeys:
    """A client's pair (``clients/NAME.key_secret``) and the server's public key (``server.key``)."""
    d = Path(keys_dir).expanduser()
    sec = d / "clients" / f"{_check_name(name)}.key_secret"
    _check_secret_file(sec, "client key")
    public, secret = zmq.auth.load_certificate(sec)
    if not secret:
        raise ConfigError("client key", f"{sec}: no secret-key in the certificate")
    server_pub = _load_public(d / "server.key", "server key")
    return ClientKeys(public, secret, server_pub)


def load_client_keyfile(secret_file: str | Path, server_public_file: str | Path) -> ClientKeys:
    """A client's pair from its secret certificate file and the daemon's public key file."""
    sec = Path(secret_file).expanduser()
    _check_secret_file(sec, "security.client_key")
    try:
        public, secret = zmq.auth.load_certificate(sec)
    except (OSError, ValueError) as exc:
        raise ConfigError("security.client_key", f"{sec}: not a zmq certificate: {exc}") from None
    if not secret:
        raise ConfigError(
            "security.client_key", f"{sec}: no secret-key in the certificate (give the NAME.key_secret file)"
        )
    server_pub = _load_public(Path(server_public_file).expanduser(), "security.server_key")
    return ClientKeys(public, secret, server_pub)


# --------------------------------------------------------------------------------------------------
# Sockets
# --------------------------------------------------------------------------------------------------


class RoleAuthenticator(ThreadAuthenticator):
    """ZAP handler: admits only allow-listed CURVE keys; User-Id = ``"<role>:<name>"``.

    ``RoleAuthenticator(ctx, keys).start()`` before binding the CURVE sockets (without a ZAP
    handler libzmq admits any client key); ``stop()`` after closing them.
    """

    def __init__(self, context: zmq.Context, keys: KeySet):
        super().__init__(context, log=logging.getLogger("ssgmt_rt.service.security.zap"))
        self.keys = keys
        self.denied = 0
        self.admitted = 0
        self._denied_keys: set[bytes] = set()  # logged once each (a client retries every 100 ms)

    def start(self) -> "RoleAuthenticator":
        super().start()
        self.configure_curve_callback("*", self)
        return self

    # the credentials provider's callback (domain, Z85 key) → allowed
    def callback(self, domain: str, key: bytes) -> bool:
        ok = self.keys.role_of(key) is not None
        if ok:
            self.admitted += 1
        else:
            self.denied += 1
            if key not in self._denied_keys and len(self._denied_keys) < 1000:
                self._denied_keys.add(bytes(key))
                log.warning(
                    "refused a CURVE client with an unknown key %s (logged once per key)",
                    key.decode(errors="replace"),
                )
        return ok

    def curve_user_id(self, client_public_key: bytes) -> str:
        k = z85.encode(client_public_key)
        return f"{self.keys.role_of(k)}:{self.keys.name_of(k)}"


def make_curve_server(sock: zmq.Socket, keys: KeySet) -> None:
    """Make ``sock`` a CURVE server with the daemon's pair (before bind)."""
    sock.curve_server = True
    sock.curve_secretkey = keys.server_secret
    sock.curve_publickey = keys.server_public


def make_curve_client(sock: zmq.Socket, client: ClientKeys) -> None:
    """Make ``sock`` a CURVE client of the daemon (before connect)."""
    sock.curve_serverkey = client.server_public
    sock.curve_publickey = client.public
    sock.curve_secretkey = client.secret


def message_role(frames: Sequence[Any], curve: bool) -> str | None:
    """The role of the client that sent ``frames`` (``recv_multipart(copy=False)``).

    ``curve`` False (IPC, inproc): ``operator`` — access was decided by the socket file's
    permissions. ``curve`` True: the role from the ZAP User-Id; None if it is missing or unknown.
    """
    if not curve:
        return OPERATOR
    if not frames:
        return None
    frame = frames[-1]
    get = getattr(frame, "get", None)
    if get is None:
        return None  # received with copy=True: no metadata: refuse
    try:
        user = get("User-Id")
    except zmq.ZMQError:
        return None
    if isinstance(user, bytes):
        user = user.decode(errors="replace")
    role = str(user).split(":", 1)[0]
    return role if role in ROLES else None


def message_user(frames: Sequence[Any]) -> str | None:
    """The ZAP User-Id (``role:name``) of a CURVE message, for logs; None without one."""
    try:
        user = frames[-1].get("User-Id")
    except (AttributeError, IndexError, zmq.ZMQError):
        return None
    return user.decode(errors="replace") if isinstance(user, bytes) else user


def authorize(role: str | None, command: str, who: str | None = None) -> None:
    """Raise :class:`AccessDenied` unless ``role`` may send ``command``."""
    if role == OPERATOR:
        return
    if role == OBSERVER:
        if command in OBSERVER_COMMANDS:
            return
        raise AccessDenied(
            f"{command}: needs the operator role; this client ({who or 'observer'}) "
            f"is an observer (allowed: {', '.join(sorted(OBSERVER_COMMANDS))})"
        )
    raise AccessDenied(f"{command}: the client has no role (unknown key)")


# --------------------------------------------------------------------------------------------------
# Endpoints
# --------------------------------------------------------------------------------------------------


def any_tcp(endpoints: Iterable[str] | Mapping[str, str]) -> bool:
    eps = endpoints.values() if isinstance(endpoints, Mapping) else endpoints
    return any(_scheme(e) == "tcp" for e in eps)


def check_endpoints(
    endpoints: Mapping[str, str] | Sequence[str], keys: KeySet | None, insecure: bool = False
) -> list[str]:
    """The access policy. ``endpoints``: config key → endpoint (or a list). Returns warnings.

    IPC and inproc are fine (IPC paths must fit a Unix socket address). TCP needs ``keys`` (the
    server pair); without them it is refused (ConfigError naming the key) unless ``insecure`` —
    then allowed with a warning (also logged). TCP with keys but an empty allow-list is a warning:
    nobody can connect. Any other transport is refused.
    """
    items = (
        list(endpoints.items())
        if isinstance(endpoints, Mapping)
        else [(f"endpoints[{i}]", e) for i, e in enumerate(endpoints)]
    )
    warnings: list[str] = []
    for key, ep in items:
        if not isinstance(ep, str):
            raise ConfigError(key, f"must be an endpoint string, got {type(ep).__name__} {ep!r}")
        scheme = _scheme(ep)
        if scheme == "ipc":
            path = ep[len("ipc://") :]
            if not path or path.startswith("@"):
                raise ConfigError(
                    key, f"{ep}: needs a filesystem path (abstract sockets have no permissions)"
                )
            if len(os.fsencode(path)) > IPC_PATH_MAX:
                raise ConfigError(
                    key,
                    f"{ep}: the path is {len(os.fsencode(path))} bytes, more than "
                    f"a Unix socket allows ({IPC_PATH_MAX}); use a shorter runtime_dir",
                )
        elif scheme == "inproc":
            pass
        elif scheme == "tcp":
            if keys is None:
                if not insecure:
                    raise ConfigError(
                        key,
                        f"{ep}: TCP needs CurveZMQ keys (security.keys_dir with a "
                        f"server pair: ssgmt keys generate server), or "
                        f"security.insecure: true to listen without them",
                    )
                w = (
                    f"{key}: {ep} listens WITHOUT CurveZMQ (security.insecure: true): anyone who "
                    f"can reach the port can read telemetry and command the tool"
                )
                log.warning(w)
                warnings.append(w)
            elif not keys.operators and not keys.observers:
                w = f"{key}: {ep}: no client keys are allow-listed: no one can connect"
                log.warning(w)
                warnings.append(w)
        else:
            raise ConfigError(key, f"{ep}: must be an ipc://, tcp:// or inproc:// endpoint")
    return warnings


def command_role_source(endpoint: str, keys: KeySet | None) -> str:
    """How requests on the command socket at ``endpoint`` get their role (docs/PROTOCOL.md, "Roles
    per socket"): ``curve`` — a TCP socket with the server keys, the role of the client's allow-
    listed key; ``local`` — IPC or inproc, whose access control is the socket file's permissions
    (or the process), operator; ``insecure`` — plain TCP (security.insecure), operator."""
    scheme = _scheme(endpoint)
    if scheme == "tcp":
        return "curve" if keys is not None else "insecure"
    return "local"


def secure_bind(
    sock: zmq.Socket,
    endpoint: str,
    keys: KeySet | None,
    *,
    insecure: bool = False,
    key: str = "daemon.command_endpoint",
) -> None:
    """Bind by the policy: IPC private (:func:`bind_ipc`); TCP as a CURVE server with ``keys``
    (a RoleAuthenticator must already run on the socket's context), or plain if ``insecure``."""
    scheme = _scheme(endpoint)
    if scheme == "ipc":
        bind_ipc(sock, endpoint, key)
        return
    if scheme == "tcp":
        if keys is not None:
            make_curve_server(sock, keys)
        elif not insecure:
            raise ConfigError(key, f"{endpoint}: TCP needs CurveZMQ keys or security.insecure: true")
    sock.bind(endpoint)
