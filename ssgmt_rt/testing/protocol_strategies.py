"""Hypothesis strategies of bad (and some valid) command frames, and the property every reply must
have. Used by tests/system/test_bad_input.py (bounded, in the default run) and scripts/fuzz_protocol.py
(a longer run against a daemon it starts)."""

from __future__ import annotations

import math
from typing import Any

import msgpack
from hypothesis import strategies as st

from ssgmt_rt.service.protocol import (
    COMMANDS,
    ERROR_CODES,
    PROTOCOL_VERSION,
    ProtocolError,
    check_args,
    decode_request,
)

#: valid requests of these change what the daemon does (a fuzz run wants it idle and unaffected:
#: a *valid* request of these is a command, not fuzz); ``mode`` only with a real mode name
ACTING = ("arm", "shutdown", "debug_stall", "debug_fault")
MODE_NAMES = ("open_loop", "feedforward", "hybrid", "hybrid_feedback")

_scalars = (
    st.none()
    | st.booleans()
    | st.integers(-(2**70), 2**70)
    | st.floats()
    | st.text(max_size=12)
    | st.binary(max_size=24)
    | st.sampled_from([math.nan, math.inf, -math.inf, 1e308, -0.0, 2**63, -(2**63) - 1])
)
values = st.recursive(
    _scalars,
    lambda c: (
        st.lists(c, max_size=4) | st.dictionaries(st.text(max_size=6) | st.integers(-3, 3), c, max_size=4)
    ),
    max_leaves=12,
)


def pack(obj: Any) -> bytes | None:
    """msgpack as a client would send it; None for what msgpack cannot encode (ints beyond 64 bits)."""
    try:
        return msgpack.packb(obj, use_bin_type=True)
    except (TypeError, ValueError, OverflowError):
        return None


@st.composite
def command_requests(draw) -> bytes | None:
    """A known command with random arguments: wrong types, unknown keys, non-finite numbers."""
    cmd = draw(st.sampled_from(sorted(COMMANDS)))
    names = sorted(COMMANDS[cmd]) + ["x", "um", "path", "kind", ""]
    args = draw(st.dictionaries(st.sampled_from(names), values, max_size=3) | values)
    return pack({"v": PROTOCOL_VERSION, "id": draw(st.integers(0, 2**31)), "cmd": cmd, "args": args})


@st.composite
def envelopes(draw) -> bytes | None:
    """A map with the request's fields (or others) holding anything."""
    m = draw(st.dictionaries(st.sampled_from(["v", "id", "cmd", "args", "extra", ""]), values, max_size=5))
    if draw(st.booleans()):
        m["cmd"] = draw(st.sampled_from(sorted(COMMANDS)) | st.text(max_size=8))
    return pack(m)


def acting(payload: bytes) -> bool:
    """Whether the daemon would take ``payload`` as a valid request of an ACTING command."""
    try:
        _, cmd, raw = decode_request(payload)
        args = check_args(cmd, raw)
    except ProtocolError:
        return False
    return cmd in ACTING or (cmd == "mode" and args.get("name") in MODE_NAMES)


#: everything a fuzz run sends: raw bytes, msgpack of anything, request-shaped maps, commands
frames = (st.binary(max_size=300) | values.map(pack) | envelopes() | command_requests()).filter(
    lambda b: b is not None and not acting(b)
)


def expected_id(payload: bytes) -> Any:
    """The id the reply must echo (None where the request's id cannot be read)."""
    try:
        m = msgpack.unpackb(payload, raw=False, strict_map_key=False)
    except Exception:
        return None
    if not isinstance(m, dict):
        return None
    rid = m.get("id")
    return rid if isinstance(rid, (int, str)) and not isinstance(rid, bool) else None


def check_reply(payload: bytes, reply: Any) -> None:
    """The property: one well-formed reply; an error has a documented code (never ``internal``: an
    unexpected exception is a bug), a non-empty message; the id is echoed when it could be read."""
    assert isinstance(reply, dict) and reply.get("v") == PROTOCOL_VERSION, reply
    assert isinstance(reply.get("ok"), bool), reply
    if reply["ok"]:
        assert "result" in reply
    else:
        err = reply["error"]
        assert err["code"] in ERROR_CODES and err["code"] != "internal", err
        assert isinstance(err["message"], str) and err["message"], err
    rid = expected_id(payload)
    if rid is not None:
        assert reply["id"] == rid, (reply["id"], rid)
