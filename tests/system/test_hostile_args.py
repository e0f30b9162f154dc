"""Argument checks (issue class 5) against a daemon process over the real protocol: each bad value
is refused with an error naming the argument and its bound (never ``internal``), the daemon stays
unfaulted in its state and answers ``status`` within 0.5 s. Model files with bad contents are in
tests/system/test_hostile_cost.py (they need the daemon with the composite controller)."""

from __future__ import annotations

import msgpack
import pytest

from daemon_harness import Running, nodeid, record
from system.test_hostile_cost import armed, frame, hostile, hostile_config, refused

SECTION = "hostile: argument checks"


@pytest.fixture(scope="module")
def daemon(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("args")
    d = Running(tmp, config=hostile_config(tmp))
    yield d
    assert d.stop() == 0


def _raw(obj) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def test_protocol_version_must_be_the_integer_1(daemon, request):
    msgs = []
    for v in (True, 1.0, "1", 2, -1):
        r = hostile(daemon, _raw({"v": v, "id": 3, "cmd": "ping"}))
        msgs.append(refused(r, "bad_request", "protocol version", "v must be the integer 1"))
        assert r["id"] == 3
    assert hostile(daemon, _raw({"v": 1, "id": 4, "cmd": "ping"}))["ok"] is True
    record(SECTION, 'v: true, 1.0, "1", 2, -1', nodeid(request), f"`bad_request`: `{msgs[0]}`; v: 1 answered")


def test_nesting_depth_is_bounded(daemon, request):
    msgs = []
    for depth in (1000, 40):
        deep = 0.0
        for _ in range(depth):
            deep = [deep]
        msgs.append(
            refused(
                hostile(daemon, frame("set_params", params={"x": deep})),
                "bad_request",
                "nested deeper than 32 levels",
            )
        )
        deep = {}
        for _ in range(depth):
            deep = {"a": deep}
        refused(
            hostile(daemon, frame("debug_fault", fault=deep)), "bad_request", "nested deeper than 32 levels"
        )
    record(
        SECTION,
        "arguments nested 1 000 and 40 deep (lists, maps)",
        nodeid(request),
        f"`bad_request`: `{msgs[0]}`",
    )


def test_identify_arguments_are_bounded(daemon, request):
    armed(daemon)
    cases = [
        ({"rms_a": -1.0}, "rms_a must be > 0"),
        ({"rms_a": 0.0}, "rms_a must be > 0"),
        ({"duration_s": 1e308}, "duration_s must be <= 120 s"),
        ({"duration_s": 2**64 - 1}, "duration_s must be <= 120 s"),
        ({"seed": -(2**63)}, "seed must be an integer in [0, 2**64)"),
        ({"seed": -1}, "seed must be an integer in [0, 2**64)"),
    ]
    msgs = []
    for args, words in cases:
        msgs.append(refused(hostile(daemon, frame("identify", **args)), "out_of_range", "identify", words))
    st = daemon.client.status()
    assert st["state"] == "armed" and st["fault"] is None
    # the bounds' edge: accepted, and stopped again
    r = hostile(daemon, frame("identify", duration_s=0.5, rms_a=0.05, seed=2**64 - 1))
    assert r["ok"] is True, r
    daemon.wait_state("armed")
    record(
        SECTION,
        "identify rms_a -1 / 0, duration_s 1e308 / 2^64-1, seed -2^63 / -1",
        nodeid(request),
        "`out_of_range`: " + "; ".join(f"`{m}`" for m in msgs[::2]) + "; seed 2^64-1 with 0.5 s accepted",
    )


def test_calibrate_frequency_is_bounded(daemon, request):
    armed(daemon)
    msgs = []
    for f in (1e308, -1e308, 0.0, -1.0, 2.0**64, 1000.0, 51.0):
        msgs.append(
            refused(
                hostile(daemon, frame("calibrate", frequency_hz=f, duration_s=1.0)),
                "out_of_range",
                "calibrate: frequency_hz must be in (0, 50] Hz",
            )
        )
    m = refused(
        hostile(daemon, frame("calibrate", duration_s=1e308)),
        "out_of_range",
        "calibrate: duration_s must be <= 120 s",
    )
    st = daemon.client.status()
    assert st["state"] == "armed" and st["fault"] is None
    record(
        SECTION,
        "calibrate frequency_hz ±1e308, 0, -1, 2^64, 1000, 51; duration_s 1e308",
        nodeid(request),
        f"`out_of_range`: `{msgs[0]}`; `{m}`; no fault",
    )
