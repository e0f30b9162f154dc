#!/usr/bin/env python3
"""A longer fuzz run of the daemon's command protocol than the test suite's (tests/system/test_bad_input.py).

    python scripts/fuzz_protocol.py                       # 20000 frames against a daemon it starts
    python scripts/fuzz_protocol.py --examples 200000 --seed 3
    python scripts/fuzz_protocol.py --config my.yaml      # against a daemon already running there

The frames come from ssgmt_rt/testing/protocol_strategies.py (raw bytes, msgpack of anything, request-shaped
maps, known commands with wrong, unknown or non-finite arguments; valid requests that would act —
arm, shutdown, debug_* and real mode names — are left out so that the daemon stays idle). Each
frame must get exactly one well-formed reply with a documented error code (never ``internal``)
and its id echoed. At the end the daemon must be idle, unfaulted, its loop ticking, no telemetry
tick dropped. Prints the count per reply code and exits 1 on the first violation (with the frame).

Then the cost cases (``--no-cost`` skips them): frames over the size limit, requests with too
many values or nested too deep, envelopes with too many or too large frames, a multisine with too
many terms, too many samples, experiments too long, calibrate at absurd frequencies, load_models
of a device and of a FIFO. Each must be refused with a documented code (or, for frames far over
the size limit, the peer dropped), while ``status`` from another socket is answered within 0.5 s.

The daemon it starts is the tests' one: the simulated rig with the stand-in PI controller
(ssgmt_rt/testing/standins.py), ``daemon.allow_debug`` on, in a temporary directory.
"""

from __future__ import annotations

import argparse
import collections
import os
import sys
import tempfile
import time
from pathlib import Path

import msgpack
import numpy as np
import zmq
from hypothesis import HealthCheck, given, seed as hyp_seed, settings

from ssgmt_rt.config import read_yaml
from ssgmt_rt.service.client import Client
from ssgmt_rt.service.protocol import MAX_REQUEST_DEPTH, MAX_REQUEST_ITEMS
from ssgmt_rt.service.security import make_curve_client
from ssgmt_rt.service.settings import DaemonConfig
from ssgmt_rt.testing.daemon import Running
from ssgmt_rt.testing.protocol_strategies import check_reply, frames


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--examples", type=int, default=20000, help="frames to send (default 20000)")
    ap.add_argument("--seed", type=int, default=0, help="hypothesis seed")
    ap.add_argument(
        "--config", default=None, help="talk to the daemon of this configuration instead of starting one"
    )
    ap.add_argument("--no-cost", action="store_true", help="skip the cost cases")
    args = ap.parse_args(argv)

    d, client, ctx, sock = _connect(args.config)
    codes: collections.Counter = collections.Counter()
    st0 = client.status()
    t0 = time.monotonic()

    @hyp_seed(args.seed)
    @settings(
        max_examples=args.examples, deadline=None, database=None, suppress_health_check=list(HealthCheck)
    )
    @given(payload=frames)
    def fuzz(payload):
        sock.send_multipart([b"", payload])
        if not sock.poll(10_000):
            raise AssertionError(f"no reply within 10 s to {payload!r}")
        reply = msgpack.unpackb(sock.recv_multipart()[-1], raw=False, strict_map_key=False)
        if sock.poll(0):
            raise AssertionError(f"more than one reply to {payload!r}")
        try:
            check_reply(payload, reply)
        except AssertionError as exc:
            raise AssertionError(f"frame {payload!r} → reply {reply!r}: {exc}") from None
        codes["ok" if reply["ok"] else reply["error"]["code"]] += 1

    rc = 0
    try:
        fuzz()
    except AssertionError as exc:
        print(f"VIOLATION: {exc}", file=sys.stderr)
        rc = 1
    elapsed = time.monotonic() - t0
    if rc == 0 and not args.no_cost:
        try:
            cost_cases(client, sock, codes, max_bytes=_daemon_key(args.config, "max_request_bytes"))
        except AssertionError as exc:
            print(f"VIOLATION: {exc}", file=sys.stderr)
            rc = 1
    time.sleep(0.2)
    st = client.status()
    n = sum(codes.values())
    print(f"{n} frames in {elapsed:.1f} s ({n / max(elapsed, 1e-9):.0f}/s), seed {args.seed}")
    for code, k in codes.most_common():
        print(f"  {code:<16} {k}")
    healthy = _report_health(st0, st)
    sock.close()
    ctx.term()
    if d is not None:
        code = d.stop()
        print(f"daemon stopped (SIGTERM), exit status {code}")
        rc = rc or (code != 0)
    return rc if healthy else 1


def _connect(config: str | None):
    """The daemon of ``config``, else one started like the tests' (ssgmt_rt.testing.daemon), and a
    DEALER socket on its command endpoint: (the started daemon or None, client, context, socket)."""
    d = None
    if config:
        client = Client.from_config(read_yaml(config), base_dir=Path(config).resolve().parent)
    else:
        tmp = Path(tempfile.mkdtemp(prefix="ssgmt-fuzz-"))
        print(f"starting a daemon in {tmp}", file=sys.stderr)
        d = Running(tmp)
        client = d.client
    ctx = zmq.Context()
    sock = ctx.socket(zmq.DEALER)
    sock.linger = 0
    if client.curve is not None:
        make_curve_client(sock, client.curve)
    sock.connect(client.command_endpoint)
    return d, client, ctx, sock


def _report_health(st0: dict, st: dict) -> bool:
    """Prints the daemon's state after the run against ``st0`` before it; True if undisturbed."""
    healthy = (
        st["state"] == st0["state"]
        and st["fault"] is None
        and st["loop"]["running"]
        and st["loop"]["ticks"] > st0["loop"]["ticks"]
        and st["telemetry"]["ticks_dropped"] == st0["telemetry"]["ticks_dropped"]
    )
    print(
        f"daemon after: state {st['state']}, fault {st['fault']}, loop ticks "
        f"+{st['loop']['ticks'] - st0['loop']['ticks']}, overruns "
        f"+{st['loop']['overruns'] - st0['loop']['overruns']}, telemetry ticks dropped "
        f"+{st['telemetry']['ticks_dropped'] - st0['telemetry']['ticks_dropped']}, requests "
        f"+{st['daemon']['requests'] - st0['daemon']['requests']}: {'OK' if healthy else 'DISTURBED'}"
    )
    return healthy


def _daemon_key(config: str | None, key: str):
    if config:
        value = (read_yaml(config).get("daemon") or {}).get(key)
        if value is not None:
            return value
    return getattr(DaemonConfig(), key)


def _cost_payloads(max_bytes: int) -> list[tuple[str, list[bytes], bool]]:
    """(name, frames after the delimiter-less envelope, a reply expected)."""

    def req(cmd, **a):
        return msgpack.packb({"v": 1, "id": 99, "cmd": cmd, "args": a}, use_bin_type=True)

    deep = 0.0
    for _ in range(MAX_REQUEST_DEPTH + 5):
        deep = [deep]
    fifo = os.path.join(tempfile.mkdtemp(prefix="ssgmt-fuzz-"), "models.fifo")
    os.mkfifo(fifo)
    n = 3000
    t = (np.arange(200_001) * 1e-3).astype("<f8").tobytes()
    return [
        ("a frame over the size limit", [b"", req("ping", pad="x" * (max_bytes + 1))], True),
        ("a frame far over it", [b"", b"\x00" * (4 * max_bytes + 1)], False),
        ("too many values", [b"", req("setpoint", um=[40.0] * (MAX_REQUEST_ITEMS + 1))], True),
        ("nested too deep", [b"", req("set_params", params={"x": deep})], True),
        ("nested 1000 deep", [b"", b"\x91" * 1000 + b"\xc0"], True),
        ("v: true", [b"", msgpack.packb({"v": True, "cmd": "ping"})], True),
        ("an envelope of 20 frames", [b"x"] * 20 + [b"", req("ping")], True),
        ("an envelope frame of 100 kB", [b"x" * 100_000, b"", req("ping")], True),
        (
            "a multisine of 3000 terms",
            [
                b"",
                req(
                    "track",
                    trajectory={"kind": "multisine", "amplitudes_um": [0.0] * n, "frequencies_hz": [1.0] * n},
                ),
            ],
            True,
        ),
        (
            "200 001 samples",
            [b"", req("track", trajectory={"kind": "samples", "t_s": t, "d_um": bytes(len(t))})],
            True,
        ),
        ("identify for 1e5 s", [b"", req("identify", duration_s=1e5)], True),
        ("identify rms_a -1", [b"", req("identify", rms_a=-1.0)], True),
        ("calibrate at 1e308 Hz", [b"", req("calibrate", frequency_hz=1e308)], True),
        ("load_models /dev/zero", [b"", req("load_models", path="/dev/zero")], True),
        ("load_models of a FIFO", [b"", req("load_models", path=fifo)], True),
    ]


def cost_cases(client, sock, codes, max_bytes: int) -> None:
    """The cost cases (module docstring): each refused, status answered within 0.5 s meanwhile."""
    for name, frames_, replies in _cost_payloads(max_bytes):
        ctx = zmq.Context.instance()
        s = ctx.socket(zmq.DEALER)
        s.linger = 0
        if client.curve is not None:
            make_curve_client(s, client.curve)
        s.connect(client.command_endpoint)
        try:
            s.send_multipart(frames_)
            t0 = time.monotonic()
            client.call("status", timeout_s=5.0)
            took = time.monotonic() - t0
            got = s.poll(10_000 if replies else 500)
            reply = msgpack.unpackb(s.recv_multipart()[-1], raw=False) if got else None
        finally:
            s.close()
        if took > 0.5:
            raise AssertionError(f"{name}: status took {took:.2f} s")
        if not replies:
            if reply is not None:
                raise AssertionError(f"{name}: answered {reply!r}, expected the peer dropped")
            codes["cost: peer dropped"] += 1
            continue
        if reply is None:
            raise AssertionError(f"{name}: no reply")
        code = "ok" if reply.get("ok") else reply["error"]["code"]
        if code in ("ok", "internal"):
            raise AssertionError(f"{name}: {reply!r}")
        codes[f"cost: {code}"] += 1
        print(f"  cost: {name}: {code}: {reply['error']['message'][:100]}")


if __name__ == "__main__":
    sys.exit(main())
