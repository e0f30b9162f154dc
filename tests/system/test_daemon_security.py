"""Access control on the real daemon (``ssgmt run`` in a process): TCP only with CurveZMQ; an unknown
key gets nothing (no reply, no telemetry); an observer reads status and telemetry but cannot
command; TCP without keys is refused at start unless ``security.insecure: true`` (then a warning);
IPC sockets in the runtime directory with restrictive permissions. The CLI as a user types it
(``--key FILE``)."""

from __future__ import annotations

import os
import stat

import pytest
import zmq

from daemon_harness import Running, free_port, nodeid, record, run_cli, sim_config
from ssgmt_rt.service.client import Client, DaemonError, DaemonUnavailable
from ssgmt_rt.service.security import ClientKeys, OBSERVER, OPERATOR, generate_keys, load_client_keys


def mode(p) -> int:
    return stat.S_IMODE(os.stat(p).st_mode)


@pytest.fixture(scope="module")
def tcp_daemon(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("curve")
    keys = tmp / "keys"
    generate_keys("server", keys, "server")
    generate_keys("alice", keys, OPERATOR)
    generate_keys("bob", keys, OBSERVER)
    cmd, tel = f"tcp://127.0.0.1:{free_port()}", f"tcp://127.0.0.1:{free_port()}"
    cfg = sim_config(tmp, command_endpoint=cmd, telemetry_endpoint=tel)
    cfg["security"] = {"keys_dir": str(keys)}
    alice = load_client_keys(keys, "alice")
    d = Running(tmp, config=cfg, client_factory=lambda c: Client(cmd, tel, timeout_s=10, curve=alice))
    d.keys = keys
    yield d
    d.stop()


def test_an_observer_reads_but_cannot_command(tcp_daemon, request):
    d = tcp_daemon
    bob = Client(
        d.client.command_endpoint,
        d.client.telemetry_endpoint,
        timeout_s=5,
        curve=load_client_keys(d.keys, "bob"),
    )
    try:
        st = bob.status()
        assert st["state"] == "idle" and st["security"]["curve"] is True
        assert bob.ping()["pong"] is True and "supervisor" in bob.get_params()
        applied0 = st["supervisor"]["commands_applied"]
        for cmd, args in (
            ("arm", {}),
            ("setpoint", {"um": 40}),
            ("shutdown", {}),
            ("set_params", {"params": {"ki_a_per_um_s": 0.1}}),
            ("debug_stall", {"seconds": 1}),
        ):
            with pytest.raises(DaemonError) as ei:
                bob.call(cmd, **args)
            assert ei.value.code == "forbidden", ei.value
            assert (
                f"{cmd}: needs the operator role; this client (observer:bob) is an observer"
                in ei.value.message
            )
        st = bob.status()
        assert st["state"] == "idle" and st["supervisor"]["commands_applied"] == applied0
        assert st["daemon"]["requests_forbidden"] >= 5 and st["daemon"]["pid"] == d.proc.pid
        with bob.subscribe(["state"]) as sub:  # telemetry is an observer's right
            m = sub.next(5.0)
            assert m is not None and m["topic"] == "state" and m["n"] > 0
        # the CLI as typed, with the observer's key file: status works, arm is refused (exit 2)
        bob_key = str(d.keys / "clients" / "bob.key_secret")
        r = run_cli("status", "--json", "--key", bob_key, "--config", str(d.cfg_path))
        assert '"state": "idle"' in r.stdout
        r = run_cli("arm", "--key", bob_key, "--config", str(d.cfg_path), check=False)
        assert r.returncode == 2 and "forbidden: arm: needs the operator role" in r.stderr
        # the operator's key commands
        alice_key = str(d.keys / "clients" / "alice.key_secret")
        run_cli("arm", "--key", alice_key, "--config", str(d.cfg_path))
        assert d.client.status()["state"] == "armed"
        d.client.disarm()
        d.wait_state("idle")
    finally:
        bob.close()
    record(
        "access",
        "observer key sends a command",
        nodeid(request),
        "reply `forbidden` naming the role; commands_applied unchanged, state idle; status, "
        "ping, get_params and telemetry served; the operator's key arms",
    )


def test_an_unknown_key_gets_nothing(tcp_daemon, request):
    d = tcp_daemon
    server_pub = load_client_keys(d.keys, "alice").server_public
    pub, sec = zmq.curve_keypair()
    stranger = Client(
        d.client.command_endpoint,
        d.client.telemetry_endpoint,
        timeout_s=1.0,
        curve=ClientKeys(pub, sec, server_pub),
    )
    plain = Client(d.client.command_endpoint, d.client.telemetry_endpoint, timeout_s=0.5)
    try:
        st0 = d.client.status()
        denied0, served0 = st0["security"]["denied"], st0["daemon"]["requests"]
        for c in (stranger, plain):
            with pytest.raises(DaemonUnavailable):
                c.status()
        with pytest.raises(DaemonUnavailable):
            stranger.arm()
        with stranger.subscribe(["state", "event", "stats"]) as sub:
            assert sub.next(1.0) is None  # not even telemetry
        st = d.client.status()
        assert st["state"] == "idle" and st["security"]["denied"] > denied0
        assert st["daemon"]["requests"] == served0 + 1  # none of theirs reached the handler
    finally:
        stranger.close()
        plain.close()
    record(
        "access",
        "unknown CurveZMQ key / no CURVE at all",
        nodeid(request),
        f"no reply and no telemetry (ZAP refused {st['security']['denied'] - denied0} handshakes); "
        "state idle",
    )


def test_tcp_without_keys_is_refused_at_start(tmp_path, request):
    cfg = sim_config(tmp_path, command_endpoint=f"tcp://127.0.0.1:{free_port()}")
    import yaml

    path = tmp_path / "tcp.yaml"
    path.write_text(yaml.safe_dump(cfg))
    from daemon_harness import env

    r = run_cli(
        "run",
        "--config",
        str(path),
        check=False,
        subprocess_=True,
        env=env({"SSGMT_KEYS_DIR": str(tmp_path / "no-keys-here")}),
    )
    assert r.returncode == 2
    assert "daemon.command_endpoint: tcp://127.0.0.1:" in r.stderr and "TCP needs CurveZMQ keys" in r.stderr
    first = next(ln for ln in r.stderr.splitlines() if "error:" in ln).replace(str(tmp_path), "<tmp>")
    assert not (tmp_path / "run" / "telemetry.sock").exists()  # nothing was bound
    cfg["security"] = {"keys_dir": str(tmp_path / "nokeys")}
    path.write_text(yaml.safe_dump(cfg))
    r = run_cli("run", "--config", str(path), check=False)
    assert r.returncode == 2 and "security.keys_dir: " in r.stderr and "no such key directory" in r.stderr
    line = next(ln for ln in r.stderr.splitlines() if "error:" in ln).replace(str(tmp_path), "<tmp>")
    record(
        "access",
        "TCP endpoint without keys",
        nodeid(request),
        f"`ssgmt run` exits 2: `{first}`; with a keys_dir that does not exist: `{line}`",
    )


def test_insecure_tcp_starts_with_a_warning_and_ipc_sockets_are_private(tmp_path, request):
    run = tmp_path / "run"
    run.mkdir(mode=0o750)  # as systemd's RuntimeDirectoryMode=0750 makes it
    os.chmod(run, 0o750)
    cmd = f"tcp://127.0.0.1:{free_port()}"
    cfg = sim_config(tmp_path, command_endpoint=cmd, telemetry_endpoint=f"ipc://{run}/telemetry.sock")
    cfg["security"] = {"insecure": True}
    d = Running(
        tmp_path,
        config=cfg,
        client_factory=lambda c: Client(cmd, f"ipc://{run}/telemetry.sock", timeout_s=10),
    )
    try:
        st = d.client.status()
        w = st["security"]["warnings"]
        assert st["security"] == {**st["security"], "curve": False, "insecure": True}
        assert len(w) == 1 and "WITHOUT CurveZMQ" in w[0] and w[0] in st["loop"]["warnings"]
        assert "WITHOUT CurveZMQ" in d.log()
        # group members (the service's group) may connect; others may not; the dir stays 0750
        assert mode(run / "telemetry.sock") == 0o660 and mode(run) == 0o750
    finally:
        d.stop()
    record(
        "access",
        "TCP with `security.insecure: true`",
        nodeid(request),
        "starts; the warning is logged and shown in status (security.warnings, loop.warnings)",
    )


def test_default_ipc_sockets_are_0600_in_a_0700_runtime_dir(tmp_path, request):
    d = Running(tmp_path)
    try:
        run = tmp_path / "run"
        assert mode(run) == 0o700
        for name in ("command.sock", "telemetry.sock"):
            assert stat.S_ISSOCK(os.stat(run / name).st_mode) and mode(run / name) == 0o600
        assert d.client.status()["security"]["curve"] is False
    finally:
        d.stop()
    record(
        "access",
        "IPC endpoints (the default)",
        nodeid(request),
        "runtime dir created 0700, command.sock and telemetry.sock 0600 (0660 in a 0750 "
        "service dir: test_insecure_tcp_starts_with_a_warning_and_ipc_sockets_are_private)",
    )
