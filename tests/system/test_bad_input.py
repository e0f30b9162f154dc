"""Bad input, refused with a clear error and without effect (issue 6, part 4), on real daemons:

- the protocol: hypothesis over frames (raw bytes, msgpack of anything, request-shaped maps, known
  commands with wrong/unknown/non-finite arguments) against a running daemon: exactly one
  well-formed reply each, a documented error code (never ``internal``), the id echoed; afterwards
  the daemon is idle, unfaulted and ticking. Oversized frames: ``bad_request`` above
  ``daemon.max_request_bytes``; above 4x that ZeroMQ drops the peer; the daemon is unaffected.
  (``scripts/fuzz_protocol.py`` runs the same strategies for longer.)
- configuration files: ``ssgmt run --config BAD`` as typed: exit 2, the dotted key and the reason
  on stderr, nothing bound.
- trajectory files: ``ssgmt track samples --file F``: malformed rows, wrong columns, non-monotonic
  time, non-finite values, beyond the stroke or the slew limit — refused (exit 2) before motion
  starts: the daemon stays ``armed`` at the bias current, no ``running`` state is ever entered.
"""

from __future__ import annotations

import threading
import time

import msgpack
import numpy as np
import pytest
import yaml
import zmq
from hypothesis import HealthCheck, given, settings

from daemon_harness import Running, nodeid, record, run_cli, sim_config
from ssgmt_rt.testing.protocol_strategies import check_reply, frames

MAX_BYTES = 4096


@pytest.fixture(scope="module")
def daemon(tmp_path_factory):
    d = Running(tmp_path_factory.mktemp("badinput"), max_request_bytes=MAX_BYTES)
    yield d
    d.stop()


@pytest.fixture(scope="module")
def raw(daemon):
    ctx = zmq.Context()
    s = ctx.socket(zmq.DEALER)
    s.linger = 0
    s.connect(daemon.client.command_endpoint)
    yield s
    s.close()
    ctx.term()


def roundtrip(sock, payload: bytes, timeout_ms: int = 5000):
    sock.send_multipart([b"", payload])
    assert sock.poll(timeout_ms), f"no reply to {payload[:60]!r}"
    reply = sock.recv_multipart()
    assert not sock.poll(0)  # exactly one reply
    return msgpack.unpackb(reply[-1], raw=False, strict_map_key=False)


COUNT = {"frames": 0, "errors": 0}


@settings(
    max_examples=250, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much]
)
@given(payload=frames)
def test_fuzzed_frames_get_one_well_formed_reply(daemon, raw, payload):
    reply = roundtrip(raw, payload)
    check_reply(payload, reply)
    COUNT["frames"] += 1
    COUNT["errors"] += not reply["ok"]


def test_after_the_fuzz_the_daemon_is_idle_unfaulted_and_ticking(daemon, raw, request):
    c = daemon.client
    st0 = c.status()
    # oversized: refused as bad_request (with no id: the frame is not parsed) ...
    big = msgpack.packb({"v": 1, "id": 5, "cmd": "status", "args": {"pad": "x" * (2 * MAX_BYTES)}})
    reply = roundtrip(raw, big)
    assert reply["ok"] is False and reply["error"]["code"] == "bad_request"
    assert "exceeds the limit of 4096 bytes" in reply["error"]["message"] and reply["id"] is None
    # ... and far beyond the limit ZeroMQ drops the sender's connection (no reply), nothing else
    ctx = zmq.Context()
    s = ctx.socket(zmq.DEALER)
    s.linger = 0
    s.connect(c.command_endpoint)
    s.send_multipart([b"", b"\x00" * (8 * MAX_BYTES)])
    assert not s.poll(500)
    s.close()
    ctx.term()
    # multipart garbage: the envelope comes back as it was sent
    raw.send_multipart([b"", b"extra", msgpack.packb({"cmd": "ping", "id": 3})])
    assert raw.poll(5000)
    back = raw.recv_multipart()
    assert back[:2] == [b"", b"extra"] and msgpack.unpackb(back[-1])["result"]["pong"] is True
    time.sleep(0.1)
    st = c.status()
    assert st["state"] == "idle" and st["fault"] is None and st["output_on"] is False
    assert st["mode"] == st0["mode"] and st["loop"]["running"]
    assert st["loop"]["ticks"] > st0["loop"]["ticks"]
    assert st["telemetry"]["ticks_dropped"] == 0
    record(
        "bad input",
        "malformed / oversized frames, wrong types, unknown commands and arguments, "
        "non-finite numbers (hypothesis)",
        nodeid(request).replace(
            "test_after_the_fuzz_the_daemon_is_idle_unfaulted_and_ticking",
            "test_fuzzed_frames_get_one_well_formed_reply",
        ),
        f"{COUNT['frames']} fuzzed frames, each one reply with a documented code (never "
        f"`internal`), id echoed; oversized → `bad_request`, > 4x the limit → peer dropped; "
        f"afterwards idle, no fault, ticking, 0 ticks dropped",
    )


def test_values_out_of_range_and_non_finite_change_nothing(daemon, request):
    from ssgmt_rt.service.client import DaemonError

    c = daemon.client
    c.arm()
    try:
        daemon.wait_state("armed")
        applied = c.status()["supervisor"]["commands_applied"]
        cases = [
            ("setpoint", {"um": 1e4}, "out_of_range"),
            ("setpoint", {"um": -5.0}, "out_of_range"),
            ("setpoint", {"um": float("nan")}, "bad_argument"),
            ("setpoint", {"um": float("inf")}, "bad_argument"),
            (
                "track",
                {"trajectory": {"kind": "sine", "amplitude_um": 80, "frequency_hz": 1, "offset_um": 50}},
                "out_of_range",
            ),
            (
                "track",
                {"trajectory": {"kind": "sine", "amplitude_um": 20, "frequency_hz": 500, "offset_um": 45}},
                "out_of_range",
            ),
            (
                "track",
                {
                    "trajectory": {
                        "kind": "sine",
                        "amplitude_um": float("nan"),
                        "frequency_hz": 1,
                        "offset_um": 45,
                    }
                },
                "bad_argument",
            ),
            ("identify", {"rms_a": 5.0}, "out_of_range"),
            ("identify", {"duration_s": -1.0}, "out_of_range"),
            ("calibrate", {"high_a": 50.0}, "out_of_range"),
            ("set_params", {"params": {"ki_a_per_um_s": float("inf")}}, "bad_argument"),
        ]
        for cmd, args, code in cases:
            with pytest.raises(DaemonError) as ei:
                c.call(cmd, **args)
            assert ei.value.code == code, (cmd, args, ei.value)
        st = c.status()
        assert (
            st["state"] == "armed"
            and st["supervisor"]["plan"] is None
            and st["supervisor"]["commands_applied"] == applied
        )
    finally:
        c.disarm()
        daemon.wait_state("idle")
    record(
        "bad input",
        "values out of range, non-finite numbers",
        nodeid(request),
        f"{len(cases)} requests (setpoints beyond the stroke, NaN/inf, a sine beyond the stroke and "
        f"one beyond the slew limit, experiments outside the current window): `out_of_range` / "
        f"`bad_argument`; state armed, no plan, no command applied",
    )


# -- configuration files -----------------------------------------------------------------------------


def _patch(cfg: dict, dotted: str, value) -> dict:
    cfg = yaml.safe_load(yaml.safe_dump(cfg))
    keys = dotted.split(".")
    node = cfg
    for k in keys[:-1]:
        node = node.setdefault(k, {})
    node[keys[-1]] = value
    return cfg


#: (id, how the file is broken, the key that must be named, a piece of the reason)
CONFIGS = [
    ("yaml", "text: loop: [1, 2", None, "not valid YAML"),
    ("not a mapping", "text: - rig\n- loop\n", None, "top level must be a mapping"),
    ("misspelt section", ("supervsior", {"stroke_max_um": 80}), "supervsior", "unknown section"),
    ("unknown key", ("loop.rate_hzz", 1000), "loop.rate_hzz", "unknown key"),
    ("rate too low", ("loop.rate_hz", 50), "loop.rate_hz", "must be >= 100"),
    (
        "spinning at real-time priority",
        ("loop", {"rate_hz": 1000, "wait_policy": "spin", "priority": 40}),
        "loop.wait_policy",
        "must be 'sleep' at real-time priority",
    ),
    ("stroke inverted", ("supervisor.stroke_min_um", 95), "supervisor.stroke_max_um", "must be >"),
    (
        "stroke beyond the rig",
        ("supervisor.stroke_max_um", 200),
        "supervisor.stroke_max_um",
        "must not exceed the rig's stroke",
    ),
    (
        "bad endpoint",
        ("daemon.command_endpoint", "udp://1.2.3.4:5"),
        "daemon.command_endpoint",
        "must be an ipc://, tcp:// or inproc:// endpoint",
    ),
    ("wrong type", ("daemon.telemetry_hwm", "lots"), "daemon.telemetry_hwm", "must be a number"),
    ("fault thresholds", ("faults.force_max_n", 100), "faults.force_max_n", "must be > force_min_n"),
    ("plant parameter", ("rig.plant.ja.k_am", -1), "rig.plant.ja.k_am", "must be > 0"),
    ("unknown rig", ("rig.driver", "warp"), "rig.driver", "unknown rig 'warp'"),
    ("security flag", ("security.insecure", "yes"), "security.insecure", "must be"),
    (
        "controller factory",
        ("daemon.controller_factory", "nowhere:nothing"),
        "daemon.controller_factory",
        "cannot load",
    ),
    (
        "models file",
        ("daemon", {"controller_factory": "", "models": "missing-cal.npz"}),
        "daemon.models",
        "cannot read parameter file",
    ),
]


def _start_in_thread(argv: list[str]):
    out: dict = {}

    def target():
        out["r"] = run_cli(*argv, check=False)

    th = threading.Thread(target=target, daemon=True)
    th.start()
    th.join(60)
    return th, out.get("r")


@pytest.mark.parametrize("name,how,key,reason", CONFIGS, ids=[c[0] for c in CONFIGS])
def test_an_invalid_config_file_is_refused_at_start_with_the_key(tmp_path, name, how, key, reason, request):
    path = tmp_path / "bad.yaml"
    base = sim_config(tmp_path)
    if isinstance(how, str):
        path.write_text(how[len("text: ") :])
        key = str(path)
    else:
        dotted, value = how
        cfg = (
            _patch(base, dotted, value)
            if "." in dotted
            else {**base, dotted: {**(base.get(dotted) or {}), **value}}
        )
        path.write_text(yaml.safe_dump(cfg))
    th, r = _start_in_thread(["run", "--config", str(path)])
    if th.is_alive():  # it started: stop it and fail
        from ssgmt_rt.service.client import Client

        with Client(f"ipc://{tmp_path}/run/command.sock", timeout_s=5) as c:
            c.shutdown()
        th.join(20)
        pytest.fail(f"{name}: the daemon started on a broken configuration")
    assert r.returncode == 2, (r.stdout, r.stderr)
    assert f"{key}: " in r.stderr and reason in r.stderr, r.stderr
    assert not (tmp_path / "run" / "command.sock").exists()  # nothing was bound
    line = next(ln for ln in r.stderr.splitlines() if "error:" in ln)
    record(
        "bad input",
        f"invalid configuration file: {name}",
        nodeid(request),
        "exit 2: `" + line.replace(str(tmp_path), "<tmp>")[:220] + "`",
    )


def test_a_misspelt_section_as_typed_in_a_shell(tmp_path):
    """The same through a real interpreter (`ssgmt run --config BAD`)."""
    cfg = sim_config(tmp_path)
    cfg["daemn"] = {"allow_debug": False}
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(cfg))
    r = run_cli("run", "--config", str(path), check=False, subprocess_=True)
    assert r.returncode == 2 and "daemn: unknown section (sections: rig, loop," in r.stderr


# -- trajectory files ---------------------------------------------------------------------------------

TRAJECTORIES = [
    ("malformed row", "t.csv", "0.0,40\n0.1,abc\n0.2,41\n", "cannot read"),
    ("three columns", "t.csv", "0.0,40,1\n0.1,41,1\n", "must hold two columns"),
    ("one sample", "t.csv", "0.0,40\n", "at least two samples"),
    ("non-monotonic time", "t.csv", "0.0,40\n0.2,41\n0.1,42\n", "time must increase strictly"),
    ("non-finite value", "t.csv", "0.0,40\n0.1,nan\n", "not finite"),
    ("missing file", None, None, "no such file"),
    ("beyond the stroke", "t.csv", "0.0,40\n1.0,250\n", "beyond the stroke"),
    ("beyond the slew limit", "t.txt", "0.0 40\n0.001 80\n0.002 40\n", "above the limit"),
]


def test_bad_trajectory_files_are_refused_before_motion_starts(daemon, tmp_path, request):
    c = daemon.client
    c.arm()
    daemon.wait_state("armed")
    time.sleep(0.2)
    with c.subscribe(["event", "state"]) as sub:
        time.sleep(0.1)
        seen = []
        for name, fname, text, needle in TRAJECTORIES:
            f = tmp_path / (fname or "absent.csv")
            if text is not None:
                f.write_text(text)
            r = daemon.cli("track", "samples", "--file", str(f), check=False)
            assert r.returncode == 2, (name, r.stdout, r.stderr)
            assert needle in r.stderr, (name, r.stderr)
            seen.append(r.stderr.strip().splitlines()[-1].replace(str(tmp_path), "<tmp>"))
        msgs = []
        end = time.monotonic() + 0.3
        while time.monotonic() < end:
            m = sub.next(0.05)
            if m is not None:
                msgs.append(m)
    states = {e.get("new") for e in msgs if e["topic"] == "event" and e["kind"] == "state"}
    assert "running" not in states  # nothing ever moved
    cur = np.concatenate([m["cols"]["current_a"] for m in msgs if m["topic"] == "state"])
    assert np.allclose(cur, 1.2)  # held at the bias point throughout
    st = c.status()
    assert st["state"] == "armed" and st["supervisor"]["plan"] is None
    # a good file through the same path moves (the refusals were not a broken path)
    good = tmp_path / "good.csv"
    t = np.linspace(0, 1, 101)
    np.savetxt(good, np.column_stack([t, 45 + 5 * np.sin(2 * np.pi * t)]), delimiter=",")
    daemon.cli("track", "samples", "--file", str(good))
    assert c.status()["state"] == "running"
    c.disarm()
    daemon.wait_state("idle")
    record(
        "bad input",
        "trajectory files: malformed rows, wrong columns, one sample, non-monotonic "
        "time, NaN, missing file, beyond stroke, beyond slew",
        nodeid(request),
        f"all {len(TRAJECTORIES)} refused, exit 2 (e.g. `{seen[3]}`; `{seen[7]}`); state armed at "
        f"the 1.2 A bias throughout, never running; a good file then runs",
    )
