"""The wire protocol, without sockets: requests, replies, argument checks, telemetry frames."""

import math

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from ssgmt_rt.service.protocol import (
    COMMANDS,
    PROTOCOL_VERSION,
    STATE_COLUMNS,
    ProtocolError,
    array_arg,
    check_args,
    decode_frame,
    decode_request,
    encode_error,
    encode_ok,
    encode_request,
    encode_state_frame,
    unpackb,
)


def test_request_round_trip():
    rid, cmd, args = decode_request(encode_request("setpoint", {"um": 40.0}, 9))
    assert (rid, cmd, args) == (9, "setpoint", {"um": 40.0})
    assert check_args(cmd, args) == {"um": 40.0}
    ok = unpackb(encode_ok(9, {"state": "running"}))
    assert ok == {"v": PROTOCOL_VERSION, "id": 9, "ok": True, "result": {"state": "running"}}
    err = unpackb(encode_error(9, "out_of_range", "too far"))
    assert err["ok"] is False and err["error"] == {"code": "out_of_range", "message": "too far"}


@pytest.mark.parametrize(
    "frame,needle",
    [
        (b"\xc1", "not valid msgpack"),
        (msgpack.packb([1, 2]), "must be a map"),
        (msgpack.packb({"cmd": 3}), "cmd must be a string"),
        (msgpack.packb({"v": 2, "cmd": "ping"}), "version 2 not supported"),
        (msgpack.packb({"cmd": "ping", "extra": 1}), "unknown request field 'extra'"),
        (msgpack.packb({"cmd": "ping", "id": [1]}), "id must be"),
    ],
)
def test_malformed_requests_are_bad_request(frame, needle):
    with pytest.raises(ProtocolError) as ei:
        decode_request(frame)
    assert ei.value.code == "bad_request" and needle in ei.value.message


def test_oversized_request_is_refused_before_decoding():
    with pytest.raises(ProtocolError, match="exceeds the limit"):
        decode_request(b"\x90" * 2000, max_bytes=1024)


@pytest.mark.parametrize(
    "cmd,args,code,needle",
    [
        ("fly", {}, "unknown_command", "unknown command 'fly'"),
        ("setpoint", {}, "bad_argument", "'um' (number) is required"),
        ("setpoint", {"um": "x"}, "bad_argument", "um must be a number, got str"),
        ("setpoint", {"um": True}, "bad_argument", "um must be a number, got bool"),
        ("setpoint", {"um": math.inf}, "bad_argument", "must be finite"),
        ("setpoint", {"um": 1, "fast": 1}, "bad_argument", "unknown argument 'fast'"),
        ("mode", {"name": 3}, "bad_argument", "name must be a string"),
        ("identify", {"seed": 1.5}, "bad_argument", "seed must be a integer"),
        ("status", [1], "bad_argument", "args must be a map"),
    ],
)
def test_argument_errors_name_what_was_wrong(cmd, args, code, needle):
    with pytest.raises(ProtocolError) as ei:
        check_args(cmd, args)
    assert ei.value.code == code and needle in ei.value.message


def test_state_frame_round_trip_keeps_columns_and_dtypes():
    n = 5
    cols = {name: np.arange(n, dtype=float) + i for i, (name, _) in enumerate(STATE_COLUMNS)}
    frames = encode_state_frame(3, cols, n, 100, {"state": ["idle"], "mode": ["hybrid"]}, 7, t_wall0=12.5)
    assert frames[0] == b"state"
    msg = decode_frame(frames)
    assert msg["seq"] == 3 and msg["tick0"] == 100 and msg["n"] == n and msg["dropped_ticks"] == 7
    assert msg["t_wall0"] == 12.5 and msg["t_s"] == cols["t_s"][-1]
    for name, dt in STATE_COLUMNS:
        assert msg["cols"][name].dtype == np.dtype(dt)
        assert np.allclose(msg["cols"][name], cols[name].astype(dt))


def test_sample_arrays_as_lists_or_float64_bins():
    assert array_arg([0, 1.5], "t_s") == [0.0, 1.5]
    assert array_arg(np.array([2.0, 3.0]).astype("<f8").tobytes(), "t_s") == [2.0, 3.0]
    with pytest.raises(ProtocolError, match="multiple of 8"):
        array_arg(b"123", "t_s")
    with pytest.raises(ProtocolError, match="finite"):
        array_arg([0.0, math.nan], "d_um")
    with pytest.raises(ProtocolError, match="list of numbers"):
        array_arg(["a"], "d_um")


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=200))
def test_any_bytes_decode_to_a_request_or_a_bad_request(data):
    try:
        rid, cmd, args = decode_request(data)
    except ProtocolError as exc:
        assert exc.code == "bad_request"
        return
    try:
        check_args(cmd, args)
    except ProtocolError as exc:
        assert exc.code in ("unknown_command", "bad_argument")


_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=5),
    lambda c: st.lists(c, max_size=3) | st.dictionaries(st.text(max_size=4), c, max_size=3),
    max_leaves=8,
)


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(sorted(COMMANDS)), st.dictionaries(st.text(max_size=8), _values, max_size=3))
def test_any_arguments_are_accepted_only_if_they_fit_the_schema(cmd, args):
    try:
        out = check_args(cmd, args)
    except ProtocolError as exc:
        assert exc.code == "bad_argument"
        return
    schema = COMMANDS[cmd]
    assert set(out) <= set(schema)
    assert all(k in out for k, (_, req) in schema.items() if req)


def test_a_capture_with_an_encoder_hands_over_frames_encoded_in_the_loop_thread():
    """telemetry.TelemetryCapture(encoder=...): a full batch is encoded right where the loop's thread
    captured its last row, with consecutive state sequence numbers; the publisher gets the frames
    ready (the batch's rows decode to what was captured); a partial batch is encoded on flush;
    released batches carry no stale frames."""
    import threading

    from ssgmt_rt.service.telemetry import COLUMN_NAMES, TelemetryCapture
    from ssgmt_rt.service.protocol import decode_frame, encode_state_rows

    threads = []

    def encoder(b, seq):
        threads.append(threading.get_ident())
        return encode_state_rows(seq, b.rows(), b.tick0, {"state": [], "mode": []}, 0, t_wall0=b.t_wall0)

    cap = TelemetryCapture(1e-3, 2e-3, 4, encoder=encoder)
    width = len(COLUMN_NAMES)
    for k in range(5):
        cap.capture(tuple(float(k) for _ in range(width)))
    assert len(cap.ready) == 2 and cap.cur is not None  # two full batches, one row pending
    assert threads == [threading.get_ident()] * 2
    cap.flush()
    batches = [cap.ready.popleft() for _ in range(3)]
    msgs = [decode_frame(b.frames) for b in batches]
    assert [m["seq"] for m in msgs] == [0, 1, 2]
    assert [m["n"] for m in msgs] == [2, 2, 1]
    assert [list(m["cols"]["tick"]) for m in msgs] == [[0, 1], [2, 3], [4]]
    for b in batches:
        cap.release(b)
    assert all(b.frames is None for b in cap.free)

    def broken(b, seq):
        raise ValueError("cannot encode")

    cap = TelemetryCapture(1e-3, 2e-3, 4, encoder=broken)  # the loop's thread must not fail
    for k in range(2):
        cap.capture(tuple(float(k) for _ in range(width)))
    assert len(cap.ready) == 1 and cap.ready[0].frames is None and cap.encode_errors == 1


def test_a_capture_running_low_on_batches_yields_to_the_publisher(monkeypatch):
    """A catch-up runs ticks back to back without sleeping; once fewer than a quarter of the
    batches are free, each hand-over yields the GIL (time.sleep(0)) so that the publisher can send
    and free them; with batches to spare it never does."""
    import ssgmt_rt.service.telemetry as telemetry_mod
    from ssgmt_rt.service.telemetry import COLUMN_NAMES, TelemetryCapture

    sleeps = []
    monkeypatch.setattr(telemetry_mod.time, "sleep", lambda s: sleeps.append(s))
    cap = TelemetryCapture(1e-3, 1e-3, 8)  # one tick per batch, 8 batches, low water 2
    row = tuple(0.0 for _ in COLUMN_NAMES)
    for _ in range(6):  # free: 7, 6, ..., 2: never below 2
        cap.capture(row)
    assert sleeps == []
    cap.capture(row)  # free 1 < 2: yield
    cap.capture(row)  # free 0: yield
    assert sleeps == [0, 0]
    while cap.ready:  # the publisher catches up
        cap.release(cap.ready.popleft())
    cap.capture(row)
    assert sleeps == [0, 0]


def test_a_capture_with_a_sender_sends_from_the_loop_thread_or_hands_over_in_order():
    """TelemetryCapture(sender=...) (daemon.telemetry_sender: loop): an encoded batch the sender
    takes is sent right there and its buffer is free again, nothing handed over, no thread woken;
    one it refuses (the socket busy) is handed over as before, and the ones after it too, in order,
    while the publisher has not sent it."""
    from ssgmt_rt.service.telemetry import COLUMN_NAMES, TelemetryCapture
    from ssgmt_rt.service.protocol import decode_frame, encode_state_rows

    sent, busy = [], [False]

    def sender(topic, frames):
        if busy[0] or cap.ready:  # as Publisher.send_direct: keep the order
            return False
        sent.append((topic, decode_frame(frames)["seq"]))
        return True

    def encoder(b, seq):
        return encode_state_rows(seq, b.rows(), b.tick0, {"state": [], "mode": []}, 0)

    cap = TelemetryCapture(1e-3, 2e-3, 4, encoder=encoder, sender=sender)
    row = tuple(0.0 for _ in COLUMN_NAMES)
    for _ in range(4):
        cap.capture(row)
    assert sent == [("state", 0), ("state", 1)]
    assert not cap.ready and len(cap.free) == 4 and not cap.wake.is_set()
    busy[0] = True
    cap.capture(row), cap.capture(row)  # refused: handed over, the publisher woken
    busy[0] = False
    cap.capture(row), cap.capture(row)  # not sent ahead of the one waiting
    assert [decode_frame(b.frames)["seq"] for b in cap.ready] == [2, 3] and cap.wake.is_set()
    assert sent == [("state", 0), ("state", 1)]


def test_publisher_send_direct_uses_the_socket_only_when_free_and_nothing_waits(tmp_path):
    """Publisher.send_direct on a real PUB socket: sends from the calling thread when the socket is
    free; returns False at once (never waits) while the publisher thread holds it, while batches or
    posted frames wait to be sent first, and after the socket closed. Every frame reaches a
    subscriber, in order."""
    import threading
    import types

    import zmq

    from ssgmt_rt.service.settings import DaemonConfig
    from ssgmt_rt.service.telemetry import Publisher, TelemetryCapture
    from ssgmt_rt.runtime.loop import LoopConfig
    from ssgmt_rt.service.protocol import encode_frame

    ctx = zmq.Context()
    endpoint = f"ipc://{tmp_path}/t.sock"
    d = types.SimpleNamespace(
        ctx=ctx,
        dcfg=DaemonConfig(),
        loop_cfg=LoopConfig(),
        capture=TelemetryCapture(1e-3, 2e-3, 4),
        loop_t_s=lambda: 0.0,
        mode_names=(),
    )
    pub = Publisher(d, endpoint, insecure=True)
    assert not pub.send_direct("stats", encode_frame("stats", 0, 0.0, {}))  # not bound yet
    pub.start()
    assert pub.bound.wait(5) and pub.error is None
    sub = ctx.socket(zmq.SUB)
    sub.setsockopt(zmq.SUBSCRIBE, b"")
    sub.setsockopt(zmq.RCVTIMEO, 2000)
    sub.connect(endpoint)
    try:
        while pub.send_direct("stats", encode_frame("stats", 0, 0.0, {})):
            try:  # until the subscription has arrived
                sub.recv_multipart(zmq.NOBLOCK)
                break
            except zmq.Again:
                threading.Event().wait(0.02)
        threading.Event().wait(0.1)
        while sub.poll(0):  # the warm-up's frames still in flight
            sub.recv_multipart()
        pub.lock.acquire()  # the publisher thread is sending
        try:
            assert not pub.send_direct("stats", encode_frame("stats", 1, 0.0, {}))
        finally:
            pub.lock.release()
        pub.frames.append(("model", encode_frame("model", 0, 0.0, {})))  # posted, not yet sent
        assert not pub.send_direct("stats", encode_frame("stats", 1, 0.0, {}))
        pub.frames.clear()
        assert pub.send_direct("stats", encode_frame("stats", 1, 0.0, {"k": 1}))
        assert pub.send_direct("stats", encode_frame("stats", 2, 0.0, {"k": 2}))
        from ssgmt_rt.service.protocol import decode_frame

        got = [decode_frame(sub.recv_multipart()) for _ in range(2)]
        assert [(m["seq"], m["k"]) for m in got] == [(1, 1), (2, 2)]
        assert pub.counters()["frames_sent_by_loop"] == pub.sent_direct >= 3
    finally:
        pub.stop_event.set()
        d.capture.wake.set()
        pub.join(5)
        sub.close(0)
    assert not pub.send_direct("stats", encode_frame("stats", 3, 0.0, {}))  # closed
    ctx.term()


@pytest.mark.parametrize("n", [1, 10, 31, 32, 40, 400])
def test_state_rows_encode_to_the_same_bytes_in_c_and_in_python(n):
    """encode_state_rows (C, ssgmt_rt/service/_wire.c) and its numpy/msgpack reference give the bytes of
    encode_state_frame, for batch sizes across msgpack's bin8/bin16 boundary, small and large
    sequence numbers and tick counts, and no t_wall0."""
    import ssgmt_rt.service.protocol as proto
    from ssgmt_rt.service.protocol import _encode_state_rows_py, encode_state_rows

    assert proto._wire is not None, "ssgmt_rt.service._wire not built: pip install -e . again"
    rng = np.random.default_rng(n)
    width = len(STATE_COLUMNS)
    rows = rng.normal(0, 50, (n, width))
    rows[:, 0] = np.arange(n) + 123456789012
    for j, (name, dt) in enumerate(STATE_COLUMNS):
        if dt in ("<u4", "u1"):
            rows[:, j] = rng.integers(0, 200, n)
    rows[0, 2] = math.nan
    enums = {"state": ["idle", "armed", "running", "fault", "off"], "mode": ["hybrid", "feedforward"]}
    for seq, dropped, t0 in ((0, 0, 1.5), (2**33, 70000, None), (127, 128, 1e9)):
        cols = {name: rows[:, j] for j, (name, _) in enumerate(STATE_COLUMNS)}
        want = encode_state_frame(seq, cols, n, int(rows[0, 0]), enums, dropped, t_wall=12.5, t_wall0=t0)
        assert encode_state_rows(seq, rows, int(rows[0, 0]), enums, dropped, t_wall=12.5, t_wall0=t0) == want
        assert (
            _encode_state_rows_py(seq, rows, int(rows[0, 0]), enums, dropped, t_wall=12.5, t_wall0=t0) == want
        )
    msg = decode_frame(want)
    assert msg["n"] == n and np.array_equal(msg["cols"]["tick"], rows[:, 0].astype("<i8"))
