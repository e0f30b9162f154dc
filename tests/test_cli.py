"""The CLI frame: the command → module table matches what the modules register, and a command
imports only its own module (so `ssgmt status` starts fast)."""

import argparse
import importlib
import subprocess
import sys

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
    code = ("import sys; from ssgmt_rt import cli; cli.build_parser(['status']); "
            "print(sorted(m for m in sys.modules if m.startswith(('scipy', 'ssgmt_rt.control'))))")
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
    out = subprocess.run([sys.executable, "-m", "ssgmt_rt", "characterize", "--config", str(bad)],
                         capture_output=True, text=True)
    assert out.returncode == 2
    assert "rig.seed" in out.stderr and "Traceback" not in out.stderr
