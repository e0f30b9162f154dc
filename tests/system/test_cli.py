"""The CLI frame: the command → module table matches what the modules register, and a command
imports only its own module (so `ssgmt status` starts fast)."""

import argparse
import importlib
import subprocess
import sys

import pytest

from ssgmt_rt import cli


def test_command_table_matches_the_modules():
    registered = {}
    for module in cli.COMMAND_MODULES:
        parser = argparse.ArgumentParser()
        sub = parser.add_subparsers()
        parent = argparse.ArgumentParser(add_help=False)
        parent.add_argument("--config")
        importlib.import_module(module).register(sub, parent)
        for name in sub.choices:
            registered[name] = module
    assert registered == cli.COMMANDS


def test_a_daemon_command_does_not_import_the_control_core():
    code = (
        "import sys; from ssgmt_rt import cli; cli.build_parser(['status']); "
        "print(sorted(m for m in sys.modules if m.startswith(('scipy', 'ssgmt_rt.control'))))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_help_lists_every_command():
    out = subprocess.run([sys.executable, "-m", "ssgmt_rt", "--help"], capture_output=True, text=True)
    assert out.returncode == 0
    for name in cli.COMMANDS:
        assert name in out.stdout


def test_user_errors_are_one_line_with_exit_2(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("rig: {driver: sim, seed: -1}\n")
    out = subprocess.run(
        [sys.executable, "-m", "ssgmt_rt", "characterize", "--config", str(bad)],
        capture_output=True,
        text=True,
    )
    assert out.returncode == 2
    assert "rig.seed" in out.stderr and "Traceback" not in out.stderr


class _FakeDaemon:
    """What _once_more_after_a_stall sees of a client: status and reset (a stand-in for the
    retry's logic; test_the_demo_as_a_user_types_it runs the demo on a real daemon)."""

    def __init__(self, fault):
        self.state, self.fault, self.resets = "fault", fault, 0

    def status(self):
        return {"state": self.state, "fault": self.fault}

    def reset(self):
        self.resets += 1
        self.state, self.fault = "idle", None


def test_the_demo_runs_once_more_after_a_host_stall_but_not_after_another_fault(capsys):
    from ssgmt_rt.service.client import DaemonError
    from ssgmt_rt.cli.daemon import _once_more_after_a_stall

    calls = []

    def run_stalled_once():
        calls.append(1)
        if len(calls) == 1:
            raise DaemonError("illegal_state", "stop is allowed in state running; the state is fault")
        return "result"

    c = _FakeDaemon("loop.deadline_misses: 100 consecutive deadline misses (limit 100) at t=9.5 s")
    assert _once_more_after_a_stall(c, run_stalled_once) == "result"
    assert c.resets == 1 and len(calls) == 2
    assert "stalled the loop" in capsys.readouterr().err

    def always_stalls():
        c.state, c.fault = "fault", "loop.deadline_misses: 100 consecutive"
        raise DaemonError("illegal_state", "the state is fault")

    c = _FakeDaemon(None)
    with pytest.raises(DaemonError):  # a second stall: reported, not retried again
        _once_more_after_a_stall(c, always_stalls)
    assert c.resets == 1

    c = _FakeDaemon("sensor.range: lockin_r_v = 9 V outside [0, 2] V")
    with pytest.raises(DaemonError):  # any other fault: reported at once
        _once_more_after_a_stall(c, lambda: (_ for _ in ()).throw(DaemonError("illegal_state", "x")))
    assert c.resets == 0


@pytest.mark.slow
def test_the_demo_as_a_user_types_it(tmp_path):
    """README's first command: `ssgmt demo` starts the daemon on the simulated rig, tracks the 3 Hz
    sine, prints the figures, stops the daemon and exits 0 (--json for the figures)."""
    import json

    out = subprocess.run(
        ["ssgmt", "demo", "--json"], capture_output=True, text=True, timeout=900, cwd=tmp_path
    )
    assert out.returncode == 0, out.stderr[-2000:]
    rep = json.loads(out.stdout)
    assert rep["tracking_vs_laser"]["rrms_pct"] < 1.0
    assert rep["telemetry"]["lost_ticks"] == 0 and rep["telemetry"]["gaps"] == 0
    assert rep["daemon_exit"] == 0 and rep["loop"]["ticks"] > 5000
