"""The OPC UA server over a fleet's daemons (asyncua).

One axis per daemon of the fleet file; per axis a feeder thread polls the daemon's ``status`` and
the server writes the variables ``rate_hz`` times a second. :class:`RoleRuleset` lets only an
operator's session call methods, which then go to the daemon over that role's key. The address
space and the status codes: docs/OPCUA.md.
"""

from __future__ import annotations

import asyncio
import contextvars
import json
import logging
import math
import os
import socket
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ssgmt_rt.fleet.file import Axis, Fleet
from ssgmt_rt.opcua.settings import OpcuaConfig
from ssgmt_rt.opcua.users import OPERATOR, make_user_manager, role_of

log = logging.getLogger("ssgmt_rt.opcua")
NS_URI = "urn:ssgmt-rt"
UNECE = "http://www.opcfoundation.org/UA/units/un/cefact"

#: variable → (status/telemetry source, UNECE common code, unit shown); None: no unit
MEASURED = {
    "Setpoint": ("desired_um", "4H", "µm"),
    "DesiredDisplacement": ("desired_um", "4H", "µm"),
    "SensedDisplacement": ("sensed_um", "4H", "µm"),
    "Temperature": ("temperature_c", "CEL", "°C"),
    "Force": ("force_n", "NEW", "N"),
    "Current": ("current_a", "AMP", "A"),
    "LoopRate": ("rate_hz", "HTZ", "Hz"),
    "LatenessP99": ("late_p99_us", "B98", "µs"),
    "ComputeP99": ("compute_p99_us", "B98", "µs"),
}
COUNTERS = {"Ticks": "ticks", "Overruns": "overruns", "TicksDropped": "ticks_dropped"}
TEXTS = {"State": "state", "Mode": "mode", "FaultCause": "fault"}
#: MachineryItemState (OPC 40001-1) from the daemon's state
ITEM_STATE = {
    "idle": "NotExecuting",
    "armed": "NotExecuting",
    "running": "Executing",
    "experiment": "Executing",
    "fault": "OutOfService",
    "stopping": "NotExecuting",
}

#: OPC 40502 (CNC Systems) CncAxisStatus from the daemon's state: InPosition 0, Moving 1, Parked 2
CNC_AXIS_STATUS = {"armed": 0, "running": 1, "experiment": 1}
#: the CncAxisType components mirrored by browse name under each axis → (source, variant kind)
CNC_AXIS = {
    "PosDirect": "reference_um",  # the direct measuring system: the reference sensor (laser)
    "PosDirect/ActPos": "reference_um",
    "PosDirect/CmdPos": "desired_um",
    "PosDirect/RemDist": "remdist_direct_um",
    "PosIndirect": "sensed_um",  # the indirect one: the self-sensed displacement (coil, GRNN)
    "PosIndirect/ActPos": "sensed_um",
    "PosIndirect/CmdPos": "desired_um",
    "PosIndirect/RemDist": "remdist_indirect_um",
    "ZeroOffset": "zero_offset_um",
}
CNC_FLAGS = {"ActStatus": "cnc_axis_status", "IsReferenced": "referenced", "IsRotational": "rotational"}

_caller_role: contextvars.ContextVar[str | None] = contextvars.ContextVar("ssgmt_opcua_role", default=None)


def unece_id(code: str) -> int:
    v = 0
    for ch in code:
        v = (v << 8) | ord(ch)
    return v


@dataclass
class Snapshot:
    available: bool = False
    values: dict = field(default_factory=dict)
    error: str = "not polled yet"


class Feeder(threading.Thread):
    """One axis: status polls (observer connection) and the last telemetry row."""

    def __init__(self, axis: Axis, period_s: float, timeout_s: float):
        super().__init__(name=f"opcua-{axis.name}", daemon=True)
        self.axis = axis
        self.period_s = period_s
        self.timeout_s = timeout_s
        self.stop_event = threading.Event()
        self.snapshot = Snapshot()
        self.lock = threading.Lock()

    def run(self) -> None:
        from ssgmt_rt.service.client import DaemonError, DaemonUnavailable

        client = sub = None
        row: dict = {}
        while not self.stop_event.is_set():
            t0 = time.monotonic()
            try:
                if client is None:
                    client = self.axis.client(self.timeout_s, observer=True)
                    sub = client.subscribe(["state"], hwm=100)
                while (m := sub.next(0)) is not None:
                    if m.get("n"):
                        row = {k: float(v[-1]) for k, v in m["cols"].items()}
                st = client.status()
                if st.get("axis") != self.axis.name:
                    raise DaemonUnavailable(
                        f"miswired: the daemon at {self.axis.command_endpoint} is axis {st.get('axis')!r}"
                    )
                snap = Snapshot(True, _values(st, row), "")
            except (DaemonUnavailable, DaemonError, OSError) as exc:
                snap = Snapshot(False, self.snapshot.values, str(exc)[:300])
                if client is not None:  # a fresh connection next time: no stale requests
                    client.close()
                client = sub = None
                row = {}
            with self.lock:
                self.snapshot = snap
            self.stop_event.wait(max(0.0, self.period_s - (time.monotonic() - t0)))
        if client is not None:
            client.close()


def _values(st: dict, row: dict) -> dict:
    loop = st.get("loop", {})
    tel = st.get("telemetry", {})

    def num(v):
        return float(v) if isinstance(v, (int, float)) and math.isfinite(v) else math.nan

    desired, sensed, ref = num(st.get("desired_um")), num(st.get("sensed_um")), num(row.get("reference_um"))
    return {
        "reference_um": ref,
        "remdist_direct_um": desired - ref,
        "remdist_indirect_um": desired - sensed,
        "zero_offset_um": 0.0,
        "cnc_axis_status": CNC_AXIS_STATUS.get(st.get("state", ""), 2),
        "referenced": bool((st.get("models") or {}).get("sha256")),
        "rotational": False,
        "state": st.get("state", ""),
        "mode": st.get("mode", ""),
        "fault": st.get("fault") or "",
        "desired_um": num(st.get("desired_um")),
        "sensed_um": num(st.get("sensed_um")),
        "temperature_c": num(row.get("temperature_c")),
        "force_n": num(row.get("force_n")),
        "current_a": num(st.get("current_a")),
        "rate_hz": num(loop.get("rate_hz")),
        "late_p99_us": num(loop.get("late_us", {}).get("p99")),
        "compute_p99_us": num(loop.get("compute_us", {}).get("p99")),
        "ticks": int(loop.get("ticks", 0)),
        "overruns": int(loop.get("overruns", 0)),
        "ticks_dropped": int(tel.get("ticks_dropped", 0)),
    }


def _ruleset(motion_methods: set):
    """Read, browse, subscribe for every session; a Call of a motion method for operators only."""
    from asyncua import ua
    from asyncua.crypto.permission_rules import PermissionRuleset, USER_TYPES
    from asyncua.ua.ua_binary import struct_from_binary as from_binary

    allowed = {ua.NodeId(t) for t in USER_TYPES} - {
        ua.NodeId(ua.ObjectIds.WriteRequest_Encoding_DefaultBinary)
    }
    call = ua.NodeId(ua.ObjectIds.CallRequest_Encoding_DefaultBinary)

    class RoleRuleset(PermissionRuleset):
        def check_validity(self, user, action_type_id, body):
            if action_type_id not in allowed:
                return False
            if action_type_id != call:
                return True
            params = from_binary(ua.CallParameters, body.copy())
            wants_motion = any(m.MethodId in motion_methods for m in params.MethodsToCall)
            role = role_of(user)
            _caller_role.set(role)
            return role == OPERATOR or not wants_motion

    return RoleRuleset()


def ensure_certificate(folder: Path, app_uri: str) -> tuple[Path, Path]:
    """The server's certificate (DER) and key (PEM, 0600), made self-signed at the first start."""
    from cryptography import x509
    from cryptography.hazmat.primitives.serialization import Encoding
    from cryptography.x509.oid import ExtendedKeyUsageOID

    from asyncua.crypto.cert_gen import (
        dump_private_key_as_pem,
        generate_private_key,
        generate_self_signed_app_certificate,
    )

    folder.mkdir(parents=True, exist_ok=True, mode=0o700)
    cert, key = folder / "server-cert.der", folder / "server-key.pem"
    if cert.is_file() and key.is_file():
        return cert, key
    host = socket.gethostname()
    pk = generate_private_key()
    c = generate_self_signed_app_certificate(
        pk,
        app_uri,
        {"organizationName": "ssgmt-rt"},
        [x509.UniformResourceIdentifier(app_uri), x509.DNSName(host), x509.DNSName("localhost")],
        extended=[ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH],
        days=3650,
    )
    fd = os.open(key, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as fh:
        fh.write(dump_private_key_as_pem(pk))
    cert.write_bytes(c.public_bytes(Encoding.DER))
    log.info("made a self-signed certificate %s", cert)
    return cert, key


class Bridge:
    def __init__(self, fleet: Fleet, cfg: OpcuaConfig, users: dict, user_certs: dict):
        self.fleet = fleet
        self.cfg = cfg
        self.users = users
        self.user_certs = user_certs
        self.feeders = {
            name: Feeder(ax, 1.0 / cfg.rate_hz, cfg.status_timeout_s) for name, ax in fleet.axes.items()
        }
        self.nodes: dict[str, dict[str, Any]] = {}
        self.motion_methods: set = set()
        self.server = None
        self.trust_list = None

    async def _build(self) -> None:
        from asyncua import Server, ua

        cfg = self.cfg
        server = Server(user_manager=make_user_manager(self.users, self.user_certs, cfg.allow_anonymous))
        await server.init()
        server.set_endpoint(cfg.endpoint)
        server.set_server_name(cfg.server_name)
        await server.set_application_uri(cfg.application_uri)
        base = self.fleet.path.resolve().parent
        cert, key = ensure_certificate(cfg.state_path(base), cfg.application_uri)
        await server.load_certificate(str(cert))
        await server.load_private_key(str(key))
        if cfg.trust_any_client:
            log.warning("opcua.trust_any_client: every client certificate is accepted (a test bench only)")
        else:  # a session only for a client whose certificate is in the trust list
            from ssgmt_rt.opcua.trust import TrustList

            self.trust_list = TrustList(cfg.pki_path(base), cfg.trusted_path(base))
            server.set_certificate_validator(self.trust_list)
        policies = [ua.SecurityPolicyType.Basic256Sha256_SignAndEncrypt]
        if cfg.insecure:
            policies.append(ua.SecurityPolicyType.NoSecurity)
        tokens = [ua.UserNameIdentityToken, ua.X509IdentityToken]
        if cfg.allow_anonymous:
            tokens.append(ua.AnonymousIdentityToken)
        server.set_identity_tokens(tokens)
        idx = await server.register_namespace(NS_URI)
        machines = await server.nodes.objects.add_folder(idx, "Machines")
        tool = await machines.add_object(idx, "SSGMT")
        ident = await tool.add_object(idx, "Identification")
        from ssgmt_rt import __version__

        for name, value in (
            ("Manufacturer", cfg.manufacturer),
            ("Model", cfg.model),
            ("SerialNumber", cfg.serial_number),
            ("SoftwareRevision", __version__),
            ("ProductInstanceUri", cfg.application_uri),
        ):
            await ident.add_property(
                idx, name, ua.LocalizedText(value) if name in ("Manufacturer", "Model") else value
            )
        axes = await tool.add_folder(idx, "Axes")
        # the entry point of OPC 40502 (CNC Systems) by its browse names: CncInterface/CncAxisList
        # organizes the same axis objects (docs/OPCUA.md: names only, not the nodeset's types)
        cnc = await server.nodes.objects.add_object(idx, "CncInterface")
        for pname, value in (
            ("VendorName", cfg.manufacturer),
            ("VendorRevision", __version__),
            ("Version", "1.00"),
            ("CncTypeName", "ssgmt-rt SSGMT tool (OPC 40502 browse names; types not instantiated)"),
        ):
            await cnc.add_property(idx, pname, value)
        axis_list = await cnc.add_object(idx, "CncAxisList")
        await cnc.add_object(idx, "CncChannelList")
        await cnc.add_object(idx, "CncSpindleList")
        for name, ax in self.fleet.axes.items():
            self.nodes[name] = await self._axis(server, idx, axes, ax)
            await axis_list.add_reference(
                self.nodes[name]["_object"].nodeid, ua.ObjectIds.Organizes, forward=True, bidirectional=False
            )
        # the ruleset sees the method ids: set it once they exist
        server.set_security_policy(policies, permission_ruleset=_ruleset(self.motion_methods))
        self.server = server

    async def _axis(self, server, idx: int, parent, ax: Axis) -> dict:
        from asyncua import ua

        obj = await parent.add_object(idx, ax.name)
        ident = await obj.add_object(idx, "Identification")
        await ident.add_property(idx, "ComponentName", ua.LocalizedText(f"axis {ax.name}"))
        await ident.add_property(idx, "CommandEndpoint", ax.command_endpoint)
        sm = await obj.add_object(idx, "MachineryItemState")
        n: dict[str, Any] = {
            "CurrentState": await sm.add_variable(idx, "CurrentState", ua.LocalizedText("NotAvailable"))
        }
        n["_object"] = obj
        n["Available"] = await obj.add_variable(idx, "Available", False)
        for var in TEXTS:
            n[var] = await obj.add_variable(idx, var, "", ua.VariantType.String)
        for var, (_, code, shown) in MEASURED.items():
            v = await obj.add_variable(idx, var, math.nan, ua.VariantType.Double)
            await v.add_property(
                ua.NodeId(f"{ax.name}.{var}.EngineeringUnits", idx),
                ua.QualifiedName("EngineeringUnits", 0),
                ua.EUInformation(
                    NamespaceUri=UNECE,
                    UnitId=unece_id(code),
                    DisplayName=ua.LocalizedText(shown),
                    Description=ua.LocalizedText(shown),
                ),
            )
            n[var] = v
        for var in COUNTERS:
            n[var] = await obj.add_variable(idx, var, 0, ua.VariantType.UInt64)
        um = ua.EUInformation(
            NamespaceUri=UNECE,
            UnitId=unece_id("4H"),
            DisplayName=ua.LocalizedText("µm"),
            Description=ua.LocalizedText("micrometre"),
        )
        for var in CNC_AXIS:  # OPC 40502 CncAxisType's components by name (µm: the axis's unit)
            parent, _, leaf = var.rpartition("/")
            holder = n[parent] if parent else obj
            v = await holder.add_variable(idx, leaf, math.nan, ua.VariantType.Double)
            await v.add_property(
                ua.NodeId(f"{ax.name}.{var}.EngineeringUnits", idx),
                ua.QualifiedName("EngineeringUnits", 0),
                um,
            )
            n[var] = v
        n["ActStatus"] = await obj.add_variable(idx, "ActStatus", 2, ua.VariantType.Int32)
        n["IsReferenced"] = await obj.add_variable(idx, "IsReferenced", False, ua.VariantType.Boolean)
        n["IsRotational"] = await obj.add_variable(idx, "IsRotational", False, ua.VariantType.Boolean)
        n["LastCommandResult"] = await obj.add_variable(idx, "LastCommandResult", "", ua.VariantType.String)
        for mname, cmd in (("Arm", "arm"), ("Disarm", "disarm"), ("Stop", "stop"), ("Reset", "reset")):
            m = await obj.add_method(idx, mname, self._method(ax, cmd, None), [], [ua.VariantType.String])
            self.motion_methods.add(m.nodeid)
        m = await obj.add_method(
            idx,
            "SetSetpoint",
            self._method(ax, "setpoint", "um"),
            [ua.VariantType.Double],
            [ua.VariantType.String],
        )
        self.motion_methods.add(m.nodeid)
        m = await obj.add_method(
            idx, "SetMode", self._method(ax, "mode", "name"), [ua.VariantType.String], [ua.VariantType.String]
        )
        self.motion_methods.add(m.nodeid)
        return n

    def _method(self, ax: Axis, cmd: str, arg: str | None):
        from asyncua import ua

        codes = {
            "forbidden": ua.StatusCodes.BadUserAccessDenied,
            "illegal_state": ua.StatusCodes.BadInvalidState,
            "out_of_range": ua.StatusCodes.BadOutOfRange,
            "bad_argument": ua.StatusCodes.BadInvalidArgument,
            "timeout": ua.StatusCodes.BadTimeout,
        }

        async def call(parent, *inputs):
            role = _caller_role.get()
            args = {}
            if arg is not None:
                if len(inputs) != 1:
                    return ua.StatusCode(ua.StatusCodes.BadArgumentsMissing)
                args[arg] = inputs[0].Value if isinstance(inputs[0], ua.Variant) else inputs[0]
            ok, text, code = await asyncio.to_thread(self._run, ax, cmd, args, observer=role != OPERATOR)
            await self.nodes[ax.name]["LastCommandResult"].write_value(f"{cmd}: {text}"[:500])
            if not ok:
                log.warning("%s %s: %s", ax.name, cmd, text)
                return ua.StatusCode(codes.get(code, ua.StatusCodes.BadCommunicationError))
            return [ua.Variant(text, ua.VariantType.String)]

        return call

    def _run(self, ax: Axis, cmd: str, args: dict, observer: bool) -> tuple[bool, str, str]:
        from ssgmt_rt.service.client import DaemonError, DaemonUnavailable

        try:
            with ax.client(self.fleet.timeout_s, observer=observer) as c:
                return True, json.dumps(c.call(cmd, **args), default=str), ""
        except DaemonError as exc:
            return False, f"{exc.code}: {exc.message}", exc.code
        except DaemonUnavailable as exc:
            return False, f"unavailable: {exc}", "unavailable"

    async def _publish(self) -> None:
        from asyncua import ua

        bad = ua.StatusCode(ua.StatusCodes.BadCommunicationError)
        good = ua.StatusCode(ua.StatusCodes.Good)
        kinds = {
            **{k: ua.VariantType.String for k in TEXTS},
            **{k: ua.VariantType.Double for k in MEASURED},
            **{k: ua.VariantType.UInt64 for k in COUNTERS},
            **{k: ua.VariantType.Double for k in CNC_AXIS},
            "ActStatus": ua.VariantType.Int32,
            "IsReferenced": ua.VariantType.Boolean,
            "IsRotational": ua.VariantType.Boolean,
        }
        sources = {
            **TEXTS,
            **{k: s for k, (s, _, _) in MEASURED.items()},
            **COUNTERS,
            **CNC_AXIS,
            **CNC_FLAGS,
        }
        while True:
            for name, f in self.feeders.items():
                with f.lock:
                    snap = f.snapshot
                n = self.nodes[name]
                status = good if snap.available else bad
                await n["Available"].write_value(snap.available)
                state = snap.values.get("state", "") if snap.available else ""
                await n["CurrentState"].write_value(ua.LocalizedText(ITEM_STATE.get(state, "NotAvailable")))
                for var, src in sources.items():
                    v = snap.values.get(src)
                    if v is None:
                        v = {
                            ua.VariantType.String: "",
                            ua.VariantType.UInt64: 0,
                            ua.VariantType.Int32: 2,
                            ua.VariantType.Boolean: False,
                        }.get(kinds[var], math.nan)
                    dv = ua.DataValue(ua.Variant(v, kinds[var]), StatusCode=status, SourceTimestamp=None)
                    await self.server.write_attribute_value(n[var].nodeid, dv)
            await asyncio.sleep(1.0 / self.cfg.rate_hz)

    async def serve(self, stop: asyncio.Event, ready=None) -> None:
        await self._build()
        for f in self.feeders.values():
            f.start()
        async with self.server:
            print(
                f"ssgmt opcua: serving {', '.join(self.fleet.axes)} at {self.cfg.endpoint} "
                f"(Basic256Sha256 SignAndEncrypt{', and None: insecure' if self.cfg.insecure else ''}; "
                f"client certificates: "
                f"{'any' if self.trust_list is None else self.trust_list.trusted})",
                flush=True,
            )
            if ready is not None:
                ready()
            pub = asyncio.create_task(self._publish())
            await stop.wait()
            pub.cancel()
        for f in self.feeders.values():
            f.stop_event.set()
