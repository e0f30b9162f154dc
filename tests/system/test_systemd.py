"""The service unit: systemd accepts it, and it says what the daemon relies on."""

import os
import re
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import pytest

UNIT = Path(__file__).resolve().parents[2] / "systemd" / "ssgmt-rt.service"


def _service() -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    section = None
    for line in UNIT.read_text().splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        if line.startswith("["):
            section = line.strip("[]")
            continue
        key, _, value = line.partition("=")
        out.setdefault(f"{section}.{key}", []).append(value)
    return out


def _installed_copy(tmp_path: Path) -> Path:
    """The unit with ExecStart's binary pointed at this environment's `ssgmt` (verify checks that
    the executable exists; /opt/ssgmt-rt is where the README installs it). Nothing else changes."""
    exe = shutil.which("ssgmt") or sys.executable
    text = UNIT.read_text().replace("/opt/ssgmt-rt/bin/ssgmt", exe)
    path = tmp_path / UNIT.name
    path.write_text(text)
    return path


def test_unit_declares_notify_watchdog_restart_runtime_dir_and_limits():
    s = _service()
    assert s["Service.Type"] == ["notify"]
    assert s["Service.Restart"] == ["on-failure"]
    assert s["Service.KillSignal"] == ["SIGTERM"]
    assert re.fullmatch(r"\d+s", s["Service.WatchdogSec"][0])
    assert s["Service.RuntimeDirectory"] == ["ssgmt-rt"]
    assert s["Service.LimitMEMLOCK"] == ["infinity"]
    assert int(s["Service.LimitRTPRIO"][0]) >= 50
    assert s["Service.NoNewPrivileges"] == ["yes"] and s["Service.ProtectSystem"] == ["strict"]
    assert s["Service.RestrictRealtime"] == ["no"]  # real time is the point


def test_exec_start_is_a_command_of_the_cli():
    from ssgmt_rt.cli import build_parser

    argv = _service()["Service.ExecStart"][0].split()
    assert argv[0].endswith("/ssgmt")
    args = build_parser().parse_args(argv[1:])
    assert args.command == "run" and args.config == "/etc/ssgmt-rt/config.yaml"


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed")
def test_systemd_analyze_verify_accepts_the_unit(tmp_path):
    path = _installed_copy(tmp_path)
    r = subprocess.run(["systemd-analyze", "verify", str(path)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert "ssgmt-rt.service" not in r.stderr, r.stderr  # no warnings about our unit


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed")
def test_hardening_exposure_is_low(tmp_path):
    path = _installed_copy(tmp_path)
    r = subprocess.run(
        ["systemd-analyze", "security", "--offline=yes", str(path)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    if "--offline" in r.stderr and r.returncode != 0:
        pytest.skip("this systemd-analyze has no --offline")
    m = re.search(r"Overall exposure level for \S+: ([0-9.]+)", r.stdout + r.stderr)
    assert m, r.stdout + r.stderr
    assert float(m.group(1)) <= 3.0


def test_notifier_speaks_the_sd_notify_protocol(tmp_path):
    from ssgmt_rt.service.notify import Notifier

    assert not Notifier({}).enabled and Notifier({}).ready("x") is False  # no socket: no-op
    n = Notifier({"NOTIFY_SOCKET": "@ssgmt-test", "WATCHDOG_USEC": "500000", "WATCHDOG_PID": "1"})
    assert n.address == "\0ssgmt-test" and n.watchdog_s is None  # not our pid
    path = tmp_path / "n.sock"
    rx = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    rx.bind(str(path))
    rx.settimeout(1)
    n = Notifier({"NOTIFY_SOCKET": str(path), "WATCHDOG_USEC": "400000", "WATCHDOG_PID": str(os.getpid())})
    assert n.watchdog_s == 0.4
    assert n.ready("running") and n.watchdog() and n.stopping("bye")
    got = [rx.recv(4096).decode() for _ in range(3)]
    assert got[0].startswith("READY=1\nSTATUS=running\nMAINPID=")
    assert got[1] == "WATCHDOG=1" and got[2] == "STOPPING=1\nSTATUS=bye"
    rx.close()
    n.close()


TEMPLATE = UNIT.parent / "ssgmt-rt@.service"


def test_the_template_unit_is_the_single_unit_per_axis():
    single = _service()
    global UNIT
    saved, UNIT = UNIT, TEMPLATE
    try:
        t = _service()
    finally:
        UNIT = saved
    assert t["Service.ExecStart"] == ["/opt/ssgmt-rt/bin/ssgmt run --config /etc/ssgmt-rt/%i.yaml"]
    assert t["Service.RuntimeDirectory"] == ["ssgmt-rt/%i"] and t["Service.StateDirectory"] == ["ssgmt-rt/%i"]
    differ = {k for k in set(single) | set(t) if single.get(k) != t.get(k)}
    assert differ == {
        "Unit.Description",
        "Service.ExecStart",
        "Service.RuntimeDirectory",
        "Service.StateDirectory",
    }, differ


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed")
def test_systemd_analyze_verify_accepts_the_template_instantiated(tmp_path):
    exe = shutil.which("ssgmt") or sys.executable
    path = tmp_path / "ssgmt-rt@.service"
    path.write_text(TEMPLATE.read_text().replace("/opt/ssgmt-rt/bin/ssgmt", exe))
    r = subprocess.run(
        ["systemd-analyze", "verify", f"{path}:ssgmt-rt@x.service"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 0, r.stderr
    assert "ssgmt-rt@" not in r.stderr, r.stderr  # no warning about the instance x
