"""Python client of the daemon (what the CLI and the tests use).

:class:`Client` sends commands over a DEALER socket (optionally CurveZMQ) and raises
:class:`DaemonError` or :class:`DaemonUnavailable`; :class:`Subscription` iterates decoded
telemetry and counts gaps. Usage and the wire format: docs/PROTOCOL.md ("Example (Python)").
"""

from __future__ import annotations

import itertools
import os
from pathlib import Path
from typing import Any, Iterable, Mapping

import zmq

from ssgmt_rt.service.protocol import PROTOCOL_VERSION, TOPICS, decode_frame, encode_request, unpackb


class DaemonError(Exception):
    """The daemon answered with an error."""

    def __init__(self, code: str, message: str):
        self.code = code
        self.message = message
        super().__init__(f"{code}: {message}")


class DaemonUnavailable(Exception):
    """No daemon answered."""


class Subscription:
    def __init__(self, ctx: zmq.Context, endpoint: str, topics: Iterable[str], hwm: int, curve: Any = None):
        self.sock = ctx.socket(zmq.SUB)
        self.sock.setsockopt(zmq.RCVHWM, hwm)
        self.sock.setsockopt(zmq.LINGER, 0)
        if curve is not None:
            from ssgmt_rt.service.security import make_curve_client

            make_curve_client(self.sock, curve)
        self.sock.connect(endpoint)
        self.topics = list(topics)
        for t in self.topics:
            if t not in TOPICS:
                raise ValueError(f"unknown topic {t!r} (topics: {', '.join(TOPICS)})")
            self.sock.setsockopt(zmq.SUBSCRIBE, t.encode())
        self.last_seq: dict[str, int] = {}
        self.gaps = 0  # discontinuities in any topic's sequence numbers
        self.lost = 0  # messages missing across those gaps
        self.next_tick: int | None = None
        self.lost_ticks = 0  # ticks missing between consecutive state frames
        self.received = 0

    def _account(self, msg: dict) -> None:
        topic, seq = msg.get("topic"), msg.get("seq")
        last = self.last_seq.get(topic)
        if last is not None and seq != last + 1:
            self.gaps += 1
            self.lost += max(0, seq - last - 1)
        self.last_seq[topic] = seq
        if topic == "state":
            tick0, n = msg["tick0"], msg["n"]
            if self.next_tick is not None and tick0 != self.next_tick:
                self.lost_ticks += max(0, tick0 - self.next_tick)
            self.next_tick = tick0 + n
        self.received += 1

    def next(self, timeout_s: float | None = None) -> dict | None:
        if timeout_s is not None and not self.sock.poll(int(timeout_s * 1000)):
            return None
        msg = decode_frame(self.sock.recv_multipart())
        self._account(msg)
        return msg

    def __iter__(self):
        return self

    def __next__(self) -> dict:
        return self.next()

    def close(self) -> None:
        self.sock.close(0)

    def __enter__(self) -> "Subscription":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class Client:
    def __init__(
        self,
        command_endpoint: str,
        telemetry_endpoint: str | None = None,
        *,
        timeout_s: float = 5.0,
        context: zmq.Context | None = None,
        curve: Any = None,
    ):
        self.command_endpoint = command_endpoint
        self.telemetry_endpoint = telemetry_endpoint
        self.timeout_s = timeout_s
        self.curve = curve
        self._own_ctx = context is None
        self.ctx = context or zmq.Context()
        self.sock = self.ctx.socket(zmq.DEALER)
        self.sock.setsockopt(zmq.LINGER, 0)
        if curve is not None and command_endpoint.startswith("tcp://"):  # CURVE on TCP only
            from ssgmt_rt.service.security import make_curve_client

            make_curve_client(self.sock, curve)
        self.sock.connect(command_endpoint)
        self._ids = itertools.count(1)

    @classmethod
    def from_config(
        cls,
        config: Mapping[str, Any],
        base_dir: str | os.PathLike | None = None,
        key_file: str | None = None,
        **kw,
    ) -> "Client":
        """The endpoints of the config's ``daemon:`` section; for a TCP endpoint the CurveZMQ keys
        of ``key_file`` (else ``security.client_key``), relative paths from ``base_dir``."""
        from ssgmt_rt.config import load_section
        from ssgmt_rt.service.settings import DaemonConfig, endpoints
        from ssgmt_rt.service.security import SecurityConfig, any_tcp

        cmd, tel = endpoints(load_section(DaemonConfig, config.get("daemon"), "daemon"))
        sec = load_section(SecurityConfig, config.get("security"), "security")
        curve = kw.pop("curve", None)
        if curve is None and (key_file or any_tcp([cmd, tel])):
            curve = sec.client_keys(base_dir, key_file)  # None: no key configured (insecure TCP)
        return cls(cmd, tel, curve=curve, **kw)

    def _check_endpoint(self) -> None:
        ep = self.command_endpoint
        if ep.startswith("ipc://") and not Path(ep[len("ipc://") :]).exists():
            raise DaemonUnavailable(
                f"no daemon at {ep} (socket file missing: start it with `ssgmt run` or the ssgmt-rt service)"
            )

    def call(self, cmd: str, timeout_s: float | None = None, **args) -> Any:
        """Send ``cmd`` with ``args``; the result, or DaemonError / DaemonUnavailable."""
        self._check_endpoint()
        rid = next(self._ids)
        timeout_s = self.timeout_s if timeout_s is None else timeout_s
        self._send([b"", encode_request(cmd, args, rid)], cmd, timeout_s)
        return self._wait(rid, cmd, timeout_s)

    def _send(self, frames: list[bytes], what: str, timeout_s: float) -> None:
        # a DEALER with no connected peer (the daemon gone, or a CURVE handshake it refused)
        # blocks in send: wait at most timeout_s
        self.sock.setsockopt(zmq.SNDTIMEO, max(1, int(timeout_s * 1000)))
        try:
            self.sock.send_multipart(frames)
        except zmq.Again:
            hint = (
                "is the daemon running, and is this client's key allow-listed?"
                if self.curve is not None
                else "is the daemon running?"
            )
            raise DaemonUnavailable(
                f"cannot send {what!r} to {self.command_endpoint} within {timeout_s:g} s ({hint})"
            ) from None

    def call_raw(self, payload: bytes, timeout_s: float | None = None) -> dict:
        """Send an arbitrary payload frame (tests of malformed input); the decoded reply map."""
        self._check_endpoint()
        self._send([b"", payload], "payload", self.timeout_s if timeout_s is None else timeout_s)
        deadline_ms = int(1000 * (self.timeout_s if timeout_s is None else timeout_s))
        if not self.sock.poll(deadline_ms):
            raise DaemonUnavailable(f"no reply from {self.command_endpoint}")
        return unpackb(self.sock.recv_multipart()[-1])

    def _wait(self, rid: int, cmd: str, timeout_s: float) -> Any:
        import time

        deadline = time.monotonic() + timeout_s
        while True:
            left = deadline - time.monotonic()
            if left <= 0 or not self.sock.poll(max(1, int(left * 1000))):
                hint = (
                    "is the daemon running, and is this client's key allow-listed?"
                    if self.curve is not None
                    else "is the daemon running?"
                )
                raise DaemonUnavailable(
                    f"no reply to {cmd!r} from {self.command_endpoint} within {timeout_s:g} s ({hint})"
                )
            reply = unpackb(self.sock.recv_multipart()[-1])
            if isinstance(reply, dict) and reply.get("id") is None and reply.get("ok") is False:
                # the daemon could not read the id (e.g. a request above its size limit): the
                # error is this request's, the one in flight
                err = reply.get("error") or {}
                raise DaemonError(
                    str(err.get("code", "bad_request")), str(err.get("message", "request refused"))
                )
            if not isinstance(reply, dict) or reply.get("id") != rid:
                continue  # a late reply to an earlier, timed-out request
            if reply.get("v") != PROTOCOL_VERSION:
                raise DaemonError(
                    "bad_request", f"daemon speaks protocol {reply.get('v')}, this client {PROTOCOL_VERSION}"
                )
            if reply.get("ok"):
                return reply.get("result")
            err = reply.get("error") or {}
            raise DaemonError(err.get("code", "internal"), err.get("message", "unknown error"))

    # -- shortcuts ------------------------------------------------------------------------------------
    def ping(self) -> dict:
        return self.call("ping")

    def status(self) -> dict:
        return self.call("status")

    def arm(self):
        return self.call("arm")

    def disarm(self):
        return self.call("disarm")

    def reset(self):
        return self.call("reset")

    def setpoint(self, um: float):
        return self.call("setpoint", um=um)

    def track(self, trajectory: Mapping[str, Any], label: str | None = None):
        args: dict[str, Any] = {"trajectory": dict(trajectory)}
        if label:
            args["label"] = label
        return self.call("track", **args)

    def stop(self):
        return self.call("stop")

    def mode(self, name: str):
        return self.call("mode", name=name)

    def get_params(self) -> dict:
        return self.call("get_params")

    def set_params(self, **params):
        return self.call("set_params", params=params)

    def identify(self, **kw):
        return self.call("identify", **kw)

    def calibrate(self, **kw):
        return self.call("calibrate", **kw)

    def save_models(self, path: str | os.PathLike | None = None):
        """To ``path`` on the daemon's machine, or (None) the saved-models file it starts from."""
        return self.call("save_models", **({} if path is None else {"path": str(path)}))

    def load_models(self, path: str | os.PathLike):
        return self.call("load_models", path=str(path))

    def shutdown(self):
        return self.call("shutdown")

    # -- telemetry --------------------------------------------------------------------------------------
    def subscribe(self, topics: Iterable[str] = ("state",), hwm: int = 100_000) -> Subscription:
        if not self.telemetry_endpoint:
            raise DaemonUnavailable("no telemetry endpoint known to this client")
        curve = self.curve if self.telemetry_endpoint.startswith("tcp://") else None
        return Subscription(self.ctx, self.telemetry_endpoint, topics, hwm, curve)

    def close(self) -> None:
        self.sock.close(0)
        if self._own_ctx:
            self.ctx.destroy(0)  # also closes subscriptions made from this client

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
