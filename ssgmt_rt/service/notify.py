"""sd_notify without a dependency: datagrams to $NOTIFY_SOCKET (systemd's notification protocol).

``Notifier()`` reads ``NOTIFY_SOCKET`` (a path, or ``@name`` for the abstract namespace) and the
watchdog settings ``WATCHDOG_USEC`` / ``WATCHDOG_PID``. Without ``NOTIFY_SOCKET`` every call is a
no-op, so the daemon runs the same in a terminal. Messages: ``ready(status)``, ``status(text)``,
``watchdog()``, ``stopping(status)``; ``send("KEY=value", ...)`` for anything else.

The watchdog ping must come from the loop's health, not from a timer that ticks regardless: the
daemon calls :meth:`Notifier.watchdog` only when the loop has advanced since the previous ping
(see ``ssgmt_rt.service.daemon``), so a stalled loop stops the pings and systemd restarts the service.
"""

from __future__ import annotations

import os
import socket


class Notifier:
    def __init__(self, environ: dict | None = None):
        env = os.environ if environ is None else environ
        self.address: str | bytes | None = None
        path = env.get("NOTIFY_SOCKET", "")
        if path:
            self.address = ("\0" + path[1:]) if path.startswith("@") else path
        usec = env.get("WATCHDOG_USEC", "")
        pid = env.get("WATCHDOG_PID", "")
        self.watchdog_s: float | None = None
        if usec.isdigit() and int(usec) > 0 and (not pid or pid == str(os.getpid())):
            self.watchdog_s = int(usec) / 1e6
        self._sock: socket.socket | None = None
        self.sent: list[str] = []  # what was sent (for status and tests)
        self.errors = 0

    @property
    def enabled(self) -> bool:
        return self.address is not None

    def send(self, *fields: str) -> bool:
        if self.address is None:
            return False
        msg = "\n".join(fields)
        try:
            if self._sock is None:
                self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
            self._sock.sendto(msg.encode(), self.address)
        except OSError:
            self.errors += 1
            return False
        self.sent.append(msg)
        if len(self.sent) > 100:
            del self.sent[:50]
        return True

    def ready(self, status: str = "") -> bool:
        return self.send("READY=1", *([f"STATUS={status}"] if status else []), f"MAINPID={os.getpid()}")

    def status(self, text: str) -> bool:
        return self.send(f"STATUS={text}")

    def watchdog(self) -> bool:
        return self.send("WATCHDOG=1")

    def stopping(self, status: str = "") -> bool:
        return self.send("STOPPING=1", *([f"STATUS={status}"] if status else []))

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None
