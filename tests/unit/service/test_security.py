"""Access control (ssgmt_rt.service.security): keys and `ssgmt keys`, the endpoint policy, private IPC, and
real ZeroMQ over tcp://127.0.0.1 with CurveZMQ: an unknown key gets nothing, an observer reads
telemetry and status but cannot command (a stand-in ROUTER server using the role lookup)."""

from __future__ import annotations

import json
import logging
import os
import stat
import threading

import pytest
import zmq
import zmq.auth
from zmq.utils.monitor import recv_monitor_message

from ssgmt_rt.cli import main as cli_main
from ssgmt_rt.config import ConfigError
from ssgmt_rt.service.protocol import decode_request, encode_error, encode_ok, encode_request, unpackb
from ssgmt_rt.service.security import (
    FORBIDDEN,
    OBSERVER,
    OBSERVER_COMMANDS,
    OPERATOR,
    AccessDenied,
    KeySet,
    RoleAuthenticator,
    SecurityConfig,
    allow_key,
    authorize,
    bind_ipc,
    check_endpoints,
    generate_keys,
    load_client_keys,
    load_keyset,
    make_curve_client,
    message_role,
    prepare_runtime_dir,
    secure_bind,
)


def mode(p) -> int:
    return stat.S_IMODE(os.stat(p).st_mode)


@pytest.fixture
def keys_dir(tmp_path):
    d = tmp_path / "keys"
    generate_keys("server", d, "server")
    generate_keys("alice", d, OPERATOR)
    generate_keys("bob", d, OBSERVER)
    return d


# -- keys -----------------------------------------------------------------------------------------------


def test_generated_files_are_zmq_certificates_with_private_secrets(keys_dir):
    pub, sec = zmq.auth.load_certificate(keys_dir / "server.key_secret")
    assert len(pub) == 40 and len(sec) == 40
    assert zmq.auth.load_certificate(keys_dir / "server.key") == (pub, None)
    for p in (
        keys_dir / "server.key_secret",
        keys_dir / "clients/alice.key_secret",
        keys_dir / "clients/bob.key_secret",
    ):
        assert mode(p) == 0o600
    assert mode(keys_dir) == 0o700 and mode(keys_dir / "clients") == 0o700
    alice = zmq.auth.load_certificate(keys_dir / "clients/alice.key")[0]
    assert zmq.auth.load_certificate(keys_dir / "operators/alice.key")[0] == alice
    assert (keys_dir / "observers/bob.key").exists() and not (keys_dir / "operators/bob.key").exists()
    ks = load_keyset(keys_dir)
    assert ks.server_public == pub and ks.server_secret == sec
    assert ks.role_of(alice) == OPERATOR and ks.name_of(alice) == "alice"
    bob = zmq.auth.load_certificate(keys_dir / "clients/bob.key")[0]
    assert ks.role_of(bob) == OBSERVER
    assert ks.role_of(zmq.curve_keypair()[0]) is None


def test_generate_refuses_to_overwrite_and_bad_names(keys_dir):
    with pytest.raises(ConfigError, match=r"alice.key exists \(use --force"):
        generate_keys("alice", keys_dir, OPERATOR)
    with pytest.raises(ConfigError, match=r"^name: must be 1-64 characters"):
        generate_keys("../evil", keys_dir, OPERATOR)
    with pytest.raises(ConfigError, match=r"^role: must be one of server, observer, operator"):
        generate_keys("carol", keys_dir, "admin")
    with pytest.raises(ConfigError, match=r"'server' is the daemon's key pair"):
        generate_keys("server", keys_dir, OPERATOR)


def test_allow_a_key_made_elsewhere(tmp_path, keys_dir):
    pub_file, _ = zmq.auth.create_certificates(tmp_path, "carol")
    dst = allow_key(pub_file, OBSERVER, keys_dir)
    assert dst == keys_dir / "observers/carol.key"
    carol = zmq.auth.load_certificate(pub_file)[0]
    assert load_keyset(keys_dir).role_of(carol) == OBSERVER
    with pytest.raises(ConfigError, match=r"already allow-listed as another role"):
        allow_key(pub_file, OPERATOR, keys_dir)
    bad = tmp_path / "junk.key"
    bad.write_text("not a certificate\n")
    with pytest.raises(ConfigError, match=r"^file: .*junk.key: not a zmq certificate"):
        allow_key(bad, OBSERVER, keys_dir)


def test_load_keyset_errors_name_the_file(tmp_path, keys_dir):
    with pytest.raises(ConfigError, match=r"^security.keys_dir: .*nowhere: no such key directory"):
        load_keyset(tmp_path / "nowhere")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ConfigError, match=r"server.key_secret: no server key pair"):
        load_keyset(empty)
    os.chmod(keys_dir / "server.key_secret", 0o644)
    with pytest.raises(ConfigError, match=r"permissions 0644 are too open for a secret key"):
        load_keyset(keys_dir)
    os.chmod(keys_dir / "server.key_secret", 0o600)
    (keys_dir / "operators/broken.key").write_text("curve\n")
    with pytest.raises(ConfigError, match=r"broken.key: not a zmq certificate"):
        load_keyset(keys_dir)


def test_cli_generate_and_list(tmp_path, capsys):
    d = tmp_path / "k"
    assert cli_main(["keys", "generate", "server", "--dir", str(d)]) == 0
    assert cli_main(["keys", "generate", "op1", "--role", "operator", "--dir", str(d)]) == 0
    out = capsys.readouterr().out
    assert "generated operator key 'op1'" in out and "operators/op1.key" in out
    assert cli_main(["keys", "list", "--dir", str(d), "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    roles = sorted((r["role"], r["name"], r["secret"]) for r in rows)
    assert ("operator", "op1", False) in roles and ("server", "server", True) in roles
    assert ("client", "op1", True) in roles and all(r["problem"] == "" for r in rows)
    os.chmod(d / "clients/op1.key_secret", 0o640)
    assert cli_main(["keys", "list", "--dir", str(d)]) == 1  # a problem is flagged
    assert "too open" in capsys.readouterr().out
    assert cli_main(["keys", "generate", "op1", "--role", "operator", "--dir", str(d)]) == 2
    assert "exists (use --force" in capsys.readouterr().err


def test_cli_keys_dir_from_the_config(tmp_path, capsys):
    cfg = tmp_path / "c.yaml"
    cfg.write_text("security:\n  keys_dir: mykeys\n")
    assert cli_main(["keys", "generate", "server", "--config", str(cfg)]) == 0
    assert (tmp_path / "mykeys/server.key_secret").exists()
    cfg.write_text("security:\n  keys_dri: x\n")
    assert cli_main(["keys", "list", "--config", str(cfg)]) == 2
    assert "security.keys_dri: unknown key" in capsys.readouterr().err


# -- policy -----------------------------------------------------------------------------------------------


def test_tcp_without_keys_is_refused_unless_insecure(caplog, keys_dir):
    eps = {
        "daemon.command_endpoint": "ipc:///run/ssgmt-rt/command.sock",
        "daemon.telemetry_endpoint": "tcp://0.0.0.0:5556",
    }
    with pytest.raises(
        ConfigError,
        match=r"^daemon.telemetry_endpoint: tcp://0.0.0.0:5556: TCP needs "
        r"CurveZMQ keys",
    ):
        check_endpoints(eps, None)
    with caplog.at_level(logging.WARNING, logger="ssgmt_rt.service.security"):
        warnings = check_endpoints(eps, None, insecure=True)
    assert len(warnings) == 1 and "WITHOUT CurveZMQ" in warnings[0]
    assert "WITHOUT CurveZMQ" in caplog.text
    assert check_endpoints(eps, load_keyset(keys_dir)) == []
    no_clients = KeySet(b"x" * 40, b"y" * 40)
    assert "no one can connect" in check_endpoints(eps, no_clients)[0]
    assert check_endpoints(["ipc:///tmp/a.sock", "inproc://x"], None) == []


@pytest.mark.parametrize(
    "ep,message",
    [
        ("udp://1.2.3.4:5", r"must be an ipc://, tcp:// or inproc:// endpoint"),
        ("ipc://@abstract", r"abstract sockets have no permissions"),
        ("ipc:///" + "x" * 120, r"more than a Unix socket allows"),
    ],
)
def test_bad_endpoints(ep, message):
    with pytest.raises(ConfigError, match=message):
        check_endpoints({"daemon.command_endpoint": ep}, None)


def test_security_config_defaults(monkeypatch, tmp_path):
    monkeypatch.setenv("SSGMT_KEYS_DIR", str(tmp_path / "env"))
    assert SecurityConfig().keys_path() == tmp_path / "env"
    assert SecurityConfig(keys_dir="k").keys_path(tmp_path) == tmp_path / "k"
    assert SecurityConfig().insecure is False


def test_authorize_roles():
    authorize(OPERATOR, "arm")
    for cmd in OBSERVER_COMMANDS:
        authorize(OBSERVER, cmd)
    with pytest.raises(AccessDenied, match=r"^arm: needs the operator role; this client \(bob\)") as e:
        authorize(OBSERVER, "arm", who="bob")
    assert e.value.code == FORBIDDEN
    with pytest.raises(AccessDenied, match=r"no role"):
        authorize(None, "status")


# -- private IPC -------------------------------------------------------------------------------------------


def test_runtime_dir_is_created_0700_and_an_existing_one_is_never_chmodded(tmp_path):
    d = prepare_runtime_dir(tmp_path / "run" / "ssgmt")
    assert mode(d) == 0o700
    # used as it is: ours and not writable by others, or a sticky shared directory
    for used in (0o755, 0o770, 0o750, 0o711, 0o705, 0o1777):
        os.chmod(d, used)
        prepare_runtime_dir(d)
        assert mode(d) == used, oct(used)
    # world-writable without the sticky bit: anyone could replace the sockets
    os.chmod(d, 0o777)
    with pytest.raises(ConfigError, match=r"^daemon.runtime_dir: .*mode 0777 lets other users replace"):
        prepare_runtime_dir(d)
    assert mode(d) == 0o777
    f = tmp_path / "file"
    f.write_text("")
    with pytest.raises(ConfigError, match=r"^daemon.runtime_dir: .*file: (not a directory|cannot create)"):
        prepare_runtime_dir(f)


def test_ipc_socket_is_0660_in_a_0750_service_dir():
    """systemd's RuntimeDirectoryMode=0750 (group ssgmt): the group may connect, others may not."""
    import tempfile

    old = os.umask(0o022)
    ctx = zmq.Context()
    d = tempfile.mkdtemp(prefix="svc-")  # short: a Unix socket path has ~107 bytes
    try:
        os.chmod(d, 0o750)
        sock = ctx.socket(zmq.ROUTER)
        sock.linger = 0
        path = bind_ipc(sock, f"ipc://{d}/command.sock")
        assert mode(path) == 0o660 and mode(d) == 0o750
        sock.close()
    finally:
        ctx.term()
        os.umask(old)
        import shutil

        shutil.rmtree(d, ignore_errors=True)


def test_ipc_socket_is_0600_in_a_0700_dir(tmp_path):
    old = os.umask(0o022)
    ctx = zmq.Context()
    try:
        sock = ctx.socket(zmq.ROUTER)
        sock.linger = 0
        ep = f"ipc://{tmp_path}/rt/command.sock"
        path = bind_ipc(sock, ep)
        assert mode(path) == 0o600 and stat.S_ISSOCK(os.stat(path).st_mode)
        assert mode(path.parent) == 0o700
        # a local client (same user) still gets through, as an operator (no CURVE on IPC)
        c = ctx.socket(zmq.DEALER)
        c.linger = 0
        c.connect(ep)
        c.send_multipart([b"", b"x"])
        assert sock.poll(2000)
        frames = sock.recv_multipart(copy=False)
        assert message_role(frames, curve=False) == OPERATOR
        c.close()
        sock.close()
    finally:
        ctx.term()
        os.umask(old)


# -- CurveZMQ over tcp://127.0.0.1 with a stand-in server ---------------------------------------------------


class StandInServer:
    """A ROUTER command socket and a PUB telemetry socket, CURVE servers behind RoleAuthenticator;
    the command handler authorizes each request by the role in its User-Id."""

    def __init__(self, keys: KeySet):
        self.ctx = zmq.Context()
        self.auth = RoleAuthenticator(self.ctx, keys).start()
        self.router = self.ctx.socket(zmq.ROUTER)
        self.router.linger = 0
        secure_bind(self.router, "tcp://127.0.0.1:0", keys)
        self.cmd_ep = self.router.getsockopt_string(zmq.LAST_ENDPOINT)
        self.pub = self.ctx.socket(zmq.PUB)
        self.pub.linger = 0
        secure_bind(self.pub, "tcp://127.0.0.1:0", keys, key="daemon.telemetry_endpoint")
        self.tel_ep = self.pub.getsockopt_string(zmq.LAST_ENDPOINT)
        self.applied: list[str] = []
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    def _serve(self):
        poller = zmq.Poller()
        poller.register(self.router, zmq.POLLIN)
        seq = 0
        while not self.stop.is_set():
            if poller.poll(5):
                frames = self.router.recv_multipart(copy=False)
                envelope = [f.bytes for f in frames[:-1]]
                rid, cmd, args = decode_request(frames[-1].bytes)
                try:
                    authorize(message_role(frames, curve=True), cmd)
                except AccessDenied as exc:
                    reply = encode_error(rid, exc.code, str(exc))
                else:
                    self.applied.append(cmd)
                    reply = encode_ok(rid, {"cmd": cmd, "state": "idle"})
                self.router.send_multipart(envelope + [reply])
            self.pub.send_multipart([b"state", b"tick %d" % seq])
            seq += 1

    def close(self):
        self.stop.set()
        self.thread.join(2)
        self.router.close()
        self.pub.close()
        self.auth.stop()
        self.ctx.term()


@pytest.fixture
def server(keys_dir):
    s = StandInServer(load_keyset(keys_dir))
    yield s
    s.close()


@pytest.fixture
def cctx():
    ctx = zmq.Context()
    yield ctx
    ctx.destroy(0)


def client(ctx, ep, keys=None, kind=zmq.DEALER):
    s = ctx.socket(kind)
    s.linger = 0
    if keys is not None:
        make_curve_client(s, keys)
    s.connect(ep)
    return s


def call(sock, cmd, timeout_ms=2000):
    """The reply, or None (no reply in time, or not even sendable: no peer admitted us)."""
    sock.sndtimeo = timeout_ms
    try:
        sock.send_multipart([b"", encode_request(cmd, {}, 1)])
    except zmq.Again:
        return None
    if not sock.poll(timeout_ms):
        return None
    return unpackb(sock.recv_multipart()[-1])


def test_operator_commands_and_observer_reads_but_cannot_command(server, cctx, keys_dir):
    op = client(cctx, server.cmd_ep, load_client_keys(keys_dir, "alice"))
    assert call(op, "arm")["ok"] is True
    obs = client(cctx, server.cmd_ep, load_client_keys(keys_dir, "bob"))
    assert call(obs, "status")["result"]["cmd"] == "status"
    assert call(obs, "ping")["ok"] is True
    reply = call(obs, "arm")
    assert reply["ok"] is False and reply["error"]["code"] == FORBIDDEN
    assert "arm: needs the operator role" in reply["error"]["message"]
    assert server.applied == ["arm", "status", "ping"]  # the observer's arm never applied
    # the observer gets telemetry
    sub = client(cctx, server.tel_ep, load_client_keys(keys_dir, "bob"), zmq.SUB)
    sub.setsockopt(zmq.SUBSCRIBE, b"state")
    assert sub.poll(3000)
    assert sub.recv_multipart()[0] == b"state"


def test_unknown_key_gets_nothing(server, cctx, keys_dir):
    pub, sec = zmq.curve_keypair()
    server_pub = load_client_keys(keys_dir, "alice").server_public
    from ssgmt_rt.service.security import ClientKeys

    stranger = ClientKeys(pub, sec, server_pub)
    s = client(cctx, server.cmd_ep, stranger)
    mon = s.get_monitor_socket(zmq.EVENT_HANDSHAKE_FAILED_AUTH)
    assert call(s, "status", timeout_ms=500) is None
    assert call(s, "arm", timeout_ms=300) is None
    assert mon.poll(2000) and recv_monitor_message(mon)["event"] == zmq.EVENT_HANDSHAKE_FAILED_AUTH
    sub = client(cctx, server.tel_ep, stranger, zmq.SUB)
    sub.setsockopt(zmq.SUBSCRIBE, b"")
    assert not sub.poll(500)  # not even telemetry
    assert server.applied == []
    assert server.auth.denied >= 2
    # a client without CURVE at all gets nothing either
    plain = client(cctx, server.cmd_ep)
    assert call(plain, "status", timeout_ms=300) is None
    # and the right server key matters: a client expecting another server is not served
    wrong = ClientKeys(
        *zmq.auth.load_certificate(keys_dir / "clients/alice.key_secret"), zmq.curve_keypair()[0]
    )
    assert call(client(cctx, server.cmd_ep, wrong), "status", timeout_ms=300) is None
    assert server.applied == []


def test_secure_bind_refuses_plain_tcp_unless_insecure():
    ctx = zmq.Context()
    try:
        s = ctx.socket(zmq.ROUTER)
        s.linger = 0
        with pytest.raises(ConfigError, match=r"TCP needs CurveZMQ keys"):
            secure_bind(s, "tcp://127.0.0.1:0", None)
        secure_bind(s, "tcp://127.0.0.1:0", None, insecure=True)
        assert s.getsockopt_string(zmq.LAST_ENDPOINT).startswith("tcp://127.0.0.1:")
        assert not s.curve_server
        s.close()
    finally:
        ctx.term()
