"""docs/PROTOCOL.md as a contract: its generated tables are what the code says, and what it says
about replies and frames is what a real daemon sends."""

from __future__ import annotations

import importlib.util
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import zmq

from ssgmt_rt.service import protocol
from ssgmt_rt.control import trajectory
from ssgmt_rt.service.protocol import COMMAND_DOCS, ProtocolError, check_args, packb, unpackb
from ssgmt_rt.runtime.supervisor import STATES, Supervisor, SupervisorConfig

REPO = Path(__file__).resolve().parents[2]
DOC = REPO / "docs" / "PROTOCOL.md"


def _tables():
    spec = importlib.util.spec_from_file_location("protocol_tables", REPO / "scripts" / "protocol_tables.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_the_generated_tables_of_the_document_are_what_the_code_says():
    pt = _tables()
    stale = pt.stale_blocks(DOC.read_text())
    assert not stale, (
        f"docs/PROTOCOL.md: the generated tables {', '.join(stale)} differ from the code; "
        f"run `python scripts/protocol_tables.py` and commit the result"
    )


def test_a_change_to_a_code_table_makes_its_block_stale(monkeypatch):
    pt = _tables()
    text = DOC.read_text()
    monkeypatch.setitem(protocol.ERROR_CODES, "new_code", "a code the document does not list")
    assert pt.stale_blocks(text) == ["errors"]
    monkeypatch.delitem(protocol.ERROR_CODES, "new_code")
    monkeypatch.setitem(
        protocol.COMMANDS, "setpoint", {"um": (protocol.NUM, True), "x": (protocol.NUM, False)}
    )
    with pytest.raises(ValueError, match="setpoint.*'x'"):
        pt.stale_blocks(text)  # an argument without its meaning is refused, not rendered
    monkeypatch.setitem(protocol.COMMANDS, "setpoint", {"um": (protocol.STR, True)})
    assert pt.stale_blocks(text) == ["commands"]
    monkeypatch.undo()
    monkeypatch.setattr(trajectory._SineCfg.__dataclass_fields__["phase_rad"], "default", 1.0)
    assert pt.stale_blocks(text) == ["trajectories"]


def test_the_script_checks_and_rewrites_only_its_blocks(tmp_path):
    doc = tmp_path / "PROTOCOL.md"
    shutil.copy(DOC, doc)
    script = [sys.executable, str(REPO / "scripts" / "protocol_tables.py"), "--doc", str(doc)]
    assert subprocess.run([*script, "--check"], capture_output=True, timeout=60).returncode == 0
    text = DOC.read_text()
    mangled = text.replace("| `idle` |", "| `idle?` |", 1).replace("## Versioning", "## Versions", 1)
    doc.write_text(mangled)
    r = subprocess.run([*script, "--check"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 1 and "enums" in r.stderr and "python scripts/protocol_tables.py" in r.stderr
    subprocess.run(script, check=True, capture_output=True, timeout=60)
    assert doc.read_text() == text.replace("## Versioning", "## Versions", 1)  # prose left alone


def test_static_argument_bounds_of_the_table_are_enforced():
    checked = 0
    for cmd, doc in COMMAND_DOCS.items():
        for key, arg in doc.get("args", {}).items():
            cases = []
            if arg.gt is not None:
                cases.append((arg.gt, arg.gt + 1e-3))  # (refused, accepted)
            if arg.le is not None:
                cases.append((arg.le + 1e-3, arg.le))
            for refused, accepted in cases:
                with pytest.raises(ProtocolError) as exc:
                    check_args(cmd, {key: refused})
                assert exc.value.code == "out_of_range" and key in exc.value.message
                assert check_args(cmd, {key: accepted})[key] == accepted
                checked += 1
    assert checked >= 4  # identify and calibrate duration_s, debug_stall seconds (two bounds)


def test_the_documented_defaults_of_the_experiments_are_the_supervisors():
    from standins_loop import StandinController

    sup = Supervisor(
        StandinController(), SupervisorConfig(bias_current_a=1.1), period_s=1e-3, current_limit_a=3.0
    )
    sup.arm()  # the experiments are allowed in armed only
    for cmd in ("identify", "calibrate"):
        meta = sup.submit(cmd).kwargs["experiment"].meta
        for key, arg in COMMAND_DOCS[cmd]["args"].items():
            want = arg.default if isinstance(arg.default, (int, float)) else sup.bias_current_a
            assert meta[key] == want, (cmd, key)


def test_replies_and_frames_are_as_the_document_says(tmp_path):
    from daemon_harness import Running, collect

    r = Running(tmp_path)
    try:
        run = Path(r.config["daemon"]["runtime_dir"])
        ctx = zmq.Context.instance()
        s = ctx.socket(zmq.DEALER)
        s.setsockopt(zmq.LINGER, 0)
        s.setsockopt(zmq.RCVTIMEO, 10_000)
        s.connect(f"ipc://{run}/command.sock")

        def ask(frame: bytes) -> dict:
            s.send_multipart([b"", frame])
            return unpackb(s.recv_multipart()[-1])

        try:
            # id: absent and null are the same, the reply always carries the key
            assert ask(packb({"cmd": "ping"}))["id"] is None
            assert ask(packb({"id": None, "cmd": "ping", "args": None}))["ok"] is True
            bad = ask(b"\x93junk")
            assert bad["id"] is None and bad["error"]["code"] == "bad_request"
            assert ask(packb({"id": "x", "cmd": "ping", "extra": 1}))["id"] == "x"
            # a static bound of the table, named in the one-line error
            stall = ask(packb({"id": 3, "cmd": "debug_stall", "args": {"seconds": 61}}))
            assert stall["id"] == 3 and stall["error"]["code"] == "out_of_range"
            assert "seconds" in stall["error"]["message"] and "60" in stall["error"]["message"]
        finally:
            s.close()
        status = r.client.status()
        # no value: null in status (idle: nothing desired), NaN in the state columns
        assert status["state"] == "idle" and status["desired_um"] is None and status["fault"] is None
        with r.client.subscribe(["state", "stats"]) as sub:
            msgs = collect(sub, lambda ms: {m["topic"] for m in ms} == {"state", "stats"}, 10.0)
        stats = next(m for m in msgs if m["topic"] == "stats")
        state = next(m for m in msgs if m["topic"] == "state")
        assert set(stats["loop"]) == set(status["loop"]) - {"running", "warnings", "wait_policy", "priority"}
        assert set(stats) >= {"v", "topic", "seq", "t_wall", "t_s", "loop", "telemetry", "state", "mode"}
        # enums: {state: [names], mode: [names]}, a code the index of its name
        assert state["enums"]["state"] == list(STATES) and "off" in state["enums"]["state"]
        assert state["enums"]["mode"] == ["open_loop", "feedforward", "hybrid", "hybrid_feedback"]
        cols = state["cols"]
        assert state["enums"]["state"][int(cols["state"][-1])] == "idle"
        assert np.isnan(cols["desired_um"]).all()
        # t_s of a frame: its last tick; a tick's t_s is tick x period
        assert state["t_s"] == cols["t_s"][-1]
        assert abs(cols["t_s"][0] - cols["tick"][0] * 1e-3) < 1e-9 and cols["tick"][0] == state["tick0"]
    finally:
        r.stop()
