"""``ssgmt opcua`` as a process over two real daemons (axes ``x`` and ``z`` on TCP with CurveZMQ,
1 kHz), and asyncua's own client: browse, read, subscribe, call methods as an operator (the
daemon moves), refused as an observer or anonymous (BadUserAccessDenied), a connection without
the security policy refused, a daemon killed under the bridge shown unavailable and back."""

from __future__ import annotations

import asyncio
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

asyncua = pytest.importorskip("asyncua")
from asyncua import Client, ua  # noqa: E402
from asyncua.crypto.security_policies import SecurityPolicyBasic256Sha256  # noqa: E402

from daemon_harness import Running, env, free_port, nodeid, record, sim_config  # noqa: E402
from ssgmt_rt.service.client import Client as DaemonClient  # noqa: E402
from ssgmt_rt.service.security import OBSERVER, OPERATOR, generate_keys, load_client_keys  # noqa: E402

PASSWORDS = {"alice": ("operator", "alice-secret-1"), "bob": ("observer", "bob-secret-12")}


def start_axis(tmp: Path, name: str, keys: Path, cmd: str, tel: str) -> Running:
    cfg = sim_config(tmp, axis=name, command_endpoint=cmd, telemetry_endpoint=tel)
    cfg["security"] = {"keys_dir": str(keys)}
    cell = load_client_keys(keys, "cell")
    return Running(tmp, config=cfg, client_factory=lambda c: DaemonClient(cmd, tel, timeout_s=10, curve=cell))


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("opcua")
    keys = tmp / "keys"
    generate_keys("server", keys, "server")
    generate_keys("cell", keys, OPERATOR)
    generate_keys("hmi", keys, OBSERVER)
    eps = {n: (f"tcp://127.0.0.1:{free_port()}", f"tcp://127.0.0.1:{free_port()}") for n in ("x", "z")}
    ds = {}
    proc = None
    try:
        for n, (cmd, tel) in eps.items():
            ds[n] = start_axis(tmp / n, n, keys, cmd, tel)
        port = free_port()
        fleet = tmp / "fleet.yaml"
        fleet.write_text(
            yaml.safe_dump(
                {
                    "axes": {
                        n: {
                            "command_endpoint": cmd,
                            "telemetry_endpoint": tel,
                            "key": str(keys / "clients" / "cell.key_secret"),
                            "observer_key": str(keys / "clients" / "hmi.key_secret"),
                            "server_key": str(keys / "server.key"),
                        }
                        for n, (cmd, tel) in eps.items()
                    },
                    "timeout_s": 3,
                    "opcua": {
                        "endpoint": f"opc.tcp://127.0.0.1:{port}/ssgmt/",
                        "rate_hz": 10,
                        "users_file": "users.yaml",
                        "state_dir": str(tmp / "opcua-state"),
                        "allow_anonymous": True,
                    },
                }
            )
        )
        client_cert = _client_cert(tmp)
        r = subprocess.run(  # the test client's application certificate into the trust list, as typed
            [
                sys.executable,
                "-m",
                "ssgmt_rt",
                "opcua",
                "--fleet",
                str(fleet),
                "--trust",
                str(client_cert[0]),
            ],
            text=True,
            capture_output=True,
            env=env(),
            timeout=60,
        )
        assert r.returncode == 0 and "trusted" in r.stdout, r.stderr
        for user, (role, pw) in PASSWORDS.items():  # as a user types it (password on stdin)
            r = subprocess.run(
                [
                    sys.executable,
                    "-m",
                    "ssgmt_rt",
                    "opcua",
                    "--fleet",
                    str(fleet),
                    "--add-user",
                    user,
                    "--role",
                    role,
                ],
                input=pw + "\n",
                text=True,
                capture_output=True,
                env=env(),
                timeout=60,
            )
            assert r.returncode == 0, r.stderr
        s0 = ds["x"].client.status()["loop"]
        time.sleep(2.0)  # a window without the bridge
        loop_before = {"x": (s0, ds["x"].client.status()["loop"])}
        proc = subprocess.Popen(
            [sys.executable, "-m", "ssgmt_rt", "opcua", "--fleet", str(fleet)],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=env(),
        )
        line = proc.stdout.readline()
        assert "serving x, z" in line, line + (proc.stderr.read() if proc.poll() is not None else "")
        yield {
            "ds": ds,
            "url": f"opc.tcp://127.0.0.1:{port}/ssgmt/",
            "tmp": tmp,
            "keys": keys,
            "eps": eps,
            "proc": proc,
            "loop_before": loop_before,
            "client_cert": client_cert,
            "fleet": fleet,
        }
    finally:
        if proc is not None and proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()
        for d in ds.values():
            d.stop()


def _client_cert(tmp: Path, name: str = "client") -> tuple[Path, Path]:
    from cryptography.x509.oid import ExtendedKeyUsageOID

    from asyncua.crypto.cert_gen import setup_self_signed_certificate

    key, cert = tmp / f"{name}-key.pem", tmp / f"{name}-cert.der"
    asyncio.run(
        setup_self_signed_certificate(
            key,
            cert,
            "urn:ssgmt-test:client",
            "localhost",
            [ExtendedKeyUsageOID.CLIENT_AUTH],
            {"commonName": name},
        )
    )
    return cert, key


async def _connect(bench, user: str | None = None, secure: bool = True, cert=None) -> Client:
    c = Client(bench["url"], timeout=10)
    c.application_uri = "urn:ssgmt-test:client"
    if user is not None:
        c.set_user(user)
        c.set_password(PASSWORDS[user][1])
    if secure:
        cert, key = cert or bench["client_cert"]
        await c.set_security(
            SecurityPolicyBasic256Sha256, str(cert), str(key), mode=ua.MessageSecurityMode.SignAndEncrypt
        )
    await c.connect()
    return c


async def _axis(c: Client, name: str):
    idx = await c.get_namespace_index("urn:ssgmt-rt")
    return await c.nodes.objects.get_child(
        [f"{idx}:Machines", f"{idx}:SSGMT", f"{idx}:Axes", f"{idx}:{name}"]
    ), idx


def to_idle(ds) -> None:
    """Each daemon idle (a shared machine's stall can latch loop.deadline_misses between tests)."""
    for d in ds.values():
        st = d.client.status()
        if st["state"] == "fault":
            end = time.monotonic() + 5
            while d.client.status()["state"] == "fault" and time.monotonic() < end:
                try:
                    d.client.reset()
                except Exception:
                    time.sleep(0.05)
        elif st["state"] in ("armed", "running"):
            d.client.disarm()
        d.wait_state("idle")


async def names_of(node) -> set[str]:
    return {(await n.read_browse_name()).Name for n in await node.get_children()}


def run(coro):
    return asyncio.run(coro)


def test_browse_read_and_engineering_units(bench):
    to_idle(bench["ds"])

    async def go():
        c = await _connect(bench)  # anonymous, signed and encrypted
        try:
            idx = await c.get_namespace_index("urn:ssgmt-rt")
            axes = await c.nodes.objects.get_child([f"{idx}:Machines", f"{idx}:SSGMT", f"{idx}:Axes"])
            names = sorted(await names_of(axes))
            ident = await c.nodes.objects.get_child(
                [f"{idx}:Machines", f"{idx}:SSGMT", f"{idx}:Identification"]
            )
            props = await names_of(ident)
            x, _ = await _axis(c, "x")
            children = await names_of(x)
            sensed = await x.get_child(f"{idx}:SensedDisplacement")
            eu = await (await sensed.get_child("0:EngineeringUnits")).read_value()
            temp_eu = await (
                await (await x.get_child(f"{idx}:Temperature")).get_child("0:EngineeringUnits")
            ).read_value()
            await asyncio.sleep(0.5)
            state = await (await x.get_child(f"{idx}:State")).read_value()
            avail = await (await x.get_child(f"{idx}:Available")).read_value()
            item = await (
                await x.get_child([f"{idx}:MachineryItemState", f"{idx}:CurrentState"])
            ).read_value()
            return names, props, children, eu, temp_eu, state, avail, item
        finally:
            await c.disconnect()

    names, props, children, eu, temp_eu, state, avail, item = run(go())
    assert names == ["x", "z"]
    assert {"Manufacturer", "Model", "SerialNumber", "SoftwareRevision", "ProductInstanceUri"} <= props
    assert {
        "State",
        "Mode",
        "FaultCause",
        "Setpoint",
        "SensedDisplacement",
        "DesiredDisplacement",
        "Temperature",
        "Force",
        "LoopRate",
        "LatenessP99",
        "Ticks",
        "Overruns",
        "Arm",
        "Disarm",
        "Stop",
        "Reset",
        "SetSetpoint",
        "SetMode",
        "Available",
        "MachineryItemState",
    } <= children
    assert eu.UnitId == (ord("4") << 8 | ord("H")) and eu.DisplayName.Text == "µm"
    assert temp_eu.DisplayName.Text == "°C"
    assert state == "idle" and avail is True and item.Text == "NotExecuting"


def test_the_axes_are_found_where_an_opc_40502_cnc_client_looks_for_them(bench):
    """CncInterface/CncAxisList organizes the same axis objects, each with CncAxisType's
    components by name: PosIndirect (the self-sensed position) and PosDirect (the reference
    sensor), each with ActPos / CmdPos / RemDist in µm, ActStatus, IsReferenced, IsRotational."""
    ds = bench["ds"]
    to_idle(ds)
    ds["x"].client.arm()
    ds["x"].wait_state("armed")
    ds["x"].client.setpoint(45.0)
    ds["x"].wait_state("running")

    async def go():
        c = await _connect(bench)
        try:
            idx = await c.get_namespace_index("urn:ssgmt-rt")
            cnc = await c.nodes.objects.get_child(f"{idx}:CncInterface")
            props = await names_of(cnc)
            axis_list = await cnc.get_child(f"{idx}:CncAxisList")
            listed = sorted(await names_of(axis_list))
            x = await axis_list.get_child(f"{idx}:x")
            same = x.nodeid == (await _axis(c, "x"))[0].nodeid
            got: dict = {}
            end = time.monotonic() + 20.0
            while time.monotonic() < end:  # the move to 45 µm done, the bridge updated
                await asyncio.sleep(0.5)
                for path in (
                    "PosIndirect/ActPos",
                    "PosIndirect/CmdPos",
                    "PosIndirect/RemDist",
                    "PosDirect/ActPos",
                ):
                    node = await x.get_child([f"{idx}:{p}" for p in path.split("/")])
                    got[path] = await node.read_value()
                for name in ("ActStatus", "IsReferenced", "IsRotational", "SensedDisplacement"):
                    got[name] = await (await x.get_child(f"{idx}:{name}")).read_value()
                got["state"] = ds["x"].client.status()["state"]
                if got["state"] != "running":  # a stall of the shared machine latched a fault
                    break
                if abs(got["PosIndirect/CmdPos"] - 45.0) < 0.01 and abs(got["PosIndirect/ActPos"] - 45.0) < 2:
                    break
            eu = await (
                await x.get_child([f"{idx}:PosDirect", f"{idx}:ActPos", "0:EngineeringUnits"])
            ).read_value()
            z_status = await (await axis_list.get_child([f"{idx}:z", f"{idx}:ActStatus"])).read_value()
            return props, listed, same, got, eu, z_status
        finally:
            await c.disconnect()

    try:
        props, listed, same, got, eu, z_status = run(go())
    finally:
        to_idle(ds)
    assert {
        "VendorName",
        "VendorRevision",
        "Version",
        "CncAxisList",
        "CncChannelList",
        "CncSpindleList",
    } <= props
    assert listed == ["x", "z"] and same
    assert got["state"] == "running", f"the daemon left running: {ds['x'].client.status()['fault']}"
    assert got["PosIndirect/CmdPos"] == pytest.approx(45.0, abs=0.01)
    assert got["PosIndirect/ActPos"] == pytest.approx(45.0, abs=2.0)  # the self-sensed position
    assert got["PosDirect/ActPos"] == pytest.approx(45.0, abs=2.0)  # the reference (laser) on the sim rig
    assert got["PosIndirect/RemDist"] == pytest.approx(
        got["PosIndirect/CmdPos"] - got["PosIndirect/ActPos"], abs=0.5
    )
    assert got["ActStatus"] == 1 and got["IsRotational"] is False
    assert got["IsReferenced"] is bool((ds["x"].client.status()["models"] or {}).get("sha256"))  # calibrated
    assert z_status == 2  # idle: Parked
    assert eu.DisplayName.Text == "µm"


def test_a_subscription_sees_sensed_displacement_change_at_the_configured_rate(bench):
    class Handler:
        def __init__(self):
            self.times: list[float] = []
            self.values: list[float] = []

        def datachange_notification(self, node, val, data):
            self.times.append(time.monotonic())
            self.values.append(val)

    async def go():
        c = await _connect(bench, "bob")
        try:
            x, idx = await _axis(c, "x")
            h = Handler()
            sub = await c.create_subscription(50, h)
            await sub.subscribe_data_change(await x.get_child(f"{idx}:SensedDisplacement"))
            await asyncio.sleep(3.0)
            await sub.delete()
            return h
        finally:
            await c.disconnect()

    h = run(go())
    n = len(h.times)
    rate = (n - 1) / (h.times[-1] - h.times[0])
    assert n >= 15 and len(set(h.values)) >= 10, (n, h.values)
    assert 5 <= rate <= 14, rate  # opcua.rate_hz: 10 (a liveness bound)


def test_an_operator_arms_and_moves_the_daemon(bench, request):
    ds = bench["ds"]
    to_idle(ds)

    async def go():
        c = await _connect(bench, "alice")
        try:
            x, idx = await _axis(c, "x")
            r1 = await x.call_method(f"{idx}:Arm")
            r2 = await x.call_method(f"{idx}:SetSetpoint", ua.Variant(45.0, ua.VariantType.Double))
            return r1, r2
        finally:
            await c.disconnect()

    r1, r2 = run(go())
    assert '"state": "armed"' in r1 and '"to_um": 45.0' in r2
    end = time.monotonic() + 10
    while time.monotonic() < end:
        st = ds["x"].client.status()
        if (
            st["desired_um"] is not None
            and abs(st["desired_um"] - 45) < 1e-6
            and abs(st["sensed_um"] - 45) < 2
        ):
            break
        time.sleep(0.1)
    assert st["state"] == "running" and abs(st["sensed_um"] - 45) < 2, st
    assert ds["z"].client.status()["state"] == "idle"
    ds["x"].client.stop()
    ds["x"].wait_state("armed")
    ds["x"].client.disarm()
    ds["x"].wait_state("idle")
    record(
        "opcua",
        "an OPC UA operator calls Arm and SetSetpoint",
        nodeid(request),
        "the daemon arms and moves to the setpoint (sensed within 2 um); the other axis untouched",
    )


@pytest.mark.parametrize("user", ["bob", None])
def test_an_observer_or_anonymous_call_is_refused_with_bad_user_access_denied(bench, user, request):
    ds = bench["ds"]
    to_idle(ds)
    applied0 = ds["x"].client.status()["supervisor"]["commands_applied"]

    async def go():
        c = await _connect(bench, user)
        try:
            x, idx = await _axis(c, "x")
            errors = []
            for m, args in (
                ("Arm", ()),
                ("SetSetpoint", (ua.Variant(40.0, ua.VariantType.Double),)),
                ("SetMode", (ua.Variant("open_loop", ua.VariantType.String),)),
            ):
                try:
                    await x.call_method(f"{idx}:{m}", *args)
                except ua.UaStatusCodeError as exc:
                    errors.append(type(exc).__name__)
            value = await (await x.get_child(f"{idx}:State")).read_value()  # reading is allowed
            return errors, value
        finally:
            await c.disconnect()

    errors, value = run(go())
    assert errors == ["BadUserAccessDenied"] * 3 and value == "idle"
    st = ds["x"].client.status()
    assert st["state"] == "idle" and st["supervisor"]["commands_applied"] == applied0
    record(
        "opcua",
        f"{'an observer' if user else 'an anonymous'} OPC UA session calls Arm/SetSetpoint/SetMode",
        nodeid(request),
        "BadUserAccessDenied, nothing reaches the daemon; reads still served",
    )


def test_a_connection_without_the_security_policy_is_refused(bench, request):
    async def go():
        try:
            c = await _connect(bench, "alice", secure=False)
        except Exception as exc:
            return type(exc).__name__ + ": " + str(exc)
        await c.disconnect()
        return None

    refused = run(go())
    assert refused is not None and "SecurityPolicy" in refused, refused
    record(
        "opcua",
        "a client without Basic256Sha256 SignAndEncrypt",
        nodeid(request),
        f"refused by the server ({refused[:80]}); opcua.insecure: false",
    )


def test_an_untrusted_client_certificate_is_refused_kept_in_rejected_and_trusted_without_restart(
    bench, request
):
    stranger = _client_cert(bench["tmp"], "stranger")
    rejected = bench["tmp"] / "opcua-state" / "pki" / "rejected"

    async def attempt():
        try:
            c = await _connect(bench, "alice", cert=stranger)
        except Exception as exc:
            return type(exc).__name__ + ": " + str(exc)
        try:
            ax, idx = await _axis(c, "x")
            return await (await ax.get_child(f"{idx}:State")).read_value()
        finally:
            await c.disconnect()

    refused = run(attempt())
    assert "BadCertificateUntrusted" in refused, refused  # even with an operator's password
    (kept,) = [p for p in rejected.glob("*.der") if p.read_bytes() == stranger[0].read_bytes()]
    r = subprocess.run(
        [sys.executable, "-m", "ssgmt_rt", "opcua", "--fleet", str(bench["fleet"]), "--trust", str(kept)],
        text=True,
        capture_output=True,
        env=env(),
        timeout=60,
    )
    assert r.returncode == 0, r.stderr
    state = run(attempt())  # the running server reads trusted/ again: no restart
    assert state in ("idle", "armed", "running", "fault"), state
    bad = bench["tmp"] / "not-a-cert.der"
    bad.write_bytes(b"hello")
    r = subprocess.run(
        [sys.executable, "-m", "ssgmt_rt", "opcua", "--fleet", str(bench["fleet"]), "--trust", str(bad)],
        text=True,
        capture_output=True,
        env=env(),
        timeout=60,
    )
    assert r.returncode == 2 and "not an X.509 certificate" in r.stderr and "\n" not in r.stderr.strip()
    record(
        "opcua",
        "a client application certificate not in the trust list",
        nodeid(request),
        f"session refused ({refused[:60]}), the certificate kept in pki/rejected; "
        f"`ssgmt opcua --trust` it and the same client connects, no restart",
    )


def test_a_killed_daemon_shows_unavailable_and_comes_back(bench, request):
    ds = bench["ds"]
    s0, s1 = bench["loop_before"]["x"]
    s2 = ds["x"].client.status()["loop"]

    def missed(a, b):  # the fraction of ticks that overran, between two statuses
        return (b["overruns"] - a["overruns"]) / max(1, b["ticks"] - a["ticks"])

    async def read(c, name):
        ax, idx = await _axis(c, name)
        avail = await (await ax.get_child(f"{idx}:Available")).read_value()
        dv = await (await ax.get_child(f"{idx}:SensedDisplacement")).read_data_value(
            raise_on_bad_status=False
        )
        item = await (await ax.get_child([f"{idx}:MachineryItemState", f"{idx}:CurrentState"])).read_value()
        return avail, dv.StatusCode, item.Text

    async def until(c, name, want, timeout_s=15.0):
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            got = await read(c, name)
            if got[0] is want:
                return got
            await asyncio.sleep(0.2)
        return got

    async def go():
        c = await _connect(bench, "bob")
        try:
            ds["z"].proc.kill()
            ds["z"].proc.wait(10)
            down = await until(c, "z", False)
            x_meanwhile = await read(c, "x")
            cmd, tel = bench["eps"]["z"]
            ds["z"].client.close()
            ds["z"] = await asyncio.to_thread(start_axis, bench["tmp"] / "z2", "z", bench["keys"], cmd, tel)
            up = await until(c, "z", True, 30)
            return down, x_meanwhile, up
        finally:
            await c.disconnect()

    down, x_meanwhile, up = run(go())
    assert down[0] is False and not down[1].is_good() and down[2] == "NotAvailable", down
    assert x_meanwhile[0] is True and x_meanwhile[1].is_good(), x_meanwhile
    assert up[0] is True and up[1].is_good() and up[2] == "NotExecuting", up
    record(
        "opcua",
        "the daemon of an axis killed (SIGKILL) under the bridge",
        nodeid(request),
        "Available false, CurrentState NotAvailable, its variables' StatusCode Bad; the other axis "
        "Good; all back when the daemon is restarted",
        overrun_fraction_without_bridge=missed(s0, s1),
        overrun_fraction_with_bridge=missed(s1, s2),
        ticks_without_bridge=s1["ticks"] - s0["ticks"],
        ticks_with_bridge=s2["ticks"] - s1["ticks"],
    )


def test_the_systemd_unit_serves_the_fleet_after_the_daemon_niced_and_off_the_loops_cpu(tmp_path):
    import shutil

    unit = Path(__file__).resolve().parents[2] / "systemd" / "ssgmt-opcua.service"
    keys: dict[str, list[str]] = {}
    for line in unit.read_text().splitlines():
        if line and not line.startswith(("#", "[")):
            k, _, v = line.partition("=")
            keys.setdefault(k, []).append(v)
    assert keys["After"][0].split()[0] == "ssgmt-rt.service" and keys["Nice"] == ["10"]
    assert keys["ExecStart"][0].split()[1:3] == ["opcua", "--fleet"] and keys["User"] == ["ssgmt"]
    assert keys["StateDirectory"] == ["ssgmt-opcua"]  # its certificate and trust list persist
    lo, hi = map(int, keys["CPUAffinity"][0].split("-"))
    assert 3 not in range(lo, hi + 1)  # config/lab.yaml's suggested loop core: loop.cpus [3]
    if shutil.which("systemd-analyze"):
        exe = shutil.which("ssgmt") or sys.executable
        copy = tmp_path / unit.name
        copy.write_text(unit.read_text().replace("/opt/ssgmt-rt/bin/ssgmt", exe))
        r = subprocess.run(["systemd-analyze", "verify", str(copy)], capture_output=True, text=True)
        assert r.returncode == 0, r.stderr
