"""Hostile configurations of files, paths and sockets, against real daemon processes on the simulated
rig (tests/daemon_harness.py): one daemon per configuration (an exclusive lock per endpoint, held
for the daemon's life), files and paths the daemon must not delete, chmod or overwrite, and the
roles decided per socket (an IPC command socket beside a CurveZMQ TCP telemetry socket)."""

from __future__ import annotations

import os
import signal
import socket
import stat
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path

import pytest
import yaml

from daemon_harness import Running, env, free_port, nodeid, record, run_cli, sim_config
from ssgmt_rt.service.client import Client, DaemonError
from ssgmt_rt.cli.daemon import wait_ready
from ssgmt_rt.service.security import OBSERVER, OPERATOR, generate_keys

ONE = "hostile: one daemon per configuration"
FILES = "hostile: files and paths"
ROLES = "hostile: roles per socket"


def mode(p) -> int:
    return stat.S_IMODE(os.lstat(p).st_mode)


def identity(p) -> tuple[int, int]:
    st = os.lstat(p)
    return st.st_dev, st.st_ino


def write_config(tmp: Path, cfg: dict, name: str = "daemon.yaml") -> Path:
    tmp.mkdir(parents=True, exist_ok=True)
    path = tmp / name
    path.write_text(yaml.safe_dump(cfg, sort_keys=False))
    return path


def refused_run(path: Path, tmp: Path) -> str:
    """``ssgmt run --config PATH`` as typed, expected to refuse: exit 2 with one error line (no
    traceback); the line, with ``tmp`` shown as <tmp>."""
    r = run_cli("run", "--config", str(path), check=False, subprocess_=True, env=env(), timeout_s=90)
    assert r.returncode == 2, (r.returncode, r.stdout, r.stderr)
    assert "Traceback" not in r.stderr and "internal" not in r.stderr, r.stderr
    errors = [ln for ln in r.stderr.splitlines() if "error:" in ln]
    assert len(errors) == 1, r.stderr
    return errors[0]


def shown(line: str, tmp: Path) -> str:
    return line.replace(str(tmp), "<tmp>")


# --------------------------------------------------------------------------------------------------
# One daemon per configuration
# --------------------------------------------------------------------------------------------------


def test_a_stopped_daemon_keeps_its_configuration_and_a_killed_one_frees_it(tmp_path, request):
    a = Running(tmp_path / "a")
    run = Path(a.config["daemon"]["runtime_dir"])
    sockets = {n: identity(run / n) for n in ("command.sock", "telemetry.sock")}
    try:
        a.proc.send_signal(signal.SIGSTOP)  # A cannot answer a ping now
        try:
            line = refused_run(a.cfg_path, tmp_path)
        finally:
            a.proc.send_signal(signal.SIGCONT)
        assert f"pid {a.proc.pid}" in line and str(run / "command.sock.lock") in line, line
        assert "daemon.command_endpoint" in line
        # A is untouched: its socket files are the ones it bound, and it still answers
        assert {n: identity(run / n) for n in sockets} == sockets
        assert a.client.status()["daemon"]["pid"] == a.proc.pid
        record(
            ONE,
            "second `ssgmt run` on the configuration of a stopped (SIGSTOP) daemon",
            nodeid(request),
            f"exit 2: `{shown(line, tmp_path)}`; A's sockets untouched, it answers after SIGCONT",
        )
        # killed: the kernel drops its lock; the stale sockets it left are replaced by the next one
        a.proc.kill()
        a.proc.wait(10)
        assert (run / "command.sock").exists()  # left behind by SIGKILL
    finally:
        a.stop()
    b = Running(tmp_path / "b", config=a.config)
    try:
        assert b.client.status()["daemon"]["pid"] == b.proc.pid
        assert (run / "command.sock.lock").read_text().strip() == str(b.proc.pid)
    finally:
        assert b.stop() == 0
    assert not (run / "command.sock").exists() and not (run / "command.sock.lock").exists()
    record(
        ONE,
        "the daemon was killed (SIGKILL): stale sockets and lock file left",
        nodeid(request),
        "the next `ssgmt run` takes the lock and replaces the stale sockets; it removes "
        "both (and its lock files) at exit",
    )


def test_two_daemons_started_at_once_exactly_one_is_ready(tmp_path, request):
    cfg = sim_config(tmp_path)
    path = write_config(tmp_path, cfg)
    logs = [open(tmp_path / f"daemon{i}.log", "w+") for i in range(2)]
    procs = [
        subprocess.Popen(
            [sys.executable, "-m", "ssgmt_rt", "run", "--config", str(path)],
            stdout=log,
            stderr=subprocess.STDOUT,
            env=env(),
        )
        for log in logs
    ]
    run = tmp_path / "run"
    client = Client(f"ipc://{run}/command.sock", f"ipc://{run}/telemetry.sock", timeout_s=5)
    try:
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline and all(p.poll() is None for p in procs):
            time.sleep(0.05)
        codes = [p.poll() for p in procs]
        assert codes.count(2) == 1 and codes.count(None) == 1, codes
        loser = codes.index(2)
        winner = procs[1 - loser]
        st = wait_ready(client, winner, 60)
        assert st["daemon"]["pid"] == winner.pid
        logs[loser].seek(0)
        text = logs[loser].read()
        line = next(ln for ln in text.splitlines() if "error:" in ln)
        assert "another daemon" in line and f"pid {winner.pid}" in line and ".sock.lock" in line, text
        assert "Traceback" not in text and "ready" not in text
    finally:
        for p in procs:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
                p.wait(20)
        client.close()
        for log in logs:
            log.close()
    assert winner.returncode == 0
    record(
        ONE,
        "two `ssgmt run` on one configuration started at the same moment",
        nodeid(request),
        f"exactly one is ready; the other exits 2: `{shown(line, tmp_path)}`",
    )


def test_a_daemon_exiting_removes_only_the_sockets_it_made(tmp_path, request):
    a = Running(tmp_path)
    run = tmp_path / "run"
    others = []
    try:
        # while A is stopped its socket files are replaced by another server's (B's) sockets
        a.proc.send_signal(signal.SIGSTOP)
        for name in ("command.sock", "telemetry.sock"):
            os.rename(run / name, run / f"{name}.a")
            s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            s.bind(str(run / name))
            s.listen()
            others.append((name, s, identity(run / name)))
        a.proc.send_signal(signal.SIGCONT)
    finally:
        assert a.stop() == 0
    try:
        for name, _, ident in others:
            assert identity(run / name) == ident, name  # B's sockets survive A's exit
        assert not (run / "command.sock.lock").exists()  # A's own lock files are gone
    finally:
        for _, s, _ in others:
            s.close()
    record(
        ONE,
        "the daemon exits after its socket paths were taken by another server",
        nodeid(request),
        "exit 0; it unlinks only the socket files it bound (same inode): the "
        "other server's sockets are intact",
    )


def test_an_explicit_ipc_endpoint_outside_the_runtime_dir_is_locked_too(tmp_path, request):
    shared = tmp_path / "shared"
    shared.mkdir(mode=0o700)
    cmd = f"ipc://{shared}/cmd.sock"
    a = Running(
        tmp_path / "a", command_endpoint=cmd, client_factory=lambda c: Client(cmd, None, timeout_s=10)
    )
    try:
        # another configuration (its own runtime dir) naming the same command socket
        cfg = sim_config(tmp_path / "b", command_endpoint=cmd)
        line = refused_run(write_config(tmp_path / "b", cfg), tmp_path)
        assert f"pid {a.proc.pid}" in line and f"{shared}/cmd.sock.lock" in line, line
        assert a.client.status()["daemon"]["pid"] == a.proc.pid
    finally:
        assert a.stop() == 0
    record(
        ONE,
        "two configurations (own runtime dirs) with one explicit IPC command endpoint",
        nodeid(request),
        f"the second exits 2: `{shown(line, tmp_path)}`",
    )


# --------------------------------------------------------------------------------------------------
# Files and paths
# --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "key,kind",
    [
        ("command_endpoint", "regular file"),
        ("telemetry_endpoint", "symbolic link"),
        ("command_endpoint", "directory"),
    ],
)
def test_an_ipc_endpoint_onto_an_existing_file_is_refused_and_the_file_kept(tmp_path, request, key, kind):
    data = tmp_path / "data"
    data.mkdir()
    keep = data / "file.txt"
    keep.write_text("results of a week\n")
    target = {"regular file": keep, "symbolic link": data / "link.sock", "directory": data / "sub"}[kind]
    if kind == "symbolic link":
        target.symlink_to(keep)
    elif kind == "directory":
        target.mkdir()
    line = refused_run(write_config(tmp_path, sim_config(tmp_path, **{key: f"ipc://{target}"})), tmp_path)
    assert f"daemon.{key}: ipc://{target}" in line and f"is a {kind}" in line, line
    assert "refusing to replace it" in line
    assert keep.read_text() == "results of a week\n"
    assert {"symbolic link": target.is_symlink, "directory": target.is_dir, "regular file": target.is_file}[
        kind
    ]()
    assert sorted(p.name for p in (tmp_path / "run").iterdir()) == []  # nothing bound, no lock left
    record(
        FILES,
        f"an IPC endpoint onto an existing {kind}",
        nodeid(request),
        f"exit 2: `{shown(line, tmp_path)}`; the file is intact",
    )


def test_a_shared_sticky_runtime_dir_and_the_system_tmp_are_used_without_chmod(tmp_path, request):
    run = tmp_path / "run"
    run.mkdir()
    os.chmod(run, 0o1777)
    tmp_dir = Path(tempfile.gettempdir())
    tmp_mode = mode(tmp_dir)
    tel = f"ipc://{tmp_dir}/ssgmt-hostile-{uuid.uuid4().hex[:8]}.sock"
    tel_path = Path(tel[len("ipc://") :])
    d = Running(
        tmp_path,
        telemetry_endpoint=tel,
        client_factory=lambda c: Client(f"ipc://{run}/command.sock", tel, timeout_s=10),
    )
    try:
        assert mode(run) == 0o1777 and mode(tmp_dir) == tmp_mode
        assert mode(run / "command.sock") == 0o600 and mode(tel_path) == 0o600
        with d.client.subscribe(["state"]) as sub:  # the socket in /tmp works
            assert sub.next(5.0) is not None
    finally:
        assert d.stop() == 0
    assert mode(run) == 0o1777 and mode(tmp_dir) == tmp_mode
    assert not tel_path.exists() and not Path(f"{tel_path}.lock").exists()
    record(
        FILES,
        "runtime dir of mode 1777; an explicit endpoint in the system temporary directory",
        nodeid(request),
        f"used as they are (modes 1777 and {tmp_mode:04o} unchanged); the socket files 0600; removed at exit",
    )


def test_a_world_writable_runtime_dir_without_sticky_bit_is_refused_unchanged(tmp_path, request):
    run = tmp_path / "run"
    run.mkdir()
    os.chmod(run, 0o777)
    line = refused_run(write_config(tmp_path, sim_config(tmp_path)), tmp_path)
    assert f"daemon.runtime_dir: {run}: mode 0777 lets other users replace the sockets" in line
    assert mode(run) == 0o777 and list(run.iterdir()) == []
    record(
        FILES,
        "runtime dir of mode 0777 (no sticky bit)",
        nodeid(request),
        f"exit 2: `{shown(line, tmp_path)}`; the mode is unchanged",
    )


@pytest.mark.parametrize(
    "case", ["same explicit endpoint", "the default telemetry socket", "tcp wildcard and loopback"]
)
def test_identical_endpoints_are_refused_at_config_load_naming_both_keys(tmp_path, request, case):
    run = tmp_path / "run"
    port = free_port()
    daemon = {
        "same explicit endpoint": {
            "command_endpoint": f"ipc://{tmp_path}/x.sock",
            "telemetry_endpoint": f"ipc://{tmp_path}/x.sock",
        },
        "the default telemetry socket": {"command_endpoint": f"ipc://{run}/telemetry.sock"},
        "tcp wildcard and loopback": {
            "command_endpoint": f"tcp://*:{port}",
            "telemetry_endpoint": f"tcp://127.0.0.1:{port}",
        },
    }[case]
    cfg = sim_config(tmp_path, **daemon)
    cfg["security"] = {"insecure": True}
    path = write_config(tmp_path, cfg)
    if case == "same explicit endpoint":
        line = refused_run(path, tmp_path)  # `ssgmt run` as typed
    else:  # a client command reads it the same way
        r = run_cli("status", "--config", str(path), check=False)
        assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
        line = r.stderr.strip()
        assert len(line.splitlines()) == 1
    assert "daemon.command_endpoint: " in line and "is the same socket as daemon.telemetry_endpoint" in line
    if case == "the default telemetry socket":
        assert "the default" in line
    assert not run.exists()  # refused before anything was made
    record(
        FILES,
        f"identical command and telemetry endpoints ({case})",
        nodeid(request),
        f"refused at config load: `{shown(line, tmp_path)}`",
    )


@pytest.fixture(scope="module")
def composite(tmp_path_factory):
    """The composite controller on small stand-in models (no calibration): it can save models."""
    from ssgmt_rt.control.params import save_models
    from standins_models import tiny_models

    tmp = tmp_path_factory.mktemp("save")
    models = tmp / "tiny.npz"
    save_models(tiny_models(), models)
    d = Running(tmp, models=str(models), controller_factory="")
    yield d
    d.stop()


def test_save_models_never_overwrites_a_foreign_file(composite, request):
    d = composite
    config = d.cfg_path.read_bytes()
    r = d.cli("save-models", str(d.cfg_path), check=False)  # its own YAML config
    assert (
        r.returncode == 2
        and f"save_models: path: {d.cfg_path} exists and is not a parameter file" in r.stderr
        and "refusing to overwrite it" in r.stderr
    ), r.stderr
    assert d.cfg_path.read_bytes() == config
    fake = d.tmp / "notes.npz"  # a model-looking name
    fake.write_text("not ours")
    r2 = d.cli("save-models", str(fake), check=False)
    assert r2.returncode == 2 and "is not a parameter file" in r2.stderr
    assert fake.read_text() == "not ours"
    r3 = d.cli("save-models", str(d.tmp), check=False)  # a directory
    assert r3.returncode == 2 and "is not a regular file" in r3.stderr
    # a parameter file is ours: replacing it is what save-models is for
    out = d.tmp / "again.npz"
    first = d.client.save_models(out)["sha256"]
    assert d.client.save_models(out)["path"] == str(out) and first
    assert d.client.status()["state"] == "idle"
    line = r.stderr.strip().replace(str(d.tmp), "<tmp>")
    record(
        FILES,
        "`ssgmt save-models` onto the daemon's YAML config, a non-model .npz, a directory",
        nodeid(request),
        f"exit 2: `{line}`; files intact; an existing parameter file is replaced",
    )


def test_save_models_paths_relative_to_the_state_dir_and_no_directory_made(composite, request):
    from ssgmt_rt.control.params import load_models

    d = composite
    state = Path(d.config["daemon"]["state_dir"])
    cwd_before = sorted(os.listdir("."))
    r = d.cli("save-models", "mine.npz")
    assert f"path={state / 'mine.npz'}" in r.stdout, r.stdout
    load_models(state / "mine.npz")
    assert sorted(os.listdir(".")) == cwd_before  # not the working directory
    with pytest.raises(DaemonError) as e:
        d.client.save_models("new/mine.npz")
    assert e.value.code == "bad_argument"
    assert f"the directory {state / 'new'} does not exist (not created" in e.value.message
    assert f"a relative path is in the state directory {state}" in e.value.message
    assert not (state / "new").exists()
    missing = d.tmp / "nowhere" / "deeper"
    r2 = d.cli("save-models", str(missing / "m.npz"), check=False)
    assert r2.returncode == 2 and f"the directory {missing} does not exist" in r2.stderr
    assert not (d.tmp / "nowhere").exists()
    record(
        FILES,
        "`ssgmt save-models` with a relative path; into a directory that does not exist",
        nodeid(request),
        "relative: in daemon.state_dir, the reply gives the absolute path; a "
        "missing directory is refused (bad_argument naming it), not created",
    )


# --------------------------------------------------------------------------------------------------
# Roles per socket
# --------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def keys(tmp_path_factory):
    k = tmp_path_factory.mktemp("keys") / "keys"
    generate_keys("server", k, "server")
    generate_keys("alice", k, OPERATOR)
    generate_keys("bob", k, OBSERVER)
    return k


def test_ipc_commands_work_beside_a_curve_tcp_telemetry_socket(tmp_path, keys, request):
    tel = f"tcp://127.0.0.1:{free_port()}"
    cfg = sim_config(tmp_path, telemetry_endpoint=tel)
    # the configuration's client key is an observer's: on IPC it does not matter
    cfg["security"] = {"keys_dir": str(keys), "client_key": str(keys / "clients" / "bob.key_secret")}
    d = Running(tmp_path, config=cfg)
    try:
        r = d.cli("arm")  # over IPC, as typed
        assert "forbidden" not in r.stdout + r.stderr
        d.wait_state("armed")
        d.cli("disarm")
        d.wait_state("idle")
        assert d.client.status()["daemon"]["requests_forbidden"] == 0
        # telemetry over TCP: an allow-listed observer gets it, a plain client gets nothing
        bob = Client.from_config(cfg, key_file=str(keys / "clients" / "bob.key_secret"), timeout_s=5)
        plain = Client(d.client.command_endpoint, tel, timeout_s=5)
        try:
            with bob.subscribe(["state"]) as sub, plain.subscribe(["state"]) as nosub:
                assert sub.next(5.0) is not None
                assert nosub.next(1.0) is None
        finally:
            bob.close()
            plain.close()
    finally:
        assert d.stop() == 0
    record(
        ROLES,
        "CurveZMQ TCP telemetry (keys) beside the default IPC command socket",
        nodeid(request),
        "IPC commands are an operator's (`ssgmt arm`, `setpoint`, `disarm` "
        "work, none forbidden); TCP telemetry reaches allow-listed keys only",
    )


def test_tcp_command_roles_beside_an_ipc_telemetry_socket(tmp_path, keys, request):
    cmd = f"tcp://127.0.0.1:{free_port()}"
    cfg = sim_config(tmp_path, command_endpoint=cmd)
    cfg["security"] = {"keys_dir": str(keys)}
    d = Running(
        tmp_path,
        config=cfg,
        client_factory=lambda c: Client.from_config(
            c, key_file=str(keys / "clients" / "alice.key_secret"), timeout_s=10
        ),
    )
    try:
        r = d.cli("arm", "--key", str(keys / "clients" / "bob.key_secret"), check=False)
        assert r.returncode == 2 and "forbidden: arm: needs the operator role" in r.stderr, r.stderr
        d.client.arm()  # alice, an operator
        d.wait_state("armed")
        d.client.disarm()
        with d.client.subscribe(["state"]) as sub:  # IPC telemetry: no CURVE on it
            assert sub.next(5.0) is not None
    finally:
        assert d.stop() == 0
    record(
        ROLES,
        "CurveZMQ TCP command socket beside the default IPC telemetry socket",
        nodeid(request),
        "TCP commands get their key's role (an observer's `arm` is forbidden, "
        "an operator's works); the IPC telemetry reaches a client holding keys",
    )
