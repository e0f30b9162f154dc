"""The files behind the daemon's IPC endpoints: the runtime directory (private, or a sticky shared
one), the socket files (checked before binding: libzmq would unlink whatever is at the path; mode
0600 or 0660) and the lock file that keeps one daemon per endpoint. The access policy that uses
them is ssgmt_rt.service.security."""

from __future__ import annotations

import fcntl
import logging
import os
import re
import socket
import stat
from pathlib import Path

import zmq

from ssgmt_rt.config import ConfigError

log = logging.getLogger("ssgmt_rt.service.security")

IPC_PATH_MAX = 107  # sockaddr_un.sun_path minus the terminating NUL (Linux)


def endpoint_scheme(endpoint: str) -> str:
    """``ipc``, ``tcp``, ``inproc`` … of ``endpoint`` ('' without one)."""
    return endpoint.split("://", 1)[0] if "://" in endpoint else ""


def prepare_runtime_dir(path: str | Path, key: str = "daemon.runtime_dir") -> Path:
    """The directory of an IPC socket. A missing one is created 0700. An existing one is never
    chmod'ed (it may be shared, e.g. the system's temporary directory): it is used as it is when
    it is ours and no one outside its group may write it, or when it is a sticky shared directory
    of ours or root's (mode 1777: others cannot remove or replace our files; the socket files are
    then 0600); it is refused when others may write it without the sticky bit, or when it is
    another user's. Who may connect is decided by the socket file's mode (:func:`ipc_socket_mode`)."""
    d = Path(path)
    try:
        d.parent.mkdir(parents=True, exist_ok=True)
        d.mkdir(mode=0o700)
        os.chmod(d, 0o700)  # ours: exactly 0700 whatever the umask
    except FileExistsError:
        pass
    except OSError as exc:
        raise ConfigError(key, f"{d}: cannot create: {exc.strerror or exc}") from None
    try:
        st = os.lstat(d)
    except OSError as exc:
        raise ConfigError(key, f"{d}: cannot read: {exc.strerror or exc}") from None
    if not stat.S_ISDIR(st.st_mode):
        raise ConfigError(key, f"{d}: not a directory")
    mode = stat.S_IMODE(st.st_mode)
    if mode & 0o002:
        if not mode & stat.S_ISVTX:
            raise ConfigError(
                key,
                f"{d}: mode {mode:04o} lets other users replace the sockets "
                f"(world-writable without the sticky bit); use a directory only "
                f"this user can write (left unchanged)",
            )
        if st.st_uid not in (0, os.geteuid()):
            raise ConfigError(
                key,
                f"{d}: a shared directory (mode {mode:04o}) owned by uid "
                f"{st.st_uid}, who could replace the sockets; use one of this "
                f"user's (left unchanged)",
            )
        log.info(
            "%s: a shared directory (mode %04o): the socket files are 0600, the directory is left as it is",
            d,
            mode,
        )
    elif st.st_uid != os.geteuid():
        raise ConfigError(key, f"{d}: owned by uid {st.st_uid}, not by this user ({os.geteuid()})")
    return d


def ipc_socket_mode(directory: str | Path) -> int:
    """0660 if ``directory`` lets its group in (search permission) and is not a shared (world-
    writable) directory, else 0600."""
    mode = os.stat(directory).st_mode
    return 0o660 if mode & stat.S_IXGRP and not mode & 0o002 else 0o600


def check_ipc_target(path: str | Path, key: str) -> None:
    """Refuse to bind where libzmq would delete something that is not a stale socket: an existing
    file of any other kind (libzmq unlinks whatever is at the path), or a socket someone listens on."""
    p = Path(path)
    try:
        st = os.lstat(p)
    except FileNotFoundError:
        return
    except OSError as exc:
        raise ConfigError(key, f"{p}: cannot read: {exc.strerror or exc}") from None
    if not stat.S_ISSOCK(st.st_mode):
        kind = (
            "a directory"
            if stat.S_ISDIR(st.st_mode)
            else "a symbolic link"
            if stat.S_ISLNK(st.st_mode)
            else "a regular file"
            if stat.S_ISREG(st.st_mode)
            else "not a socket"
        )
        raise ConfigError(
            key, f"ipc://{p}: {p} exists and is {kind}; refusing to replace it (choose another path)"
        )
    probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        probe.settimeout(1.0)
        probe.connect(str(p))
    except ConnectionRefusedError:
        return  # a stale socket (its daemon is gone): replaced
    except OSError as exc:
        raise ConfigError(
            key,
            f"ipc://{p}: an existing socket that cannot be probed "
            f"({exc.strerror or exc}); refusing to replace it",
        ) from None
    finally:
        probe.close()
    raise ConfigError(key, f"ipc://{p}: another process is listening on this socket; refusing to replace it")


def file_identity(path: str | Path) -> tuple[int, int] | None:
    """(device, inode) of ``path`` itself (not following a link), None if it is missing."""
    try:
        st = os.lstat(path)
    except OSError:
        return None
    return st.st_dev, st.st_ino


def remove_if_same(path: str | Path, identity: tuple[int, int] | None) -> bool:
    """Unlink ``path`` only if it is still the file recorded as ``identity`` (the one we made)."""
    if identity is None or file_identity(path) != identity:
        return False
    try:
        os.unlink(path)
    except OSError:
        return False
    return True


def bind_ipc(sock: zmq.Socket, endpoint: str, key: str = "daemon.command_endpoint") -> Path:
    """Bind ``ipc://PATH`` (:func:`prepare_runtime_dir`, :func:`check_ipc_target`); the socket file
    0600, or 0660 where the directory lets its group in (:func:`ipc_socket_mode`)."""
    path = Path(endpoint[len("ipc://") :])
    prepare_runtime_dir(path.parent, key)
    check_ipc_target(path, key)
    sock.bind(endpoint)
    os.chmod(path, ipc_socket_mode(path.parent))
    return path


# --------------------------------------------------------------------------------------------------
# One daemon per endpoint: an exclusive lock held for the daemon's life
# --------------------------------------------------------------------------------------------------

_LOCK_CONTENT_RE = re.compile(rb"^[0-9]{0,10}\n?$")


def lock_path(endpoint: str, runtime: str | Path) -> Path | None:
    """The lock file of an endpoint: ``<socket>.lock`` beside an IPC socket (wherever it is);
    ``<runtime dir>/tcp-HOST-PORT.lock`` for TCP; None for inproc (private to the process)."""
    scheme = endpoint_scheme(endpoint)
    if scheme == "ipc":
        return Path(endpoint[len("ipc://") :] + ".lock")
    if scheme == "tcp":
        name = re.sub(r"[^A-Za-z0-9_.-]", "_", endpoint[len("tcp://") :])
        return Path(runtime) / f"tcp-{name}.lock"
    return None


class EndpointLock:
    """``flock(LOCK_EX)`` on a lock file, held until :meth:`release`; the file holds the pid.

    Refused (ConfigError naming ``key``, the lock file and the holder's pid) when another process
    holds it. The holder unlinks the file on release while still holding it, so a taker checks
    that the file it locked is still the one at the path (else it retries)."""

    def __init__(self, path: str | Path, key: str, what: str):
        self.path = Path(path)
        self.key = key
        self.what = what
        self.fd: int | None = None

    def acquire(self) -> "EndpointLock":
        for _ in range(10):
            try:
                fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_CLOEXEC, 0o644)
            except OSError as exc:
                raise ConfigError(
                    self.key, f"{self.path}: cannot open the lock file: {exc.strerror or exc}"
                ) from None
            try:
                st = os.fstat(fd)
                head = os.pread(fd, 64, 0)
                if (
                    not stat.S_ISREG(st.st_mode)
                    or st.st_uid != os.geteuid()
                    or not _LOCK_CONTENT_RE.match(head)
                ):
                    raise ConfigError(
                        self.key,
                        f"{self.path}: exists and is not a lock file of "
                        f"this daemon; refusing to use it (remove it if "
                        f"it is stale)",
                    )
                try:
                    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                except BlockingIOError:
                    pid = head.strip().decode() or None
                    raise ConfigError(
                        self.key,
                        f"another daemon{f' (pid {pid})' if pid else ''} "
                        f"holds the lock {self.path} on {self.what}: one "
                        f"daemon per configuration (stop it first)",
                    ) from None
                if file_identity(self.path) != (st.st_dev, st.st_ino):
                    os.close(fd)  # released and unlinked meanwhile: take the new one
                    continue
                os.ftruncate(fd, 0)
                os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
            except BaseException:
                try:
                    os.close(fd)
                except OSError:
                    pass
                raise
            self.fd = fd
            return self
        raise ConfigError(self.key, f"{self.path}: the lock file kept changing; not taken")

    def release(self) -> None:
        if self.fd is None:
            return
        try:
            st = os.fstat(self.fd)
            remove_if_same(self.path, (st.st_dev, st.st_ino))
        finally:
            os.close(self.fd)
            self.fd = None
